"""What a bag holds, as the reader reports it.

Messages, topics, the bag's summary, the chunks of a file and what ``verify`` checked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from mcap.records import (
    ChunkIndex,
)

from deepforge_ros.graph.topics import QosSpec
from deepforge_ros.io.bag.qos import qos_spec_from_profiles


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
        """JSON-ready, with the fields ``ros2 bag info`` shows."""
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
    writer's own reason when it had to stop early (a full disk), "" otherwise.
    """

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
        """Last minus first log time (ns); 0 for a bag without messages."""
        return self.end_ns - self.start_ns if self.message_count else 0

    def topic(self, name: str) -> TopicSummary:
        """The recorded topic of that name.

        Raises:
            KeyError: the bag has no such topic.
        """
        for topic in self.topics:
            if topic.name == name:
                return topic
        raise KeyError(f"{name} is not a topic of {self.path}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: every field, the topics included (``deepforge bag-info --json``)."""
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
        """Whether the verification found no problem."""
        return not self.problems
