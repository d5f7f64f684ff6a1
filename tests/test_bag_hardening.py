"""Hostile and damaged bags, and a disk that fills while recording.

Reading: every size a file declares is checked before anything is allocated or decompressed
(a zstd chunk that expands to 2 GiB is refused with the reader's memory staying below a few
hundred MB, measured on a child process), a chunk's CRC and message index are checked when it
is read, and every corruption is one line, or a partial read that says what was skipped, with
a non-zero exit of ``deepforge bag-info`` (``--verify`` reads every chunk).

Writing: a recorder whose disk fills (a real tmpfs of a few MiB, mounted for the test; the
recorder and the publisher are separate processes) stops recording, says so on /diagnostics
(ERROR) and in its log, keeps running, and leaves a bag whose summary and metadata.yaml count
exactly what rosbags and the mcap library can read from it, marked incomplete with the reason.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import struct
import subprocess
import sys
import textwrap
import time
import uuid
import zlib
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Schema
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader

from deepforge_ros.graph import topics
from deepforge_ros.io.bag import (
    MAGIC,
    MAX_CHUNK_BYTES,
    BagError,
    BagReader,
    BagWriteError,
    BagWriter,
)

ROOT = Path(__file__).resolve().parents[1]
EVENTS = "/press1/press/events"
EVENT_TYPE = "deepforge_msgs/msg/PressEvent"
GIB = 2**30
RSS_LIMIT_MB = 300  # "a few hundred MB" for the reading child (python + mcap + zstd ~ 60 MB)


def event_cdr(index: int) -> bytes:
    from deepforge_msgs.msg import PressEvent

    return bytes(serialize_message(PressEvent(workpiece_id=f"wp-{index:04d}", stroke_index=1,
                                              detail=f"event {index}")))


def write_bag(directory: Path, count: int = 54, compression: str = "zstd",
              per_chunk: int = 0) -> Path:
    """A finalized bag of ``count`` PressEvents on one topic; ``per_chunk`` > 0 closes a
    chunk every that many messages."""
    with BagWriter(directory, compression=compression, flush_period_s=60.0) as writer:
        writer.add_topic(EVENTS, EVENT_TYPE, topics.PRESS_EVENTS.qos)
        for index in range(count):
            writer.write(EVENTS, event_cdr(index), 1_000_000_000 + index * 1_000_000)
            if per_chunk and (index + 1) % per_chunk == 0:
                writer.flush()
    return next(directory.glob("*.mcap"))


def records_at(data: bytes | bytearray, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(offset, opcode, length) of the top-level records in data[start:end]."""
    offset = start
    while offset + 9 <= end:
        opcode, length = struct.unpack_from("<BQ", data, offset)
        yield offset, opcode, length
        offset += 9 + length


def chunks(data: bytes | bytearray) -> list[int]:
    """Offsets of the chunk records of an MCAP file's data section."""
    header_length = struct.unpack_from("<Q", data, 9)[0]
    found = []
    for offset, opcode, _ in records_at(data, 17 + header_length, len(data)):
        if opcode == Opcode.DATA_END:
            break
        if opcode == Opcode.CHUNK:
            found.append(offset)
    return found


def first_chunk(data: bytes | bytearray) -> int:
    return chunks(data)[0]


def bag_info(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deepforge_ros.cli", "bag-info", *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)


def no_traceback(result: subprocess.CompletedProcess[str]) -> None:
    assert "Traceback" not in result.stderr and "MemoryError" not in result.stderr, (
        result.stderr)


def peak_rss_mb(code: str) -> tuple[int, str, str, float]:
    """Run ``code`` in a fresh grandchild and return (exit code, stdout, stderr, its peak RSS
    in MB, from ``getrusage(RUSAGE_CHILDREN)`` of a wrapper that starts nothing else)."""
    wrapper = textwrap.dedent(f"""
        import resource, subprocess, sys
        result = subprocess.run([sys.executable, "-c", {code!r}], capture_output=True,
                                text=True)
        sys.stdout.write(result.stdout)
        sys.stderr.write(result.stderr)
        print("RSS", resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
        sys.exit(result.returncode)
    """)
    result = subprocess.run([sys.executable, "-c", wrapper], cwd=ROOT, capture_output=True,
                            text=True, timeout=300)
    lines = result.stdout.strip().splitlines()
    rss_kb = int(lines[-1].split()[1])
    return result.returncode, "\n".join(lines[:-1]), result.stderr, rss_kb / 1024


def mcap_file(path: Path, chunk: Chunk) -> Path:
    """A summary-less MCAP file (as a recorder leaves it between writes): header, schema,
    channel, the given chunk, DataEnd, Footer."""
    builder = RecordBuilder()
    Header(profile="ros2", library="test").write(builder)
    Schema(id=1, name=EVENT_TYPE, encoding="ros2msg", data=b"string workpiece_id").write(builder)
    Channel(id=1, topic=EVENTS, message_encoding="cdr", schema_id=1, metadata={}).write(builder)
    chunk.write(builder)
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    path.write_bytes(MAGIC + bytes(builder.end()) + MAGIC)
    return path


@pytest.fixture(scope="module")
def zstd_bomb() -> bytes:
    """A zstd frame of 2 GiB of zeros (~100 kB compressed)."""
    compressor = zstandard.ZstdCompressor(level=1).compressobj()
    block = bytes(2**24)
    parts = [compressor.compress(block) for _ in range(2 * GIB // len(block))]
    parts.append(compressor.flush())
    return b"".join(parts)


READ_ALL = """import sys
from deepforge_ros.io.bag import BagError, BagReader
try:
    with BagReader({path!r}) as reader:
        n = sum(1 for _ in reader.messages())
        print("read", n, reader.summary.problems)
except BagError as error:
    print(f"error: {{error}}", file=sys.stderr)
    sys.exit(1)
"""


@pytest.mark.parametrize("declared", ["honest", "lying"])
def test_a_zstd_chunk_that_expands_to_2_gib_is_refused_in_bounded_memory(
        tmp_path: Path, zstd_bomb: bytes, declared: str) -> None:
    size = 2 * GIB if declared == "honest" else 1024 * 1024
    path = mcap_file(tmp_path / "bomb.mcap", Chunk(
        message_start_time=0, message_end_time=0, uncompressed_size=size,
        uncompressed_crc=0, compression="zstd", data=zstd_bomb))
    assert path.stat().st_size < 1024 * 1024
    code, out, err, rss_mb = peak_rss_mb(
        "import sys\nfrom deepforge_ros.cli import main\n"
        f"sys.exit(main(['bag-info', {str(path)!r}]))")
    assert code == 1, (out, err)
    assert "Traceback" not in err and "MemoryError" not in err
    expected = (f"over the reader's limit of {MAX_CHUNK_BYTES}" if declared == "honest"
                else "decompress to more than the 1048576 bytes it declares")
    assert expected in err and "skipped" in err
    assert rss_mb < RSS_LIMIT_MB, f"bag-info peaked at {rss_mb:.0f} MB"
    # replay's reading (BagReader.messages) of the same file
    code, out, err, rss_mb = peak_rss_mb(READ_ALL.format(path=str(path)))
    assert code == 0 and out.startswith("read 0 (") and expected in out, (out, err)
    assert rss_mb < RSS_LIMIT_MB, f"reading peaked at {rss_mb:.0f} MB"


def test_an_lz4_chunk_that_expands_beyond_its_size_is_refused(tmp_path: Path) -> None:
    import lz4.frame  # type: ignore[import-untyped]

    path = mcap_file(tmp_path / "bomb.mcap", Chunk(
        message_start_time=0, message_end_time=0, uncompressed_size=4096, uncompressed_crc=0,
        compression="lz4", data=lz4.frame.compress(bytes(64 * 2**20))))
    with BagReader(path) as reader:
        assert reader.summary.message_count == 0
        (problem,) = reader.summary.problems
    assert "decompress to more than the 4096 bytes it declares" in problem


@pytest.mark.parametrize("finalized", [True, False], ids=["finalized", "summary-less"])
def test_a_chunk_with_records_length_2_pow_40_is_one_line(tmp_path: Path,
                                                         finalized: bool) -> None:
    path = write_bag(tmp_path / "bag", per_chunk=18)
    data = bytearray(path.read_bytes())
    chunk = chunks(data)[1]  # the first holds the schema and channel records
    name_length = struct.unpack_from("<I", data, chunk + 9 + 28)[0]
    struct.pack_into("<Q", data, chunk + 9 + 32 + name_length, 2**40)
    target = tmp_path / "crafted.mcap"
    if finalized:
        target.write_bytes(data)
    else:  # as a killed recorder leaves it: no summary, so opening scans the chunks
        summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
        tail = RecordBuilder()
        DataEnd(data_section_crc=0).write(tail)
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(tail)
        target.write_bytes(bytes(data[:summary_start - 13]) + bytes(tail.end()) + MAGIC)
    result = bag_info("--verify", str(target))
    no_traceback(result)
    assert result.returncode == 1
    assert f"chunk at byte {chunk} is corrupt (its records_length {2**40} does not match" in (
        result.stderr)
    code, out, err, _ = peak_rss_mb(READ_ALL.format(path=str(target)))
    assert "MemoryError" not in err and "Traceback" not in err
    if finalized:  # found while reading the messages: one line, exit 1
        assert code == 1 and err.strip().count("\n") == 0 and "records_length" in err
    else:  # found on opening: the other chunks are read, the problem says what was skipped
        assert code == 0 and "read 36 (" in out and "skipped" in out


def test_a_message_length_that_swallows_messages_is_detected(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "bag", count=54, compression="none")
    data = bytearray(path.read_bytes())
    chunk = first_chunk(data)
    name_length = struct.unpack_from("<I", data, chunk + 9 + 28)[0]
    records_start = chunk + 9 + 32 + name_length + 8
    records_length = struct.unpack_from("<Q", data, records_start - 8)[0]
    messages = [o for o, op, _ in records_at(data, records_start, records_start + records_length)
                if op == Opcode.MESSAGE]
    assert len(messages) == 54
    # message 10 now covers itself and the next 7; the chunk's CRC is recomputed to match
    swallowed_end = messages[18]
    struct.pack_into("<Q", data, messages[10] + 1, swallowed_end - messages[10] - 9)
    crc = zlib.crc32(bytes(data[records_start:records_start + records_length]))
    struct.pack_into("<I", data, chunk + 9 + 24, crc)
    crafted = tmp_path / "crafted.mcap"
    crafted.write_bytes(data)
    with BagReader(crafted) as reader, pytest.raises(BagError) as caught:
        list(reader.messages())
    assert "its message index lists 54 messages, its records hold 47" in str(caught.value)
    assert "\n" not in str(caught.value)
    result = bag_info("--verify", str(crafted))
    no_traceback(result)
    assert result.returncode == 1 and "records hold 47" in result.stderr
    assert "the statistics count 54 messages, the chunks hold 0" in result.stderr
    # rosbags, for comparison, reads the crafted file without a word: 47 messages
    with AnyReader([crafted]) as any_reader:
        assert sum(1 for _ in any_reader.messages()) == 47


def test_a_non_utf8_metadata_yaml_is_one_line(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", count=3)
    metadata = tmp_path / "bag" / "metadata.yaml"
    metadata.write_bytes(metadata.read_bytes().replace(b"rosbag2_bagfile_information",
                                                       b"rosbag2_bagfile_\xff\xfenformation"))
    result = bag_info(str(tmp_path / "bag"))
    no_traceback(result)
    assert result.returncode == 1
    assert result.stderr.strip() == (f"deepforge bag-info: {metadata}: not a rosbag2 metadata "
                                     "file (not UTF-8: byte 16)")


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_flipped_bytes_inside_a_chunk_are_found_by_verify(tmp_path: Path,
                                                          compression: str) -> None:
    path = write_bag(tmp_path / "bag", count=54, compression=compression, per_chunk=27)
    data = bytearray(path.read_bytes())
    chunk = first_chunk(data)
    length = struct.unpack_from("<Q", data, chunk + 1)[0]
    middle = chunk + 9 + length // 2
    data[middle:middle + 4] = bytes(b ^ 0x5A for b in data[middle:middle + 4])
    path.write_bytes(data)
    plain = bag_info(str(tmp_path / "bag"))  # the summary alone cannot see it
    assert plain.returncode == 0 and "finalized" in plain.stdout
    result = bag_info("--verify", str(tmp_path / "bag"))
    no_traceback(result)
    assert result.returncode == 1
    assert "Verify:            FAILED: 2 chunks, 27 messages read" in result.stdout
    assert f"chunk at byte {chunk} is corrupt" in result.stderr
    if compression == "none":
        assert "CRC mismatch" in result.stderr
    assert "the statistics count 54 messages, the chunks hold 27" in result.stderr
    with BagReader(tmp_path / "bag") as reader, pytest.raises(BagError, match="is corrupt"):
        list(reader.messages())


def test_verify_passes_a_good_bag_and_checks_every_crc(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", count=54, per_chunk=10)
    result = bag_info("--verify", "--json", str(tmp_path / "bag"))
    assert result.returncode == 0, result.stderr
    verify = json.loads(result.stdout)["verify"]
    assert verify == {"chunks": 6, "messages": 54, "chunk_crcs_checked": 6,
                      "data_crcs_checked": 1, "summary_crcs_checked": 1, "problems": [],
                      "ok": True}


def test_a_flipped_summary_byte_is_a_problem_and_the_chunks_are_scanned(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "bag", count=20)
    data = bytearray(path.read_bytes())
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
    data[summary_start + 40] ^= 0xFF
    path.write_bytes(data)
    result = bag_info(str(tmp_path / "bag"))
    assert result.returncode == 1 and "summary CRC mismatch" in result.stderr
    with BagReader(tmp_path / "bag") as reader:
        assert sum(1 for _ in reader.messages()) == 20


# ----------------------------------------------------------------------- a full disk

@contextlib.contextmanager
def small_filesystem(size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted for the test (we run as root); skipped where mounting is
    not permitted."""
    mount_point = Path("/tmp") / f"deepforge-full-{uuid.uuid4().hex[:8]}"
    mount_point.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs",
                             str(mount_point)], capture_output=True, text=True)
    if result.returncode != 0:
        mount_point.rmdir()
        pytest.skip(f"cannot mount a small tmpfs here: {result.stderr.strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)
        with contextlib.suppress(OSError):
            mount_point.rmdir()


def check_counts_agree(directory: Path) -> int:
    """Summary, metadata.yaml, rosbags and the mcap library agree on what can be read."""
    with BagReader(directory) as reader:
        summary = reader.summary
        read = sum(1 for _ in reader.messages())
        assert reader.verify().ok, reader.verify().problems
    assert not summary.problems and summary.message_count == read
    info = yaml.safe_load((directory / "metadata.yaml").read_text())
    info = info["rosbag2_bagfile_information"]
    assert info["message_count"] == read == sum(
        t["message_count"] for t in info["topics_with_message_count"])
    with AnyReader([directory]) as any_reader:
        assert any_reader.message_count == read
        assert sum(1 for _ in any_reader.messages()) == read
    mcap_path = next(directory.glob("*.mcap"))
    with open(mcap_path, "rb") as handle:
        mcap_reader = make_reader(handle)
        stats = mcap_reader.get_summary().statistics  # type: ignore[union-attr]
        assert stats is not None and stats.message_count == read
        assert sum(1 for _ in mcap_reader.iter_messages()) == read
    return read


def test_a_writer_on_a_full_disk_seals_what_is_on_disk(tmp_path: Path) -> None:
    with small_filesystem("3m") as mount:
        writer = BagWriter(mount / "bag", compression="none", flush_period_s=60.0)
        writer.add_topic(EVENTS, EVENT_TYPE, topics.PRESS_EVENTS.qos)
        accepted = 0
        failure: BagWriteError | None = None
        while failure is None:
            try:
                writer.write(EVENTS, os.urandom(2000) + event_cdr(accepted), 10**9 + accepted)
            except BagWriteError as error:
                failure = error
            else:
                accepted += 1
        assert "No space left on device (ENOSPC)" in str(failure)
        assert writer.closed and writer.failure
        with pytest.raises(BagError, match="is closed"):
            writer.write(EVENTS, b"x" * 8, 0)
        summary = failure.summary
        assert summary is not None and summary.finalized and 0 < summary.message_count < accepted
        assert summary.incomplete.startswith("recording stopped while writing a message of "
                                             f"{EVENTS}: No space left on device (ENOSPC)")
        assert check_counts_agree(mount / "bag") == summary.message_count
        assert not (mount / "bag" / ".deepforge_reserve").exists()
        shutil.copytree(mount / "bag", tmp_path / "bag")
    result = bag_info(str(tmp_path / "bag"))
    assert result.returncode == 0
    assert "Status:            incomplete (finalized): recording stopped" in result.stdout


def test_a_file_size_limit_leaves_a_summary_less_bag_with_honest_metadata(
        tmp_path: Path) -> None:
    """EFBIG (RLIMIT_FSIZE, in a child): not even the summary fits; the file keeps a valid
    summary-less ending and metadata.yaml counts what is on disk."""
    code = textwrap.dedent(f"""
        import os, resource, signal, sys
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1_500_000, 1_500_000))
        from deepforge_ros.graph import topics
        from deepforge_ros.io.bag import BagWriteError, BagWriter
        writer = BagWriter({str(tmp_path / 'bag')!r}, compression="none", flush_period_s=60.0,
                           chunk_size=1000)  # one chunk per message: a tiny gap
        writer.add_topic({EVENTS!r}, {EVENT_TYPE!r}, topics.PRESS_EVENTS.qos)
        try:
            for index in range(100_000):
                writer.write({EVENTS!r}, os.urandom(3000), 10**9 + index)
        except BagWriteError as error:
            print(error)
            sys.exit(3)
    """)
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 3, result.stderr
    assert "File too large (EFBIG)" in result.stdout and "no room for the summary" in (
        result.stdout)
    with BagReader(tmp_path / "bag") as reader:
        summary = reader.summary
        read = sum(1 for _ in reader.messages())
    assert not summary.finalized and not summary.problems and read > 0
    assert summary.message_count == read and "File too large" in summary.incomplete
    info = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    assert info["rosbag2_bagfile_information"]["message_count"] == read
    with AnyReader([tmp_path / "bag"]) as any_reader:
        assert sum(1 for _ in any_reader.messages()) == read


@pytest.mark.ros
def test_a_recorder_whose_disk_fills_stops_cleanly_and_says_so(tmp_path: Path) -> None:
    from tests.graph_probe import Probe
    from tests.test_recorder_node import Lines, start_recorder, stop

    with small_filesystem("3m") as mount:
        directory = mount / "bag"
        recorder = start_recorder(directory, "/press1", "-p", "compression:=none")
        probe = Probe("/press1", name="full_disk_probe")
        publisher = None
        try:
            assert recorder.stdout is not None
            out = Lines(recorder.stdout)
            assert out.wait_for("recording to ", timeout=60), out.seen
            # 300 kB IR frames (and the rest of the contract), more than the disk holds
            publisher = subprocess.Popen(
                [sys.executable, "-m", "tests.procs.bag_procs", "publish", "/press1", "40"],
                cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True)
            status = probe.wait_for(
                topics.DIAGNOSTICS.name,
                lambda a: any(s.name.endswith("recorder: bag") and s.level == b"\x02"
                              for s in a.status), timeout=90)
            error = next(s for s in status.status if s.name.endswith("recorder: bag"))
            assert error.message.startswith("recording stopped: recording stopped while ")
            assert "No space left on device (ENOSPC)" in error.message
            values = {kv.key: kv.value for kv in error.values}
            assert int(values["messages_in_bag"]) > 0
            time.sleep(1.0)
            assert recorder.poll() is None, "the recorder died"
            # still reporting the failure, and still alive, seconds later
            later = probe.wait_for(
                topics.DIAGNOSTICS.name,
                lambda a: a is not status and any(
                    s.name.endswith("recorder: bag") and s.level == b"\x02" for s in a.status),
                timeout=30)
            assert later is not None and recorder.poll() is None
            recorder.send_signal(2)  # SIGINT: the usual shutdown path
            code = recorder.wait(timeout=30)
        finally:
            probe.close()
            if publisher is not None:
                with contextlib.suppress(OSError):
                    publisher.stdin.close()  # type: ignore[union-attr]
                stop(publisher)
            stop(recorder)
        lines = out.rest()
        stderr = recorder.stderr.read() if recorder.stderr else ""
        assert code == 0, stderr
        assert "Traceback" not in stderr
        assert sum("No space left on device" in line for line in stderr.splitlines()) == 1
        assert any(line.startswith(f"bag incomplete: {directory}") for line in lines), lines
        with BagReader(directory) as reader:
            summary = reader.summary
        assert summary.finalized and "No space left on device (ENOSPC)" in summary.incomplete
        assert check_counts_agree(directory) == summary.message_count > 0
