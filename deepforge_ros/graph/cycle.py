"""Following a press's cycles from its events.

The tracker knows which workpiece is on the press, which strokes and waits are done, and the
strategy rows the soft sensor needs.

The press announces each cycle as TRANSPORT_START, then per stroke k = 1..3 STROKE_START k,
STROKE_END k, WAIT_END k, and finally QUENCH (or CYCLE_ABORTED at any point). The tracker
accepts exactly that order; a duplicated event (DDS redelivery, a replayed bag) is ignored and
an out-of-order one is refused, each with a reason, so downstream logic never sees a history
that cannot have happened.

Memory is bounded, and a flood of announcements cannot push out the part being forged (a
press forges one part at a time, so the cycle that progressed last is that part):

- cycles that started forging (a STROKE_START seen) or ended: at most ``keep``; when over,
  ended ones go first, then the least recently progressed ones, never the one that progressed
  last;
- announced cycles that never started (TRANSPORT_START only): at most ``max_idle``, in their
  own pool, oldest first; a TRANSPORT_START flood only ever evicts announcements. When a part
  ends, announcements made before its own TRANSPORT_START that never started are dropped as
  abandoned (a sequential press would have forged them first);
- events for workpieces that are not tracked allocate nothing.

``anomalies`` counts what a real press does not produce (abandoned and evicted announcements,
events for unknown workpieces), for the nodes' /diagnostics.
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
    touched: int = 0  # the tracker's event counter when this cycle last progressed

    @property
    def started(self) -> bool:
        """A stroke has started: the press is (or was) forging this part."""
        return self.last != (0, Phase.TRANSPORT_START) or self.aborted

    @property
    def ended(self) -> bool:
        """The cycle is over: quenched or aborted."""
        return self.finished or self.aborted

    @property
    def waits_done_s(self) -> list[float]:
        """The waits applied so far, wt_1..wt_j in stroke order (s)."""
        return [self.waits_s[k] for k in range(1, N + 1) if k in self.waits_s]

    def strategy_rows(self, upsetting_default_s: float = 0.1) -> npt.NDArray[np.float32]:
        """(3, 3) strategy rows of strokes 1..3: upsetting, wait, transport for stroke 1 (s).

        Waits not yet applied are 0 (the soft sensor only reads rows of strokes up to the one
        it predicts); an upsetting time not yet announced is ``upsetting_default_s``.
        """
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
    """The cycles of one press, oldest first (a few ended ones are kept for late messages).

    Args:
        keep: cycles kept that started forging or ended (>= 2).
        max_idle: announced, never-started cycles kept (>= 1).
    """

    def __init__(self, keep: int = 8, max_idle: int = 256) -> None:
        if keep < 2 or max_idle < 1:
            raise ValueError(f"keep must be >= 2 and max_idle >= 1, got {keep}, {max_idle}")
        self.cycles: dict[str, Cycle] = {}
        self.keep = keep
        self.max_idle = max_idle
        self.anomalies = {"announcements_evicted": 0, "announcements_abandoned": 0,
                          "unknown_workpiece_events": 0, "cycles_evicted": 0}
        self._clock = 0

    def get(self, workpiece_id: str) -> Cycle | None:
        """The tracked cycle of a workpiece, or None if it is not tracked."""
        return self.cycles.get(workpiece_id)

    @property
    def idle(self) -> list[Cycle]:
        """Announced cycles that never started forging, oldest first."""
        return [c for c in self.cycles.values() if not c.started]

    def forging(self) -> Cycle | None:
        """The cycle in progress that progressed last: the part on the press."""
        live = [c for c in self.cycles.values() if c.started and not c.ended]
        return max(live, key=lambda c: c.touched) if live else None

    def _bound(self) -> None:
        idle = self.idle
        for cycle in idle[: max(0, len(idle) - self.max_idle)]:
            del self.cycles[cycle.workpiece_id]
            self.anomalies["announcements_evicted"] += 1
        active = [c for c in self.cycles.values() if c.started]
        excess = len(active) - self.keep
        if excess <= 0:
            return
        newest = max(active, key=lambda c: c.touched)
        # ended first, then the least recently progressed; never the part being forged
        victims = sorted((c for c in active if c is not newest),
                         key=lambda c: (not c.ended, c.touched))
        for cycle in victims[:excess]:
            del self.cycles[cycle.workpiece_id]
            self.anomalies["cycles_evicted"] += 1

    def _abandon_before(self, cycle: Cycle) -> None:
        """``cycle`` ended: announcements made before it that never started are dead."""
        for other in list(self.cycles.values()):
            if other is cycle:
                break
            if not other.started:
                del self.cycles[other.workpiece_id]
                self.anomalies["announcements_abandoned"] += 1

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
            self._bound()
            return cycle
        if cycle is None:
            self.anomalies["unknown_workpiece_events"] += 1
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
            self._clock += 1
            cycle.touched = self._clock
            self._abandon_before(cycle)
            self._bound()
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
        self._clock += 1
        cycle.touched = self._clock
        if cycle.ended:
            self._abandon_before(cycle)
        self._bound()
        return cycle
