"""The run-to-run correction (``control.correction``) and the MPC's chance constraint.

The conjugate update is checked against the batch posterior of Bayesian linear regression, the
predictive margin against Monte Carlo draws of a known press, persistence against corrupt files
and a failing disk, and the risk-constrained grid search against an exhaustive evaluation of
every candidate's violation probability.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import t as student_t

from deepforge_ros import layout
from deepforge_ros.control.correction import (
    CorrectionFileError,
    CorrectionSettings,
    GrainCorrection,
    Measurement,
    MeasurementError,
    all_nodes,
    features,
    measurement_of,
    read_measurements_csv,
)
from deepforge_ros.control.mpc import History, MPCSettings, WaitTimeMPC, grid_combinations
from deepforge_ros.control.reference import paper_case_histories
from deepforge_ros.spec import load_spec

SPEC = load_spec()
NO_FORGETTING = CorrectionSettings(forgetting_per_part=1.0)


def _part(correction: GrainCorrection, name: str, predicted_max: float, true_max: float,
          last_wait_s: float) -> Measurement:
    """Record a part predicted flat at ``predicted_max`` and return its measurement."""
    predicted = np.full((layout.N_ROWS, layout.N_COLS), predicted_max)
    correction.record_prediction(name, predicted, last_wait_s)
    return measurement_of(name, np.full_like(predicted, true_max), all_nodes(SPEC), "test")


def test_conjugate_updates_equal_the_batch_posterior() -> None:
    """Ten measured parts one by one give the normal-inverse-gamma posterior of all ten."""
    rng = np.random.default_rng(3)
    c = GrainCorrection("p", NO_FORGETTING)
    waits = rng.choice([5.0, 10.0, 15.0, 25.0], size=10)
    residuals = 2.0 + 1.5 * (waits - 10.0) / 10.0 + rng.normal(0.0, 1.0, size=10)
    for i, (w, r) in enumerate(zip(waits, residuals, strict=True)):
        c.apply(_part(c, f"w{i}", 30.0, 30.0 + r, w), SPEC)
    s = NO_FORGETTING
    x = features(waits)
    p0 = s.prior_precision
    m0 = np.array([s.prior_bias_um, 0.0])
    pn = p0 + x.T @ x
    mn = np.linalg.solve(pn, p0 @ m0 + x.T @ residuals)
    nu_n = s.prior_count + len(waits)
    ss = (s.prior_count * s.prior_residual_sd_um ** 2 + residuals @ residuals + m0 @ p0 @ m0
          - mn @ pn @ mn)
    np.testing.assert_allclose(c.coef_um, mn, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(c.precision, pn, rtol=1e-12)
    assert c.nu == nu_n and c.scale2_um2 == pytest.approx(ss / nu_n, rel=1e-9)
    assert c.measurements == 10 and c.mean_um == pytest.approx(mn[0])


def test_the_margin_covers_a_learned_press_at_its_risk() -> None:
    """A press 4 um coarser than predicted, 1.2 um part to part: after 40 measured parts the
    margin at risk 0.1 covers about 90 % of new parts, at 0.01 about 99 %, and the prior's
    margin covers far fewer (it does not know the bias)."""
    rng = np.random.default_rng(11)
    c = GrainCorrection("p", NO_FORGETTING)
    prior_margin = c.margin_um(0.1)
    for i in range(40):
        c.apply(_part(c, f"w{i}", 30.0, 34.0 + rng.normal(0, 1.2), 10.0), SPEC)
    new = 4.0 + rng.normal(0.0, 1.2, size=20000)
    assert c.mean_um == pytest.approx(4.0, abs=0.6)
    assert np.mean(new <= c.margin_um(0.1)) == pytest.approx(0.9, abs=0.04)
    assert np.mean(new <= c.margin_um(0.01)) == pytest.approx(0.99, abs=0.01)
    assert np.mean(new <= prior_margin) < 0.2


def test_forgetting_widens_the_margin_back_toward_the_prior_only() -> None:
    """Parts forged without a measurement discount the evidence: the margin of a learned
    press grows again, but its spread never exceeds the prior's."""
    c = GrainCorrection("p")
    prior = GrainCorrection("p")
    for i in range(20):
        c.apply(_part(c, f"w{i}", 30.0, 30.0, 10.0), SPEC)
    learned = c.spread_um
    for i in range(400):
        c.record_prediction(f"u{i}", np.full((21, 11), 30.0), 10.0)
    assert learned < c.spread_um
    assert c.nu == pytest.approx(prior.nu, rel=1e-2)
    np.testing.assert_allclose(c.precision, prior.precision, rtol=1e-2)


def test_a_refused_measurement_changes_nothing() -> None:
    c = GrainCorrection("press1")
    c.record_prediction("a", np.full((21, 11), 30.0), 10.0)
    before = c.to_json()
    cases = {
        "outside the 21 x 11 grid": Measurement("a", (21,), (0,), (30.0,)),
        "is outside": Measurement("a", (3,), (3,), (math.nan,)),
        "no prediction of this part": Measurement("zz", (3,), (3,), (30.0,)),
        "no measured node lies in field A": Measurement("a", (0,), (0,), (30.0,)),
        "measured on press": Measurement("a", (3,), (3,), (30.0,), press_id="press2"),
        "a node is measured twice": Measurement("a", (3, 3), (3, 3), (30.0, 31.0)),
        "2 grain sizes for 1 rows": Measurement("a", (3,), (3,), (30.0, 31.0)),
    }
    for reason, bad in cases.items():
        with pytest.raises(MeasurementError, match=reason):
            c.apply(bad, SPEC)
        assert c.to_json() == before, reason
    c.apply(Measurement("a", (3,), (3,), (31.0,)), SPEC)
    with pytest.raises(MeasurementError, match="applied already"):
        c.apply(Measurement("a", (3,), (3,), (31.0,)), SPEC)
    assert c.measurements == 1


def test_state_survives_a_restart_and_a_bad_file_is_set_aside(tmp_path: Path) -> None:
    path = tmp_path / "press1.json"
    c, note = GrainCorrection.open(path, "press1")
    assert "starting from the prior" in note
    c.apply(_part(c, "a", 30.0, 33.0, 10.0), SPEC)
    c.record_prediction("b", np.full((21, 11), 31.0), 15.0)  # awaits its measurement
    c.save(path)
    again, note = GrainCorrection.open(path, "press1")
    assert note == "" and again.to_json() == c.to_json()
    again.apply(Measurement("b", (5,), (5,), (34.0,)), SPEC)  # measured after the restart
    assert again.measurements == 2
    # Another press's file, a truncated file, a non-finite posterior: set aside, prior used.
    doc = c.to_json()
    bad_posterior = {**doc, "posterior": {**doc["posterior"], "nu": -1.0}}
    for text in (json.dumps(doc)[:-40], json.dumps(bad_posterior)):
        path.write_text(text)
        fresh, note = GrainCorrection.open(path, "press1")
        assert "refused" in note and fresh.measurements == 0
        assert not path.exists() and len(list(tmp_path.glob("press1.json.corrupt-*"))) >= 1
    c.save(path)
    with pytest.raises(CorrectionFileError, match="not 'press2'"):
        GrainCorrection.load(path, "press2")


def test_a_failed_save_keeps_the_old_state_whole(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """A full disk: the write fails, the old file is the last state saved, no temp left."""
    path = tmp_path / "c.json"
    c = GrainCorrection("p")
    c.save(path)
    old = path.read_bytes()
    c.apply(_part(c, "a", 30.0, 33.0, 10.0), SPEC)

    def full(*_: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space"):
        c.save(path)
    assert path.read_bytes() == old and sorted(tmp_path.iterdir()) == [path]


def test_csv_measurements(tmp_path: Path) -> None:
    good = tmp_path / "lab.csv"
    good.write_text("workpiece_id,row,col,grain_size_um,method,measured_at\n"
                    "p1,5,0,31.5,ASTM E112,2026-12-22T10:00:00+00:00\n"
                    "p1,5,10,33.0,ASTM E112,\n"
                    "p2,10,5,29.0,,1797933600\n")
    out = read_measurements_csv(good)
    assert [m.workpiece_id for m in out] == ["p1", "p2"]
    assert out[0].rows == (5, 5) and out[0].cols == (0, 10)
    assert out[0].grain_size_um == (31.5, 33.0) and out[0].method == "ASTM E112"
    assert out[0].measured_at_ns == 1797933600 * 10 ** 9 == out[1].measured_at_ns
    bad = tmp_path / "bad.csv"
    bad.write_text("workpiece_id,row,col,grain_size_um\np1,5,0,abc\n")
    with pytest.raises(MeasurementError, match=r"bad.csv:2"):
        read_measurements_csv(bad)
    bad.write_text("workpiece_id,row,grain_size_um\np1,5,31\n")
    with pytest.raises(MeasurementError, match="missing column"):
        read_measurements_csv(bad)
    bad.write_text("workpiece_id,row,col,grain_size_um\np1,5,0,0.031\n")  # mm, not um
    with pytest.raises(MeasurementError, match="outside"):
        read_measurements_csv(bad)


# ---------------------------------------------------------------------------- the constraint
@pytest.fixture(scope="module")
def paper_histories() -> list[History]:
    """The paper case's three decision points (plant + camera)."""
    return paper_case_histories()


def _violation_probability(correction: GrainCorrection, predicted_max: np.ndarray,
                           last_wait_s: np.ndarray) -> np.ndarray:
    """P(true largest grain in A > limit) under the predictive law, computed directly."""
    x = features(last_wait_s)
    cov = np.linalg.inv(np.asarray(correction.precision))
    scale = np.sqrt(correction.scale2_um2 * (1 + np.einsum("...i,ij,...j->...", x, cov, x)))
    loc = predicted_max + x @ np.asarray(correction.coef_um)
    return student_t.sf((SPEC.grain_size_limit_um - loc) / scale, correction.nu)


@pytest.mark.parametrize("risk", [0.1, 0.02])
def test_the_risk_constrained_plan_is_the_cheapest_safe_one(
        paper_histories: list[History], risk: float) -> None:
    """On the shipped model, with a correction that has learned a bias growing with the last
    wait, every candidate of the paper case's first decision (1728) is evaluated: the plan's
    violation probability is at most the risk, and every cheaper candidate's exceeds it."""
    from deepforge_ros.model.inference import SoftSensor

    correction = GrainCorrection("p", NO_FORGETTING)
    for i, (w, r) in enumerate([(5.0, 0.5), (10.0, 1.5), (15.0, 2.5), (10.0, 1.0)]):
        correction.apply(_part(correction, f"c{i}", 30.0, 30.0 + r, w), SPEC)
    assert correction.slope_um > 0.3
    settings = MPCSettings(risk=risk)
    mpc = WaitTimeMPC(SoftSensor.load(), settings, correction=correction)
    history = paper_histories[0]
    plan = mpc.plan(history)
    candidates = grid_combinations(settings, 3)
    predicted = np.array([mpc.evaluate(history, c).max_grain_size_um for c in candidates])
    probability = _violation_probability(correction, predicted, candidates[:, -1])
    cost = np.asarray(settings.spec.wait_cost(candidates))
    safe = probability <= risk + 1e-9
    assert safe.any(), "the test needs a decision that can meet the risk"
    chosen = int(np.flatnonzero((candidates == plan.wait_times_s).all(axis=1))[0])
    assert safe[chosen] and plan.violations == 0
    assert not (safe & (cost < cost[chosen] - 1e-12)).any()
    assert plan.limit_um == pytest.approx(
        SPEC.grain_size_limit_um - correction.margin_um(risk, plan.wait_times_s[-1]))
    assert f"<= {risk:g}" in plan.status


def test_the_mismatch_alarm_widens_the_margin(paper_histories: list[History]) -> None:
    """Contours 150 K off the prediction raise the alarm at decision 2: it plans at a tenth of
    the risk, and says so in the plan's status; the true paper contours raise none."""
    from deepforge_ros.model.inference import SoftSensor

    mpc = WaitTimeMPC(SoftSensor.load(), MPCSettings(risk=0.1))
    h = paper_histories[1]
    calm = mpc.plan(h)
    assert calm.alarm == "" and calm.risk == 0.1
    off = History([h.contours_c[0], np.asarray(h.contours_c[1]) - 150.0], h.waits_done_s,
                  h.transport_time_s)
    alarmed = mpc.plan(off)
    assert alarmed.alarm.startswith("mismatch alarm on s1") and "mismatch alarm" in alarmed.status
    assert alarmed.risk == pytest.approx(0.01)
    assert alarmed.limit_um < calm.limit_um - 1.0
    # decision 3 checks s1 and s2 in one batch: an s2 off the prediction made from s0, s1 is
    # found as s2's (the batch's second sample), with the one-at-a-time check's statistic
    h3 = paper_histories[2]
    off2 = History([h3.contours_c[0], h3.contours_c[1], np.asarray(h3.contours_c[2]) - 150.0],
                   h3.waits_done_s, h3.transport_time_s)
    assert mpc.mismatch(h3) == ""
    found = mpc.mismatch(off2)
    assert found.startswith("mismatch alarm on s2")
    sensor = mpc.predictor
    from deepforge_ros.model.inference import decision_inputs

    rows = mpc._rows(off2, np.zeros((1, 1)))[0]
    c, r = decision_inputs(2, [np.asarray(x) for x in off2.contours_c[:2]], rows)
    alone = sensor.consistency(np.asarray(off2.contours_c[2]), sensor.estimate(c[None], r[None]))
    assert f"({alone:.2f} >" in found


def test_the_status_says_when_no_plan_meets_the_constraint(
        paper_histories: list[History]) -> None:
    """Contours 80 K hotter leave no safe plan: the status says so, with how far off the plan
    is, instead of claiming the risk; the paper case's first decision is safe and says so."""
    from deepforge_ros.model.inference import SoftSensor

    mpc = WaitTimeMPC(SoftSensor.load(), MPCSettings(risk=0.1))
    h = paper_histories[0]
    safe = mpc.plan(h)
    assert safe.violations == 0 and "P(A > 35 um) <= 0.1: held to" in safe.status
    hot = History([np.asarray(h.contours_c[0]) + 80.0], h.waits_done_s, h.transport_time_s)
    plan = mpc.plan(hot)
    assert plan.violations > 0 and plan.max_grain_size_um > plan.limit_um
    assert "no plan meets P(A > 35 um) <= 0.1: the least over" in plan.status
    assert "held to" not in plan.status


# ---------------------------------------------------------------------------- in the loop
def test_a_production_run_learns_from_its_lab_in_order() -> None:
    """Five parts, every second measured, one part late: the measurements of parts 2 and 4
    reach the MPC after parts 3 and 5, each compared with that part's own final prediction
    (its true field, as the lab measures it, minus what the MPC predicted), and the
    correction in force at each part counts the measurements applied before it."""
    from deepforge_ros.control.closed_loop import (
        ClosedLoop,
        format_production,
        lab_measurement,
        run_production,
    )
    from deepforge_ros.model.inference import SoftSensor
    from sim_plant.process import Plant, PlantSettings
    from sim_plant.scenarios import PRODUCTION_RUNS

    loop = ClosedLoop(SoftSensor.load(None), MPCSettings(), Plant(PlantSettings(refine=1)),
                      correction=GrainCorrection("line-1"))
    report = run_production(loop, PRODUCTION_RUNS["production-50"], ["mpc"], parts=5,
                            measure_every=2, lab_delay_parts=1)
    rows = report["controllers"]["mpc"]["results"]
    parts = report["_parts"]["mpc"]
    assert [r["measured"] for r in rows] == [False, True, False, True, False]
    assert [len(r["updates"]) for r in rows] == [0, 0, 1, 0, 1]
    assert [r["correction"]["measurements"] for r in rows] == [0, 0, 0, 1, 1]
    for measured, applied in ((1, 2), (3, 4)):
        update = rows[applied]["updates"][0]
        result = parts[measured].result
        assert update["workpiece_id"] == result.scenario.name
        expected, _, _, _ = _residual_of(result, lab_measurement(result, SPEC))
        assert update["residual_um"] == pytest.approx(expected, abs=1e-9)
        assert update["last_wait_s"] == result.waits_s[-1]
    assert loop.correction is not None and loop.correction.measurements == 2
    assert report["controllers"]["mpc"]["final_correction"]["measurements"] == 2
    text = format_production(report)
    assert "a part measured every 2 (reaching the controller 1 part(s) later)" in text
    assert "<- 2:" in text and "<- 4:" in text


def _residual_of(result: object, measurement: Measurement) -> tuple[float, float, float, int]:
    """The residual computed here from the part's own fields: measured max - predicted max."""
    predicted = result.predicted_grain_um  # type: ignore[attr-defined]
    rows, cols = np.asarray(measurement.rows), np.asarray(measurement.cols)
    measured = np.asarray(measurement.grain_size_um)
    pred = np.asarray(predicted)[rows, cols]
    return float(measured.max() - pred.max()), float(measured.max()), float(pred.max()), len(rows)


def test_commissioning_measures_every_part() -> None:
    from deepforge_ros.control.closed_loop import ClosedLoop, commission, commissioning_parts
    from deepforge_ros.model.inference import SoftSensor
    from sim_plant.variation import VARIANTS

    loop = ClosedLoop(SoftSensor.load(None), MPCSettings(), press=VARIANTS["grain-growth-2x"],
                      correction=GrainCorrection("grain-growth-2x"))
    rows = commission(loop, commissioning_parts(2))
    assert [r["update"]["measurements"] for r in rows] == [1, 2]
    assert loop.correction is not None and loop.correction.measurements == 2
    assert [r["part"] for r in rows] == ["commissioning-7000-000", "commissioning-7000-001"]
    # a design over the disturbances: every part has a forced first wait in 5-40 s
    assert all(5.0 <= r["waits_s"][0] <= 40.0 for r in rows)
    parts = commissioning_parts(5)
    assert len({p.forced_first_wait_s for p in parts}) == 5


def test_closed_loop_risk_option() -> None:
    import argparse

    from deepforge_ros.commands import closed_loop as command

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    assert parser.parse_args([]).risk == 0.1
    assert parser.parse_args(["--risk", "none"]).risk == 0.0
    assert parser.parse_args(["--risk", "0.05"]).risk == 0.05
    assert parser.parse_args(["--risk", "0"]).risk == 0.0
    for bad in ("0.7", "nan", "-1", "x"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--risk", bad])
