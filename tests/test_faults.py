"""Bad input and bad commands across processes: every fault has a defined outcome (a clear
reason in the message and on /diagnostics, the safe default, no crash)."""

from __future__ import annotations

import math
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sensor_msgs.msg import Image

from deepforge_ros.graph import topics
from deepforge_ros.graph.data import Command, Phase
from deepforge_ros.launching import NodeGraph, executable
from tests.frames import billet_frame_s0
from tests.graph_probe import Probe, S

FALLBACK_WAIT_S = 10.0


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return billet_frame_s0(seed=5)


@pytest.fixture(scope="module")
def sensor_graph(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[NodeGraph, Probe]]:
    """soft_sensor_node + mpc_node; the test process is the press and the camera."""
    root = tmp_path_factory.mktemp("faults")
    # The nodes run on the wall clock, so the test press stamps on it too; its parts are 20 s
    # of stamps apart (faster than the wall clock runs), hence the wider stamp limit ahead.
    graph = NodeGraph(root / "logs", dict(os.environ), "faults",
                      {"soft_sensor": {"frame_grace_s": 0.3, "max_stamp_ahead_s": 3600.0},
                       "mpc": {}})
    graph.start(["soft_sensor", "mpc"])
    probe = Probe("faults")
    try:
        for node in ("soft_sensor", "mpc"):
            assert graph.wait_for_output(node, "ready", 60.0), graph.processes[node].output()
        probe.wait_matched(topics.PRESS_EVENTS.name, 2)
        probe.wait_matched(topics.IR_IMAGE.name, 1)
        yield graph, probe
    finally:
        probe.close()
        graph.stop_all()


_counter = iter(range(1, 10_000))
_last_t = [0]


def stroke_start(probe: Probe, image: np.ndarray | Image | None, age_s: float = 0.0,
                 encoding: str = "32FC1") -> tuple[str, int]:
    """A new workpiece up to STROKE_START 1, with ``image`` taken ``age_s`` before it."""
    n = next(_counter)
    t = _last_t[0] = max(time.time_ns() // S * S, _last_t[0] + 20 * S)
    wp = f"faults-{n:06d}"
    probe.event(wp, 0, Phase.TRANSPORT_START, t, transport_time_s=10.0,
                nominal_oven_temperature_c=1200.0)
    t += 10 * S
    if image is not None:
        probe.frame(image, t - int(age_s * S), encoding)
    probe.event(wp, 1, Phase.STROKE_START, t, upsetting_time_s=0.1, transport_time_s=10.0)
    return wp, t


def delivered(probe: Probe, image: np.ndarray, age_s: float = 0.0) -> tuple[str, object]:
    """A stroke start whose frame reached the soft sensor. Best-effort frames can be lost on
    a loaded host (and just after matching, while the subscriber's side of discovery
    completes): a lost one shows as 'no IR frame received', so try again, a few times."""
    for _ in range(5):
        wp, _ = stroke_start(probe, image, age_s)
        contour = contour_of(probe, wp)
        if "no IR frame" not in contour.detail:
            break
    return wp, contour


def contour_of(probe: Probe, wp: str) -> object:
    return probe.wait_for(topics.SURFACE_TEMPERATURE.name, lambda m: m.workpiece_id == wp)


def command_of(probe: Probe, wp: str, k: int = 1) -> object:
    return probe.wait_for(topics.WAIT_TIME_CMD.name,
                          lambda m: m.workpiece_id == wp and m.stroke_index == k)


def test_a_good_frame_gives_a_valid_contour_and_an_optimized_command(sensor_graph, frame):
    _, probe = sensor_graph
    wp, contour = delivered(probe, frame)
    assert contour.valid and min(contour.temperature_c) > 900.0
    command = command_of(probe, wp)
    assert not command.fallback and len(command.planned_wait_times_s) == 3


def _raw(frame: np.ndarray, **changes: object) -> Image:
    from deepforge_ros.nodes import convert

    msg = convert.temperature_image(frame, 0, "32FC1", 10.0, 1000.0)
    for key, value in changes.items():
        setattr(msg, key, value)
    return msg


@pytest.mark.parametrize(("case", "reason"), [
    ("nan", "NaN/inf pixels"),
    ("inf", "NaN/inf pixels"),
    ("encoding", "unsupported encoding"),
    ("size", "payload has"),
    ("empty", "empty image"),
    ("range", "outside the physical range"),
])
def test_bad_frames_are_rejected_and_the_controller_falls_back(sensor_graph, frame, case,
                                                               reason):
    graph, probe = sensor_graph
    bad: np.ndarray | Image
    encoding = "32FC1"
    if case in ("nan", "inf"):
        bad = frame.copy()
        bad[100:140, 140:180] = math.nan if case == "nan" else math.inf
    elif case == "encoding":
        bad = _raw(frame, encoding="bgr8")
    elif case == "size":
        bad = _raw(frame, height=frame.shape[0] + 7)
    elif case == "empty":
        bad = _raw(frame, height=0, width=0, step=0, data=b"")
    else:  # a camera whose counts were read with the wrong scale: 16UC1 at 100 counts/K
        bad, encoding = frame * 10.0, "16UC1"
    wp, t = stroke_start(probe, bad, encoding=encoding)
    if isinstance(bad, Image):
        bad.header.stamp.sec, bad.header.stamp.nanosec = divmod(t, S)
    contour = contour_of(probe, wp)
    assert not contour.valid and not any(contour.temperature_c)
    command = command_of(probe, wp)
    assert command.fallback and command.wait_time_s == FALLBACK_WAIT_S
    assert "missing" in command.detail
    diagnostics = probe.diagnostics_text() + graph.processes["soft_sensor"].output()
    assert reason in diagnostics or reason in contour.detail, (contour.detail, diagnostics[-800:])
    assert graph.processes["soft_sensor"].running() and graph.processes["mpc"].running()


def test_stale_and_missing_frames_give_invalid_contours(sensor_graph, frame):
    _, probe = sensor_graph
    wp, stale = delivered(probe, frame, age_s=5.0)
    assert not stale.valid and "old" in stale.detail and stale.frame_age_s == pytest.approx(5.0)
    wp, _ = stroke_start(probe, None)
    missing = contour_of(probe, wp)
    assert not missing.valid
    assert command_of(probe, wp).fallback


def test_duplicated_and_out_of_order_events_are_ignored(sensor_graph, frame):
    graph, probe = sensor_graph
    wp, t = stroke_start(probe, frame)
    first = command_of(probe, wp)
    probe.event(wp, 1, Phase.STROKE_START, t, upsetting_time_s=0.1, transport_time_s=10.0)
    probe.event(wp, 3, Phase.WAIT_END, t + S, wait_time_s=10.0, transport_time_s=10.0)
    probe.wait_for(topics.DIAGNOSTICS.name, lambda a: any(
        "out of order" in s.message for s in a.status))
    probe.wait_for(topics.DIAGNOSTICS.name, lambda a: any(
        "duplicate" in s.message for s in a.status))
    commands = [m for m in probe.received[topics.WAIT_TIME_CMD.name] if m.workpiece_id == wp]
    assert commands == [first]  # decided once
    assert all(p.running() for p in graph.processes.values())


# ---------------------------------------------------------------------- the press
@pytest.fixture
def press(tmp_path: Path) -> Iterator[tuple[NodeGraph, Probe]]:
    """plant_node alone (realtime x10); the test process is the controller."""
    graph = NodeGraph(tmp_path / "logs", dict(os.environ), "press_faults",
                      {"plant": {"mode": "realtime", "real_time_factor": 10.0,
                                 "scenario": "custom", "forced_first_wait_s": -1.0,
                                 "expected_nodes": ["probe"], "graph_wait_s": 30.0,
                                 "publish_ground_truth": False}})
    probe = Probe("press_faults")
    graph.start(["plant"])
    try:
        yield graph, probe
    finally:
        probe.close()
        graph.stop_all()


def test_the_press_rejects_unsafe_commands_and_applies_its_default(press):
    graph, probe = press
    start = probe.wait_for(topics.PRESS_EVENTS.name,
                           lambda m: m.phase == Phase.STROKE_START and m.stroke_index == 1)
    wp = start.workpiece_id
    bad = [Command(0, wp, 1, math.nan, (math.nan, 5.0, 5.0)),
           Command(0, wp, 1, -5.0, (-5.0, 5.0, 5.0)),
           Command(0, wp, 1, 300.0, (300.0, 5.0, 5.0)),
           Command(0, wp, 2, 20.0, (20.0, 20.0)),
           Command(0, "another-part", 1, 20.0, (20.0, 20.0, 20.0)),
           Command(0, wp, 1, 20.0, (25.0, 20.0, 20.0))]
    for command in bad:
        probe.command(command)
    end = probe.wait_for(topics.PRESS_EVENTS.name,
                         lambda m: m.phase == Phase.WAIT_END and m.stroke_index == 1, 30.0)
    assert end.wait_time_is_default and end.wait_time_s == 10.0
    log = graph.processes["plant"].output()
    for reason in ("non-finite", "outside the press's bounds", "the press is at stroke 1",
                   "holds", "differs from its plan"):
        assert reason in log, reason
    # Too late: wait 2 is 10 s by default; a command of 5 s sent after more than 5 s of it.
    stroke_end = probe.wait_for(topics.PRESS_EVENTS.name,
                                lambda m: m.phase == Phase.STROKE_END and m.stroke_index == 2)
    import time

    time.sleep(0.8)  # 8 s of sim time at x10
    probe.command(Command(0, wp, 2, 5.0, (5.0, 5.0)))
    end2 = probe.wait_for(topics.PRESS_EVENTS.name,
                          lambda m: m.phase == Phase.WAIT_END and m.stroke_index == 2, 30.0)
    assert stroke_end.wait_time_s == 10.0 and end2.wait_time_s == 10.0
    assert "too late" in graph.processes["plant"].output()
    # A valid command in time is applied.
    probe.wait_for(topics.PRESS_EVENTS.name,
                   lambda m: m.phase == Phase.STROKE_START and m.stroke_index == 3)
    probe.command(Command(0, wp, 3, 15.0, (15.0,)))
    end3 = probe.wait_for(topics.PRESS_EVENTS.name,
                          lambda m: m.phase == Phase.WAIT_END and m.stroke_index == 3, 30.0)
    assert end3.wait_time_s == 15.0 and not end3.wait_time_is_default
    assert graph.processes["plant"].running()


# ---------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("node", ["soft_sensor_node", "mpc_node"])
@pytest.mark.parametrize("kind", ["missing", "corrupt"])
def test_a_missing_or_corrupt_checkpoint_stops_the_node_with_the_reason(tmp_path, node, kind):
    path = tmp_path / "model.pt"
    if kind == "corrupt":
        path.write_bytes(os.urandom(4096))
    result = subprocess.run([str(executable(node)), "--ros-args", "-p",
                             f"checkpoint:={path}"], capture_output=True, text=True,
                            timeout=120, env=dict(os.environ))
    assert result.returncode == 2, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert "cannot start" in line and str(path) in line
    assert ("not found" if kind == "missing" else "corrupt") in line


def test_an_invalid_parameter_stops_the_node_and_names_it(tmp_path):
    result = subprocess.run([str(executable("mpc_node")), "--ros-args", "-p",
                             "optimizer:=simplex"], capture_output=True, text=True, timeout=120,
                            env=dict(os.environ))
    assert result.returncode == 2
    assert "optimizer" in result.stderr and "simplex" in result.stderr
