"""One MCAP file read with bounded memory.

The reader uses its summary when the writer finished it, else a scan of its records; chunks are
decompressed with a cap and checked against their CRC and index.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import IO, Any

from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    Footer,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)

from deepforge_ros.io.bag.errors import _CORRUPT, BagError, _CorruptError
from deepforge_ros.io.bag.format import (
    _CHUNK_HEAD,
    _FOOTER_SIZE,
    _MESSAGE_HEAD,
    _RECORD_HEAD,
    MAGIC,
    MAX_CHUNK_BYTES,
    MAX_MESSAGE_BYTES,
    MAX_RECORD_BYTES,
    MAX_SUMMARY_BYTES,
    _decompress,
    _read_records,
    _stream,
)
from deepforge_ros.io.bag.summary import _ChunkRef


class _McapFile:
    """One MCAP file, read from its summary or, without one, by a scan of its records.

    The summary is there when the writer finished the file; the scan goes up to the last
    complete record. Every size the file declares is checked against the reader's limits and
    the file's own size before it is read.
    """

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
        """Walk the records from the header on, up to the end of what was written.

        The walk stops at the data section's end, the footer, or the first record that does
        not fit in the file (a write cut off by a kill). A file that ends without a footer,
        even between two records, was cut off too. A chunk that fails its checks is skipped (a
        problem), the scan goes on after it.
        """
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
        """The records inside one chunk, decompressed with a cap.

        They are checked against the chunk's CRC and its message index.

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
        """Check that the offsets the chunk's message index lists are the messages it holds.

        Otherwise a record whose length was changed to cover the next messages hides them.
        """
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
        """Read every chunk and loose message and check the file against what it declares.

        The chunks' CRCs, indexes and sizes are checked, the counts compared with the
        statistics, and the data-section and summary CRCs the writer recorded checked.

        Returns:
            (chunks, messages, chunk CRCs, data CRCs, summary CRCs checked, problems).
        """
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
