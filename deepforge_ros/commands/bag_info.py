"""`deepforge bag-info BAG`: what a bag holds, like ``ros2 bag info`` (files, size, storage,
duration, start and end, message counts, and per topic its type, count and offered QoS), plus
whether the recorder finalized it. BAG is a bag directory or an ``.mcap`` file."""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC, datetime
from typing import Any

from deepforge_ros.io.bag import BagError, BagSummary, qos_spec_from_profiles, read_summary

LABEL_WIDTH = 19  # "Topic information: " as ros2 bag info aligns it


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="bag directory (with metadata.yaml or .mcap files) or an "
                        ".mcap file")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def format_size(size_bytes: int) -> str:
    """1536 -> '1.5 KiB' (ros2 bag info's units)."""
    value = float(size_bytes)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


def format_time(time_ns: int) -> str:
    """'Dec 13 2026 07:15:00.123456789 UTC (1797146100.123456789)'."""
    seconds, nanoseconds = divmod(time_ns, 1_000_000_000)
    stamp = datetime.fromtimestamp(seconds, UTC).strftime("%b %d %Y %H:%M:%S")
    return f"{stamp}.{nanoseconds:09d} UTC ({seconds}.{nanoseconds:09d})"


def format_qos(profiles: tuple[dict[str, Any], ...]) -> str:
    """'reliable, transient_local, keep_last 50' (+ deadline), or 'unknown'."""
    if not profiles:
        return "unknown"
    spec = qos_spec_from_profiles(profiles)
    text = f"{spec.reliability}, {spec.durability}, keep_last {spec.depth}"
    if spec.deadline_s is not None:
        text += f", deadline {spec.deadline_s:g} s"
    if len(profiles) > 1:
        text += f" (first of {len(profiles)} publishers)"
    return text


def format_info(summary: BagSummary) -> str:
    """The human-readable report."""
    def row(label: str, value: object) -> str:
        return f"{label + ':':<{LABEL_WIDTH}}{value}"

    status = "finalized" if summary.finalized else (
        "cut off: read up to the last complete chunk" if summary.truncated
        else "not finalized: read by scanning its chunks")
    lines = [
        row("Files", "\n".join((" " * LABEL_WIDTH if i else "") + f.name
                               for i, f in enumerate(summary.files))),
        row("Bag size", format_size(summary.size_bytes)),
        row("Storage id", f"{summary.storage_identifier} (chunks: {summary.chunk_compression})"),
        row("ROS Distro", summary.ros_distro or "unknown"),
        row("Duration", f"{summary.duration_ns / 1e9:.9f}s"),
    ]
    if summary.message_count:
        lines += [row("Start", format_time(summary.start_ns)),
                  row("End", format_time(summary.end_ns))]
    lines.append(row("Messages", summary.message_count))
    name_width = max((len(t.name) for t in summary.topics), default=0)
    type_width = max((len(t.type) for t in summary.topics), default=0)
    for index, topic in enumerate(summary.topics):
        label = "Topic information" if index == 0 else ""
        lines.append(f"{label + (':' if label else ''):<{LABEL_WIDTH}}Topic: "
                     f"{topic.name:<{name_width}} | Type: {topic.type:<{type_width}} | "
                     f"Count: {topic.message_count} | Serialization Format: "
                     f"{topic.serialization_format}")
        lines.append(f"{'':<{LABEL_WIDTH}}  QoS: {format_qos(topic.offered_qos_profiles)}")
    if not summary.topics:
        lines.append(row("Topic information", "none"))
    lines.append(row("Status", status))
    lines += [row("Note", note) for note in summary.notes]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    try:
        summary = read_summary(args.bag)
    except BagError as error:
        print(f"deepforge bag-info: {error}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary.to_dict(), indent=2))
    else:
        print(format_info(summary))
    return 0
