"""deepforge_msgs: CDR round trips, agreement with the data contract, and cross-process delivery
on an isolated domain."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from deepforge_msgs.msg import (
    GrainCorrection,
    MicrostructureField,
    PartMeasurement,
    PressEvent,
    SurfaceTemperature,
    WaitTimeCommand,
)
from rclpy.serialization import deserialize_message, serialize_message

from deepforge_ros import layout

ROOT = Path(__file__).resolve().parents[1]


def _field() -> MicrostructureField:
    msg = MicrostructureField()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345_000_000
    msg.header.frame_id = "press1"
    msg.workpiece_id = "press1-000007"
    msg.stroke_index = 2
    msg.source = MicrostructureField.SOURCE_GROUND_TRUTH
    msg.model_id = "fe-plant"
    msg.rows, msg.cols = layout.N_ROWS, layout.N_COLS
    msg.data = np.linspace(-5.0, 1300.0, layout.N_CHANNELS * layout.N_ROWS * layout.N_COLS,
                           dtype=np.float32)
    msg.inference_time_ms = 0.3125  # float32-exact, so == holds after CDR
    return msg


def _event() -> PressEvent:
    msg = PressEvent()
    msg.header.stamp.sec = 40
    msg.workpiece_id = "press1-000007"
    msg.stroke_index = 3
    msg.phase = PressEvent.PHASE_STROKE_END
    msg.upsetting_time_s = 0.1
    msg.height_strain = 0.4
    msg.transport_time_s = 12.5
    msg.wait_time_s = 15.0
    msg.wait_time_is_default = True
    msg.nominal_oven_temperature_c = 1200.0
    msg.detail = "command for stroke 2 rejected: late"
    return msg


def _contour() -> SurfaceTemperature:
    msg = SurfaceTemperature()
    msg.workpiece_id = "press1-000007"
    msg.contour_index = 1
    msg.temperature_c = np.linspace(900.0, 1150.0, SurfaceTemperature.N_POINTS, dtype=np.float32)
    msg.valid = True
    msg.detail = "ok"
    msg.frame_age_s = 0.03125
    return msg


def _command() -> WaitTimeCommand:
    msg = WaitTimeCommand()
    msg.workpiece_id = "press1-000007"
    msg.stroke_index = 1
    msg.wait_time_s = 10.0
    msg.planned_wait_times_s = [10.0, 5.0, 15.0]
    msg.predicted_cost = 0.55
    msg.predicted_violations = 0.0
    msg.predicted_wait_cost = 0.55
    msg.predicted_max_grain_size_um = 31.5
    msg.solve_time_ms = 42.0
    msg.optimizer = "grid"
    msg.model_id = "abc123"
    msg.fallback = False
    msg.detail = "optimal"
    return msg


def _measurement() -> PartMeasurement:
    msg = PartMeasurement()
    msg.header.stamp.sec = 90_000
    msg.header.frame_id = "lab"
    msg.workpiece_id = "press1-000007"
    msg.press_id = "press1"
    msg.method = "ASTM E112 linear intercept"
    msg.measured_at_ns = 1_797_000_000_123_456_789
    msg.rows = [8, 10, 12]
    msg.cols = [0, 5, 3]
    msg.grain_size_um = [31.25, 33.5, 34.0]
    return msg


def _correction() -> GrainCorrection:
    msg = GrainCorrection()
    msg.header.stamp.sec = 90_001
    msg.press_id = "press1"
    msg.bias_um = 1.25
    msg.slope_um = 0.5
    msg.spread_um = 1.6
    msg.risk = 0.1
    msg.margin_um = 3.5
    msg.measurements = 4
    msg.last_workpiece_id = "press1-000007"
    msg.last_residual_um = 2.0
    msg.detail = "press1-000007: measured"
    return msg


@pytest.mark.parametrize("make", [_field, _event, _contour, _command, _measurement,
                                  _correction])
def test_cdr_round_trip(make) -> None:  # type: ignore[no-untyped-def]
    original = make()
    data = serialize_message(original)
    assert isinstance(data, bytes) and len(data) > 4
    decoded = deserialize_message(data, type(original))
    assert decoded == original


def test_messages_agree_with_the_data_contract() -> None:
    assert MicrostructureField.CHANNEL_NAMES.split(",") == list(layout.CHANNELS)
    assert (MicrostructureField.N_ROWS, MicrostructureField.N_COLS) == (layout.N_ROWS,
                                                                          layout.N_COLS)
    assert MicrostructureField.N_CHANNELS == layout.N_CHANNELS
    indices = [MicrostructureField.TEMPERATURE_C, MicrostructureField.UX_MM,
               MicrostructureField.UY_MM, MicrostructureField.EQPLAST,
               MicrostructureField.RECRYSTALLIZED_FRACTION, MicrostructureField.GRAIN_SIZE_UM]
    assert indices == list(range(layout.N_CHANNELS))
    assert SurfaceTemperature.N_POINTS == layout.N_CONTOUR == 32
    assert SurfaceTemperature.N_LATERAL + SurfaceTemperature.N_TOP == layout.N_CONTOUR
    phases = [PressEvent.PHASE_TRANSPORT_START, PressEvent.PHASE_STROKE_START,
              PressEvent.PHASE_STROKE_END, PressEvent.PHASE_WAIT_END, PressEvent.PHASE_QUENCH]
    assert phases == sorted(set(phases))


def test_every_field_is_commented_with_unit_or_meaning() -> None:
    for path in sorted((ROOT / "msg_schemas" / "msg").glob("*.msg")):
        lines = path.read_text().splitlines()
        for number, line in enumerate(lines, start=1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            if line.startswith("string ") and "=" in line:
                # A '#' would become part of a string constant's value: comment the line above.
                assert lines[number - 2].startswith("#"), f"{path.name}:{number} uncommented"
            else:
                assert "#" in line, f"{path.name}:{number} has no comment: {line!r}"


def test_custom_message_crosses_processes_on_isolated_domain() -> None:
    count = 5
    script = str(ROOT / "tests" / "procs" / "pubsub.py")
    sub = subprocess.Popen([sys.executable, script, "sub", str(count)], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    pub = subprocess.Popen([sys.executable, script, "pub", str(count)], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        out, err = sub.communicate(timeout=60)
        pub.wait(timeout=30)
    finally:
        for proc in (sub, pub):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert sub.returncode == 0, err
    assert pub.returncode == 0, pub.stderr.read() if pub.stderr else ""
    received = [json.loads(line) for line in out.splitlines()]
    assert [r["workpiece_id"] for r in received] == [f"wp-{i:03d}" for i in range(count)]
    for index, record in enumerate(received):
        assert record["sec"] == 100 + index
        assert len(record["data"]) == layout.N_CHANNELS * layout.N_ROWS * layout.N_COLS
        assert all(math.isclose(v, index + 0.25 * k, rel_tol=1e-6)
                   for k, v in enumerate(record["data"]))


def test_fields_carry_the_soft_sensor_uncertainty_through_cdr() -> None:
    """Bounds, the newest contour check and the alarm survive encode, CDR and decode; fields
    without uncertainty (the plant's truth, a model without heads) decode as None."""
    from deepforge_ros.graph.data import Fields, Source, Uncertainty
    from deepforge_ros.graph.decode import fields_from_msg
    from deepforge_ros.nodes.convert import fields_to_msg

    rng = np.random.default_rng(3)
    half = rng.uniform(0.0, 5.0, layout.STATE_SHAPE).astype(np.float32)
    state = rng.uniform(0.0, 50.0, layout.STATE_SHAPE).astype(np.float32)
    u = Uncertainty(0.9, half, 47.5, 1.25, 2.0, True)
    for fields in (Fields(5, "press1-000001", 2, Source.SOFT_SENSOR, "m", state, 0.5, u),
                   Fields(5, "press1-000001", 2, Source.GROUND_TRUTH, "fe-plant", state)):
        raw = serialize_message(fields_to_msg(fields))
        back = fields_from_msg(deserialize_message(raw, MicrostructureField))
        np.testing.assert_array_equal(back.data, fields.data)
        if fields.uncertainty is None:
            assert back.uncertainty is None
            continue
        assert back.uncertainty is not None
        np.testing.assert_array_equal(back.uncertainty.half_width, half)
        assert (back.uncertainty.coverage, back.uncertainty.grain_a_upper_um,
                back.uncertainty.consistency, back.uncertainty.consistency_threshold,
                back.uncertainty.mismatch_alarm) == pytest.approx((0.9, 47.5, 1.25, 2.0, True))
    bad = fields_to_msg(Fields(5, "p", 1, Source.SOFT_SENSOR, "m", state, 0.5, u))
    bad.half_width = half.ravel()[:10]
    with pytest.raises(ValueError, match="half_width has 10 values"):
        fields_from_msg(bad)
