"""The paper's three reference cases and the restore grid, evaluated on the plant's own fields.

The calibration of the [A] constants (docs/calibration.md) is judged by these cases:

1. oven 1200 C, transport 10 s, waits 10/10/10 s: the part spec holds in field A;
2. oven 1180 C, transport 10 s, waits 30/10/10 s (a long first wait): the spec is violated;
3. from case 2's state after wait 1, some (wt2, wt3) on the controller's 5 s grid restore it
   (ideally with the safety margin: max grain in A <= limit - margin).

Branches share their prefix (``PlantState.copy``: a branch is bit-identical to a fresh run), so
the 12 x 12 restore grid costs 12 third strokes and 144 last waits, not 144 cycles. Plain
Python, no plotting; reused by the controller's tests.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout
from deepforge_ros.spec import PartSpec
from sim_plant.process import Plant, PlantState, Strategy

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

UPSETTING_TIME_S = 0.1
CASE_1 = Strategy(1200.0, 10.0, (UPSETTING_TIME_S,) * 3, (10.0, 10.0, 10.0))
CASE_2 = Strategy(1180.0, 10.0, (UPSETTING_TIME_S,) * 3, (30.0, 10.0, 10.0))
WAIT_GRID_S: FloatArray = np.arange(5.0, 60.0 + 1e-9, 5.0)  # the controller's 5 s grid


@dataclass(frozen=True)
class CaseOutcome:
    """One cycle judged against the part spec on field A.

    Attributes:
        strategy: the process parameters.
        max_grain_a_um: the largest final grain size in field A.
        worst_node: (row, col) of that node.
        met: no node of A above the limit; met_with_margin: none above limit - margin.
        min_temperature_a_c: the coldest temperature of A at the ends of the three waits.
        below_ar3_a: nodes of A flagged below Ar3 by the end of the cycle.
        final_state: (6, 21, 11) fields after wait 3.
    """

    strategy: Strategy
    max_grain_a_um: float
    worst_node: tuple[int, int]
    met: bool
    met_with_margin: bool
    min_temperature_a_c: float
    below_ar3_a: int
    final_state: FloatArray


def judge(strategy: Strategy, states: FloatArray, below_ar3: BoolArray,
          spec: PartSpec) -> CaseOutcome:
    """Judge a cycle from its (3, 6, 21, 11) states and (3, 21, 11) Ar3 flags."""
    final = states[-1]
    grain = np.where(spec.mask, final[layout.GRAIN_SIZE], -np.inf)
    row, col = np.unravel_index(int(np.argmax(grain)), grain.shape)
    limit = spec.grain_size_limit_um
    worst = float(grain[row, col])
    return CaseOutcome(
        strategy=strategy, max_grain_a_um=worst, worst_node=(int(row), int(col)),
        met=worst <= limit, met_with_margin=worst <= limit - spec.safety_margin_um,
        min_temperature_a_c=float(states[:, layout.TEMPERATURE][:, spec.mask].min()),
        below_ar3_a=int(np.count_nonzero(below_ar3[-1] & spec.mask)),
        final_state=final.copy())


def _state_outcome(state: PlantState, strategy: Strategy, spec: PartSpec) -> CaseOutcome:
    return judge(strategy, np.array(state.states), np.array(state.below_ar3), spec)


def after_first_wait(plant: Plant, strategy: Strategy = CASE_2) -> PlantState:
    """The state of ``strategy`` after stroke 1 and wait 1: the prefix the controller sees."""
    state = plant.start(strategy.oven_temperature_c, strategy.transport_time_s)
    plant.stroke(state, strategy.upsetting_times_s[0])
    plant.wait(state, strategy.wait_times_s[0])
    return state


def _branches(plant: Plant, prefix: PlantState, strategy: Strategy,
              pairs: Iterable[tuple[float, float]]) -> dict[tuple[float, float], PlantState]:
    """Finish the cycle for each (wt2, wt3) from a state after wait 1.

    Strokes 2 and 3 are computed once per distinct prefix.
    """
    up2, up3 = strategy.upsetting_times_s[1], strategy.upsetting_times_s[2]
    after_stroke_2 = prefix.copy()
    plant.stroke(after_stroke_2, up2)
    by_wt2: dict[float, list[float]] = {}
    for wt2, wt3 in pairs:
        by_wt2.setdefault(float(wt2), []).append(float(wt3))
    out: dict[tuple[float, float], PlantState] = {}
    for wt2, wt3s in by_wt2.items():
        after_stroke_3 = after_stroke_2.copy()
        plant.wait(after_stroke_3, wt2)
        plant.stroke(after_stroke_3, up3)
        for wt3 in wt3s:
            final = after_stroke_3.copy()
            plant.wait(final, wt3)
            out[(wt2, wt3)] = final
    return out


def restore_outcomes(plant: Plant, spec: PartSpec, pairs: Iterable[tuple[float, float]],
                     strategy: Strategy = CASE_2,
                     prefix: PlantState | None = None) -> dict[tuple[float, float], CaseOutcome]:
    """Case 3 for given (wt2, wt3) pairs: ``strategy`` with its first wait, then these waits."""
    prefix = after_first_wait(plant, strategy) if prefix is None else prefix
    finals = _branches(plant, prefix, strategy, pairs)
    return {pair: _state_outcome(state, strategy.with_waits(
        (strategy.wait_times_s[0], pair[0], pair[1])), spec) for pair, state in finals.items()}


@dataclass(frozen=True)
class RestoreGrid:
    """The final fields of case 2's continuation over a (wt2, wt3) grid.

    Attributes:
        waits_s: the grid values, shared by wt2 (axis 0) and wt3 (axis 1).
        states: (n, n, 3, 6, 21, 11) y1..y3 of each branch.
        below_ar3: (n, n, 3, 21, 11) the plant's Ar3 flags of each branch.
    """

    waits_s: FloatArray
    states: FloatArray
    below_ar3: BoolArray

    def max_grain_a_um(self, spec: PartSpec) -> FloatArray:
        """(n, n) largest final grain size in field A."""
        return np.asarray(self.states[:, :, -1, layout.GRAIN_SIZE][:, :, spec.mask].max(axis=-1))

    def min_temperature_a_c(self, spec: PartSpec) -> FloatArray:
        """(n, n) coldest temperature of field A at the ends of the waits."""
        temps = self.states[:, :, :, layout.TEMPERATURE][..., spec.mask]
        return np.asarray(temps.min(axis=(-2, -1)))

    def restoring(self, spec: PartSpec, margin: bool = False) -> BoolArray:
        """(n, n) pairs that meet the spec (against limit - margin if ``margin``)."""
        limit = spec.grain_size_limit_um - (spec.safety_margin_um if margin else 0.0)
        return self.max_grain_a_um(spec) <= limit


def restore_states(plant: Plant, waits_s: Sequence[float] | FloatArray = WAIT_GRID_S,
                   strategy: Strategy = CASE_2,
                   prefix: PlantState | None = None) -> RestoreGrid:
    """Every (wt2, wt3) in waits_s x waits_s after ``strategy``'s first wait (prefix shared)."""
    waits = np.asarray(waits_s, dtype=np.float64)
    prefix = after_first_wait(plant, strategy) if prefix is None else prefix
    pairs = [(float(a), float(b)) for a in waits for b in waits]
    finals = _branches(plant, prefix, strategy, pairs)
    n = len(waits)
    states = np.array([finals[p].states for p in pairs]).reshape(n, n, *np.shape(
        finals[pairs[0]].states))
    flags = np.array([finals[p].below_ar3 for p in pairs]).reshape(n, n, layout.N_STROKES,
                                                                   layout.N_ROWS, layout.N_COLS)
    return RestoreGrid(waits_s=waits, states=states, below_ar3=flags)


def restore_grid(plant: Plant, spec: PartSpec, waits_s: Sequence[float] | FloatArray = WAIT_GRID_S,
                 strategy: Strategy = CASE_2) -> FloatArray:
    """(n, n) max grain in field A per (wt2 row, wt3 column) after ``strategy``'s first wait."""
    return restore_states(plant, waits_s, strategy).max_grain_a_um(spec)


def paper_cases(plant: Plant, spec: PartSpec,
                restore_pairs: Iterable[tuple[float, float]] = ()) -> dict[str, CaseOutcome]:
    """Judge the paper's cases 1 and 2, and case 3 at the given (wt2, wt3) pairs.

    Case 3 shares case 2's prefix up to wait 1.

    Returns:
        The outcomes under the keys "case_1", "case_2" and "case_3_<wt2>_<wt3>".
    """
    out = {"case_1": plant_outcome(plant, CASE_1, spec)}
    prefix = after_first_wait(plant, CASE_2)
    pairs = [(float(CASE_2.wait_times_s[1]), float(CASE_2.wait_times_s[2]))]
    pairs += [(float(a), float(b)) for a, b in restore_pairs]
    branches = restore_outcomes(plant, spec, pairs, CASE_2, prefix)
    out["case_2"] = branches[pairs[0]]
    for wt2, wt3 in pairs[1:]:
        out[f"case_3_{wt2:g}_{wt3:g}"] = branches[(wt2, wt3)]
    return out


def plant_outcome(plant: Plant, strategy: Strategy, spec: PartSpec) -> CaseOutcome:
    """One full cycle judged on field A."""
    result = plant.simulate(strategy)
    return judge(strategy, result.states, result.below_ar3, spec)


def random_strategies(n: int, seed: int = 0) -> list[Strategy]:
    """Draw ``n`` strategies uniformly from the paper's Table 1 ranges (seeded)."""
    rng = np.random.default_rng(seed)

    def draw(r: layout.ParameterRange, size: int | None = None) -> FloatArray:
        return np.asarray(rng.uniform(r.low, r.high, size))

    return [Strategy(float(draw(layout.OVEN_TEMPERATURE_C)), float(draw(layout.TRANSPORT_TIME_S)),
                     tuple(float(v) for v in draw(layout.UPSETTING_TIME_S, 3)),  # type: ignore[arg-type]
                     tuple(float(v) for v in draw(layout.WAIT_TIME_S, 3)))  # type: ignore[arg-type]
            for _ in range(n)]


__all__ = [
    "CASE_1",
    "CASE_2",
    "WAIT_GRID_S",
    "CaseOutcome",
    "RestoreGrid",
    "after_first_wait",
    "judge",
    "paper_cases",
    "plant_outcome",
    "random_strategies",
    "restore_grid",
    "restore_outcomes",
    "restore_states",
]
