"""The temperatures at the 32 contour points, averaged along their visible arcs.

Every contour point is a circle on the part; it is averaged along its visible arc (front +-45
degrees for the lateral nodes, the whole ellipse for the top face), skipping points closer to
the silhouette than the blur margin. Points whose whole arc is blurred are extrapolated along
the profile; where the points lie is ``deepforge_ros.contour_sampling``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from deepforge_ros.contour_sampling import resample_contour
from deepforge_ros.ir.geometry import _Geometry
from deepforge_ros.ir.settings import ContourExtractionSettings
from deepforge_ros.layout import N_COLS, N_ROWS

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]

_MIN_RING_SAMPLES = 3


_RING_CHUNK_SAMPLES = 4096  # per block of rings in ``_ring_means`` (32 kB arrays)


def _ring_means(
    img: FloatArray, clearance: FloatArray, rows: FloatArray, cols: FloatArray, margin: float
) -> tuple[FloatArray, IntArray]:
    """Mean over the clean points of each ring (rows of the arrays) and their count.

    The image and the clearance are interpolated bilinearly, with one set of weights, as
    ``scipy.ndimage.map_coordinates(order=1)`` would (the image extended by its edge values,
    the clearance by 0 outside), at a fraction of its cost. The rings go in blocks of about
    ``_RING_CHUNK_SAMPLES`` samples: temporaries that large or larger are returned to the
    operating system when freed, and faulting them in again dominated the cost.
    """
    n_rings = rows.shape[0]
    if rows.size > _RING_CHUNK_SAMPLES and n_rings > 1:
        step = max(_RING_CHUNK_SAMPLES // rows.shape[1], 1)
        parts = [_ring_means(img, clearance, rows[i:i + step], cols[i:i + step], margin)
                 for i in range(0, n_rings, step)]
        return (np.concatenate([p[0] for p in parts]),
                np.concatenate([p[1] for p in parts]))
    n_r, n_c = img.shape
    r, c = rows.ravel(), cols.ravel()
    inside = (r >= 0.0) & (r <= n_r - 1) & (c >= 0.0) & (c <= n_c - 1)
    r = np.clip(r, 0.0, n_r - 1)
    c = np.clip(c, 0.0, n_c - 1)
    r0 = np.minimum(r.astype(np.intp), n_r - 2)  # floor (r >= 0); the last row from below
    c0 = np.minimum(c.astype(np.intp), n_c - 2)
    fr, fc = r - r0, c - c0
    gr, gc = 1.0 - fr, 1.0 - fc
    i00 = r0 * n_c + c0
    corners = (i00, i00 + 1, i00 + n_c, i00 + n_c + 1)

    def interpolate(a: FloatArray) -> FloatArray:
        v00, v01, v10, v11 = (a.ravel().take(i) for i in corners)
        return (v00 * gc + v01 * fc) * gr + (v10 * gc + v11 * fc) * fr

    vals = interpolate(img).reshape(rows.shape)
    clear = np.where(inside, interpolate(clearance), 0.0).reshape(rows.shape)
    ok = (clear >= margin) & np.isfinite(vals)
    n = ok.sum(axis=1)
    total = np.where(ok, vals, 0.0).sum(axis=1)
    mean = np.divide(total, n, out=np.full(n.shape, np.nan), where=n > 0)
    return mean, n.astype(np.intp)


def _extrapolate(
    dist: FloatArray, value: FloatArray, clean: BoolArray, targets: FloatArray,
    s: ContourExtractionSettings,
) -> FloatArray:
    """Fit value(dist) over the clean samples nearest to dist = 0 and evaluate at targets.

    The window is at least as long as the gap it bridges (down to the nearest target), so that
    the noise of a far extrapolation grows with the gap, not with its square.
    """
    if not clean.any():
        return np.full(targets.shape, np.nan)
    d0 = float(dist[clean].min())
    gap = d0 - float(np.min(targets)) if targets.size else 0.0
    use = clean & (dist <= d0 + max(s.extrapolation_window_px, gap))
    deg = min(s.extrapolation_degree, int(use.sum()) - 1)
    coef = np.polyfit(dist[use] - d0, value[use], deg)
    return np.asarray(np.polyval(coef, targets - d0))


class _Sampler:
    """Averages the image along the circles of the part (rings) using the fitted geometry."""

    def __init__(self, img: FloatArray, clearance: FloatArray, geo: _Geometry,
                 s: ContourExtractionSettings) -> None:
        el = np.deg2rad(s.elevation_deg)
        self.ce, self.se = float(np.cos(el)), float(np.sin(el))
        self.img, self.clearance, self.geo, self.margin = img, clearance, geo, s.edge_margin_px
        half_angle = np.deg2rad(s.lateral_half_angle_deg)
        r_max = geo.r_max
        self.phi = -0.5 * np.pi + np.linspace(  # front arc of a lateral ring, ~1 px steps
            -half_angle, half_angle, int(np.ceil(2.0 * half_angle * r_max)) + 1)
        self.psi = np.linspace(0.0, 2.0 * np.pi, int(np.ceil(2.0 * np.pi * geo.r_top)) + 1,
                               endpoint=False)

    def meridian(self, xi: FloatArray) -> FloatArray:
        """Y of the front meridian point at z = xi H (the profile seen on the axis column)."""
        g = self.geo
        return g.v0 + xi * g.height * self.ce - g.radius(xi) * self.se

    def lateral(self, xi: FloatArray) -> tuple[FloatArray, IntArray]:
        """Ring means and clean-sample counts of the lateral surface at heights z = xi H."""
        g = self.geo
        rad = g.radius(xi)[:, None]
        y = g.v0 + xi[:, None] * g.height * self.ce + rad * self.se * np.sin(self.phi)[None, :]
        x = g.axis_col + rad * np.cos(self.phi)[None, :]
        return _ring_means(self.img, self.clearance, -y, x, self.margin)

    def top(self, rho: FloatArray) -> tuple[FloatArray, IntArray]:
        """Ring means and clean-sample counts of the top face at radii rho (px)."""
        g = self.geo
        yc = g.v0 + g.height * self.ce
        y = yc + rho[:, None] * self.se * np.sin(self.psi)[None, :]
        x = g.axis_col + rho[:, None] * np.cos(self.psi)[None, :]
        return _ring_means(self.img, self.clearance, -y, x, self.margin)


def _measured_nodes(geo: _Geometry) -> tuple[FloatArray, FloatArray]:
    """The 32 contour points on the measured outline (``contour_sample_indices``).

    Returns:
        The relative heights xi = z / H of the 21 lateral points and the radii (px) of the 11
        top-face points.
    """
    xi = np.linspace(0.0, 1.0, 4 * N_ROWS + 1)
    rho = np.linspace(geo.r_top, 0.0, 4 * N_COLS + 1)[1:]
    r_nodes, z_nodes, _ = resample_contour(np.concatenate([geo.radius(xi), rho]),
                                           np.concatenate([xi, np.ones(rho.size)]),
                                           np.zeros(xi.size + rho.size))
    return z_nodes[:N_ROWS], r_nodes[N_ROWS:]


def _reach(dist: FloatArray, clean: BoolArray, s: ContourExtractionSettings) -> float:
    """How far from the end (dist = 0) ``_extrapolate`` may use clean samples.

    For targets at dist >= 0: the first clean one d0, plus the window or the gap (at most d0).
    Inf if there is none.
    """
    if not clean.any():
        return float("inf")
    d0 = float(dist[clean].min())
    return d0 + max(s.extrapolation_window_px, d0)


def _lateral_values(
    sm: _Sampler, xi_nodes: FloatArray, s: ContourExtractionSettings
) -> tuple[FloatArray, IntArray, BoolArray, float]:
    """Sample the lateral surface at the heights xi_nodes H.

    Returns the values, their sample counts, the extrapolated mask and the corner from below.

    Blurred points are extrapolated along the height z (not along the image: near a die face
    a barrel is seen almost edge-on, many mm of height in a few px), from the clean rings of a
    fine profile (0.5 px steps in z) nearest to the end they are blurred by.
    """
    margin = s.edge_margin_px
    height = sm.geo.height
    y_rim = float(sm.meridian(np.array([1.0]))[0])
    xi_fine = np.linspace(0.0, 1.0, int(np.ceil(2.0 * height)) + 2)
    z_fine = xi_fine * height
    from_top = height - z_fine
    half = z_fine <= 0.5 * height
    # Only the clean rings nearest to each end are used: from the first one d0 on, over the
    # window or the gap bridged (at most d0). So the rings are sampled in a band at each end,
    # widened until it holds all of those (or all rings); the others are never needed.
    fine = np.full(xi_fine.size, np.nan)
    clean = np.zeros(xi_fine.size, dtype=bool)
    done = np.zeros(xi_fine.size, dtype=bool)
    band = 3.0 * s.extrapolation_window_px
    while True:
        todo = ~done & ((z_fine <= band) | (from_top <= band))
        if todo.any():
            fine[todo], counts = sm.lateral(xi_fine[todo])
            clean[todo] = ((counts >= _MIN_RING_SAMPLES)
                           & (y_rim - sm.meridian(xi_fine[todo]) >= margin))
            done |= todo
        if done.all() or max(_reach(z_fine, clean & half, s),
                              _reach(from_top, clean & ~half, s)) <= band:
            break
        band *= 2.0
    lower, upper = clean & half, clean & ~half

    values, n = sm.lateral(xi_nodes)
    z_nodes = xi_nodes * height
    blurred = (n < _MIN_RING_SAMPLES) | (y_rim - sm.meridian(xi_nodes) < margin)
    near_bottom = blurred & (z_nodes <= 0.5 * height)
    near_rim = blurred & ~near_bottom
    if near_bottom.any():
        values[near_bottom] = _extrapolate(z_fine, fine, lower, z_nodes[near_bottom], s)
    from_top = height - z_fine
    if near_rim.any():
        values[near_rim] = _extrapolate(from_top, fine, upper, height - z_nodes[near_rim], s)
    corner = float(_extrapolate(from_top, fine, upper, np.zeros(1), s)[0])
    return values, n, blurred, corner


def _top_values(
    sm: _Sampler, rho_nodes: FloatArray, s: ContourExtractionSettings
) -> tuple[FloatArray, IntArray, BoolArray, float]:
    """Sample the top face at the radii rho_nodes (rim to axis).

    Returns the values, their sample counts, the extrapolated mask and the corner from inside.
    """
    margin = s.edge_margin_px
    r_top = sm.geo.r_top
    band = margin + s.extrapolation_window_px + 2.0
    rho_fine = np.linspace(0.0, r_top, int(np.ceil(2.0 * r_top * sm.se)) + 2)
    rho_fine = rho_fine[(r_top - rho_fine) * sm.se <= band]
    fine, fine_n = sm.top(rho_fine)
    from_rim = (r_top - rho_fine) * sm.se  # image distance from the front rim
    clean = (fine_n >= _MIN_RING_SAMPLES) & (from_rim >= margin)

    values, n = sm.top(rho_nodes)
    # The axis node: a ring of radius 0 is one point; average a small disc instead (T is flat
    # there by symmetry, so the disc mean is unbiased to second order).
    disc, disc_n = sm.top(np.array([0.75, 1.5, 2.25]))
    if disc_n.sum() > 0:
        values[-1] = float(np.sum(np.nan_to_num(disc) * disc_n) / disc_n.sum())
    n[-1] = int(disc_n.sum())
    node_rim = (r_top - rho_nodes) * sm.se
    blurred = (n < _MIN_RING_SAMPLES) | (node_rim < margin)
    if blurred.any():
        values[blurred] = _extrapolate(from_rim, fine, clean, node_rim[blurred], s)
    corner = float(_extrapolate(from_rim, fine, clean, np.zeros(1), s)[0])
    return values, n, blurred, corner
