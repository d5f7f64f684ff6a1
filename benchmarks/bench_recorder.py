"""Recorder speed: writer-only throughput of the bag writer, and the sustained message rate at
which recorder_node, in its own process, records a publisher process with zero loss.

Two message sizes: a PressEvent (~100 B, reliable, transient local) and a 320 x 240 32FC1 IR
frame (~300 KB, best effort, depth 5), each on its contract topic with its contract QoS. For
every rate the recorder starts fresh, the publisher (this file with --publish, another process)
sends for a few seconds after matching, the recorder is stopped with SIGINT and its bag counted.
The sustained rate is the highest rate the publisher reached (>= 95 % of the target) with
nothing lost. Writes benchmarks/results/recorder.json.

Run: `source env.sh && python -m benchmarks.bench_recorder [--duration 3]`.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.machine import describe

RESULTS = Path(__file__).with_name("results") / "recorder.json"
ROOT = Path(__file__).resolve().parents[1]
EVENT_RATES_HZ = (100, 500, 1000, 2000, 4000, 8000)
IMAGE_RATES_HZ = (10, 30, 60, 100, 200)
REACHED = 0.95  # a rate counts as sustained only if the publisher really sent that fast


def sample_payload(kind: str, seed: int = 0) -> bytes:
    """CDR of a PressEvent, or of an IR frame with camera-like content (noisy temperatures:
    floats compress little, as real frames do)."""
    from rclpy.serialization import serialize_message

    from deepforge_ros.graph import topics
    from deepforge_ros.io.msg_types import message_class

    if kind == "event":
        event = message_class(topics.PRESS_EVENTS.type)(
            workpiece_id="press1-000042", stroke_index=2, phase=1, upsetting_time_s=0.1,
            height_strain=0.3, transport_time_s=10.0, wait_time_s=12.5,
            nominal_oven_temperature_c=1200.0, detail="")
        return bytes(serialize_message(event))
    rng = np.random.default_rng(seed)
    pixels = (900.0 + 50.0 * rng.standard_normal((240, 320))).astype(np.float32)
    image = message_class(topics.IR_IMAGE.type)(height=240, width=320, encoding="32FC1",
                                                step=320 * 4, data=pixels.tobytes())
    return bytes(serialize_message(image))


def topic_of(kind: str) -> Any:
    from deepforge_ros.graph import topics

    return topics.PRESS_EVENTS if kind == "event" else topics.IR_IMAGE


# --- writer only ------------------------------------------------------------------------------


def writer_throughput(kind: str, count: int, compression: str) -> dict[str, Any]:
    from deepforge_ros.io.bag import BagWriter

    topic = topic_of(kind)
    payloads = [sample_payload(kind, seed) for seed in range(4)]
    with tempfile.TemporaryDirectory() as tmp:
        bag = BagWriter(Path(tmp) / "bag", compression=compression)
        bag.add_topic("/" + topic.name, topic.type, topic.qos)
        clock = time.perf_counter()
        t_ns = time.time_ns()
        for k in range(count):
            bag.write("/" + topic.name, payloads[k % 4], t_ns + k)
        summary = bag.close()
        wall = time.perf_counter() - clock
    payload_bytes = sum(len(payloads[k % 4]) for k in range(count))
    return {"kind": kind, "compression": compression, "messages": count,
            "message_bytes": len(payloads[0]), "wall_s": wall,
            "messages_per_s": count / wall, "payload_mb_per_s": payload_bytes / wall / 1e6,
            "file_over_payload": summary.size_bytes / payload_bytes}


# --- across processes -------------------------------------------------------------------------


def publish(kind: str, rate_hz: float, duration_s: float) -> int:
    """The publisher process: wait for the recorder, send at ``rate_hz`` for ``duration_s``,
    print {"published", "wall_s"}, stay until stdin closes (reliable repairs)."""
    import rclpy

    from deepforge_ros.io.msg_types import message_class
    from deepforge_ros.nodes.common import qos_profile

    rclpy.init()
    topic = topic_of(kind)
    node = rclpy.create_node("bench_publisher")
    pub = node.create_publisher(message_class(topic.type), topic.name, qos_profile(topic.qos))
    payloads = [sample_payload(kind, seed) for seed in range(4)]
    deadline = time.monotonic() + 30.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.3)
    count = int(rate_hz * duration_s)
    start = time.perf_counter()
    for k in range(count):
        due = start + k / rate_hz
        while (now := time.perf_counter()) < due:
            if due - now > 0.002:
                time.sleep(due - now - 0.001)
        pub.publish(payloads[k % 4])
    wall = time.perf_counter() - start
    print(json.dumps({"published": count, "wall_s": wall}), flush=True)
    while not (select.select([sys.stdin], [], [], 0.1)[0] and not sys.stdin.read(1)):
        if time.monotonic() > deadline + 60:
            break
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (from /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def recorded_rate(kind: str, rate_hz: float, duration_s: float, env: dict[str, str]
                  ) -> dict[str, Any]:
    from deepforge_ros.io.bag import read_summary

    topic = topic_of(kind)
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "bag"
        recorder = subprocess.Popen(
            [sys.executable, "-m", "deepforge_ros.nodes.recorder_node", "--ros-args",
             "-p", f"output_dir:={bag}", "-p", "diagnostics_period_s:=60.0"],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        publisher = None
        try:
            assert recorder.stdout is not None
            recorder.stdout.readline()  # "recording to ..."
            publisher = subprocess.Popen(
                [sys.executable, "-m", "benchmarks.bench_recorder", "--publish", kind,
                 str(rate_hz), str(duration_s)],
                cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert publisher.stdout is not None and publisher.stdin is not None
            cpu_before = cpu_seconds(recorder.pid)
            sent = json.loads(publisher.stdout.readline())
            time.sleep(1.5)  # the recorder drains its queue; the last chunk closes by time
            cpu = cpu_seconds(recorder.pid) - cpu_before
            recorder.send_signal(signal.SIGINT)
            recorder.wait(timeout=60)
            publisher.stdin.close()
            publisher.wait(timeout=30)
        finally:
            for proc in (recorder, publisher):
                if proc is not None and proc.poll() is None:
                    proc.kill()
                    proc.wait()
        summary = read_summary(bag)
        recorded = summary.topic("/" + topic.name).message_count
    achieved = sent["published"] / sent["wall_s"]
    return {"kind": kind, "target_hz": rate_hz, "published": sent["published"],
            "publisher_achieved_hz": achieved, "recorded": recorded,
            "lost": sent["published"] - recorded,
            "recorder_cpu_fraction_of_one_core": cpu / (sent["wall_s"] + 1.5),
            "sustained": recorded == sent["published"] and achieved >= REACHED * rate_hz}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=3.0, help="seconds per rate")
    parser.add_argument("--publish", nargs=3, metavar=("KIND", "RATE", "DURATION"),
                        help=argparse.SUPPRESS)  # the publisher process
    args = parser.parse_args()
    if args.publish:
        kind, rate, duration = args.publish
        raise SystemExit(publish(kind, float(rate), float(duration)))

    from deepforge_ros.isolation import claim_domain, clean_shared_memory, isolated_env

    record: dict[str, Any] = {"machine": describe(uses_model=False)}
    record["writer_only"] = [writer_throughput(kind, count, compression)
                             for kind, count in (("event", 50_000), ("image", 300))
                             for compression in ("zstd", "lz4", "none")]
    domain, lock = claim_domain()
    try:
        env = isolated_env(domain)
        runs = []
        for kind, rates in (("event", EVENT_RATES_HZ), ("image", IMAGE_RATES_HZ)):
            for rate in rates:
                run = recorded_rate(kind, rate, args.duration, env)
                runs.append(run)
                print(json.dumps(run), flush=True)
        record["across_processes"] = runs
    finally:
        clean_shared_memory()
        lock.close()
    record["sustained_zero_loss_hz"] = {
        kind: max((r["target_hz"] for r in record["across_processes"]
                   if r["kind"] == kind and r["sustained"]), default=0)
        for kind in ("event", "image")}
    record["duration_s_per_rate"] = args.duration
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
