"""The bag writer and reader (deepforge_ros.io.bag) in one process: real rclpy CDR of every
recorded type, read back by rosbags (an independent implementation), the mcap library and our
reader; rosbag2's metadata formats; chunks closed by time; unfinalized and cut-off files."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosHistory, QosReliability

from deepforge_ros.graph import topics
from deepforge_ros.graph.topics import QosSpec
from deepforge_ros.io.bag import (
    INFINITE_DURATION,
    METADATA_VERSION,
    BagError,
    BagReader,
    BagWriter,
    dump_yaml,
    new_run_id,
    offered_qos_profile,
    parse_offered_qos_profiles,
    qos_spec_from_profiles,
    read_summary,
    type_hash,
)
from deepforge_ros.io.recorded_types import RECORDED_TYPES
from tests.procs.bag_procs import sample_cdr, sample_message

NAMESPACE = "/press1"
PER_TOPIC = 4
T0_NS = 1_797_000_000_000_000_000


def contract_names() -> dict[str, topics.Topic]:
    return {topics.resolve(t.name, NAMESPACE): t for t in topics.TOPICS}


def write_sample_bag(directory: Path, compression: str = "zstd") -> dict[str, list[bytes]]:
    """PER_TOPIC messages on every contract topic, interleaved 1 ms apart; returns the CDR
    bytes per topic in order."""
    written: dict[str, list[bytes]] = {}
    with BagWriter(directory, compression=compression,
                   custom_data={"deepforge_ros/namespace": NAMESPACE}) as bag:
        for name, topic in contract_names().items():
            bag.add_topic(name, topic.type, topic.qos)
        step = 0
        for index in range(PER_TOPIC):
            for name, topic in contract_names().items():
                data = sample_cdr(topic.type, index)
                bag.write(name, data, T0_NS + step * 1_000_000, T0_NS + step * 1_000_000 - 7)
                written.setdefault(name, []).append(data)
                step += 1
    return written


@pytest.fixture(scope="module")
def sample_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[bytes]]]:
    directory = tmp_path_factory.mktemp("bags") / new_run_id()
    return directory, write_sample_bag(directory)


def test_every_recorded_type_is_in_the_contract() -> None:
    assert {t.type for t in topics.TOPICS} == set(RECORDED_TYPES)


def test_round_trip_through_rosbags(sample_bag: tuple[Path, dict[str, list[bytes]]]) -> None:
    directory, written = sample_bag
    assert (directory / f"{directory.name}_0.mcap").is_file()
    contract = contract_names()
    with AnyReader([directory]) as reader:  # the directory: metadata.yaml + the MCAP file
        by_topic = {c.topic: c for c in reader.connections}
        assert set(by_topic) == set(contract)
        for name, connection in by_topic.items():
            spec = contract[name].qos
            assert connection.msgtype == contract[name].type
            assert connection.msgcount == PER_TOPIC
            assert connection.digest == type_hash(contract[name].type)
            [qos] = connection.ext.offered_qos_profiles
            assert qos.history == QosHistory.KEEP_LAST and qos.depth == spec.depth
            assert qos.reliability == (QosReliability.RELIABLE if spec.reliability == "reliable"
                                       else QosReliability.BEST_EFFORT)
            assert qos.durability == (QosDurability.TRANSIENT_LOCAL
                                      if spec.durability == "transient_local"
                                      else QosDurability.VOLATILE)
            deadline = ((30, 0) if spec.deadline_s else
                        (INFINITE_DURATION["sec"], INFINITE_DURATION["nsec"]))
            assert (qos.deadline.sec, qos.deadline.nsec) == deadline
        seen: dict[str, list[bytes]] = {}
        times = []
        for connection, log_time, raw in reader.messages():
            seen.setdefault(connection.topic, []).append(raw)
            times.append(log_time)
            decoded = reader.deserialize(raw, connection.msgtype)  # schemas from the file
            index = len(seen[connection.topic]) - 1
            original = sample_message(connection.msgtype, index)
            if hasattr(original, "header"):
                assert decoded.header.stamp.sec == original.header.stamp.sec
                assert decoded.header.frame_id == "press"
            if connection.msgtype == "deepforge_msgs/msg/MicrostructureField":
                np.testing.assert_array_equal(decoded.data, np.asarray(original.data))
            if connection.msgtype == "sensor_msgs/msg/Image":
                assert decoded.encoding == original.encoding
                assert bytes(decoded.data) == bytes(original.data)
            if connection.msgtype == "deepforge_msgs/msg/PressEvent":
                assert decoded.workpiece_id == original.workpiece_id
                assert decoded.detail == original.detail
        assert seen == written
        assert times == sorted(times)
    with AnyReader([directory / f"{directory.name}_0.mcap"]) as reader:  # the bare file
        assert sum(1 for _ in reader.messages()) == PER_TOPIC * len(contract)


def test_round_trip_through_our_reader_and_mcap(
        sample_bag: tuple[Path, dict[str, list[bytes]]]) -> None:
    directory, written = sample_bag
    with BagReader(directory) as reader:
        messages = list(reader.messages())
        summary = reader.summary
    assert summary.finalized and not summary.truncated and summary.has_metadata_yaml
    assert summary.notes == ()
    assert summary.message_count == len(messages) == PER_TOPIC * len(written)
    assert [m.log_time_ns for m in messages] == [T0_NS + k * 1_000_000
                                                 for k in range(len(messages))]
    assert all(m.publish_time_ns == m.log_time_ns - 7 for m in messages)
    got: dict[str, list[bytes]] = {}
    for m in messages:
        got.setdefault(m.topic, []).append(m.data)
    assert got == written
    assert summary.custom_data == {"deepforge_ros/namespace": NAMESPACE}
    assert summary.chunk_compression == "zstd" and summary.ros_distro
    fields = topics.resolve(topics.FIELDS.name, NAMESPACE)
    with BagReader(directory) as reader:
        assert [m.data for m in reader.messages([fields])] == written[fields]
    with open(summary.files[0], "rb") as handle:
        mcap = make_reader(handle)
        assert mcap.get_header().profile == "ros2"
        stats = mcap.get_summary().statistics
        assert stats.message_count == summary.message_count
        assert {s.encoding for s in mcap.get_summary().schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in mcap.get_summary().channels.values()} == {"cdr"}
        assert [m.name for m in mcap.iter_metadata()] == ["rosbag2"]


def test_metadata_yaml_is_rosbag2_version_9(
        sample_bag: tuple[Path, dict[str, list[bytes]]]) -> None:
    directory, written = sample_bag
    info = yaml.safe_load((directory / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    file_name = f"{directory.name}_0.mcap"
    total = PER_TOPIC * len(written)
    assert info["version"] == METADATA_VERSION == 9
    assert info["storage_identifier"] == "mcap"
    assert info["message_count"] == total
    assert info["starting_time"]["nanoseconds_since_epoch"] == T0_NS
    assert info["duration"]["nanoseconds"] == (total - 1) * 1_000_000
    assert info["relative_file_paths"] == [file_name]
    assert info["files"] == [{"path": file_name,
                              "starting_time": {"nanoseconds_since_epoch": T0_NS},
                              "duration": {"nanoseconds": (total - 1) * 1_000_000},
                              "message_count": total}]
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["ros_distro"] == "jazzy"
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in info["topics_with_message_count"]}
    assert counts == dict.fromkeys(written, PER_TOPIC)
    for entry in info["topics_with_message_count"]:
        meta = entry["topic_metadata"]
        assert meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"].startswith("RIHS01_")
        assert isinstance(meta["offered_qos_profiles"], list)  # version 9: a YAML list
    # The MCAP's rosbag2 metadata record holds the same document.
    with open(directory / file_name, "rb") as handle:
        [record] = list(make_reader(handle).iter_metadata())
    assert yaml.safe_load(record.metadata["serialized_metadata"]) == info


def test_offered_qos_text_is_what_rosbag2_writes() -> None:
    """yaml-cpp's block style of rosbag2 Jazzy (policies as strings, durations {sec, nsec})."""
    text = dump_yaml([offered_qos_profile(QosSpec("reliable", "volatile", 10, deadline_s=30))])
    assert text == (
        "- history: keep_last\n"
        "  depth: 10\n"
        "  reliability: reliable\n"
        "  durability: volatile\n"
        "  deadline:\n"
        "    sec: 30\n"
        "    nsec: 0\n"
        "  lifespan:\n"
        "    sec: 9223372036\n"
        "    nsec: 854775807\n"
        "  liveliness: automatic\n"
        "  liveliness_lease_duration:\n"
        "    sec: 9223372036\n"
        "    nsec: 854775807\n"
        "  avoid_ros_namespace_conventions: false\n")
    for topic in topics.TOPICS:
        profiles = parse_offered_qos_profiles(dump_yaml([offered_qos_profile(topic.qos)]))
        assert qos_spec_from_profiles(profiles) == topic.qos


def test_version_8_integer_policies_are_understood() -> None:
    text = ("- history: 1\n  depth: 5\n  reliability: 2\n  durability: 1\n"
            "  deadline: {sec: 0, nsec: 0}\n  lifespan: {sec: 0, nsec: 0}\n  liveliness: 1\n"
            "  liveliness_lease_duration: {sec: 0, nsec: 0}\n"
            "  avoid_ros_namespace_conventions: false\n")
    assert qos_spec_from_profiles(parse_offered_qos_profiles(text)) == QosSpec(
        "best_effort", "transient_local", 5)
    # discovery's "unknown" history and depth 0 -> keep_last of the default depth
    unknown = [dict(offered_qos_profile(topics.FIELDS.qos), history="unknown", depth=0)]
    assert qos_spec_from_profiles(unknown).depth == 10


def test_type_hash_is_what_discovery_reports() -> None:
    import rclpy

    from deepforge_ros.io.msg_types import message_class

    rclpy.init()
    try:
        node = rclpy.create_node("test_type_hash")
        for k, type_name in enumerate(RECORDED_TYPES):
            node.create_publisher(message_class(type_name), f"type_hash_{k}", 1)
        for k, type_name in enumerate(RECORDED_TYPES):
            [info] = node.get_publishers_info_by_topic(f"/type_hash_{k}")
            assert str(info.topic_type_hash) == type_hash(type_name), type_name
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_a_chunk_is_written_once_its_oldest_message_is_one_flush_period_old(
        tmp_path: Path) -> None:
    clock = FakeClock()
    bag = BagWriter(tmp_path / "bag", flush_period_s=1.0, monotonic=clock)
    bag.add_topic("/press/events", topics.PRESS_EVENTS.type, topics.PRESS_EVENTS.qos)
    data = sample_cdr(topics.PRESS_EVENTS.type, 0)
    empty_size = bag.file_size
    bag.write("/press/events", data, 1)
    clock.now += 0.5
    bag.write("/press/events", data, 2)
    assert bag.pending_messages == 2 and bag.file_size == empty_size  # still in memory
    assert not bag.flush_if_due()
    clock.now += 0.5  # the first message is now 1 s old
    assert bag.flush_if_due()
    assert bag.pending_messages == 0 and bag.file_size > empty_size
    with BagReader(bag.path) as reader:  # readable while the writer is still open
        assert [m.log_time_ns for m in reader.messages()] == [1, 2]
        assert not reader.summary.finalized
    bag.write("/press/events", data, 3)
    clock.now += 1.5
    bag.write("/press/events", data, 4)  # a write also closes a due chunk
    assert bag.pending_messages == 0 and bag.chunks_closed_by_time == 2
    summary = bag.close()
    assert summary.message_count == 4 and summary.finalized


def test_a_full_chunk_is_written_by_size(tmp_path: Path) -> None:
    bag = BagWriter(tmp_path / "bag", flush_period_s=60.0, chunk_size=4096, compression="none")
    bag.add_topic("/img", topics.IR_IMAGE.type, topics.IR_IMAGE.qos)
    frame = sample_cdr(topics.IR_IMAGE.type, 0)
    for k in range(3):
        bag.write("/img", frame, k)
    assert bag.pending_messages == 0 and bag.file_size > 3 * len(frame) // 2
    assert bag.close().message_count == 3


def test_unclosed_writer_leaves_a_file_every_reader_reads(tmp_path: Path) -> None:
    bag = BagWriter(tmp_path / "bag", flush_period_s=1.0)
    for name, topic in contract_names().items():
        bag.add_topic(name, topic.type, topic.qos)
    for step in range(20):
        name, topic = list(contract_names().items())[step % len(topics.TOPICS)]
        bag.write(name, sample_cdr(topic.type, step), T0_NS + step)
        if step == 11:
            bag.flush()
    # never closed: 12 messages are in complete chunks, 8 only in memory
    with AnyReader([bag.path]) as reader:
        assert sum(1 for _ in reader.messages()) == 12
    with open(bag.path, "rb") as handle:
        assert len(list(make_reader(handle).iter_messages())) == 12
    with BagReader(bag.directory) as reader:
        assert reader.summary.message_count == 12 and not reader.summary.finalized
        assert not reader.summary.truncated and not reader.summary.has_metadata_yaml
        assert any("not finalized" in note for note in reader.summary.notes)
        assert len(list(reader.messages())) == 12
    bag.close()
    assert read_summary(bag.directory).message_count == 20


def test_a_cut_off_file_is_read_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    bag = BagWriter(tmp_path / "bag", flush_period_s=1.0)
    bag.add_topic("/press/events", topics.PRESS_EVENTS.type, topics.PRESS_EVENTS.qos)
    chunk_ends = []
    for chunk in range(3):
        for k in range(5):
            bag.write("/press/events", sample_cdr(topics.PRESS_EVENTS.type, 5 * chunk + k),
                      T0_NS + 5 * chunk + k)
        bag.flush()
        chunk_ends.append(bag.file_size)
    bag.close()
    whole = bag.path.read_bytes()
    third = chunk_ends[1]  # the third chunk record starts here, its message index follows it
    assert whole[third] == 0x06
    third_end = third + 9 + struct.unpack("<Q", whole[third + 1:third + 9])[0]
    cuts = [*range(third + 1, chunk_ends[2], 7), third_end, chunk_ends[2]]  # and at boundaries
    for cut in cuts:
        damaged = tmp_path / f"cut_{cut}.mcap"
        damaged.write_bytes(whole[:cut])
        with BagReader(damaged) as reader:
            assert reader.summary.truncated and not reader.summary.finalized
            assert any("cut off" in note for note in reader.summary.notes)
            complete = 15 if cut >= third_end else 10  # cut in the chunk, or in its index
            assert [m.log_time_ns - T0_NS for m in reader.messages()] == list(range(complete))


def test_lz4_and_uncompressed_bags_round_trip(tmp_path: Path) -> None:
    for compression in ("lz4", "none"):
        written = write_sample_bag(tmp_path / compression, compression)
        with AnyReader([tmp_path / compression]) as reader:
            got: dict[str, list[bytes]] = {}
            for connection, _, raw in reader.messages():
                got.setdefault(connection.topic, []).append(raw)
        assert got == written
        assert read_summary(tmp_path / compression).chunk_compression == (
            "lz4" if compression == "lz4" else "none")


def test_messages_come_in_log_time_order_across_chunks(tmp_path: Path) -> None:
    bag = BagWriter(tmp_path / "bag")
    bag.add_topic("/a", topics.PRESS_EVENTS.type, topics.PRESS_EVENTS.qos)
    bag.add_topic("/b", topics.PRESS_EVENTS.type, topics.PRESS_EVENTS.qos)
    data = sample_cdr(topics.PRESS_EVENTS.type, 0)
    for t in (10, 30, 50):
        bag.write("/a", data, t)
    bag.flush()
    for t in (20, 40, 60):  # a second chunk overlapping the first in time
        bag.write("/b", data, t)
    bag.close()
    with BagReader(bag.directory) as reader:
        assert [(m.topic, m.log_time_ns) for m in reader.messages()] == [
            ("/a", 10), ("/b", 20), ("/a", 30), ("/b", 40), ("/a", 50), ("/b", 60)]
        assert [m.log_time_ns for m in reader.messages(["/b"])] == [20, 40, 60]


def test_writer_refuses_misuse(tmp_path: Path) -> None:
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(BagError, match="not an empty directory"):
        BagWriter(tmp_path / "full")
    with pytest.raises(ValueError, match="compression"):
        BagWriter(tmp_path / "c", compression="gzip")
    bag = BagWriter(tmp_path / "bag")
    with pytest.raises(BagError, match="add_topic first"):
        bag.write("/nope", b"\0\1\0\0", 1)
    bag.add_topic("/a", topics.PRESS_EVENTS.type, topics.PRESS_EVENTS.qos)
    with pytest.raises(BagError, match="already recorded as"):
        bag.add_topic("/a", topics.FIELDS.type, topics.FIELDS.qos)
    bag.close()
    with pytest.raises(BagError, match="closed"):
        bag.write("/a", b"\0\1\0\0", 1)


def test_bad_bag_paths_give_one_clear_error(tmp_path: Path,
                                            sample_bag: tuple[Path, dict]) -> None:
    with pytest.raises(BagError, match="no such bag"):
        BagReader(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="not a bag directory"):
        BagReader(tmp_path / "empty")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(BagError, match="bad magic"):
        BagReader(tmp_path / "junk.mcap")
    copy = tmp_path / "copy"
    shutil.copytree(sample_bag[0], copy)
    next(copy.glob("*.mcap")).unlink()
    with pytest.raises(BagError, match="missing"):
        BagReader(copy)
    (copy / "metadata.yaml").write_text("just: [text")
    with pytest.raises(BagError, match="not a rosbag2 metadata file"):
        BagReader(copy)


def test_a_damaged_summary_falls_back_to_scanning(tmp_path: Path) -> None:
    written = write_sample_bag(tmp_path / "bag")
    data = bytearray(next((tmp_path / "bag").glob("*.mcap")).read_bytes())
    summary_start = struct.unpack("<Q", data[-37 + 9:-37 + 17])[0]
    data[summary_start:summary_start + 16] = b"\xff" * 16
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(data)
    with BagReader(damaged) as reader:
        assert not reader.summary.finalized and not reader.summary.truncated
        assert any("unreadable summary" in problem for problem in reader.summary.problems)
        assert reader.summary.message_count == sum(len(v) for v in written.values())
        got: dict[str, list[bytes]] = {}
        for message in reader.messages():
            got.setdefault(message.topic, []).append(message.data)
    assert got == written
