"""Recorded or received ROS messages -> the plain data of ``deepforge_ros.graph.data``.

ROS-free: the decoders read message fields by name, so they take the classes rclpy
deserializes to, the objects decoded by a bag's recorded definitions
(``deepforge_ros.io.bag.MessageDecoder``) and any object with the same attributes.
``deepforge_ros.nodes.convert`` re-exports them next to the encoders (which need the
generated message classes).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from deepforge_ros import layout
from deepforge_ros.control.correction import Measurement, MeasurementError
from deepforge_ros.graph.data import (
    Command,
    Contour,
    CorrectionStatus,
    Event,
    Fields,
    Phase,
    Source,
    Uncertainty,
)

NS = 1_000_000_000


def stamp_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` as integer nanoseconds."""
    return int(stamp.sec) * NS + int(stamp.nanosec)


def event_from_msg(msg: Any) -> Event:
    """Decode a ``PressEvent`` message.

    Raises:
        ValueError: an unknown phase.
    """
    try:
        phase = Phase(int(msg.phase))
    except ValueError as error:
        raise ValueError(f"unknown press event phase {msg.phase}") from error
    return Event(stamp_ns(msg.header.stamp), msg.workpiece_id, int(msg.stroke_index), phase,
                 float(msg.upsetting_time_s), float(msg.height_strain),
                 float(msg.transport_time_s), float(msg.wait_time_s),
                 bool(msg.wait_time_is_default), float(msg.nominal_oven_temperature_c),
                 msg.detail)


def contour_from_msg(msg: Any) -> Contour:
    """Decode a ``SurfaceTemperature`` message; one without 32 values counts as invalid."""
    values = np.asarray(msg.temperature_c, dtype=np.float32)
    return Contour(stamp_ns(msg.header.stamp), msg.workpiece_id, int(msg.contour_index), values,
                   bool(msg.valid) and values.shape == (layout.N_CONTOUR,), msg.detail,
                   float(msg.frame_age_s))


def fields_from_msg(msg: Any) -> Fields:
    """Decode a ``MicrostructureField`` message into the (6, 21, 11) state.

    Raises:
        ValueError: a grid or a value count other than the layout's.
    """
    data = np.asarray(msg.data, dtype=np.float32)
    if (msg.rows, msg.cols) != (layout.N_ROWS, layout.N_COLS) or data.size != np.prod(
            layout.STATE_SHAPE):
        raise ValueError(f"fields of {msg.rows} x {msg.cols} with {data.size} values, expected "
                         f"{layout.STATE_SHAPE}")
    return Fields(stamp_ns(msg.header.stamp), msg.workpiece_id, int(msg.stroke_index),
                  Source(int(msg.source)), msg.model_id, data.reshape(layout.STATE_SHAPE),
                  float(msg.inference_time_ms), uncertainty_from_msg(msg))


def uncertainty_from_msg(msg: Any) -> Uncertainty | None:
    """The uncertainty a ``MicrostructureField`` carries; None without (or recorded before).

    Raises:
        ValueError: half widths of another size than the data.
    """
    coverage = float(getattr(msg, "coverage", 0.0))
    if coverage <= 0.0:
        return None
    half = np.asarray(msg.half_width, dtype=np.float32)
    if half.size != np.prod(layout.STATE_SHAPE):
        raise ValueError(f"half_width has {half.size} values, expected the data's "
                         f"{int(np.prod(layout.STATE_SHAPE))}")
    return Uncertainty(coverage, half.reshape(layout.STATE_SHAPE),
                       float(msg.grain_size_a_upper_um), float(msg.contour_consistency),
                       float(msg.consistency_threshold), bool(msg.mismatch_alarm))


def command_from_msg(msg: Any) -> Command:
    """Decode a ``WaitTimeCommand`` message, its signature included.

    Commands recorded before commands were signed have no key id, sequence or signature: they
    decode as unsigned.
    """
    return Command(stamp_ns(msg.header.stamp), msg.workpiece_id, int(msg.stroke_index),
                   float(msg.wait_time_s), tuple(float(w) for w in msg.planned_wait_times_s),
                   float(msg.predicted_cost), float(msg.predicted_violations),
                   float(msg.predicted_wait_cost), float(msg.predicted_max_grain_size_um),
                   float(msg.solve_time_ms), msg.optimizer, msg.model_id, bool(msg.fallback),
                   msg.detail, key_id=getattr(msg, "key_id", ""),
                   sequence=int(getattr(msg, "sequence", 0)),
                   signature=bytes(getattr(msg, "signature", b"")))


def measurement_from_msg(msg: Any) -> Measurement:
    """Decode a ``PartMeasurement`` message into a checked ``Measurement``.

    Raises:
        MeasurementError: (a ``ValueError``) with a one-line reason: positions and grain sizes
            of different lengths, a node outside the grid, a grain size that is not one
            (NaN, outside 1-1000 um), a node measured twice, ...
    """
    try:
        rows = tuple(int(r) for r in msg.rows)
        cols = tuple(int(c) for c in msg.cols)
        values = tuple(float(v) for v in msg.grain_size_um)
        # key_id and signature: absent in bags recorded before measurements were signed.
        measurement = Measurement(str(msg.workpiece_id), rows, cols, values, str(msg.method),
                                  int(msg.measured_at_ns), str(msg.press_id),
                                  str(getattr(msg, "key_id", "")),
                                  bytes(getattr(msg, "signature", b"")))
    except (AttributeError, TypeError, ValueError) as error:
        raise MeasurementError(f"malformed part measurement: {error}") from None
    return measurement.validated()


def correction_from_msg(msg: Any) -> CorrectionStatus:
    """Decode a ``GrainCorrection`` message."""
    return CorrectionStatus(stamp_ns(msg.header.stamp), msg.press_id, float(msg.bias_um),
                            float(msg.slope_um), float(msg.spread_um), float(msg.risk),
                            float(msg.margin_um),
                            int(msg.measurements), msg.last_workpiece_id,
                            float(msg.last_residual_um), msg.detail)


__all__ = ["NS", "command_from_msg", "contour_from_msg", "correction_from_msg",
           "event_from_msg", "fields_from_msg", "measurement_from_msg", "stamp_ns"]
