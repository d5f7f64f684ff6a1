"""Shrinking-horizon MPC of the wait times between strokes (the DeepForge paper, section 2.4).

At decision k (k = 1 after s0, 2 after s1, 3 after s2) the remaining waits wt_k..wt_3 are
optimized with what is known so far; only wt_k is applied (control horizon 1). A rollout feeds
each predicted state's surface temperatures into the next prediction. The cost is

    J = (nodes of field A whose predicted final grain size exceeds limit - margin)
        + k_w * sum(normalized wait times of the remaining waits)

with waits normalized to the Table 1 range. Two optimizers:

- ``grid``: the exact optimum over the wait grid (multiples of ``grid_step_s`` within the
  bounds). Ties go to the shorter waits (lexicographically, current wait first). Two searches
  with the same result:

  - bounded (``grid_pruning``, the default, for trees of at least BOUNDED_MIN_CANDIDATES, i.e.
    decision 1): branch and bound in the order of the wait cost.
    The violation count is >= 0, so a candidate's wait cost alone is a lower bound of its J.
    Candidates are evaluated in batches of rising bound (whole families: a prefix and its g
    continuations; 72 candidates first, then four times as many), each prefix (wt_k..wt_j)
    predicted once, when a candidate that continues it is first evaluated; the search stops
    once the next bound exceeds the best J found. Where the short waits meet the spec (the
    common case) a first decision evaluates 72 of the 1728 candidates (120 network
    evaluations); where no candidate meets it, all of them, within 10 % of the exhaustive
    search's time.
  - exhaustive: every candidate, level by level in three batched calls, a shared prefix
    predicted once (decision 1: 12 + 144 + 1728 network evaluations). The reference that the
    bounded search is tested against, and what the benchmark compares it with.
- ``dual_annealing``: the paper's reference, scipy's dual annealing with the paper's settings,
  waits rounded to the grid inside the objective (memoized on the grid).

Both evaluate candidates with the same exact shortcuts of a factorized predictor
(``FactorizedPredictor``, which ``SoftSensor`` is): the contour branch of the network runs once
per distinct contour window (at a level of the grid's tree, the continuations of a prefix
share its contours: 144 encodings for 1728 candidates at decision 1), the last level computes
only the grain size inside field A (209 of the 1386 outputs) and no contour, and the chosen
plan's other outputs then cost one product of the output layer. So the comparison of the two
measures the search, not two ways of calling the network. A predictor with ``predict`` only
gets the same results through ``predict`` (no shortcuts).

Bad history (a missing or non-finite contour, a stroke out of order) never raises out of
``plan``: it yields a fallback plan (``fallback=True``, the press's default waits) with the
reason, because an exception must never reach the press. A missing latest contour is replaced
by the contour the previous plan predicted for it, when there is one (documented in the plan).
"""

from __future__ import annotations

import functools
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
from scipy.optimize import dual_annealing

from deepforge_ros import layout
from deepforge_ros.control.correction import (
    ALARM_RISK_FACTOR,
    RISK_RANGE,
    GrainCorrection,
    MarginLaw,
)
from deepforge_ros.ir import observable_contours_of_states
from deepforge_ros.model.inference import decision_contours, decision_rows
from deepforge_ros.spec import PartSpec, load_spec

FloatArray = npt.NDArray[np.float64]
ContourFn = Callable[[npt.NDArray[np.floating]], npt.NDArray[np.floating]]
N = layout.N_STROKES
LAST_PLANS_KEPT = 8  # workpieces whose last plan is kept (a lost latest contour falls back on it)
FIRST_BATCH = 64  # the bounded grid search's first batch (candidates, whole families); x4 after
# Smaller trees are searched in one batch: at 144 candidates (decision 2 on the 5 s grid) the
# bounded search saved 2 ms where the short waits meet the spec and cost 2.5 ms where nothing
# does (its extra batch), the case that sets the latency's tail.
BOUNDED_MIN_CANDIDATES = 256


class Predictor(Protocol):
    """What the controller needs of a soft sensor (``deepforge_ros.model.SoftSensor``)."""

    def predict(self, contours_c: npt.ArrayLike, strategy_rows: npt.ArrayLike
                ) -> npt.NDArray[np.float32]:
        """Predict (B, 6, 21, 11) states from (B, 3, 32) contours (C) and (B, 3, 3) rows (s)."""
        ...


@runtime_checkable
class FactorizedPredictor(Protocol):
    """A predictor in three stages (``SoftSensor.encode`` / ``hidden`` / ``outputs``).

    ``outputs(hidden(encode(c), r, index), outputs, samples)`` equals
    ``predict(c[index], r)[samples]`` restricted to the flat ``outputs`` (all when None), up to
    float rounding. Encodings and hidden states are opaque here.
    """

    def encode(self, contours_c: npt.ArrayLike) -> Any:
        """Encode (P, 3, 32) contour windows: the part of a prediction that needs no rows."""
        ...

    def hidden(self, encoding: Any, strategy_rows: npt.ArrayLike,
               contour_index: npt.ArrayLike) -> Any:
        """Run M samples up to the output layer.

        Sample i takes the strategy rows ``strategy_rows[i]`` ((M, 3, 3) in all) and the
        encoded contour window ``contour_index[i]``.
        """
        ...

    def outputs(self, hidden: Any, outputs: npt.ArrayLike | None = None,
                samples: npt.ArrayLike | None = None) -> npt.NDArray[np.float32]:
        """Compute the flat ``outputs`` (all when None) of the ``samples`` (all when None)."""
        ...


class PredictOnly:
    """``FactorizedPredictor`` for a predictor with ``predict`` only.

    The encoding and the hidden state are the inputs themselves, and ``outputs`` predicts the
    samples in full: the same results, no savings.
    """

    def __init__(self, predictor: Predictor) -> None:
        self.predictor = predictor

    def encode(self, contours_c: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Return the contour windows themselves, as float32."""
        return np.asarray(contours_c, dtype=np.float32)

    def hidden(self, encoding: npt.NDArray[np.float32], strategy_rows: npt.ArrayLike,
               contour_index: npt.ArrayLike
               ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Pair each sample's contour window (``encoding[contour_index]``) with its rows."""
        return encoding[np.asarray(contour_index)], np.asarray(strategy_rows, dtype=np.float32)

    def outputs(self, hidden: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]],
                outputs: npt.ArrayLike | None = None, samples: npt.ArrayLike | None = None
                ) -> npt.NDArray[np.float32]:
        """Predict the samples in full with ``predict``, then keep the flat ``outputs``."""
        contours, rows = hidden
        if samples is not None:
            index = np.asarray(samples, dtype=np.intp).reshape(-1)
            contours, rows = contours[index], rows[index]
        states = np.asarray(self.predictor.predict(contours, rows), dtype=np.float32)
        if outputs is None:
            return states
        return states.reshape(len(states), -1)[:, np.asarray(outputs, dtype=np.intp)]


def nodal_contour(states: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
    """Contours of a batch of predicted states (B, 6, 21, 11) -> (B, 32).

    The contour is the temperatures of the contour material nodes (the paper's definition).
    """
    return layout.contour_of(states[:, layout.TEMPERATURE])


def observed_contour(states: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
    """Contours a camera would see on predicted states (B, 6, 21, 11) -> (B, 32).

    This is the input the soft sensor is trained on
    (``deepforge_ros.ir.observable_contours_of_states``).
    """
    return observable_contours_of_states(states, layout.BILLET_DIAMETER_MM / 2.0,
                                         layout.BILLET_HEIGHT_MM)


@dataclass(frozen=True)
class MPCSettings:
    """Controller settings (do-mpc style: one dataclass, validated at construction).

    Attributes:
        spec: field A, the grain-size limit, the safety margin and the wait weight k_w.
        wait_bounds_s: smallest and largest wait the controller may command.
        grid_step_s: wait grid (the paper rounds to multiples of 5 s).
        optimizer: "grid" (exact) or "dual_annealing" (the paper's reference).
        grid_pruning: the grid's bounded search (True; for trees of at least
            BOUNDED_MIN_CANDIDATES) or the exhaustive one (same result).
        fallback_wait_s: the wait applied when no valid plan can be made (the nominal recipe).
        upsetting_times_s: the press's planned upsetting time per stroke (known recipe).
        use_margin: plan against limit - margin (True) or the bare limit.
        risk: the chance constraint's risk alpha: plans keep P(largest grain size in field A
            > limit) <= alpha under the run-to-run correction's predictive law
            (``control.correction``); the margin is its (1 - alpha) quantile. None: the spec's
            fixed ``safety_margin_um`` (with ``use_margin``), as before the correction existed.
        alarm_risk_factor: a mismatch alarm of the soft sensor on this workpiece plans at
            risk x this factor (a wider margin), the reason in the plan's status.
        seed: seed of dual annealing.
        maxiter, maxfun, initial_temp, visit, accept: dual annealing (paper's values).
    """

    spec: PartSpec = field(default_factory=load_spec)
    wait_bounds_s: tuple[float, float] = (5.0, 60.0)
    grid_step_s: float = 5.0
    optimizer: str = "grid"
    grid_pruning: bool = True
    fallback_wait_s: float = 10.0
    upsetting_times_s: tuple[float, float, float] = (0.1, 0.1, 0.1)
    use_margin: bool = True
    risk: float | None = 0.1
    alarm_risk_factor: float = ALARM_RISK_FACTOR
    seed: int = 0
    maxiter: int = 300
    maxfun: int = 10_000_000
    initial_temp: float = 1.0e4
    visit: float = 2.7
    accept: float = -10.0

    def __post_init__(self) -> None:
        low, high = self.wait_bounds_s
        table = layout.WAIT_TIME_S
        if not (table.low <= low <= high <= table.high):
            raise ValueError(f"wait_bounds_s {self.wait_bounds_s} must lie within "
                             f"[{table.low}, {table.high}] s (Table 1) with low <= high")
        if not (self.grid_step_s > 0 and math.isfinite(self.grid_step_s)):
            raise ValueError(f"grid_step_s must be positive, got {self.grid_step_s}")
        if len(self.grid) == 0:
            raise ValueError(f"no multiple of {self.grid_step_s} s within {self.wait_bounds_s}")
        if self.optimizer not in ("grid", "dual_annealing"):
            raise ValueError(f"optimizer must be 'grid' or 'dual_annealing', got "
                             f"{self.optimizer!r}")
        if not (low <= self.fallback_wait_s <= high):
            raise ValueError(f"fallback_wait_s {self.fallback_wait_s} outside the bounds")
        if any(not layout.UPSETTING_TIME_S.contains(t) for t in self.upsetting_times_s):
            raise ValueError(f"upsetting_times_s {self.upsetting_times_s} outside Table 1")
        lo, hi = RISK_RANGE
        if self.risk is not None and not (math.isfinite(self.risk) and lo <= self.risk <= hi):
            raise ValueError(f"risk {self.risk} must lie in [{lo:g}, {hi:g}] (or None)")
        if not (0.0 < self.alarm_risk_factor <= 1.0):
            raise ValueError(f"alarm_risk_factor {self.alarm_risk_factor} must be in (0, 1]")

    @property
    def grid(self) -> FloatArray:
        """The admissible waits: multiples of the grid step within the bounds."""
        low, high = self.wait_bounds_s
        step = self.grid_step_s
        steps = np.arange(math.ceil(low / step - 1e-9), math.floor(high / step + 1e-9) + 1)
        return steps.astype(np.float64) * step

    @property
    def limit_um(self) -> float:
        """The fixed-margin limit (µm, ``risk`` None): limit - margin with ``use_margin``."""
        return self.spec.grain_size_limit_um - (self.spec.safety_margin_um if self.use_margin
                                                else 0.0)

    def snap(self, wait_s: float) -> float:
        """Round a wait to the grid and clip it to the bounds."""
        grid = self.grid
        return float(grid[np.argmin(np.abs(grid - wait_s))])


@dataclass
class History:
    """What is known at a decision point.

    Attributes:
        contours_c: measured contours s0..s_{k-1}, each (32,) C, or None for a lost frame.
        waits_done_s: waits already applied, wt_1..wt_{k-1}.
        transport_time_s: measured transport time from the oven.
        workpiece_id: for the fallback bookkeeping of lost contours.
    """

    contours_c: list[npt.NDArray[np.floating] | None]
    waits_done_s: list[float]
    transport_time_s: float
    workpiece_id: str = ""

    @property
    def k(self) -> int:
        """The decision index k (1..3): one more than the waits already applied."""
        return len(self.waits_done_s) + 1


@dataclass
class Plan:
    """The result of one decision."""

    stroke_index: int
    wait_times_s: list[float]  # wt_k..wt_3; the first is the one to apply now
    # The predicted contours s_k..s_2 that the plan's later predictions were fed (none at
    # decision 3: s_3 feeds no prediction, so it is not computed).
    predicted_contours_c: list[npt.NDArray[np.floating]]
    cost: float
    violations: float
    wait_cost: float
    max_grain_size_um: float
    solve_time_ms: float
    optimizer: str
    status: str
    fallback: bool = False
    evaluations: int = 0
    limit_um: float = math.nan  # the predicted largest grain size in A the plan was held to
    risk: float | None = None  # the risk it was planned at (None: the fixed margin)
    alarm: str = ""  # the soft sensor's mismatch alarm on this workpiece, if any
    final_state: Callable[[], npt.NDArray[np.float32]] | None = field(
        default=None, repr=False, compare=False)

    @functools.cached_property
    def predicted_final(self) -> npt.NDArray[np.float32] | None:
        """(6, 21, 11) predicted y_3 of the plan (None for a fallback plan).

        It is computed on first access: a decision itself needs only the grain size in field
        A, which ``violations`` and ``max_grain_size_um`` already hold, so it does not pay for
        the other outputs.
        """
        return None if self.final_state is None else self.final_state()


class WaitTimeMPC:
    """The controller: ``plan(history) -> Plan``."""

    def __init__(self, predictor: Predictor, settings: MPCSettings | None = None,
                 contour_from_state: ContourFn = observed_contour,
                 correction: GrainCorrection | None = None) -> None:
        """Build the controller.

        Args:
            predictor: the soft sensor (a ``FactorizedPredictor`` gets the exact shortcuts).
            settings: the controller's settings (default ``MPCSettings()``).
            contour_from_state: the contour a predicted state feeds the next prediction.
            correction: the press's run-to-run correction (``control.correction``), whose
                predictive law sets the margin of a plan with ``settings.risk``; it may be
                replaced or updated between decisions. Default: the prior (no measured part).
        """
        self.predictor = predictor
        self.settings = settings or MPCSettings()
        self.contour_from_state = contour_from_state
        self.correction = correction if correction is not None else GrainCorrection()
        self._risk: float | None = None  # the risk of the decision being made
        self._law: MarginLaw | None = None  # its margins (None: the fixed margin)
        self._model: FactorizedPredictor = (predictor if isinstance(predictor, FactorizedPredictor)
                                            else PredictOnly(predictor))
        self._derived_from: MPCSettings | None = None
        self._derive()
        self._last_plan: dict[str, Plan] = {}

    def _derive(self) -> None:
        """Derive the wait grid and the flat indices of field A's grain size from the settings.

        The indices point into a (6, 21, 11) state. They are derived again when ``settings`` is
        replaced, as the MPC node's reconfiguration does.
        """
        if self._derived_from is self.settings:
            return
        grain = np.zeros(layout.STATE_SHAPE, dtype=bool)
        grain[layout.GRAIN_SIZE][self.settings.spec.mask] = True
        self._grain_outputs = np.flatnonzero(grain)
        self._grid_waits = self.settings.grid
        self._derived_from = self.settings

    # ------------------------------------------------------------------ public
    def plan(self, history: History) -> Plan:
        """Optimize the remaining waits; never raises (bad input -> a fallback plan)."""
        clock = time.perf_counter()
        self._derive()
        try:
            contours, note = self._checked_contours(history)
            alarm = self._prepare(history)
            plan = self._optimize(history, contours)
            plan.limit_um = float(self._limits(np.asarray([plan.wait_times_s]))[0])
            plan.risk, plan.alarm = self._risk, alarm
            why = self._reason(plan)
            plan.status = "; ".join(part for part in (plan.status, why, note) if part)
        except Exception as error:  # noqa: BLE001 - the press must get a plan, whatever failed
            plan = self.fallback_plan(history.k if 1 <= history.k <= N else 1,
                                      f"{type(error).__name__}: {error}")
        plan.solve_time_ms = (time.perf_counter() - clock) * 1000.0
        if history.workpiece_id:
            self._last_plan.pop(history.workpiece_id, None)
            self._last_plan[history.workpiece_id] = plan  # newest last
            while len(self._last_plan) > LAST_PLANS_KEPT:
                del self._last_plan[next(iter(self._last_plan))]
        return plan

    def fallback_plan(self, k: int, reason: str) -> Plan:
        """The plan of the press's default waits (``fallback_wait_s``) when none can be made.

        Args:
            k: the decision index (1..3); the plan holds the waits wt_k..wt_3.
            reason: why no optimized plan could be made, kept in the plan's status.
        """
        waits = [self.settings.fallback_wait_s] * (N - k + 1)
        return Plan(stroke_index=k, wait_times_s=waits,
                    predicted_contours_c=[], cost=math.nan, violations=math.nan,
                    wait_cost=float(self._wait_cost(np.array(waits))), max_grain_size_um=math.nan,
                    solve_time_ms=0.0, optimizer=self.settings.optimizer,
                    status=f"fallback: {reason}", fallback=True)

    def evaluate(self, history: History, waits: Sequence[float]) -> Plan:
        """Predict the outcome of given remaining waits (no optimization).

        Its violations count the nodes above the limit a plan would be held to now.
        """
        self._derive()
        contours, _ = self._checked_contours(history)
        self._prepare(history)
        remaining = np.asarray(waits, dtype=np.float64)[None]
        finals, predicted = self._rollout(history, contours, remaining)
        final = finals[0]
        return self._make_plan(history.k, remaining[0], self._field_a_grain(final),
                               lambda: final, [p[0] for p in predicted], "evaluated", 1)

    # ------------------------------------------------------------------ risk
    def _prepare(self, history: History) -> str:
        """Set the risk of this decision; returns the mismatch alarm ("" when none).

        The risk is ``settings.risk``, times ``alarm_risk_factor`` when the soft sensor's
        mismatch alarm is raised on this workpiece (a wider margin); None: the fixed margin.
        """
        s = self.settings
        if s.risk is None:
            self._risk, self._law = None, None
            return ""
        alarm = self.mismatch(history)
        self._risk = max(s.risk * s.alarm_risk_factor, RISK_RANGE[0]) if alarm else s.risk
        self._law = self.correction.margin_law(self._risk)
        return alarm

    def _limits(self, waits: FloatArray) -> FloatArray:
        """(M,) the largest predicted grain size in A each candidate (M, n) may reach.

        With a risk: limit - margin(risk, the candidate's last wait wt_3) of the correction's
        predictive law (``GrainCorrection.margins_um``); else the fixed ``limit_um``.
        """
        if self._law is None:
            return np.full(len(waits), self.settings.limit_um)
        last = np.asarray(waits, dtype=np.float64)[:, -1]
        return self.settings.spec.grain_size_limit_um - self._law.margins_um(last)

    def _penalty(self, grain_a: npt.NDArray[np.floating], waits: FloatArray) -> FloatArray:
        """(M,) the violation term of J of M candidates (their grain in A (M, nA), waits).

        The fixed margin: the paper's count of nodes of A above ``limit_um``. With a risk: 0
        for a plan that meets the chance constraint (its largest predicted grain size in A at
        most its own limit, ``_limits``); every such plan costs less than every other (the
        wait term is below 1). An unsafe plan is judged against the limit less the learned
        bias at its own last wait and the margin's spread at the nominal last wait (the
        prior's growing doubt about long last waits left out): it costs the number of nodes
        of A over that limit (at least 1), plus its largest excess over it in units of ten
        spreads, so that of two plans with as many nodes over the one less far over wins.
        """
        grain = np.asarray(grain_a, dtype=np.float64)
        if self._law is None:
            return np.count_nonzero(grain > self.settings.limit_um, axis=1).astype(np.float64)
        last = np.asarray(waits, dtype=np.float64)[:, -1]
        largest = grain.max(axis=1)
        safe = largest <= self._limits(waits)
        reference = self.settings.spec.grain_size_limit_um - self._law.fallback_margins_um(last)
        over = np.count_nonzero(grain > reference[:, None], axis=1)
        excess = np.maximum(largest - reference, 0.0) / (10.0 * self._law.spread_um)
        return np.where(safe, 0.0, np.maximum(over, 1) + excess)

    def _reason(self, plan: Plan) -> str:
        """The plan's risk, the limit it was held to and the correction, in one line."""
        if plan.risk is None:
            return ""
        limit = self.settings.spec.grain_size_limit_um
        margin = f"margin {limit - plan.limit_um:.1f} um; {self.correction.describe()}"
        if plan.violations > 0:  # no candidate met the constraint: say so, and how far off
            why = (f"no plan meets P(A > {limit:g} um) <= {plan.risk:g}: the least over, "
                   f"{plan.max_grain_size_um:.1f} um predicted against {plan.limit_um:.1f} um "
                   f"({plan.violations:g} node(s) of A over; {margin})")
        else:
            why = (f"P(A > {limit:g} um) <= {plan.risk:g}: held to {plan.limit_um:.1f} um "
                   f"({margin})")
        if plan.alarm:
            why = f"{plan.alarm}: risk {self.settings.risk:g} -> {plan.risk:g}; {why}"
        return why

    def mismatch(self, history: History) -> str:
        """The soft sensor's mismatch alarm on the measured contours so far ("" when none).

        Each measured s_j (j = 1..k-1) is checked against the next contour predicted with y_j
        from s0..s_(j-1), as the graph's estimator checks it; a predictor without uncertainty
        raises no alarm.
        """
        predictor: Any = self.predictor
        if not getattr(predictor, "has_uncertainty", False):
            return ""
        from deepforge_ros.model.inference import decision_inputs

        contours = history.contours_c
        rows = self._rows(history, np.zeros((1, N - history.k + 1)))[0]
        checked = [j for j in range(1, history.k)
                   if contours[j] is not None and all(c is not None for c in contours[:j])]
        if not checked:
            return ""
        inputs = [decision_inputs(j, [np.asarray(x) for x in contours[:j]], rows)
                  for j in checked]
        # every check in one batch: one pass of the network per decision
        estimate = predictor.estimate(np.stack([c for c, _ in inputs]),
                                      np.stack([r for _, r in inputs]))
        for sample, j in enumerate(checked):
            statistic = float(predictor.consistency(np.asarray(contours[j]), estimate, sample))
            threshold = float(predictor.alarm_threshold(j))
            if statistic > threshold:
                return f"mismatch alarm on s{j} ({statistic:.2f} > {threshold:.2f})"
        return ""

    # ------------------------------------------------------------------ checks
    def _checked_contours(self, history: History
                          ) -> tuple[list[npt.NDArray[np.float32]], str]:
        k = history.k
        if not 1 <= k <= N:
            raise ValueError(f"{len(history.waits_done_s)} waits done: no decision is left")
        if len(history.contours_c) != k:
            raise ValueError(f"decision {k} needs contours s0..s{k - 1}, got "
                             f"{len(history.contours_c)}")
        for i, wait in enumerate(history.waits_done_s):
            if not (math.isfinite(wait) and wait >= 0.0):
                raise ValueError(f"applied wait {i + 1} = {wait} is not a valid time")
        if not (math.isfinite(history.transport_time_s) and history.transport_time_s >= 0.0):
            raise ValueError(f"transport time {history.transport_time_s} is not a valid time")
        out: list[npt.NDArray[np.float32]] = []
        note = ""
        for i, contour in enumerate(history.contours_c):
            if contour is not None:
                c = np.asarray(contour, dtype=np.float32)
                if c.shape != (layout.N_CONTOUR,):
                    raise ValueError(f"contour s{i} has shape {c.shape}, expected (32,)")
                if not np.isfinite(c).all():
                    raise ValueError(f"contour s{i} holds NaN or inf")
                out.append(c)
                continue
            if i < k - 1:
                out.append(np.zeros(layout.N_CONTOUR, dtype=np.float32))  # the paper's encoding
                continue
            previous = self._last_plan.get(history.workpiece_id)
            if previous is None or previous.fallback or previous.stroke_index != k - 1:
                raise ValueError(f"the latest contour s{i} is missing and no prediction of it "
                                 "is available")
            out.append(np.asarray(previous.predicted_contours_c[0], dtype=np.float32))
            note = f"s{i} missing: used the contour predicted at decision {k - 1}"
        return out, note

    # ------------------------------------------------------------------ model
    def _rows(self, history: History, remaining: FloatArray) -> npt.NDArray[np.float32]:
        """(M, 3, 3) strategy rows of strokes 1..3 for M candidate remaining-wait vectors."""
        m = len(remaining)
        rows = np.zeros((m, N, 3), dtype=np.float32)
        rows[:, :, 0] = self.settings.upsetting_times_s
        done = len(history.waits_done_s)
        if done:
            rows[:, :done, 1] = history.waits_done_s
        rows[:, done:, 1] = remaining
        rows[:, 0, 2] = history.transport_time_s
        return rows

    def _level(self, history: History, j: int, contours_c: npt.NDArray[np.float32],
               waits: FloatArray, parent: npt.NDArray[np.intp],
               outputs: npt.NDArray[np.intp] | None) -> npt.NDArray[np.float32]:
        """Predict one stroke j of a rollout for M candidates that continue P prefixes.

        Args:
            history: what is known at the decision.
            j: the stroke predicted.
            contours_c: the prefixes' contours s0..s_{j-1}, (P, j, 32).
            waits: the candidates' waits wt_k..wt_j, (M, j - k + 1).
            parent: candidate i continues prefix ``parent[i]``, (M,).
            outputs: flat outputs to compute, or None for the whole state.

        Returns:
            The candidates' predicted y_j (M, 6, 21, 11), or (M, n) of ``outputs``.
        """
        pad = np.zeros((len(waits), N - j))
        rows = decision_rows(j, self._rows(history, np.concatenate([waits, pad], axis=1)))
        encoding = self._model.encode(decision_contours(j, contours_c))
        return np.asarray(self._model.outputs(self._model.hidden(encoding, rows, parent),
                                              outputs))

    def _rollout(self, history: History, contours: list[npt.NDArray[np.float32]],
                 remaining: FloatArray, final_outputs: npt.NDArray[np.intp] | None = None
                 ) -> tuple[npt.NDArray[np.float32], list[npt.NDArray[np.floating]]]:
        """Predict y_3 for M candidates (M, n_remaining); one batched call per stroke.

        Returns:
            y_3 (M, 6, 21, 11), or with ``final_outputs`` only those outputs (M, n), and the
            predicted contours s_k..s_2 that fed the later strokes, (M, 32) each.
        """
        k = history.k
        m = len(remaining)
        seq = np.broadcast_to(np.stack(contours), (m, k, layout.N_CONTOUR))
        each = np.arange(m)
        predicted: list[npt.NDArray[np.floating]] = []
        for j in range(k, N):
            states = self._level(history, j, seq, remaining[:, :j - k + 1], each, None)
            contour = np.asarray(self.contour_from_state(states), dtype=np.float32)
            predicted.append(contour)
            seq = np.concatenate([seq, contour[:, None]], axis=1)
        final = self._level(history, N, seq, remaining, each, final_outputs)
        return final, predicted

    def _rollout_tree(self, history: History, contours: list[npt.NDArray[np.float32]]
                      ) -> tuple[FloatArray, FloatArray, int, npt.NDArray[np.floating],
                                 list[npt.NDArray[np.floating]]]:
        """Evaluate all grid combinations, level by level.

        A prefix is predicted once for all of its continuations, and its contours are encoded
        once for all of them.

        Returns:
            The candidates' waits (M, n), their violations (M,), the index of the best
            (``_best``), its grain size in field A and its predicted contours s_k..s_2.
        """
        k = history.k
        grid = self._grid_waits
        g = len(grid)

        def expand(waits: FloatArray) -> tuple[FloatArray, npt.NDArray[np.intp]]:
            """Every prefix continued by every grid wait; the prefix of each candidate."""
            parent = np.repeat(np.arange(len(waits)), g)
            return np.concatenate([waits[parent], np.tile(grid, len(waits))[:, None]],
                                  axis=1), parent

        seq = np.stack(contours)[None].astype(np.float32)  # prefixes' contours (P, j, 32)
        waits = np.zeros((1, 0))
        tree: list[npt.NDArray[np.floating]] = []  # per stroke j < N: each candidate's s_j
        for j in range(k, N):
            waits, parent = expand(waits)
            states = self._level(history, j, seq, waits, parent, None)
            contour = np.asarray(self.contour_from_state(states), dtype=np.float32)
            seq = np.concatenate([seq[parent], contour[:, None]], axis=1)
            tree.append(contour)
        # The last stroke: only the grain size in field A, no contour.
        waits, parent = expand(waits)
        grain = self._level(history, N, seq, waits, parent, self._grain_outputs)
        violations = self._penalty(grain, waits)
        best = self._best(waits, violations)
        path = [level[best // (len(waits) // len(level))] for level in tree]
        return waits, violations, best, grain[best], path

    def _bounded_tree(self, history: History, contours: list[npt.NDArray[np.float32]]
                      ) -> tuple[FloatArray, FloatArray, int, npt.NDArray[np.floating],
                                 list[npt.NDArray[np.floating]], int]:
        """Search the grid by branch and bound: the same optimum as ``_rollout_tree``.

        Candidates are evaluated in batches of rising lower bound (their wait cost) until the
        next bound exceeds the best cost found.

        The unit of work is a family: one prefix and its g continuations by one more wait, the
        prefix encoded once for all of them (as in ``_rollout_tree``, so that evaluating every
        family costs what the exhaustive search costs, plus a few more calls). Candidate i (of
        g^n, in itertools.product order: its grid indices are the base-g digits of i, wt_k
        first) is child i % g of family i // g; a level-j prefix (wt_k..wt_j) is child of the
        level-(j-1) family of its own prefix. The families of the last stroke are taken in
        order of their bound (their cheapest child's wait cost), FIRST_BATCH candidates first
        and four times as many in each next batch, or at once all those whose bound the best so
        far does not beat (when no candidate meets the spec: all); a family's ancestors are
        predicted, family by family, when first needed.

        Returns:
            The candidates' waits (M, n), their violations (M,; NaN where not evaluated), the
            index of the best, its grain size in field A, its predicted contours s_k..s_2 and
            the number of network evaluations made.
        """
        k = history.k
        grid = self._grid_waits
        g = len(grid)
        n = N - k + 1
        waits = grid_combinations(self.settings, n, grid)
        wait_cost = np.asarray(self._wait_cost(waits), dtype=np.float64)
        # A family's bound is its first child's (the shortest last wait), rounded as ``_best``
        # rounds J so that a tie is never cut off; ties in the bound go lexicographically.
        family_bound = np.round(wait_cost[::g], 12)
        order = np.lexsort((*(waits[::g, j] for j in range(n - 2, -1, -1)), family_bound))
        root = np.stack(contours).astype(np.float32)  # s0..s_{k-1} (k, 32)
        # Level l = 0..n-2 (stroke k + l): the predicted contour of each of its g^(l+1)
        # prefixes, filled in family by family when first needed.
        known = [np.zeros(g ** (lvl + 1), dtype=bool) for lvl in range(n - 1)]
        level_contours = [np.zeros((g ** (lvl + 1), layout.N_CONTOUR), dtype=np.float32)
                          for lvl in range(n - 1)]

        def prefix_contours(lvl: int, prefixes: npt.NDArray[np.intp]) -> npt.NDArray[np.float32]:
            """(P, k + lvl, 32) contours s0..s_{k+lvl-1} that follow level-(lvl-1) prefixes.

            At lvl 0 they are the root's, whatever ``prefixes`` holds.
            """
            rows = [np.broadcast_to(root, (len(prefixes), k, layout.N_CONTOUR))]
            for up in range(lvl):
                rows.append(level_contours[up][prefixes // g ** (lvl - 1 - up)][:, None])
            return np.concatenate(rows, axis=1)

        def children(families: npt.NDArray[np.intp]) -> tuple[npt.NDArray[np.intp],
                                                               npt.NDArray[np.intp]]:
            """The children of families (each g of them, in order) and their family's row."""
            return ((families[:, None] * g + np.arange(g)).reshape(-1),
                    np.repeat(np.arange(len(families)), g))

        def waits_of(lvl: int, prefixes: npt.NDArray[np.intp]) -> FloatArray:
            """(P, lvl + 1) waits wt_k..wt_{k+lvl} of level-lvl prefixes."""
            return grid[np.stack([(prefixes // g ** (lvl - d)) % g for d in range(lvl + 1)],
                                 axis=1)]

        violations = np.full(len(waits), np.nan)
        evaluations = 0
        best = -1
        best_grain = np.zeros(0)
        sorted_bound = family_bound[order]
        start, size = 0, max(1, -(-FIRST_BATCH // g))
        while start < len(order):
            if best >= 0:
                best_cost = round(violations[best] + wait_cost[best], 12)
                if sorted_bound[start] > best_cost:
                    break  # every candidate left costs more than the best
                # Families whose bound the best does not beat must all be evaluated: at once.
                size = max(size, int(np.searchsorted(sorted_bound, best_cost, "right")) - start)
            families = order[start:start + size]
            start, size = start + size, size * 4
            for lvl in range(n - 1):  # the families' missing ancestors, level by level
                needed = np.unique(families // g ** (n - 2 - lvl))
                parents = np.unique(needed[~known[lvl][needed]] // g)
                if not len(parents):
                    continue
                prefixes, parent = children(parents)
                states = self._level(history, k + lvl, prefix_contours(lvl, parents),
                                     waits_of(lvl, prefixes), parent, None)
                level_contours[lvl][prefixes] = self.contour_from_state(states)
                known[lvl][prefixes] = True
                evaluations += len(prefixes)
            batch, parent = children(families)
            grain = self._level(history, N, prefix_contours(n - 1, families),
                                waits[batch], parent, self._grain_outputs)
            violations[batch] = self._penalty(grain, waits[batch])
            evaluations += len(batch)
            done = np.flatnonzero(~np.isnan(violations))
            candidate = int(done[self._best(waits[done], violations[done])])
            if candidate != best:
                best = candidate
                best_grain = grain[int(np.flatnonzero(batch == best)[0])]
        path = [level_contours[lvl][best // g ** (n - 1 - lvl)] for lvl in range(n - 1)]
        return waits, violations, best, best_grain, path, evaluations

    # ------------------------------------------------------------------ cost
    def _wait_cost(self, waits: FloatArray) -> float | FloatArray:
        out = self.settings.spec.wait_cost(waits)
        return float(out) if np.ndim(out) == 0 else out

    def _best(self, waits: FloatArray, violations: FloatArray) -> int:
        """Index of the exact minimum of J, ties going to the shorter waits.

        The order is lexicographic on (cost, wt_k, wt_k+1, ...).
        """
        cost = violations + self._wait_cost(waits)
        order = np.lexsort((*(waits[:, j] for j in range(waits.shape[1] - 1, -1, -1)),
                            np.round(cost, 12)))
        return int(order[0])

    def _field_a_grain(self, state: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
        """The grain sizes in field A of a (6, 21, 11) state, in ``_grain_outputs`` order."""
        return state.reshape(-1)[self._grain_outputs]

    def _final_state(self, history: History, contours: list[npt.NDArray[np.floating]],
                     waits: FloatArray) -> Callable[[], npt.NDArray[np.float32]]:
        """The plan's y_3 in full, as a function to call when it is asked for.

        It is one prediction from the plan's contours s0..s2 (measured, then predicted) and its
        waits, with the rows as they are now.
        """
        seq = np.stack([np.asarray(c, dtype=np.float32) for c in contours])[None]
        rows = decision_rows(N, self._rows(history, np.asarray(waits, dtype=np.float64)[None]))
        window = decision_contours(N, seq)
        model = self._model
        return lambda: np.asarray(model.outputs(
            model.hidden(model.encode(window), rows, np.zeros(1, dtype=np.intp)), None))[0]

    def _make_plan(self, k: int, waits: FloatArray, grain_a: npt.NDArray[np.floating],
                   final_state: Callable[[], npt.NDArray[np.float32]],
                   contours: list[npt.NDArray[np.floating]], status: str,
                   evaluations: int, penalty: float | None = None) -> Plan:
        """Build the plan of a decision from the optimizer's choice.

        Args:
            k: the decision index.
            waits: the chosen waits wt_k..wt_3.
            grain_a: the plan's predicted grain sizes in field A.
            final_state: computes the plan's y_3 in full when asked.
            contours: the predicted contours s_k..s_2 the plan's predictions were fed.
            status: what the optimizer did.
            evaluations: the network evaluations the decision made.
            penalty: the violation term the optimizer ranked the plan by (``_penalty``;
                default: computed on ``grain_a``).
        """
        grain = np.asarray(grain_a, dtype=np.float64)[None]
        if penalty is None:
            penalty = float(self._penalty(grain, waits[None])[0])
        violations = float(np.count_nonzero(grain > self._limits(waits[None])[0]))
        wait_cost = float(self._wait_cost(waits))
        return Plan(stroke_index=k, wait_times_s=[float(w) for w in waits],
                    predicted_contours_c=contours,
                    cost=penalty + wait_cost, violations=violations, wait_cost=wait_cost,
                    max_grain_size_um=float(np.max(grain_a)),
                    solve_time_ms=0.0, optimizer=self.settings.optimizer, status=status,
                    evaluations=evaluations, final_state=final_state)

    # ------------------------------------------------------------------ optimizers
    def _optimize(self, history: History, contours: list[npt.NDArray[np.float32]]) -> Plan:
        if self.settings.optimizer == "grid":
            return self._grid(history, contours)
        return self._annealing(history, contours)

    def _grid(self, history: History, contours: list[npt.NDArray[np.float32]]) -> Plan:
        candidates = len(self._grid_waits) ** (N - history.k + 1)
        if self.settings.grid_pruning and candidates >= BOUNDED_MIN_CANDIDATES:
            waits, violations, best, grain_a, path, evaluations = self._bounded_tree(
                history, contours)
            evaluated = int(np.count_nonzero(~np.isnan(violations)))
            status = f"optimal over {len(waits)} grid candidates"
            if evaluated < len(waits):
                status += f" ({evaluated} evaluated, the rest bounded by their wait cost)"
        else:
            waits, violations, best, grain_a, path = self._rollout_tree(history, contours)
            evaluations = sum(len(self._grid_waits) ** (j + 1) for j in range(waits.shape[1]))
            status = f"optimal over {len(waits)} grid candidates"
        final_state = self._final_state(history, [*contours, *path], waits[best])
        return self._make_plan(history.k, waits[best], grain_a, final_state, path, status,
                               evaluations, float(violations[best]))

    def _annealing(self, history: History, contours: list[npt.NDArray[np.float32]]) -> Plan:
        s = self.settings
        n = N - history.k + 1
        grid = self._grid_waits
        cache: dict[tuple[float, ...], float] = {}  # grid point -> cost
        violations: dict[tuple[float, ...], float] = {}
        calls = 0

        def objective(x: FloatArray) -> float:
            nonlocal calls
            calls += 1
            key = tuple(float(grid[np.argmin(np.abs(grid - v))]) for v in x)  # s.snap
            if key not in cache:
                grain, _ = self._rollout(history, contours, np.array([key]),
                                         self._grain_outputs)
                violations[key] = float(self._penalty(grain, np.array([key]))[0])
                cache[key] = violations[key] + float(self._wait_cost(np.array(key)))
            return cache[key]

        result = dual_annealing(objective, bounds=[s.wait_bounds_s] * n, maxiter=s.maxiter,
                                maxfun=s.maxfun, initial_temp=s.initial_temp, visit=s.visit,
                                accept=s.accept, seed=s.seed)
        best = min(cache, key=lambda key: (round(cache[key], 12), key))
        grain, predicted = self._rollout(history, contours, np.array([best]),
                                         self._grain_outputs)
        path = [p[0] for p in predicted]
        final_state = self._final_state(history, [*contours, *path], np.array(best))
        return self._make_plan(history.k, np.array(best), grain[0], final_state, path,
                               f"dual annealing: {result.message} ({calls} calls, "
                               f"{len(cache)} distinct grid points)", len(cache),
                               violations[best])


def grid_combinations(settings: MPCSettings, n: int, grid: FloatArray | None = None
                      ) -> FloatArray:
    """All n-tuples of grid waits (M, n), in itertools.product order (wt_k the slowest digit).

    Args:
        settings: the controller settings whose wait grid is used.
        n: the number of remaining waits.
        grid: ``settings.grid`` already computed, to save recomputing it.
    """
    values = settings.grid if grid is None else grid
    return np.array(list(itertools.product(values, repeat=n)), dtype=np.float64).reshape(-1, n)
