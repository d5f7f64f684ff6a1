"""The 32-point surface-temperature contour of the workpiece from one thermal image.

Camera-side only: this module knows the image (a 2D array of apparent temperatures in C) and a
few settings one configures for a real camera (elevation angle, segmentation threshold, the
camera's waveband, its blur), never the plant that made the image. It is shared by the
simulation and the ROS soft-sensor node, so it imports only numpy, scipy and the layout.

Method (orthographic view of a solid of revolution, axis vertical, camera above horizontal):
1. Segment: pixels above ``threshold_c``, the largest connected component, holes filled.
2. Silhouette with sub-pixel edges, each placed where the blurred radiance is halfway between
   the outside and the inside (an unbiased edge for optics blur, which acts on radiance); the
   inside level is extrapolated to the edge, as the part may be much colder at its rim.
3. Geometry: the axis column from the left/right symmetry; then a least-squares fit of the
   whole silhouette by the union of the slices' ellipses (``_SilhouetteModel``): the bottom
   face's centre, the height H and a spline radius profile R(z). On a barrel upset with
   friction the few mm next to each die face are seen edge-on or hidden behind the bulge, so
   the faces' positions carry an uncertainty of about a px there (docs/ir_camera.md).
4. Temperatures: every contour point is a circle on the part; it is averaged along its visible
   arc (front +-45 degrees for the lateral nodes, the whole ellipse for the top face), skipping
   points closer to the silhouette than the blur margin. Points whose whole arc is blurred
   (the bottom node on the outline, the corner where lateral surface and top face meet) are
   extrapolated along the profile (quadratic over the nearest clean samples, along the height
   for the lateral side); the corner is the mean of its extrapolations from the lateral side
   and from the top face.
Where the points lie is ``contour_sample_indices``, the one rule shared with the plant's
"observable contour": the lateral points equally spaced in height from the bottom edge of the
lateral surface to the top corner, the top-face points equally spaced in radius from the rim
to the axis. The plant's contour material nodes fold onto the die faces in strokes 2 and 3, so
a camera cannot see them; the soft sensor is trained on what it can see.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy import interpolate, linalg, ndimage

from deepforge_ros.layout import N_COLS, N_CONTOUR, N_ROWS

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]

KELVIN_OFFSET = 273.15
SECOND_RADIATION_CONSTANT_UM_K = 14387.77  # [L] CODATA c2 = h c / k_B

_EDGE_WINDOW = (-3, 8)  # scan window around a mask boundary for the sub-pixel edge, px
_EDGE_INSIDE_SAMPLES = 4  # the last ones of the window: inside, past the blur
_MIN_RING_SAMPLES = 3
_ELEVATION_TOLERANCE_DEG = 1.0  # on one fixed-point step, which moves about half-way


# --- radiometry (shared with the synthetic camera) -------------------------------------------


def radiance_relative(temperature_c: npt.ArrayLike, wavelength_um: float | None) -> FloatArray:
    """Black-body radiance up to a constant factor: Planck at one wavelength, or T^4 (None).

    Only ratios of radiances matter to blur and emissivity, so the constant prefactor is
    dropped: L = 1 / (exp(c2 / (lambda T)) - 1), or (T / 1000 K)^4 band-integrated.
    """
    t_k = np.asarray(temperature_c, dtype=np.float64) + KELVIN_OFFSET
    if wavelength_um is None:
        return np.asarray((t_k / 1000.0) ** 4)
    return np.asarray(1.0 / np.expm1(SECOND_RADIATION_CONSTANT_UM_K / (wavelength_um * t_k)))


def temperature_from_radiance(radiance: npt.ArrayLike, wavelength_um: float | None) -> FloatArray:
    """Inverse of ``radiance_relative`` (temperature in C); non-positive radiance reads 0 K."""
    lum = np.maximum(np.asarray(radiance, dtype=np.float64), 1e-300)
    if wavelength_um is None:
        return np.asarray(1000.0 * lum**0.25 - KELVIN_OFFSET)
    return np.asarray(
        SECOND_RADIATION_CONSTANT_UM_K / (wavelength_um * np.log1p(1.0 / lum)) - KELVIN_OFFSET
    )


# --- the contour's sampling rule (shared with the plant) -------------------------------------


def _first_crossing(key: FloatArray, targets: FloatArray, start: IntArray,
                    stop: IntArray) -> FloatArray:
    """Fractional polyline index where ``key`` first rises to each target, walking along each
    row from ``start`` to ``stop`` (inclusive). Batched: key (B, n), targets (B, m).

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
    """Where the 32 contour points lie on an axisymmetric outline: fractional indices (32,),
    or (B, 32) for a batch of outlines (B, n).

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
    ``plane_tolerance`` is relative to the height.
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
    """(r, z, value) at the 32 contour points of an outline (``contour_sample_indices``),
    ``values`` (e.g. the surface temperature) interpolated linearly along the outline.
    Batched like ``contour_sample_indices``: (n,) -> (32,), (B, n) -> (B, 32)."""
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
    """The surface outline (r_mm, z_mm, temperature_c), each (B, 31), of (B, 6, 21, 11) states
    on the 21 x 11 node grid (initial uniform grid plus the displacement channels): the outer
    column bottom to top, then the top row from the rim to the axis (corner once)."""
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
    """(B, 32) contours a camera would see on (B, 6, 21, 11) states: the controller's rollouts
    feed these into the next prediction, as the soft sensor is trained on observed contours."""
    return resample_contour(*outline_of_states(states, billet_radius_mm, billet_height_mm),
                            plane_tolerance=STATE_PLANE_TOLERANCE)[2]


# --- settings and results --------------------------------------------------------------------


class ContourExtractionError(ValueError):
    """The image cannot give a contour; the message says why."""


@dataclass(frozen=True)
class ContourExtractionSettings:
    """What one configures for a camera in the press cell.

    Attributes:
        elevation_deg: viewing direction above horizontal, in (0, 90).
        threshold_c: pixels above this are workpiece: above the background and the dies,
            below the coldest surface point (a die above it merges with the part).
        wavelength_um: the camera's effective wavelength, used to place silhouette edges at
            half radiance; None = band-integrated (T^4).
        edge_margin_px: how far from the silhouette (and from the rim crease) samples must stay
            to be free of the optics blur: about 3 PSF sigmas (3 px for a 1 px PSF).
        lateral_half_angle_deg: half the azimuth range averaged on the lateral surface around
            the front meridian (grazing views beyond it are foreshortened).
        extrapolation_window_px: least length of the clean profile used to extrapolate
            blurred points (at least the gap it bridges), px of height on the lateral surface
            and of image distance from the rim on the top face.
        extrapolation_degree: polynomial degree of that extrapolation.
        min_workpiece_px: smaller segmented components are rejected.
        max_invalid_fraction: largest tolerated fraction of NaN/inf pixels (dead pixels); such
            pixels are treated as background and the holes they leave in the part are filled.
            0 = any non-finite pixel is an error.
        px_per_mm: optional image scale, only to report sizes in mm.
    """

    elevation_deg: float = 30.0
    threshold_c: float = 500.0
    wavelength_um: float | None = 3.9
    edge_margin_px: float = 3.0
    lateral_half_angle_deg: float = 45.0
    extrapolation_window_px: float = 5.0
    extrapolation_degree: int = 2
    min_workpiece_px: int = 200
    max_invalid_fraction: float = 0.0
    px_per_mm: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.elevation_deg < 90.0:
            raise ValueError(f"elevation_deg must be in (0, 90), got {self.elevation_deg}")
        if self.edge_margin_px < 0.0 or self.extrapolation_window_px <= 0.0:
            raise ValueError("edge_margin_px must be >= 0 and extrapolation_window_px > 0")
        if not 0.0 < self.lateral_half_angle_deg < 90.0:
            raise ValueError("lateral_half_angle_deg must be in (0, 90)")
        if self.extrapolation_degree not in (0, 1, 2):
            raise ValueError("extrapolation_degree must be 0, 1 or 2")
        if not 0.0 <= self.max_invalid_fraction < 1.0:
            raise ValueError("max_invalid_fraction must be in [0, 1)")


@dataclass(frozen=True)
class ContourQuality:
    """How the contour was obtained, for diagnostics and plausibility checks.

    Image coordinates are (row, column) of the full frame, pixel centres at integers; sizes in
    px (and mm when the settings give a scale). ``samples`` and ``extrapolated`` follow the 32
    contour points. ``elevation_check_deg`` is the elevation the top face's curvature suggests
    (one fixed-point step of ``estimate_elevation_deg``), NaN on a part whose top face is
    narrower than the part below it (a barrel hides the top face's rim radius, so the
    elevation is calibrated on an undeformed billet); ``ok`` is False, with the reason in
    ``message``, when it disagrees with the settings or the silhouette is not symmetric.
    """

    ok: bool
    message: str
    workpiece_px: int
    invalid_px: int
    background_c: float
    axis_col: float
    bottom_row: float
    top_row: float
    height_px: float
    bottom_radius_px: float
    top_radius_px: float
    max_radius_px: float
    samples: IntArray
    extrapolated: BoolArray
    elevation_check_deg: float
    height_mm: float | None = None
    top_radius_mm: float | None = None


# The silhouette model (``_SilhouetteModel``); tuned on plant states s0..s3 (docs/ir_camera.md).
_PROFILE_SLICES = 161  # slices of the model solid, bottom face to top face
_KNOT_SPACING_PX = 3.0  # of the profile spline over image height, in the middle
_END_KNOT_SPACING_PX = 1.0  # near the first guesses of the faces, where barrels turn sharply
_KNOT_MARGIN_PX = 5.0  # the spline reaches this far beyond the first guesses of the faces
_SMOOTHING_STAGES_PX = (3.0, 0.3)  # weights of its coefficients' second differences
_HIDDEN_WEIGHT_PX = 10.0  # penalty on slopes steeper than the view (per unit of R' tan)
_MAX_TILT = 0.95  # |R' tan(el)| beyond which a slice has no outline point
_MAX_EVALUATIONS = 40  # per Levenberg-Marquardt stage
_STRAIGHT_SIDE_WIDTH = 0.98  # of the widest row: rows of a straight side
_STRAIGHT_SIDE_FRACTION = 0.5  # of the silhouette's height: a cylinder (the elevation check)


@dataclass(frozen=True)
class _Geometry:
    axis_col: float  # crop coordinates
    v0: float  # Y (= -row) of the bottom face centre
    height: float  # H, px of world length
    profile_r: FloatArray  # R at _PROFILE_SLICES heights xi = z / H equally spaced in [0, 1]
    top_apex: float  # Y of the highest silhouette point on the axis
    bottom_apex: float  # Y of the lowest silhouette point on the axis
    r_top_apex: float  # radius from the curvature of the top silhouette, aspect sin(el)
    r_top_side: float  # the top face's radius from the side silhouette; NaN if it is hidden
    asymmetry_px: float  # rms of the row mid-points about the axis

    def radius(self, xi: FloatArray) -> FloatArray:
        grid = np.linspace(0.0, 1.0, self.profile_r.size)
        return np.asarray(np.interp(xi, grid, self.profile_r))

    @property
    def r_top(self) -> float:
        return float(self.profile_r[-1])

    @property
    def r_bottom(self) -> float:
        return float(self.profile_r[0])

    @property
    def r_max(self) -> float:
        return float(self.profile_r.max())


# --- pipeline --------------------------------------------------------------------------------


def _validated_image(
    image: object, s: ContourExtractionSettings
) -> tuple[npt.NDArray[np.floating], BoolArray | None, int]:
    """The pixels (float32 or float64, not copied), which of them are finite (None: all) and
    how many are not. Only the part's window is converted to float64 later (``_window``)."""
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
    """The pixels of a window as float64, non-finite ones at -inf (below any threshold:
    background)."""
    img = pixels[win].astype(np.float64)
    if finite is not None:
        img[~finite[win]] = -np.inf
    return img


def _segment(pixels: npt.NDArray[np.floating], finite: BoolArray | None,
             s: ContourExtractionSettings) -> tuple[BoolArray, int, int]:
    """The workpiece: the largest connected region of finite pixels above the threshold, as a
    mask over its bounding box, and the box's first row and column in the image. Labelled
    within the bounding box of all such pixels only (the same regions, a smaller array)."""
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
    """The part's mask (its bounding box at top, left) in a window of the given shape whose
    first pixel is (r0, c0)."""
    out = np.zeros(shape, dtype=bool)
    out[top - r0:top - r0 + part.shape[0], left - c0:left - c0 + part.shape[1]] = part
    return out


def _fill_holes(mask: BoolArray) -> BoolArray:
    """``scipy.ndimage.binary_fill_holes`` (holes: background not 4-connected to the border),
    by labelling the background once instead of dilating from the border: twice as fast."""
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
    columns."""
    n_r, n_c = img.shape
    rows = _first_edges(np.concatenate([img, img[:, ::-1]]),
                        np.concatenate([mask, mask[:, ::-1]]), lam)
    cols = _first_edges(np.concatenate([img.T, img.T[:, ::-1]]),
                        np.concatenate([mask.T, mask.T[:, ::-1]]), lam)
    return rows[:n_r], (n_c - 1) - rows[n_r:], cols[:n_c], (n_r - 1) - cols[n_c:]


def _fit_apex(d: FloatArray, y: FloatArray, sin_el: float, frac: float, r_guess: float,
              what: str) -> tuple[float, float]:
    """Fit (y - yc)^2 = sin^2 (R^2 - d^2) near d = 0; returns (apex height yc -+ s R, R)."""
    r_est = r_guess
    apex = np.nan
    for _ in range(3):
        use = np.isfinite(y) & (np.abs(d) <= frac * r_est)
        if use.sum() < 5:
            raise ContourExtractionError(f"cannot fit the {what} of the silhouette: only "
                                         f"{int(use.sum())} edge columns near the axis")
        a = np.stack([y[use], np.ones(int(use.sum()))], axis=1)
        rhs = y[use] ** 2 + (sin_el * d[use]) ** 2
        (c1, c0), *_ = np.linalg.lstsq(a, rhs, rcond=None)
        yc = 0.5 * c1
        r2 = (c0 + yc * yc) / sin_el**2
        if not np.isfinite(r2) or r2 <= 0.0:
            raise ContourExtractionError(f"cannot fit the {what} of the silhouette (no ellipse)")
        r_est = float(np.sqrt(r2))
        side = 1.0 if np.nanmedian(y[use]) > yc else -1.0
        apex = float(yc + side * sin_el * r_est)
    return apex, r_est


def _spline_pieces(knots: FloatArray) -> FloatArray:
    """Per knot interval of a cubic B-spline, the 4 basis functions that are non-zero there, as
    cubics in s = (y - t_mu) / (t_mu+1 - t_mu): (n_intervals, 4 functions, 4 powers); interval
    mu = 3, 4, ... carries functions mu - 3 .. mu. Sampled at 4 interior points of each interval
    (one scipy call for all) and solved for the cubics: exact, and well conditioned for s in
    [0, 1]. Evaluating these pieces is much cheaper than a BSpline call per residual."""
    n_coef = knots.size - 4
    mu = np.arange(3, n_coef)
    s = np.array([0.125, 0.375, 0.625, 0.875])
    y = knots[mu, None] + (knots[mu + 1] - knots[mu])[:, None] * s[None, :]
    design = interpolate.BSpline(knots, np.eye(n_coef), 3)(y.ravel()).reshape(mu.size, 4, n_coef)
    functions = (mu[:, None] - 3 + np.arange(4))[:, None, :]  # (interval, 1, function)
    values = np.take_along_axis(design, functions, axis=2)  # (interval, point, function)
    vander = s[:, None] ** np.arange(4)[None, :]  # (point, power)
    return np.asarray(np.linalg.solve(vander[None], values).transpose(0, 2, 1))


def _horner(c: FloatArray, s: FloatArray) -> FloatArray:
    """Cubics with coefficients c[..., power] at s (broadcast against c[..., 0])."""
    return ((c[..., 3] * s + c[..., 2]) * s + c[..., 1]) * s + c[..., 0]


def _horner_slope(c: FloatArray, s: FloatArray) -> FloatArray:
    """Derivatives in s of the cubics ``_horner`` evaluates."""
    return (3.0 * c[..., 3] * s + 2.0 * c[..., 2]) * s + c[..., 1]


@dataclass(slots=True)
class _ModelState:
    """The silhouette model evaluated at one parameter vector: its residuals and what the normal
    equations need there (``_SilhouetteModel.evaluate``)."""

    p: FloatArray
    residuals: FloatArray
    yc: FloatArray  # centre Y of every slice
    radius: FloatArray  # its radius R
    slope: FloatArray  # and dR/dY
    interval: IntArray  # its spline knot interval
    s: FloatArray  # and position there, in [0, 1]
    row_slice: IntArray  # the widest slice of every row (0 where none reaches it)
    width: FloatArray  # the half-width there
    cap_slices: tuple[IntArray, IntArray]  # the top (bottom) slice of every column (0: none)


class _SilhouetteModel:
    """Least-squares fit of a solid of revolution to the measured silhouette.

    The orthographic projection of a solid of revolution is the union of its slices' ellipses
    (centre z cos above the bottom centre v0, semi-axes R and R sin), so its outline is their
    envelope: per row the widest slice, per column the highest (top) or lowest (bottom) one.
    Parameters: v0, the top face centre v0 + H cos, and a cubic B-spline R(Y) over image
    height, reaching beyond both faces: moving a face then cuts the same profile elsewhere
    instead of stretching it, which keeps the fit out of the local minima where a barrel's
    steep ends are cut short. Rows are fitted where the outline is steeper than 45 degrees and
    columns where it is flatter, so every residual is close to a normal distance; the
    envelope theorem gives the Jacobian (only the slice that makes an edge moves it).
    Penalties: smoothness, and slopes steeper than the view (|R' tan| > _MAX_TILT), which
    the silhouette cannot see and which would otherwise let a face hide inside it.

    How it is computed (the fit is most of an extraction's time; all exact, so the residuals
    are those of a dense formulation up to rounding):
    * The spline is evaluated from per-interval cubics (``_spline_pieces``), not by a BSpline
      call per evaluation.
    * Widest slice per row: the maximum of w^2 = R^2 - ((Y - yc) / sin)^2, which orders the
      slices like the half-width w and needs no square root per slice.
    * Highest (lowest) slice per column: a slice is lower than any slice above (below) it that
      is at least as wide, at every column, so only the slices wider than all those above
      (below) them are searched: about half the slices on a barrel, a few on a cylinder.
    * Every data row of the Jacobian has 6 non-zeros (v0, the top face and the 4 spline
      coefficients of its slice), so the Jacobian is never formed: ``normal_equations``
      accumulates J^T J and J^T r from them for ``_levenberg_marquardt``.
    """

    def __init__(self, y_rows: FloatArray, w_rows: FloatArray, d_top: FloatArray,
                 y_top: FloatArray, d_bottom: FloatArray, y_bottom: FloatArray,
                 se: float, y_range: tuple[float, float]) -> None:
        self.se = se
        self.y_rows, self.w_rows = y_rows, w_rows
        # Per cap: squared column offsets from the axis, measured edges, up (+1) or down (-1).
        self.caps = ((d_top**2, y_top, 1.0), (d_bottom**2, y_bottom, -1.0))
        self.xi = np.linspace(0.0, 1.0, _PROFILE_SLICES)
        self.dyc_dp = np.stack([1.0 - self.xi, self.xi], axis=1)  # slice centre by (v0, y_top)
        lo, hi = y_range
        # dense knots near the first guesses of the faces, where barrels turn sharply
        m = _KNOT_MARGIN_PX
        ends = np.concatenate([np.arange(lo, lo + 2.0 * m, _END_KNOT_SPACING_PX),
                               np.arange(hi, hi - 2.0 * m, -_END_KNOT_SPACING_PX)])
        n_span = max(int(np.ceil((hi - lo - 4.0 * m) / _KNOT_SPACING_PX)), 1)
        middle = np.linspace(lo + 2.0 * m, hi - 2.0 * m, n_span + 1)
        inner = np.unique(np.concatenate([ends, middle, [lo, hi]]))
        inner = inner[(inner >= lo) & (inner <= hi)]
        knots = np.concatenate([np.full(3, lo), inner, np.full(3, hi)])
        self.n_coef = knots.size - 4
        self.pieces = _spline_pieces(knots)  # (interval, function, power)
        self.breaks = knots[4:self.n_coef]  # between the intervals
        self.starts = knots[3:self.n_coef]
        self.inv_width = 1.0 / (knots[4:self.n_coef + 1] - self.starts)
        self.windows = np.arange(inner.size - 1)[:, None] + np.arange(4)  # coefficients
        # Per interval and basis function: the cubic of the value and of the slope in Y.
        slope = np.zeros_like(self.pieces)
        slope[:, :, :3] = self.pieces[:, :, 1:] * np.arange(1.0, 4.0)
        slope *= self.inv_width[:, None, None]
        # (interval, kind and power, function): times the 4 coefficients, the two cubics.
        self.profile_pieces = np.ascontiguousarray(
            np.stack([self.pieces, slope], axis=2).transpose(0, 2, 3, 1).reshape(-1, 8, 4))
        self.y_rows_scaled = y_rows / se
        self.row_index = np.arange(y_rows.size)
        self.ones = np.ones(max(d_top.size, d_bottom.size))
        self.cap_columns = np.arange(self.ones.size)  # row indices into a cap's columns
        self.caps_se_d2 = (se**2 * d_top**2, se**2 * d_bottom**2)
        four = np.arange(4)
        self.pair_offsets = (four[:, None] * self.n_coef + four[None, :]).ravel()  # in J^T J
        self.face_offsets = np.array([[0], [self.n_coef]])  # rows v0, y_top of J^T J
        self.y_range = (lo, hi)
        self.n_data = y_rows.size + d_top.size + d_bottom.size
        self._state: _ModelState | None = None
        self.set_smoothing(_SMOOTHING_STAGES_PX[-1])

    def set_smoothing(self, weight_px: float) -> None:
        """The smoothness penalty: weight times the coefficients' second differences."""
        self.smoothing = weight_px
        eye = np.eye(self.n_coef)
        diff2 = weight_px * (eye[2:] - 2.0 * eye[1:-1] + eye[:-2])
        self.smoothing_normal = diff2.T @ diff2  # its constant block of J^T J
        self._state = None

    def _locate(self, p: FloatArray) -> tuple[FloatArray, IntArray, FloatArray]:
        """Centres Y of the slices, their spline intervals and positions s in them."""
        yc = p[0] + self.xi * (p[1] - p[0])
        y = np.minimum(np.maximum(yc, self.y_range[0]), self.y_range[1])
        interval = np.searchsorted(self.breaks, y, side="right")
        return yc, interval, (y - self.starts[interval]) * self.inv_width[interval]

    def slices(self, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centres Y, radii R and slopes dR/dY of the slices."""
        yc, interval, s = self._locate(p)
        return (yc, *self._radius(p, interval, s))

    def _radius(self, p: FloatArray, interval: IntArray,
                s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """R and dR/dY at the slices: the cubics of R and of its slope on every interval
        (``profile_pieces``), evaluated together."""
        cubics = (self.profile_pieces @ p[2:][self.windows][:, :, None]).reshape(-1, 2, 4)
        both = _horner(cubics[interval], s[:, None])
        return np.maximum(both[:, 0], 1e-6), both[:, 1]

    def evaluate(self, p: FloatArray) -> _ModelState:
        """Residuals at p and what the normal equations need there. Kept for the next call:
        the solver asks for the normal equations where it last evaluated the residuals (and
        only there, so the Jacobian's factors wait for ``normal_equations``)."""
        if self._state is not None and self._state.p.tobytes() == p.tobytes():  # same bits
            return self._state
        yc, interval, s = self._locate(p)
        radius, slope = self._radius(p, interval, s)
        r2 = radius * radius
        # Rows: the widest slice, by w^2 = R^2 - ((Y - yc) / sin)^2; none reaches the row:
        # width 0, slice 0.
        w2 = self.y_rows_scaled[:, None] - yc / self.se
        np.square(w2, out=w2)
        np.subtract(r2, w2, out=w2)
        k = w2.argmax(axis=1)
        w2 = w2[self.row_index, k]
        k[w2 <= 0.0] = 0
        w = np.sqrt(np.maximum(w2, 0.0))
        out = [w - self.w_rows]
        slices = []
        se_r2 = self.se**2 * r2
        for (_, y_edge, side), se_d2 in zip(self.caps, self.caps_se_d2, strict=True):
            edge, kc = self._cap(yc, radius, se_r2, se_d2, side)
            out.append(np.where(kc >= 0, edge - y_edge, -side * 10.0))
            kc[kc < 0] = 0
            slices.append(kc)
        coef = p[2:]
        out.append(self.smoothing * (coef[2:] - 2.0 * coef[1:-1] + coef[:-2]))
        # dR/dz tan = dR/dY cos tan = dR/dY sin
        out.append(_HIDDEN_WEIGHT_PX * np.maximum(np.abs(slope * self.se) - _MAX_TILT, 0.0))
        self._state = _ModelState(p=p.copy(), residuals=np.concatenate(out), yc=yc,
                                  radius=radius, slope=slope, interval=interval, s=s,
                                  row_slice=k, width=w, cap_slices=(slices[0], slices[1]))
        return self._state

    def _cap(self, yc: FloatArray, radius: FloatArray, se_r2: FloatArray, se_d2: FloatArray,
             side: float) -> tuple[FloatArray, IntArray]:
        """Silhouette above (side = +1) or below (-1) the columns at offsets d from the axis:
        the extreme of yc +- sqrt(sin^2 R^2 - sin^2 d^2) over the slices wider than |d| (given
        sin^2 R^2 and sin^2 d^2). Returns the edge and its slice, -1 where none is that wide.

        A slice is dominated, at every column, by any slice above it (for the top; below it
        for the bottom) that is at least as wide; only the others are searched."""
        order = radius if side > 0 else radius[::-1]
        wider_after = np.maximum.accumulate(order[::-1])[-2::-1]  # widest after each slice
        keep = np.empty(order.size, dtype=bool)
        np.greater(order[:-1], wider_after, out=keep[:-1])
        keep[-1] = True
        cand = np.flatnonzero(keep if side > 0 else keep[::-1])
        q2 = se_r2[cand] - se_d2[:, None]
        valid = q2 >= 0.0
        np.maximum(q2, 0.0, out=q2)
        np.sqrt(q2, out=q2)
        q2 += side * yc[cand]
        q2[~valid] = -np.inf
        j = q2.argmax(axis=1)
        rows = self.cap_columns[:se_d2.size]
        return side * q2[rows, j], np.where(valid[rows, j], cand[j], -1)

    def residuals(self, p: FloatArray) -> FloatArray:
        """Silhouette residuals (rows, top columns, bottom columns, px), then the penalties."""
        return self.evaluate(p).residuals

    def normal_equations(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        """J^T J and J^T r at p, from the non-zeros of J, summed per slice.

        Data row i (slice k) is b_i dyc_k/dp + a_i dR_k/dp with dyc_k = (1 - xi_k, xi_k, 0)
        and dR_k = (slope_k (1 - xi_k), slope_k xi_k, basis_k), so it is e_i t_k on (v0, y_top)
        with t_k = (1 - xi_k, xi_k) and e_i = b_i + a_i slope_k, and a_i basis_k on the 4
        coefficients of slice k. Its products only need the sums over each slice's rows of
        e^2, e a, a^2, e r and a r. The hidden-slope penalty's active rows are
        sign 10 sin dbasis_k/dY; the smoothness penalty's block is constant."""
        st = self.evaluate(p)
        n, se = self.n_coef, self.se
        r = st.residuals
        # Per data row: its slice k, b (on dyc) and a (on dR), by the envelope theorem.
        k_row = st.row_slice
        wk = np.maximum(st.width, 1e-3)
        ks, bs = [k_row], [(self.y_rows - st.yc[k_row]) / (se * se * wk)]
        as_ = [st.radius[k_row] / wk]
        for (d2, _, side), kc in zip(self.caps, st.cap_slices, strict=True):
            ks.append(kc)
            bs.append(self.ones[:d2.size])
            as_.append(side * se * st.radius[kc]
                       / np.sqrt(np.maximum(st.radius[kc] ** 2 - d2, 1e-2)))
        k, a = np.concatenate(ks), np.concatenate(as_)
        e = np.concatenate(bs) + a * st.slope[k]
        r_data = r[:self.n_data]
        ee, ea, aa, er, ar = (np.bincount(k, w, minlength=self.xi.size)
                              for w in (e * e, e * a, a * a, e * r_data, a * r_data))
        basis = _horner(self.pieces[st.interval], st.s[:, None])  # (slice, 4)
        first, t = st.interval, self.dyc_dp
        hidden = r[self.n_data + n - 2:]
        active = np.flatnonzero(hidden > 0.0)
        if active.size:  # rows of their own, on the coefficients only
            sign = np.sign(st.slope[active]) * _HIDDEN_WEIGHT_PX * self.se
            dbasis = _horner_slope(self.pieces[st.interval[active]], st.s[active, None])
            dbasis *= (sign * self.inv_width[first[active]])[:, None]
            zero, one = np.zeros(active.size), np.ones(active.size)
            basis = np.concatenate([basis, dbasis])
            first = np.concatenate([first, first[active]])
            t = np.concatenate([t, np.zeros((active.size, 2))])
            ee, ea, er = (np.concatenate([v, zero]) for v in (ee, ea, er))
            aa = np.concatenate([aa, one])
            ar = np.concatenate([ar, hidden[active]])
        idx = first[:, None] + np.arange(4)  # coefficient of every basis value
        jtj = np.empty((n + 2, n + 2))
        jtj[:2, :2] = (t * ee[:, None]).T @ t
        cross = (t * ea[:, None])[:, :, None] * basis[:, None, :]  # (slice, face, coefficient)
        jtj[:2, 2:] = np.bincount((idx[:, None, :] + self.face_offsets).ravel(), cross.ravel(),
                                  minlength=2 * n).reshape(2, n)
        jtj[2:, :2] = jtj[:2, 2:].T
        pairs = (first * (n + 1))[:, None] + self.pair_offsets
        outer = (aa[:, None] * basis)[:, :, None] * basis[:, None, :]
        jtj[2:, 2:] = np.bincount(pairs.ravel(), outer.ravel(), minlength=n * n).reshape(n, n)
        jtj[2:, 2:] += self.smoothing_normal
        jtr = np.empty(n + 2)
        jtr[:2] = er @ t
        jtr[2:] = np.bincount(idx.ravel(), (ar[:, None] * basis).ravel(), minlength=n)
        jtr[2:] += self.smoothing_normal @ p[2:]
        return jtj, jtr


def _cholesky(a: FloatArray) -> FloatArray | None:
    """Lower Cholesky factor of a symmetric positive definite matrix; None if it is not."""
    low, info = linalg.lapack.dpotrf(a, lower=1)
    return low if info == 0 else None


class _LMSubproblem:
    """The Levenberg-Marquardt step for one Jacobian and scaling (MINPACK ``lmpar``, on the
    normal equations): x = (J^T J + par D^2)^-1 J^T r; the step is -x. The Gauss-Newton step
    (par = 0) and the bounds' ingredients do not depend on the step bound, so they are
    computed once and reused by the retries after a rejected step."""

    def __init__(self, jtj: FloatArray, jtr: FloatArray, diag: FloatArray) -> None:
        lapack = linalg.lapack
        self.jtj, self.jtr, self.diag = jtj, jtr, diag
        self.d2 = diag * diag
        low = _cholesky(jtj)
        if low is not None:
            self.x_gn = lapack.dpotrs(low, jtr, lower=1)[0]
        else:  # J is rank deficient: the minimum-norm Gauss-Newton step
            self.x_gn = np.linalg.lstsq(jtj, jtr, rcond=None)[0]
        dx = diag * self.x_gn
        self.dxnorm_gn = float(np.sqrt(dx @ dx))
        self.w2_gn = 0.0  # |L^-1 D (D x) / |D x||^2 for the lower bound (0: none)
        if low is not None and self.dxnorm_gn > 0.0:
            w = lapack.dtrtrs(low, diag * dx / self.dxnorm_gn, lower=1)[0]
            self.w2_gn = float(w @ w)
        scaled_gradient = jtr / diag
        self.gnorm = float(np.sqrt(scaled_gradient @ scaled_gradient))

    def step(self, delta: float, par: float) -> tuple[FloatArray, float]:
        """The step and par for the bound delta, starting from the previous par: par = 0 if
        the Gauss-Newton step stays within 1.1 delta in the scaled norm |D x|, else par such
        that |D x| is within 10 % of delta (at most 10 iterations of MINPACK's safeguarded
        Newton iteration on par)."""
        lapack = linalg.lapack
        dwarf = np.finfo(float).tiny
        diag, jtj, jtr = self.diag, self.jtj, self.jtr
        fp = self.dxnorm_gn - delta
        if fp <= 0.1 * delta:
            return -self.x_gn, 0.0
        parl = fp / delta / self.w2_gn if self.w2_gn > 0.0 else 0.0  # lower bound
        paru = self.gnorm / delta  # upper bound
        if paru == 0.0:
            paru = dwarf / min(delta, 0.1)
        par = min(max(par, parl), paru)
        if par == 0.0:
            par = self.gnorm / self.dxnorm_gn
        diagonal = np.arange(diag.size)
        x = self.x_gn
        for iteration in range(1, 11):
            if par == 0.0:
                par = max(dwarf, 0.001 * paru)
            damped = jtj.copy()
            damped[diagonal, diagonal] += par * self.d2
            low = _cholesky(damped)
            if low is None:  # not positive definite in floating point: solve it directly
                x = np.linalg.solve(damped, jtr)
            else:
                x = lapack.dpotrs(low, jtr, lower=1)[0]
            dx = diag * x
            dxnorm = float(np.sqrt(dx @ dx))
            previous, fp = fp, dxnorm - delta
            if (abs(fp) <= 0.1 * delta or (parl == 0.0 and fp <= previous < 0.0)
                    or iteration == 10 or low is None):
                break
            w = lapack.dtrtrs(low, diag * dx / dxnorm, lower=1)[0]
            correction = fp / delta / float(w @ w)
            if fp > 0.0:
                parl = max(parl, par)
            elif fp < 0.0:
                paru = min(paru, par)
            par = max(parl, par + correction)
        return -x, par


def _levenberg_marquardt(model: _SilhouetteModel, x0: FloatArray, max_nfev: int,
                         tol: float = 1e-8) -> FloatArray:
    """Minimise |r(p)|^2 from x0: MINPACK's ``lmder``, which ``scipy.optimize.least_squares``
    runs for method="lm", x_scale="jac" and ftol = xtol = gtol = tol, step for step, but on the
    normal equations from ``model.normal_equations`` instead of a QR factorisation of the
    dense Jacobian. The same scaling (the Jacobian's column norms, never decreasing), initial
    step bound (100 |D x0|), step acceptance, updates of the bound and of par, the same
    stopping tests, and at most ``max_nfev`` residual evaluations.

    The step for step matters: the silhouette's envelope has a kink wherever the widest slice
    changes, which shrinks the step bound, and many fits stop there or at ``max_nfev``. Where
    they stop depends on the path, so another solver (or a different start) would give other
    contours, not just the same minimum faster.
    """
    eps = np.finfo(float).eps
    x = np.array(x0, dtype=np.float64)
    f = model.residuals(x)
    fnorm = float(np.sqrt(f @ f))
    nfev = 1
    par = 0.0
    first = True
    diag = np.ones_like(x)
    delta = xnorm = 0.0
    while True:
        jtj, jtr = model.normal_equations(x)
        col_norms = np.sqrt(np.maximum(np.diag(jtj), 0.0))
        if first:
            diag = np.where(col_norms == 0.0, 1.0, col_norms)
            xnorm = float(np.linalg.norm(diag * x))
            delta = 100.0 * xnorm if xnorm != 0.0 else 100.0
        gnorm = 0.0
        nonzero = col_norms != 0.0
        if fnorm != 0.0 and nonzero.any():
            gnorm = float(np.max(np.abs(jtr[nonzero]) / col_norms[nonzero])) / fnorm
        if gnorm <= tol:
            return x
        diag = np.maximum(diag, col_norms)
        subproblem = _LMSubproblem(jtj, jtr, diag)
        while True:  # until a step is accepted (or a test stops the fit)
            step, par = subproblem.step(delta, par)
            trial = x + step
            scaled_step = diag * step
            pnorm = float(np.sqrt(scaled_step @ scaled_step))
            if first:
                delta = min(delta, pnorm)
            f = model.residuals(trial)
            fnorm1 = float(np.sqrt(f @ f))
            nfev += 1
            actred = 1.0 - (fnorm1 / fnorm) ** 2 if 0.1 * fnorm1 < fnorm else -1.0
            temp1 = np.sqrt(max(float(step @ jtj @ step), 0.0)) / fnorm
            temp2 = float(np.sqrt(par)) * pnorm / fnorm
            prered = temp1**2 + temp2**2 / 0.5
            dirder = -(temp1**2 + temp2**2)
            ratio = actred / prered if prered != 0.0 else 0.0
            if ratio <= 0.25:
                temp = 0.5 if actred >= 0.0 else 0.5 * dirder / (dirder + 0.5 * actred)
                if 0.1 * fnorm1 >= fnorm or temp < 0.1:
                    temp = 0.1
                delta = temp * min(delta, pnorm / 0.1)
                par /= temp
            elif par == 0.0 or ratio >= 0.75:
                delta = pnorm / 0.5
                par *= 0.5
            accepted = ratio >= 1e-4
            if accepted:
                x, fnorm, first = trial, fnorm1, False
                xnorm = float(np.linalg.norm(diag * x))
            small_reduction = abs(actred) <= tol and prered <= tol and 0.5 * ratio <= 1.0
            if small_reduction or delta <= tol * xnorm or nfev >= max_nfev:
                return x
            if ((abs(actred) <= eps and prered <= eps and 0.5 * ratio <= 1.0)
                    or delta <= eps * xnorm or gnorm <= eps):
                return x
            if accepted:
                break


def _fit_geometry(
    left: FloatArray, right: FloatArray, top: FloatArray, bottom: FloatArray,
    s: ContourExtractionSettings,
) -> _Geometry:
    """Axis, bottom position v0, height H and radius profile R(xi) from the silhouette.

    The axis is the median mid-point of the rows. The top and bottom points on the axis are
    fitted with ellipses (they start the fit and report rows), then ``_SilhouetteModel`` fits
    v0, H and R to the whole outline: on a barrel the top and bottom edges come from slices
    inside the height (the bulge hides the die-side ends of the lateral surface), so neither
    the faces' ellipses nor a per-height side correction place the faces right.
    """
    el = np.deg2rad(s.elevation_deg)
    ce, se = np.cos(el), np.sin(el)
    half = 0.5 * (right - left)
    rows_ok = np.isfinite(half) & (half > 0.3 * np.nanmax(half))
    if rows_ok.sum() < 5:
        raise ContourExtractionError("cannot locate the axis: too few silhouette rows")
    axis = float(np.median(0.5 * (left + right)[rows_ok]))
    w_max = float(np.nanmax(half))
    d = np.arange(top.size, dtype=np.float64) - axis
    top_apex, r_top = _fit_apex(d, -top, se, 0.85, 0.6 * w_max, "top face ellipse")
    bottom_apex, r_bot = _fit_apex(d, -bottom, se, 0.6, 0.6 * w_max, "bottom edge")

    y_all = -np.arange(half.size, dtype=np.float64)
    side_rows = np.isfinite(half) & (np.abs(np.gradient(np.nan_to_num(half))) < 1.0)
    cols = {}
    for name, edge in (("top", -top), ("bottom", -bottom)):
        flat = np.isfinite(edge) & (np.abs(np.gradient(np.nan_to_num(edge))) < 1.0)
        cols[name] = flat & (np.abs(d) < w_max - 1.0)
    if side_rows.sum() < 8 or cols["top"].sum() < 5 or cols["bottom"].sum() < 5:
        raise ContourExtractionError("cannot measure the silhouette of the workpiece")
    v0 = bottom_apex + se * r_bot
    y_top = top_apex - se * r_top
    if y_top <= v0:
        raise ContourExtractionError("inconsistent silhouette: top below bottom")
    model = _SilhouetteModel(y_all[side_rows], half[side_rows], d[cols["top"]],
                             -top[cols["top"]], d[cols["bottom"]], -bottom[cols["bottom"]],
                             se, (v0 - _KNOT_MARGIN_PX, y_top + _KNOT_MARGIN_PX))
    x = np.concatenate([[v0, y_top], np.full(model.n_coef, float(np.median(half[side_rows])))])
    for smoothing in _SMOOTHING_STAGES_PX:  # stiff first, then let the data speak
        model.set_smoothing(smoothing)
        x = _levenberg_marquardt(model, x, _MAX_EVALUATIONS)
    _, radius, _ = model.slices(x)
    v0, height = float(x[0]), float((x[1] - x[0]) / ce)
    if height <= 0.0 or not np.all(radius > 1e-3):
        raise ContourExtractionError("inconsistent silhouette: no positive height and radius "
                                     "profile fits it")
    # The elevation check needs the top face's radius independently of the elevation. On a
    # cylinder the side silhouette is straight from cap to cap, at the top face's radius. A
    # barrel hides the top face's rim behind its bulge, and its flexible profile trades the top
    # radius against the elevation: no check then (its widest rows are a band in the middle).
    wide = np.isfinite(half) & (half >= _STRAIGHT_SIDE_WIDTH * w_max)
    extent = top_apex - bottom_apex
    r_side = float("nan")
    if wide.sum() >= _STRAIGHT_SIDE_FRACTION * extent:
        r_side = float(np.median(half[wide]))
    mids = 0.5 * (left + right)[rows_ok]
    return _Geometry(axis_col=axis, v0=v0, height=height, profile_r=radius, top_apex=top_apex,
                     bottom_apex=bottom_apex, r_top_apex=r_top, r_top_side=r_side,
                     asymmetry_px=float(np.sqrt(np.mean((mids - axis) ** 2))))


_RING_CHUNK_SAMPLES = 4096  # per block of rings in ``_ring_means`` (32 kB arrays)


def _ring_means(
    img: FloatArray, clearance: FloatArray, rows: FloatArray, cols: FloatArray, margin: float
) -> tuple[FloatArray, IntArray]:
    """Mean over the clean points of each ring (rows of the arrays) and their count.

    The image and the clearance are interpolated bilinearly, with one set of weights, as
    ``scipy.ndimage.map_coordinates(order=1)`` would (the image extended by its edge values,
    the clearance by 0 outside), at a fraction of its cost. The rings go in blocks of about
    ``_RING_CHUNK_SAMPLES`` samples: temporaries that large or larger are returned to the
    operating system when freed, and faulting them in again dominated the cost."""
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
    the noise of a far extrapolation grows with the gap, not with its square."""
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
    """The 32 contour points on the measured outline (``contour_sample_indices``): relative
    heights xi = z / H of the 21 lateral points and radii (px) of the 11 top-face points."""
    xi = np.linspace(0.0, 1.0, 4 * N_ROWS + 1)
    rho = np.linspace(geo.r_top, 0.0, 4 * N_COLS + 1)[1:]
    r_nodes, z_nodes, _ = resample_contour(np.concatenate([geo.radius(xi), rho]),
                                           np.concatenate([xi, np.ones(rho.size)]),
                                           np.zeros(xi.size + rho.size))
    return z_nodes[:N_ROWS], r_nodes[N_ROWS:]


def _reach(dist: FloatArray, clean: BoolArray, s: ContourExtractionSettings) -> float:
    """How far from the end (dist = 0) ``_extrapolate`` may use clean samples for targets at
    dist >= 0: the first clean one d0, plus the window or the gap (at most d0). Inf if none."""
    if not clean.any():
        return float("inf")
    d0 = float(dist[clean].min())
    return d0 + max(s.extrapolation_window_px, d0)


def _lateral_values(
    sm: _Sampler, xi_nodes: FloatArray, s: ContourExtractionSettings
) -> tuple[FloatArray, IntArray, BoolArray, float]:
    """Lateral values at heights xi_nodes H, their sample counts, the extrapolated mask, the
    corner from below.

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
    """Top-face values at radii rho_nodes (rim to axis), counts, extrapolated mask, the corner
    from inside."""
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


def extract_contour(
    image: npt.NDArray[np.floating], settings: ContourExtractionSettings | None = None
) -> tuple[FloatArray, ContourQuality]:
    """The 32-point contour (C): 21 lateral values bottom to top, 11 top-face values rim to axis.

    Raises ContourExtractionError for wrong type/shape/dtype, empty images, non-finite pixels
    (beyond ``max_invalid_fraction``), no workpiece, a workpiece cut by the border, or a
    silhouette that admits no consistent axisymmetric geometry or leaves points unmeasurable.
    The corner (lateral node 20 = top node 0) is the mean of its two extrapolations.
    """
    s = settings if settings is not None else ContourExtractionSettings()
    pixels, finite, n_bad = _validated_image(image, s)
    part, top_row, left_col = _segment(pixels, finite, s)
    pad = 8
    r0, c0 = max(top_row - pad, 0), max(left_col - pad, 0)
    win = (slice(r0, top_row + part.shape[0] + pad), slice(c0, left_col + part.shape[1] + pad))
    img = _window(pixels, finite, win)
    mask = _fill_holes(_paste(part, top_row, left_col, img.shape, r0, c0))
    lam = s.wavelength_um

    outside = ~ndimage.maximum_filter(mask, size=7)
    finite_bg = np.isfinite(img) & outside
    background = float(np.median(img[finite_bg])) if finite_bg.any() else s.threshold_c / 2
    img = np.where(np.isfinite(img), img, background)

    left, right, top, bottom = _silhouette(img, mask, lam)
    geo = _fit_geometry(left, right, top, bottom, s)

    # Clearance from the silhouette: distance transform of the part cut at its edge level.
    level = float(_edge_level(np.array(background), np.array(np.median(img[mask])), lam))
    clearance = ndimage.distance_transform_edt(mask & (img >= level)) - 0.5
    sm = _Sampler(img, clearance, geo, s)
    xi_nodes, rho_nodes = _measured_nodes(geo)
    lateral_c, lat_n, lat_x, corner_lat = _lateral_values(sm, xi_nodes, s)
    top_c, top_n, top_x, corner_top = _top_values(sm, rho_nodes, s)
    corners = [c for c in (corner_lat, corner_top) if np.isfinite(c)]
    corner = float(np.mean(corners)) if corners else float("nan")
    lateral_c[-1] = top_c[0] = corner
    contour = np.concatenate([lateral_c, top_c])
    if contour.shape != (N_CONTOUR,) or not np.all(np.isfinite(contour)):
        missing = np.flatnonzero(~np.isfinite(contour)).tolist()
        raise ContourExtractionError(
            f"contour points {missing} could not be measured: the workpiece is too small for "
            f"edge_margin_px = {s.edge_margin_px} (image {geo.height:.0f} px high)"
        )
    extrapolated = np.concatenate([lat_x, top_x])
    extrapolated[N_ROWS - 1] = extrapolated[N_ROWS] = True

    problems = []
    el_check = _elevation_update_deg(geo, s.elevation_deg)
    if abs(el_check - s.elevation_deg) > _ELEVATION_TOLERANCE_DEG:
        problems.append(f"the top face looks like elevation {el_check:.1f} deg, configured "
                        f"{s.elevation_deg:.1f} deg (see estimate_elevation_deg)")
    if geo.asymmetry_px > 1.0:
        problems.append(f"silhouette not mirror-symmetric ({geo.asymmetry_px:.1f} px rms)")
    scale = s.px_per_mm
    return contour, ContourQuality(
        ok=not problems,
        message="; ".join(problems) if problems else "ok",
        workpiece_px=int(mask.sum()),
        invalid_px=n_bad,
        background_c=background,
        axis_col=geo.axis_col + c0,
        bottom_row=-geo.bottom_apex + r0,
        top_row=-geo.top_apex + r0,
        height_px=geo.height,
        bottom_radius_px=geo.r_bottom,
        top_radius_px=geo.r_top,
        max_radius_px=sm.geo.r_max,
        samples=np.concatenate([lat_n, top_n]).astype(np.intp),
        extrapolated=extrapolated,
        elevation_check_deg=el_check,
        height_mm=geo.height / scale if scale else None,
        top_radius_mm=geo.r_top / scale if scale else None,
    )


def _elevation_update_deg(geo: _Geometry, elevation_deg: float) -> float:
    """The top ellipse fitted with aspect sin(el) has radius R sin(el) / sin(el_true); the
    side silhouette gives R itself (independent of el): solve for el_true. NaN where the side
    silhouette does not show the top face's radius (``_fit_geometry``)."""
    if not np.isfinite(geo.r_top_side):
        return float("nan")
    ratio = np.sin(np.deg2rad(elevation_deg)) * geo.r_top_side / geo.r_top_apex
    return float(np.rad2deg(np.arcsin(np.clip(ratio, 0.0, 1.0))))


def estimate_elevation_deg(
    image: npt.NDArray[np.floating],
    settings: ContourExtractionSettings | None = None,
    iterations: int = 8,
) -> float:
    """Camera calibration: the elevation angle that makes the top face's ellipse consistent
    with the side silhouette (flat circular top face assumed). Start from settings. Needs a
    part whose top face is as wide as the part below it (an undeformed billet, s0); raises
    ContourExtractionError on a barrel."""
    s = settings if settings is not None else ContourExtractionSettings()
    pixels, finite, _ = _validated_image(image, s)
    part, top_row, left_col = _segment(pixels, finite, s)
    full = _window(pixels, finite, (slice(None), slice(None)))
    mask_full = _paste(part, top_row, left_col, full.shape, 0, 0)
    mask = _fill_holes(mask_full)
    edges = _silhouette(full, mask, s.wavelength_um)
    el = s.elevation_deg
    for _ in range(iterations):
        geo = _fit_geometry(*edges, replace(s, elevation_deg=el))
        el_new = _elevation_update_deg(geo, el)
        if not np.isfinite(el_new):
            raise ContourExtractionError(
                "the elevation cannot be estimated from this part: its top face is narrower "
                "than the part below it (a barrel), which hides the top face's radius; "
                "calibrate on an undeformed billet")
        if not 1.0 <= el_new <= 89.0:
            raise ContourExtractionError(f"elevation estimate diverged ({el_new:.1f} deg)")
        if abs(el_new - el) < 1e-3:
            return el_new
        el = el_new
    return el
