"""The press's cycle state machine and sim clock (deepforge_ros/graph/press_cycle.py), in one
process with a fake plant and fake ports: the events, the waits applied, the clock."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import pytest

from deepforge_ros.graph.data import Command, Event, Phase
from deepforge_ros.graph.press import CommandGate, PressLimits
from deepforge_ros.graph.press_cycle import NS, ClockSettings, PressCycle, SimClock

START_NS = 1_000 * NS


@dataclass(frozen=True)
class Recipe:
    name: str = "test"
    oven_temperature_c: float = 1200.0
    transport_time_s: float = 10.0
    forced_first_wait_s: float | None = None
    upsetting_times_s: tuple[float, float, float] = (0.1, 0.1, 0.1)


class FakePlant:
    def __init__(self) -> None:
        self.calls: list[tuple[str, float]] = []

    def start(self, oven_temperature_c: float, transport_time_s: float) -> dict[str, Any]:
        self.calls.append(("start", oven_temperature_c))
        return {"states": []}

    def stroke(self, state: dict[str, Any], upsetting_time_s: float) -> None:
        self.calls.append(("stroke", upsetting_time_s))

    def wait(self, state: dict[str, Any], wait_time_s: float) -> None:
        self.calls.append(("wait", wait_time_s))
        state["states"].append(wait_time_s)


@dataclass
class Ports:
    events: list[Event] = field(default_factory=list)
    frames: list[int] = field(default_factory=list)
    truths: list[tuple[int, int]] = field(default_factory=list)
    silent: list[int] = field(default_factory=list)
    ticks: list[int] = field(default_factory=list)
    answer: Any = None  # called with each STROKE_START event (the controller)

    def clock(self, stamp_ns: int) -> None:
        self.ticks.append(stamp_ns)

    def event(self, event: Event) -> None:
        self.events.append(event)
        if self.answer is not None and event.phase == Phase.STROKE_START:
            self.answer(event)

    def frame(self, camera: Any, state: Any, stamp_ns: int) -> None:
        self.frames.append(stamp_ns)

    def truth(self, workpiece_id: str, k: int, state: Any, stamp_ns: int) -> None:
        self.truths.append((k, stamp_ns))

    def no_command(self, workpiece_id: str, k: int, wait_s: float, detail: str) -> None:
        self.silent.append(k)


def _cycle(settings: ClockSettings, ports: Ports, plant: FakePlant | None = None
           ) -> PressCycle:
    return PressCycle(plant or FakePlant(), ports, CommandGate(PressLimits()),
                      lambda: settings, lambda: 1200.0, start_ns=START_NS)


LOCKSTEP = ClockSettings("lockstep", command_timeout_s=0.0)


def test_a_cycle_without_commands_runs_on_defaults_in_order() -> None:
    ports, plant = Ports(), FakePlant()
    cycle = _cycle(LOCKSTEP, ports, plant)
    cycle.run_cycle("wp-1", Recipe(), camera=None)
    phases = [(e.phase, e.stroke_index) for e in ports.events]
    assert phases == [(Phase.TRANSPORT_START, 0),
                      *[(p, k) for k in (1, 2, 3)
                        for p in (Phase.STROKE_START, Phase.STROKE_END, Phase.WAIT_END)],
                      (Phase.QUENCH, 3)]
    default = PressLimits().default_wait_s
    waits = [e for e in ports.events if e.phase == Phase.WAIT_END]
    assert [e.wait_time_s for e in waits] == [default] * 3
    assert all(e.wait_time_is_default and "no command for wait" in e.detail for e in waits)
    assert ports.silent == [1, 2, 3] and cycle.defaults == 3
    assert [c for c in plant.calls if c[0] == "wait"] == [("wait", default)] * 3
    # Sim time: transport + 3 x (stroke + wait), each event stamped when it happened.
    assert cycle.sim_ns - START_NS == round((10.0 + 3 * (0.1 + default)) * NS)
    assert ports.events[0].stamp_ns == START_NS
    assert ports.events[1].stamp_ns == START_NS + 10 * NS  # STROKE_START 1 after transport
    assert len(ports.frames) == 4 and [k for k, _ in ports.truths] == [1, 2, 3]
    assert ports.ticks[-1] == cycle.sim_ns


def test_commands_set_the_waits_and_a_forced_first_wait_holds() -> None:
    ports = Ports()
    cycle = _cycle(ClockSettings("lockstep", command_timeout_s=5.0), ports)

    def controller(event: Event) -> None:  # answers at each stroke start, from another thread
        k = event.stroke_index
        plan = tuple(float(5 * (j + 1)) for j in range(k - 1, 3))
        command = Command(event.stamp_ns, event.workpiece_id, k, plan[0], plan)
        threading.Thread(target=lambda: results.append(cycle.offer(command))).start()

    results: list[Any] = []
    ports.answer = controller
    cycle.run_cycle("wp-2", Recipe(forced_first_wait_s=30.0), camera=None)
    waits = {e.stroke_index: e for e in ports.events if e.phase == Phase.WAIT_END}
    assert waits[1].wait_time_s == 30.0 and "forced" in waits[1].detail
    assert (waits[2].wait_time_s, waits[3].wait_time_s) == (10.0, 15.0)
    assert not any(e.wait_time_is_default for e in waits.values())
    assert ports.silent == [] and all(r.reason is None for r in results)
    assert len(cycle.latencies_ms) == 3


def test_a_rejected_command_is_reported_in_the_next_wait_end() -> None:
    ports = Ports()
    cycle = _cycle(ClockSettings("lockstep", command_timeout_s=0.0), ports)

    def bad(event: Event) -> None:
        offer = cycle.offer(Command(event.stamp_ns, "another workpiece", event.stroke_index,
                                    5.0, ()))
        assert offer.reason is not None and not offer.forged

    ports.answer = bad
    cycle.run_cycle("wp-3", Recipe(), camera=None)
    ends = [e for e in ports.events if e.phase == Phase.WAIT_END]
    assert all("another workpiece" in e.detail for e in ends)
    assert cycle.take_rejections() == []


def test_realtime_clock_follows_wall_time_and_a_moving_end() -> None:
    lock, stop, ticks = threading.Condition(), threading.Event(), []
    settings = ClockSettings("realtime", real_time_factor=200.0, clock_rate_hz=200.0)
    clock = SimClock(lock, ticks.append, lambda: settings, stop, START_NS)
    clock.advance(1.0)  # about 5 ms of wall time
    assert clock.ns == START_NS + NS and len(ticks) >= 2
    assert ticks == sorted(ticks) and ticks[-1] == clock.ns
    end = [clock.ns + 2 * NS]
    clock.advance(0.0, end_ns=lambda: end[0])
    assert clock.ns == START_NS + 3 * NS
    stop.set()
    clock.advance(100.0)  # a stopped press does not wait
    assert clock.ns == START_NS + 3 * NS


def test_run_cycles_goes_over_the_recipes_and_stops() -> None:
    ports = Ports()
    cycle = _cycle(LOCKSTEP, ports)
    cameras: list[tuple[str, int]] = []
    cycle.run_cycles(3, [Recipe("a"), Recipe("b")], lambda n: f"wp-{n}",
                     lambda recipe, n: cameras.append((recipe.name, n)))
    assert cameras == [("a", 0), ("b", 1), ("a", 2)] and cycle.cycles_done == 3
    starts = [e.workpiece_id for e in ports.events if e.phase == Phase.TRANSPORT_START]
    assert starts == ["wp-0", "wp-1", "wp-2"]
    cycle.stop.set()
    cycle.run_cycles(2, [Recipe()], lambda n: "x", lambda recipe, n: None)
    assert cycle.cycles_done == 3


def test_clock_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="mode"):
        ClockSettings("fast")
    with pytest.raises(ValueError, match="real_time_factor"):
        ClockSettings("realtime", real_time_factor=0.0)
