"""A test's own participant in the graph: publishes what a press or camera would and collects
what the nodes answer, on the test run's isolated domain. Real DDS traffic to real node
processes; it stands in for equipment, not for any part of the project."""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from deepforge_msgs.msg import (
    GrainCorrection,
    MicrostructureField,
    PartMeasurement,
    PressEvent,
    SurfaceTemperature,
    WaitTimeCommand,
)
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image

from deepforge_ros.graph import topics
from deepforge_ros.graph.data import Command, Event, Phase
from deepforge_ros.nodes import convert
from deepforge_ros.nodes.common import qos_profile

S = 1_000_000_000
LISTEN = {topics.SURFACE_TEMPERATURE: SurfaceTemperature, topics.FIELDS: MicrostructureField,
          topics.WAIT_TIME_CMD: WaitTimeCommand, topics.PRESS_EVENTS: PressEvent,
          topics.GROUND_TRUTH: MicrostructureField, topics.DIAGNOSTICS: DiagnosticArray,
          topics.GRAIN_CORRECTION: GrainCorrection}


class Probe:
    def __init__(self, namespace: str, name: str = "probe") -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, namespace=namespace, context=self.context)
        self.received: dict[str, list[Any]] = defaultdict(list)
        self.cond = threading.Condition()
        self.pubs = {
            topics.IR_IMAGE.name: self.node.create_publisher(
                Image, topics.IR_IMAGE.name, qos_profile(topics.IR_IMAGE.qos)),
            topics.PRESS_EVENTS.name: self.node.create_publisher(
                PressEvent, topics.PRESS_EVENTS.name, qos_profile(topics.PRESS_EVENTS.qos)),
            topics.WAIT_TIME_CMD.name: self.node.create_publisher(
                WaitTimeCommand, topics.WAIT_TIME_CMD.name,
                qos_profile(topics.WAIT_TIME_CMD.qos)),
        }
        for topic, cls in LISTEN.items():
            self.node.create_subscription(cls, topic.name, self._collector(topic.name),
                                          qos_profile(topic.qos))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _collector(self, name: str) -> Callable[[Any], None]:
        def collect(msg: Any) -> None:
            with self.cond:
                self.received[name].append(msg)
                self.cond.notify_all()
        return collect

    def wait_matched(self, topic: str, count: int, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while self.pubs[topic].get_subscription_count() < count:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{topic}: fewer than {count} subscribers after {timeout} s")
            time.sleep(0.05)

    def wait_for(self, topic: str, predicate: Callable[[Any], bool], timeout: float = 20.0
                 ) -> Any:
        """The first received message on ``topic`` that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                for msg in self.received[topic]:
                    if predicate(msg):
                        return msg
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"nothing matching on {topic} within {timeout} s; got "
                                       f"{len(self.received[topic])} messages")
                self.cond.wait(left)

    def diagnostics_text(self) -> str:
        with self.cond:
            return "\n".join(f"{s.level[0] if isinstance(s.level, bytes) else s.level} "
                             f"{s.name}: {s.message}"
                             for a in self.received[topics.DIAGNOSTICS.name] for s in a.status)

    # ------------------------------------------------------------------ press side
    def event(self, workpiece: str, k: int, phase: Phase, t_ns: int, **fields: Any) -> None:
        self.pubs[topics.PRESS_EVENTS.name].publish(convert.event_to_msg(Event(
            t_ns, workpiece, k, phase, **fields)))

    def frame(self, image: np.ndarray | Image, t_ns: int, encoding: str = "32FC1") -> None:
        msg = image if isinstance(image, Image) else convert.temperature_image(
            image, t_ns, encoding, 10.0, 1000.0)
        self.pubs[topics.IR_IMAGE.name].publish(msg)

    def command(self, command: Command) -> None:
        self.pubs[topics.WAIT_TIME_CMD.name].publish(convert.command_to_msg(command))

    def publisher(self, topic: topics.Topic, msg_type: Any) -> Any:
        """A publisher of ``topic`` with the contract's QoS, made once (soft sensor, lab)."""
        if topic.name not in self.pubs:
            self.pubs[topic.name] = self.node.create_publisher(msg_type, topic.name,
                                                               qos_profile(topic.qos))
        return self.pubs[topic.name]

    def fields(self, msg: MicrostructureField) -> None:
        self.publisher(topics.FIELDS, MicrostructureField).publish(msg)

    def measurement(self, msg: PartMeasurement) -> None:
        self.publisher(topics.PART_MEASUREMENTS, PartMeasurement).publish(msg)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=5.0)
