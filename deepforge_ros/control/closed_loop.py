"""Closed-loop runs of the wait-time controller on the FE plant (library level, no ROS).

The loop of one workpiece: the plant forges; after the transport and after every wait the
synthetic IR camera renders a frame of the plant's true surface and the camera-side extractor
turns it into a contour (a lost frame is ``None``); before stroke k the controller decides
wt_k. The part is judged on the plant's true final grain-size field, never on the model.

Controllers:
- ``mpc``: ``WaitTimeMPC`` on the soft sensor (shrinking horizon, applies the first wait).
- ``open-loop``: the nominal recipe (10 s waits), blind to disturbances.
- ``oracle``: the exhaustive grid search with the FE plant itself as the model, from the true
  state at its first free decision (branching copies of the plant state; each first-level
  branch is one task). With a perfect model the open-loop optimum from that state is the
  closed-loop optimum, so one search per workpiece suffices.

Suites and the oracle run on Dask distributed when given a client (``deepforge_ros.parallel``):
a scenario under one controller is one task, an oracle run is a root task (the true state at
the decision), one task per first-level branch and a final task that applies the best plan.
Every task is deterministic, so a suite's results are bit-identical whatever the number of
workers. Without a client everything runs in this process, one after the other.

A production run (``run_production``) forges a sequence of nominal parts from dies preheated below
their production temperature, each part's dies the previous part's after handling, under each
controller with its own die history: the die drift is the disturbance.

A disturbance scenario may force the first wait (a late transport of the part to the press or a
stalled handling robot: the press waits whatever the controller says), cool the oven, lengthen
the transport and add IR noise.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import pickle
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout
from deepforge_ros.control.correction import (
    GrainCorrection,
    Measurement,
    MeasurementError,
    all_nodes,
    measurement_of,
)
from deepforge_ros.control.mpc import History, MPCSettings, Plan, Predictor, WaitTimeMPC
from deepforge_ros.ir import ContourExtractionError, ContourExtractionSettings, extract_contour
from deepforge_ros.spec import PartSpec
from sim_plant.scenarios import (  # noqa: F401  (the suites' names, re-exported)
    NOMINAL_CASE,
    PAPER_CASE,
    PRODUCTION_RUNS,
    SUITES,
    ProductionRun,
    Scenario,
    commissioning_parts,
    disturbed_suite,
)
from sim_plant.variation import PlantVariation

CONTROLLERS = ("mpc", "open-loop", "oracle")
NOMINAL_WAIT_S = 10.0


@dataclass
class Decision:
    """One decision of a closed-loop run: the plan, the wait applied and how it was made."""

    stroke_index: int
    planned_waits_s: list[float]
    applied_wait_s: float
    forced: bool
    solve_time_ms: float
    fallback: bool
    status: str
    predicted_max_grain_um: float
    limit_um: float = math.nan  # the predicted largest grain in A the plan was held to
    alarm: str = ""  # the soft sensor's mismatch alarm the plan saw


@dataclass
class ScenarioResult:
    """One scenario under one controller, judged on the plant's true final field."""

    scenario: Scenario
    controller: str
    waits_s: list[float]
    decisions: list[Decision]
    spec_met: bool
    violating_nodes: int
    max_grain_a_um: float
    predicted_max_grain_a_um: float
    final_grain_um: npt.NDArray[np.float64] = field(repr=False)
    contour_errors_k: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    contours_c: list[npt.NDArray[np.float64] | None] = field(default_factory=list, repr=False)
    die_thermocouple_c: list[float] = field(default_factory=list)  # s0..s3 (C)
    dies: Any = field(default=None, repr=False)  # the dies when the part leaves the press
    sensor: dict[str, Any] | None = None  # ``sensor_view``: the soft sensor's bound and alarm
    # The MPC's last prediction of the final grain-size field (21, 11), None without one: what
    # a measurement of the part is compared with (``GrainCorrection.record_prediction``).
    predicted_grain_um: npt.NDArray[np.float64] | None = field(default=None, repr=False)

    @property
    def total_wait_s(self) -> float:
        """The sum of the three applied waits (s)."""
        return float(sum(self.waits_s))

    def summary(self) -> dict[str, Any]:
        """JSON-ready row of a suite report (the final grain field and contours left out)."""
        return {
            "scenario": asdict(self.scenario), "controller": self.controller,
            "waits_s": self.waits_s, "total_wait_s": self.total_wait_s,
            "spec_met": self.spec_met, "violating_nodes": self.violating_nodes,
            "max_grain_a_um": self.max_grain_a_um,
            "predicted_max_grain_a_um": self.predicted_max_grain_a_um,
            "decision_ms": [d.solve_time_ms for d in self.decisions],
            "fallbacks": sum(d.fallback for d in self.decisions),
            "limits_um": [d.limit_um for d in self.decisions],
            "alarms": [d.alarm for d in self.decisions if d.alarm],
            "contour_mae_k": self.contour_errors_k, "wall_s": self.wall_s,
            "die_thermocouple_c": self.die_thermocouple_c,
            "sensor": self.sensor,
        }


def sensor_view(predictor: Any, scenario: Scenario, contours: list[Any],
                waits: list[float]) -> dict[str, Any] | None:
    """What a soft sensor with uncertainty says of a finished part, as the graph computes it.

    The estimator's rules (``graph.estimator``): y_k is estimated when s_(k-1) is valid, and
    each measured s_k (k = 1, 2: s3 comes after the last decision) is checked against the
    prediction made with y_k. Returns None for a sensor without uncertainty.

    Returns:
        ``grain_a_estimate_um`` / ``grain_a_upper_um`` (the largest grain size in field A as
        estimated with y3 and its calibrated bound; None if y3 was not estimated),
        ``level``, ``consistency`` and ``thresholds`` per check, and ``alarm``.
    """
    if not getattr(predictor, "has_uncertainty", False):
        return None
    from deepforge_ros.model.inference import decision_inputs
    from sim_plant.process import Strategy

    rows = Strategy(scenario.oven_temperature_c, scenario.transport_time_s,
                    scenario.upsetting_times_s, tuple(waits)).rows()  # type: ignore[arg-type]
    view: dict[str, Any] = {"grain_a_estimate_um": None, "grain_a_upper_um": None,
                            "level": getattr(predictor, "level", None), "consistency": [],
                            "thresholds": [], "alarm": False}
    for k in range(1, layout.N_STROKES + 1):
        if k > len(contours) or contours[k - 1] is None:
            break
        c, r = decision_inputs(k, contours[:k], rows)
        estimate = predictor.estimate(c[None], r[None])
        if k < len(contours) and contours[k] is not None:
            statistic = predictor.consistency(contours[k], estimate)
            threshold = predictor.alarm_threshold(k)
            view["consistency"].append(statistic)
            view["thresholds"].append(threshold)
            view["alarm"] = view["alarm"] or bool(statistic > threshold)
        if k == layout.N_STROKES and estimate.bounds is not None:
            mask = predictor.calibration.field_a_mask
            view["grain_a_estimate_um"] = float(
                estimate.states[0, layout.GRAIN_SIZE][mask].max())
            view["grain_a_upper_um"] = float(estimate.bounds.grain_a_upper_um[0])
    return view


def _camera(scenario: Scenario, press: PlantVariation | None = None) -> Any:
    """The scenario's camera: its noise, and the press's true and assumed emissivities."""
    from sim_plant.camera import IRCamera
    from sim_plant.variation import NOMINAL

    return IRCamera((press or NOMINAL).camera_settings(scenario.ir_noise_k), seed=scenario.seed)


def measure_contour(camera: Any, plant: Any, state: Any,
                    settings: ContourExtractionSettings | None = None
                    ) -> npt.NDArray[np.float64] | None:
    """Render the plant's true surface through the camera and extract the frame's contour.

    Returns:
        The extracted contour (C), or None when the extractor refuses the frame (a lost
        frame).
    """
    image = camera.render_plant(plant.mesh, state.coords, state.temperature_c)
    try:
        contour, _quality = extract_contour(image, settings)
    except ContourExtractionError:
        return None
    return contour


class ClosedLoop:
    """Runs scenarios with one plant, one soft sensor and one controller setting.

    Args:
        predictor: the soft sensor of the ``mpc`` controller (None: no ``mpc`` runs).
        mpc_settings: the controller's settings (its spec and wait grid also rule the oracle).
        plant: the FE plant (default: ``Plant()``).
        client: a ``dask.distributed.Client``: the oracle's first-level branches run on its
            cluster (default: in this process).
        press: a press other than the nominal plant (``sim_plant.variation``): the plant, its
            dies at oven exit and the camera's emissivities are the press's (``plant`` must
            then be None).
        correction: the MPC's run-to-run correction (default: the prior). ``run`` only reads
            it; ``commission`` and ``run_production`` update it from measured parts.
    """

    def __init__(self, predictor: Predictor | None, mpc_settings: MPCSettings,
                 plant: Any = None, client: Any = None,
                 press: PlantVariation | None = None,
                 correction: GrainCorrection | None = None) -> None:
        from sim_plant.process import Plant

        self.press = press
        self.default_dies: Any = None
        if press is not None:
            if plant is not None:
                raise ValueError("give a plant or a press, not both")
            from sim_plant.dataset import press_plant
            from sim_plant.material import DEFAULT_MATERIAL
            from sim_plant.process import PlantSettings

            plant, self.default_dies = press_plant(press, PlantSettings(), DEFAULT_MATERIAL)
        self.plant = plant or Plant()
        self.predictor = predictor
        self.settings = mpc_settings
        self.spec: PartSpec = mpc_settings.spec
        self.mpc = (WaitTimeMPC(predictor, mpc_settings, correction=correction)
                    if predictor is not None else None)
        self.client = client

    @property
    def correction(self) -> GrainCorrection | None:
        """The MPC's run-to-run correction (None without an MPC)."""
        return self.mpc.correction if self.mpc is not None else None

    def run(self, scenario: Scenario, controller: str,
            oracle_waits: list[float] | None = None, dies: Any = None) -> ScenarioResult:
        """One workpiece under one controller, judged on the plant.

        Args:
            scenario: the disturbed workpiece.
            controller: one of ``CONTROLLERS``.
            oracle_waits: for ``oracle``, its plan from the first free decision when it was
                searched already (``oracle_choose``); default: searched here.
            dies: the die state when the billet leaves the oven (``sim_plant.dies.DieState``,
                not changed); None: the dies in steady production (a press's: its own).
        """
        if controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
        clock = time.perf_counter()
        plant = self.plant
        camera = _camera(scenario, self.press)
        state = plant.start(scenario.oven_temperature_c, scenario.transport_time_s,
                            dies if dies is not None else self.default_dies)
        contours: list[npt.NDArray[np.float64] | None] = [measure_contour(camera, plant, state)]
        errors = [_mae(contours[0], state.observed_contours_c[0])]
        waits: list[float] = []
        decisions: list[Decision] = []
        oracle_plan: list[float] | None = None
        predicted_max = math.nan
        last_plan: Plan | None = None
        for k in range(1, layout.N_STROKES + 1):
            forced = k == 1 and scenario.forced_first_wait_s is not None
            plan: Plan | None = None
            t0 = time.perf_counter()
            if controller == "mpc":
                assert self.mpc is not None, "the mpc controller needs a predictor"
                plan = self.mpc.plan(History(list(contours), list(waits),
                                             scenario.transport_time_s, scenario.name))
                planned = plan.wait_times_s
            elif controller == "open-loop":
                planned = [NOMINAL_WAIT_S] * (layout.N_STROKES - k + 1)
            else:
                if oracle_plan is None and not forced:
                    oracle_plan = (oracle_waits if oracle_waits is not None
                                   else self.oracle_plan(state, scenario, waits))
                remaining = layout.N_STROKES - k + 1
                planned = (oracle_plan[-remaining:] if oracle_plan is not None
                           else [NOMINAL_WAIT_S] * remaining)
            solve_ms = (time.perf_counter() - t0) * 1000.0
            applied = float(scenario.forced_first_wait_s) if forced else planned[0]  # type: ignore[arg-type]
            if plan is not None:
                predicted_max = plan.max_grain_size_um
                last_plan = plan
            decisions.append(Decision(k, list(planned), applied, forced, solve_ms,
                                      bool(plan.fallback) if plan else False,
                                      plan.status if plan else controller, predicted_max,
                                      plan.limit_um if plan else math.nan,
                                      plan.alarm if plan else ""))
            plant.stroke(state, scenario.upsetting_times_s[k - 1])
            plant.wait(state, applied)
            waits.append(applied)
            if k < layout.N_STROKES:
                contours.append(measure_contour(camera, plant, state))
                errors.append(_mae(contours[-1], state.observed_contours_c[-1]))
        final = state.states[-1][layout.GRAIN_SIZE]
        sensor = (sensor_view(self.predictor, scenario, contours, waits)
                  if self.predictor is not None else None)
        predicted_grain = None
        if (last_plan is not None and not last_plan.fallback
                and last_plan.stroke_index == layout.N_STROKES
                and last_plan.predicted_final is not None):
            predicted_grain = np.asarray(last_plan.predicted_final[layout.GRAIN_SIZE],
                                         dtype=np.float64)
        return ScenarioResult(
            scenario=scenario, controller=controller, waits_s=waits, decisions=decisions,
            spec_met=self.spec.met(final), violating_nodes=self.spec.violations(final),
            max_grain_a_um=float(final[self.spec.mask].max()),
            predicted_max_grain_a_um=predicted_max, final_grain_um=np.asarray(final),
            contour_errors_k=errors, wall_s=time.perf_counter() - clock, contours_c=contours,
            die_thermocouple_c=[float(t) for t in state.die_thermocouple_c],
            dies=None if state.dies is None else state.dies.copy(), sensor=sensor,
            predicted_grain_um=predicted_grain)

    # ------------------------------------------------------------------ oracle
    def oracle_plan(self, state: Any, scenario: Scenario, waits_done: list[float]) -> list[float]:
        """Search the remaining waits exhaustively on the grid, on the FE plant from ``state``.

        ``state`` is before stroke len(waits_done) + 1; the cost is the true violations plus
        k_w * the normalized waits.
        """
        k = len(waits_done) + 1
        stroked = state.copy()
        self.plant.stroke(stroked, scenario.upsetting_times_s[k - 1])  # shared by all branches
        grid = [float(w) for w in self.settings.grid]
        if self.client is None:
            results = [expand_branch(self.plant, stroked.copy(), scenario.upsetting_times_s, k,
                                     w, grid) for w in grid]
        else:
            from deepforge_ros.parallel import Task, run_tasks

            settings, material = self.plant.settings, self.plant.material
            tag = _token((scenario, k, grid, settings, material, stroked))
            tasks = [Task(f"oracle-branch-{tag}-{i:02d}", _oracle_branch_task,
                          (settings, material, stroked, scenario.upsetting_times_s, k, w, grid))
                     for i, w in enumerate(grid)]
            by_key: dict[str, Any] = {}
            run_tasks(self.client, tasks, lambda t, r: by_key.__setitem__(t.key, r))
            results = [by_key[t.key] for t in tasks]  # grid order, whatever finished first
        return self.oracle_choose(results)

    def oracle_root(self, scenario: Scenario) -> tuple[Any, int]:
        """The true state at the oracle's first free decision k, after stroke k, and k.

        All its branches share this state; it is reached by the same plant steps ``run`` takes
        up to that decision.
        """
        plant = self.plant
        state = plant.start(scenario.oven_temperature_c, scenario.transport_time_s,
                            self.default_dies)
        k = 1
        if scenario.forced_first_wait_s is not None:
            plant.stroke(state, scenario.upsetting_times_s[0])
            plant.wait(state, float(scenario.forced_first_wait_s))
            k = 2
        plant.stroke(state, scenario.upsetting_times_s[k - 1])
        return state, k

    def oracle_choose(self, branches: list[list[tuple[tuple[float, ...], Any]]]) -> list[float]:
        """The best plan of all branches' (waits, final grain) candidates.

        Ties go to the shorter waits, so the choice is independent of the order the branches
        finished in.
        """
        candidates = [c for branch in branches for c in branch]
        best = min(candidates, key=lambda c: (
            round(self.spec.violations(c[1]) + float(self.spec.wait_cost(c[0])), 12), c[0]))
        return list(best[0])


def expand_branch(plant: Any, state: Any, upsetting: tuple[float, ...], k: int,
                  first_wait: float, grid: list[float]
                  ) -> list[tuple[tuple[float, ...], Any]]:
    """Simulate all continuations of one first free wait, from ``state`` after stroke k.

    Returns:
        (waits, final grain) of each continuation.
    """
    plant.wait(state, first_wait)
    out: list[tuple[tuple[float, ...], Any]] = []

    def expand(s: Any, j: int, prefix: tuple[float, ...]) -> None:
        if j > layout.N_STROKES:
            out.append((prefix, s.states[-1][layout.GRAIN_SIZE].copy()))
            return
        plant.stroke(s, upsetting[j - 1])
        for w in grid:
            branch = s.copy()
            plant.wait(branch, float(w))
            expand(branch, j + 1, (*prefix, float(w)))

    expand(state, k + 1, (first_wait,))
    return out


def _token(obj: Any) -> str:
    """A content hash, for task keys (equal inputs, equal key: results are reused)."""
    return hashlib.sha256(pickle.dumps(obj)).hexdigest()[:16]


# ------------------------------------------------------------------ tasks (run on the workers)
@dataclass(frozen=True)
class LoopRecipe:
    """What a worker needs to rebuild a ``ClosedLoop``.

    A soft sensor is not picklable: it is loaded again from its checkpoint file, which every
    worker must be able to read.
    """

    checkpoint: str | None
    num_threads: int | None
    predictor: Any
    mpc_settings: MPCSettings
    plant_settings: Any
    material: Any
    press: PlantVariation | None = None
    correction: GrainCorrection | None = None

    @classmethod
    def of(cls, loop: ClosedLoop) -> LoopRecipe:
        """The recipe of a loop: its soft sensor's checkpoint path, or the predictor itself."""
        predictor = loop.predictor
        checkpoint = getattr(getattr(predictor, "checkpoint", None), "path", None)
        if checkpoint is not None:  # a SoftSensor: rebuilt from its file
            return cls(str(checkpoint), getattr(predictor, "num_threads", 1), None,
                       loop.settings, loop.plant.settings, loop.plant.material, loop.press,
                       loop.correction)
        return cls(None, None, predictor, loop.settings, loop.plant.settings,
                   loop.plant.material, loop.press, loop.correction)

    def build(self) -> ClosedLoop:
        """Rebuild the loop on a worker (the soft sensor loaded from its checkpoint)."""
        from sim_plant.process import Plant

        predictor = self.predictor
        if self.checkpoint is not None:
            from deepforge_ros.model.inference import SoftSensor

            predictor = SoftSensor.load(self.checkpoint, num_threads=self.num_threads)
        correction = copy.deepcopy(self.correction)
        if self.press is not None:
            return ClosedLoop(predictor, self.mpc_settings, press=self.press,
                              correction=correction)
        return ClosedLoop(predictor, self.mpc_settings, Plant(self.plant_settings, self.material),
                          correction=correction)


def _worker_loop(token: str, recipe: LoopRecipe) -> ClosedLoop:
    from deepforge_ros.parallel import worker_cached

    return worker_cached(("closed-loop", token), recipe.build)


def _scenario_task(token: str, recipe: LoopRecipe, scenario: Scenario,
                   controller: str) -> ScenarioResult:
    return _worker_loop(token, recipe).run(scenario, controller)


def _oracle_root_task(token: str, recipe: LoopRecipe, scenario: Scenario) -> tuple[Any, int]:
    return _worker_loop(token, recipe).oracle_root(scenario)


def _oracle_root_branch_task(token: str, recipe: LoopRecipe, root: tuple[Any, int],
                             scenario: Scenario, first_wait: float
                             ) -> list[tuple[tuple[float, ...], Any]]:
    loop = _worker_loop(token, recipe)
    state, k = root
    grid = [float(w) for w in loop.settings.grid]
    return expand_branch(loop.plant, state.copy(), scenario.upsetting_times_s, k, first_wait,
                         grid)


def _oracle_finish_task(token: str, recipe: LoopRecipe, scenario: Scenario,
                        branches: list[list[tuple[tuple[float, ...], Any]]]) -> ScenarioResult:
    loop = _worker_loop(token, recipe)
    return loop.run(scenario, "oracle", oracle_waits=loop.oracle_choose(branches))


def _oracle_branch_task(settings: Any, material: Any, state: Any, upsetting: tuple[float, ...],
                        k: int, first_wait: float, grid: list[float]
                        ) -> list[tuple[tuple[float, ...], Any]]:
    from deepforge_ros.parallel import worker_cached
    from sim_plant.process import Plant

    plant = worker_cached(("oracle-plant", settings, material), lambda: Plant(settings, material))
    return expand_branch(plant, state.copy(), upsetting, k, first_wait, grid)


def _mae(measured: npt.NDArray[np.float64] | None, true: npt.NDArray[np.float64]) -> float:
    return math.nan if measured is None else float(np.mean(np.abs(measured - true)))


def run_suite(loop: ClosedLoop, scenarios: list[Scenario], controllers: list[str],
              client: Any = None, progress: bool = False) -> dict[str, Any]:
    """Every scenario under every controller, with the suite's aggregate figures.

    Args:
        loop: the plant, soft sensor and controller settings.
        scenarios: the scenarios to run.
        controllers: the controllers to run each scenario under (of ``CONTROLLERS``).
        client: a ``dask.distributed.Client``: every run (and every oracle branch) is a task on
            its cluster; default: one after the other in this process.
        progress: a progress bar over the finished runs (with a client).
    """
    if client is None:
        results: dict[str, list[ScenarioResult]] = {c: [] for c in controllers}
        for scenario, controller in itertools.product(scenarios, controllers):
            results[controller].append(loop.run(scenario, controller))
    else:
        results = _run_distributed(loop, scenarios, controllers, client, progress)
    report: dict[str, Any] = {"scenarios": len(scenarios), "controllers": {}}
    for controller, rows in results.items():
        report["controllers"][controller] = {
            "spec_met": sum(r.spec_met for r in rows),
            "spec_met_rate": sum(r.spec_met for r in rows) / len(rows),
            "mean_total_wait_s": float(np.mean([r.total_wait_s for r in rows])),
            "results": [r.summary() for r in rows],
        }
    if {"mpc", "oracle"} <= set(results):
        feasible = [i for i, r in enumerate(results["oracle"]) if r.spec_met]
        mpc_ok = [i for i in feasible if results["mpc"][i].spec_met]
        report["oracle_feasible"] = len(feasible)
        report["mpc_met_where_oracle_can"] = len(mpc_ok)
        report["mpc_met_rate_where_oracle_can"] = (len(mpc_ok) / len(feasible)
                                                   if feasible else math.nan)
        both = [i for i in feasible if results["mpc"][i].spec_met]
        if both:
            mpc_wait = np.mean([results["mpc"][i].total_wait_s for i in both])
            oracle_wait = np.mean([results["oracle"][i].total_wait_s for i in both])
            report["mpc_vs_oracle_mean_total_wait"] = float(mpc_wait / oracle_wait)
    report["_results"] = results
    return report


def _run_distributed(loop: ClosedLoop, scenarios: list[Scenario], controllers: list[str],
                     client: Any, progress: bool) -> dict[str, list[ScenarioResult]]:
    """The suite as a graph of deterministic tasks; results in suite order."""
    from deepforge_ros.parallel import DEFAULT_RETRIES, Task, run_tasks

    recipe = LoopRecipe.of(loop)
    token = _token(recipe)
    grid = [float(w) for w in loop.settings.grid]
    final: list[Task] = []
    held: list[Any] = []  # intermediate futures: kept so that a lost result is recomputed

    def submit(key: str, function: Callable[..., Any], *args: Any) -> Any:
        return client.submit(function, *args, key=key, pure=False, retries=DEFAULT_RETRIES)

    for (i, scenario), controller in itertools.product(enumerate(scenarios), controllers):
        key = f"closed-loop-{token}-{i:04d}-{controller}"
        if controller != "oracle":
            final.append(Task(key, _scenario_task, (token, recipe, scenario, controller)))
            continue
        root = submit(f"{key}-root", _oracle_root_task, token, recipe, scenario)
        branches = [submit(f"{key}-branch-{j:02d}", _oracle_root_branch_task, token, recipe,
                           root, scenario, w) for j, w in enumerate(grid)]
        held += [root, *branches]
        final.append(Task(key, _oracle_finish_task, (token, recipe, scenario, branches)))
    done: dict[str, ScenarioResult] = {}
    run_tasks(client, final, lambda t, r: done.__setitem__(t.key, r), progress=progress,
            desc="closed-loop", unit="run")
    del held
    results: dict[str, list[ScenarioResult]] = {c: [] for c in controllers}
    for task in final:
        results[done[task.key].controller].append(done[task.key])
    return results


def run_press_suite(predictor: Predictor | None, mpc_settings: MPCSettings,
                    presses: dict[str, PlantVariation], scenarios: list[Scenario],
                    controllers: list[str], client: Any = None, progress: bool = False,
                    on_press: Callable[[str, dict[str, Any]], None] | None = None,
                    commission_parts: int = 0) -> dict[str, Any]:
    """A scenario suite on each of several presses, each judged on its own plant.

    The oracle searches on the press's plant; the soft sensor is the same for all. Per press
    the suite's report (``run_suite``), and totals over the presses inside and outside the
    training ranges (``press_totals``). ``on_press`` gets each press's report when done.

    With ``commission_parts`` the MPC is first commissioned on each press (``commission``:
    ``commissioning_parts`` of that number, each measured), from the prior, and the suite runs
    with the correction it learned (fixed during the suite); else every press runs with the
    prior.
    """
    from sim_plant.variation import outside_training

    report: dict[str, Any] = {"scenarios": [asdict(s) for s in scenarios],
                              "controllers": list(controllers), "presses": {},
                              "risk": mpc_settings.risk}
    report["commission_parts"] = commission_parts
    for name, press in presses.items():
        loop = ClosedLoop(predictor, mpc_settings, press=press,
                          correction=GrainCorrection(name) if predictor is not None else None)
        commissioning = (commission(loop, commissioning_parts(commission_parts))
                         if commission_parts and predictor is not None else [])
        block = run_suite(loop, scenarios, controllers, client=client, progress=progress)
        block.pop("_results", None)
        block = {"press": asdict(press), "outside_training": outside_training(press),
                 "commissioning": commissioning,
                 "correction": correction_view(loop.correction, mpc_settings.risk), **block}
        report["presses"][name] = block
        if on_press is not None:
            on_press(name, block)
    report["totals"] = {
        "all": press_totals(report["presses"].values()),
        "inside_training": press_totals(b for b in report["presses"].values()
                                        if not b["outside_training"]),
        "outside_training": press_totals(b for b in report["presses"].values()
                                         if b["outside_training"]),
    }
    return report


def press_totals(blocks: Any) -> dict[str, Any]:
    """Totals over press reports.

    Spec met per controller, the MPC against the oracle, and the soft sensor's bound coverage
    and alarm rate over every run that has them.
    """
    blocks = list(blocks)
    out: dict[str, Any] = {"presses": len(blocks), "controllers": {}}
    rows: dict[str, list[list[dict[str, Any]]]] = {}
    for block in blocks:
        for controller, data in block["controllers"].items():
            rows.setdefault(controller, []).append(data["results"])
    for controller, per_press in rows.items():
        flat = [r for results in per_press for r in results]
        out["controllers"][controller] = {
            "runs": len(flat), "spec_met": sum(r["spec_met"] for r in flat),
            "mean_total_wait_s": float(np.mean([r["total_wait_s"] for r in flat]))
            if flat else math.nan}
    if "mpc" in rows and "oracle" in rows:
        pairs = [(m, o) for mp, op in zip(rows["mpc"], rows["oracle"], strict=True)
                 for m, o in zip(mp, op, strict=True) if o["spec_met"]]
        both = [(m, o) for m, o in pairs if m["spec_met"]]
        out["oracle_feasible"] = len(pairs)
        out["mpc_met_where_oracle_can"] = len(both)
        out["mpc_met_rate_where_oracle_can"] = len(both) / len(pairs) if pairs else math.nan
        out["mpc_vs_oracle_mean_total_wait"] = (
            float(np.mean([m["total_wait_s"] for m, _ in both])
                  / np.mean([o["total_wait_s"] for _, o in both])) if both else math.nan)
    views = [(r["max_grain_a_um"], r["sensor"]) for per_press in rows.values()
             for results in per_press for r in results if r.get("sensor")]
    bounded = [(true, v) for true, v in views if v["grain_a_upper_um"] is not None]
    out["sensor"] = {
        "runs": len(views),
        "bound_level": bounded[0][1]["level"] if bounded else None,
        "bound_covers_true_grain_a": (float(np.mean([true <= v["grain_a_upper_um"]
                                                     for true, v in bounded]))
                                      if bounded else math.nan),
        "estimate_minus_true_grain_a_um": (float(np.mean([v["grain_a_estimate_um"] - true
                                                          for true, v in bounded]))
                                           if bounded else math.nan),
        "alarm_rate": float(np.mean([v["alarm"] for _, v in views])) if views else math.nan,
    }
    return out


LAB_METHOD = "simulated metallography: the FE plant's final grain size at every node of field A"


def lab_measurement(result: ScenarioResult, spec: PartSpec, press_id: str = "") -> Measurement:
    """What the lab reports of a finished part: the true final grain size over field A."""
    return measurement_of(result.scenario.name, result.final_grain_um, all_nodes(spec),
                          LAB_METHOD, press_id=press_id)


def correction_view(correction: GrainCorrection | None,
                    risk: float | None) -> dict[str, Any] | None:
    """The correction in force: its bias, spread, evidence and the margin at ``risk``."""
    if correction is None:
        return None
    return {"bias_um": correction.mean_um, "slope_um": correction.slope_um,
            "spread_um": correction.spread_um,
            "measurements": correction.measurements,
            "margin_um": correction.margin_um(risk) if risk is not None else math.nan}


def commission(loop: ClosedLoop, parts: list[Scenario]) -> list[dict[str, Any]]:
    """Commission the MPC on a press: forge ``parts`` (``commissioning_parts``), measure each.

    Each part runs under the MPC with the correction learned so far, then its prediction and
    the lab's measurement update ``loop.correction``, as a press's first parts are sampled.

    Returns:
        One row per part: its waits, its verdict and the update (``Update`` as a dict, or the
        reason it was refused).
    """
    correction = loop.correction
    if correction is None:
        raise ValueError("commissioning needs the mpc controller (a predictor)")
    rows = []
    for scenario in parts:
        result = loop.run(scenario, "mpc")
        row: dict[str, Any] = {"part": scenario.name, "waits_s": result.waits_s,
                               "spec_met": result.spec_met,
                               "max_grain_a_um": result.max_grain_a_um}
        if result.predicted_grain_um is None:
            row["update"] = "no prediction of the part (a fallback plan): not measured"
        else:
            correction.record_prediction(scenario.name, result.predicted_grain_um,
                                         result.waits_s[-1])
            update = correction.apply(lab_measurement(result, loop.spec, correction.press_id),
                                      loop.spec)
            row["update"] = asdict(update)
        rows.append(row)
    return rows


@dataclass
class ProductionPart:
    """One part of a production run under one controller.

    Attributes:
        index: 0-based position in the run.
        thermocouple_at_oven_exit_c: the die thermocouple when the part's billet left the oven.
        result: the part's closed-loop run (its thermocouple at s0..s3, its end dies).
        correction: the MPC's correction in force when the part was forged
            (``correction_view``; None for other controllers).
        measured: the lab measures this part.
        updates: measurements applied after this part (``Update`` as a dict, or a refusal).
    """

    index: int
    thermocouple_at_oven_exit_c: float
    result: ScenarioResult
    correction: dict[str, Any] | None = None
    measured: bool = False
    updates: list[Any] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-ready row of the part.

        The thermocouple, the waits, the true and predicted field-A maximum, the bound, the
        alarm, the correction in force and the measurements applied after the part.
        """
        r = self.result
        sensor = r.sensor or {}
        return {"part": self.index + 1, "scenario": r.scenario.name,
                "oven_temperature_c": r.scenario.oven_temperature_c,
                "transport_time_s": r.scenario.transport_time_s,
                "thermocouple_at_oven_exit_c": self.thermocouple_at_oven_exit_c,
                "die_thermocouple_c": r.die_thermocouple_c, "waits_s": r.waits_s,
                "total_wait_s": r.total_wait_s, "max_grain_a_um": r.max_grain_a_um,
                "predicted_max_grain_a_um": r.predicted_max_grain_a_um,
                "grain_a_upper_um": sensor.get("grain_a_upper_um"),
                "alarm": bool(sensor.get("alarm")) or any(d.alarm for d in r.decisions),
                "limits_um": [d.limit_um for d in r.decisions],
                "correction": self.correction, "measured": self.measured,
                "updates": self.updates,
                "spec_met": r.spec_met, "violating_nodes": r.violating_nodes,
                "decision_ms": [d.solve_time_ms for d in r.decisions],
                "fallbacks": sum(d.fallback for d in r.decisions)}


def run_production(loop: ClosedLoop, production: ProductionRun, controllers: list[str],
                   parts: int | None = None, handling_time_s: float | None = None,
                   on_part: Callable[[str, ProductionPart], None] | None = None,
                   measure_every: int = 0, lab_delay_parts: int = 0
                   ) -> dict[str, Any]:
    """A production run under each controller: the parts one after the other, dies carried.

    Every controller forges the same sequence of parts from the same preheated dies, each with
    its own die history: part i + 1 starts from the dies part i left, after the handling time
    (``Plant.handle``) and, in ``Plant.start``, its transport, as in
    ``sim_plant.production.run_production``. The waits a controller chooses change the heat
    the dies receive, so the die temperatures of two controllers part ways.

    Args:
        loop: the plant (with conducting dies), soft sensor and controller settings.
        production: the run (its parts, its die preheat).
        controllers: the controllers (of ``CONTROLLERS``).
        parts: overrides the number of parts of the run.
        handling_time_s: dies free between two parts (default ``DieSteel.handling_time_s``).
        on_part: called with (controller, part) as soon as a part is forged (progress).
        measure_every: the lab measures every N-th part (parts N, 2N, ...; 0: none); the
            MPC's correction (``loop.correction``, updated in place) learns from them.
        lab_delay_parts: a measurement of part i reaches the controller after part
            i + delay is forged (metallography takes hours).

    Returns:
        ``production`` (its name, parts, preheat), and per controller its parts' rows
        (``ProductionPart.summary``), the parts that met the spec and the mean total wait;
        ``_parts``: the ``ProductionPart`` objects.
    """
    plant = loop.plant
    if plant.dies is None:
        raise ValueError("a production run needs a plant with conducting dies")
    scenarios = production.scenarios(parts)
    preheat = (plant.material.die.preheat_c if production.die_preheat_c is None
               else production.die_preheat_c)
    report: dict[str, Any] = {
        "production": {"name": production.name, "parts": len(scenarios),
                       "die_preheat_c": float(preheat),
                       "handling_time_s": float(plant.material.die.handling_time_s
                                                if handling_time_s is None
                                                else handling_time_s)},
        "controllers": {}}
    if measure_every < 0 or lab_delay_parts < 0:
        raise ValueError(f"measure_every {measure_every} and lab_delay_parts "
                         f"{lab_delay_parts} must be >= 0")
    report["production"].update(measure_every=measure_every, lab_delay_parts=lab_delay_parts,
                                press=press_name(loop.press), risk=loop.settings.risk)
    produced: dict[str, list[ProductionPart]] = {}
    for controller in controllers:
        dies = plant.preheated_dies(preheat)
        rows: list[ProductionPart] = []
        correction = loop.correction if controller == "mpc" else None
        pending: list[tuple[int, Measurement]] = []  # (applied after part, measurement)
        for i, scenario in enumerate(scenarios):
            start_tc = plant.die_thermocouple_c(dies)
            view = correction_view(correction, loop.settings.risk)
            result = loop.run(scenario, controller, dies=dies)
            measured = bool(measure_every) and (i + 1) % measure_every == 0
            part = ProductionPart(i, start_tc, result, view, measured)
            if correction is not None:
                if result.predicted_grain_um is not None:
                    correction.record_prediction(scenario.name, result.predicted_grain_um,
                                                 result.waits_s[-1])
                if measured:
                    pending.append((i + lab_delay_parts,
                                    lab_measurement(result, loop.spec, correction.press_id)))
                for due, measurement in [p for p in pending if p[0] <= i]:
                    pending.remove((due, measurement))
                    try:
                        part.updates.append(asdict(correction.apply(measurement, loop.spec)))
                    except MeasurementError as error:
                        part.updates.append(f"refused: {error}")
            rows.append(part)
            if on_part is not None:
                on_part(controller, part)
            dies = plant.handle(result.dies, handling_time_s)
        produced[controller] = rows
        report["controllers"][controller] = {
            "spec_met": sum(p.result.spec_met for p in rows), "parts": len(rows),
            "mean_total_wait_s": float(np.mean([p.result.total_wait_s for p in rows])),
            "results": [p.summary() for p in rows]}
        if correction is not None:
            report["controllers"][controller]["restored_after_measurements"] = (
                restored_after(rows))
            report["controllers"][controller]["final_correction"] = correction_view(
                correction, loop.settings.risk)
    report["_parts"] = produced
    return report


def press_name(press: PlantVariation | None) -> str:
    """The name of a press of the variant suite ("nominal" for None, "custom" if none)."""
    from sim_plant.variation import VARIANTS

    if press is None:
        return "nominal"
    return next((name for name, known in VARIANTS.items() if known == press), "custom")


def restored_after(parts: list[ProductionPart]) -> int | None:
    """The fewest measured parts after which every later part met the spec.

    The count of measurements in force when a part was forged (its ``correction``); 0 when
    every part met it, None when the last part forged still missed it.
    """
    if not parts or not parts[-1].result.spec_met:
        return None
    missed = [p.correction["measurements"] for p in parts
              if not p.result.spec_met and p.correction is not None]
    return max(missed) + 1 if missed else 0


_PRODUCTION_CELL = 45  # width of one controller's columns in ``format_production``


def format_production(report: dict[str, Any]) -> str:
    """The per-part table of a production run, controllers side by side, and a summary."""
    run = report["production"]
    controllers = list(report["controllers"])
    lines = [f"{run['name']}: {run['parts']} parts from dies preheated to "
             f"{run['die_preheat_c']:g} C, {run['handling_time_s']:g} s handling between parts"]
    cell = "{:>9}  {:<14} {:>9}  {:<8}"
    lines.append(("       " + " | ".join(f"{c:^{_PRODUCTION_CELL}}" for c in controllers))
                 .rstrip())
    lines.append("  part " + " | ".join(cell.format("TC (C)", "waits (s)", "grain A", "spec")
                                         for _ in controllers))
    for i in range(run["parts"]):
        cells = []
        for c in controllers:
            r = report["controllers"][c]["results"][i]
            cells.append(cell.format(f"{r['thermocouple_at_oven_exit_c']:.1f}",
                                     "/".join(f"{w:g}" for w in r["waits_s"]),
                                     f"{r['max_grain_a_um']:.1f} um",
                                     "met" if r["spec_met"] else "VIOLATED"))
        lines.append(f"  {i + 1:>4} " + " | ".join(cells))
    lines.append("  TC: the die thermocouple when the part's billet leaves the oven; grain A: "
                 "the true final maximum in field A")
    for c in controllers:
        block = report["controllers"][c]
        lines.append(f"{c}: spec met in {block['spec_met']}/{block['parts']} parts, mean total "
                     f"wait {block['mean_total_wait_s']:.1f} s")
    if "mpc" in report["controllers"] and run.get("measure_every"):
        lines.append(format_learning(report))
    return "\n".join(lines)


def format_learning(report: dict[str, Any]) -> str:
    """The MPC's view of a production run per part: prediction, bound, alarm, correction."""
    run = report["production"]
    block = report["controllers"]["mpc"]
    lines = [f"mpc on press {run['press']}, a part measured every {run['measure_every']} "
             f"(reaching the controller {run['lab_delay_parts']} part(s) later):",
             "  part  waits (s)       true A  pred A  bound A  alarm   bias  slope  margin   n"
             "  lab"]
    for r in block["results"]:
        corr = r["correction"] or {}
        bound = r["grain_a_upper_um"]
        lab = ("M" if r["measured"] else " ") + "".join(
            f" <- {u['workpiece_id'].rsplit(' ', 1)[-1]}: {u['residual_um']:+.1f}"
            if isinstance(u, dict) else f" {u}" for u in r["updates"])
        lines.append(f"  {r['part']:>4}  {'/'.join(f'{w:g}' for w in r['waits_s']):<14} "
                     f"{r['max_grain_a_um']:6.1f}{'' if r['spec_met'] else '!'}"
                     f"{' ' if r['spec_met'] else ''} {r['predicted_max_grain_a_um']:6.1f}  "
                     f"{bound if bound is not None else math.nan:7.1f}  "
                     f"{'ALARM' if r['alarm'] else '-':<5} {corr.get('bias_um', math.nan):+6.1f}"
                     f" {corr.get('slope_um', math.nan):+6.1f}"
                     f"  {corr.get('margin_um', math.nan):6.1f}"
                     f"  {corr.get('measurements', 0):>2}  {lab}")
    lines.append("  true A / pred A: the largest grain size (um) in field A, true (! = above "
                 "the limit) and as the MPC planned it; bound: the soft sensor's calibrated "
                 "bound; bias, slope, margin, n: the correction in force (bias and margin at "
                 "the nominal last wait of 10 s, slope per 10 s more; n measured parts); M: "
                 "the lab measures the part; <- part: residual of a measurement applied after "
                 "it")
    restored = block.get("restored_after_measurements")
    lines.append("  the spec held for every part after "
                 + (f"{restored} measured part(s)" if restored is not None
                    else "no number of measured parts (the last part missed it)"))
    return "\n".join(lines)


def save_report(report: dict[str, Any], path: Path | str) -> None:
    """Write a suite report as JSON, without its private ``_`` entries (the raw results)."""
    clean = {k: v for k, v in report.items() if not k.startswith("_")}
    Path(path).write_text(json.dumps(clean, indent=1, default=str) + "\n")
