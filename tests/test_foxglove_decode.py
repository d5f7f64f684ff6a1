"""A fresh bag of the node graph opens in Foxglove: every message of every topic decodes with
Foxglove's own TypeScript stack (@mcap/core + @mcap/support, @foxglove/rosmsg,
@foxglove/rosmsg2-serialization; tests/foxglove/decode.mjs), with mcap-ros2-support (Foxglove's
Python decoder) and with rosbags, and the three agree field by field.

The Node packages are installed by scripts/setup.sh (`npm ci` in tests/foxglove/, pinned by its
package-lock.json); without node or them the Foxglove part is skipped with the reason.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import subprocess
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from deepforge_ros.graph import topics
from deepforge_ros.io.bag import BagReader, BagWriter
from tests.test_graph_integration import run_graph

FOXGLOVE_DIR = Path(__file__).resolve().parent / "foxglove"
DECODER = FOXGLOVE_DIR / "decode.mjs"
MAX_LISTED = 64  # as decode.mjs: longer numeric arrays are compared by a hash of their values
CANONICAL_NAN = np.array([np.nan]).view(np.uint64)[0]
MAX_SAFE_INTEGER = 2**53 - 1  # JavaScript's Number.MAX_SAFE_INTEGER


def canonical_number(value: float) -> float | str:
    """decode.mjs's canonicalNumber: finite numbers as they are, others as "NaN", "Infinity"."""
    if math.isfinite(value):
        return value
    return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")


def canonical_array(values: Iterable[Any]) -> Any:
    """decode.mjs's canonicalArray: a short list of numbers, or length and sha256 of float64."""
    array = np.asarray(list(values) if not isinstance(values, np.ndarray) else values,
                       dtype=np.float64).ravel()
    if array.size <= MAX_LISTED:
        return [canonical_number(v) for v in array.tolist()]
    bits = array.view(np.uint64).copy()
    bits[np.isnan(array)] = CANONICAL_NAN
    return {"n": int(array.size), "f64_sha256": hashlib.sha256(bits.tobytes()).hexdigest()}


def canonical(value: Any) -> Any:
    """A decoded rosbags / mcap-ros2-support message in decode.mjs's canonical JSON form."""
    if isinstance(value, (bytes, bytearray, np.ndarray)):
        return canonical_array(np.frombuffer(value, np.uint8) if isinstance(
            value, (bytes, bytearray)) else value)
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
                         for v in value):
            return canonical_array(value)
        return [canonical(v) for v in value]
    if isinstance(value, (bool, str)) or value is None:
        return value
    if isinstance(value, int):  # an int64 beyond float64's exact range: decode.mjs's string
        return value if abs(value) <= MAX_SAFE_INTEGER else str(value)
    if isinstance(value, (float, np.number)):
        return canonical_number(float(value))
    if dataclasses.is_dataclass(value):  # rosbags: also its __msgtype__ and the constants
        # (upper case; ROS 2 field names are lower case), which are no part of the CDR
        return {f.name: canonical(getattr(value, f.name)) for f in dataclasses.fields(value)
                if not f.name.startswith("__") and not f.name.isupper()}
    slots = getattr(type(value), "__slots__", None)  # mcap-ros2-support
    if slots is not None:
        return {name: canonical(getattr(value, name)) for name in slots}
    raise TypeError(f"cannot canonicalize {type(value).__name__}")


def as_json(value: Any) -> Any:
    """Through JSON, as decode.mjs's output is: ints and floats compare by value."""
    return json.loads(json.dumps(value))


def decode_with_rosbags(mcap_path: Path) -> dict[str, list[tuple[int, Any]]]:
    store = get_typestore(Stores.EMPTY)
    out: dict[str, list[tuple[int, Any]]] = {}
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for schema in summary.schemas.values():  # the bag's own schema text, nothing else
            store.register(get_types_from_msg(schema.data.decode(), schema.name))
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert schema is not None
            decoded = store.deserialize_cdr(message.data, schema.name)
            out.setdefault(channel.topic, []).append((message.log_time, canonical(decoded)))
    return out


def decode_with_mcap_ros2(mcap_path: Path) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = {}
    with open(mcap_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, canonical(decoded)))
    return out


def decode_with_foxglove(mcap_path: Path) -> dict[str, Any]:
    result = subprocess.run(["node", str(DECODER), str(mcap_path)], capture_output=True,
                            text=True, timeout=300, check=False)
    assert result.returncode == 0, f"Foxglove's decoder failed: {result.stderr.strip()}"
    decoded: dict[str, Any] = json.loads(result.stdout)["topics"]
    return decoded


def foxglove_missing() -> str | None:
    if shutil.which("node") is None:
        return "node is not installed"
    if not (FOXGLOVE_DIR / "node_modules" / "@foxglove" / "rosmsg2-serialization").is_dir():
        return "tests/foxglove/node_modules missing: run `make setup` (npm ci)"
    return None


@pytest.fixture(scope="module")
def fresh_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The .mcap file of one lockstep cycle of the node graph (recorder_node, zstd chunks)."""
    [mcap_path] = run_graph(tmp_path_factory.mktemp("foxglove")).glob("*.mcap")
    return mcap_path


@pytest.fixture(scope="module")
def reference(fresh_bag: Path) -> dict[str, list[tuple[int, Any]]]:
    """rosbags' decoding of the fresh bag, checked to cover the whole graph."""
    decoded = decode_with_rosbags(fresh_bag)
    with BagReader(fresh_bag) as reader:
        counts = {t.name: t.message_count for t in reader.summary.topics}
    assert {name: len(m) for name, m in decoded.items()} == {
        n: c for n, c in counts.items() if c}, "rosbags did not read every message"
    expected = {topics.resolve(t.name, "/press1") for t in topics.TOPICS}
    assert set(decoded) == expected, "a topic of the graph is missing from the bag"
    return decoded


def test_mcap_ros2_support_and_rosbags_agree_field_by_field(
        fresh_bag: Path, reference: dict[str, list[tuple[int, Any]]]) -> None:
    decoded = decode_with_mcap_ros2(fresh_bag)
    assert set(decoded) == set(reference)
    for name, messages in reference.items():
        assert len(decoded[name]) == len(messages), name
        for (t_ref, ref), (t_new, new) in zip(messages, decoded[name], strict=True):
            assert t_ref == t_new and as_json(new) == as_json(ref), f"{name} at {t_ref}"


def test_foxglove_decodes_every_topic_and_agrees_with_rosbags(
        fresh_bag: Path, reference: dict[str, list[tuple[int, Any]]]) -> None:
    if (reason := foxglove_missing()) is not None:
        pytest.skip(reason)
    decoded = decode_with_foxglove(fresh_bag)
    assert set(decoded) == set(reference)
    for name, messages in reference.items():
        got = decoded[name]["messages"]
        assert len(got) == len(messages), name
        for (t_ref, ref), item in zip(messages, got, strict=True):
            assert int(item["log_time_ns"]) == t_ref
            assert item["data"] == as_json(ref), f"{name} at {t_ref}: Foxglove differs"


def test_foxglove_decodes_lz4_chunks(fresh_bag: Path, tmp_path: Path,
                                     reference: dict[str, list[tuple[int, Any]]]) -> None:
    """The recorder's other compression: the same messages rewritten with lz4 chunks by the
    recorder's writer decode the same in Foxglove."""
    if (reason := foxglove_missing()) is not None:
        pytest.skip(reason)
    with BagReader(fresh_bag) as reader, BagWriter(tmp_path / "lz4", compression="lz4") as bag:
        for topic in reader.summary.topics:
            bag.add_topic(topic.name, topic.type, topic.offered_qos_profiles, topic.type_hash)
        for message in reader.messages():
            bag.write(message.topic, message.data, message.log_time_ns,
                      message.publish_time_ns)
    [lz4_path] = (tmp_path / "lz4").glob("*.mcap")
    with open(lz4_path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        assert {c.compression for c in summary.chunk_indexes} == {"lz4"}
    decoded = decode_with_foxglove(lz4_path)
    for name, messages in reference.items():
        assert [m["data"] for m in decoded[name]["messages"]] == [as_json(r) for _, r in
                                                                  messages], name


LAYOUT = Path(__file__).resolve().parents[1] / "deepforge_ros" / "config" / "foxglove_layout.json"
PANEL_TYPES = {"Image", "Plot", "DiagnosticSummary", "DiagnosticStatusPanel"}


def _leaves(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert set(node) >= {"first", "second", "direction"}, node
    assert node["direction"] in ("row", "column")
    return _leaves(node["first"]) + _leaves(node["second"])


def _field_exists(type_name: str, path: list[str]) -> bool:
    from deepforge_ros.io.msg_types import message_class

    fields = message_class(type_name).get_fields_and_field_types()
    return path[0] in fields


def test_the_shipped_layout_shows_recorded_topics_and_fields() -> None:
    """deepforge_ros/config/foxglove_layout.json: a Foxglove layout (configById, layout tree,
    globalVariables, ...) whose panels read topics and fields the press cell records."""
    layout = json.loads(LAYOUT.read_text())
    assert {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"} <= set(
        layout)
    assert sorted(_leaves(layout["layout"])) == sorted(layout["configById"])
    recorded = {topics.resolve(t.name, "/press1"): t.type for t in topics.TOPICS}
    kinds = set()
    for panel_id, config in layout["configById"].items():
        kind = panel_id.split("!")[0]
        kinds.add(kind)
        assert kind in PANEL_TYPES, panel_id
        if kind == "Image":
            topic = config["imageMode"]["imageTopic"]
            assert recorded[topic] == "sensor_msgs/msg/Image"
        elif kind == "Plot":
            for path in config["paths"]:
                topic, _, rest = path["value"].partition(".")
                topic = topic.split("{")[0]  # a filter such as {phase==3}
                assert topic in recorded, path
                assert _field_exists(recorded[topic], rest.split(".")), path
        else:
            assert config["topicToRender"] == topics.DIAGNOSTICS.name
    assert kinds == PANEL_TYPES
    images = {c["imageMode"]["imageTopic"] for i, c in layout["configById"].items()
              if i.startswith("Image")}
    assert images == {"/press1/ir_camera/image", "/press1/deepforge/grain_size_image"}
