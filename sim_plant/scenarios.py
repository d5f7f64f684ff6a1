"""The press cell's scenarios: the disturbed workpieces a controller is judged on.

Plant-side data (what happens to a workpiece before and between the strokes: oven temperature,
transport, a forced first wait, IR noise), used by the plant's node and by the closed-loop
evaluation (``deepforge_ros.control.closed_loop``). Plain Python.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Scenario:
    """One disturbed workpiece."""

    name: str
    oven_temperature_c: float = 1200.0
    transport_time_s: float = 10.0
    forced_first_wait_s: float | None = None
    ir_noise_k: float = 0.0
    upsetting_times_s: tuple[float, float, float] = (0.1, 0.1, 0.1)
    seed: int = 0


PAPER_CASE = Scenario("paper: oven 1180 C, first wait 30 s", oven_temperature_c=1180.0,
                      transport_time_s=10.0, forced_first_wait_s=30.0, ir_noise_k=2.0)
NOMINAL_CASE = Scenario("nominal: oven 1200 C", oven_temperature_c=1200.0,
                        transport_time_s=10.0, ir_noise_k=2.0)


def disturbed_suite(n: int = 50, seed: int = 2024) -> list[Scenario]:
    """The seeded suite of ``n`` disturbed scenarios.

    Oven 1160-1220 C (-40..+20 K around 1200), transport 0-30 s, a forced first wait of 5-40 s,
    IR noise 0-5 K (uniform, independent).
    """
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        out.append(Scenario(
            name=f"suite-{seed}-{i:03d}",
            oven_temperature_c=round(float(rng.uniform(1160.0, 1220.0)), 1),
            transport_time_s=round(float(rng.uniform(0.0, 30.0)), 1),
            forced_first_wait_s=round(float(rng.uniform(5.0, 40.0)), 1),
            ir_noise_k=round(float(rng.uniform(0.0, 5.0)), 2),
            seed=seed * 1000 + i,
        ))
    return out


SUITES = {"paper": lambda: [PAPER_CASE, NOMINAL_CASE], "disturbed-50": disturbed_suite,
          "disturbed-10": lambda: disturbed_suite(10)}


__all__ = ["NOMINAL_CASE", "PAPER_CASE", "SUITES", "Scenario", "disturbed_suite"]
