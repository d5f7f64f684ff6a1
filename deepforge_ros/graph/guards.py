"""Plausibility guards on the soft sensor's inputs (plain Python, no ROS).

Two kinds of input can be well formed and still wrong:

- **stamps**: a frame or event stamped far from the press clock (``stamp.sec = 2**31-1``, a
  camera whose clock runs minutes off). The soft sensor matches frames to stroke starts by
  stamp, so one such frame would otherwise outrank every real one; ``stamp_problem`` says why
  a stamp is refused, relative to a reference (the node's clock: sim time from ``/clock`` in
  simulation; without one, the newest press event's stamp).
- **contours**: a frame decoded with the wrong radiometric calibration (a 16UC1 camera whose
  counts start at 0 K read with the offset of one that starts at 0 C reads 173 K too hot)
  segments and fits like a good one. ``contour_problem`` refuses a contour no billet of this
  process can have: hotter than the oven set point plus a margin (the part only cools from the
  oven on), outside the contour range the model was trained on, with a jump between
  neighbouring points, or a valley deeper than a tolerance along the lateral surface or the top
  face (both are smooth, a hot middle between colder die-contact ends), or seen against a
  background far hotter than a forging cell has.

The defaults come from the plant's corners of Table 1 (oven 1100/1300 C, transport 0/30 s,
waits 1/60 s, 5 K camera noise): neighbouring points differ by at most 73 K, valleys are at
most 27 K deep (top face after stroke 3), the hottest point is at most 3 K above the oven and
the background reads 25 C. Each threshold is a node parameter of ``soft_sensor_node``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout

NS = 1_000_000_000
N_LATERAL = layout.N_ROWS  # the contour's first 21 points: lateral surface, bottom to top


@dataclass(frozen=True)
class StampLimits:
    """How far a stamp may be from the press clock (node parameters of the same names)."""

    max_stamp_ahead_s: float = 120.0
    max_stamp_behind_s: float = 300.0

    def __post_init__(self) -> None:
        for name in ("max_stamp_ahead_s", "max_stamp_behind_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value}")


def stamp_problem(stamp_ns: int, reference_ns: int | None, limits: StampLimits,
                  reference: str = "the press clock") -> str | None:
    """Why ``stamp_ns`` is implausible next to ``reference_ns`` (None: no reference, no check).

    Args:
        stamp_ns: the header stamp of a frame or event.
        reference_ns: the press clock now, in the same time base.
        limits: how far ahead and behind a stamp may be.
        reference: what ``reference_ns`` is, for the message.

    Returns:
        The reason, or None when the stamp is plausible.
    """
    if reference_ns is None:
        return None
    offset_s = (stamp_ns - reference_ns) / NS
    if offset_s > limits.max_stamp_ahead_s:
        return (f"stamped {_duration(offset_s)} ahead of {reference} "
                f"(max_stamp_ahead_s {limits.max_stamp_ahead_s:g})")
    if -offset_s > limits.max_stamp_behind_s:
        return (f"stamped {_duration(-offset_s)} behind {reference} "
                f"(max_stamp_behind_s {limits.max_stamp_behind_s:g})")
    return None


def _duration(seconds: float) -> str:
    if seconds < 120.0:
        return f"{seconds:.1f} s"
    if seconds < 7200.0:
        return f"{seconds / 60.0:.1f} min"
    if seconds < 2 * 86400.0:
        return f"{seconds / 3600.0:.1f} h"
    return f"{seconds / 86400.0:.0f} days"


@dataclass(frozen=True)
class ContourLimits:
    """What a plausible contour may look like (node parameters ``contour_*``).

    ``trained_range_c`` is the (lowest, highest) contour value of the model's training data
    (from the checkpoint's normalization); None skips that check.
    """

    above_oven_c: float = 30.0
    range_margin_c: float = 50.0
    max_step_c: float = 150.0
    max_valley_c: float = 80.0
    background_max_c: float = 150.0
    background_fraction: float = 0.05
    trained_range_c: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("above_oven_c", "range_margin_c", "max_step_c", "max_valley_c",
                     "background_max_c"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"contour limit {name} must be finite and >= 0, got {value}")
        if not 0.0 < self.background_fraction < 1.0:
            raise ValueError(f"background_fraction must be in (0, 1), got "
                             f"{self.background_fraction}")


def _valley(values: npt.NDArray[np.float64]) -> tuple[float, int]:
    """Depth and index of a profile's deepest valley (0 deep for a unimodal profile).

    A point's depth is the most it lies below both the highest point before it and the highest
    point after it.
    """
    before = np.maximum.accumulate(values)
    after = np.maximum.accumulate(values[::-1])[::-1]
    depth = np.minimum(before, after) - values
    index = int(np.argmax(depth))
    return float(depth[index]), index


def contour_problem(contour_c: npt.ArrayLike, limits: ContourLimits,
                    oven_set_point_c: float | None = None) -> str | None:
    """Why a 32-point contour is physically implausible for this process, or None.

    Args:
        contour_c: the extracted contour (layout.CONTOUR_NODES order), in C.
        limits: the thresholds.
        oven_set_point_c: the oven set point of this part (the press's TRANSPORT_START says
            it); None or <= 0 skips the oven check.

    Returns:
        The first reason found, with the numbers, or None.
    """
    values = np.asarray(contour_c, dtype=np.float64)
    hottest = float(values.max())
    hint = " (check raw_scale / raw_offset, emissivity and the camera's calibration)"
    if (oven_set_point_c is not None and oven_set_point_c > 0.0
            and hottest > oven_set_point_c + limits.above_oven_c):
        return (f"hottest point {hottest:.0f} C is above the oven set point "
                f"{oven_set_point_c:.0f} C + {limits.above_oven_c:g} K: a part only cools after "
                f"the oven{hint}")
    if limits.trained_range_c is not None:
        low, high = limits.trained_range_c
        coldest = float(values.min())
        margin = limits.range_margin_c
        if coldest < low - margin or hottest > high + margin:
            return (f"contour {coldest:.0f}..{hottest:.0f} C is outside the model's training "
                    f"range {low:.0f}..{high:.0f} C +- {margin:g} K{hint}")
    steps = np.abs(np.diff(values))
    worst = int(np.argmax(steps))
    if steps[worst] > limits.max_step_c:
        return (f"points {worst} and {worst + 1} differ by {steps[worst]:.0f} K (max "
                f"{limits.max_step_c:g} K): no billet has such a jump (occlusion, a reflection "
                "or a bad segmentation?)")
    for name, segment, offset in (("lateral surface", values[:N_LATERAL], 0),
                                  ("top face", values[N_LATERAL:], N_LATERAL)):
        depth, index = _valley(segment)
        if depth > limits.max_valley_c:
            return (f"the {name} has a valley {depth:.0f} K deep at point {index + offset} "
                    f"(max {limits.max_valley_c:g} K): no billet has that shape")
    return None


def background_problem(temperature_c: npt.NDArray[np.floating], limits: ContourLimits
                       ) -> str | None:
    """Why a frame's background is implausible for a forging cell, or None if it is plausible.

    Its coldest ``background_fraction`` of pixels must read at most ``background_max_c`` (a
    wrong raw_offset shifts the whole scene, the room around the part included).
    """
    finite = np.asarray(temperature_c, dtype=np.float32).ravel()
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return None
    k = min(finite.size - 1, int(finite.size * limits.background_fraction))
    level = float(np.partition(finite, k)[k])
    if level > limits.background_max_c:
        return (f"the coldest {limits.background_fraction:.0%} of the frame reads "
                f"{level:.0f} C, above background_max_c {limits.background_max_c:g} C: the "
                "scene around the part is never that hot (check raw_scale / raw_offset)")
    return None
