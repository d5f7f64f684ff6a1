"""rosbag2-compatible MCAP bags: a crash-safe writer and a reader that tolerates a cut-off file.

The writer produces what rosbag2's MCAP storage plugin (Jazzy) writes: profile ``ros2``, one
``ros2msg`` schema per type, ``cdr`` channels with ``offered_qos_profiles`` and
``topic_type_hash`` metadata, a ``rosbag2`` metadata record, statistics, chunk and message
indexes, and ``metadata.yaml`` (version 9) beside the file. Two things go beyond rosbag2 so that
a recorder killed with SIGKILL keeps what it wrote:

- chunks are closed by time: once the oldest message of the open chunk is ``flush_period_s``
  old, the chunk is compressed and written to the OS (checked on every write and on
  ``flush_if_due``), so a kill loses at most about one flush period;
- after every write the file ends with a provisional ``DataEnd`` + ``Footer`` (no summary) +
  magic, which the next write overwrites. At any moment between writes the file is therefore a
  complete MCAP without a summary, which the mcap reader, rosbags and rosbag2 (by a fallback
  scan) read as they find it. Only a kill inside the one ``pwritev`` call of a chunk can leave a
  cut-off record; ``BagReader`` then reads up to the last complete chunk and says so.

No rclpy here: the reader and writer work on CDR bytes; ``deepforge_ros.commands.replay`` and
the recorder node do the ROS side.
"""

from __future__ import annotations

import contextlib
import errno
import heapq
import io
import json
import os
import re
import secrets
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import IO, Any, NamedTuple, cast

import yaml
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.writer import CompressionType, Writer

from deepforge_ros.graph.topics import QosSpec
from deepforge_ros.io.msgdefs import full_definition, normalize_type_name

STORAGE_IDENTIFIER = "mcap"
PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
METADATA_VERSION = 9  # rosbag2 Jazzy's metadata.yaml version
METADATA_RECORD = "rosbag2"  # name of the MCAP metadata record rosbag2 writes on close
METADATA_FILE = "metadata.yaml"
ROS_DISTRO = os.environ.get("ROS_DISTRO") or "jazzy"
DEFAULT_FLUSH_PERIOD_S = 1.0
DEFAULT_CHUNK_SIZE = 1024 * 1024  # bytes of uncompressed records; a chunk also ends by time
COMPRESSIONS: dict[str, CompressionType] = {
    "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
}
DEFAULT_BAG_ROOT = Path("bags")
# rmw's RMW_DURATION_INFINITE as rosbag2 writes it ({sec, nsec} of INT64_MAX nanoseconds).
INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}
CUSTOM_NAMESPACE_KEY = "deepforge_ros/namespace"
CUSTOM_RUN_ID_KEY = "deepforge_ros/run_id"
# custom_data key of a bag the writer had to stop early (a full disk), with the reason
CUSTOM_INCOMPLETE_KEY = "deepforge_ros/incomplete"
RESERVE_FILE = ".deepforge_reserve"  # space held back for the ending of a bag on a full disk
DEFAULT_RESERVE_BYTES = 1024 * 1024

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_FOOTER_SIZE = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc


def _library() -> str:
    try:
        ours = version("deepforge_ros")
    except PackageNotFoundError:
        ours = "dev"
    return f"deepforge_ros {ours}; mcap-python {version('mcap')}"


LIBRARY = _library()


class BagError(Exception):
    """A bag that cannot be written or read (missing, not MCAP, corrupt, misused writer)."""


# --- run ids and paths ----------------------------------------------------------------------


def new_run_id(now: datetime | None = None) -> str:
    """A run id: UTC timestamp plus 4 random hex digits, e.g. ``20261213T071500Z-3f2a``
    (sorts by time; two recorders started in the same second still differ)."""
    stamp = (now or datetime.now(UTC)).astimezone(UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}-{secrets.token_hex(2)}"


def default_bag_directory(root: Path = DEFAULT_BAG_ROOT, run_id: str | None = None) -> Path:
    """``<root>/<run-id>``: where a recording goes when no directory is given."""
    return root / (run_id or new_run_id())


def bag_file_name(directory: Path, index: int = 0) -> str:
    """rosbag2's file naming: ``<directory name>_<index>.mcap``."""
    return f"{directory.name}_{index}.mcap"


# --- QoS as rosbag2 records it ----------------------------------------------------------------


def _duration(seconds: float | None) -> dict[str, int]:
    if seconds is None:
        return dict(INFINITE_DURATION)
    nanoseconds = round(seconds * 1e9)
    return {"sec": nanoseconds // 1_000_000_000, "nsec": nanoseconds % 1_000_000_000}


def offered_qos_profile(spec: QosSpec) -> dict[str, Any]:
    """One entry of rosbag2's ``offered_qos_profiles`` (metadata version 9: policies as strings,
    durations as ``{sec, nsec}``) for a publisher offering the contract QoS ``spec``.

    rosbag2 records what discovery reports, where history and depth are unknown; the contract
    knows them, so they are written (``keep_last`` and the depth), which rosbag2 reads back."""
    return {
        "history": "keep_last",
        "depth": spec.depth,
        "reliability": spec.reliability,
        "durability": spec.durability,
        "deadline": _duration(spec.deadline_s),
        "lifespan": dict(INFINITE_DURATION),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(INFINITE_DURATION),
        "avoid_ros_namespace_conventions": False,
    }


# Metadata versions <= 8 stored the policies as rmw enum integers.
_V8_ENUMS = {
    "history": {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"},
    "reliability": {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                    4: "best_available"},
    "durability": {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
                   4: "best_available"},
    "liveliness": {0: "system_default", 1: "automatic", 3: "manual_by_topic", 4: "unknown",
                   5: "best_available"},
}


def parse_offered_qos_profiles(text: str | list[Any] | None) -> tuple[dict[str, Any], ...]:
    """The profiles of a channel's ``offered_qos_profiles`` (YAML text, or already parsed),
    with the policies as version 9 strings whatever version wrote them."""
    if not text:
        return ()
    try:
        items = yaml.safe_load(text) if isinstance(text, str) else text
    except yaml.YAMLError as error:
        raise BagError(f"offered_qos_profiles is not YAML: {error}") from None
    if not isinstance(items, list):
        raise BagError(f"offered_qos_profiles is not a list: {text!r}")
    profiles = []
    for item in items:
        if not isinstance(item, dict):
            raise BagError(f"offered_qos_profiles entry is not a mapping: {item!r}")
        profile = dict(item)
        for key, names in _V8_ENUMS.items():
            if isinstance(profile.get(key), int):
                profile[key] = names.get(profile[key], "unknown")
        profiles.append(profile)
    return tuple(profiles)


def qos_spec_from_profiles(profiles: Sequence[Mapping[str, Any]],
                           default_depth: int = 10) -> QosSpec:
    """The QoS to offer when playing a topic back: the first recorded profile (rosbag2 does the
    same when all publishers offered the same), unknown history -> keep_last ``default_depth``,
    unknown or system-default policies -> reliable / volatile."""
    if not profiles:
        return QosSpec("reliable", "volatile", default_depth)
    first = profiles[0]
    reliability = first.get("reliability")
    durability = first.get("durability")
    depth = first.get("depth")
    keep_last = first.get("history") == "keep_last"
    deadline = first.get("deadline") or INFINITE_DURATION
    deadline_s = None
    if deadline != INFINITE_DURATION and (deadline.get("sec") or deadline.get("nsec")):
        deadline_s = int(deadline.get("sec", 0)) + int(deadline.get("nsec", 0)) * 1e-9
    return QosSpec(
        reliability if reliability in ("reliable", "best_effort") else "reliable",
        durability if durability in ("volatile", "transient_local") else "volatile",
        int(depth) if keep_last and isinstance(depth, int) and depth > 0 else default_depth,
        deadline_s,
    )


# --- YAML in yaml-cpp's block style (what rosbag2 writes) --------------------------------------

_PLAIN = re.compile(r"[A-Za-z0-9_./+-][A-Za-z0-9_./+ -]*")


def _scalar(value: Any) -> str:
    if value is None:
        return "~"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    text = str(value)
    if _PLAIN.fullmatch(text) and not text.endswith(" ") and yaml.safe_load(text) == text:
        return text
    return json.dumps(text)  # a JSON string is a valid double-quoted YAML scalar


def _yaml_lines(value: Any, indent: int) -> list[str]:
    pad = " " * indent
    if isinstance(value, Mapping):
        lines = []
        for key, item in value.items():
            if isinstance(item, Mapping | list | tuple) and item:
                lines.append(f"{pad}{key}:")
                lines.extend(_yaml_lines(item, indent + 2))
            elif isinstance(item, Mapping):
                lines.append(f"{pad}{key}: {{}}")
            elif isinstance(item, list | tuple):
                lines.append(f"{pad}{key}: []")
            else:
                lines.append(f"{pad}{key}: {_scalar(item)}")
        return lines
    if isinstance(value, list | tuple):
        lines = []
        for item in value:
            if isinstance(item, Mapping | list | tuple) and item:
                inner = _yaml_lines(item, indent + 2)
                lines.append(f"{pad}- {inner[0][indent + 2:]}")
                lines.extend(inner[1:])
            elif isinstance(item, Mapping):
                lines.append(f"{pad}- {{}}")
            elif isinstance(item, list | tuple):
                lines.append(f"{pad}- []")
            else:
                lines.append(f"{pad}- {_scalar(item)}")
        return lines
    return [pad + _scalar(value)]


def dump_yaml(value: Any) -> str:
    """Block-style YAML as yaml-cpp emits it (two-space indents, sequences indented under their
    key), so the files read like rosbag2's own."""
    return "\n".join(_yaml_lines(value, 0)) + "\n"


# --- type hashes ------------------------------------------------------------------------------


def type_hash(type_name: str) -> str:
    """The RIHS01 hash of ``pkg/msg/Type`` from its type description
    (``share/<pkg>/msg/<Type>.json``, generated by rosidl since Iron, found through
    ``AMENT_PREFIX_PATH``). This is the value discovery reports as the topic type hash."""
    package, name = normalize_type_name(type_name).split("/msg/")
    full_name = f"{package}/msg/{name}"
    prefixes = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for prefix in prefixes:
        candidate = prefix / "share" / package / "msg" / f"{name}.json"
        if not candidate.is_file():
            continue
        try:
            hashes = json.loads(candidate.read_text())["type_hashes"]
            return next(str(h["hash_string"]) for h in hashes if h["type_name"] == full_name)
        except (ValueError, KeyError, StopIteration, TypeError) as error:
            raise LookupError(f"{candidate}: no type hash of {full_name} ({error!r})") from None
    raise LookupError(f"no type description of {full_name}: share/{package}/msg/{name}.json is "
                      "in none of the AMENT_PREFIX_PATH prefixes")


def type_hash_or_empty(type_name: str) -> str:
    """``type_hash``, or "" (what rosbag2 writes when it does not know the hash) for a type
    built without type descriptions (rosidl before Iron)."""
    try:
        return type_hash(type_name)
    except LookupError:
        return ""


# --- writer -----------------------------------------------------------------------------------


def _provisional_tail() -> bytes:
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return bytes(builder.end()) + MAGIC


_PROVISIONAL_TAIL = _provisional_tail()


class BagWriteError(BagError):
    """The bag could not be written further (a full disk, an I/O error). The writer has
    sealed what was on disk (a summary that counts only that, marked incomplete with the
    reason) and is closed; ``summary`` is the bag as read back (None if it could not be)."""

    def __init__(self, message: str, summary: BagSummary | None) -> None:
        super().__init__(message)
        self.summary = summary


class _ProvisionalFooterFile:
    """The output stream of the mcap ``Writer``: every write goes straight to the OS with one
    ``pwritev`` at the logical end of the file, followed by a provisional DataEnd + Footer +
    magic that the next write overwrites; ``tell`` gives the logical end (without the tail),
    so the offsets the Writer puts into its indexes are right. A SIGKILL between two writes
    therefore leaves a complete (summary-less) MCAP file."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.position = 0
        self.writes = 0
        self.provisional = True

    def write(self, data: bytes | bytearray | memoryview) -> int:
        size = len(data)
        if size == 0:
            return 0
        buffers = [bytes(data) if isinstance(data, memoryview) else data]
        if self.provisional:
            buffers.append(_PROVISIONAL_TAIL)
        total = size + (len(_PROVISIONAL_TAIL) if self.provisional else 0)
        self.write_at(self.position, buffers, total)
        self.position += size
        self.writes += 1
        return size

    def write_at(self, offset: int, buffers: Sequence[bytes | bytearray], total: int) -> None:
        """All of ``buffers`` at ``offset`` (one ``pwritev``, a short write finished byte by
        byte); an OSError (ENOSPC, EDQUOT, EIO) propagates with nothing advanced."""
        written = os.pwritev(self._fd, buffers, offset)
        if written < total:  # a short write (signal, full disk): finish it byte-exactly
            rest = b"".join(bytes(b) for b in buffers)[written:]
            offset += written
            while rest:
                count = os.pwrite(self._fd, rest, offset)
                if count <= 0:
                    raise OSError(errno.EIO, "could not write to the bag file")
                rest, offset = rest[count:], offset + count

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        """Nothing to do: every write already went to the OS (which a SIGKILL does not undo)."""

    def cut(self) -> None:
        """Drop everything after the logical end (a half-written record, the provisional
        tail): frees their space, which never fails on a full disk."""
        os.ftruncate(self._fd, self.position)

    def close(self) -> None:
        """Cut any provisional tail after the real end, make the file durable, close it."""
        os.ftruncate(self._fd, self.position)
        os.fsync(self._fd)
        self.close_descriptor()

    def fileno(self) -> int:
        return self._fd

    def close_descriptor(self) -> None:
        """Close the file descriptor (once)."""
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)


@dataclass
class _TopicState:
    name: str
    type: str
    channel_id: int
    profiles: tuple[dict[str, Any], ...]
    type_hash: str
    message_count: int = 0
    bytes: int = 0


def _describe_os_error(error: OSError) -> str:
    name = errno.errorcode.get(error.errno or 0, "")
    return f"{error.strerror or error}{f' ({name})' if name else ''}"


class BagWriter:
    """Writes one rosbag2-compatible bag directory: ``<directory>/<name>_0.mcap`` and, on
    ``close``, ``metadata.yaml``. Thread-safe (one lock); messages go in with their own log
    time (receive time, ns) and should come in log-time order, as a recorder produces them.

    On a full disk (ENOSPC, EDQUOT) or an I/O error the writer stops: it cuts the record it
    could not finish, frees the space it held back (``reserve_bytes``, a file in the bag
    directory), writes a summary and ``metadata.yaml`` that count only the messages on disk,
    marked incomplete (``CUSTOM_INCOMPLETE_KEY`` in ``custom_data``, with the reason), and
    raises ``BagWriteError`` once; it is closed from then on.
    """

    def __init__(self, directory: Path | str, *, flush_period_s: float = DEFAULT_FLUSH_PERIOD_S,
                 compression: str = "zstd", chunk_size: int = DEFAULT_CHUNK_SIZE,
                 custom_data: Mapping[str, str] | None = None,
                 monotonic: Callable[[], float] = time.monotonic,
                 reserve_bytes: int = DEFAULT_RESERVE_BYTES) -> None:
        if not flush_period_s > 0:
            raise ValueError(f"flush_period_s must be > 0, got {flush_period_s}")
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}: "
                             f"{compression!r}")
        self.directory = Path(directory)
        if self.directory.exists() and (not self.directory.is_dir()
                                        or any(self.directory.iterdir())):
            raise BagError(f"{self.directory} already exists and is not an empty directory "
                           "(a bag directory is never overwritten)")
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / bag_file_name(self.directory)
        self.flush_period_s = float(flush_period_s)
        self.compression = compression
        self.custom_data = dict(custom_data or {})
        self._monotonic = monotonic
        self._lock = threading.Lock()
        self._reserve = self.directory / RESERVE_FILE
        try:
            if reserve_bytes > 0:
                with open(self._reserve, "xb") as reserve:
                    reserve.write(bytes(reserve_bytes))
                    reserve.flush()
                    os.fsync(reserve.fileno())
            self._file = _ProvisionalFooterFile(self.path)
            self._writer = Writer(cast(IO[Any], self._file), chunk_size=chunk_size,
                                  compression=COMPRESSIONS[compression],
                                  enable_data_crcs=True)
            self._writer.start(profile=PROFILE, library=LIBRARY)
        except OSError as error:
            self._reserve.unlink(missing_ok=True)
            raise BagError(f"{self.directory}: cannot start the bag: "
                           f"{_describe_os_error(error)}") from None
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _TopicState] = {}
        self._pending = 0  # messages in the open chunk
        self._oldest_pending: float | None = None  # monotonic time the open chunk got its first
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._message_count = 0
        self._chunks_closed_by_time = 0
        self._closed: BagSummary | None = None
        self._failure = ""  # why the writer stopped early ("" while it works)

    # topics

    def add_topic(self, name: str, type_name: str, qos: QosSpec | Sequence[Mapping[str, Any]],
                  type_description_hash: str | None = None) -> None:
        """Register a topic (absolute name) before its first message; again with the same type
        is a no-op. ``qos``: the contract QoS its publishers offer, or rosbag2 profiles."""
        type_name = normalize_type_name(type_name)
        with self._lock:
            self._check_open()
            known = self._topics.get(name)
            if known is not None:
                if known.type != type_name:
                    raise BagError(f"topic {name} is already recorded as {known.type}, "
                                   f"not {type_name}")
                return
            try:
                if type_name not in self._schemas:
                    definition = full_definition(type_name).encode()
                    self._schemas[type_name] = self._writer.register_schema(
                        name=type_name, encoding=SCHEMA_ENCODING, data=definition)
                profiles = ((offered_qos_profile(qos),) if isinstance(qos, QosSpec)
                            else tuple(dict(p) for p in qos))
                digest = (type_hash_or_empty(type_name) if type_description_hash is None
                          else type_description_hash)
                channel_id = self._writer.register_channel(
                    topic=name, message_encoding=MESSAGE_ENCODING,
                    schema_id=self._schemas[type_name],
                    metadata={"offered_qos_profiles": dump_yaml(list(profiles)).rstrip("\n"),
                              "topic_type_hash": digest})
            except OSError as error:
                raise self._abort(error, f"adding topic {name}") from None
            self._topics[name] = _TopicState(name, type_name, channel_id, profiles, digest)

    # messages

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one CDR message of a registered topic.

        Raises:
            BagWriteError: the disk is full or failing; the bag is sealed and closed.
            BagError: the writer is closed, or the topic was not added.
        """
        with self._lock:
            self._check_open()
            state = self._topics.get(topic)
            if state is None:
                raise BagError(f"topic {topic} was not added to the bag (add_topic first)")
            writes_before = self._file.writes
            try:
                self._writer.add_message(
                    channel_id=state.channel_id, log_time=log_time_ns, data=data,
                    publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                    sequence=state.message_count % 2**32)
            except OSError as error:
                raise self._abort(error, f"writing a message of {topic}") from None
            state.message_count += 1
            state.bytes += len(data)
            self._message_count += 1
            self._start_ns = log_time_ns if self._start_ns is None else min(self._start_ns,
                                                                            log_time_ns)
            self._end_ns = log_time_ns if self._end_ns is None else max(self._end_ns,
                                                                        log_time_ns)
            now = self._monotonic()
            if self._file.writes != writes_before:  # the Writer closed a full chunk (by size)
                self._pending, self._oldest_pending = 0, None
                return
            self._pending += 1
            if self._oldest_pending is None:
                self._oldest_pending = now
            elif now - self._oldest_pending >= self.flush_period_s:
                self._end_chunk()
                self._chunks_closed_by_time += 1

    def flush_if_due(self) -> bool:
        """Close the open chunk if its oldest message is ``flush_period_s`` old (call this
        periodically, so that a quiet topic does not keep messages in memory).

        Raises:
            BagWriteError: as ``write``.
        """
        with self._lock:
            if self.closed or self._oldest_pending is None:
                return False
            if self._monotonic() - self._oldest_pending < self.flush_period_s:
                return False
            self._end_chunk()
            self._chunks_closed_by_time += 1
            return True

    def flush(self) -> None:
        """Close the open chunk now (everything written so far survives a SIGKILL)."""
        with self._lock:
            self._check_open()
            if self._pending:
                self._end_chunk()

    def _end_chunk(self) -> None:
        try:
            self._writer.flush()
        except OSError as error:
            raise self._abort(error, "writing a chunk") from None
        self._pending, self._oldest_pending = 0, None

    def _check_open(self) -> None:
        if self._failure:
            raise BagError(f"{self.path} is closed: {self._failure}")
        if self._closed is not None:
            raise BagError(f"{self.path} is closed")

    # state

    @property
    def message_count(self) -> int:
        """Messages accepted so far (after a failure: those on disk are in the summary)."""
        return self._message_count

    @property
    def file_size(self) -> int:
        """Bytes on disk so far (without the provisional footer)."""
        return self._file.position

    @property
    def pending_messages(self) -> int:
        """Messages in the open chunk (what a SIGKILL right now would lose)."""
        return self._pending

    @property
    def chunks_closed_by_time(self) -> int:
        return self._chunks_closed_by_time

    def topic_counts(self) -> dict[str, tuple[int, int]]:
        """Messages and payload bytes written per topic so far."""
        with self._lock:
            return {t.name: (t.message_count, t.bytes) for t in self._topics.values()}

    @property
    def closed(self) -> bool:
        return self._closed is not None or bool(self._failure)

    @property
    def failure(self) -> str:
        """Why the writer stopped before ``close`` (a full disk, an I/O error), or ""."""
        return self._failure

    # close

    def bag_metadata(self, counts: Mapping[int, int] | None = None,
                     span_ns: tuple[int, int] | None = None) -> dict[str, Any]:
        """The bag's rosbag2 metadata (the content of ``rosbag2_bagfile_information``);
        ``counts`` (per channel id) and ``span_ns`` (first, last log time) replace what was
        written when only part of it reached the disk."""
        if span_ns is None:
            start = self._start_ns or 0
            duration = (self._end_ns - start) if self._end_ns is not None else 0
        else:
            start, duration = span_ns[0], span_ns[1] - span_ns[0]
        per_topic = {t.name: (t.message_count if counts is None
                              else counts.get(t.channel_id, 0)) for t in self._topics.values()}
        total = sum(per_topic.values())
        file_name = self.path.name
        custom = dict(self.custom_data)
        if self._failure:
            custom[CUSTOM_INCOMPLETE_KEY] = self._failure
        return {
            "version": METADATA_VERSION,
            "storage_identifier": STORAGE_IDENTIFIER,
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.type,
                                    "serialization_format": MESSAGE_ENCODING,
                                    "offered_qos_profiles": list(t.profiles),
                                    "type_description_hash": t.type_hash},
                 "message_count": per_topic[t.name]}
                for t in self._topics.values()],
            "compression_format": "",  # chunk compression is inside the MCAP file, not rosbag2's
            "compression_mode": "",
            "relative_file_paths": [file_name],
            "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration},
                       "message_count": total}],
            "custom_data": custom or None,
            "ros_distro": ROS_DISTRO,
        }

    def close(self) -> BagSummary:
        """Finish the file (last chunk, ``rosbag2`` metadata record, summary with statistics,
        footer), write ``metadata.yaml`` and return the bag's summary as read back. Idempotent.

        Raises:
            BagWriteError: the disk filled up while closing (the bag is sealed as on failure).
            BagError: an earlier failure left a bag that cannot be read back.
        """
        with self._lock:
            if self._closed is not None:
                return self._closed
            if self._failure:
                raise BagError(f"{self.path}: {self._failure}")
            try:
                self._reserve.unlink(missing_ok=True)  # its space is for the ending
                self._writer.flush()  # the last chunk, still with a provisional footer
                self._pending, self._oldest_pending = 0, None
                metadata = self.bag_metadata()
                self._file.provisional = False
                self._writer.add_metadata(METADATA_RECORD,
                                          {"serialized_metadata": dump_yaml(metadata)})
                self._writer.finish()
                self._file.close()
                self._write_metadata_yaml(metadata)
            except OSError as error:
                raise self._abort(error, "closing the bag") from None
            self._closed = BagReader(self.directory).summary
            return self._closed

    def _write_metadata_yaml(self, metadata: Mapping[str, Any]) -> None:
        temporary = self.directory / f".{METADATA_FILE}.tmp"
        try:
            temporary.write_text(dump_yaml({"rosbag2_bagfile_information": metadata}))
            temporary.replace(self.directory / METADATA_FILE)
        except OSError:
            temporary.unlink(missing_ok=True)
            raise

    # a full disk

    def _abort(self, error: OSError, doing: str) -> BagWriteError:
        """Stop writing after ``error``: seal the file as it is on disk, write metadata.yaml,
        close. Returns the error to raise (the reason is also in the bag)."""
        self._failure = (f"recording stopped while {doing}: {_describe_os_error(error)}; the "
                         "bag holds the messages written before")
        self._pending, self._oldest_pending = 0, None
        self._reserve.unlink(missing_ok=True)
        problem = ""
        try:
            self._file.provisional = False
            self._file.cut()
            on_disk = _McapFile(self.path)  # the file ends after its last complete record
        except (OSError, BagError) as read_error:
            on_disk = None
            problem = f"could not read the file back: {read_error}"
        metadata = None
        if on_disk is not None:
            try:
                metadata = self._on_disk_metadata(on_disk)
                self._write_ending(on_disk, metadata)
            except OSError as seal_error:
                problem = f"no room for the summary: {_describe_os_error(seal_error)}"
                with contextlib.suppress(OSError):  # a summary-less ending, where the old was
                    self._file.cut()
                    self._file.write_at(self._file.position, [_PROVISIONAL_TAIL],
                                        len(_PROVISIONAL_TAIL))
            finally:
                on_disk.close()
        if metadata is not None:
            try:
                self._write_metadata_yaml(metadata)
            except OSError as yaml_error:
                problem += (f"{'; ' if problem else ''}no room for {METADATA_FILE}: "
                            f"{_describe_os_error(yaml_error)}")
        if problem:
            self._failure += f" ({problem})"
        with contextlib.suppress(OSError):
            self._file.close_descriptor()
        summary: BagSummary | None
        try:
            summary = BagReader(self.directory).summary
        except BagError:
            summary = None
        return BagWriteError(f"{self.path}: {self._failure}", summary)

    def _on_disk_metadata(self, on_disk: _McapFile) -> dict[str, Any]:
        """The rosbag2 metadata of what ``on_disk`` (the file read back) holds."""
        span = ((on_disk.start_ns, on_disk.end_ns)
                if on_disk.start_ns is not None and on_disk.end_ns is not None else None)
        return self.bag_metadata(dict(on_disk.counts), span)

    def _write_ending(self, on_disk: _McapFile, metadata: Mapping[str, Any]) -> None:
        """Write the ending of the file from what is on disk: the ``rosbag2`` metadata record,
        DataEnd with the data section's CRC, a summary (schemas, channels, statistics, chunk
        indexes, metadata index) that counts only the messages on disk, footer and magic."""
        counts = dict(on_disk.counts)
        position = self._file.position
        crc = 0
        offset = 0
        while offset < position:
            block = on_disk._read_at(offset, min(4 * 2**20, position - offset))
            crc = zlib.crc32(block, crc)
            offset += len(block)
        head = RecordBuilder()
        Metadata(name=METADATA_RECORD,
                 metadata={"serialized_metadata": dump_yaml(metadata)}).write(head)
        metadata_length = head.count
        metadata_bytes = bytes(head.end())
        crc = zlib.crc32(metadata_bytes, crc)
        DataEnd(data_section_crc=crc).write(head)
        data_end = bytes(head.end())
        summary_start = position + len(metadata_bytes) + len(data_end)
        summary = RecordBuilder()
        for schema in on_disk.schemas.values():
            schema.write(summary)
        for channel in on_disk.channels.values():
            channel.write(summary)
        Statistics(message_count=sum(counts.values()), schema_count=len(on_disk.schemas),
                   channel_count=len(on_disk.channels), attachment_count=0,
                   metadata_count=len(on_disk.metadata) + 1, chunk_count=len(on_disk.chunks),
                   message_start_time=on_disk.start_ns or 0,
                   message_end_time=on_disk.end_ns or 0,
                   channel_message_counts=counts).write(summary)
        for ref in on_disk.chunks:
            ref.chunk_index().write(summary)
        MetadataIndex(offset=position, length=metadata_length,
                      name=METADATA_RECORD).write(summary)
        summary_bytes = bytes(summary.end())
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, 0)
        summary_crc = zlib.crc32(footer_head, zlib.crc32(summary_bytes))
        tail = footer_head + struct.pack("<I", summary_crc) + MAGIC
        parts = [metadata_bytes, data_end, summary_bytes, tail]
        self._file.write_at(position, parts, sum(len(p) for p in parts))
        self._file.position = position + sum(len(p) for p in parts)
        os.fsync(self._file.fileno())

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- reader -----------------------------------------------------------------------------------

# What the reader accepts, checked against the sizes a file declares BEFORE anything is
# allocated or decompressed, so that a crafted or damaged file cannot take the reader's memory
# past a few hundred MB (a chunk is held decompressed once, with its messages).
MAX_CHUNK_BYTES = 128 * 2**20  # uncompressed records of one chunk (rosbag2 writes ~1 MiB)
MAX_MESSAGE_BYTES = 128 * 2**20  # one message outside a chunk
MAX_RECORD_BYTES = 16 * 2**20  # a header, schema, channel, metadata or message index record
MAX_SUMMARY_BYTES = 64 * 2**20  # the summary section of a finalized file
MAX_METADATA_YAML_BYTES = 16 * 2**20
_MESSAGE_HEAD = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_CHUNK_HEAD = 8 + 8 + 8 + 4  # start, end, uncompressed size, uncompressed CRC


class BagMessage(NamedTuple):
    """One recorded message: topic, type, CDR bytes, log (receive) time and publish time, ns."""

    topic: str
    type: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


@dataclass(frozen=True)
class TopicSummary:
    """A recorded topic as ``ros2 bag info`` lists it."""

    name: str
    type: str
    message_count: int
    serialization_format: str
    offered_qos_profiles: tuple[dict[str, Any], ...]
    type_hash: str

    @property
    def qos(self) -> QosSpec:
        """The QoS to offer when playing the topic back."""
        return qos_spec_from_profiles(self.offered_qos_profiles)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "type": self.type, "message_count": self.message_count,
                "serialization_format": self.serialization_format,
                "offered_qos_profiles": list(self.offered_qos_profiles),
                "type_hash": self.type_hash}


@dataclass(frozen=True)
class BagSummary:
    """What a bag holds: files, time span, counts and topics, and whether it was finalized.

    ``notes`` describe a bag read as found (not finalized, cut off by a kill); ``problems``
    are corruption (a chunk that fails its CRC or its index, a declared size over the
    reader's limits, counts that disagree): each says what was skipped. ``incomplete`` is the
    writer's own reason when it had to stop early (a full disk), "" otherwise."""

    path: Path
    files: tuple[Path, ...]
    storage_identifier: str
    profile: str
    library: str
    chunk_compression: str
    message_count: int
    start_ns: int
    end_ns: int
    size_bytes: int
    topics: tuple[TopicSummary, ...]
    finalized: bool  # every file has its summary (the writer closed it)
    truncated: bool  # a file ends inside a record: read up to its last complete chunk
    has_metadata_yaml: bool
    ros_distro: str
    custom_data: dict[str, str] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    problems: tuple[str, ...] = ()
    incomplete: str = ""

    @property
    def duration_ns(self) -> int:
        return self.end_ns - self.start_ns if self.message_count else 0

    def topic(self, name: str) -> TopicSummary:
        for topic in self.topics:
            if topic.name == name:
                return topic
        raise KeyError(f"{name} is not a topic of {self.path}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "files": [str(f) for f in self.files],
            "storage_identifier": self.storage_identifier, "profile": self.profile,
            "library": self.library, "chunk_compression": self.chunk_compression,
            "ros_distro": self.ros_distro, "size_bytes": self.size_bytes,
            "message_count": self.message_count, "start_ns": self.start_ns,
            "end_ns": self.end_ns, "duration_ns": self.duration_ns,
            "finalized": self.finalized, "truncated": self.truncated,
            "incomplete": self.incomplete,
            "has_metadata_yaml": self.has_metadata_yaml, "custom_data": self.custom_data,
            "notes": list(self.notes), "problems": list(self.problems),
            "topics": [t.to_dict() for t in self.topics],
        }


@dataclass
class _ChunkRef:
    """A chunk record of a file, as its chunk index (or a scan) describes it."""

    offset: int  # of the Chunk record (its opcode byte)
    length: int  # of the whole record
    start_ns: int
    end_ns: int
    channels: frozenset[int] | None  # channels with messages in it (None: unknown)
    compression: str = ""
    compressed_size: int = 0
    uncompressed_size: int = 0
    index_offsets: dict[int, int] = field(default_factory=dict)  # channel -> MessageIndex
    index_length: int = 0  # bytes of MessageIndex records right after the chunk

    def chunk_index(self) -> ChunkIndex:
        return ChunkIndex(message_start_time=self.start_ns, message_end_time=self.end_ns,
                          chunk_start_offset=self.offset, chunk_length=self.length,
                          message_index_offsets=dict(self.index_offsets),
                          message_index_length=self.index_length,
                          compression=self.compression, compressed_size=self.compressed_size,
                          uncompressed_size=self.uncompressed_size)


@dataclass(frozen=True)
class VerifyReport:
    """What ``BagReader.verify`` checked: chunks and messages read, CRCs compared, problems."""

    chunks: int
    messages: int
    chunk_crcs_checked: int
    data_crcs_checked: int
    summary_crcs_checked: int
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems


_CORRUPT = (McapError, ValueError, struct.error, zstandard.ZstdError, RuntimeError, EOFError,
            UnicodeDecodeError, IndexError, KeyError)


class _CorruptError(Exception):
    """A record that does not hold what it declares (internal: becomes a BagError/problem)."""


def _read_records(data: bytes | memoryview) -> Iterator[tuple[int, int, memoryview]]:
    """(offset, opcode, body) of each record of ``data``, which the records must tile exactly."""
    view = memoryview(data)
    offset = 0
    while offset < len(view):
        if offset + 9 > len(view):
            raise _CorruptError(f"a record head at byte {offset} is cut off")
        opcode, length = _RECORD_HEAD.unpack_from(view, offset)
        end = offset + 9 + length
        if end > len(view):
            raise _CorruptError(f"the record at byte {offset} declares {length} bytes, "
                                f"{len(view) - offset - 9} remain")
        yield offset, opcode, view[offset + 9:end]
        offset = end


def _stream(body: bytes | memoryview) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _decompress(compression: str, data: memoryview, size: int) -> bytes:
    """The records of a chunk, decompressed with an output cap of their declared ``size``
    (a frame that expands beyond it is refused after ``size + 1`` bytes, never held whole)."""
    if compression == "":
        out = bytes(data)
    elif compression == "zstd":
        parts = []
        got = 0
        with zstandard.ZstdDecompressor().stream_reader(
                bytes(data), read_across_frames=True) as reader:
            while got <= size:
                part = reader.read(min(size + 1 - got, 4 * 2**20))
                if not part:
                    break
                parts.append(part)
                got += len(part)
        out = b"".join(parts)
    elif compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]

        try:
            out = lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=size + 1)
        except RuntimeError as error:
            raise _CorruptError(f"lz4: {error}") from None
    else:
        raise _CorruptError(f"compression {compression!r} is not supported")
    if len(out) > size:
        raise _CorruptError(f"its records decompress to more than the {size} bytes it declares")
    if len(out) < size:
        raise _CorruptError(f"its records decompress to {len(out)} bytes, it declares {size}")
    return out


class _McapFile:
    """One MCAP file: its summary when the writer finished it, else a scan of its records up to
    the last complete one. Every size the file declares is checked against the reader's
    limits and the file's own size before it is read."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.notes: list[str] = []
        self.problems: list[str] = []
        try:
            self.size = path.stat().st_size
            self._handle: IO[bytes] = open(path, "rb")  # noqa: SIM115 - closed by close()
        except OSError as error:
            raise BagError(f"{path}: cannot open: {error.strerror}") from None
        try:
            self._load()
        except BagError:
            self._handle.close()
            raise
        except (*_CORRUPT, _CorruptError) as error:
            self._handle.close()
            raise BagError(f"{path}: corrupt MCAP file ({error})") from None

    def close(self) -> None:
        self._handle.close()

    def _read_at(self, offset: int, size: int) -> bytes:
        """``size`` bytes at ``offset``; never more than the file holds there."""
        size = max(0, min(size, self.size - offset))
        self._handle.seek(offset)
        return self._handle.read(size)

    def _read_record_body(self, offset: int, limit: int, what: str) -> tuple[int, bytes]:
        """(opcode, body) of the record at ``offset``, its length checked first."""
        head = self._read_at(offset, 9)
        if len(head) < 9:
            raise _CorruptError(f"{what} at byte {offset} is cut off")
        opcode, length = _RECORD_HEAD.unpack(head)
        if length > limit:
            raise _CorruptError(f"{what} at byte {offset} declares {length} bytes, over the "
                                f"reader's limit of {limit}")
        if offset + 9 + length > self.size:
            raise _CorruptError(f"{what} at byte {offset} declares {length} bytes, the file ends "
                                f"{self.size - offset - 9} bytes later")
        return opcode, self._read_at(offset + 9, length)

    def _load(self) -> None:
        if self._read_at(0, 8) != MAGIC:
            raise BagError(f"{self.path}: not an MCAP file (bad magic)")
        opcode, length = _RECORD_HEAD.unpack(self._read_at(8, 9).ljust(9, b"\0"))
        if opcode != Opcode.HEADER or 17 + length > self.size or length > MAX_RECORD_BYTES:
            raise BagError(f"{self.path}: not an MCAP file (no header record)")
        self.header_end = 17 + length
        body = _stream(self._read_at(17, length))
        self.profile = body.read_prefixed_string()
        self.library = body.read_prefixed_string()
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunks: list[_ChunkRef] = []
        self.loose_messages: list[int] = []  # offsets of Message records outside chunks
        self.counts: dict[int, int] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.metadata: dict[str, dict[str, str]] = {}
        self.metadata_offsets: list[tuple[int, int, str]] = []  # (offset, length, name)
        self.compressions: set[str] = set()
        self.finalized = False
        self.truncated = False
        self.data_end: int | None = None  # offset of the DataEnd record, once known
        self.footer = self._footer()
        if self.footer is not None and self.footer.summary_start:
            self._from_summary()
        else:
            self._scan()

    def _footer(self) -> Footer | None:
        if self.size < 8 + _FOOTER_SIZE + 8:
            return None
        tail = self._read_at(self.size - _FOOTER_SIZE - 8, _FOOTER_SIZE + 8)
        opcode, length = _RECORD_HEAD.unpack(tail[:9])
        if tail[-8:] != MAGIC or opcode != Opcode.FOOTER or length != 20:
            return None
        summary_start, offsets_start, crc = struct.unpack("<QQI", tail[9:29])
        return Footer(summary_start, offsets_start, crc)

    def summary_bytes(self) -> bytes:
        """The summary section (from ``summary_start`` to the footer), size-checked."""
        assert self.footer is not None
        footer_at = self.size - _FOOTER_SIZE - 8
        start = self.footer.summary_start
        if not self.header_end <= start <= footer_at:
            raise _CorruptError(f"the footer's summary start {start} lies outside the file")
        if footer_at - start > MAX_SUMMARY_BYTES:
            raise _CorruptError(f"the summary holds {footer_at - start} bytes, over the reader's "
                                f"limit of {MAX_SUMMARY_BYTES}")
        return self._read_at(start, footer_at - start)

    def summary_crc_ok(self) -> bool | None:
        """The footer's summary CRC checked (None: the writer recorded none)."""
        assert self.footer is not None
        if not self.footer.summary_crc:
            return None
        footer = self._read_at(self.size - _FOOTER_SIZE - 8, 1 + 8 + 8 + 8)
        crc = zlib.crc32(footer, zlib.crc32(self.summary_bytes()))
        return crc == self.footer.summary_crc

    def _from_summary(self) -> None:
        try:
            summary = self.summary_bytes()
            if self.summary_crc_ok() is False:
                raise _CorruptError("summary CRC mismatch")
            stats = None
            indexes: list[ChunkIndex] = []
            metadata_indexes: list[MetadataIndex] = []
            for _, opcode, body in _read_records(summary):
                if opcode == Opcode.SCHEMA:
                    schema = Schema.read(_stream(body))
                    self.schemas[schema.id] = schema
                elif opcode == Opcode.CHANNEL:
                    channel = Channel.read(_stream(body))
                    self.channels[channel.id] = channel
                elif opcode == Opcode.STATISTICS:
                    stats = Statistics.read(_stream(body))
                elif opcode == Opcode.CHUNK_INDEX:
                    indexes.append(ChunkIndex.read(_stream(body)))
                elif opcode == Opcode.METADATA_INDEX:
                    metadata_indexes.append(MetadataIndex.read(_stream(body)))
        except (*_CORRUPT, _CorruptError) as error:
            self.problems.append(f"{self.path.name}: unreadable summary ({error}): scanning its "
                                 "records instead")
            self.schemas, self.channels = {}, {}
            self._scan()
            return
        if stats is not None and stats.message_count and not indexes:
            self._scan()  # unchunked or index-less file: no shortcut
            return
        self.finalized = True
        self.data_end = self.footer.summary_start - 9 - 4 if self.footer else None
        for index in indexes:
            if not (self.header_end <= index.chunk_start_offset
                    and index.chunk_start_offset + index.chunk_length <= self.size):
                self.problems.append(f"{self.path.name}: chunk index points at bytes "
                                     f"{index.chunk_start_offset}+{index.chunk_length}, "
                                     "outside the file: skipped")
                continue
            self.chunks.append(_ChunkRef(
                index.chunk_start_offset, index.chunk_length, index.message_start_time,
                index.message_end_time, frozenset(index.message_index_offsets) or None,
                index.compression, index.compressed_size, index.uncompressed_size,
                dict(index.message_index_offsets), index.message_index_length))
            self.compressions.add(index.compression)
        if stats is not None:
            self.counts = dict(stats.channel_message_counts)
            if stats.message_count:
                self.start_ns, self.end_ns = stats.message_start_time, stats.message_end_time
        else:  # count from the chunks
            self._count_chunks()
        for metadata_index in metadata_indexes:
            self._read_metadata(metadata_index.offset, metadata_index.name)

    def _read_metadata(self, offset: int, name: str) -> None:
        try:
            opcode, body = self._read_record_body(offset, MAX_RECORD_BYTES, "metadata record")
            if opcode != Opcode.METADATA:
                raise _CorruptError(f"the metadata index of {name!r} points at opcode {opcode}")
            record = Metadata.read(_stream(body))
        except (*_CORRUPT, _CorruptError) as error:
            self.problems.append(f"{self.path.name}: metadata {name!r} unreadable ({error}): "
                                 "skipped")
            return
        self.metadata[record.name] = dict(record.metadata)

    def _count_chunks(self) -> None:
        for ref in list(self.chunks):
            try:
                records = self.chunk_records(ref)
            except BagError as error:
                self.problems.append(f"{error}: skipped")
                self.chunks.remove(ref)
                continue
            for record in records:
                if isinstance(record, Message):
                    self._count(record)

    def _count(self, message: Message) -> None:
        self.counts[message.channel_id] = self.counts.get(message.channel_id, 0) + 1
        t = message.log_time
        self.start_ns = t if self.start_ns is None else min(self.start_ns, t)
        self.end_ns = t if self.end_ns is None else max(self.end_ns, t)

    def _scan(self) -> None:
        """Walk the records from the header on; stop at the data section's end, the footer, or
        the first record that does not fit in the file (a write cut off by a kill). A file that
        ends without a footer, even between two records, was cut off too. A chunk that fails
        its checks is skipped (a problem), the scan goes on after it."""
        offset = self.header_end
        while True:
            if offset + 9 > self.size:
                self.truncated = True
                break
            opcode, length = _RECORD_HEAD.unpack(self._read_at(offset, 9))
            end = offset + 9 + length
            if end > self.size:
                self.truncated = True
                break
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                self.data_end = offset if opcode == Opcode.DATA_END else None
                break
            if opcode == Opcode.CHUNK:
                self.chunks.append(_ChunkRef(offset, 9 + length, 0, 0, None))
            elif opcode == Opcode.MESSAGE_INDEX and self.chunks:
                last = self.chunks[-1]
                if last.offset + last.length + last.index_length == offset:
                    try:
                        _, body = self._read_record_body(offset, MAX_RECORD_BYTES,
                                                         "message index")
                        channel_id = MessageIndex.read(_stream(body)).channel_id
                    except (*_CORRUPT, _CorruptError) as error:
                        self.problems.append(f"{self.path.name}: {error}: index skipped")
                    else:
                        last.index_offsets[channel_id] = offset
                    last.index_length += 9 + length
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA):
                self._scan_record(offset, opcode, length)
            offset = end
        for ref in list(self.chunks):
            try:
                self._scan_chunk(ref)
            except BagError as error:
                self.problems.append(f"{error}: skipped, the scan went on after it")
                self.chunks.remove(ref)
        if self.truncated:
            self.notes.append(f"{self.path.name}: cut off at byte {offset} of {self.size} (the "
                              "writer was killed while writing): read up to its last complete "
                              "chunk")
        elif not self.notes and not self.problems:
            self.notes.append(f"{self.path.name}: not finalized (no summary; the writer did not "
                              "close it): read by scanning its chunks")

    def _scan_record(self, offset: int, opcode: int, length: int) -> None:
        limit = MAX_MESSAGE_BYTES if opcode == Opcode.MESSAGE else MAX_RECORD_BYTES
        try:
            _, body = self._read_record_body(offset, limit, f"record (opcode {opcode})")
            if opcode == Opcode.SCHEMA:
                schema = Schema.read(_stream(body))
                self.schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel = Channel.read(_stream(body))
                self.channels[channel.id] = channel
            elif opcode == Opcode.MESSAGE:
                if length < _MESSAGE_HEAD:
                    raise _CorruptError(f"message at byte {offset} is {length} bytes long")
                self._count(Message.read(_stream(body), length))
                self.loose_messages.append(offset)
            else:
                record = Metadata.read(_stream(body))
                self.metadata[record.name] = dict(record.metadata)
        except (*_CORRUPT, _CorruptError) as error:
            self.problems.append(f"{self.path.name}: {error}: skipped")

    def _scan_chunk(self, ref: _ChunkRef) -> None:
        records = self.chunk_records(ref)
        channels = set()
        for record in records:
            if isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                self.channels[record.id] = record
            elif isinstance(record, Message):
                self._count(record)
                channels.add(record.channel_id)
        ref.channels = frozenset(channels)

    def chunk_records(self, ref: _ChunkRef) -> list[Any]:
        """The records inside one chunk, decompressed with a cap, checked against the chunk's
        CRC and its message index.

        Raises:
            BagError: one line naming the chunk and what is wrong with it.
        """
        where = f"{self.path}: chunk at byte {ref.offset}"
        try:
            return self._chunk_records(ref)
        except (*_CORRUPT, _CorruptError) as error:
            raise BagError(f"{where} is corrupt ({error})") from None

    def _chunk_records(self, ref: _ChunkRef) -> list[Any]:
        head = self._read_at(ref.offset, 9 + _CHUNK_HEAD + 4)
        if len(head) < 9 + _CHUNK_HEAD + 4:
            raise _CorruptError("its head is cut off")
        opcode, length = _RECORD_HEAD.unpack_from(head)
        if opcode != Opcode.CHUNK:
            raise _CorruptError(f"opcode {opcode} where a chunk was indexed")
        start, end, size, crc, name_length = struct.unpack_from("<QQQII", head, 9)
        if name_length > 32 or 9 + _CHUNK_HEAD + 4 + name_length + 8 > 9 + length:
            raise _CorruptError(f"its compression name is {name_length} bytes long")
        if size > MAX_CHUNK_BYTES:
            raise _CorruptError(f"it declares {size} bytes of records uncompressed, over the "
                                f"reader's limit of {MAX_CHUNK_BYTES}")
        if ref.offset + 9 + length > self.size:
            raise _CorruptError(f"it declares {length} bytes, the file ends "
                                f"{self.size - ref.offset - 9} bytes later")
        name_at = 9 + _CHUNK_HEAD + 4
        tail = self._read_at(ref.offset + name_at, name_length + 8)
        compression = tail[:name_length].decode()
        (records_length,) = struct.unpack_from("<Q", tail, name_length)
        records_at = name_at + name_length + 8
        available = 9 + length - records_at
        if records_length != available:
            raise _CorruptError(f"its records_length {records_length} does not match the record "
                                f"({available} bytes)")
        if compression == "" and records_length != size:
            raise _CorruptError(f"uncompressed, it holds {records_length} bytes and declares "
                                f"{size}")
        if records_length > MAX_CHUNK_BYTES + 2**20:
            raise _CorruptError(f"it holds {records_length} compressed bytes, over the reader's "
                                f"limit of {MAX_CHUNK_BYTES}")
        data = memoryview(self._read_at(ref.offset + records_at, records_length))
        self.compressions.add(compression)
        records_bytes = _decompress(compression, data, size)
        del data
        if crc and zlib.crc32(records_bytes) != crc:
            raise _CorruptError("CRC mismatch: its bytes changed after it was written")
        records: list[Any] = []
        message_offsets: dict[int, int] = {}  # offset in the chunk -> channel
        for offset, record_opcode, body in _read_records(records_bytes):
            if record_opcode == Opcode.SCHEMA:
                records.append(Schema.read(_stream(body)))
            elif record_opcode == Opcode.CHANNEL:
                records.append(Channel.read(_stream(body)))
            elif record_opcode == Opcode.MESSAGE:
                if len(body) < _MESSAGE_HEAD:
                    raise _CorruptError(f"the message at byte {offset} of its records is "
                                        f"{len(body)} bytes long")
                message = Message.read(_stream(body), len(body))
                if not start <= message.log_time <= end:
                    raise _CorruptError(f"a message's log time {message.log_time} lies outside "
                                        f"the chunk's {start}..{end}")
                records.append(message)
                message_offsets[offset] = message.channel_id
        if ref.index_length:
            self._check_message_index(ref, message_offsets)
        ref.start_ns, ref.end_ns = start, end
        ref.compression, ref.compressed_size, ref.uncompressed_size = (
            compression, records_length, size)
        return records

    def _check_message_index(self, ref: _ChunkRef, found: dict[int, int]) -> None:
        """The offsets the chunk's message index lists must be the messages its records hold:
        a record whose length was changed to cover the next messages hides them otherwise."""
        start = ref.offset + ref.length
        if ref.index_length > MAX_RECORD_BYTES or start + ref.index_length > self.size:
            raise _CorruptError(f"its message index declares {ref.index_length} bytes")
        listed: dict[int, int] = {}
        for _, opcode, body in _read_records(self._read_at(start, ref.index_length)):
            if opcode != Opcode.MESSAGE_INDEX:
                continue
            index = MessageIndex.read(_stream(body))
            for _, offset in index.records:
                listed[offset] = index.channel_id
        if listed != found:
            hidden = len(set(listed) - set(found))
            raise _CorruptError(f"its message index lists {len(listed)} messages, its records "
                                f"hold {len(found)} ({hidden} indexed messages are not at a "
                                "record boundary: a record length covers them)")

    def loose_message(self, offset: int) -> Message:
        try:
            _, body = self._read_record_body(offset, MAX_MESSAGE_BYTES, "message")
            return Message.read(_stream(body), len(body))
        except (*_CORRUPT, _CorruptError) as error:
            raise BagError(f"{self.path}: message at byte {offset} is corrupt ({error})"
                           ) from None

    def verify(self) -> tuple[int, int, int, int, int, list[str]]:
        """Read every chunk and loose message (CRCs, indexes, sizes) and compare the counts
        with the statistics; check the data-section and summary CRCs the writer recorded.
        Returns (chunks, messages, chunk CRCs, data CRCs, summary CRCs checked, problems)."""
        problems: list[str] = []
        messages: dict[int, int] = {}
        chunk_crcs = data_crcs = summary_crcs = 0
        for ref in self.chunks:
            try:
                records = self.chunk_records(ref)
            except BagError as error:
                problems.append(str(error))
                continue
            chunk_crcs += 1
            for record in records:
                if isinstance(record, Message):
                    messages[record.channel_id] = messages.get(record.channel_id, 0) + 1
        for offset in self.loose_messages:
            try:
                message = self.loose_message(offset)
            except BagError as error:
                problems.append(str(error))
                continue
            messages[message.channel_id] = messages.get(message.channel_id, 0) + 1
        for channel_id in sorted(set(messages) | set(self.counts)):
            declared, read = self.counts.get(channel_id, 0), messages.get(channel_id, 0)
            if declared != read:
                topic = self.channels[channel_id].topic if channel_id in self.channels else (
                    f"channel {channel_id}")
                problems.append(f"{self.path.name}: {topic}: the statistics count {declared} "
                                f"messages, the chunks hold {read}")
        if self.finalized and self.footer is not None:
            crc_ok = self.summary_crc_ok()
            if crc_ok is False:
                problems.append(f"{self.path.name}: summary CRC mismatch")
            summary_crcs += crc_ok is not None
        if self.data_end is not None:
            result = self._data_crc_ok()
            if result is False:
                problems.append(f"{self.path.name}: data section CRC mismatch")
            data_crcs += result is not None
        return (len(self.chunks), sum(messages.values()), chunk_crcs, data_crcs, summary_crcs,
                problems)

    def _data_crc_ok(self) -> bool | None:
        assert self.data_end is not None
        opcode, body = self._read_record_body(self.data_end, 4, "data end record")
        if opcode != Opcode.DATA_END:
            raise _CorruptError(f"no data end record at byte {self.data_end}")
        (expected,) = struct.unpack("<I", body[:4])
        if not expected:
            return None
        crc, offset = 0, 0
        while offset < self.data_end:
            block = self._read_at(offset, min(4 * 2**20, self.data_end - offset))
            crc = zlib.crc32(block, crc)
            offset += len(block)
        return crc == expected


class BagReader:
    """Reads a bag directory (``metadata.yaml`` + its files, or its ``.mcap`` files when the
    recorder never wrote ``metadata.yaml``) or a single ``.mcap`` file.

    ``messages()`` yields ``BagMessage``s in log-time order (ties in file order), optionally for
    some topics only; ``summary`` describes the bag. A file the writer did not finish is read
    up to its last complete chunk, and ``summary.notes`` says so; corruption found on opening
    is in ``summary.problems`` (what was skipped), corruption found while reading messages is a
    ``BagError``. Memory stays bounded whatever the file declares (``MAX_*`` limits).
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._yaml: dict[str, Any] | None = None
        notes: list[str] = []
        if self.path.is_dir():
            files = self._directory_files(notes)
        elif self.path.is_file():
            files = [self.path]
        else:
            raise BagError(f"{self.path}: no such bag (neither a bag directory nor an .mcap file)")
        self._files: list[_McapFile] = []
        try:
            for file in files:
                self._files.append(_McapFile(file))
        except BagError:
            self.close()
            raise
        self.summary = self._summarize(notes)

    def _directory_files(self, notes: list[str]) -> list[Path]:
        metadata_path = self.path / METADATA_FILE
        if not metadata_path.is_file():
            files = sorted(self.path.glob("*.mcap"))
            if not files:
                raise BagError(f"{self.path}: not a bag directory (no {METADATA_FILE} and no "
                               ".mcap file)")
            notes.append(f"no {METADATA_FILE} (the recorder did not finish): reading "
                         f"{', '.join(f.name for f in files)}")
            return files
        try:
            if metadata_path.stat().st_size > MAX_METADATA_YAML_BYTES:
                raise BagError(f"{metadata_path}: {metadata_path.stat().st_size} bytes, over "
                               f"the reader's limit of {MAX_METADATA_YAML_BYTES}")
            content = yaml.safe_load(metadata_path.read_bytes().decode("utf-8"))
            info = content["rosbag2_bagfile_information"]
            relative = [str(p) for p in info["relative_file_paths"]]
            storage = info.get("storage_identifier")
        except UnicodeDecodeError as error:
            raise BagError(f"{metadata_path}: not a rosbag2 metadata file (not UTF-8: byte "
                           f"{error.start})") from None
        except (yaml.YAMLError, KeyError, TypeError, OSError) as error:
            text = " ".join(str(error).split())
            raise BagError(f"{metadata_path}: not a rosbag2 metadata file "
                           f"({type(error).__name__}: {text})") from None
        if storage != STORAGE_IDENTIFIER:
            raise BagError(f"{metadata_path}: storage {storage!r} is not supported (only mcap)")
        files = [self.path / Path(p).name for p in relative]
        if missing := [str(f) for f in files if not f.is_file()]:
            raise BagError(f"{metadata_path}: lists files that are missing: {', '.join(missing)}")
        self._yaml = info
        return files

    def _summarize(self, notes: list[str]) -> BagSummary:
        topics: dict[str, dict[str, Any]] = {}
        starts, ends = [], []
        problems: list[str] = []
        for file in self._files:
            notes.extend(file.notes)
            problems.extend(file.problems)
            if file.profile != PROFILE:
                notes.append(f"{file.path.name}: profile {file.profile!r}, not {PROFILE!r}")
            if file.start_ns is not None and file.end_ns is not None:
                starts.append(file.start_ns)
                ends.append(file.end_ns)
            if orphans := {c: n for c, n in file.counts.items() if c not in file.channels}:
                problems.append(f"{file.path.name}: {sum(orphans.values())} messages of "
                                f"channel {', '.join(map(str, sorted(orphans)))} skipped: the "
                                "channel's record is missing (in a skipped chunk?)")
            for channel_id, channel in file.channels.items():
                schema = file.schemas.get(channel.schema_id)
                try:
                    profiles = parse_offered_qos_profiles(
                        channel.metadata.get("offered_qos_profiles"))
                except BagError as error:
                    problems.append(f"{file.path.name}: {channel.topic}: {error}")
                    profiles = ()
                entry = topics.setdefault(channel.topic, {
                    "type": schema.name if schema else "",
                    "format": channel.message_encoding,
                    "profiles": profiles,
                    "hash": channel.metadata.get("topic_type_hash", ""),
                    "count": 0})
                entry["count"] += file.counts.get(channel_id, 0)
        message_count = sum(t["count"] for t in topics.values())
        custom: dict[str, str] = {}
        distro = ""
        recorded = self._yaml or self._metadata_record()
        if recorded:
            custom = {str(k): str(v) for k, v in (recorded.get("custom_data") or {}).items()}
            distro = str(recorded.get("ros_distro") or "")
            if self._yaml and _as_int(self._yaml.get("message_count")) != message_count:
                problems.append(f"{METADATA_FILE} says {self._yaml.get('message_count')} "
                                f"messages, the files hold {message_count}")
        compressions = sorted({c for f in self._files for c in f.compressions} - {""})
        return BagSummary(
            path=self.path, files=tuple(f.path for f in self._files),
            storage_identifier=STORAGE_IDENTIFIER,
            profile=self._files[0].profile, library=self._files[0].library,
            chunk_compression="+".join(compressions) or "none",
            message_count=message_count,
            start_ns=min(starts) if starts else 0, end_ns=max(ends) if ends else 0,
            size_bytes=sum(f.size for f in self._files),
            topics=tuple(TopicSummary(name, t["type"], t["count"], t["format"], t["profiles"],
                                      t["hash"]) for name, t in topics.items()),
            finalized=all(f.finalized for f in self._files),
            truncated=any(f.truncated for f in self._files),
            has_metadata_yaml=self._yaml is not None, ros_distro=distro, custom_data=custom,
            notes=tuple(notes), problems=tuple(problems),
            incomplete=custom.get(CUSTOM_INCOMPLETE_KEY, ""))

    def _metadata_record(self) -> dict[str, Any] | None:
        for file in self._files:
            text = file.metadata.get(METADATA_RECORD, {}).get("serialized_metadata")
            if text:
                try:
                    content = yaml.safe_load(text)
                except yaml.YAMLError:
                    continue
                if isinstance(content, dict):
                    return content
        return None

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """The messages in log-time order; ``topics``: recorded (absolute) names to keep.

        Raises:
            BagError: a chunk or message that is corrupt (CRC, index, sizes), naming it.
        """
        wanted = None if topics is None else set(topics)
        heap: list[tuple[int, int, int, int, Any]] = []
        for file_index, file in enumerate(self._files):
            selected = {cid for cid, ch in file.channels.items()
                        if wanted is None or ch.topic in wanted}
            for order, ref in enumerate(file.chunks):
                if ref.channels is None or ref.channels & selected:
                    heap.append((ref.start_ns, file_index, order, -1, ref))
            for order, offset in enumerate(file.loose_messages):
                message = file.loose_message(offset)
                if message.channel_id in selected:
                    heap.append((message.log_time, file_index, -1, order, message))
        heapq.heapify(heap)
        while heap:
            _, file_index, order, position, item = heapq.heappop(heap)
            file = self._files[file_index]
            if isinstance(item, _ChunkRef):
                position = 0
                for record in file.chunk_records(item):
                    if not isinstance(record, Message):
                        continue
                    channel = file.channels.get(record.channel_id)
                    if channel is None or (wanted is not None and channel.topic not in wanted):
                        continue
                    heapq.heappush(heap, (record.log_time, file_index, order, position, record))
                    position += 1
                continue
            channel = file.channels[item.channel_id]
            schema = file.schemas.get(channel.schema_id)
            yield BagMessage(channel.topic, schema.name if schema else "", bytes(item.data),
                             item.log_time, item.publish_time)

    def verify(self) -> VerifyReport:
        """Read every chunk and message of every file: chunk CRCs, message indexes, declared
        sizes, data-section and summary CRCs where the writer recorded them, and the counts
        against the statistics and ``metadata.yaml``. Never raises for corrupt content: every
        finding is one line in ``problems``."""
        totals = [0, 0, 0, 0, 0]
        problems = list(self.summary.problems)
        for file in self._files:
            chunks, messages, chunk_crcs, data_crcs, summary_crcs, found = file.verify()
            counts = (chunks, messages, chunk_crcs, data_crcs, summary_crcs)
            totals = [a + b for a, b in zip(totals, counts, strict=True)]
            problems.extend(p for p in found if p not in problems)
        return VerifyReport(totals[0], totals[1], totals[2], totals[3], totals[4],
                            tuple(problems))

    def close(self) -> None:
        for file in self._files:
            file.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _as_int(value: Any) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        return -1


def read_summary(path: Path | str) -> BagSummary:
    """The summary of the bag at ``path`` (directory or .mcap file)."""
    with BagReader(path) as reader:
        return reader.summary
