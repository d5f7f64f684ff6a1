"""The input guards across processes: a second rclpy participant (the test's probe) publishes
far-future IR frames and a flood of fake press events into a running press cell, and a
wrongly scaled 16UC1 camera feeds the soft sensor; a dead camera shows on /diagnostics."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deepforge_ros import layout
from deepforge_ros.graph import topics
from deepforge_ros.graph.data import Phase
from deepforge_ros.launching import NodeGraph
from deepforge_ros.nodes import convert
from deepforge_ros.spec import load_spec
from tests.frames import billet_frame_s0
from tests.graph_probe import Probe, S

FAR_FUTURE_NS = (2**31 - 1) * S
N_FAKES = 40


def statuses(probe: Probe, name: str) -> list[Any]:
    """The /diagnostics statuses whose name is ``name`` (e.g. '/ns/mpc: events')."""
    with probe.cond:
        return [s for a in probe.received[topics.DIAGNOSTICS.name] for s in a.status
                if s.name == name]


def level(status: Any) -> int:
    return status.level[0] if isinstance(status.level, bytes) else int(status.level)


def plant(mode_overrides: dict[str, Any]) -> dict[str, Any]:
    return {"mode": "lockstep", "command_timeout_s": 20.0, "scenario": "paper",
            "cycles": 1, "exit_when_done": True, "graph_wait_s": 60.0,
            "expected_nodes": ["soft_sensor", "mpc", "probe"], **mode_overrides}


def start_controller(graph: NodeGraph, probe: Probe) -> None:
    graph.start(["soft_sensor", "mpc"])
    for node in ("soft_sensor", "mpc"):
        assert graph.wait_for_output(node, "ready", 90.0), graph.processes[node].output()
    probe.wait_matched(topics.PRESS_EVENTS.name, 2)
    probe.wait_matched(topics.IR_IMAGE.name, 1)


# ---------------------------------------------------------------------- attacks
@pytest.fixture(scope="module")
def attacked(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[NodeGraph, Probe]]:
    """Two parts forged while the probe attacks: far-future frames before the press starts
    and during part 2, a flood of fake TRANSPORT_STARTs (and events for unknown workpieces)
    right after part 1's first command."""
    ns = "guards_attack"
    root: Path = tmp_path_factory.mktemp("guards_attack")
    graph = NodeGraph(root / "logs", dict(os.environ), ns, {
        "plant": plant({"cycles": 2}), "soft_sensor": {"use_sim_time": True},
        "mpc": {"use_sim_time": True}})
    probe = Probe(ns)
    frame = billet_frame_s0(seed=7)
    try:
        start_controller(graph, probe)
        for _ in range(3):  # before there is any clock or event to judge it by
            probe.frame(frame, FAR_FUTURE_NS)
            time.sleep(0.05)
        graph.start(["plant"])
        first = probe.wait_for(topics.WAIT_TIME_CMD.name, lambda m: m.stroke_index == 1, 120.0)
        t = convert.stamp_ns(first.header.stamp)
        for n in range(N_FAKES):
            probe.event(f"fake-{n:04d}", 0, Phase.TRANSPORT_START, t,
                        transport_time_s=10.0, nominal_oven_temperature_c=1200.0)
        for n in range(10):
            probe.event(f"ghost-{n:04d}", 2, Phase.STROKE_START, t, upsetting_time_s=0.1,
                        transport_time_s=10.0)
        second = probe.wait_for(topics.WAIT_TIME_CMD.name, lambda m: m.stroke_index == 1
                                and m.workpiece_id != first.workpiece_id, 120.0)
        t2 = convert.stamp_ns(second.header.stamp)
        for _ in range(3):  # the sim clock runs: 2**31-1 s, and ten minutes ahead of it
            probe.frame(frame, FAR_FUTURE_NS)
            probe.frame(frame, t2 + 600 * S)
            time.sleep(0.05)
        assert graph.wait("plant", 240.0) == 0, graph.processes["plant"].output()[-3000:]
        time.sleep(2.5)  # a diagnostics period or two after the last event
        yield graph, probe
    finally:
        probe.close()
        graph.stop_all()


def _parts(probe: Probe) -> list[str]:
    with probe.cond:
        return [m.workpiece_id for m in probe.received[topics.PRESS_EVENTS.name]
                if m.phase == Phase.TRANSPORT_START and not m.workpiece_id.startswith("fake")]


def test_far_future_frames_are_rejected_and_every_real_frame_still_counts(attacked):
    graph, probe = attacked
    parts = _parts(probe)
    assert len(parts) == 2
    with probe.cond:
        contours = [m for m in probe.received[topics.SURFACE_TEMPERATURE.name]
                    if m.workpiece_id in parts]
    assert len(contours) == 6
    assert all(c.valid for c in contours), [(c.workpiece_id, c.contour_index, c.detail)
                                            for c in contours if not c.valid]
    log = graph.processes["soft_sensor"].output() + probe.diagnostics_text()
    assert "ahead of" in log and "days ahead" in log, log[-3000:]


def test_an_event_flood_does_not_evict_the_part_being_forged(attacked):
    graph, probe = attacked
    parts = _parts(probe)
    spec = load_spec()
    with probe.cond:
        commands = list(probe.received[topics.WAIT_TIME_CMD.name])
        truth = {m.workpiece_id: m for m in probe.received[topics.GROUND_TRUTH.name]
                 if m.stroke_index == layout.N_STROKES}
    for wp in parts:
        mine = sorted((m for m in commands if m.workpiece_id == wp), key=lambda m: m.stroke_index)
        assert [m.stroke_index for m in mine] == [1, 2, 3], wp
        assert not any(m.fallback for m in mine), [m.detail for m in mine]
        grain = convert.fields_from_msg(truth[wp]).data[layout.GRAIN_SIZE][spec.mask]
        assert float(grain.max()) < spec.grain_size_limit_um, (wp, float(grain.max()))
    for node in ("mpc", "soft_sensor"):
        events = statuses(probe, f"/guards_attack/{node}: events")
        assert events, f"{node} reported nothing about its event sources"
        assert any(level(s) == 2 and "2 publishers" in s.message and "probe" in s.message
                   for s in events), [s.message for s in events]
        values = {kv.key: kv.value for kv in events[-1].values}
        assert int(values["unknown_workpiece_events"]) >= 1, values
    assert all(p.running() for n, p in graph.processes.items() if n != "plant")


# ---------------------------------------------------------------------- the camera
@pytest.fixture(scope="module")
def miscalibrated(tmp_path_factory: pytest.TempPathFactory
                  ) -> Iterator[tuple[NodeGraph, Probe, list[Any]]]:
    """The soft sensor with no camera for a while, then a 16UC1 camera counting from 0 K
    (offset 2731.5) read with the node's default offset 1000 (0 C)."""
    ns = "guards_camera"
    root: Path = tmp_path_factory.mktemp("guards_camera")
    graph = NodeGraph(root / "logs", dict(os.environ), ns, {
        "plant": plant({"image_encoding": "16UC1", "raw_scale": 10.0, "raw_offset": 2731.5}),
        # a generous grace for the frame: this test is about its scale, not its timing (on a
        # loaded machine a 16UC1 frame once arrived after the default 0.5 s)
        "soft_sensor": {"use_sim_time": True, "frame_timeout_s": 2.0,
                        "diagnostics_period_s": 0.5, "frame_grace_s": 3.0},
        "mpc": {"use_sim_time": True}})
    probe = Probe(ns)
    try:
        start_controller(graph, probe)
        dead = probe.wait_for(topics.DIAGNOSTICS.name, lambda a: any(
            s.name == f"/{ns}/soft_sensor" and "no IR frame" in s.message for s in a.status),
            30.0)
        graph.start(["plant"])
        assert graph.wait("plant", 240.0) == 0, graph.processes["plant"].output()[-3000:]
        time.sleep(1.5)
        yield graph, probe, list(dead.status)
    finally:
        probe.close()
        graph.stop_all()


def test_a_dead_camera_shows_on_diagnostics_before_the_first_stroke(miscalibrated):
    _, _probe, [status] = miscalibrated
    assert level(status) == 1 and "no IR frame received since start" in status.message
    values = {kv.key: kv.value for kv in status.values}
    # reported before the press was even started, with no /clock to drive the node's timers
    assert values["frame_rate_hz"] == "0.00" and values["last_frame_age_s"] == "never"


def test_a_wrongly_scaled_camera_gives_implausible_contours_and_the_mpc_falls_back(
        miscalibrated):
    graph, probe, _ = miscalibrated
    with probe.cond:
        contours = list(probe.received[topics.SURFACE_TEMPERATURE.name])
        commands = list(probe.received[topics.WAIT_TIME_CMD.name])
    assert len(contours) == 3 and len(commands) == 3
    for contour in contours:
        assert not contour.valid and contour.detail.startswith("implausible contour"), \
            contour.detail
    first = next(c for c in commands if c.stroke_index == 1)
    assert first.fallback and "missing" in first.detail
    sensor = statuses(probe, "/guards_camera/soft_sensor")
    assert any(level(s) == 1 and "implausible contour" in s.message for s in sensor), \
        [s.message for s in sensor][-5:]
    assert "raw_offset" in graph.processes["soft_sensor"].output()
    rates = [float({kv.key: kv.value for kv in s.values}["frame_rate_hz"]) for s in sensor]
    assert max(rates) > 0.0  # the frames did arrive: the camera is alive, its scale is wrong
    assert np.isfinite(rates).all()
