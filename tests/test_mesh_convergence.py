"""Mesh convergence of the 21 x 11 outputs under 2x refinement (refine 1 -> 2 -> 4: 20 x 10 ->
40 x 20 -> 80 x 40 elements), on the calibration's critical case (oven 1180 C, waits 30/10/10 s),
over y1..y3.

Measured (2026-12; mean / 95th / 99th percentile / max of |difference|, refine 1-2 then 2-4):

    temperature (K)          0.38 / 1.12 / 2.80 / 6.45      0.28 / 0.92 / 1.49 / 4.03
    radial displacement (mm) 0.072 / 0.233 / 0.74 / 1.34    0.046 / 0.126 / 0.26 / 0.89
    axial displacement (mm)  0.071 / 0.237 / 0.40 / 0.89    0.042 / 0.119 / 0.16 / 0.32
    plastic strain           0.014 / 0.049 / 0.14 / 0.57    0.007 / 0.021 / 0.085 / 0.23
    recrystallized fraction  0.013 / 0.084 / 0.19 / 0.91    0.007 / 0.048 / 0.108 / 0.88
    grain size (um)          0.75 / 3.78 / 7.8 / 34.1       0.44 / 2.48 / 4.4 / 15.7

Every statistic shrinks with refinement. The tolerances on refine 2-4 are about twice the
measured mean, 95th and 99th percentiles (the maximum about 1.5x where the field converges
pointwise), so a discretisation error that doubles fails. The recrystallized fraction does not
converge pointwise on the SRX front next to the lower die, where a node switches between
complete and partial SRX (a threshold): its maximum stays near 0.9 at any refinement. Instead
the front must stay thin: at most 4 of the 693 values differ by more than 0.2 (2 at refine 2-4,
7 at 1-2). The verdict and field A's largest grain converge (40.3 / 42.8 / 43.8 um here).
"""

from __future__ import annotations

import numpy as np
import pytest

from deepforge_ros import layout
from deepforge_ros.spec import load_spec
from sim_plant.process import Plant, PlantSettings, Strategy

CASE = Strategy(1180.0, 10.0, (0.1,) * 3, (30.0, 10.0, 10.0))
# channel: (mean, 95th percentile, 99th percentile, max or None) allowed |refine 2 - refine 4|
TOLERANCE = {
    layout.TEMPERATURE: (0.55, 1.8, 3.0, 6.0),
    layout.UX: (0.09, 0.25, 0.5, 1.3),
    layout.UY: (0.08, 0.24, 0.32, 0.5),
    layout.EQPLAST: (0.015, 0.042, 0.17, 0.35),
    layout.RECRYSTALLIZED_FRACTION: (0.015, 0.1, 0.2, None),
    layout.GRAIN_SIZE: (0.9, 5.0, 9.0, 24.0),
}


@pytest.fixture(scope="module")
def runs() -> dict[int, np.ndarray]:
    return {refine: Plant(PlantSettings(refine=refine)).simulate(CASE).states
            for refine in (1, 2, 4)}


def stats(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    diff = np.abs(a - b).ravel()
    return np.array([diff.mean(), np.percentile(diff, 95), np.percentile(diff, 99), diff.max()])


@pytest.mark.parametrize("channel", sorted(TOLERANCE), ids=lambda c: layout.CHANNELS[c])
def test_outputs_converge_under_refinement(runs: dict[int, np.ndarray], channel: int) -> None:
    coarse = stats(runs[1][:, channel], runs[2][:, channel])
    fine = stats(runs[2][:, channel], runs[4][:, channel])
    mean, p95, p99, worst = TOLERANCE[channel]
    assert fine[0] <= mean and fine[1] <= p95 and fine[2] <= p99, fine
    if worst is not None:
        assert fine[3] <= worst, fine
    # The refine-to-refine difference shrinks (mean, 95th and 99th percentile).
    assert np.all(fine[:3] < coarse[:3]), (coarse, fine)


def test_recrystallization_front_stays_thin(runs: dict[int, np.ndarray]) -> None:
    channel = layout.RECRYSTALLIZED_FRACTION
    for fraction in (runs[1], runs[2], runs[4]):
        assert fraction[:, channel].min() >= 0.0 and fraction[:, channel].max() <= 1.0
    jumps = np.abs(runs[2][:, channel] - runs[4][:, channel]) > 0.2
    assert jumps.sum() <= 4
    assert jumps.sum() <= (np.abs(runs[1][:, channel] - runs[2][:, channel]) > 0.2).sum()


def test_verdict_and_field_a_converge(runs: dict[int, np.ndarray]) -> None:
    spec = load_spec()
    peak = {r: float(s[-1, layout.GRAIN_SIZE][spec.mask].max()) for r, s in runs.items()}
    assert spec.met(runs[2][-1, layout.GRAIN_SIZE]) == spec.met(runs[4][-1, layout.GRAIN_SIZE])
    assert abs(peak[2] - peak[4]) <= 1.5  # measured 1.0 um
    assert abs(peak[2] - peak[4]) < abs(peak[1] - peak[2])  # measured 1.0 < 2.5 um
