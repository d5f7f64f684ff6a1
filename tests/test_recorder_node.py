"""recorder_node in its own process, recording a publisher process on every contract topic:
the bag holds exactly the CDR bytes that were published, per topic and in order, and it is
finalized when the recorder gets SIGINT or SIGTERM (rclpy's Jazzy signal handlers shut the
context down, spin returns, run_node calls close).

"Exactly" up to the middleware's alignment: between processes Fast DDS pads a serialized
payload with zeros to a multiple of 4 bytes, and a raw subscription (rosbag2's too) hands over
the padded bytes, which deserialize to the same message."""

from __future__ import annotations

import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader

from deepforge_ros.graph import topics
from deepforge_ros.io.bag import CUSTOM_NAMESPACE_KEY, BagReader
from deepforge_ros.nodes.recorder_node import parse_extra_topics, receive_qos
from tests.procs.bag_procs import digest

ROOT = Path(__file__).resolve().parents[1]
COUNT = 3  # messages per topic


class Lines:
    """The lines of a child's stream, read by a thread (so waiting for one never blocks)."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, args=(stream,), daemon=True).start()

    def _pump(self, stream: IO[str]) -> None:
        for line in stream:
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, prefix: str, timeout: float) -> str | None:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                break
            self.seen.append(line)
            if line.startswith(prefix):
                return line
        return None

    def rest(self, timeout: float = 2.0) -> list[str]:
        while self.wait_for("\0", timeout=timeout) is not None:
            pass
        return self.seen


def start_recorder(directory: Path, namespace: str, *extra: str) -> subprocess.Popen[str]:
    command = [sys.executable, "-m", "deepforge_ros.nodes.recorder_node", "--ros-args",
               "-p", f"output_dir:={directory}", "-p", "flush_period_s:=0.2",
               "-p", "diagnostics_period_s:=0.3", *extra]
    if namespace:
        command += ["-r", f"__ns:={namespace}"]
    return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def is_own_status(topic: str, data: bytes) -> bool:
    """A /diagnostics message of the recorder itself (it records its own status too)."""
    return (topic == topics.DIAGNOSTICS.name
            and "recorder" in deserialize_message(data, DiagnosticArray).status[0].name)


def wait_until_recorded(directory: Path, expected: dict[str, int], timeout: float) -> None:
    """Poll the bag being written (an unfinalized file is readable) until every topic has its
    expected count of the publisher's messages: chunks close every flush period."""
    deadline = time.monotonic() + timeout
    counts: dict[str, int] = {}
    while time.monotonic() < deadline:
        if any(directory.glob("*.mcap")):
            counts = {}
            with BagReader(directory) as reader:
                for message in reader.messages():
                    if not is_own_status(message.topic, message.data):
                        counts[message.topic] = counts.get(message.topic, 0) + 1
            if all(counts.get(name, 0) >= n for name, n in expected.items()):
                return
        time.sleep(0.1)
    raise AssertionError(f"not recorded within {timeout} s: {counts} (expected {expected})")


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.mark.ros
@pytest.mark.parametrize(("stop_signal", "namespace"),
                         [(signal.SIGINT, ""), (signal.SIGTERM, "/press7")],
                         ids=["sigint-root", "sigterm-namespace"])
def test_recorder_records_what_was_published_and_finalizes_on_signal(
        tmp_path: Path, stop_signal: int, namespace: str) -> None:
    directory = tmp_path / "bag"
    recorder = start_recorder(directory, namespace)
    try:
        assert recorder.stdout is not None
        out = Lines(recorder.stdout)
        started = out.wait_for("recording to ", timeout=30)
        assert started == f"recording to {directory}", started or recorder.stderr
        publisher = subprocess.Popen(
            [sys.executable, "-m", "tests.procs.bag_procs", "publish", namespace, str(COUNT)],
            cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        try:
            assert publisher.stdout is not None and publisher.stdin is not None
            sent = Lines(publisher.stdout)
            assert sent.wait_for("published", timeout=40) is not None, publisher.stderr
            expected = {topics.resolve(t.name, namespace): COUNT for t in topics.TOPICS}
            wait_until_recorded(directory, expected, timeout=10)  # read while it records
            recorder.send_signal(stop_signal)
            code = recorder.wait(timeout=20)
            publisher.stdin.close()
            assert publisher.wait(timeout=20) == 0
        finally:
            stop(publisher)
        lines = out.rest()
    finally:
        stop(recorder)
    assert code == 0, recorder.stderr.read() if recorder.stderr else ""
    assert any(line.startswith(f"bag finalized: {directory}") for line in lines), lines
    # it said when each topic was matched to the one publisher the contract has
    for topic in (t for t in topics.TOPICS if t.publishers == 1):
        assert topics.recorder_matched_line(topics.resolve(topic.name, namespace), 1) in lines

    published: dict[str, list[tuple[str, int]]] = {}
    for line in sent.seen[:-1]:
        entry = json.loads(line)
        published.setdefault(topics.resolve(entry["topic"], namespace), []).append(
            (entry["sha256"], entry["size"]))
    with BagReader(directory) as reader:
        summary = reader.summary
        recorded: dict[str, list[bytes]] = {}
        for message in reader.messages():
            recorded.setdefault(message.topic, []).append(message.data)
    assert summary.finalized and summary.has_metadata_yaml and not summary.notes
    assert summary.custom_data[CUSTOM_NAMESPACE_KEY] == (namespace or "/")
    assert {t.name for t in summary.topics} == {topics.resolve(t.name, namespace)
                                               for t in topics.TOPICS}
    # /diagnostics also holds the recorder's own status, which it records like any other.
    own = [d for d in recorded[topics.DIAGNOSTICS.name]
           if is_own_status(topics.DIAGNOSTICS.name, d)]
    recorded[topics.DIAGNOSTICS.name] = [d for d in recorded[topics.DIAGNOSTICS.name]
                                         if d not in own]
    for name, sent in published.items():
        got = recorded.get(name, [])
        assert len(got) == len(sent), name
        for data, (sha256, size) in zip(got, sent, strict=True):
            assert digest(data[:size]) == sha256, name
            assert data[size:] == bytes(len(data) - size) and len(data) == -(-size // 4) * 4
    counts = {t.name: t.message_count for t in summary.topics}
    assert counts[topics.DIAGNOSTICS.name] == COUNT + len(own)
    assert all(counts[name] == COUNT for name in published if name != topics.DIAGNOSTICS.name)
    assert own, "the recorder published no /diagnostics"
    status = deserialize_message(own[-1], DiagnosticArray).status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert values["path"] == str(next(directory.glob("*.mcap")))
    # Every node's status carries its garbage-collector pauses; the start-up objects are frozen.
    assert int(values["gc_frozen_objects"]) > 10_000 and float(values["gc_max_pause_ms"]) >= 0
    assert int(values["messages"]) > 0 and int(values["file_bytes"]) > 0
    events = topics.resolve(topics.PRESS_EVENTS.name, namespace)
    # (what it had written when it published that status, which may be before the last event)
    assert 0 <= int(values[f"messages {events}"]) <= COUNT
    assert int(values[f"bytes {events}"]) >= 0 and int(values["payload_bytes"]) > 0


@pytest.mark.ros
def test_a_killed_recorder_keeps_what_it_wrote(tmp_path: Path) -> None:
    """SIGKILL (no shutdown path at all): the chunks written so far stay readable."""
    directory = tmp_path / "bag"
    recorder = start_recorder(directory, "", "-p", "diagnostics_period_s:=0.1")
    try:
        assert recorder.stdout is not None
        assert Lines(recorder.stdout).wait_for("recording to ", timeout=30)
        # its own /diagnostics, 10 per second, are what it records here
        wait_until_recorded_any(directory, minimum=5, timeout=10)
        recorder.send_signal(signal.SIGKILL)
        recorder.wait(timeout=10)
    finally:
        stop(recorder)
    with BagReader(directory) as reader:
        summary = reader.summary
        kept = list(reader.messages())
    assert not summary.finalized and not summary.has_metadata_yaml
    assert len(kept) >= 5 and all(is_own_status(m.topic, m.data) for m in kept)
    with AnyReader([next(directory.glob("*.mcap"))]) as any_reader:
        assert [raw for _, _, raw in any_reader.messages()] == [m.data for m in kept]


def wait_until_recorded_any(directory: Path, minimum: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(directory.glob("*.mcap")):
            with BagReader(directory) as reader:
                if reader.summary.message_count >= minimum:
                    return
        time.sleep(0.1)
    raise AssertionError(f"fewer than {minimum} messages recorded within {timeout} s")


@pytest.mark.ros
def test_recorder_refuses_an_existing_bag_directory(tmp_path: Path) -> None:
    directory = tmp_path / "bag"
    directory.mkdir()
    (directory / "old_0.mcap").write_bytes(b"x")
    recorder = start_recorder(directory, "")
    try:
        _, err = recorder.communicate(timeout=30)
    finally:
        stop(recorder)
    assert recorder.returncode == 2
    assert "cannot start" in err and "output_dir" in err and "not an empty directory" in err
    assert (directory / "old_0.mcap").read_bytes() == b"x"


@pytest.mark.ros
def test_a_second_publisher_on_a_contract_topic_is_a_warning_on_log_and_diagnostics(
        tmp_path: Path) -> None:
    """Two participants publish on every topic: the recorder names each single-publisher
    topic of the contract (deepforge/fields, press/wait_time_cmd, ...) as having two, in its
    log and its recorded /diagnostics status; the topics the contract lets many publish on
    (measurements, /diagnostics, /clock) are no warning. When the second leaves, it says so."""
    directory = tmp_path / "bag"
    recorder = start_recorder(directory, "")
    publishers: list[subprocess.Popen[str]] = []
    try:
        assert recorder.stdout is not None and recorder.stderr is not None
        out = Lines(recorder.stdout)
        assert out.wait_for("recording to ", timeout=30)
        for _ in range(2):
            publishers.append(subprocess.Popen(
                [sys.executable, "-m", "tests.procs.bag_procs", "publish", "", "1"], cwd=ROOT,
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                text=True))
        fields = topics.resolve(topics.FIELDS.name, "")
        assert out.wait_for(topics.recorder_matched_line(fields, 2), timeout=40), out.seen
        publishers[1].stdin.close()  # type: ignore[union-attr]
        assert publishers[1].wait(timeout=20) == 0
        assert out.wait_for(topics.recorder_matched_line(fields, 1), timeout=20), out.seen
        recorder.send_signal(signal.SIGINT)
        assert recorder.wait(timeout=20) == 0
        err = recorder.stderr.read()
    finally:
        for proc in [*publishers, recorder]:
            stop(proc)
    single = {topics.resolve(t.name, "") for t in topics.TOPICS if t.publishers == 1}
    warned = set(re.findall(r"(/\S+) has 2 publishers, the contract 1: another participant "
                            "publishes on it", err))
    assert warned == single, err
    with BagReader(directory) as reader:
        statuses = [deserialize_message(m.data, DiagnosticArray).status[0]
                    for m in reader.messages() if is_own_status(m.topic, m.data)]
    flagged = [s for s in statuses if f"{fields} had more publishers than the contract's 1"
               in s.message]
    assert flagged and all(s.level == DiagnosticStatus.WARN for s in flagged)
    values = {kv.key: kv.value for kv in flagged[0].values}
    assert values[f"publishers {fields}"] == "2"
    last = {kv.key: kv.value for kv in statuses[-1].values}
    assert last[f"publishers {fields}"] == "1"  # the second one left (the WARN holds 30 s)


@pytest.mark.ros
def test_a_publisher_that_comes_and_goes_between_two_polls_is_still_counted(
        tmp_path: Path) -> None:
    """A forger's publisher on deepforge/fields lives only until it is matched and has
    published one message (milliseconds): the middleware's matched events still show the
    recorder two publishers where the contract has one, and it warns once for the three."""
    directory = tmp_path / "bag"
    recorder = start_recorder(directory, "")
    genuine: subprocess.Popen[str] | None = None
    try:
        assert recorder.stdout is not None and recorder.stderr is not None
        out = Lines(recorder.stdout)
        assert out.wait_for("recording to ", timeout=30)
        genuine = subprocess.Popen(
            [sys.executable, "-m", "tests.procs.bag_procs", "publish", "", "1"], cwd=ROOT,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        fields = topics.resolve(topics.FIELDS.name, "")
        assert out.wait_for(topics.recorder_matched_line(fields, 1), timeout=40), out.seen
        forger = subprocess.run(
            [sys.executable, "-m", "tests.procs.bag_procs", "flash", "", topics.FIELDS.name,
             "3"], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert forger.returncode == 0 and "flashed" in forger.stdout, forger.stderr
        time.sleep(1.0)
        recorder.send_signal(signal.SIGINT)
        assert recorder.wait(timeout=20) == 0
        err = recorder.stderr.read()
    finally:
        for proc in (genuine, recorder):
            if proc is not None:
                stop(proc)
    warnings = re.findall(r"(/\S+) has (\d+) publishers, the contract 1", err)
    assert warnings == [(fields, "2")], err  # one warning (rate-limited), for the topic


def test_extra_topics_parameter() -> None:
    assert parse_extra_topics("") == []
    assert parse_extra_topics(" /a:std_msgs/String , b/c:std_msgs/msg/Bool") == [
        ("/a", "std_msgs/msg/String"), ("b/c", "std_msgs/msg/Bool")]
    with pytest.raises(ValueError, match="name:pkg/msg/Type"):
        parse_extra_topics("/a")


def test_receive_qos_matches_every_contract_publisher() -> None:
    for topic in topics.TOPICS:
        qos = receive_qos(topic.qos, topic.type)
        assert (qos.reliability, qos.durability) == (topic.qos.reliability,
                                                     topic.qos.durability)
        assert qos.deadline_s is None and qos.depth >= topic.qos.depth
