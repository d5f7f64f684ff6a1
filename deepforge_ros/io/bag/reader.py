"""``BagReader``: reads a bag directory (``metadata.yaml`` and its files) or one ``.mcap`` file.

It gives the bag's summary, its messages in log-time order and ``verify``.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import yaml
from mcap.records import (
    Message,
)

from deepforge_ros.io.bag.errors import BagError
from deepforge_ros.io.bag.format import (
    CUSTOM_INCOMPLETE_KEY,
    MAX_METADATA_YAML_BYTES,
    METADATA_FILE,
    METADATA_RECORD,
    PROFILE,
    STORAGE_IDENTIFIER,
)
from deepforge_ros.io.bag.mcap_file import _McapFile
from deepforge_ros.io.bag.qos import parse_offered_qos_profiles
from deepforge_ros.io.bag.summary import (
    BagMessage,
    BagSummary,
    TopicSummary,
    VerifyReport,
    _ChunkRef,
)


class BagReader:
    """Reads a bag directory or a single ``.mcap`` file.

    A directory holds ``metadata.yaml`` and its files, or only its ``.mcap`` files when the
    recorder never wrote ``metadata.yaml``.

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
        """Read every chunk and message of every file and check them.

        The checks: chunk CRCs, message indexes, declared sizes, data-section and summary CRCs
        where the writer recorded them, and the counts against the statistics and
        ``metadata.yaml``. Never raises for corrupt content: every finding is one line in
        ``problems``.
        """
        totals = [0, 0, 0, 0, 0]
        problems = list(self.summary.problems)
        for file in self._files:
            chunks, messages, chunk_crcs, data_crcs, summary_crcs, found = file.verify()
            counts = (chunks, messages, chunk_crcs, data_crcs, summary_crcs)
            totals = [a + b for a, b in zip(totals, counts, strict=True)]
            problems.extend(p for p in found if p not in problems)
        return VerifyReport(totals[0], totals[1], totals[2], totals[3], totals[4],
                            tuple(problems))

    def definitions(self) -> dict[str, str]:
        """The ``ros2msg`` definition text of every recorded type, by type name.

        A type recorded with several definitions (files of different builds) keeps the first.
        """
        out: dict[str, str] = {}
        for file in self._files:
            for schema in file.schemas.values():
                if schema.encoding == "ros2msg" and schema.name and schema.name not in out:
                    out[schema.name] = bytes(schema.data).decode("utf-8", errors="replace")
        return out

    def close(self) -> None:
        """Close the bag's files."""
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
