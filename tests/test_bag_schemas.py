"""The rosbag2 `ros2msg` schema text of every recorded type: complete, and parsed by rosbags, an
independent implementation, into decoders that read rclpy's CDR bytes correctly."""

from __future__ import annotations

import numpy as np
import pytest
from deepforge_msgs.msg import MicrostructureField, WaitTimeCommand
from rclpy.serialization import serialize_message
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from deepforge_ros.io.msgdefs import (
    DELIMITER,
    field_types,
    full_definition,
    normalize_type_name,
)
from deepforge_ros.io.recorded_types import RECORDED_TYPES


@pytest.mark.parametrize("type_name", RECORDED_TYPES)
def test_full_definition_is_complete_and_parses(type_name: str) -> None:
    text = full_definition(type_name)
    blocks = text.split(DELIMITER + "\n")
    headers = [b.splitlines()[0].removeprefix("MSG: ") for b in blocks[1:]]
    assert all(b.splitlines()[0].startswith("MSG: ") for b in blocks[1:])
    # rosbag2's spelling, the one a field uses (pkg/Type): what Foxglove's rosmsg looks up.
    assert all(h.count("/") == 1 for h in headers), headers
    names = [type_name] + [normalize_type_name(h) for h in headers]
    assert len(names) == len(set(names)), "a dependency is listed twice"
    # Closed under dependencies: every field type of every block is itself in the text.
    for name, block in zip(names, [blocks[0]] + ["\n".join(b.splitlines()[1:])
                                                  for b in blocks[1:]], strict=True):
        for dep in field_types(block, name.split("/")[0]):
            assert dep in names, f"{name} needs {dep}, missing from the schema"
    types = get_types_from_msg(text, type_name)
    assert type_name in types
    assert set(types) == set(names)


def test_header_dependency_chain() -> None:
    text = full_definition("deepforge_msgs/msg/PressEvent")
    assert "\nMSG: std_msgs/Header\n" in text
    assert "\nMSG: builtin_interfaces/Time\n" in text
    assert "/msg/" not in text
    assert text.startswith("# An event of the press cell")


def test_rosbags_decodes_rclpy_cdr_with_schema_from_text() -> None:
    store = get_typestore(Stores.EMPTY)
    for name in ("deepforge_msgs/msg/MicrostructureField", "deepforge_msgs/msg/WaitTimeCommand"):
        store.register(get_types_from_msg(full_definition(name), name))

    field = MicrostructureField(workpiece_id="wp-1", stroke_index=3, rows=21, cols=11,
                                model_id="m", source=MicrostructureField.SOURCE_SOFT_SENSOR)
    field.data = np.arange(1386, dtype=np.float32) * 0.5
    decoded = store.deserialize_cdr(serialize_message(field),
                                    "deepforge_msgs/msg/MicrostructureField")
    assert decoded.workpiece_id == "wp-1" and decoded.stroke_index == 3
    np.testing.assert_array_equal(decoded.data, field.data)

    cmd = WaitTimeCommand(workpiece_id="wp-1", stroke_index=2, wait_time_s=15.0,
                          planned_wait_times_s=[15.0, 20.0], optimizer="grid", fallback=True)
    decoded = store.deserialize_cdr(serialize_message(cmd), "deepforge_msgs/msg/WaitTimeCommand")
    assert decoded.wait_time_s == 15.0 and decoded.fallback
    np.testing.assert_array_equal(decoded.planned_wait_times_s, [15.0, 20.0])


def test_rosbags_decodes_the_measurement_and_correction_types() -> None:
    from deepforge_msgs.msg import GrainCorrection, PartMeasurement

    store = get_typestore(Stores.EMPTY)
    for name in ("deepforge_msgs/msg/PartMeasurement", "deepforge_msgs/msg/GrainCorrection"):
        store.register(get_types_from_msg(full_definition(name), name))
    measurement = PartMeasurement(workpiece_id="wp-1", press_id="press1", method="ASTM E112",
                                  measured_at_ns=-1 + 2**62, rows=[8, 20], cols=[0, 10],
                                  grain_size_um=[31.5, 33.25])
    decoded = store.deserialize_cdr(serialize_message(measurement),
                                    "deepforge_msgs/msg/PartMeasurement")
    assert (decoded.workpiece_id, decoded.press_id, decoded.method) == ("wp-1", "press1",
                                                                        "ASTM E112")
    assert decoded.measured_at_ns == 2**62 - 1
    np.testing.assert_array_equal(decoded.rows, [8, 20])
    np.testing.assert_array_equal(decoded.cols, [0, 10])
    np.testing.assert_array_equal(decoded.grain_size_um, [31.5, 33.25])
    correction = GrainCorrection(press_id="press1", bias_um=1.25, slope_um=-0.5, spread_um=1.5,
                                 risk=0.05, margin_um=4.0, measurements=7,
                                 last_workpiece_id="wp-1", last_residual_um=2.5, detail="ok")
    decoded = store.deserialize_cdr(serialize_message(correction),
                                    "deepforge_msgs/msg/GrainCorrection")
    assert (decoded.bias_um, decoded.slope_um, decoded.spread_um, decoded.risk,
            decoded.margin_um, decoded.measurements, decoded.last_workpiece_id,
            decoded.last_residual_um) == (1.25, -0.5, 1.5, 0.05, 4.0, 7, "wp-1", 2.5)


def test_unknown_type_fails_with_the_path_it_looked_for() -> None:
    from deepforge_ros.io.msgdefs import MessageDefinitionError

    with pytest.raises(MessageDefinitionError, match=r"share/deepforge_msgs/msg/Nope\.msg"):
        full_definition("deepforge_msgs/msg/Nope")
