"""``BagWriter``: a crash-safe rosbag2-compatible MCAP writer, and what it does on a full disk."""

from __future__ import annotations

import contextlib
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, cast

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    DataEnd,
    Metadata,
    MetadataIndex,
    Statistics,
)
from mcap.writer import Writer

from deepforge_ros.graph.topics import QosSpec
from deepforge_ros.io.bag.errors import BagError, BagWriteError
from deepforge_ros.io.bag.format import (
    _PROVISIONAL_TAIL,
    COMPRESSIONS,
    CUSTOM_INCOMPLETE_KEY,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_FLUSH_PERIOD_S,
    DEFAULT_RESERVE_BYTES,
    LIBRARY,
    MAGIC,
    MESSAGE_ENCODING,
    METADATA_FILE,
    METADATA_RECORD,
    METADATA_VERSION,
    PROFILE,
    RESERVE_FILE,
    ROS_DISTRO,
    SCHEMA_ENCODING,
    STORAGE_IDENTIFIER,
)
from deepforge_ros.io.bag.mcap_file import _McapFile
from deepforge_ros.io.bag.output_file import ProvisionalFooterFile, describe_os_error
from deepforge_ros.io.bag.paths import bag_file_name
from deepforge_ros.io.bag.qos import offered_qos_profile
from deepforge_ros.io.bag.reader import BagReader
from deepforge_ros.io.bag.summary import BagSummary
from deepforge_ros.io.bag.type_hash import type_hash_or_empty
from deepforge_ros.io.bag.yaml_writer import dump_yaml
from deepforge_ros.io.msgdefs import full_definition, normalize_type_name


@dataclass
class _TopicState:
    name: str
    type: str
    channel_id: int
    profiles: tuple[dict[str, Any], ...]
    type_hash: str
    message_count: int = 0
    bytes: int = 0


class BagWriter:
    """Writes one rosbag2-compatible bag directory.

    The directory holds ``<directory>/<name>_0.mcap`` and, on ``close``, ``metadata.yaml``.
    Thread-safe (one lock); messages go in with their own log time (receive time, ns) and
    should come in log-time order, as a recorder produces them.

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
            self._file = ProvisionalFooterFile(self.path)
            self._writer = Writer(cast(IO[Any], self._file), chunk_size=chunk_size,
                                  compression=COMPRESSIONS[compression],
                                  enable_data_crcs=True)
            self._writer.start(profile=PROFILE, library=LIBRARY)
        except OSError as error:
            self._reserve.unlink(missing_ok=True)
            raise BagError(f"{self.directory}: cannot start the bag: "
                           f"{describe_os_error(error)}") from None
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
        """Register a topic (absolute name) before its first message.

        Registering it again with the same type is a no-op.

        Args:
            name: the absolute topic name.
            type_name: its message type, e.g. ``deepforge_msgs/msg/PressEvent``.
            qos: the contract QoS its publishers offer, or rosbag2 profiles.
            type_description_hash: the type's RIHS01 hash; None: from the installed type
                description (empty when there is none).

        Raises:
            BagError: the topic is already recorded with another type.
            BagWriteError: the disk filled up (the writer stops, as in ``write``).
        """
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
        """Close the open chunk if its oldest message is ``flush_period_s`` old.

        Call this periodically, so that a quiet topic does not keep messages in memory.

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
        """How many chunks ``flush_if_due`` closed because their oldest message was too old."""
        return self._chunks_closed_by_time

    def topic_counts(self) -> dict[str, tuple[int, int]]:
        """Messages and payload bytes written per topic so far."""
        with self._lock:
            return {t.name: (t.message_count, t.bytes) for t in self._topics.values()}

    @property
    def closed(self) -> bool:
        """Whether the writer takes no more messages: closed, or stopped by a failure."""
        return self._closed is not None or bool(self._failure)

    @property
    def failure(self) -> str:
        """Why the writer stopped before ``close`` (a full disk, an I/O error), or ""."""
        return self._failure

    # close

    def bag_metadata(self, counts: Mapping[int, int] | None = None,
                     span_ns: tuple[int, int] | None = None) -> dict[str, Any]:
        """The bag's rosbag2 metadata (the content of ``rosbag2_bagfile_information``).

        Args:
            counts: messages per channel id, replacing what was written when only part of it
                reached the disk.
            span_ns: (first, last) log time, likewise.
        """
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
        """Finish the file, write ``metadata.yaml`` and return the bag's summary as read back.

        Finishing writes the last chunk, the ``rosbag2`` metadata record, the summary with
        statistics and the footer. Idempotent.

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
        """Stop writing after ``error``: seal the file as it is on disk, write metadata.yaml.

        The writer is closed afterwards. Returns the error to raise (the reason is also in the
        bag).
        """
        self._failure = (f"recording stopped while {doing}: {describe_os_error(error)}; the "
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
                problem = f"no room for the summary: {describe_os_error(seal_error)}"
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
                            f"{describe_os_error(yaml_error)}")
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
        """Write the ending of the file from what is on disk.

        The ending is the ``rosbag2`` metadata record, DataEnd with the data section's CRC, a
        summary (schemas, channels, statistics, chunk indexes, metadata index) that counts only
        the messages on disk, footer and magic.
        """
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
