"""Plain-data mirrors of the graph's messages, so the per-node logic runs without rclpy.

The logic runs so in the nodes, in replay --rerun and in tests. ``deepforge_ros.nodes.convert``
maps them to and from the ROS messages; the field names are the messages' field names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout

FloatArray = npt.NDArray[np.float32]


class Phase(IntEnum):
    """``deepforge_msgs/PressEvent`` phases (a test checks them against the message)."""

    TRANSPORT_START = 0
    STROKE_START = 1
    STROKE_END = 2
    WAIT_END = 3
    QUENCH = 4
    CYCLE_ABORTED = 5


class Source(IntEnum):
    """``deepforge_msgs/MicrostructureField`` sources."""

    SOFT_SENSOR = 0
    GROUND_TRUTH = 1


GROUND_TRUTH_MODEL_ID = "fe-plant"
DETAIL_MAX_CHARS = 500  # a command's ``detail`` as the message carries it (and is signed)


@dataclass(frozen=True)
class Event:
    """A press event (``PressEvent``); ``stamp_ns`` is the header stamp."""

    stamp_ns: int
    workpiece_id: str
    stroke_index: int
    phase: Phase
    upsetting_time_s: float = 0.0
    height_strain: float = 0.0
    transport_time_s: float = 0.0
    wait_time_s: float = 0.0
    wait_time_is_default: bool = False
    nominal_oven_temperature_c: float = 0.0
    detail: str = ""

    @property
    def key(self) -> tuple[str, int, int]:
        """(workpiece id, stroke, phase): what a redelivered duplicate has in common with it."""
        return (self.workpiece_id, self.stroke_index, int(self.phase))


@dataclass(frozen=True)
class Frame:
    """A decoded IR frame: temperatures in C, (rows, cols) float32."""

    stamp_ns: int
    temperature_c: FloatArray


@dataclass(frozen=True)
class Contour:
    """An extracted surface contour s_k (``SurfaceTemperature``)."""

    stamp_ns: int
    workpiece_id: str
    contour_index: int
    temperature_c: FloatArray  # (32,), zeros when not valid
    valid: bool
    detail: str = ""
    frame_age_s: float = 0.0


@dataclass(frozen=True)
class Fields:
    """Six fields y_k (``MicrostructureField``)."""

    stamp_ns: int
    workpiece_id: str
    stroke_index: int
    source: Source
    model_id: str
    data: FloatArray  # (6, 21, 11) in layout.CHANNELS order
    inference_time_ms: float = 0.0
    uncertainty: Uncertainty | None = None  # a soft sensor with uncertainty heads only

    def __post_init__(self) -> None:
        if self.data.shape != layout.STATE_SHAPE:
            raise ValueError(f"fields must be {layout.STATE_SHAPE}, got {self.data.shape}")
        if self.uncertainty is not None and self.uncertainty.half_width.shape != self.data.shape:
            raise ValueError(f"half widths must be {layout.STATE_SHAPE}, got "
                             f"{self.uncertainty.half_width.shape}")


@dataclass(frozen=True)
class Uncertainty:
    """What the soft sensor knows about its own error, with one estimate y_k.

    Attributes:
        coverage: the probability the bounds hold with (on presses like the calibration ones).
        half_width: (6, 21, 11) data +- half_width covers each node's true value.
        grain_a_upper_um: upper bound of the largest grain size in field A (all nodes at once).
        consistency: the mismatch statistic of the newest checked contour (s_(k-1)) against
            the sensor's own prediction of it; NaN when none was checked yet.
        consistency_threshold: the alarm threshold of that check (NaN: none).
        mismatch_alarm: a check of this part so far was above its threshold: the press does
            not behave as the presses the sensor was trained on.
    """

    coverage: float
    half_width: FloatArray
    grain_a_upper_um: float
    consistency: float = float("nan")
    consistency_threshold: float = float("nan")
    mismatch_alarm: bool = False


@dataclass(frozen=True)
class Command:
    """A wait-time command for wait k (``WaitTimeCommand``)."""

    stamp_ns: int
    workpiece_id: str
    stroke_index: int
    wait_time_s: float
    planned_wait_times_s: tuple[float, ...] = ()
    predicted_cost: float = float("nan")
    predicted_violations: float = float("nan")
    predicted_wait_cost: float = float("nan")
    predicted_max_grain_size_um: float = float("nan")
    solve_time_ms: float = 0.0
    optimizer: str = ""
    model_id: str = ""
    fallback: bool = False
    detail: str = ""
    extra: dict[str, float] = field(default_factory=dict, compare=False)
    # Authentication (deepforge_ros.graph.auth): the signing key's id, its sequence number and
    # the Ed25519 signature over the fields above; empty = unsigned.
    key_id: str = ""
    sequence: int = 0
    signature: bytes = b""


@dataclass(frozen=True)
class CorrectionStatus:
    """The controller's run-to-run correction of a press, as published (``GrainCorrection``).

    Attributes:
        stamp_ns: the controller's clock when the correction changed.
        press_id: the press it belongs to.
        bias_um: the learned bias (measured - predicted largest grain size in field A) of a
            part with the reference last wait wt_3 (``control.correction.W_REF_S``).
        slope_um: how the bias changes per ``control.correction.W_SCALE_S`` more last wait.
        spread_um: the predictive spread of the next part's residual (at the reference wait).
        risk: the controller's risk of a part above the limit; 0 = the spec's fixed margin.
        margin_um: the margin below the limit the controller plans with at that risk (at the
            reference wait).
        measurements: measured parts behind it.
        last_workpiece_id: the part of the latest applied measurement ("" = none).
        last_residual_um: its residual (NaN = none).
        detail: one line: what changed, the state file, any problem saving it.
    """

    stamp_ns: int
    press_id: str
    bias_um: float
    slope_um: float
    spread_um: float
    risk: float
    margin_um: float
    measurements: int
    last_workpiece_id: str = ""
    last_residual_um: float = float("nan")
    detail: str = ""
