"""`deepforge bag-info`: the ros2-bag-info-like report and its JSON, for a finalized bag, a
bare .mcap file and a recording that was never finalized; one-line errors for bad paths."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from deepforge_ros.commands.bag_info import format_qos, format_size, format_time
from deepforge_ros.graph import topics
from deepforge_ros.graph.topics import QosSpec
from deepforge_ros.io.bag import BagWriter, offered_qos_profile
from tests.procs.bag_procs import sample_cdr

ROOT = Path(__file__).resolve().parents[1]
T0_NS = 1_797_146_100_123_456_789  # Dec 13 2026 07:15:00.123456789 UTC


def bag_info(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deepforge_ros.cli", "bag-info", *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("info") / "20261213T071500Z-3f2a"
    with BagWriter(directory) as writer:
        for topic in (topics.PRESS_EVENTS, topics.WAIT_TIME_CMD, topics.IR_IMAGE):
            writer.add_topic(topics.resolve(topic.name, "/press1"), topic.type, topic.qos)
        for k in range(5):
            writer.write("/press1/press/events", sample_cdr(topics.PRESS_EVENTS.type, k),
                         T0_NS + k * 500_000_000)
        writer.write("/press1/press/wait_time_cmd", sample_cdr(topics.WAIT_TIME_CMD.type, 0),
                     T0_NS + 2_500_000_000)
    return directory


def test_text_report(bag: Path) -> None:
    result = bag_info(str(bag))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    fields = {line.split(":", 1)[0]: line.split(":", 1)[1].strip()
              for line in lines if not line.startswith(" ")}
    assert fields["Files"] == "20261213T071500Z-3f2a_0.mcap"
    assert fields["Storage id"] == "mcap (chunks: zstd)"
    assert fields["ROS Distro"] == "jazzy"
    assert fields["Duration"] == "2.500000000s"
    assert fields["Start"] == "Dec 13 2026 07:15:00.123456789 UTC (1797146100.123456789)"
    assert fields["End"] == "Dec 13 2026 07:15:02.623456789 UTC (1797146102.623456789)"
    assert fields["Messages"] == "6"
    assert fields["Status"] == "finalized"
    text = result.stdout
    assert ("Topic: /press1/press/events        | Type: deepforge_msgs/msg/PressEvent      | "
            "Count: 5 | Serialization Format: cdr") in text
    for topic in (topics.PRESS_EVENTS, topics.WAIT_TIME_CMD, topics.IR_IMAGE):
        assert f"QoS: {format_qos((offered_qos_profile(topic.qos),))}" in text
    assert "Count: 0" in text  # the image topic was registered but got nothing


def test_json_report_for_directory_and_file(bag: Path) -> None:
    whole = json.loads(bag_info(str(bag), "--json").stdout)
    assert whole["message_count"] == 6 and whole["finalized"] and whole["has_metadata_yaml"]
    assert whole["duration_ns"] == 2_500_000_000 and whole["start_ns"] == T0_NS
    counts = {t["name"]: t["message_count"] for t in whole["topics"]}
    assert counts == {"/press1/press/events": 5, "/press1/press/wait_time_cmd": 1,
                      "/press1/ir_camera/image": 0}
    events = next(t for t in whole["topics"] if t["name"] == "/press1/press/events")
    assert events["offered_qos_profiles"] == [offered_qos_profile(topics.PRESS_EVENTS.qos)]
    assert events["type_hash"].startswith("RIHS01_")
    single = json.loads(bag_info(str(next(bag.glob("*.mcap"))), "--json").stdout)
    assert single["message_count"] == 6 and not single["has_metadata_yaml"]
    assert single["topics"] == whole["topics"]


def test_a_recording_that_was_never_finalized(tmp_path: Path) -> None:
    writer = BagWriter(tmp_path / "live")
    writer.add_topic("/press/events", topics.PRESS_EVENTS.type, topics.PRESS_EVENTS.qos)
    writer.write("/press/events", sample_cdr(topics.PRESS_EVENTS.type, 0), T0_NS)
    writer.flush()
    writer.write("/press/events", sample_cdr(topics.PRESS_EVENTS.type, 1), T0_NS + 1)
    result = bag_info(str(tmp_path / "live"))
    assert result.returncode == 0, result.stderr
    assert "Messages:          1" in result.stdout  # the second one is still in memory
    assert "Status:            not finalized" in result.stdout
    assert "no metadata.yaml" in result.stdout
    writer.close()


def test_bad_paths_give_one_line_and_a_non_zero_exit(tmp_path: Path) -> None:
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n garbage after the magic")
    (tmp_path / "empty").mkdir()
    for path, message in ((tmp_path / "missing", "no such bag"),
                          (tmp_path / "junk.mcap", "not an MCAP file"),
                          (tmp_path / "empty", "not a bag directory")):
        result = bag_info(str(path))
        assert result.returncode == 1 and result.stdout == ""
        assert result.stderr.startswith("deepforge bag-info: ") and message in result.stderr
        assert result.stderr.count("\n") == 1


def test_formatting_helpers() -> None:
    assert format_size(512) == "512 B" and format_size(1536) == "1.5 KiB"
    assert format_size(3 * 1024**3) == "3.0 GiB"
    assert format_time(T0_NS) == "Dec 13 2026 07:15:00.123456789 UTC (1797146100.123456789)"
    assert format_qos(()) == "unknown"
    assert format_qos((offered_qos_profile(QosSpec("best_effort", "volatile", 5)),)) == (
        "best_effort, volatile, keep_last 5")
    command = offered_qos_profile(QosSpec("reliable", "transient_local", 10, deadline_s=30.0))
    assert format_qos((command, command)) == (
        "reliable, transient_local, keep_last 10, deadline 30 s (first of 2 publishers)")
