"""What the README promises about the command line: a camera on another topic reaches every node
that uses it and `replay --rerun` (a recorded run, re-run with the option: decisions identical,
exit 0), `deepforge run --json` prints JSON only, `replay --topics` keeps the bag's recorded
/clock, the re-run's diffs say exact equality or their size, and `closed-loop`'s default is
labelled the paper case."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from deepforge_ros.commands.closed_loop import scenario_from_options
from deepforge_ros.commands.replay import camera_source, format_rerun, select_topics
from deepforge_ros.commands.run import camera_remaps
from deepforge_ros.control.closed_loop import PAPER_CASE
from deepforge_ros.graph import topics
from deepforge_ros.io.bag import BagWriter, read_summary
from tests.procs.bag_procs import sample_cdr

ROOT = Path(__file__).resolve().parents[1]
CAMERA = "/thermal_camera/image_raw"
T0_NS = 1_797_000_000_000_000_000


def deepforge(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    exe = ROOT / "install" / "deepforge_ros" / "lib" / "deepforge_ros" / "deepforge"
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ), check=False)


def test_camera_remaps_cover_every_node_using_the_camera() -> None:
    assert camera_remaps(topics.IR_IMAGE.name) == {}
    remaps = camera_remaps(CAMERA)
    assert remaps == {n: [f"ir_camera/image:={CAMERA}"]
                      for n in ("plant", "soft_sensor", "recorder")}
    with pytest.raises(ValueError, match="--camera-topic 'bad topic'"):
        camera_remaps("bad topic")


def write_bag(directory: Path, with_clock: bool = True) -> Path:
    with BagWriter(directory) as bag:
        for topic, name in ((topics.PRESS_EVENTS, "/press1/press/events"),
                            (topics.IR_IMAGE, CAMERA), (topics.CLOCK, "/clock")):
            if topic is topics.CLOCK and not with_clock:
                continue
            bag.add_topic(name, topic.type, topic.qos)
            for k in range(2):
                bag.write(name, sample_cdr(topic.type, k), T0_NS + k * 1_000_000)
    return directory


def test_replay_topics_keeps_the_recorded_clock(tmp_path: Path) -> None:
    summary = read_summary(write_bag(tmp_path / "bag"))
    chosen = {t.recorded for t in select_topics(summary, ["press/events"])}
    assert chosen == {"/press1/press/events", "/clock"}  # the recorded clock, not a generated one
    assert {t.recorded for t in select_topics(summary, ["press/events"], clock=False)} == {
        "/press1/press/events"}


def test_camera_source_finds_the_press_of_a_remapped_camera(tmp_path: Path) -> None:
    summary = read_summary(write_bag(tmp_path / "bag"))
    assert camera_source(summary, None) is None
    assert camera_source(summary, CAMERA) == (CAMERA, "/press1")  # the bag's only press
    with pytest.raises(ValueError, match="no recorded topic matches"):
        camera_source(summary, "/other/image")


def test_rerun_summary_says_exact_equality_or_the_difference() -> None:
    press = {"contours": {"compared": 3, "missing": 0, "max_abs_diff_c": 0.0},
             "fields": {"compared": 3, "missing": 0, "max_abs_diff": 1.2e-4},
             "decisions": [], "identical": True}
    text = format_rerun({"bag": "b", "model_id": "m", "identical": True,
                         "applied_as_commanded": True, "presses": {"/press1": press}})
    assert "decisions identical" in text
    assert "contours exactly equal (3 compared)" in text
    assert "fields max abs diff 0.00012 (3 compared)" in text


def test_closed_loop_default_is_labelled_the_paper_case() -> None:
    assert scenario_from_options(1180.0, 10.0, 30.0, 2.0) is PAPER_CASE
    other = scenario_from_options(1200.0, 10.0, None, 2.0)
    assert other.name.startswith("custom: oven 1200 C") and other.forced_first_wait_s is None


def test_run_with_a_remapped_camera_records_it_and_reruns_from_it(tmp_path: Path) -> None:
    """deepforge run --camera-topic: the plant publishes there, the soft sensor reads it, the
    recorder records it; --json prints JSON only; replay --rerun --camera-topic re-runs it."""
    run = deepforge("run", "--mode", "lockstep", "--camera-topic", CAMERA, "--json",
                    "--no-plot", "--bags", str(tmp_path))
    assert run.returncode == 0, run.stderr[-3000:]
    summary = json.loads(run.stdout)  # JSON only: the header line went to stderr
    assert summary["run_id"] in run.stderr
    bag = Path(summary["bag"])
    counts = {t.name: t.message_count for t in read_summary(bag).topics}
    assert counts[CAMERA] == 4 and counts.get("/press1/ir_camera/image", 0) == 0
    [cycle] = summary["presses"]["/press1"]["cycles"]
    assert cycle["quenched"]
    rerun = deepforge("replay", str(bag), "--rerun", "--camera-topic", CAMERA, "--json")
    assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-2000:]
    result = json.loads(rerun.stdout)
    press = result["presses"]["/press1"]
    assert result["identical"] and press["contours"]["compared"] == 3
    assert press["contours"]["max_abs_diff_c"] == 0.0
    # without the option the re-run sees no frame: invalid contours, fallback plans, exit 1
    blind = deepforge("replay", str(bag), "--rerun", "--json")
    assert blind.returncode == 1
    assert not json.loads(blind.stdout)["identical"]


def test_run_starts_the_press_only_once_the_recorder_hears_the_nodes(tmp_path: Path) -> None:
    """deepforge run waits for the recorder's matched lines of the soft sensor's and the
    controller's topics before it starts the press; a node that dies at start (a corrupt
    checkpoint) stops the run in one line per node, and no press is started without it."""
    run = deepforge("run", "--mode", "lockstep", "--no-plot", "--bags", str(tmp_path / "ok"))
    assert run.returncode == 0, run.stderr[-3000:]
    logs = next((tmp_path / "ok").glob("*/logs"))
    recorder = (logs / "recorder.log").read_text()
    for topic in (*topics.SOFT_SENSOR_OUTPUTS, *topics.MPC_OUTPUTS):
        assert topics.recorder_matched_line(topics.resolve(topic.name, "press1"), 1) in recorder
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    bad = deepforge("run", "--mode", "lockstep", "--no-plot", "--checkpoint", str(corrupt),
                    "--bags", str(tmp_path / "bad"), timeout=120)
    assert bad.returncode == 1
    assert "exited with 2 before the press started: " in bad.stderr
    assert "not a torch checkpoint" in bad.stderr
    assert not list((tmp_path / "bad").glob("*/logs/plant.log"))  # the press never started
