"""End-to-end latency of the node graph across processes: from the STROKE_START event (with
the latest IR frame already sent) to the wait-time command, through the soft sensor node
(contour extraction) and the MPC node (decision), each its own process on DDS.

The press side is this benchmark process: it feeds recorded IR frames and press events of a
lockstep run (recorded first with the real plant, then replayed here with fresh workpiece ids
per repetition, restamped onto the wall clock) so the simulator's own CPU use does not compete
with the nodes, as a real press cell would not. Each stroke start waits for its command before
the next message.
Writes benchmarks/results/graph.json.

Run: `source env.sh && python -m benchmarks.bench_graph [--cycles 10] [--repeats 3]`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.machine import describe

RESULTS = Path(__file__).with_name("results") / "graph.json"
TARGET_P99_MS = 50.0
NAMESPACE = "bench"


def record_run(root: Path, cycles: int, env: dict[str, str]) -> Path:
    from deepforge_ros.launching import NodeGraph

    bag = root / "bag"
    overrides: dict[str, dict[str, Any]] = {
        "plant": {"mode": "lockstep", "scenario": "disturbed-10", "cycles": cycles,
                  "exit_when_done": True, "expected_nodes": ["soft_sensor", "mpc", "recorder"]},
        "soft_sensor": {"use_sim_time": True}, "mpc": {"use_sim_time": True},
        "recorder": {"output_dir": str(bag)}}
    with NodeGraph(root / "record-logs", env, NAMESPACE, overrides) as graph:
        graph.start(["recorder", "mpc", "soft_sensor", "plant"])
        if graph.wait("plant", 600.0) != 0:
            raise RuntimeError(graph.processes["plant"].output()[-2000:])
        time.sleep(0.5)
    return bag


def feed(bag: Path, repeats: int) -> dict[str, Any]:
    """Publish the bag's frames and events (repeat r: workpiece ids suffixed -r<r>) and time
    each stroke start to its command."""
    import rclpy
    from deepforge_msgs.msg import PressEvent, SurfaceTemperature, WaitTimeCommand
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image

    from deepforge_ros.graph import topics
    from deepforge_ros.io.bag import BagReader
    from deepforge_ros.nodes.common import qos_profile

    names = {topics.resolve(t.name, NAMESPACE): t for t in (topics.IR_IMAGE, topics.PRESS_EVENTS)}
    with BagReader(bag) as reader:
        recorded = list(reader.messages(list(names)))
    rclpy.init()
    node = rclpy.create_node("bench_press", namespace=NAMESPACE)
    image_pub = node.create_publisher(Image, topics.IR_IMAGE.name,
                                      qos_profile(topics.IR_IMAGE.qos))
    event_pub = node.create_publisher(PressEvent, topics.PRESS_EVENTS.name,
                                      qos_profile(topics.PRESS_EVENTS.qos))
    arrived: dict[tuple[str, int], float] = {}
    solve: dict[tuple[str, int], float] = {}
    lock = threading.Condition()

    def on_command(msg: WaitTimeCommand) -> None:
        with lock:
            arrived.setdefault((msg.workpiece_id, msg.stroke_index), time.perf_counter())
            solve.setdefault((msg.workpiece_id, msg.stroke_index), msg.solve_time_ms)
            lock.notify_all()

    contour_at: dict[tuple[str, int], float] = {}

    def on_contour(msg: SurfaceTemperature) -> None:
        contour_at.setdefault((msg.workpiece_id, msg.contour_index + 1), time.perf_counter())

    node.create_subscription(WaitTimeCommand, topics.WAIT_TIME_CMD.name, on_command,
                             qos_profile(topics.WAIT_TIME_CMD.qos))
    node.create_subscription(SurfaceTemperature, topics.SURFACE_TEMPERATURE.name, on_contour,
                             qos_profile(topics.SURFACE_TEMPERATURE.qos))
    spinner = threading.Thread(target=rclpy.spin, args=(node,), daemon=True)
    spinner.start()
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and (image_pub.get_subscription_count() < 1
                                           or event_pub.get_subscription_count() < 2):
        time.sleep(0.05)
    time.sleep(1.0)
    latency: dict[int, list[float]] = {1: [], 2: [], 3: []}
    solve_ms: dict[int, list[float]] = {1: [], 2: [], 3: []}
    contour_ms: dict[int, list[float]] = {1: [], 2: [], 3: []}
    samples: list[dict[str, Any]] = []
    sent_stamps: dict[tuple[int, int, int], Any] = {}

    def restamp(recorded_stamp: Any) -> Any:
        key = (r, int(recorded_stamp.sec), int(recorded_stamp.nanosec))
        if key not in sent_stamps:
            sent_stamps[key] = node.get_clock().now().to_msg()
        return sent_stamps[key]

    try:
        for r in range(repeats):
            for message in recorded:
                # Restamped onto the wall clock the nodes run on here (the recorded lockstep
                # sim time runs far ahead of it, which the soft sensor rightly refuses as
                # frames from the future): a recorded stamp maps to the wall time it is first
                # sent at, so a frame and its stroke start still share their stamp.
                if message.type == "sensor_msgs/msg/Image":
                    image = deserialize_message(message.data, Image)
                    image.header.stamp = restamp(image.header.stamp)
                    image_pub.publish(image)
                    time.sleep(0.005)
                    continue
                event = deserialize_message(message.data, PressEvent)
                event.workpiece_id = f"{event.workpiece_id}-r{r}"
                event.header.stamp = restamp(event.header.stamp)
                sent = time.perf_counter()
                event_pub.publish(event)
                if event.phase != PressEvent.PHASE_STROKE_START:
                    time.sleep(0.005)
                    continue
                key = (event.workpiece_id, event.stroke_index)
                deadline = time.monotonic() + 10.0
                with lock:
                    while key not in arrived and time.monotonic() < deadline:
                        lock.wait(timeout=0.01)
                if key in arrived:
                    total = (arrived[key] - sent) * 1000.0
                    latency[event.stroke_index].append(total)
                    solve_ms[event.stroke_index].append(solve[key])
                    to_contour = (contour_at[key] - sent) * 1e3 if key in contour_at else None
                    if to_contour is not None:
                        contour_ms[event.stroke_index].append(to_contour)
                    samples.append({"k": event.stroke_index, "workpiece": event.workpiece_id,
                                    "latency_ms": total,
                                    "event_to_contour_ms": to_contour,
                                    "mpc_solve_ms": float(solve[key])})
                time.sleep(0.05)  # the press forges: the nodes are idle again
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    out: dict[str, Any] = {}
    every = [v for values in latency.values() for v in values]
    for k, values in [*latency.items(), ("all", every)]:
        a = np.asarray(values)
        out[str(k)] = {"n": int(a.size), "median_ms": float(np.median(a)) if a.size else None,
                       "p99_ms": float(np.percentile(a, 99)) if a.size else None,
                       "max_ms": float(a.max()) if a.size else None}
        if isinstance(k, int) and solve_ms[k]:
            out[str(k)]["mpc_solve_median_ms"] = float(np.median(solve_ms[k]))
            out[str(k)]["event_to_contour_median_ms"] = float(np.median(contour_ms[k]))
    # Where the slowest decisions lost their time (contour extraction, solve or the rest).
    out["slowest"] = sorted(samples, key=lambda x: -x["latency_ms"])[:5]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    from deepforge_ros.isolation import claim_domain, clean_shared_memory, isolate, isolated_env
    from deepforge_ros.launching import NodeGraph

    domain, lock = claim_domain()
    isolate(domain)
    env = isolated_env(domain)
    machine = describe()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            bag = record_run(root, args.cycles, env)
            overrides: dict[str, dict[str, Any]] = {"soft_sensor": {}, "mpc": {}}
            with NodeGraph(root / "logs", env, NAMESPACE, overrides) as graph:
                graph.start(["mpc", "soft_sensor"])
                for node in ("mpc", "soft_sensor"):
                    graph.wait_for_output(node, "ready", 60.0)
                latency = feed(bag, args.repeats)
    finally:
        clean_shared_memory()
        lock.close()
    result = {"machine": machine, "target_p99_ms": TARGET_P99_MS,
              "what": "STROKE_START event published -> WaitTimeCommand received, across "
                      "processes (soft_sensor_node + mpc_node), per decision point k",
              "cycles": args.cycles, "repeats": args.repeats, "latency": latency,
              "p99_within_target": bool(latency["all"]["p99_ms"] is not None
                                        and latency["all"]["p99_ms"] <= TARGET_P99_MS),
              "pid": os.getpid()}
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(latency, indent=2))


if __name__ == "__main__":
    main()
