"""The press's side of the timing rule: which wait-time commands it applies.

The press starts wait k with the plan it has (the latest accepted plan's entry for k, else its
safe default) and ends it at start + the latest accepted ``wt_k``. A command is applied only if
it is for the workpiece on the press and for the wait now running (or about to run), finite,
consistent with its own plan, within the press's bounds, and not too late (its wait must still
lie ahead). Anything else is rejected with a reason and changes nothing: the press never
receives an unsafe command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from deepforge_ros import layout
from deepforge_ros.graph.data import Command


@dataclass(frozen=True)
class PressLimits:
    """What the press accepts (node parameters of the same names)."""

    min_wait_s: float = layout.WAIT_TIME_S.low
    max_wait_s: float = layout.WAIT_TIME_S.high
    default_wait_s: float = 10.0  # the nominal recipe: applied when no valid command arrived

    def __post_init__(self) -> None:
        if not (0.0 < self.min_wait_s <= self.default_wait_s <= self.max_wait_s):
            raise ValueError(f"need 0 < min_wait_s <= default_wait_s <= max_wait_s, got "
                             f"{self.min_wait_s}, {self.default_wait_s}, {self.max_wait_s}")


@dataclass
class WaitPlan:
    """The wait the press is running."""

    workpiece_id: str
    stroke_index: int
    wait_time_s: float
    is_default: bool
    source: str  # "default", "plan of command k", "command k", "forced: ..."
    forced: bool = False  # fixed by the cell (e.g. a stalled handler): commands cannot move it


class CommandGate:
    """Validates commands against the workpiece and wait in progress."""

    def __init__(self, limits: PressLimits | None = None) -> None:
        self.limits = limits or PressLimits()
        self.workpiece_id = ""
        self.stroke_index = 0
        self.wait: WaitPlan | None = None
        self._plan: dict[int, float] = {}  # provisional waits from the latest accepted command

    def new_workpiece(self, workpiece_id: str) -> None:
        self.workpiece_id = workpiece_id
        self.stroke_index = 0
        self.wait = None
        self._plan = {}

    def begin_stroke(self, k: int) -> None:
        """Stroke k starts: commands for wait k are now expected."""
        self.stroke_index = k
        self.wait = None

    def begin_wait(self, k: int) -> WaitPlan:
        """Wait k starts with the plan the press has."""
        planned = self._plan.get(k)
        if planned is not None:
            self.wait = WaitPlan(self.workpiece_id, k, planned, False,
                                 f"plan of an earlier command for wait {k}")
        else:
            self.wait = WaitPlan(self.workpiece_id, k, self.limits.default_wait_s, True,
                                 "default")
        return self.wait

    def force_wait(self, wait_time_s: float, reason: str) -> WaitPlan:
        """The cell itself fixes the running wait (a disturbance the controller must live with);
        commands for it are still checked and their plan kept for later waits."""
        if self.wait is None:
            raise RuntimeError("force_wait() outside a wait")
        self.wait = WaitPlan(self.workpiece_id, self.wait.stroke_index, float(wait_time_s),
                             False, f"forced: {reason}", forced=True)
        return self.wait

    def check(self, command: Command, elapsed_s: float | None) -> str | None:
        """Why ``command`` must be rejected (None = acceptable). ``elapsed_s``: time since the
        current wait began, None before it began."""
        lim = self.limits
        if command.workpiece_id != self.workpiece_id:
            return (f"command for workpiece {command.workpiece_id!r}, the press holds "
                    f"{self.workpiece_id!r}")
        if command.stroke_index != self.stroke_index:
            return (f"command for wait {command.stroke_index}, the press is at stroke "
                    f"{self.stroke_index}")
        values = (command.wait_time_s, *command.planned_wait_times_s)
        if not all(isinstance(v, float | int) and math.isfinite(v) for v in values):
            return f"non-finite wait time in {values}"
        if command.planned_wait_times_s and command.planned_wait_times_s[0] != command.wait_time_s:
            return (f"wait_time_s {command.wait_time_s} differs from its plan's first entry "
                    f"{command.planned_wait_times_s[0]}")
        expected = layout.N_STROKES - command.stroke_index + 1
        if command.planned_wait_times_s and len(command.planned_wait_times_s) != expected:
            return (f"plan has {len(command.planned_wait_times_s)} waits, wait "
                    f"{command.stroke_index} needs {expected}")
        for value in values:
            if not lim.min_wait_s <= value <= lim.max_wait_s:
                return (f"wait {value} s outside the press's bounds [{lim.min_wait_s}, "
                        f"{lim.max_wait_s}] s")
        forced = self.wait is not None and self.wait.forced
        if elapsed_s is not None and command.wait_time_s <= elapsed_s and not forced:
            return (f"too late: wait {command.wait_time_s} s commanded after {elapsed_s:.2f} s "
                    "of it had passed")
        return None

    def offer(self, command: Command, elapsed_s: float | None) -> str | None:
        """Apply ``command`` if acceptable; returns the rejection reason, or None."""
        reason = self.check(command, elapsed_s)
        if reason is not None:
            return reason
        k = command.stroke_index
        self._plan = {k + i: float(w) for i, w in
                      enumerate(command.planned_wait_times_s or (command.wait_time_s,))}
        if self.wait is not None and self.wait.stroke_index == k and not self.wait.forced:
            self.wait = WaitPlan(self.workpiece_id, k, float(command.wait_time_s), False,
                                 f"command for wait {k}")
        return None
