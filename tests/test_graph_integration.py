"""The node graph across processes: plant, soft sensor, MPC and recorder nodes, each its own
OS process, on this test run's isolated domain (conftest), one lockstep cycle of the paper's
disturbance case, judged from the recorded bag; the plant's simulated lab measures the part
and the controller learns from it."""

from __future__ import annotations

import os
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from deepforge_ros import layout
from deepforge_ros.commands.run import bag_messages
from deepforge_ros.control.closed_loop import PAPER_CASE, ClosedLoop, ScenarioResult
from deepforge_ros.control.mpc import MPCSettings
from deepforge_ros.graph import topics
from deepforge_ros.io import run_report
from deepforge_ros.launching import NodeGraph
from deepforge_ros.model.inference import SoftSensor

NAMESPACE = "press1"
NODES = ("recorder", "mpc", "soft_sensor", "plant")
# Per lockstep cycle: events 1 + 3 x 3 + 1; frames at s0, s1, s2 and before the quench.
EXPECTED_PER_CYCLE = {
    topics.PRESS_EVENTS.name: 11, topics.IR_IMAGE.name: 4, topics.SURFACE_TEMPERATURE.name: 3,
    topics.FIELDS.name: 3, topics.GROUND_TRUTH.name: 3, topics.WAIT_TIME_CMD.name: 3,
    topics.GRAIN_SIZE_IMAGE.name: 3, topics.PART_MEASUREMENTS.name: 1,
}


def run_graph(root: Path, encoding: str = "32FC1") -> Path:
    """One lockstep cycle of the paper's case, its part measured by the plant's lab; returns
    the bag directory (the controller's correction state beside it, its own)."""
    bag = root / "bag"
    overrides = {
        "plant": {"mode": "lockstep", "scenario": "paper", "cycles": 1,
                  "image_encoding": encoding, "exit_when_done": True,
                  "expected_nodes": ["soft_sensor", "mpc", "recorder"], "graph_wait_s": 60.0,
                  "lab_every_n": 1},
        "soft_sensor": {"use_sim_time": True},
        "mpc": {"use_sim_time": True, "correction_file": str(root / "grain_correction.json")},
        "recorder": {"output_dir": str(bag)},
    }
    with NodeGraph(root / "logs", dict(os.environ), NAMESPACE, overrides) as graph:
        graph.start(NODES)
        code = graph.wait("plant", 180.0)
        logs = {n: p.output()[-3000:] for n, p in graph.processes.items()}
        assert code == 0, f"plant_node did not finish cleanly ({code}):\n{logs}"
        time.sleep(0.5)
        codes = graph.stop_all(order=("soft_sensor", "mpc", "recorder"))
    assert all(c == 0 for c in codes.values()), (codes, logs)
    assert any(bag.glob("*.mcap")), f"no bag written: {logs['recorder']}"
    return bag


@pytest.fixture(scope="module")
def bag_32fc1(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_graph(tmp_path_factory.mktemp("graph32"))


@pytest.fixture(scope="module")
def report(bag_32fc1: Path) -> run_report.CycleReport:
    presses = run_report.read_run(bag_messages(bag_32fc1))
    assert list(presses) == [f"/{NAMESPACE}"]
    [cycle] = presses[f"/{NAMESPACE}"].cycles.values()
    return cycle


def test_a_lockstep_cycle_gives_three_commands_and_fields_for_each_stroke(
        report: run_report.CycleReport) -> None:
    assert report.quenched and not report.aborted
    assert sorted(report.commands) == [1, 2, 3]
    assert sorted(report.predicted) == [1, 2, 3] and sorted(report.truth) == [1, 2, 3]
    assert not any(c.fallback for c in report.commands.values())
    assert report.applied_waits_s[1] == PAPER_CASE.forced_first_wait_s  # the disturbance
    for k in (2, 3):
        assert report.applied_waits_s[k] == report.commands[k].wait_time_s
        assert not report.default_waits[k]


@pytest.fixture(scope="module")
def reference() -> ScenarioResult:
    """The same case at library level (`deepforge closed-loop`)."""
    return ClosedLoop(SoftSensor.load(), MPCSettings()).run(PAPER_CASE, "mpc")


def test_the_graph_takes_the_library_closed_loop_decisions(
        report: run_report.CycleReport, reference: ScenarioResult) -> None:
    """Same plant, camera noise stream, model and controller as `deepforge closed-loop`:
    the processes must reproduce its waits and its verdict on the plant."""
    assert [report.applied_waits_s[k] for k in (1, 2, 3)] == reference.waits_s
    truth = report.truth[3].data[layout.GRAIN_SIZE]
    np.testing.assert_allclose(truth, reference.final_grain_um, rtol=1e-5)
    assert MPCSettings().spec.met(truth) == reference.spec_met


def test_the_soft_sensor_node_publishes_the_library_bound_and_checks(
        report: run_report.CycleReport, reference: ScenarioResult) -> None:
    """The recorded fields carry the bound and the contour checks the library computes for
    the same part (``closed_loop.sensor_view``: SoftSensor.estimate on the same contours);
    the node's contours travel as float32, the library's stay float64 (1e-5 relative)."""
    view = reference.sensor
    assert view is not None and view["grain_a_upper_um"] is not None
    final = report.predicted[3].uncertainty
    assert final is not None and final.coverage == pytest.approx(view["level"])
    assert final.grain_a_upper_um == pytest.approx(view["grain_a_upper_um"], rel=1e-4)
    checks = [report.predicted[k].uncertainty for k in (2, 3)]
    assert [c.consistency for c in checks if c] == pytest.approx(view["consistency"], rel=1e-4)
    assert [c.consistency_threshold for c in checks if c] == pytest.approx(view["thresholds"],
                                                                          rel=1e-6)
    assert final.mismatch_alarm == view["alarm"]
    summary = report.summary(MPCSettings().spec)
    assert summary["predicted_grain_a_upper_um"] == pytest.approx(view["grain_a_upper_um"],
                                                                  rel=1e-4)


def test_the_bag_decodes_with_rosbags_and_counts_match_what_was_published(
        bag_32fc1: Path) -> None:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag_32fc1]) as reader:
        counts: Counter[str] = Counter()
        for connection, _, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            counts[connection.topic] += 1
            if connection.msgtype == "deepforge_msgs/msg/WaitTimeCommand":
                assert msg.workpiece_id.startswith(NAMESPACE)
                assert len(msg.planned_wait_times_s) == 4 - msg.stroke_index
        types = {c.topic: c.msgtype for c in reader.connections}
    for name, expected in EXPECTED_PER_CYCLE.items():
        absolute = topics.resolve(name, NAMESPACE)
        assert counts[absolute] == expected, (name, counts)
        assert types[absolute] == topics.topic_by_name(name).type
    assert counts[topics.CLOCK.name] == 7  # lockstep: a tick per transport, stroke and wait
    assert counts[topics.DIAGNOSTICS.name] >= 1


def test_the_lab_measures_the_part_and_the_controller_learns_from_it(
        bag_32fc1: Path, report: run_report.CycleReport) -> None:
    """The plant's lab measures the true final field at every node of field A; the MPC
    applies it against the soft sensor's y3 and the recorded correction says so."""
    from deepforge_ros.control.correction import GrainCorrection
    from deepforge_ros.graph import decode
    from deepforge_ros.io.bag import bag_decoder

    decoder = bag_decoder(bag_32fc1)
    corrections = [decode.correction_from_msg(decoder(t, data))
                   for name, t, data, _ in bag_messages(bag_32fc1)
                   if name == topics.resolve(topics.GRAIN_CORRECTION.name, NAMESPACE)]
    assert corrections[0].measurements == 0  # the prior at start, before the first decision
    final = corrections[-1]
    assert final.measurements == 1 and final.last_workpiece_id == report.workpiece_id
    spec = MPCSettings().spec
    truth = report.truth[3].data[layout.GRAIN_SIZE][spec.mask].max()
    predicted = report.predicted[3].data[layout.GRAIN_SIZE][spec.mask].max()
    assert final.last_residual_um == pytest.approx(float(truth) - float(predicted), abs=1e-4)
    assert report.measured_max_grain_a_um == pytest.approx(float(truth))
    assert report.measurement_residual_um == pytest.approx(final.last_residual_um)
    assert report.correction is not None and report.correction.measurements == 0
    state = GrainCorrection.load(bag_32fc1.parent / "grain_correction.json", NAMESPACE)
    assert state.measurements == 1 and state.mean_um == pytest.approx(final.bias_um)
    row = report.summary(spec)
    assert row["measured"] and row["correction"]["margin_um"] == pytest.approx(
        corrections[0].margin_um)


def test_soft_sensor_fields_agree_with_the_ground_truth(report: run_report.CycleReport) -> None:
    """Within a few times the shipped model's test-split MAE (models/README.md: temperature
    1.3 C, grain size 0.31 um, recrystallized fraction 0.006) on contours extracted from noisy
    IR frames (2 K), not from the plant's true surface."""
    limits = {layout.TEMPERATURE: 6.0, layout.RECRYSTALLIZED_FRACTION: 0.03,
              layout.GRAIN_SIZE: 1.5, layout.EQPLAST: 0.01}
    for k in (1, 2, 3):
        error = np.abs(report.predicted[k].data - report.truth[k].data).mean(axis=(1, 2))
        for channel, limit in limits.items():
            assert error[channel] < limit, (k, layout.CHANNELS[channel], error[channel])


def test_replay_rerun_reproduces_the_recorded_decisions(bag_32fc1: Path) -> None:
    import json
    import subprocess

    result = subprocess.run(["deepforge", "replay", str(bag_32fc1), "--rerun", "--json"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    diff = json.loads(result.stdout)
    press = diff["presses"][f"/{NAMESPACE}"]
    assert diff["identical"] and len(press["decisions"]) == 3
    assert all(d["same"] and d["recorded"] == d["rerun"] for d in press["decisions"])
    assert press["contours"]["compared"] == 3 and press["contours"]["max_abs_diff_c"] < 1e-3
    assert press["fields"]["compared"] == 3 and press["fields"]["max_abs_diff"] < 1e-3


def test_a_16uc1_camera_feed_gives_the_same_decisions(
        report: run_report.CycleReport, tmp_path: Path) -> None:
    bag = run_graph(tmp_path, "16UC1")
    [raw] = run_report.read_run(bag_messages(bag))[f"/{NAMESPACE}"].cycles.values()
    assert [raw.commands[k].planned_wait_times_s for k in (1, 2, 3)] == [
        report.commands[k].planned_wait_times_s for k in (1, 2, 3)]
    assert [raw.applied_waits_s[k] for k in (1, 2, 3)] == [
        report.applied_waits_s[k] for k in (1, 2, 3)]
