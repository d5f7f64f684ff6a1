"""Control judged on the plant: the paper's disturbance case in closed loop (FE plant, synthetic
IR frames with noise, contour extraction, the shipped soft sensor, the grid MPC)."""

from __future__ import annotations

import pytest

from deepforge_ros.control.closed_loop import PAPER_CASE, ClosedLoop, Scenario
from deepforge_ros.control.mpc import MPCSettings
from deepforge_ros.model.inference import SoftSensor


@pytest.fixture(scope="module")
def loop() -> ClosedLoop:
    return ClosedLoop(SoftSensor.load(), MPCSettings())


def test_paper_case_violated_open_loop_and_restored_by_the_mpc(loop: ClosedLoop) -> None:
    open_loop = loop.run(PAPER_CASE, "open-loop")
    assert open_loop.waits_s == [30.0, 10.0, 10.0]
    assert not open_loop.spec_met
    mpc = loop.run(PAPER_CASE, "mpc")
    assert mpc.waits_s[0] == 30.0  # forced: the press waited whatever the plan said
    assert mpc.spec_met, mpc.summary()
    assert mpc.waits_s[1:] != [10.0, 10.0]  # the correction came from waits 2 and 3
    assert not any(d.fallback for d in mpc.decisions)
    assert all(e < 3.0 for e in mpc.contour_errors_k)  # contours from noisy IR frames


def test_nominal_case_meets_the_spec_with_short_waits(loop: ClosedLoop) -> None:
    nominal = Scenario("nominal", 1200.0, 10.0, None, 2.0)
    assert loop.run(nominal, "open-loop").spec_met
    mpc = loop.run(nominal, "mpc")
    assert mpc.spec_met
    assert sum(mpc.waits_s) <= 30.0


def test_oracle_restores_the_paper_case_no_longer_than_the_mpc(loop: ClosedLoop) -> None:
    oracle = loop.run(PAPER_CASE, "oracle")
    mpc = loop.run(PAPER_CASE, "mpc")
    assert oracle.spec_met
    assert sum(oracle.waits_s) <= sum(mpc.waits_s)
