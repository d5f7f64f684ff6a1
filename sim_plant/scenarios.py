"""The press cell's scenarios: the disturbed workpieces a controller is judged on.

Plant-side data (what happens to a workpiece before and between the strokes: oven temperature,
transport, a forced first wait, IR noise; a production run's dies preheated below their
steady temperature), used by the plant's node and by the closed-loop
evaluation (``deepforge_ros.control.closed_loop``). Plain Python.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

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
          "disturbed-10": lambda: disturbed_suite(10),
          # the suite each press of the variant suite runs: the paper's case and five
          # disturbed ones (another seed than disturbed-50's); every one has a forced first
          # wait, so the oracle searches two waits (144 plans), not three (1728)
          "press-6": lambda: [PAPER_CASE, *disturbed_suite(5, seed=2026)]}


@dataclass(frozen=True)
class ProductionRun:
    """A production run: the nominal part forged again and again, the dies carried along.

    The first part's dies are soaked at ``die_preheat_c`` (None: ``DieSteel.preheat_c``),
    below their production temperature; each later part starts from the previous part's end
    dies after the handling time (``DieSteel.handling_time_s``) and its transport. The only
    disturbance is the dies' drift: every part has the nominal oven, transport and IR noise
    (a fresh noise seed per part).
    """

    name: str
    parts: int
    die_preheat_c: float | None = None
    part: Scenario = NOMINAL_CASE
    oven_spread_c: float = 0.0
    transport_spread_s: float = 0.0

    def __post_init__(self) -> None:
        if self.parts < 1:
            raise ValueError(f"a production run needs at least one part, got {self.parts}")
        if not (0.0 <= self.oven_spread_c <= 100.0 and 0.0 <= self.transport_spread_s
                <= self.part.transport_time_s):
            raise ValueError(f"spreads {self.oven_spread_c} C / {self.transport_spread_s} s "
                             "must be >= 0 (the transport's at most its nominal time)")

    def scenarios(self, parts: int | None = None) -> list[Scenario]:
        """The run's parts in order (``parts`` overrides their number).

        With spreads, part i's oven temperature and transport time are drawn uniformly within
        +- the spread of the nominal part's (seeded by the part's seed: the same run gives the
        same parts).
        """
        n = self.parts if parts is None else parts
        if n < 1:
            raise ValueError(f"a production run needs at least one part, got {n}")
        out = []
        for i in range(n):
            seed = self.part.seed + i
            oven, transport = self.part.oven_temperature_c, self.part.transport_time_s
            if self.oven_spread_c or self.transport_spread_s:
                rng = np.random.default_rng([seed, 20261222])
                oven = round(oven + float(rng.uniform(-1, 1)) * self.oven_spread_c, 1)
                transport = round(transport + float(rng.uniform(-1, 1))
                                  * self.transport_spread_s, 1)
            out.append(replace(self.part, name=f"{self.name} part {i + 1}", seed=seed,
                               oven_temperature_c=oven, transport_time_s=transport))
        return out


PRODUCTION_RUNS = {
    "production-30": ProductionRun("production-30", 30),
    # issue 18's run: 50 parts whose oven (1200 +- 20 C) and transport (10 +- 5 s) vary from
    # part to part, from preheated dies (its press and its lab are the caller's choice)
    "production-50": ProductionRun("production-50", 50, oven_spread_c=20.0,
                                   transport_spread_s=5.0),
}


def commissioning_parts(n: int = 5, seed: int = 7000) -> list[Scenario]:
    """The ``n`` parts a press is commissioned with (each measured) before it is trusted.

    A design over the disturbances the press will meet, drawn like ``disturbed_suite``'s
    (oven 1160-1220 C, transport 0-30 s, a forced first wait of 5-40 s, IR noise 0-5 K) with
    a seed of its own: the soft sensor's error on a press depends on how long the part lay on
    the die, so parts of steady production alone (first waits of 5 s) teach a bias that does
    not hold after a press stop (docs/control.md, section 4).
    """
    if n < 1:
        raise ValueError(f"commissioning needs at least one part, got {n}")
    return [replace(part, name=f"commissioning-{seed}-{i:03d}")
            for i, part in enumerate(disturbed_suite(n, seed=seed))]


__all__ = ["NOMINAL_CASE", "PAPER_CASE", "PRODUCTION_RUNS", "SUITES",
           "ProductionRun", "Scenario", "commissioning_parts", "disturbed_suite"]
