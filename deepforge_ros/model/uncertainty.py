"""Calibrated bounds and the contour mismatch statistic of the soft sensor (numpy only).

The network's scale head gives a Laplace scale b per output (``network``). Split-conformal
calibration on held-out cycles turns the scales into bounds with a stated coverage, whatever
the scales' own calibration:

- per channel, the score |y - mu| / b pooled over the nodes: ``mu +- q b`` covers a node's
  value with probability >= the level (marginal);
- for field A, the one-sided score of its largest grain size, (max_A d - max_A mu) / b*, b* the
  scale at the node of the largest prediction: ``max_A mu + q b*`` bounds the largest true
  grain size in field A with probability >= the level, so every node of A is below it with
  that probability (what the spec is judged on);
- the contour consistency statistic T = mean over the 32 points of |measured - predicted| / b
  of the next contour s_k, per k: a threshold at its (1 - false-alarm rate) quantile flags a
  press that does not behave as the presses the sensor was trained on.

Every quantile is calibrated per stroke k (y1, y2, y3), on one score per held-out cycle, so
the guarantee is exact for each k on its own (the spec is judged on y3): the ceil((n + 1)
level)-th smallest of the n cycles' scores. Coverage holds for cycles exchangeable with the
calibration cycles (presses inside the training ranges), not beyond them: the model card reports
it on presses outside. The per-channel bounds pool the 231 nodes of a cycle, so they hold on
average over the nodes, not for each node. With n cycles the alarm's false-alarm rate is itself
uncertain (at n = 300 and 1 %, about +-0.6 %). A level whose rank exceeds n has no finite
quantile (inf: the bound says nothing); ``Calibration.finite_levels`` lists the others.
Kinetics differences are invisible to the camera: for them only the bound, not the alarm, can
help.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout

FloatArray = npt.NDArray[np.floating]
LEVELS: tuple[float, ...] = (0.5, 0.8, 0.9, 0.95, 0.99)
DEFAULT_LEVEL = 0.9  # the coverage the graph publishes
ALARM_FALSE_RATE = 0.01  # per check, on presses like the calibration cycles
N_CHECKS = layout.N_STROKES  # s1, s2, s3: the contours after waits 1..3


def conformal_quantile(scores: npt.ArrayLike, level: float) -> float:
    """The split-conformal quantile: the ceil((n + 1) level)-th smallest score (inf if > n)."""
    values = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if len(values) == 0 or not np.isfinite(values).all():
        raise ValueError("conformal calibration needs finite scores")
    rank = math.ceil((len(values) + 1) * level)
    return float(values[rank - 1]) if rank <= len(values) else math.inf


def consistency(measured_c: npt.ArrayLike, predicted_c: npt.ArrayLike,
                scale_k: npt.ArrayLike) -> FloatArray:
    """T = mean over the points of |measured - predicted| / scale (last axis: the 32 points)."""
    measured = np.asarray(measured_c, dtype=np.float64)
    return np.asarray(np.mean(np.abs(measured - np.asarray(predicted_c, dtype=np.float64))
                              / np.asarray(scale_k, dtype=np.float64), axis=-1))


@dataclass(frozen=True)
class Calibration:
    """Conformal quantiles of a checkpoint, at ``levels``.

    Attributes:
        levels: the coverage levels the quantiles are for.
        channel: (n_levels, 3, 6) quantile of |y - mu| / b per stroke k and channel.
        field_a: (n_levels, 3) quantile of (max_A d - max_A mu) / b* of the grain size, per k.
        field_a_mask: (21, 11) the field A the bound was calibrated for.
        alarm_threshold: (3,) threshold of T for s1, s2, s3 at ``alarm_false_rate``.
        alarm_false_rate: the false-alarm rate per check the thresholds are set to.
        n_cycles: held-out cycles the quantiles come from.
        noise_max_k: the IR noise of the calibration inputs (sigma uniform in [0, this]).
    """

    levels: tuple[float, ...]
    channel: npt.NDArray[np.float64]
    field_a: npt.NDArray[np.float64]
    field_a_mask: npt.NDArray[np.bool_]
    alarm_threshold: npt.NDArray[np.float64]
    alarm_false_rate: float
    n_cycles: int
    noise_max_k: float

    def __post_init__(self) -> None:
        n = len(self.levels)
        shapes = {"channel": (n, layout.N_STROKES, layout.N_CHANNELS),
                  "field_a": (n, layout.N_STROKES), "alarm_threshold": (N_CHECKS,)}
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name), dtype=np.float64)
            negative = name != "field_a" and (value < 0).any()  # field A's may be < 0
            if value.shape != shape or np.isnan(value).any() or negative:
                raise ValueError(f"calibration {name} must be {shape} numbers"
                                 + ("" if name == "field_a" else " >= 0"))
            object.__setattr__(self, name, value)
        mask = np.asarray(self.field_a_mask, dtype=bool)
        if mask.shape != (layout.N_ROWS, layout.N_COLS) or not mask.any():
            raise ValueError("calibration field_a_mask must be a non-empty (21, 11) mask")
        object.__setattr__(self, "field_a_mask", mask)
        object.__setattr__(self, "levels", tuple(float(v) for v in self.levels))

    @property
    def finite_levels(self) -> tuple[float, ...]:
        """The levels whose quantiles are all finite (enough calibration cycles)."""
        return tuple(level for i, level in enumerate(self.levels)
                     if np.isfinite(self.channel[i]).all() and np.isfinite(self.field_a[i]).all())

    def index(self, level: float) -> int:
        """The row of a calibrated level."""
        for i, value in enumerate(self.levels):
            if math.isclose(value, level):
                return i
        raise ValueError(f"coverage {level} is not calibrated; calibrated: {list(self.levels)}")

    def to_dict(self) -> dict[str, Any]:
        """Plain lists and numbers (checkpoint storage)."""
        return {"levels": list(self.levels), "channel": self.channel.tolist(),
                "field_a": self.field_a.tolist(),
                "field_a_mask": self.field_a_mask.astype(int).tolist(),
                "alarm_threshold": self.alarm_threshold.tolist(),
                "alarm_false_rate": self.alarm_false_rate, "n_cycles": self.n_cycles,
                "noise_max_k": self.noise_max_k}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Calibration:
        """Inverse of ``to_dict``; ValueError names what is wrong."""
        try:
            return cls(tuple(data["levels"]), np.asarray(data["channel"], dtype=np.float64),
                       np.asarray(data["field_a"], dtype=np.float64),
                       np.asarray(data["field_a_mask"], dtype=bool),
                       np.asarray(data["alarm_threshold"], dtype=np.float64),
                       float(data["alarm_false_rate"]), int(data["n_cycles"]),
                       float(data["noise_max_k"]))
        except (KeyError, TypeError) as error:
            raise ValueError(f"incomplete calibration ({error!r})") from error


def calibrate(targets: FloatArray, mean: FloatArray, scale: FloatArray,
              contour_measured_c: FloatArray, contour_mean_c: FloatArray,
              contour_scale_k: FloatArray, k: npt.ArrayLike, field_a_mask: npt.ArrayLike,
              n_cycles: int, noise_max_k: float, levels: tuple[float, ...] = LEVELS,
              alarm_false_rate: float = ALARM_FALSE_RATE) -> Calibration:
    """Conformal quantiles from held-out samples, everything in physical units.

    One sample per cycle and stroke k is expected (the quantiles are taken per k).

    Args:
        targets: (S, 6, 21, 11) the true states.
        mean: (S, 6, 21, 11) their predictions.
        scale: (S, 6, 21, 11) the predicted Laplace scales.
        contour_measured_c: (S, 32) the next contour as the camera saw it.
        contour_mean_c: (S, 32) its prediction.
        contour_scale_k: (S, 32) the prediction's scale.
        k: (S,) the stroke of each sample (1..3).
        field_a_mask: (21, 11) field A.
        n_cycles: held-out cycles the samples come from (recorded).
        noise_max_k: the IR noise the inputs carry (recorded).
        levels: the coverage levels to calibrate.
        alarm_false_rate: the false-alarm rate per check of the alarm thresholds.
    """
    mask = np.asarray(field_a_mask, dtype=bool)
    ks = np.asarray(k)
    node_scores = np.abs(targets - mean) / scale  # (S, 6, 21, 11)
    top, top_scale = _field_a_top(mean, scale, mask)
    field_scores = (targets[:, layout.GRAIN_SIZE][:, mask].max(axis=1) - top) / top_scale
    strokes = range(1, layout.N_STROKES + 1)
    channel = np.array([[[conformal_quantile(node_scores[ks == j, c], level)
                          for c in range(layout.N_CHANNELS)] for j in strokes]
                        for level in levels])
    field_a = np.array([[conformal_quantile(field_scores[ks == j], level) for j in strokes]
                        for level in levels])
    stat = consistency(contour_measured_c, contour_mean_c, contour_scale_k)
    thresholds = np.array([conformal_quantile(stat[ks == j], 1.0 - alarm_false_rate)
                           for j in range(1, N_CHECKS + 1)])
    return Calibration(tuple(levels), channel, field_a, mask, thresholds, alarm_false_rate,
                       n_cycles, noise_max_k)


@dataclass(frozen=True)
class Bounds:
    """Calibrated bounds of one batch of predictions (physical units).

    Attributes:
        level: their coverage.
        half_width: (B, 6, 21, 11) the interval state +- half_width covers each node.
        grain_a_upper_um: (B,) the upper bound of the largest grain size in field A.
    """

    level: float
    half_width: npt.NDArray[np.float32]
    grain_a_upper_um: npt.NDArray[np.float32]


def bounds(calibration: Calibration, mean: FloatArray, scale: FloatArray,
           k: npt.ArrayLike, level: float = DEFAULT_LEVEL) -> Bounds:
    """The bounds of (B, 6, 21, 11) predictions and scales (physical units) at ``level``.

    ``k`` is the stroke (1..3) of each prediction, or one k for all.
    """
    i = calibration.index(level)
    ks = np.broadcast_to(np.asarray(k, dtype=np.intp), (len(mean),)) - 1
    if ks.min(initial=0) < 0 or ks.max(initial=0) >= layout.N_STROKES:
        raise ValueError(f"k must be in 1..{layout.N_STROKES}")
    half = calibration.channel[i][ks][:, :, None, None] * scale
    top, top_scale = _field_a_top(mean, scale, calibration.field_a_mask)
    upper = top + calibration.field_a[i][ks] * top_scale
    return Bounds(level, half.astype(np.float32), upper.astype(np.float32))


def _field_a_top(mean: FloatArray, scale: FloatArray, mask: npt.NDArray[np.bool_]
                 ) -> tuple[FloatArray, FloatArray]:
    """(B,) the largest predicted grain size in field A and the scale at that node."""
    g = layout.GRAIN_SIZE
    mu = np.asarray(mean)[:, g][:, mask]
    b = np.asarray(scale)[:, g][:, mask]
    at = np.argmax(mu, axis=1)[:, None]
    return np.take_along_axis(mu, at, 1)[:, 0], np.take_along_axis(b, at, 1)[:, 0]


__all__ = ["ALARM_FALSE_RATE", "DEFAULT_LEVEL", "LEVELS", "Bounds", "Calibration", "bounds",
           "calibrate", "conformal_quantile", "consistency"]
