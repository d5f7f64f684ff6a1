"""Learning from measured parts on the ROS graph: a real ``mpc_node`` process keeps the soft
sensor's final prediction of a part (published by a second participant, the probe, with the
part's press events), `deepforge measure` (a real subprocess) sends a CSV measurement of it, the
controller publishes the updated correction (the bias the library computes from the same
numbers), persists it and republishes it after a restart; malformed measurements from another
participant are refused with the reason on /diagnostics and change nothing. Plus the plain
parts: the message conversions, the controller's keeper of the correction and the simulated
lab, in one process."""

from __future__ import annotations

import math
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from deepforge_msgs.msg import GrainCorrection as GrainCorrectionMsg
from deepforge_msgs.msg import PartMeasurement
from rclpy.serialization import deserialize_message, serialize_message

from deepforge_ros import layout
from deepforge_ros.control.correction import (
    GrainCorrection,
    Measurement,
    MeasurementError,
    all_nodes,
    read_measurements_csv,
)
from deepforge_ros.graph import topics
from deepforge_ros.graph.data import CorrectionStatus, Event, Fields, Phase, Source
from deepforge_ros.graph.learning import HELD_MAX, CorrectionKeeper, SimulatedLab, press_id_of
from deepforge_ros.launching import NodeGraph
from deepforge_ros.nodes import convert
from deepforge_ros.spec import load_spec
from tests.graph_probe import Probe

ROOT = Path(__file__).resolve().parents[1]
DEEPFORGE = ROOT / "install" / "deepforge_ros" / "lib" / "deepforge_ros" / "deepforge"
NAMESPACE = "measure1"
WAITS_S = (10.0, 5.0, 20.0)
SPEC = load_spec()
WARN = 1


def predicted_grain(offset: float = 0.0) -> np.ndarray:
    """A smooth predicted final grain-size field (21, 11), float32-exact as a message."""
    rows, cols = np.meshgrid(np.arange(layout.N_ROWS), np.arange(layout.N_COLS), indexing="ij")
    grain = 30.0 + offset + 0.25 * rows - 0.125 * cols
    return grain.astype(np.float32).astype(np.float64)


def fields_of(workpiece: str, k: int, grain: np.ndarray, stamp_ns: int = 1) -> Fields:
    data = np.zeros(layout.STATE_SHAPE, dtype=np.float32)
    data[layout.TEMPERATURE] = 1000.0
    data[layout.GRAIN_SIZE] = grain
    return Fields(stamp_ns, workpiece, k, Source.SOFT_SENSOR, "test-model", data)


def wait_ends(workpiece: str, waits: tuple[float, ...] = WAITS_S) -> list[Event]:
    return [Event(10 + k, workpiece, k, Phase.WAIT_END, wait_time_s=w)
            for k, w in enumerate(waits, start=1)]


# ------------------------------------------------------------------ conversions (c)
def test_measurement_round_trips_through_cdr() -> None:
    rows, cols = all_nodes(SPEC)
    m = Measurement("press1-000001", (*rows[:5], 0), (*cols[:5], 10),
                    (31.5, 32.0, 33.25, 34.0, 35.5, 20.0), "ASTM E112",
                    1_797_000_000_000_000_001, "press1")
    msg = convert.measurement_to_msg(m, 123_000_000_456, "lab")
    back = deserialize_message(serialize_message(msg), PartMeasurement)
    assert convert.stamp_ns(back.header.stamp) == 123_000_000_456
    assert back.header.frame_id == "lab"
    assert convert.measurement_from_msg(back) == m


@pytest.mark.parametrize(("change", "reason"), [
    ({"grain_size_um": [math.nan]}, r"grain size nan um at node \(10, 0\) is outside"),
    ({"rows": [25]}, r"node \(25, 0\) is outside the 21 x 11 grid"),
    ({"rows": [10, 11]}, r"1 grain sizes for 2 rows and 1 columns"),
    ({"workpiece_id": " "}, "measurement without a workpiece id"),
    ({"grain_size_um": [0.035]}, r"grain size 0.035 um .* outside \[1, 1000\] um"),
])
def test_a_malformed_measurement_message_is_refused_with_one_line(change: dict[str, Any],
                                                                   reason: str) -> None:
    msg = PartMeasurement(workpiece_id="press1-000001", rows=[10], cols=[0],
                          grain_size_um=[33.0])
    for name, value in change.items():
        setattr(msg, name, value)
    with pytest.raises(MeasurementError, match=reason) as caught:
        convert.measurement_from_msg(msg)
    assert "\n" not in str(caught.value)
    with pytest.raises(MeasurementError):  # and it is never encoded either
        convert.measurement_to_msg(Measurement(msg.workpiece_id, tuple(msg.rows),
                                               tuple(msg.cols), tuple(msg.grain_size_um)))


def test_correction_round_trips_through_cdr() -> None:
    status = CorrectionStatus(5_000_000_123, "press1", 1.25, -0.5, 1.625, 0.1, 3.5, 4,
                              "press1-000004", 2.25, "press1-000004: measured")
    msg = deserialize_message(serialize_message(convert.correction_to_msg(status)),
                              GrainCorrectionMsg)
    assert convert.correction_from_msg(msg) == status
    none_yet = CorrectionStatus(1, "press1", 0.0, 0.0, 1.5, 0.0, 2.0, 0)
    back = convert.correction_from_msg(deserialize_message(
        serialize_message(convert.correction_to_msg(none_yet)), GrainCorrectionMsg))
    assert back.last_workpiece_id == "" and math.isnan(back.last_residual_um)


def test_measure_refuses_a_bad_csv_before_joining_the_graph(tmp_path: Path) -> None:
    csv = tmp_path / "lab.csv"
    csv.write_text("workpiece_id,row,col,grain_size_um\npress1-000001,10,3,33.0\n"
                   "press1-000001,25,3,34.0\n")  # a node outside the grid
    result = subprocess.run([str(DEEPFORGE), "measure", str(csv), "--timeout", "1"],
                            capture_output=True, text=True, timeout=60, env=dict(os.environ),
                            check=False)
    assert result.returncode == 2 and result.stdout == ""
    [line] = result.stderr.splitlines()
    assert line == (f"deepforge measure: {csv}:2: press1-000001: node (25, 3) is outside the "
                    "21 x 11 grid")


# ------------------------------------------------------------------ the keeper, in one process
def keeper_at(path: Path, risk: float | None = 0.1) -> CorrectionKeeper:
    keeper, _ = CorrectionKeeper.open(path, "press1", SPEC, risk, 2.0)
    return keeper


def lab_measurement(workpiece: str, grain: np.ndarray, bias: float = 2.0) -> Measurement:
    rows, cols = all_nodes(SPEC)
    return Measurement(workpiece, rows[:20], cols[:20],
                       tuple(float(grain[r, c]) + bias for r, c in zip(rows[:20], cols[:20],
                                                                       strict=True)),
                       "ASTM E112")


def test_the_keeper_applies_what_the_library_computes_and_saves_it(tmp_path: Path) -> None:
    keeper = keeper_at(tmp_path / "c.json")
    grain = predicted_grain()
    for event in wait_ends("wp-1"):
        assert not keeper.on_event(event).changed  # the waits alone record nothing
    assert keeper.on_fields(fields_of("wp-1", 3, grain)).changed
    outcome = keeper.on_measurement(lab_measurement("wp-1", grain), 7)
    assert outcome.changed and not outcome.warnings and "residual +2.00 um" in outcome.info[0]
    reference = GrainCorrection("press1")
    reference.record_prediction("wp-1", grain, WAITS_S[-1])
    reference.apply(lab_measurement("wp-1", grain), SPEC, 7)
    status = keeper.status(99)
    assert (status.bias_um, status.slope_um, status.spread_um) == pytest.approx(
        (reference.mean_um, reference.slope_um, reference.spread_um))
    assert status.margin_um == pytest.approx(reference.margin_um(0.1))
    assert (status.measurements, status.last_workpiece_id) == (1, "wp-1")
    assert status.last_residual_um == pytest.approx(2.0)
    assert GrainCorrection.load(tmp_path / "c.json").to_json() == reference.to_json()
    # the publisher's history delivers it again (a restarted controller): ignored, no warning
    again = keeper_at(tmp_path / "c.json").on_measurement(lab_measurement("wp-1", grain))
    assert not again.changed and not again.warnings and "delivered again" in again.info[0]
    # a different second measurement of the part is refused
    other = keeper.on_measurement(lab_measurement("wp-1", grain, bias=5.0))
    assert other.warnings == ["measurement refused: wp-1: a measurement of this part was "
                              "applied already"]


def test_a_measurement_faster_than_the_prediction_is_held_until_it_comes(tmp_path: Path
                                                                         ) -> None:
    keeper = keeper_at(tmp_path / "c.json")
    grain = predicted_grain()
    keeper.on_fields(fields_of("wp-1", 2, grain))
    held = keeper.on_measurement(lab_measurement("wp-1", grain))
    assert not held.changed and "held" in held.info[0]
    keeper.on_fields(fields_of("wp-1", 3, grain))  # y3 before WAIT_END 3: still waiting
    assert not keeper.on_event(wait_ends("wp-1")[0]).changed  # WAIT_END 1 is not the last
    assert keeper.correction.measurements == 0
    quench = Event(0, "wp-1", 3, Phase.QUENCH)  # other events do nothing
    assert not keeper.on_event(quench).changed
    done = [keeper.on_event(e) for e in wait_ends("wp-1")][-1]
    assert done.changed and keeper.correction.measurements == 1
    # another part's fields do not drop a held measurement (anyone can publish fields): it is
    # applied when its part's y3 and last wait come, and the status says it is waiting
    keeper.on_fields(fields_of("wp-2", 2, grain))
    keeper.on_measurement(lab_measurement("wp-2", grain))
    for other in ("wp-3", "wp-4"):
        assert not keeper.on_fields(fields_of(other, 1, grain)).warnings
    assert "1 measurement(s) held for their part's final prediction: wp-2" in (
        keeper.status(5).detail)
    assert keeper.values()["correction_measurements_held"] == 1
    keeper.on_fields(fields_of("wp-2", 3, grain))
    assert [keeper.on_event(e) for e in wait_ends("wp-2")][-1].changed
    assert keeper.correction.measurements == 2 and not keeper.held
    assert "held" not in keeper.status(6).detail
    # at most HELD_MAX wait: one more refuses the oldest
    waiting = [f"wp-h{i}" for i in range(HELD_MAX + 1)]
    outcomes = []
    for part in waiting:
        keeper.on_fields(fields_of(part, 2, grain))
        outcomes.append(keeper.on_measurement(lab_measurement(part, grain)))
    assert all(not o.warnings for o in outcomes[:-1])
    assert outcomes[-1].warnings == ["measurement refused: wp-h0: no final prediction of this "
                                     "part arrived while its measurement was held"]
    assert list(keeper.held) == waiting[1:]
    # an unknown part is refused at once, and the ground truth's fields are no prediction
    keeper.on_fields(Fields(1, "wp-9", 3, Source.GROUND_TRUTH, "fe-plant",
                            fields_of("wp-9", 3, grain).data))
    unknown = keeper.on_measurement(lab_measurement("wp-9", grain))
    assert unknown.warnings and "no prediction of this part is kept" in unknown.warnings[0]
    assert keeper.correction.measurements == 2 and "wp-9" not in keeper.correction.predictions


def test_a_failed_save_warns_and_keeps_the_state_in_memory(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("x")
    keeper = keeper_at(blocker / "c.json")  # its parent is a file: every save fails
    grain = predicted_grain()
    for event in wait_ends("wp-1"):
        keeper.on_event(event)
    recorded = keeper.on_fields(fields_of("wp-1", 3, grain))
    assert recorded.changed and recorded.warnings[0].startswith(
        f"correction not saved to {blocker / 'c.json'}: ")
    assert keeper.problem == recorded.warnings[0]
    applied = keeper.on_measurement(lab_measurement("wp-1", grain))
    assert applied.changed and keeper.correction.measurements == 1  # in memory it goes on
    assert keeper.problem in keeper.status(1).detail
    keeper.path = tmp_path / "c.json"  # room again (the disk was cleaned up)
    assert keeper.save().info == [f"correction saved to {tmp_path / 'c.json'} again"]
    assert not keeper.problem and GrainCorrection.load(keeper.path).measurements == 1


def test_a_corrupt_state_file_is_moved_aside_and_reported(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    path.write_text("{not json")
    keeper, note = CorrectionKeeper.open(path, "press1", SPEC, None, 2.0)
    assert note.startswith("correction state refused") and keeper.problem == note
    assert not path.exists() and list(tmp_path.glob("c.json.corrupt-*"))
    status = keeper.status(1)
    assert (status.risk, status.margin_um, status.measurements) == (0.0, 2.0, 0)  # fixed


def test_the_simulated_lab_measures_every_nth_part_late() -> None:
    lab = SimulatedLab(2, 1, "lab", SPEC, "press1")
    grains = {f"wp-{i}": predicted_grain(float(i)) for i in range(1, 6)}
    released = {wid: [m.workpiece_id for m in lab.part_finished(wid, grain, 1000 + i)]
                for i, (wid, grain) in enumerate(grains.items())}
    assert released == {"wp-1": [], "wp-2": [], "wp-3": ["wp-2"], "wp-4": [], "wp-5": ["wp-4"]}
    assert lab.flush(5000) == []
    lab = SimulatedLab(1, 5, "lab", SPEC, "press1")
    assert lab.part_finished("wp-1", grains["wp-1"], 7) == []
    [m] = lab.flush(9)
    rows, cols = all_nodes(SPEC)
    assert (m.rows, m.cols, m.press_id, m.measured_at_ns) == (rows, cols, "press1", 9)
    assert m.grain_size_um == tuple(grains["wp-1"][r, c] for r, c in zip(rows, cols,
                                                                         strict=True))
    assert not SimulatedLab(0, 0, "lab", SPEC).part_finished("wp-1", grains["wp-1"])
    assert press_id_of("/press1") == "press1" and press_id_of("/") == "press"


# ------------------------------------------------------------------ across processes (a, b)
@pytest.fixture(scope="module")
def controller(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[NodeGraph, Probe,
                                                                            Path]]:
    """mpc_node in its own process with its correction file in tmp, and a probe."""
    root = tmp_path_factory.mktemp("measure")
    path = root / "grain_correction.json"
    graph = NodeGraph(root / "logs", dict(os.environ), NAMESPACE,
                      {"mpc": {"correction_file": str(path), "diagnostics_period_s": 0.5}})
    probe = Probe(NAMESPACE)
    try:
        graph.start(["mpc"])
        assert graph.wait_for_output("mpc", "MPC ready", 120.0), graph.processes["mpc"].output()
        yield graph, probe, path
    finally:
        probe.close()
        graph.stop_all()


def level(status: Any) -> int:
    return status.level[0] if isinstance(status.level, bytes) else int(status.level)


def corrections(probe: Probe) -> list[Any]:
    with probe.cond:
        return list(probe.received[topics.GRAIN_CORRECTION.name])


def forge(probe: Probe, workpiece: str, grain: np.ndarray) -> None:
    """The press's events of one part and the soft sensor's y3, as the probe publishes them."""
    probe.wait_matched(topics.PRESS_EVENTS.name, 1)
    t = time.time_ns()
    probe.event(workpiece, 0, Phase.TRANSPORT_START, t, transport_time_s=10.0)
    for k, wait in enumerate(WAITS_S, start=1):
        probe.event(workpiece, k, Phase.STROKE_START, t + (10 * k) * 10**8,
                    upsetting_time_s=0.1, height_strain=0.3)
        probe.event(workpiece, k, Phase.STROKE_END, t + (10 * k + 1) * 10**8,
                    upsetting_time_s=0.1, wait_time_s=wait)
        probe.event(workpiece, k, Phase.WAIT_END, t + (10 * k + 2) * 10**8, wait_time_s=wait)
    probe.fields(convert.fields_to_msg(fields_of(workpiece, 3, grain, t + 33 * 10**8)))
    probe.event(workpiece, 3, Phase.QUENCH, t + 34 * 10**8)


def test_a_measured_part_updates_persists_and_survives_a_restart(
        controller: tuple[NodeGraph, Probe, Path], tmp_path: Path) -> None:
    graph, probe, path = controller
    start = probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: True, 30.0)
    assert start.press_id == NAMESPACE and start.measurements == 0 and start.risk == 0.1
    workpiece = f"{NAMESPACE}-test-000001"
    grain = predicted_grain()
    forge(probe, workpiece, grain)
    probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: workpiece in m.detail, 30.0)
    rows, cols = all_nodes(SPEC)
    picked = [(r, c) for r, c in zip(rows, cols, strict=True)][::23]
    csv = tmp_path / "lab.csv"
    lines = ["workpiece_id,row,col,grain_size_um,method,measured_at"]
    lines += [f"{workpiece},{r},{c},{grain[r, c] + 1.5 + 0.1 * i:.4f},ASTM E112,"
              "2026-12-22T09:00:00Z" for i, (r, c) in enumerate(picked)]
    lines.append(f"{workpiece},0,5,60.0,ASTM E112,2026-12-22T09:00:00Z")  # outside A
    csv.write_text("\n".join(lines) + "\n")
    result = subprocess.run([str(DEEPFORGE), "measure", str(csv), "--namespace", NAMESPACE,
                             "--timeout", "60"], capture_output=True, text=True, timeout=120,
                            env=dict(os.environ), check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    [line] = result.stdout.splitlines()
    assert line.startswith(f"{workpiece}: {len(picked) + 1} position(s)") and (
        f"/{NAMESPACE}/{topics.PART_MEASUREMENTS.name}" in line)
    applied = probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: m.measurements == 1, 30.0)
    # The same numbers through the library.
    [measurement] = read_measurements_csv(csv)
    reference = GrainCorrection(NAMESPACE)
    reference.record_prediction(workpiece, grain, WAITS_S[-1])
    update = reference.apply(measurement, SPEC)
    assert applied.last_workpiece_id == workpiece
    assert applied.last_residual_um == pytest.approx(update.residual_um)
    assert applied.bias_um == pytest.approx(reference.mean_um)
    assert applied.slope_um == pytest.approx(reference.slope_um)
    assert applied.spread_um == pytest.approx(reference.spread_um)
    assert applied.margin_um == pytest.approx(reference.margin_um(0.1))
    assert applied.bias_um > 0.0  # the parts are coarser than predicted: the bias says so
    on_disk = GrainCorrection.load(path, NAMESPACE)
    assert on_disk.measurements == 1 and on_disk.mean_um == pytest.approx(reference.mean_um)
    # Restart: the state comes back from the file.
    with probe.cond:
        probe.received[topics.GRAIN_CORRECTION.name].clear()
    assert graph.stop("mpc") == 0
    graph.start(["mpc"])
    again = probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: True, 120.0)
    assert again.measurements == 1 and again.bias_um == pytest.approx(applied.bias_um)
    assert again.last_workpiece_id == workpiece


def test_malformed_measurements_are_refused_with_the_reason_on_diagnostics(
        controller: tuple[NodeGraph, Probe, Path]) -> None:
    graph, probe, path = controller
    assert graph.wait_for_output("mpc", "MPC ready", 120.0)
    before = probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: True, 60.0)
    time.sleep(2.0)  # any republication after a restart has arrived
    count = len(corrections(probe))
    saved = path.read_bytes() if path.exists() else b""
    cases = [
        (PartMeasurement(workpiece_id=f"{NAMESPACE}-bad-1", rows=[10], cols=[3],
                         grain_size_um=[math.nan]), "grain size nan um at node (10, 3)"),
        (PartMeasurement(workpiece_id=f"{NAMESPACE}-never-forged", rows=[10], cols=[3],
                         grain_size_um=[33.0]), "no prediction of this part is kept"),
        (PartMeasurement(workpiece_id=f"{NAMESPACE}-bad-3", rows=[21], cols=[3],
                         grain_size_um=[33.0]), "node (21, 3) is outside the 21 x 11 grid"),
    ]
    probe.publisher(topics.PART_MEASUREMENTS, PartMeasurement)
    probe.wait_matched(topics.PART_MEASUREMENTS.name, 1)
    for msg, reason in cases:
        probe.measurement(msg)
        probe.wait_for(topics.DIAGNOSTICS.name, lambda a, reason=reason: any(
            level(s) == WARN and "measurement refused" in s.message and reason in s.message
            for s in a.status), 30.0)
    time.sleep(0.5)
    assert len(corrections(probe)) == count, "a refused measurement changed the correction"
    assert (path.read_bytes() if path.exists() else b"") == saved
    log = graph.processes["mpc"].output()
    assert all(reason in log for _, reason in cases)
    assert before.measurements == corrections(probe)[-1].measurements


# ------------------------------------------------------------------ deepforge run with a lab
def graph_log(bag: Path, node: str) -> str:
    """The log of one node of a `deepforge run` (moved into the bag directory after it)."""
    return "".join(p.read_text(errors="replace") for p in sorted((bag / "logs").glob(
        f"{node}*.log")))


def test_a_run_with_the_plant_lab_learns_reports_and_reruns(tmp_path: Path) -> None:
    """`deepforge run` on a press that grows grains faster than the trained plant, its lab
    measuring every part: the controller applies each measurement, the report gives each part
    the correction at its first decision and its residual, the correction state stays in the
    run's bag directory, and `replay --rerun` takes the same decisions (the correction evolving
    as recorded, at the recorded risk)."""
    import json

    # Its own ROS_HOME: other tests' nodes keep their corrections in the session's (by design),
    # so only a fresh one shows that this run kept its state out of ROS_HOME.
    ros_home = tmp_path / "ros_home"
    ros_home.mkdir()
    env = {**os.environ, "ROS_HOME": str(ros_home)}

    def deepforge(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([str(DEEPFORGE), *args], capture_output=True, text=True,
                              timeout=240, env=env, check=False)

    bad = deepforge("run", "--risk", "0.7", "--bags", str(tmp_path))
    assert bad.returncode == 2 and "--risk" in bad.stderr and "0.7" in bad.stderr
    # A lab delay of one part: every measurement reaches the controller after the decisions it
    # could change, so the re-run below is exact. (With no delay, a measurement can reach the
    # controller between two decisions of the next part; the re-run places it by its log
    # time, which can fall on the other side of a decision by the delivery's milliseconds. A
    # recorder that matched the soft sensor late made that seconds and failed 1 of 4 CI
    # runs, before deepforge run waited for the recorder's matches.)
    result = deepforge("run", "--mode", "lockstep", "--cycles", "2", "--measure-every", "1",
                       "--lab-delay", "1", "--press", "grain-growth-2x", "--risk", "0.05",
                       "--no-plot", "--json", "--bags", str(tmp_path))
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    summary = json.loads(result.stdout)
    bag = Path(summary["bag"])
    press = summary["presses"]["/press1"]
    assert press["measurements"] == {"parts": 2, "malformed": 0, "unknown_parts": 0,
                                     "unverified": 0}
    first, second = press["cycles"]
    assert first["correction"]["measurements"] == 0 and first["correction"]["risk"] == 0.05
    # Part 1's measurement is released as part 2 ends: at part 2's first decision the
    # correction has none (the report matches the correction to it by the controller's stamps).
    assert second["correction"]["measurements"] == 0
    for cycle in (first, second):
        assert cycle["measured"]
        assert cycle["measured_max_grain_a_um"] == pytest.approx(cycle["true_max_grain_a_um"],
                                                                 abs=1e-4)
        assert cycle["measurement_residual_um"] == pytest.approx(
            cycle["true_max_grain_a_um"] - cycle["predicted_max_grain_a_um"], abs=1e-3)
    state = GrainCorrection.load(bag / "grain_correction.json", "press1")
    assert state.measurements == 2
    assert not (ros_home / "deepforge").exists()  # nothing leaked there
    # The run's lab signed its measurements: the controller trusted its key only, and the key
    # stays beside the bag (the private one is gone).
    assert (bag / "lab.pub").is_file() and not list(bag.rglob("lab.key"))
    assert "measurement keys: " in graph_log(bag, "mpc")
    rerun = deepforge("replay", str(bag), "--rerun", "--json")
    assert rerun.returncode == 0, rerun.stdout[-2000:] + rerun.stderr[-2000:]
    again = json.loads(rerun.stdout)
    assert again["identical"] and again["lab_public_keys"] == [str(bag / "lab.pub")]
    assert again["presses"]["/press1"]["measurements"] == {"applied": 2, "refused": []}
    # Checked with another lab's key, the same measurements are refused (not applied as the
    # controller applied them), and the report says why.
    from deepforge_ros.graph import auth

    _, other, other_id = auth.generate_key_pair(tmp_path / "other", "lab")
    foreign = deepforge("replay", str(bag), "--rerun", "--json", "--lab-public-key", str(other))
    refused = json.loads(foreign.stdout)["presses"]["/press1"]["measurements"]
    assert refused["applied"] == 0 and len(refused["refused"]) == 2
    assert all("unknown key id" in r and other_id in r for r in refused["refused"])
    text = deepforge("replay", str(bag), "--rerun", "--lab-public-key", str(other)).stdout
    assert "measurements (verified with the lab's key): 0 applied to the correction, 2 " \
        "refused" in text
