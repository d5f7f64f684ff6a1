"""ROS messages <-> the plain data of ``deepforge_ros.graph.data`` (one place for the mapping)."""

from __future__ import annotations

import array
from typing import Any

import numpy as np
import numpy.typing as npt
from builtin_interfaces.msg import Time
from deepforge_msgs.msg import (
    GrainCorrection,
    MicrostructureField,
    PartMeasurement,
    PressEvent,
    SurfaceTemperature,
    WaitTimeCommand,
)
from sensor_msgs.msg import Image

from deepforge_ros import layout
from deepforge_ros.control.correction import Measurement
from deepforge_ros.graph.data import (
    DETAIL_MAX_CHARS,
    Command,
    Contour,
    CorrectionStatus,
    Event,
    Fields,
)
from deepforge_ros.graph.decode import (  # noqa: F401  (re-exported: one place for the mapping)
    NS,
    command_from_msg,
    contour_from_msg,
    correction_from_msg,
    event_from_msg,
    fields_from_msg,
    measurement_from_msg,
    stamp_ns,
)
from deepforge_ros.ir.image import encode_raw_counts


def to_stamp(ns: int) -> Time:
    """A ``builtin_interfaces/Time`` from nanoseconds."""
    return Time(sec=int(ns // NS), nanosec=int(ns % NS))


def _f32(values: npt.ArrayLike) -> array.array[float]:
    # array.array fills a float32[] field ~100x faster than a numpy array (measured)
    return array.array("f", np.asarray(values, dtype=np.float32).ravel().tobytes())


def event_to_msg(event: Event, frame_id: str = "press") -> PressEvent:
    """Encode a press event as a ``PressEvent`` message."""
    msg = PressEvent()
    msg.header.stamp = to_stamp(event.stamp_ns)
    msg.header.frame_id = frame_id
    msg.workpiece_id = event.workpiece_id
    msg.stroke_index = event.stroke_index
    msg.phase = int(event.phase)
    msg.upsetting_time_s = event.upsetting_time_s
    msg.height_strain = event.height_strain
    msg.transport_time_s = event.transport_time_s
    msg.wait_time_s = event.wait_time_s
    msg.wait_time_is_default = event.wait_time_is_default
    msg.nominal_oven_temperature_c = event.nominal_oven_temperature_c
    msg.detail = event.detail
    return msg


def contour_to_msg(contour: Contour, frame_id: str = "ir_camera") -> SurfaceTemperature:
    """Encode a contour as a ``SurfaceTemperature`` message (detail cut to 500 characters)."""
    msg = SurfaceTemperature()
    msg.header.stamp = to_stamp(contour.stamp_ns)
    msg.header.frame_id = frame_id
    msg.workpiece_id = contour.workpiece_id
    msg.contour_index = contour.contour_index
    msg.temperature_c = _f32(contour.temperature_c)
    msg.valid = contour.valid
    msg.detail = contour.detail[:500]
    msg.frame_age_s = float(contour.frame_age_s)
    return msg


def fields_to_msg(fields: Fields, frame_id: str = "workpiece") -> MicrostructureField:
    """Encode the six fields as a ``MicrostructureField`` message (float32, 21 x 11 grid)."""
    msg = MicrostructureField()
    msg.header.stamp = to_stamp(fields.stamp_ns)
    msg.header.frame_id = frame_id
    msg.workpiece_id = fields.workpiece_id
    msg.stroke_index = fields.stroke_index
    msg.source = int(fields.source)
    msg.model_id = fields.model_id
    msg.rows, msg.cols = layout.N_ROWS, layout.N_COLS
    msg.data = _f32(fields.data)
    msg.inference_time_ms = float(fields.inference_time_ms)
    u = fields.uncertainty
    msg.coverage = 0.0 if u is None else float(u.coverage)
    msg.half_width = _f32(u.half_width) if u is not None else _f32(np.zeros(0))
    nan = float("nan")
    msg.grain_size_a_upper_um = nan if u is None else float(u.grain_a_upper_um)
    msg.contour_consistency = nan if u is None else float(u.consistency)
    msg.consistency_threshold = nan if u is None else float(u.consistency_threshold)
    msg.mismatch_alarm = False if u is None else bool(u.mismatch_alarm)
    return msg


def command_to_msg(command: Command, frame_id: str = "press") -> WaitTimeCommand:
    """Encode a wait-time command as a ``WaitTimeCommand`` message, its signature included."""
    msg = WaitTimeCommand()
    msg.header.stamp = to_stamp(command.stamp_ns)
    msg.header.frame_id = frame_id
    msg.workpiece_id = command.workpiece_id
    msg.stroke_index = command.stroke_index
    msg.wait_time_s = command.wait_time_s
    msg.planned_wait_times_s = array.array("d", command.planned_wait_times_s)
    msg.predicted_cost = command.predicted_cost
    msg.predicted_violations = command.predicted_violations
    msg.predicted_wait_cost = command.predicted_wait_cost
    msg.predicted_max_grain_size_um = command.predicted_max_grain_size_um
    msg.solve_time_ms = command.solve_time_ms
    msg.optimizer = command.optimizer
    msg.model_id = command.model_id
    msg.fallback = command.fallback
    msg.detail = command.detail[:DETAIL_MAX_CHARS]
    msg.key_id = command.key_id
    msg.sequence = command.sequence
    msg.signature = command.signature
    return msg


def measurement_to_msg(measurement: Measurement, stamp: int = 0,
                       frame_id: str = "lab") -> PartMeasurement:
    """Encode a part measurement as a ``PartMeasurement`` message, checked first.

    Raises:
        MeasurementError: (a ``ValueError``) the measurement is invalid, with the reason.
    """
    m = measurement.validated()
    msg = PartMeasurement()
    msg.header.stamp = to_stamp(stamp)
    msg.header.frame_id = frame_id
    msg.workpiece_id = m.workpiece_id
    msg.press_id = m.press_id
    msg.method = m.method
    msg.measured_at_ns = int(m.measured_at_ns)
    msg.rows = array.array("B", m.rows)
    msg.cols = array.array("B", m.cols)
    msg.grain_size_um = array.array("d", m.grain_size_um)
    msg.key_id = m.key_id
    msg.signature = m.signature
    return msg


def correction_to_msg(status: CorrectionStatus, frame_id: str = "press") -> GrainCorrection:
    """Encode the controller's correction as a ``GrainCorrection`` message."""
    msg = GrainCorrection()
    msg.header.stamp = to_stamp(status.stamp_ns)
    msg.header.frame_id = frame_id
    msg.press_id = status.press_id
    msg.bias_um = float(status.bias_um)
    msg.slope_um = float(status.slope_um)
    msg.spread_um = float(status.spread_um)
    msg.risk = float(status.risk)
    msg.margin_um = float(status.margin_um)
    msg.measurements = int(status.measurements)
    msg.last_workpiece_id = status.last_workpiece_id
    msg.last_residual_um = float(status.last_residual_um)
    msg.detail = status.detail[:DETAIL_MAX_CHARS]
    return msg


def temperature_image(temperature_c: npt.NDArray[np.floating], stamp: int, encoding: str,
                      raw_scale: float, raw_offset: float,
                      frame_id: str = "ir_camera") -> Image:
    """A camera frame as ``sensor_msgs/Image``: 32FC1 in C, or 16UC1 / mono16 raw counts."""
    msg = Image()
    msg.header.stamp = to_stamp(stamp)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(temperature_c.shape[0]), int(temperature_c.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    if encoding == "32FC1":
        payload = np.ascontiguousarray(temperature_c, dtype="<f4")
    else:
        payload = encode_raw_counts(temperature_c, raw_scale, raw_offset).astype("<u2")
    msg.step = msg.width * payload.itemsize
    msg.data = payload.tobytes()
    return msg


def rgb_image(rgb: npt.NDArray[np.uint8], stamp: int, frame_id: str = "workpiece") -> Image:
    """An ``rgb8`` ``sensor_msgs/Image`` of an (H, W, 3) array, stamped ``stamp`` (ns)."""
    msg = Image()
    msg.header.stamp = to_stamp(stamp)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(rgb.shape[0]), int(rgb.shape[1])
    msg.encoding = "rgb8"
    msg.is_bigendian = 0
    msg.step = msg.width * 3
    msg.data = np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()
    return msg


def image_fields(msg: Image) -> dict[str, Any]:
    """The fields of an ``Image`` message that a decoder needs, as plain values."""
    return {"encoding": msg.encoding, "height": int(msg.height), "width": int(msg.width),
            "step": int(msg.step), "is_bigendian": bool(msg.is_bigendian), "data": msg.data}
