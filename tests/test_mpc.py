"""The controller's optimizers and its safety behaviour.

The optimizer tests use an analytic predictor with a known cost landscape, so that the exact
optimum can be checked by brute force; control quality itself is judged on the FE plant with
the trained soft sensor in the closed-loop tests."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from deepforge_ros import layout
from deepforge_ros.control import History, MPCSettings, WaitTimeMPC
from deepforge_ros.control import mpc as mpc_module
from deepforge_ros.control.mpc import grid_combinations
from deepforge_ros.control.reference import TorchReference
from deepforge_ros.control.reference import paper_case_histories as histories
from deepforge_ros.model.inference import SoftSensor
from deepforge_ros.spec import PartSpec

SPEC = PartSpec(rows=(1, 18), cols=(0, 10), grain_size_limit_um=35.0, safety_margin_um=1.0,
                wait_cost_weight=0.3)


class AnalyticPredictor:
    """Grain size in field A falls with the wait of the current stroke and rises with the
    previous one (the mechanism of the calibrated plant, in closed form); temperature falls
    with time, so the rolled-out contours change with the waits."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def predict(self, contours_c, strategy_rows):  # type: ignore[no-untyped-def]
        c = np.asarray(contours_c, dtype=np.float64)
        r = np.asarray(strategy_rows, dtype=np.float64)
        self.calls.append(len(c))
        out = np.zeros((len(c), *layout.STATE_SHAPE), dtype=np.float32)
        latest = c[:, -1].mean(axis=1)
        wait_now, wait_before = r[:, -1, 1], r[:, -2, 1]
        temperature = latest - 1.5 * wait_now
        out[:, layout.TEMPERATURE] = temperature[:, None, None]
        rows = np.arange(layout.N_ROWS)[None, :, None]
        grain = (30.0 + 0.15 * wait_before[:, None, None] - 0.2 * wait_now[:, None, None]
                 + 0.01 * (1150.0 - latest[:, None, None]) + 0.3 * (rows == 2))
        out[:, layout.GRAIN_SIZE] = np.broadcast_to(grain, out[:, layout.GRAIN_SIZE].shape)
        return out


def history(k: int, waits_done=(30.0, 10.0)) -> History:  # type: ignore[no-untyped-def]
    contours = [np.full(layout.N_CONTOUR, 1150.0 - 20.0 * i) for i in range(k)]
    return History(contours_c=list(contours), waits_done_s=list(waits_done[: k - 1]),
                   transport_time_s=10.0, workpiece_id="wp")


@pytest.mark.parametrize("k", [1, 2, 3])
def test_grid_finds_the_exact_optimum(k: int) -> None:
    mpc = WaitTimeMPC(AnalyticPredictor(), MPCSettings(spec=SPEC))
    plan = mpc.plan(history(k))
    assert not plan.fallback, plan.status
    candidates = grid_combinations(mpc.settings, 4 - k)
    costs = [mpc.evaluate(history(k), w).cost for w in candidates]
    best = min(costs)
    assert plan.cost == pytest.approx(best, abs=1e-9)
    # Ties go to shorter waits: no candidate of equal cost is lexicographically shorter.
    ties = [tuple(w) for w, c in zip(candidates, costs, strict=True) if abs(c - best) < 1e-9]
    assert tuple(plan.wait_times_s) == min(ties)
    assert len(plan.wait_times_s) == 4 - k
    assert all(w in mpc.settings.grid for w in plan.wait_times_s)


def test_prefixes_are_predicted_once_per_level() -> None:
    predictor = AnalyticPredictor()
    plan = WaitTimeMPC(predictor, MPCSettings(spec=SPEC, grid_pruning=False)).plan(history(1))
    assert predictor.calls == [12, 144, 1728]  # one batched call per stroke
    # The chosen plan's final state in full only when asked for, once.
    assert plan.predicted_final is not None and plan.predicted_final is plan.predicted_final
    assert predictor.calls == [12, 144, 1728, 1]
    assert plan.max_grain_size_um == pytest.approx(
        float(plan.predicted_final[layout.GRAIN_SIZE][SPEC.mask].max()), abs=1e-4)


@pytest.mark.parametrize("risk", [None, 0.1])
@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("limit_um", [35.0, 29.0, 27.0, 20.0])
def test_bounded_grid_search_equals_the_exhaustive_one(k: int, limit_um: float,
                                                       risk: float | None,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Branch and bound on the wait cost gives the exhaustive search's plan (waits, cost, final
    state, predicted contours), from the spec met with the shortest waits (35 um), through
    longer last waits (29, 27), to met by no candidate (20); it predicts each prefix at most
    once, and where the spec can be met with the fixed margin it evaluates far fewer
    candidates. With a risk each candidate's margin depends on its total wait: the same
    equality."""
    spec = PartSpec(rows=(1, 18), cols=(0, 10), grain_size_limit_um=limit_um,
                    safety_margin_um=1.0, wait_cost_weight=0.3)
    monkeypatch.setattr(mpc_module, "BOUNDED_MIN_CANDIDATES", 1)  # decisions 2, 3 bounded too
    counting = AnalyticPredictor()
    bounded = WaitTimeMPC(counting, MPCSettings(spec=spec, risk=risk)).plan(history(k))
    full = WaitTimeMPC(AnalyticPredictor(),
                       MPCSettings(spec=spec, grid_pruning=False, risk=risk)).plan(history(k))
    assert not bounded.fallback and not full.fallback, bounded.status
    assert sum(counting.calls) == bounded.evaluations <= full.evaluations
    assert bounded.wait_times_s == full.wait_times_s
    assert bounded.cost == full.cost and bounded.violations == full.violations
    assert bounded.max_grain_size_um == full.max_grain_size_um
    assert bounded.predicted_final is not None and full.predicted_final is not None
    np.testing.assert_array_equal(bounded.predicted_final, full.predicted_final)
    for p, q in zip(bounded.predicted_contours_c, full.predicted_contours_c, strict=True):
        np.testing.assert_array_equal(p, q)
    if risk is None:  # with a risk the margin grows with the last wait: 27 um may be unsafe
        assert (bounded.violations > 0) == (limit_um == 20.0)
    if bounded.violations == 0 and k == 1 and risk is None:
        assert bounded.evaluations < full.evaluations / 4, bounded.status


def test_only_large_trees_are_searched_in_bounded_batches() -> None:
    """Decision 1 (1728 candidates) is bounded; decisions 2 and 3 (144, 12) go in one batch."""
    mpc = WaitTimeMPC(AnalyticPredictor(), MPCSettings(spec=SPEC))
    assert "evaluated, the rest bounded" in mpc.plan(history(1)).status
    for k in (2, 3):
        plan = mpc.plan(history(k))
        assert plan.status.split("; ")[0] == f"optimal over {12 ** (4 - k)} grid candidates"


def test_bounded_grid_search_stops_only_past_ties() -> None:
    """With no wait cost every candidate's bound is 0: nothing can be cut off, and the
    lexicographic tie rule still picks the shortest waits."""
    spec = PartSpec(rows=(1, 18), cols=(0, 10), grain_size_limit_um=35.0, safety_margin_um=1.0,
                    wait_cost_weight=0.0)
    bounded = WaitTimeMPC(AnalyticPredictor(), MPCSettings(spec=spec)).plan(history(1))
    full = WaitTimeMPC(AnalyticPredictor(),
                       MPCSettings(spec=spec, grid_pruning=False)).plan(history(1))
    assert bounded.wait_times_s == full.wait_times_s and bounded.cost == full.cost


def test_replaced_settings_take_effect() -> None:
    """The MPC node reconfigures by replacing ``settings``: the grid and field A follow."""
    mpc = WaitTimeMPC(AnalyticPredictor(), MPCSettings(spec=SPEC))
    mpc.settings = MPCSettings(spec=SPEC, grid_step_s=10.0, wait_bounds_s=(10.0, 60.0))
    plan = mpc.plan(history(2))
    assert plan.status.split("; ")[0] == "optimal over 36 grid candidates"
    assert all(w % 10.0 == 0.0 for w in plan.wait_times_s)


def test_dual_annealing_is_never_better_than_grid() -> None:
    for k in (1, 2, 3):
        grid = WaitTimeMPC(AnalyticPredictor(), MPCSettings(spec=SPEC)).plan(history(k))
        annealing = WaitTimeMPC(
            AnalyticPredictor(), MPCSettings(spec=SPEC, optimizer="dual_annealing", maxiter=50)
        ).plan(history(k))
        assert not annealing.fallback, annealing.status
        assert grid.cost <= annealing.cost + 1e-12


@pytest.mark.parametrize(("mutate", "reason"), [
    (lambda h: h.contours_c.__setitem__(0, np.full(32, math.nan)), "NaN"),
    (lambda h: h.contours_c.__setitem__(0, np.zeros(31)), "shape"),
    (lambda h: h.contours_c.append(np.full(32, 1000.0)), "needs contours"),
    (lambda h: h.waits_done_s.__setitem__(0, -5.0), "not a valid time"),
    (lambda h: setattr(h, "transport_time_s", math.inf), "transport"),
])
def test_bad_history_gives_a_fallback_plan_not_an_exception(mutate, reason) -> None:  # type: ignore[no-untyped-def]
    mpc = WaitTimeMPC(AnalyticPredictor(), MPCSettings(spec=SPEC))
    h = history(2)
    mutate(h)
    plan = mpc.plan(h)
    assert plan.fallback
    assert reason in plan.status
    assert plan.wait_times_s == [mpc.settings.fallback_wait_s] * len(plan.wait_times_s)


def test_missing_latest_contour_uses_the_previous_prediction() -> None:
    mpc = WaitTimeMPC(AnalyticPredictor(), MPCSettings(spec=SPEC))
    first = mpc.plan(history(1))
    h = History(contours_c=[history(1).contours_c[0], None],
                waits_done_s=[first.wait_times_s[0]], transport_time_s=10.0, workpiece_id="wp")
    plan = mpc.plan(h)
    assert not plan.fallback
    assert "s1 missing" in plan.status
    lost = History(contours_c=[None], waits_done_s=[], transport_time_s=10.0,
                   workpiece_id="other")
    assert mpc.plan(lost).fallback


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="wait_bounds_s"):
        MPCSettings(spec=SPEC, wait_bounds_s=(0.0, 90.0))
    with pytest.raises(ValueError, match="optimizer"):
        MPCSettings(spec=SPEC, optimizer="bogus")
    with pytest.raises(ValueError, match="no multiple"):
        MPCSettings(spec=SPEC, wait_bounds_s=(6.0, 9.0))


# --------------------------------------------------------------------------- shipped model
@pytest.fixture(scope="module")
def paper_histories() -> list[History]:
    """The paper case's three decision points (plant + camera), and two disturbed first
    decisions (cold oven, long transport; hot oven, no transport)."""
    from sim_plant.process import Plant

    out = histories()
    plant = Plant()
    for oven, transport in ((1160.0, 30.0), (1220.0, 0.0)):
        state = plant.start(oven, transport)
        out.append(History([state.observed_contours_c[0]], [], transport, f"oven {oven}"))
    return out


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """The torch path as it ran in the soft sensor: one intra-op thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.usefixtures("one_torch_thread")
def test_grid_decisions_equal_the_torch_reference(paper_histories: list[History]) -> None:
    """The factorized rollouts (shared encodings, grain-only last stroke, frozen network) make
    the same decisions as the plain torch path on the shipped model, with the same costs, and
    predict the same states within float rounding."""
    sensor = SoftSensor.load()
    fast = WaitTimeMPC(sensor, MPCSettings(optimizer="grid"))
    reference = WaitTimeMPC(TorchReference(sensor), MPCSettings(optimizer="grid"))
    for h in paper_histories:
        a, b = fast.plan(h), reference.plan(h)
        assert not a.fallback and not b.fallback, (a.status, b.status)
        assert a.wait_times_s == b.wait_times_s, h
        # An unsafe plan's cost holds its exceedance probability: float rounding of the paths.
        assert a.cost == pytest.approx(b.cost, abs=1e-5) and a.violations == b.violations
        assert a.max_grain_size_um == pytest.approx(b.max_grain_size_um, abs=1e-4)
        assert a.predicted_final is not None and b.predicted_final is not None
        np.testing.assert_allclose(a.predicted_final, b.predicted_final, rtol=1e-6, atol=1e-4)
        assert len(a.predicted_contours_c) == len(b.predicted_contours_c) == 3 - h.k
        for p, q in zip(a.predicted_contours_c, b.predicted_contours_c, strict=True):
            np.testing.assert_allclose(p, q, rtol=0, atol=1e-3)
    # Every candidate of a first decision: the same violation counts.
    contours, _ = fast._checked_contours(paper_histories[0])
    waits, violations, best, _, _ = fast._rollout_tree(paper_histories[0], contours)
    ref_waits, ref_violations, ref_best, _, _ = reference._rollout_tree(paper_histories[0],
                                                                        contours)
    assert np.array_equal(waits, ref_waits) and best == ref_best
    np.testing.assert_allclose(violations, ref_violations, rtol=0, atol=1e-5)
    assert np.array_equal(violations == 0, ref_violations == 0)


@pytest.mark.usefixtures("one_torch_thread")
@pytest.mark.parametrize("offset_c", [-80.0, 0.0, 80.0])
def test_bounded_grid_search_equals_the_exhaustive_one_on_the_shipped_model(
        paper_histories: list[History], offset_c: float) -> None:
    """The paper case's three decisions with the measured contours shifted (80 K hotter: no
    candidate meets the spec, so nothing is cut off): the bounded search's plan is the
    exhaustive one."""
    sensor = SoftSensor.load()
    # The fixed margin: a shifted contour raises the mismatch alarm, which would widen it.
    bounded = WaitTimeMPC(sensor, MPCSettings(risk=None))
    full = WaitTimeMPC(sensor, MPCSettings(grid_pruning=False, risk=None))
    for h in paper_histories:
        shifted = History([None if c is None else c + offset_c for c in h.contours_c],
                          list(h.waits_done_s),
                          h.transport_time_s)
        a, b = bounded.plan(shifted), full.plan(shifted)
        assert not a.fallback and not b.fallback, (a.status, b.status)
        assert (a.wait_times_s, a.cost, a.violations) == (b.wait_times_s, b.cost, b.violations)
        assert a.predicted_final is not None and b.predicted_final is not None
        # Batches of other sizes round differently (1e-7 relative).
        np.testing.assert_allclose(a.predicted_final, b.predicted_final, rtol=1e-6, atol=1e-4)
        # 80 K colder every decision has a plan that meets the spec, 80 K hotter none has; as
        # measured, the paper case's third decision (after waits 30 and 10 s) has none within
        # the margin on the shipped model either, so the measured contours are not checked.
        if offset_c != 0.0:
            assert (a.violations > 0) == (offset_c > 0), a.status
