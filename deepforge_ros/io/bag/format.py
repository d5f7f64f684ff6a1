"""The MCAP layout rosbag2 writes, the reader's limits, and the record primitives.

The layout is given as constants (profile, encodings, metadata names, the writer's defaults);
the limits bound the sizes a file declares; the record primitives are what both sides use.
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Iterator
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.records import (
    DataEnd,
    Footer,
)
from mcap.writer import CompressionType

from deepforge_ros.io.bag.errors import _CorruptError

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


def _provisional_tail() -> bytes:
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return bytes(builder.end()) + MAGIC


_PROVISIONAL_TAIL = _provisional_tail()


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
    """The records of a chunk, decompressed with an output cap of their declared ``size``.

    A frame that expands beyond it is refused after ``size + 1`` bytes, never held whole.
    """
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
