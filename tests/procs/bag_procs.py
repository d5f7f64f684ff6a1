"""Processes for the recording and replay tests, each in its own OS process.

`publish NAMESPACE COUNT`: COUNT known messages on every topic of the contract (in NAMESPACE),
  once every publisher has matched a subscriber; prints one JSON line per message published
  (topic, index, sha256 and size of the CDR bytes), then "published", and stays until its
  stdin is closed.
`write DIRECTORY FLUSH_PERIOD_S`: a BagWriter writing a PressEvent every 5 ms until killed;
  prints "index log_time_ns" after each write has returned.
`listen SPEC_JSON`: raw subscriptions on the topics of SPEC_JSON ({topic: [reliability,
  durability, depth, expected count, type]}); prints "ready", then, once every expected count is
  reached (or after a timeout), one JSON line per message received (topic, sha256, size,
  receive time ns, and the time a Clock carries), and exits 0 only if every count was reached.
`flash NAMESPACE TOPIC TIMES`: TIMES publishers on TOPIC, one after the other, each living
  only until a subscriber matched it and it published one message (a forger that comes and
  goes between two polls); prints "flashed" and exits.
Every process gives up after a timeout so that a broken graph fails a test instead of hanging.
"""

from __future__ import annotations

import hashlib
import json
import select
import sys
import time
from pathlib import Path
from typing import Any

TIMEOUT_S = 20.0
IMAGE_WIDTH, IMAGE_HEIGHT = 320, 240


def sample_message(type_name: str, index: int) -> Any:
    """A message of ``type_name`` whose content depends on ``index`` (every field type the
    graph uses: strings, arrays, nested headers, byte blobs)."""
    import numpy as np
    from builtin_interfaces.msg import Time
    from deepforge_msgs.msg import (
        GrainCorrection,
        MicrostructureField,
        PartMeasurement,
        PressEvent,
        SurfaceTemperature,
        WaitTimeCommand,
    )
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image, Temperature

    stamp = Time(sec=1000 + index, nanosec=index * 1000)
    workpiece = f"press-{index:06d}"
    if type_name == "deepforge_msgs/msg/PressEvent":
        msg = PressEvent(workpiece_id=workpiece, stroke_index=1 + index % 3,
                         phase=index % 6, upsetting_time_s=0.1, height_strain=0.3,
                         transport_time_s=10.0, wait_time_s=5.0 + index,
                         nominal_oven_temperature_c=1200.0, detail=f"event {index}")
    elif type_name == "deepforge_msgs/msg/SurfaceTemperature":
        msg = SurfaceTemperature(workpiece_id=workpiece, contour_index=index % 4, valid=True,
                                 frame_age_s=0.25, detail="ok")
        msg.temperature_c = (np.arange(32, dtype=np.float32) + 900.0 + index).tolist()
    elif type_name == "deepforge_msgs/msg/MicrostructureField":
        msg = MicrostructureField(workpiece_id=workpiece, stroke_index=1 + index % 3,
                                  rows=21, cols=11, model_id="test-model",
                                  source=MicrostructureField.SOURCE_SOFT_SENSOR)
        msg.data = (np.arange(6 * 21 * 11, dtype=np.float32) * 0.5 + index).tolist()
    elif type_name == "deepforge_msgs/msg/WaitTimeCommand":
        msg = WaitTimeCommand(workpiece_id=workpiece, stroke_index=1 + index % 3,
                              wait_time_s=10.0 + index, planned_wait_times_s=[10.0 + index, 20.0],
                              predicted_cost=0.5, optimizer="grid", model_id="test-model",
                              fallback=index % 2 == 1, detail="test")
    elif type_name == "deepforge_msgs/msg/PartMeasurement":
        msg = PartMeasurement(workpiece_id=workpiece, press_id="press1",
                              method=f"ASTM E112 linear intercept {index}",
                              measured_at_ns=1_797_000_000_000_000_000 + index,
                              rows=[8, 10, 12 + index % 3], cols=[0, 3, 5],
                              grain_size_um=[30.5 + index, 31.25, 33.0])
    elif type_name == "deepforge_msgs/msg/GrainCorrection":
        msg = GrainCorrection(press_id="press1", bias_um=0.25 * index, slope_um=-0.5,
                              spread_um=1.5 + 0.125 * index, risk=0.1, margin_um=2.0 + index,
                              measurements=index, last_workpiece_id=workpiece,
                              last_residual_um=float("nan") if index == 0 else 0.5 * index,
                              detail=f"correction {index}")
    elif type_name == "sensor_msgs/msg/Image":
        if index % 2 == 0:  # an IR frame, 32FC1 in C
            pixels = (np.arange(IMAGE_WIDTH * IMAGE_HEIGHT, dtype=np.float32) % 1000 + index)
            msg = Image(height=IMAGE_HEIGHT, width=IMAGE_WIDTH, encoding="32FC1",
                        step=IMAGE_WIDTH * 4, data=pixels.tobytes())
        else:  # a small rgb8 colour map
            msg = Image(height=21, width=11, encoding="rgb8", step=33,
                        data=bytes((index + k) % 256 for k in range(21 * 33)))
    elif type_name == "sensor_msgs/msg/Temperature":  # the die thermocouple
        msg = Temperature(temperature=250.0 + 0.5 * index, variance=0.0)
    elif type_name == "diagnostic_msgs/msg/DiagnosticArray":
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=f"/test: publisher {index}",
                                  message="fine", hardware_id="test",
                                  values=[KeyValue(key="index", value=str(index))])
        msg = DiagnosticArray(status=[status])
    elif type_name == "rosgraph_msgs/msg/Clock":
        return Clock(clock=stamp)
    else:
        raise ValueError(f"no sample for {type_name}")
    msg.header.stamp = stamp
    msg.header.frame_id = "press"
    return msg


def sample_cdr(type_name: str, index: int) -> bytes:
    from rclpy.serialization import serialize_message

    return bytes(serialize_message(sample_message(type_name, index)))


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _profile(reliability: str, durability: str, depth: int) -> Any:
    from deepforge_ros.graph.topics import QosSpec
    from deepforge_ros.nodes.common import qos_profile

    return qos_profile(QosSpec(reliability, durability, depth))


def publish(namespace: str, count: int) -> int:
    import rclpy

    from deepforge_ros.graph import topics
    from deepforge_ros.io.msg_types import message_class
    from deepforge_ros.nodes.common import qos_profile

    node = rclpy.create_node("test_bag_publisher", namespace=namespace or "/")
    publishers = {t.name: node.create_publisher(message_class(t.type), t.name,
                                                qos_profile(t.qos)) for t in topics.TOPICS}
    deadline = time.monotonic() + TIMEOUT_S
    while any(p.get_subscription_count() == 0 for p in publishers.values()):
        if time.monotonic() > deadline:
            print("no subscriber matched", file=sys.stderr)
            return 1
        time.sleep(0.02)
    time.sleep(0.2)  # the subscriber's side of discovery
    for index in range(count):
        for topic in topics.TOPICS:
            data = sample_cdr(topic.type, index)
            publishers[topic.name].publish(data)  # raw bytes: exactly what we print
            print(json.dumps({"topic": topic.name, "index": index, "sha256": digest(data),
                              "size": len(data)}), flush=True)
            # best-effort topics: give the subscriber time to take each one (a 307 kB image
            # more: its shared-memory buffer must be free again before the next)
            time.sleep(0.05 if topic.type == "sensor_msgs/msg/Image" else 0.01)
    print("published", flush=True)
    # Stay (so reliable data can still be repaired) until the test closes our stdin.
    while time.monotonic() < deadline + TIMEOUT_S:
        if select.select([sys.stdin], [], [], 0.05)[0] and not sys.stdin.read(1):
            break
    node.destroy_node()
    return 0


def flash(namespace: str, name: str, times: int) -> int:
    from deepforge_ros.graph import topics
    from deepforge_ros.io.msg_types import message_class
    from deepforge_ros.nodes.common import qos_profile

    topic = topics.topic_by_name(name)
    node = rclpy_node("test_flash_publisher", namespace)
    for index in range(times):
        publisher = node.create_publisher(message_class(topic.type), topic.name,
                                          qos_profile(topic.qos))
        deadline = time.monotonic() + TIMEOUT_S
        while publisher.get_subscription_count() == 0:
            if time.monotonic() > deadline:
                print("no subscriber matched", file=sys.stderr)
                return 1
            time.sleep(0.001)
        publisher.publish(sample_cdr(topic.type, index))
        node.destroy_publisher(publisher)
        time.sleep(0.3)
    print("flashed", flush=True)
    node.destroy_node()
    return 0


def rclpy_node(name: str, namespace: str) -> Any:
    import rclpy

    return rclpy.create_node(name, namespace=namespace or "/")


def write(directory: str, flush_period_s: float) -> int:
    from deepforge_ros.graph import topics
    from deepforge_ros.io.bag import BagWriter

    bag = BagWriter(Path(directory), flush_period_s=flush_period_s)
    bag.add_topic("/press/events", topics.PRESS_EVENTS.type, topics.PRESS_EVENTS.qos)
    deadline = time.monotonic() + TIMEOUT_S
    index = 0
    print("started", flush=True)
    while time.monotonic() < deadline:  # until killed
        log_time = time.time_ns()
        bag.write("/press/events", sample_cdr(topics.PRESS_EVENTS.type, index), log_time)
        print(index, log_time, flush=True)
        index += 1
        time.sleep(0.005)
    bag.close()
    return 0


def listen(spec_json: str) -> int:
    import rclpy

    from deepforge_ros.io.msg_types import message_class

    spec: dict[str, list[Any]] = json.loads(spec_json)
    node = rclpy.create_node("test_bag_listener")
    received: list[dict[str, Any]] = []
    counts = dict.fromkeys(spec, 0)

    def callback(topic: str, type_name: str) -> Any:
        def on_message(data: bytes, info: dict[str, Any]) -> None:
            counts[topic] += 1
            entry = {"topic": topic, "sha256": digest(data), "size": len(data),
                     "t_ns": info["received_timestamp"]}
            if type_name == "rosgraph_msgs/msg/Clock":
                from rclpy.serialization import deserialize_message

                clock = deserialize_message(data, message_class(type_name)).clock
                entry["clock_ns"] = clock.sec * 1_000_000_000 + clock.nanosec
            received.append(entry)
        return on_message

    for topic, (reliability, durability, depth, _, type_name) in spec.items():
        node.create_subscription(message_class(type_name), topic, callback(topic, type_name),
                                 _profile(reliability, durability, depth), raw=True)
    print("ready", flush=True)
    deadline = time.monotonic() + TIMEOUT_S
    while any(counts[t] < spec[t][3] for t in spec) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    for _ in range(4):  # anything still in flight past an expected count
        rclpy.spin_once(node, timeout_sec=0.05)
    for entry in received:
        print(json.dumps(entry), flush=True)
    node.destroy_node()
    return 0 if all(counts[t] >= spec[t][3] for t in spec) else 1


def main() -> int:
    role = sys.argv[1]
    if role == "write":
        return write(sys.argv[2], float(sys.argv[3]))
    import rclpy

    rclpy.init()
    try:
        if role == "publish":
            return publish(sys.argv[2], int(sys.argv[3]))
        if role == "listen":
            return listen(sys.argv[2])
        if role == "flash":
            return flash(sys.argv[2], sys.argv[3], int(sys.argv[4]))
        raise SystemExit(f"unknown role {role}")
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
