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

from dataclasses import replace

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from deepforge_ros.ir.geometry import _fit_geometry, _Geometry
from deepforge_ros.ir.settings import (
    ContourExtractionError,
    ContourExtractionSettings,
    ContourQuality,
)
from deepforge_ros.ir.silhouette import (
    _edge_level,
    _fill_holes,
    _paste,
    _segment,
    _silhouette,
    _validated_image,
    _window,
)
from deepforge_ros.ir.temperatures import _lateral_values, _measured_nodes, _Sampler, _top_values
from deepforge_ros.layout import N_CONTOUR, N_ROWS

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]

_ELEVATION_TOLERANCE_DEG = 1.0  # on one fixed-point step, which moves about half-way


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
    """One update of the elevation estimate (deg) from a geometry fitted at ``elevation_deg``.

    The top ellipse fitted with aspect sin(el) has radius R sin(el) / sin(el_true); the side
    silhouette gives R itself (independent of el): solve for el_true. NaN where the side
    silhouette does not show the top face's radius (``_fit_geometry``).
    """
    if not np.isfinite(geo.r_top_side):
        return float("nan")
    ratio = np.sin(np.deg2rad(elevation_deg)) * geo.r_top_side / geo.r_top_apex
    return float(np.rad2deg(np.arcsin(np.clip(ratio, 0.0, 1.0))))


def estimate_elevation_deg(
    image: npt.NDArray[np.floating],
    settings: ContourExtractionSettings | None = None,
    iterations: int = 8,
) -> float:
    """Estimate the camera's elevation angle (deg) from one image: a camera calibration.

    The estimate is the angle that makes the top face's ellipse consistent with the side
    silhouette (flat circular top face assumed). It needs a part whose top face is as wide as
    the part below it (an undeformed billet, s0).

    Args:
        image: one IR frame in °C, float (rows, cols).
        settings: the camera's extraction settings; their elevation is the starting point.
        iterations: most fixed-point updates of the angle.

    Returns:
        The elevation angle in degrees.

    Raises:
        ContourExtractionError: an invalid image, no part in it, a barrel (its top face
            narrower than the part below it) or an estimate that diverges.
    """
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
