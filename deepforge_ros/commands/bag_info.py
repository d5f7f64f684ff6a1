"""`deepforge bag-info BAG`: what a bag holds, like ``ros2 bag info``.

It shows files, size, storage, duration, start and end, message counts, and per topic its type,
count and offered QoS, plus whether the recorder finalized it. BAG is a bag directory or an
``.mcap`` file.

``--verify`` reads every chunk and message: chunk CRCs, message indexes, declared sizes, the
data-section and summary CRCs and the counts against the statistics and ``metadata.yaml``.
Exit status: 0 for a readable bag (also one cut off by a kill or marked incomplete by its
writer, which the Status line says), 1 for a bag that cannot be read or has corruption (each
problem one line, with what was skipped).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from datetime import UTC, datetime
from typing import Any

from deepforge_ros.io.bag import (
    BagError,
    BagReader,
    BagSummary,
    VerifyReport,
    qos_spec_from_profiles,
)

LABEL_WIDTH = 19  # "Topic information: " as ros2 bag info aligns it


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge bag-info`` to its parser."""
    parser.add_argument("bag", help="bag directory (with metadata.yaml or .mcap files) or an "
                        ".mcap file")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--verify", action="store_true",
                        help="read every chunk and check its CRC, the message indexes, the "
                        "data and summary CRCs and the counts")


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
    if summary.incomplete:
        status = f"incomplete ({status}): {summary.incomplete}"
    if summary.problems:
        status = f"CORRUPT ({status})"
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
    lines += [row("Problem", problem) for problem in summary.problems]
    return "\n".join(lines)


def format_verify(report: VerifyReport) -> str:
    """The ``--verify`` lines."""
    head = (f"{report.chunks} chunks, {report.messages} messages read; CRCs checked: "
            f"{report.chunk_crcs_checked} chunk, {report.data_crcs_checked} data section, "
            f"{report.summary_crcs_checked} summary")
    if report.ok:
        return f"{'Verify:':<{LABEL_WIDTH}}ok: {head}"
    return "\n".join([f"{'Verify:':<{LABEL_WIDTH}}FAILED: {head}"]
                     + [f"{'Problem:':<{LABEL_WIDTH}}{p}" for p in report.problems])


def run(args: argparse.Namespace) -> int:
    """Print what the bag holds; exit 1 if it cannot be read or has corruption, else 0."""
    try:
        with BagReader(args.bag) as reader:
            summary = reader.summary
            report = reader.verify() if args.verify else None
    except BagError as error:
        print(f"deepforge bag-info: {error}", file=sys.stderr)
        return 1
    if args.json:
        content = summary.to_dict()
        if report is not None:
            content["verify"] = {**dataclasses.asdict(report), "ok": report.ok}
        print(json.dumps(content, indent=2))
    else:
        print(format_info(summary))
        if report is not None:
            print(format_verify(report))
    problems = report.problems if report is not None else summary.problems
    for problem in problems:
        print(f"deepforge bag-info: {problem}", file=sys.stderr)
    return 1 if problems else 0
