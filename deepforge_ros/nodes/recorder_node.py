"""``recorder_node``: every topic of the graph, as received (raw CDR), into a bag.

The bag is a rosbag2-compatible MCAP bag (``deepforge_ros.io.bag``).

Subscribes with ``raw=True`` to each topic of ``graph.topics.TOPICS`` (relative names resolve
in the node's namespace, so one recorder per press; ``/clock`` and ``/diagnostics`` are
absolute) plus the ``extra_topics``, and writes the bytes with their receive time. Chunks are
closed by time (``flush_period_s``) and the file always ends in a valid footer, so a recorder
killed with SIGKILL keeps everything but about the last flush period. On SIGINT or SIGTERM,
``run_node``'s shutdown path calls ``close``, which finalizes the bag (summary, statistics,
``metadata.yaml``). Publishes its progress on ``/diagnostics``.

Publishers: the recorder watches how many publishers each subscription is matched to and
prints ``recording <topic> from <n> publisher(s)`` whenever that changes (``deepforge run``
starts the press once the soft sensor's and the controller's topics are matched: a message
published before its match would reach the bag late, from the publisher's history, with a
later log time). A topic matched to more publishers than the contract has
(``graph.topics.Topic.publishers``) is a WARN on the log and on ``/diagnostics``, naming the
topic: another participant publishes on it (a second soft sensor, a forger). The middleware's
matched events count a publisher that came and went between two polls too; lines and warnings
are rate-limited per topic (``graph.publishers``).

A full disk (ENOSPC, EDQUOT) or an I/O error stops the recording, not the node: the writer
seals the bag with a summary and ``metadata.yaml`` that count only what is on disk, marked
incomplete with the reason; the recorder logs one error, reports ERROR on ``/diagnostics``
from then on (with the messages it could not record) and keeps running, so the rest of the
graph is not disturbed.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks

from deepforge_ros.graph import topics
from deepforge_ros.graph.publishers import PublisherWatch
from deepforge_ros.graph.topics import QosSpec
from deepforge_ros.io.bag import (
    COMPRESSIONS,
    CUSTOM_NAMESPACE_KEY,
    CUSTOM_RUN_ID_KEY,
    BagError,
    BagSummary,
    BagWriteError,
    BagWriter,
    default_bag_directory,
)
from deepforge_ros.io.msg_types import message_class
from deepforge_ros.io.msgdefs import MessageDefinitionError, normalize_type_name
from deepforge_ros.nodes.common import (
    ERROR,
    OK,
    WARN,
    DeepForgeNode,
    Param,
    ParameterError,
    one_of,
    qos_profile,
    run_node,
    usage,
)

# Deeper receive queues than the contract's: depth does not affect matching, and a burst (a
# transient-local history, a stall of the Python executor while a chunk is compressed or the
# machine is busy) must not overwrite messages the executor has not taken yet. Images get a
# shorter queue: each queued frame holds ~300 KB.
MIN_RECEIVE_DEPTH = 1000
MIN_RECEIVE_DEPTH_IMAGES = 50
IMAGE_TYPES = frozenset({"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"})
# What an extra topic is requested with: best effort matches reliable and best-effort publishers.
EXTRA_TOPIC_QOS = QosSpec("best_effort", "volatile", 10)
FLUSH_CHECKS_PER_PERIOD = 10  # the open chunk's age is checked this often per flush period
MATCH_CHECK_PERIOD_S = 0.1  # how often the matched publishers are counted


def parse_extra_topics(text: str) -> list[tuple[str, str]]:
    """``"name:pkg/msg/Type, name2:pkg/Type"`` -> [(name, "pkg/msg/Type"), ...] ("" = none)."""
    entries = []
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        name, sep, type_name = item.partition(":")
        if not sep or not name.strip() or not type_name.strip():
            raise ValueError(f"extra topic {item!r} is not 'name:pkg/msg/Type'")
        entries.append((name.strip(), normalize_type_name(type_name.strip())))
    return entries


def _check_extra_topics(value: Any) -> str | None:
    if not isinstance(value, str):
        return f"extra_topics must be a string, got {value!r}"
    try:
        parse_extra_topics(value)
    except ValueError as error:
        return str(error)
    return None


def receive_qos(spec: QosSpec, type_name: str) -> QosSpec:
    """The QoS the recorder requests for a topic of ``type_name`` offered with ``spec``.

    The same reliability and durability (so a transient-local history reaches it), a deeper
    queue, and no deadline (a requested deadline would refuse publishers that promise none).
    """
    floor = MIN_RECEIVE_DEPTH_IMAGES if type_name in IMAGE_TYPES else MIN_RECEIVE_DEPTH
    return QosSpec(spec.reliability, spec.durability, max(spec.depth, floor))


PARAMS = (
    Param("output_dir", "bag directory (must not exist or be empty); empty = bags/<run-id> "
          "below the working directory", read_only=True),
    Param("flush_period_s", "a chunk is written once its oldest message is this old: a killed "
          "recorder loses at most about this much", 0.01, 60.0),
    Param("compression", "chunk compression", check=one_of(*COMPRESSIONS), read_only=True),
    Param("extra_topics", "more topics to record, 'name:pkg/msg/Type' separated by commas "
          "(requested best effort, volatile)", check=_check_extra_topics, read_only=True),
    Param("diagnostics_period_s", "period of the /diagnostics status", 0.1, 60.0),
)


class RecorderNode(DeepForgeNode):
    """Records the graph's topics into one bag; ``close`` finalizes it."""

    def __init__(self) -> None:
        super().__init__(topics.RECORDER_NODE, PARAMS)
        self._use_sim_time = bool(self.get_parameter("use_sim_time").value)
        self._last_log_ns = 0
        self._summary: BagSummary | None = None
        self._failure: BagWriteError | None = None
        self.dropped = 0  # messages received after the recording stopped
        directory = (Path(self.param("output_dir")) if self.param("output_dir")
                     else default_bag_directory())
        recorded = [(t.name, t.type, t.qos, t.publishers) for t in topics.TOPICS]
        recorded += [(name, type_name, EXTRA_TOPIC_QOS, 0)
                     for name, type_name in parse_extra_topics(self.param("extra_topics"))]
        try:
            classes = {type_name: message_class(type_name) for _, type_name, _, _ in recorded}
        except LookupError as error:
            raise ParameterError(str(error)) from None
        try:
            self.bag = BagWriter(directory, flush_period_s=float(self.param("flush_period_s")),
                                 compression=str(self.param("compression")),
                                 custom_data={CUSTOM_NAMESPACE_KEY: self.get_namespace(),
                                              CUSTOM_RUN_ID_KEY: directory.name})
        except (BagError, OSError) as error:
            raise ParameterError(f"output_dir: {error}") from None
        self._recording: list[tuple[str, Any, int]] = []  # (topic, subscription, publishers)
        self.watch = PublisherWatch({self.resolve_topic_name(name): publishers
                                     for name, _, _, publishers in recorded})
        self._event_counts: dict[str, int] = {}  # matched publishers at the last event
        try:
            for name, type_name, qos, publishers in recorded:
                resolved = self.resolve_topic_name(name)
                self.bag.add_topic(resolved, type_name, qos)
                events = SubscriptionEventCallbacks(matched=self._matched_event(resolved))
                self._recording.append((resolved, self.create_subscription(
                    classes[type_name], name, self._callback(resolved),
                    qos_profile(receive_qos(qos, type_name)), raw=True,
                    event_callbacks=events), publishers))
        except MessageDefinitionError as error:
            self.bag.close()
            raise ParameterError(str(error)) from None
        # Wall-clock timers: with use_sim_time, a stopped /clock must not stop the flushing.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._flush_timer = self.create_timer(
            self.bag.flush_period_s / FLUSH_CHECKS_PER_PERIOD, self._flush_if_due,
            clock=steady)
        self._diagnostics_timer = self.create_timer(
            float(self.param("diagnostics_period_s")), self.on_diagnostics, clock=steady)
        self._match_timer = self.create_timer(MATCH_CHECK_PERIOD_S, self.count_publishers_matched,
                                              clock=steady)
        self.add_post_set_parameters_callback(lambda _changed: self._reconfigure())
        print(f"recording to {self.bag.directory}", flush=True)
        self.get_logger().info(f"recording {len(recorded)} topics to {self.bag.path}")

    def _callback(self, topic: str) -> Callable[[Any], None]:
        def on_message(data: bytes, info: dict[str, Any]) -> None:
            self.record(topic, data, info)
        # rclpy passes the message info to a callback of two arguments (its stubs know only one)
        return cast(Callable[[Any], None], on_message)

    def record(self, topic: str, data: bytes, info: dict[str, Any]) -> None:
        """Write one received message.

        The log time is the receive time on the node's clock (system time, or sim time with
        use_sim_time), never before the previous one: readers of an unfinalized file expect
        log times in file order.
        """
        if self._failure is not None:
            self.dropped += 1
            return
        now = self.get_clock().now().nanoseconds
        self._last_log_ns = max(now, self._last_log_ns)
        try:
            self.bag.write(topic, data, self._last_log_ns,
                           int(info.get("source_timestamp") or 0))
        except BagWriteError as error:
            self.dropped += 1
            self._stopped(error)

    def count_publishers_matched(self) -> None:
        """Poll the publishers each subscription is matched to (``PublisherWatch``)."""
        now = time.monotonic()
        for topic, subscription, _ in self._recording:
            self.watch.observe(topic, int(subscription.get_publisher_count()), now=now)
        self._say(now)

    def _matched_event(self, topic: str) -> Callable[[Any], None]:
        def on_matched(info: Any) -> None:  # QoSSubscriptionMatchedInfo
            # distinct publishers since the last event: those matched before it, plus every
            # new match (one that joined and left since counts too)
            before = self._event_counts.get(topic, 0)
            self._event_counts[topic] = int(info.current_count)
            now = time.monotonic()
            self.watch.observe(topic, int(info.current_count),
                               before + int(info.total_count_change), now)
            self._say(now)
        return on_matched

    def _say(self, now: float) -> None:
        lines, warnings = self.watch.drain(now)
        for line in lines:
            print(line, flush=True)
        for text in warnings:
            self.get_logger().warning(text)
        if warnings:
            self.on_diagnostics()

    def _flush_if_due(self) -> None:
        if self._failure is not None:
            return
        try:
            self.bag.flush_if_due()
        except BagWriteError as error:
            self._stopped(error)

    def _stopped(self, error: BagWriteError) -> None:
        """The bag could not be written further: say so once (log, /diagnostics ERROR)."""
        self._failure = error
        self._summary = error.summary
        kept = error.summary.message_count if error.summary else 0
        self.get_logger().error(f"{error} ({kept} messages in the sealed bag; the recorder "
                                "keeps running but records nothing more)")
        self.on_diagnostics()

    def _reconfigure(self) -> None:
        self.bag.flush_period_s = float(self.param("flush_period_s"))
        self._flush_timer.cancel()
        self._flush_timer = self.create_timer(
            self.bag.flush_period_s / FLUSH_CHECKS_PER_PERIOD, self._flush_if_due,
            clock=Clock(clock_type=ClockType.STEADY_TIME))

    def status_values(self) -> dict[str, Any]:
        """What the recorder has written so far: totals and per-topic messages and bytes."""
        values: dict[str, Any] = {"path": str(self.bag.path),
                                  "messages": self.bag.message_count,
                                  "file_bytes": self.bag.file_size}
        counts = self.bag.topic_counts()
        values["payload_bytes"] = sum(b for _, b in counts.values())
        for name, (count, size) in counts.items():
            values[f"messages {name}"] = count
            values[f"bytes {name}"] = size
        for name, publishers in self.watch.counts().items():
            values[f"publishers {name}"] = publishers
        return values

    def on_diagnostics(self) -> None:
        """Publish the recording's status: ERROR once it stopped, WARN while nothing came."""
        if self._failure is not None:
            values = {"path": str(self.bag.path), "messages_in_bag": (
                self._summary.message_count if self._summary else 0),
                "messages_not_recorded": self.dropped, "incomplete": self.bag.failure}
            self.diagnose(ERROR, f"recording stopped: {self.bag.failure}", values, "bag")
            return
        if self.bag.closed:
            return
        level = OK if self.bag.message_count else WARN
        text = "recording" if self.bag.message_count else "recording, nothing received yet"
        surplus = self.watch.recent_surplus(time.monotonic())
        if surplus:
            level, text = WARN, f"{text}; {'; '.join(surplus)}"
        self.diagnose(level, text, self.status_values(), "bag")

    def close(self) -> None:
        """Finalize the bag (idempotent).

        Runs after the context is shut down, so it only touches the file, never the graph.
        """
        if not hasattr(self, "bag"):
            return
        if self._failure is not None:
            kept = self._summary.message_count if self._summary else 0
            print(f"bag incomplete: {self.bag.directory} ({kept} messages; "
                  f"{self.dropped} received after the recording stopped): {self.bag.failure}",
                  flush=True)
            return
        if self._summary is not None:
            return
        try:
            self._summary = self.bag.close()
        except BagWriteError as error:
            self._failure = error
            self._summary = error.summary
            print(f"[recorder] {error}", file=sys.stderr)
            return
        except (BagError, OSError) as error:
            print(f"[recorder] could not finalize {self.bag.path}: {error}", file=sys.stderr)
            return
        print(f"bag finalized: {self.bag.directory} ({self._summary.message_count} messages, "
              f"{self._summary.size_bytes} bytes)", flush=True)


def main(args: list[str] | None = None) -> int:
    """Run ``recorder_node``; returns the exit status."""
    return run_node(RecorderNode, args, usage("recorder_node", topics.RECORDER_NODE, PARAMS,
                                                __doc__ or ""))


if __name__ == "__main__":
    raise SystemExit(main())
