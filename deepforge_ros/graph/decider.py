"""The controller's logic in the graph (the node ``mpc_node`` adapts it to ROS).

Decision k (wait k, after stroke k) needs the contours s0..s_(k-1) and the waits applied so
far wt_1..wt_(k-1), i.e. the soft sensor's contour s_(k-1) and the press's WAIT_END k-1
(TRANSPORT_START for k = 1). Whichever arrives last triggers the decision; each
(workpiece, k) is decided once.
An invalid contour enters the history as a lost frame (None): ``WaitTimeMPC`` then uses its own
prediction of it or falls back to the nominal plan, and the command says so.
"""

from __future__ import annotations

import math

import numpy as np

from deepforge_ros import layout
from deepforge_ros.control.mpc import History, Plan, WaitTimeMPC
from deepforge_ros.graph.cycle import CycleTracker, EventRejectedError
from deepforge_ros.graph.data import Command, Contour, Event


class Decider:
    """Contours + press events in, wait-time commands out."""

    def __init__(self, mpc: WaitTimeMPC, model_id: str) -> None:
        self.mpc = mpc
        self.model_id = model_id
        self.tracker = CycleTracker()
        self.contours: dict[str, dict[int, Contour]] = {}
        self.decided: set[tuple[str, int]] = set()
        self.warnings: list[str] = []
        self.plans: dict[tuple[str, int], Plan] = {}

    def on_event(self, event: Event) -> list[Command]:
        """Take a press event; returns the commands of the decisions it completes (0 or 1).

        An event the cycle tracker refuses (a duplicate, one out of order, a time that is not
        one) is ignored with a warning.
        """
        try:
            self.tracker.on_event(event)
        except EventRejectedError as error:
            self.warnings.append(f"event ignored: {error}")
            return []
        return self._ready(event.workpiece_id)

    def on_contour(self, contour: Contour) -> list[Command]:
        """Take a contour; returns the commands of the decisions it completes (0 or 1).

        A contour with an index outside 0..2 or a duplicate is ignored, and a malformed one is
        kept as lost, each with a warning.
        """
        if not 0 <= contour.contour_index < layout.N_STROKES:
            self.warnings.append(f"{contour.workpiece_id}: contour index "
                                 f"{contour.contour_index} outside 0..{layout.N_STROKES - 1}")
            return []
        known = self.contours.setdefault(contour.workpiece_id, {})
        if contour.contour_index in known:
            self.warnings.append(f"{contour.workpiece_id}: duplicate contour "
                                 f"s{contour.contour_index} ignored")
            return []
        if contour.valid and (contour.temperature_c.shape != (layout.N_CONTOUR,)
                              or not np.isfinite(contour.temperature_c).all()):
            self.warnings.append(f"{contour.workpiece_id} s{contour.contour_index}: malformed "
                                 "contour treated as lost")
            contour = Contour(contour.stamp_ns, contour.workpiece_id, contour.contour_index,
                              np.zeros(layout.N_CONTOUR, dtype=np.float32), False,
                              "malformed", contour.frame_age_s)
        known[contour.contour_index] = contour
        self._forget_old()
        return self._ready(contour.workpiece_id)

    def _forget_old(self) -> None:
        """Keep the state of the last few workpieces only (a press runs for months)."""
        while len(self.contours) > self.tracker.keep:
            del self.contours[next(iter(self.contours))]
        recent = set(self.contours) | set(self.tracker.cycles)
        for key in [key for key in self.plans if key[0] not in recent]:
            del self.plans[key]
        self.decided = {key for key in self.decided if key[0] in recent}

    def _ready(self, workpiece_id: str) -> list[Command]:
        cycle = self.tracker.get(workpiece_id)
        known = self.contours.get(workpiece_id, {})
        if cycle is None or cycle.finished or cycle.aborted:
            return []
        k = len(cycle.waits_done_s) + 1
        if k > layout.N_STROKES or (workpiece_id, k) in self.decided or k - 1 not in known:
            return []
        if any(i not in known for i in range(k - 1)):
            self.warnings.append(f"{workpiece_id}: deciding wait {k} without every earlier "
                                 "contour (lost ones count as missing)")
        self.decided.add((workpiece_id, k))
        contours = [known[i].temperature_c if i in known and known[i].valid else None
                    for i in range(k)]
        history = History(contours, cycle.waits_done_s, cycle.transport_time_s, workpiece_id)
        plan = self.mpc.plan(history)
        self.plans[(workpiece_id, k)] = plan
        return [self.command(plan, known[k - 1].stamp_ns, workpiece_id)]

    def command(self, plan: Plan, stamp_ns: int, workpiece_id: str) -> Command:
        """Build the wait-time command of a plan, stamped ``stamp_ns``.

        It carries the wait to apply now, the rest of the plan and its prediction; non-finite
        numbers are sent as NaN.
        """
        def num(value: float) -> float:
            return float(value) if math.isfinite(value) else float("nan")

        return Command(
            stamp_ns=stamp_ns, workpiece_id=workpiece_id, stroke_index=plan.stroke_index,
            wait_time_s=float(plan.wait_times_s[0]),
            planned_wait_times_s=tuple(float(w) for w in plan.wait_times_s),
            predicted_cost=num(plan.cost), predicted_violations=num(plan.violations),
            predicted_wait_cost=num(plan.wait_cost),
            predicted_max_grain_size_um=num(plan.max_grain_size_um),
            solve_time_ms=float(plan.solve_time_ms), optimizer=plan.optimizer,
            model_id=self.model_id, fallback=bool(plan.fallback), detail=plan.status)

    def drain_warnings(self) -> list[str]:
        """Return the warnings collected since the last call and forget them."""
        out, self.warnings = self.warnings, []
        return out
