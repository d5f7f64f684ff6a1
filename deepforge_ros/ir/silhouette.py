"""Segmentation of a thermal image and the workpiece's silhouette with sub-pixel edges.

Pixels above ``threshold_c`` form the workpiece (the largest connected component, holes
filled); every silhouette edge is placed where the blurred radiance is halfway between the
outside and the inside (an unbiased edge for optics blur, which acts on radiance), the inside
level extrapolated to the edge, as the part may be much colder at its rim.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from deepforge_ros.ir.settings import ContourExtractionError, ContourExtractionSettings
from deepforge_ros.radiometry import radiance_relative, temperature_from_radiance

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]

_EDGE_WINDOW = (-3, 8)  # scan window around a mask boundary for the sub-pixel edge, px
_EDGE_INSIDE_SAMPLES = 4  # the last ones of the window: inside, past the blur


def _validated_image(
    image: object, s: ContourExtractionSettings
) -> tuple[npt.NDArray[np.floating], BoolArray | None, int]:
    """Check an image and return its pixels, which of them are finite, and how many are not.

    The pixels are float32 or float64, not copied; the finite mask is None when all are. Only
    the part's window is converted to float64 later (``_window``).
    """
    if not isinstance(image, np.ndarray):
        raise ContourExtractionError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 2:
        raise ContourExtractionError(f"image must be 2D (rows, cols), got shape {image.shape}")
    if image.size == 0:
        raise ContourExtractionError(f"image is empty (shape {image.shape})")
    if image.dtype.kind != "f":
        raise ContourExtractionError(
            f"image dtype must be floating point (32FC1 in C), got {image.dtype}; convert raw "
            "counts with the camera's scale and offset first"
        )
    if min(image.shape) < 8:
        raise ContourExtractionError(f"image too small: shape {image.shape}")
    pixels = image if image.dtype in (np.float32, np.float64) else image.astype(np.float64)
    finite = np.isfinite(pixels)
    n_bad = int(pixels.size - np.count_nonzero(finite))
    if n_bad > s.max_invalid_fraction * pixels.size:
        raise ContourExtractionError(
            f"image has {n_bad} NaN/inf pixels ({n_bad / pixels.size:.2%}); at most "
            f"{s.max_invalid_fraction:.2%} tolerated"
        )
    return pixels, (finite if n_bad else None), n_bad


def _window(pixels: npt.NDArray[np.floating], finite: BoolArray | None,
            win: tuple[slice, slice]) -> FloatArray:
    """The pixels of a window as float64, non-finite ones at -inf.

    At -inf they lie below any threshold: background.
    """
    img = pixels[win].astype(np.float64)
    if finite is not None:
        img[~finite[win]] = -np.inf
    return img


def _segment(pixels: npt.NDArray[np.floating], finite: BoolArray | None,
             s: ContourExtractionSettings) -> tuple[BoolArray, int, int]:
    """Segment the workpiece: the largest connected region of finite pixels above threshold.

    It is labelled within the bounding box of all such pixels only (the same regions, a
    smaller array).

    Returns:
        The region as a mask over its bounding box, and the box's first row and column in
        the image.
    """
    hot = np.greater(pixels, np.float64(s.threshold_c))  # compared in float64, as documented
    if finite is not None:
        hot &= finite
    hot_rows, hot_cols = np.flatnonzero(hot.any(axis=1)), np.flatnonzero(hot.any(axis=0))
    if not hot_rows.size:
        usable = pixels if finite is None else pixels[finite]
        hottest = float(np.max(usable)) if usable.size else np.nan
        raise ContourExtractionError(
            f"no workpiece found: no pixel above threshold {s.threshold_c:.0f} C "
            f"(hottest {hottest:.0f} C)"
        )
    r0, c0 = int(hot_rows[0]), int(hot_cols[0])
    labels, n = ndimage.label(hot[r0:hot_rows[-1] + 1, c0:hot_cols[-1] + 1])
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    sizes[0] = 0
    biggest = int(np.argmax(sizes))
    if sizes[biggest] < s.min_workpiece_px:
        raise ContourExtractionError(
            f"no workpiece found: largest region above {s.threshold_c:.0f} C has "
            f"{sizes[biggest]} px, fewer than min_workpiece_px = {s.min_workpiece_px}"
        )
    mask = labels == biggest
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    top, left = r0 + int(rows[0]), c0 + int(cols[0])
    bottom, right = r0 + int(rows[-1]), c0 + int(cols[-1])
    if top == 0 or left == 0 or bottom == pixels.shape[0] - 1 or right == pixels.shape[1] - 1:
        raise ContourExtractionError(
            "workpiece touches the image border: the part is cut off (move or zoom the camera)"
        )
    return mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1], top, left


def _paste(part: BoolArray, top: int, left: int, shape: tuple[int, int], r0: int,
           c0: int) -> BoolArray:
    """Paste the part's mask (its bounding box at top, left) into a window.

    The window has the given shape and its first pixel at (r0, c0) in the image.
    """
    out = np.zeros(shape, dtype=bool)
    out[top - r0:top - r0 + part.shape[0], left - c0:left - c0 + part.shape[1]] = part
    return out


def _fill_holes(mask: BoolArray) -> BoolArray:
    """Fill the holes of a mask, as ``scipy.ndimage.binary_fill_holes`` does.

    Holes are background not 4-connected to the border. The background is labelled once
    instead of dilated from the border: twice as fast.
    """
    labels, _ = ndimage.label(~mask)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    return ~np.isin(labels, border[border > 0])


def _edge_level(t_out: FloatArray, t_in: FloatArray, lam: float | None) -> FloatArray:
    """Temperature at which the blurred radiance is halfway between outside and inside."""
    half = 0.5 * (radiance_relative(t_out, lam) + radiance_relative(t_in, lam))
    return temperature_from_radiance(half, lam)


def _first_edges(img: FloatArray, mask: BoolArray, lam: float | None) -> FloatArray:
    """Sub-pixel position along axis 1 of the first edge entering the mask, per line (NaN).

    The edge is where the blurred radiance is halfway between outside and inside. The inside
    level is a straight line through the samples past the blur, extrapolated back to the edge:
    near a die face a barrel is seen edge-on and its temperature climbs steeply inwards, which
    would otherwise pull the edge inwards by a good part of a px.
    """
    n_lines, length = img.shape
    rows = np.arange(n_lines)
    has = np.asarray(mask.any(axis=1), dtype=bool)
    first = np.argmax(mask, axis=1)
    k = np.arange(_EDGE_WINDOW[0], _EDGE_WINDOW[1])
    idx = np.clip(first[:, None] + k[None, :], 0, length - 1)
    v = np.where(has[:, None], np.take_along_axis(img, idx, axis=1), np.nan)
    v = np.where(np.isfinite(v), v, np.nan)
    deep = slice(k.size - _EDGE_INSIDE_SAMPLES, k.size)
    x_in = k[deep] - k[deep].mean()
    mean_in = np.mean(v[:, deep], axis=1)
    slope_in = (v[:, deep] - mean_in[:, None]) @ x_in / np.sum(x_in**2)
    pos = np.full(n_lines, np.nan)  # edge offset from the first mask pixel
    found = has
    for inside in (mean_in, None):
        if inside is None:  # the line through the inside samples, at the first-pass edge
            inside = mean_in + slope_in * (np.nan_to_num(pos) - k[deep].mean())
        level = _edge_level(v[:, 0], inside, lam)
        above = v >= level[:, None]
        above[:, 0] = False
        j = np.argmax(above, axis=1)
        found = has & above[rows, j]
        lo = v[rows, j - 1]
        hi = v[rows, j]
        frac = np.divide(level - lo, hi - lo, out=np.zeros(n_lines), where=hi > lo)
        pos = np.where(found, k[j - 1] + np.clip(frac, 0.0, 1.0), np.nan)
    return np.where(found, first + pos, np.nan).astype(np.float64)


def _silhouette(
    img: FloatArray, mask: BoolArray, lam: float | None
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Left and right edge column per row, top and bottom edge row per column (NaN if none).

    Every line is independent, so the rows scanned from both ends go in one call, and so do the
    columns.
    """
    n_r, n_c = img.shape
    rows = _first_edges(np.concatenate([img, img[:, ::-1]]),
                        np.concatenate([mask, mask[:, ::-1]]), lam)
    cols = _first_edges(np.concatenate([img.T, img.T[:, ::-1]]),
                        np.concatenate([mask.T, mask.T[:, ::-1]]), lam)
    return rows[:n_r], (n_c - 1) - rows[n_r:], cols[:n_c], (n_r - 1) - cols[n_c:]


