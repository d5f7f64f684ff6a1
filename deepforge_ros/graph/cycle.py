"""Following a press's cycles from its events: which workpiece is on the press, which strokes
and waits are done, and the strategy rows the soft sensor needs.

The press announces each cycle as TRANSPORT_START, then per stroke k = 1..3 STROKE_START k,
STROKE_END k, WAIT_END k, and finally QUENCH (or CYCLE_ABORTED at any point). The tracker
accepts exactly that order; a duplicated event (DDS redelivery, a replayed bag) is ignored and
an out-of-order one is refused, each with a reason, so downstream logic never sees a history
that cannot have happened.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout
from deepforge_ros.graph.data import Event, Phase

N = layout.N_STROKES


@dataclass
class Cycle:
    """What is known about one workpiece."""

    workpiece_id: str
    transport_time_s: float
    nominal_oven_temperature_c: float
    upsetting_times_s: dict[int, float] = field(default_factory=dict)
    waits_s: dict[int, float] = field(default_factory=dict)  # applied waits, by stroke
    last: tuple[int, Phase] = (0, Phase.TRANSPORT_START)
    finished: bool = False
    aborted: bool = False
    seen: set[tuple[int, int]] = field(default_factory=set)

    @property
    def waits_done_s(self) -> list[float]:
        return [self.waits_s[k] for k in range(1, N + 1) if k in self.waits_s]

    def strategy_rows(self, upsetting_default_s: float = 0.1) -> npt.NDArray[np.float32]:
        """(3, 3) rows (upsetting, wait, transport for stroke 1) of strokes 1..3; waits not yet
        applied are 0 (the soft sensor only reads rows of strokes up to the one it predicts)."""
        rows = np.zeros((N, 3), dtype=np.float32)
        for k in range(1, N + 1):
            rows[k - 1, 0] = self.upsetting_times_s.get(k, upsetting_default_s)
            rows[k - 1, 1] = self.waits_s.get(k, 0.0)
        rows[0, 2] = self.transport_time_s
        return rows


def _successor(last: tuple[int, Phase]) -> tuple[int, Phase] | None:
    k, phase = last
    if phase == Phase.TRANSPORT_START:
        return (1, Phase.STROKE_START)
    if phase == Phase.STROKE_START:
        return (k, Phase.STROKE_END)
    if phase == Phase.STROKE_END:
        return (k, Phase.WAIT_END)
    if phase == Phase.WAIT_END:
        return (N, Phase.QUENCH) if k == N else (k + 1, Phase.STROKE_START)
    return None


class EventRejectedError(ValueError):
    """An event the tracker refuses; ``duplicate`` tells a harmless repeat from an error."""

    def __init__(self, reason: str, duplicate: bool = False) -> None:
        super().__init__(reason)
        self.duplicate = duplicate


class CycleTracker:
    """The cycles of one press, newest last (a few are kept for late messages)."""

    def __init__(self, keep: int = 8) -> None:
        self.cycles: dict[str, Cycle] = {}
        self.keep = keep

    def get(self, workpiece_id: str) -> Cycle | None:
        return self.cycles.get(workpiece_id)

    def on_event(self, event: Event) -> Cycle:
        """Apply one event; raises EventRejectedError (and changes nothing) if it cannot apply."""
        for name in ("transport_time_s", "upsetting_time_s", "wait_time_s"):
            value = getattr(event, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise EventRejectedError(f"{event.workpiece_id} event {event.phase.name} "
                                    f"{event.stroke_index}: {name} = {value} is not a time")
        if not event.workpiece_id:
            raise EventRejectedError("event without a workpiece id")
        cycle = self.cycles.get(event.workpiece_id)
        mark = (event.stroke_index, int(event.phase))
        if event.phase == Phase.TRANSPORT_START:
            if cycle is not None:
                raise EventRejectedError(f"{event.workpiece_id}: transport already started",
                                    duplicate=True)
            if not layout.TRANSPORT_TIME_S.contains(event.transport_time_s):
                raise EventRejectedError(f"{event.workpiece_id}: transport time "
                                    f"{event.transport_time_s} s outside Table 1")
            cycle = Cycle(event.workpiece_id, event.transport_time_s,
                          event.nominal_oven_temperature_c)
            cycle.seen.add(mark)
            self.cycles[event.workpiece_id] = cycle
            while len(self.cycles) > self.keep:
                del self.cycles[next(iter(self.cycles))]
            return cycle
        if cycle is None:
            raise EventRejectedError(f"{event.workpiece_id}: {event.phase.name} "
                                f"{event.stroke_index} before its TRANSPORT_START")
        if mark in cycle.seen:
            raise EventRejectedError(f"{event.workpiece_id}: duplicate {event.phase.name} "
                                f"{event.stroke_index}", duplicate=True)
        if cycle.finished or cycle.aborted:
            raise EventRejectedError(f"{event.workpiece_id}: {event.phase.name} after the "
                                     "cycle ended")
        if event.phase == Phase.CYCLE_ABORTED:
            cycle.aborted = True
            cycle.seen.add(mark)
            return cycle
        expected = _successor(cycle.last)
        if expected != (event.stroke_index, event.phase):
            want = f"{expected[1].name} {expected[0]}" if expected else "nothing"
            raise EventRejectedError(f"{event.workpiece_id}: {event.phase.name} "
                                f"{event.stroke_index} out of order (expected {want})")
        if event.phase == Phase.STROKE_START:
            if not layout.UPSETTING_TIME_S.contains(event.upsetting_time_s):
                raise EventRejectedError(f"{event.workpiece_id}: upsetting time "
                                    f"{event.upsetting_time_s} s outside Table 1")
            cycle.upsetting_times_s[event.stroke_index] = event.upsetting_time_s
        elif event.phase == Phase.WAIT_END:
            cycle.waits_s[event.stroke_index] = event.wait_time_s
        elif event.phase == Phase.QUENCH:
            cycle.finished = True
        cycle.last = (event.stroke_index, event.phase)
        cycle.seen.add(mark)
        return cycle
