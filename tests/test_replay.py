"""`deepforge replay` into a subscriber process: the recorded bytes arrive unchanged, with the
recorded spacing divided by the rate, in the requested namespace, with a /clock generated from
the log times (or the recorded /clock, when the bag has one); plus topic selection rules."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from itertools import pairwise
from pathlib import Path
from typing import Any

import pytest

from deepforge_ros.commands.replay import retarget, schedule_offset_s, select_topics
from deepforge_ros.graph import topics
from deepforge_ros.io.bag import BagWriter, read_summary
from tests.procs.bag_procs import digest, sample_cdr

ROOT = Path(__file__).resolve().parents[1]
T0_NS = 1_797_000_000_000_000_000
RECORDED_NS = "/press1"
# (topic, log time offset in ms): events, fields and IR frames over 0.7 s of recording
SCHEDULE_MS = [(topics.PRESS_EVENTS, 0), (topics.IR_IMAGE, 50), (topics.PRESS_EVENTS, 100),
               (topics.FIELDS, 250), (topics.IR_IMAGE, 300), (topics.PRESS_EVENTS, 400),
               (topics.FIELDS, 550), (topics.IR_IMAGE, 600), (topics.PRESS_EVENTS, 700)]


def write_bag(directory: Path, with_clock: bool = False) -> list[tuple[str, bytes, int]]:
    """The SCHEDULE_MS messages in RECORDED_NS (and /clock every 100 ms if ``with_clock``)."""
    messages: list[tuple[str, bytes, int]] = []
    for index, (topic, offset_ms) in enumerate(SCHEDULE_MS):
        messages.append((topics.resolve(topic.name, RECORDED_NS),
                         sample_cdr(topic.type, index), T0_NS + offset_ms * 1_000_000))
    if with_clock:
        messages += [(topics.CLOCK.name, sample_cdr(topics.CLOCK.type, k),
                      T0_NS + k * 100_000_000 + 1) for k in range(8)]
        messages.sort(key=lambda m: m[2])
    with BagWriter(directory) as bag:
        for topic in (*{t for t, _ in SCHEDULE_MS}, topics.CLOCK):
            if topic is not topics.CLOCK or with_clock:
                bag.add_topic(topics.resolve(topic.name, RECORDED_NS), topic.type, topic.qos)
        for name, data, log_time in messages:
            bag.write(name, data, log_time)
    return messages


def listen_spec(names: dict[str, topics.Topic], clock_count: int) -> dict[str, list[Any]]:
    spec: dict[str, list[Any]] = {}
    for name, topic in names.items():
        count = sum(1 for t, _ in SCHEDULE_MS if t is topic)
        qos = topic.qos
        spec[name] = [qos.reliability, qos.durability, max(qos.depth, 10), count, topic.type]
    spec[topics.CLOCK.name] = ["best_effort", "volatile", 100, clock_count, topics.CLOCK.type]
    return spec


def replay_into_listener(bag: Path, spec: dict[str, list[Any]], *replay_args: str
                         ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    listener = subprocess.Popen(
        [sys.executable, "-m", "tests.procs.bag_procs", "listen", json.dumps(spec)], cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert listener.stdout is not None
        assert listener.stdout.readline().strip() == "ready"
        replay = subprocess.run(
            [sys.executable, "-m", "deepforge_ros.cli", "replay", str(bag), "--json",
             "--wait-for-subscribers", "10", *replay_args],
            cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert replay.returncode == 0, replay.stderr
        out, err = listener.communicate(timeout=30)
    finally:
        if listener.poll() is None:
            listener.kill()
            listener.wait()
    assert listener.returncode == 0, err
    return json.loads(replay.stdout), [json.loads(line) for line in out.splitlines()]


def same_payload(received: dict[str, Any], recorded: bytes) -> bool:
    """The recorded bytes, up to the zeros the middleware pads a payload with to 4 bytes."""
    size = received["size"]
    return (size == -(-len(recorded) // 4) * 4
            and received["sha256"] == digest(recorded + bytes(size - len(recorded))))


@pytest.mark.ros
def test_replay_reproduces_bytes_timing_namespace_and_clock(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    recorded = write_bag(bag)
    rate = 2.0
    target = "/press9"
    names = {topics.resolve(t.name, target): t for t, _ in SCHEDULE_MS}
    report, received = replay_into_listener(bag, listen_spec(names, clock_count=5),
                                            "--rate", str(rate), "--namespace", target)
    assert report["clock"] == "generated" and report["without_subscriber"] == []
    assert report["published"] == {name: sum(1 for t, _ in SCHEDULE_MS if t is topic)
                                   for name, topic in names.items()}
    data = [r for r in received if r["topic"] != topics.CLOCK.name]
    assert [r["topic"] for r in data] == [retarget(name, target) for name, _, _ in recorded]
    assert all(same_payload(r, payload) for r, (_, payload, _) in zip(data, recorded,
                                                                         strict=True))
    # Timing: the recorded spacing / rate (receive times: system clock of the listener).
    log_times = [log_time for _, _, log_time in recorded]
    errors_ms = [((b["t_ns"] - a["t_ns"]) - (tb - ta) / rate) / 1e6
                 for (a, b), (ta, tb) in zip(pairwise(data), pairwise(log_times), strict=True)]
    assert statistics.median(abs(e) for e in errors_ms) < 10, errors_ms
    assert max(abs(e) for e in errors_ms) < 60, errors_ms
    span_s = (data[-1]["t_ns"] - data[0]["t_ns"]) / 1e9
    assert span_s == pytest.approx(0.7 / rate, abs=0.05)
    # /clock: the recorded log times, never backwards, before and between the messages.
    clock = [r["clock_ns"] for r in received if r["topic"] == topics.CLOCK.name]
    assert clock == sorted(clock) and len(clock) >= len(recorded)
    assert clock[0] >= T0_NS and clock[-1] == recorded[-1][2]


@pytest.mark.ros
def test_a_recorded_clock_is_replayed_instead_of_a_generated_one(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    recorded = write_bag(bag, with_clock=True)
    names = {topics.resolve(t.name, RECORDED_NS): t for t, _ in SCHEDULE_MS}
    clocks = [payload for name, payload, _ in recorded if name == topics.CLOCK.name]
    report, received = replay_into_listener(bag, listen_spec(names, clock_count=len(clocks)),
                                            "--rate", "2")
    assert report["clock"] == "recorded" and report["clock_messages"] == 0
    assert report["published"][topics.CLOCK.name] == len(clocks)
    got = [r for r in received if r["topic"] == topics.CLOCK.name]
    assert len(got) == len(clocks)
    assert all(same_payload(r, payload) for r, payload in zip(got, clocks, strict=True))


def test_topic_selection_and_retargeting(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", with_clock=True)
    summary = read_summary(tmp_path / "bag")
    every = select_topics(summary)
    assert {t.output for t in every} == {t.name for t in summary.topics}
    chosen = select_topics(summary, ["press/events", "/clock"], namespace="/press2")
    assert {(t.recorded, t.output) for t in chosen} == {
        ("/press1/press/events", "/press2/press/events"), ("/clock", "/clock")}
    assert topics.CLOCK.name not in {t.output for t in select_topics(summary, clock=False)}
    events = next(t for t in chosen if t.output.endswith("press/events"))
    assert events.qos == topics.PRESS_EVENTS.qos and events.message_count == 4
    with pytest.raises(ValueError, match="no recorded topic matches nope"):
        select_topics(summary, ["nope"])
    assert retarget("/press1/plant/ground_truth/fields", "") == "/plant/ground_truth/fields"
    assert retarget("/deepforge/fields", "/p3") == "/p3/deepforge/fields"
    assert retarget("/diagnostics", "/p3") == "/diagnostics"
    assert retarget("/somewhere/else", "/p3") == "/somewhere/else"
    assert schedule_offset_s(T0_NS + 500_000_000, T0_NS, 2.0) == pytest.approx(0.25)


def test_replay_errors_are_one_line(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag")

    def replay(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "deepforge_ros.cli", "replay", *args],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)

    missing = replay(str(tmp_path / "nothing"))
    assert missing.returncode == 1 and missing.stderr.count("\n") == 1
    assert "no such bag" in missing.stderr
    unknown = replay(str(tmp_path / "bag"), "--topics", "nope")
    assert unknown.returncode == 2 and "no recorded topic matches nope" in unknown.stderr
    rate = replay(str(tmp_path / "bag"), "--rate", "0")
    assert rate.returncode == 2 and "--rate" in rate.stderr
    rerun = replay(str(tmp_path / "bag"), "--rerun")
    # a bag without any decision cannot reproduce one: not "identical", exit status 1
    assert rerun.returncode == 1 and "DIFFERENT" in rerun.stdout, rerun.stdout + rerun.stderr
