"""Where the 32 contour points lie on an axisymmetric outline: the one sampling rule.

The camera sees the lateral surface and the top face of the workpiece, never the die planes.
This rule places the 32 contour points of ``deepforge_ros.layout`` on such an outline (21
lateral points equally spaced in height, 11 top-face points equally spaced in radius, the
corner shared); every producer and consumer of contours applies it: the IR extractor to the
outline it measures (``deepforge_ros/ir/``), the plant to its true surface (the observable
contour, ``sim_plant/camera.py``), the FE importer to an imported mesh
(``deepforge_ros/dataset/vtu.py``) and the controller to predicted states
(``deepforge_ros/control/mpc.py``). Plain numpy and the layout only.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from deepforge_ros.layout import N_COLS, N_ROWS

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]


def _first_crossing(key: FloatArray, targets: FloatArray, start: IntArray,
                    stop: IntArray) -> FloatArray:
    """Fractional polyline index where ``key`` first rises to each target.

    Each row is walked from ``start`` to ``stop`` (inclusive). Batched: key (B, n),
    targets (B, m).

    ``key`` need not be monotone: the crossing taken is the first segment that reaches the
    target from below, so an outline that doubles back is sampled where it first gets there.
    """
    n = key.shape[1]
    idx = np.arange(n)[None, :]
    inside = (idx >= start[:, None]) & (idx <= stop[:, None])
    reach = np.maximum.accumulate(np.where(inside, key, -np.inf), axis=1)
    # First index whose running maximum reaches the target (searchsorted on each row).
    k = np.sum(reach[:, None, :] < targets[:, :, None], axis=2)
    k = np.clip(k, start[:, None] + 1, stop[:, None])
    lo = np.take_along_axis(key, k - 1, axis=1)
    hi = np.take_along_axis(key, k, axis=1)
    frac = np.divide(targets - lo, hi - lo, out=np.zeros(targets.shape), where=hi > lo)
    return (k - 1) + np.clip(frac, 0.0, 1.0)


def contour_sample_indices(
    r: npt.ArrayLike, z: npt.ArrayLike, plane_tolerance: float = 1e-6
) -> FloatArray:
    """Locate the 32 contour points on an axisymmetric outline.

    The outline (r, z) is the generating curve from the bottom-outer corner up the lateral side
    and across the top face to the axis, in any length unit. The camera sees the lateral surface
    and the top face, never the die planes: points of the outline on the bottom plane
    (z = min z) before it lifts off, and on the top plane (z = max z), are not lateral surface
    (material folded onto a die face with friction is bottom or top face). So:

    * the visible lateral surface runs from the last point of the leading run on the bottom
      plane (its bottom edge) to the first point on the top plane (the top corner);
    * lateral points 0..20 are equally spaced in height from that bottom edge to the corner;
    * top-face points 21..31 are equally spaced in radius from the corner's radius (the rim)
      to the axis, along the outline from the corner on (the top face);
    * the corner is point 20 and point 21.

    Both sides apply this one rule: the extractor to the outline it measures, the plant to the
    true surface (the observable contour), the controller to predicted states.

    Args:
        r: radii of the outline's points, (n,) or (B, n) for a batch of outlines.
        z: heights of the outline's points, the same shape.
        plane_tolerance: how close to a die plane a point counts as on it, relative to the
            height.

    Returns:
        Fractional indices into the outline, (32,), or (B, 32) for a batch.

    Raises:
        ValueError: r and z of different lengths or fewer than 3 points, NaN or inf in them,
            or an outline without height.
    """
    rr = np.asarray(r, dtype=np.float64)
    zz = np.asarray(z, dtype=np.float64)
    single = rr.ndim == 1
    rr, zz = np.atleast_2d(rr), np.atleast_2d(zz)
    if rr.shape != zz.shape or rr.ndim != 2 or rr.shape[1] < 3:
        raise ValueError(f"outline needs equal-length r and z of >= 3 points, got "
                         f"{np.shape(r)}, {np.shape(z)}")
    if not (np.all(np.isfinite(rr)) and np.all(np.isfinite(zz))):
        raise ValueError("outline contains NaN or inf")
    z_lo, z_hi = zz.min(axis=1), zz.max(axis=1)
    if not np.all(z_hi > z_lo):
        raise ValueError("outline has no height")
    n = rr.shape[1]
    rows = np.arange(len(rr))
    tol = plane_tolerance * (z_hi - z_lo)
    on_bottom = zz <= (z_lo + tol)[:, None]
    bottom_edge = np.where(on_bottom.all(axis=1), 0,
                           np.maximum(np.argmin(on_bottom, axis=1) - 1, 0))
    on_top = (zz >= (z_hi - tol)[:, None]) & (np.arange(n)[None, :] >= bottom_edge[:, None])
    corner = np.argmax(on_top, axis=1)
    if np.any(corner <= bottom_edge) or np.any(corner == n - 1):
        raise ValueError("outline has no lateral surface or no top face (it must run from the "
                         "bottom-outer corner up the side and across the top to the axis)")
    z_edge, z_corner, r_corner = zz[rows, bottom_edge], zz[rows, corner], rr[rows, corner]
    heights = z_edge[:, None] + (z_corner - z_edge)[:, None] * np.linspace(0.0, 1.0, N_ROWS)
    lateral = _first_crossing(zz, heights, bottom_edge, corner)
    lateral[:, -1] = corner
    radii = r_corner[:, None] * np.linspace(1.0, 0.0, N_COLS)
    top = _first_crossing(-rr, -radii, corner, np.full_like(corner, n - 1))
    top[:, 0] = corner
    out = np.concatenate([lateral, top], axis=1)
    return out[0] if single else out


def resample_contour(
    r: npt.ArrayLike, z: npt.ArrayLike, values: npt.ArrayLike, plane_tolerance: float = 1e-6
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Sample (r, z, value) at the 32 contour points of an outline.

    The points are those of ``contour_sample_indices``; ``values`` (e.g. the surface
    temperature) are interpolated linearly along the outline. Batched like
    ``contour_sample_indices``: (n,) -> (32,), (B, n) -> (B, 32).

    Raises:
        ValueError: an invalid outline (as in ``contour_sample_indices``), or ``values`` that
            do not have the outline's shape.
    """
    u = contour_sample_indices(r, z, plane_tolerance)
    rr = np.asarray(r, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if v.shape != rr.shape:
        raise ValueError(f"values must follow the outline: shape {v.shape}, expected {rr.shape}")
    uu = np.atleast_2d(u)
    i = np.clip(np.floor(uu).astype(np.intp), 0, rr.shape[-1] - 2)
    f = uu - i

    def at(a: npt.ArrayLike) -> FloatArray:
        a2 = np.atleast_2d(np.asarray(a, dtype=np.float64))
        lo = np.take_along_axis(a2, i, axis=1)
        hi = np.take_along_axis(a2, i + 1, axis=1)
        out = lo + (hi - lo) * f
        return out[0] if u.ndim == 1 else out

    return at(r), at(z), at(v)


def outline_of_states(
    states: npt.ArrayLike, billet_radius_mm: float, billet_height_mm: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The surface outline (r_mm, z_mm, temperature_c), each (B, 31), of (B, 6, 21, 11) states.

    The nodes lie on the 21 x 11 grid (initial uniform grid plus the displacement channels);
    the outline runs up the outer column bottom to top, then along the top row from the rim to
    the axis (corner once).

    Raises:
        ValueError: ``states`` are not (B, 6, 21, 11).
    """
    x = np.asarray(states, dtype=np.float64)
    if x.ndim != 4 or x.shape[1:] != (6, N_ROWS, N_COLS):
        raise ValueError(f"states must have shape (B, 6, {N_ROWS}, {N_COLS}), got {x.shape}")
    rows = np.concatenate([np.arange(N_ROWS), np.full(N_COLS - 1, N_ROWS - 1)])
    cols = np.concatenate([np.full(N_ROWS, N_COLS - 1), np.arange(N_COLS - 2, -1, -1)])
    r0 = np.linspace(0.0, billet_radius_mm, N_COLS)[cols]
    z0 = np.linspace(0.0, billet_height_mm, N_ROWS)[rows]
    z = z0 + x[:, 2, rows, cols]
    # The top row is in contact with the flat upper die: on its plane (exact for the plant, a
    # projection of small prediction noise for a predicted state). Same for the lower die.
    z[:, N_ROWS - 1:] = z[:, N_ROWS - 1:].max(axis=1, keepdims=True)
    z[:, 0] = np.minimum(z[:, 0], z.min(axis=1))
    return (r0 + x[:, 1, rows, cols], z, x[:, 0, rows, cols])


# Predicted lateral nodes within this fraction of the height of a die plane count as folded
# onto it (prediction noise of uy is ~0.05 mm on a ~55 mm part; the plant's are exact).
STATE_PLANE_TOLERANCE = 2e-3


def observable_contours_of_states(
    states: npt.ArrayLike, billet_radius_mm: float, billet_height_mm: float
) -> FloatArray:
    """(B, 32) contours a camera would see on (B, 6, 21, 11) states.

    The controller's rollouts feed these into the next prediction, as the soft sensor is
    trained on observed contours.
    """
    return resample_contour(*outline_of_states(states, billet_radius_mm, billet_height_mm),
                            plane_tolerance=STATE_PLANE_TOLERANCE)[2]

