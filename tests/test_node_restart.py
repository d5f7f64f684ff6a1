"""Killed nodes (SIGKILL mid-cycle) and their restart: the press bridges the gap with the last
valid plan (or its safe default) and never stalls; the restarted node rejoins (the MPC from the
events and contours kept by their publishers, the soft sensor with the next frame that reaches
it); a killed recorder's bag is readable up to its last chunk; Fast DDS shared memory left by
the dead processes is cleaned."""

from __future__ import annotations

import os
import re
import subprocess
import time
from pathlib import Path

import pytest

from deepforge_ros.commands.run import bag_messages
from deepforge_ros.graph import topics
from deepforge_ros.graph.data import Phase
from deepforge_ros.io import run_report
from deepforge_ros.launching import NodeGraph
from tests.graph_probe import Probe

NODES = ("recorder", "mpc", "soft_sensor", "plant")


RESTART_CYCLES = 12
OUTPUT = {"mpc": topics.WAIT_TIME_CMD.name, "soft_sensor": topics.SURFACE_TEMPERATURE.name}


def graph_for(root: Path, namespace: str, cycles: int) -> NodeGraph:
    return NodeGraph(root / "logs", dict(os.environ), namespace, {
        "plant": {"mode": "lockstep", "command_timeout_s": 3.0, "scenario": "custom",
                  "cycles": cycles, "exit_when_done": True,
                  "expected_nodes": ["soft_sensor", "mpc", "recorder", "probe"]},
        "soft_sensor": {"use_sim_time": True}, "mpc": {"use_sim_time": True},
        "recorder": {"output_dir": str(root / "bag"), "flush_period_s": 0.5}})


def shm_clean() -> str:
    return subprocess.run(["fastdds", "shm", "clean"], capture_output=True, text=True,
                          timeout=30, check=False).stdout


@pytest.mark.parametrize("victim", ["mpc", "soft_sensor"])
def test_a_killed_node_is_bridged_by_the_press_and_rejoins_after_restart(tmp_path, victim):
    namespace = f"restart_{victim}"
    # A cycle with a node down takes ~0.7 s, a restart 3-8 s: enough cycles begin after it.
    graph = graph_for(tmp_path, namespace, cycles=RESTART_CYCLES)
    probe = Probe(namespace)
    try:
        graph.start(NODES)
        first = probe.wait_for(topics.WAIT_TIME_CMD.name, lambda m: m.stroke_index == 1, 120.0)
        wp1 = first.workpiece_id
        assert graph.kill(victim) == -9
        assert re.search(r"[1-9]\d* zombie segments cleaned", shm_clean())
        graph.start([victim])
        # The press goes on meanwhile; the node takes seconds to start (more on a loaded
        # machine). Cycles that begin once it is ready and matched are its to serve.
        assert graph.wait_for_output(victim, "ready", 60.0), graph.processes[victim].output()
        # Ready is not matched: the node serves a cycle once it receives its inputs (a
        # restarted soft sensor that discovers the camera late misses a frame, and that cycle's
        # decision 1 falls back, correctly). Its first output after the restart says its
        # inputs arrive: cycles that begin after that are its to serve.
        output = OUTPUT[victim]
        with probe.cond:
            before = len(probe.received[output])
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            with probe.cond:
                if len(probe.received[output]) > before:
                    break
            time.sleep(0.05)
        time.sleep(0.5)
        with probe.cond:
            begun = {m.workpiece_id for m in probe.received[topics.PRESS_EVENTS.name]
                     if m.phase == Phase.TRANSPORT_START}
        end2 = probe.wait_for(topics.PRESS_EVENTS.name, lambda m: m.workpiece_id == wp1
                              and m.phase == Phase.WAIT_END and m.stroke_index == 2, 60.0)
        # Without a decision for wait 2 the press used command 1's plan (valid, bounded).
        assert not end2.wait_time_is_default and "plan of an earlier command" in end2.detail
        assert end2.wait_time_s == first.planned_wait_times_s[1]
        assert graph.wait("plant", 180.0) == 0, graph.processes["plant"].output()[-2000:]
        time.sleep(0.5)
    finally:
        probe.close()
        graph.stop_all()
    presses = run_report.read_run(bag_messages(tmp_path / "bag"))
    cycles = presses[f"/{namespace}"].cycles
    assert len(cycles) == RESTART_CYCLES and all(c.quenched for c in cycles.values())
    # The restarted node serves every cycle begun after it was ready: three optimized
    # decisions each, all applied.
    served = [c for wp, c in cycles.items() if wp not in begun]
    assert served, f"no cycle began after the restart ({sorted(begun)})"
    for cycle in served:
        assert sorted(cycle.commands) == [1, 2, 3]
        assert not any(c.fallback for c in cycle.commands.values()), cycle.commands
        assert all(not cycle.default_waits[k] for k in (1, 2, 3))
    assert "ready" in (tmp_path / "logs" / f"{victim}.2.log").read_text()


def test_a_killed_recorder_leaves_a_bag_readable_to_its_last_chunk(tmp_path):
    from rosbags.highlevel import AnyReader

    namespace = "restart_recorder"
    graph = graph_for(tmp_path, namespace, cycles=3)
    probe = Probe(namespace)
    try:
        graph.start(NODES)
        probe.wait_for(topics.PRESS_EVENTS.name, lambda m: m.phase == Phase.QUENCH, 120.0)
        time.sleep(1.5)  # past one flush period: the first cycle is in a closed chunk
        killed_at = time.time_ns()
        assert graph.kill("recorder") == -9
        assert graph.wait("plant", 180.0) == 0  # the press does not depend on the recorder
    finally:
        probe.close()
        graph.stop_all()
    bag = tmp_path / "bag"
    assert not (bag / "metadata.yaml").exists()  # never finalized
    messages = list(bag_messages(bag))
    first = run_report.read_run(iter(messages))[f"/{namespace}"]
    done = [c for c in first.cycles.values() if c.quenched]
    assert done and sorted(done[0].commands) == [1, 2, 3] and 3 in done[0].truth
    assert max(m[3] for m in messages) <= killed_at
    with AnyReader([next(bag.glob("*.mcap"))]) as reader:  # the independent reader agrees
        assert sum(1 for _ in reader.messages()) == len(messages)
