"""Synthetic infrared camera: a ``32FC1`` thermal image (C) of the axisymmetric workpiece.

The workpiece is the solid of revolution of a surface profile polyline (the plant's surface,
``surface_polyline``, or the 32 contour nodes of a state), seen from the side at an elevation
angle, so that the lateral surface and the top face (an ellipse) are both visible. What such a
camera can see of the 32-point contour is ``observable_contour`` (docs/ir_camera.md): the
quantity the soft sensor receives, so the one it is trained on. The camera is orthographic
(telecentric): a press camera stands metres away from a 100-200 mm part, where perspective
changes the apparent size by a few per cent at most, and the soft sensor's extraction does not
depend on it.

Radiometry is band-limited: the optics blur the incoming radiance (Planck at one wavelength, or
the band-integrated Stefan-Boltzmann law), and the camera converts the blurred signal back to a
temperature with its *assumed* emissivity, so a wrong emissivity setting biases the reading the
way it does on a real camera (assumed too high -> reads colder). Sensor noise is added in K after
the conversion (an NETD). Coordinates of the profile are in mm: r >= 0 the radius, z the height
above the lower die (z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from deepforge_ros.contour_sampling import resample_contour
from deepforge_ros.layout import (
    BILLET_DIAMETER_MM,
    BILLET_HEIGHT_MM,
    CONTOUR_COLS,
    CONTOUR_ROWS,
    N_COLS,
    N_ROWS,
    STATE_SHAPE,
    TEMPERATURE,
    UX,
    UY,
)
from deepforge_ros.radiometry import radiance_relative, temperature_from_radiance
from sim_plant.material import ThermalProperties
from sim_plant.mesh import Mesh

FloatArray = npt.NDArray[np.float64]
ImageArray = npt.NDArray[np.float32]

_SAMPLES_PER_PX = 1.0  # profile subdivision: linear in image space to well below a pixel


@dataclass(frozen=True)
class CameraSettings:
    """Placement, optics and radiometry of the synthetic IR camera.

    Attributes:
        width_px, height_px: image size (columns, rows).
        elevation_deg: viewing direction above horizontal, in (0, 90).
        px_per_mm: image scale (orthographic: the same everywhere).
        look_at_height_mm: height on the workpiece axis imaged at the image centre.
        axis_offset_px: horizontal offset of the axis from the image centre (+ = right).
        background_c: apparent temperature of the background behind the part.
        surface_emissivity: true emissivity of the part (the material's value by default).
        emissivity_error: assumed minus true emissivity set in the camera (0 = correct).
        reflected_c: temperature of the surroundings reflected by the part.
        wavelength_um: effective wavelength of the band (3.9 um: a flame-filter mid-wave band
            common in hot-forging thermography); None = band-integrated Stefan-Boltzmann.
        blur_sigma_px: Gaussian optics PSF, applied to radiance (0 = none).
        noise_sigma_k: Gaussian sensor noise after conversion (0 = none).
        die_temperature_c: if set, the lower die is drawn below the part as a block at this
            apparent temperature (top face at z = 0, half width and depth die_half_width_mm,
            height die_height_mm); None = background only.
    """

    width_px: int = 320
    height_px: int = 240
    elevation_deg: float = 30.0
    px_per_mm: float = 1.0
    look_at_height_mm: float = 60.0
    axis_offset_px: float = 0.0
    background_c: float = 25.0
    surface_emissivity: float = field(default_factory=lambda: ThermalProperties().emissivity)
    emissivity_error: float = 0.0
    reflected_c: float = 25.0
    wavelength_um: float | None = 3.9
    blur_sigma_px: float = 1.0
    noise_sigma_k: float = 1.0
    die_temperature_c: float | None = None
    die_half_width_mm: float = 150.0
    die_height_mm: float = 100.0

    def __post_init__(self) -> None:
        if self.width_px < 8 or self.height_px < 8:
            raise ValueError(f"image must be at least 8 x 8 px, got {self.height_px} x "
                             f"{self.width_px}")
        if not 0.0 < self.elevation_deg < 90.0:
            raise ValueError(f"elevation_deg must be in (0, 90), got {self.elevation_deg}")
        if self.px_per_mm <= 0.0:
            raise ValueError(f"px_per_mm must be positive, got {self.px_per_mm}")
        if not 0.0 < self.surface_emissivity <= 1.0:
            raise ValueError(f"surface_emissivity must be in (0, 1], got "
                             f"{self.surface_emissivity}")
        if not 0.0 < self.assumed_emissivity <= 1.0:
            raise ValueError(f"assumed emissivity {self.assumed_emissivity} (true + error) "
                             "must be in (0, 1]")
        if self.blur_sigma_px < 0.0 or self.noise_sigma_k < 0.0:
            raise ValueError("blur_sigma_px and noise_sigma_k must be >= 0")

    @property
    def assumed_emissivity(self) -> float:
        """The emissivity the camera is set to."""
        return self.surface_emissivity + self.emissivity_error


def contour_profile_from_state(
    state: npt.NDArray[np.floating],
    billet_radius_mm: float = BILLET_DIAMETER_MM / 2.0,
    billet_height_mm: float = BILLET_HEIGHT_MM,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(r_mm, z_mm, temperature_c) of the 32 contour nodes of a (6, 21, 11) state.

    Node positions are the uniform initial grid of the billet plus the displacement channels.
    """
    state = np.asarray(state, dtype=np.float64)
    if state.shape != STATE_SHAPE:
        raise ValueError(f"state must have shape {STATE_SHAPE}, got {state.shape}")
    r0 = np.linspace(0.0, billet_radius_mm, N_COLS)[CONTOUR_COLS]
    z0 = np.linspace(0.0, billet_height_mm, N_ROWS)[CONTOUR_ROWS]
    r = r0 + state[UX, CONTOUR_ROWS, CONTOUR_COLS]
    z = z0 + state[UY, CONTOUR_ROWS, CONTOUR_COLS]
    return r, z, state[TEMPERATURE, CONTOUR_ROWS, CONTOUR_COLS].copy()


def surface_polyline(
    mesh: Mesh, coords_m: npt.ArrayLike, temperature_c: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The plant's true surface outline (r_mm, z_mm, temperature_c), at every boundary node.

    From the bottom-outer corner up the outer side (``mesh.boundary_nodes('outer')``), then
    across the top (``'top'``, reversed) to the axis; the corner node appears once. The outer
    side of the mesh is material: after upsetting with friction its ends lie folded onto the
    die faces, and the outline keeps them where they are (``observable_contour`` sorts out
    what a camera sees). ``coords_m`` (n_nodes, 2) and ``temperature_c`` (n_nodes,) are a
    plant state's (``PlantState.coords``, ``PlantState.temperature_c``).
    """
    coords = np.asarray(coords_m, dtype=np.float64)
    temp = np.asarray(temperature_c, dtype=np.float64).ravel()
    if coords.shape != (mesh.n_nodes, 2) or temp.shape != (mesh.n_nodes,):
        raise ValueError(f"coords_m must be ({mesh.n_nodes}, 2) and temperature_c "
                         f"({mesh.n_nodes},), got {coords.shape} and {temp.shape}")
    nodes = np.concatenate([mesh.boundary_nodes("outer"), mesh.boundary_nodes("top")[::-1][1:]])
    return coords[nodes, 0] * 1000.0, coords[nodes, 1] * 1000.0, temp[nodes].copy()


def observable_contour(
    r_mm: npt.ArrayLike, z_mm: npt.ArrayLike, temperature_c: npt.ArrayLike
) -> FloatArray:
    """The 32-point contour a camera can see (C), from a true surface outline.

    The outline runs from the bottom-outer corner up the side and across the top to the axis
    (``surface_polyline``). The contour is sampled by the extractor's own rule
    (``deepforge_ros.contour_sampling.contour_sample_indices``): 21 points equally spaced in
    height on the visible lateral surface (the outline off the die planes), 11 equally spaced
    in radius on the top face (folded material included), the corner shared. This, not the
    temperatures of the contour material nodes (which fold onto the die faces in strokes 2 and
    3), is what the soft sensor receives from a camera, so it is what it is trained on. On an
    undeformed billet the two coincide.
    """
    r, z, t = _validated_profile(r_mm, z_mm, temperature_c)
    return resample_contour(r, z, t)[2]


def _validated_profile(
    r_mm: npt.ArrayLike, z_mm: npt.ArrayLike, temperature_c: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    r = np.asarray(r_mm, dtype=np.float64).ravel()
    z = np.asarray(z_mm, dtype=np.float64).ravel()
    t = np.asarray(temperature_c, dtype=np.float64).ravel()
    if not r.shape == z.shape == t.shape or r.size < 2:
        raise ValueError("r_mm, z_mm and temperature_c must be equal-length polylines of >= 2 "
                         f"points, got {r.shape}, {z.shape}, {t.shape}")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(z)) and np.all(np.isfinite(t))):
        raise ValueError("profile contains NaN or inf")
    if np.any(r < 0.0):
        raise ValueError("profile radii must be >= 0")
    keep = np.ones(r.size, dtype=bool)  # drop repeated points (the doubled corner node)
    keep[1:] = (np.diff(r) != 0.0) | (np.diff(z) != 0.0)
    return r[keep], z[keep], t[keep]


def _subdivide(
    r: FloatArray, z: FloatArray, t: FloatArray, px_per_mm: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Split every segment so that pieces are shorter than 1 / _SAMPLES_PER_PX pixels."""
    length_px = np.hypot(np.diff(r), np.diff(z)) * px_per_mm
    pieces = np.maximum(np.ceil(length_px * _SAMPLES_PER_PX).astype(np.intp), 1)
    seg = np.repeat(np.arange(pieces.size), pieces)
    start = np.cumsum(pieces) - pieces
    frac = (np.arange(seg.size) - start[seg]) / pieces[seg]
    out = []
    for a in (r, z, t):
        dense = a[seg] + frac * (a[seg + 1] - a[seg])
        out.append(np.append(dense, a[-1]))
    return out[0], out[1], out[2]


def _zbuffer(
    r: FloatArray, z: FloatArray, t: FloatArray, s: CameraSettings
) -> tuple[int, int, FloatArray]:
    """Temperature of the front-most surface point per pixel, in a window of the frame.

    Returns (first row, first column, window), NaN where the ray misses the part.

    Per image column x the surface circle at profile sample k projects to the rows
    v = z cos(el) -+ sin(el) sqrt(r^2 - x^2) (front / back half). Walking along the profile
    gives two polylines per column; every integer row they cross is a ray-surface intersection,
    and along a ray looking down the front-most intersection is the highest one (max z).
    """
    el = np.deg2rad(s.elevation_deg)
    ce, se = np.cos(el), np.sin(el)
    cx = 0.5 * (s.width_px - 1) + s.axis_offset_px
    cy = 0.5 * (s.height_px - 1)
    vc = s.look_at_height_mm * ce
    cols = np.arange(s.width_px)
    x_all = (cols - cx) / s.px_per_mm
    # The image is mirror-symmetric about the axis: when the axis lies on a pixel centre or
    # edge, render the right half only and mirror it.
    mirror = abs(2.0 * cx - round(2.0 * cx)) < 1e-9
    hit = (np.abs(x_all) <= r.max()) & ((x_all >= 0.0) if mirror else True)
    cols, ax = cols[hit], np.abs(x_all[hit])[:, None]  # (n_cols, 1)

    ra, rb = r[None, :-1], r[None, 1:]
    inside_a, inside_b = ra >= ax, rb >= ax
    use = inside_a | inside_b  # (n_cols, n_seg)
    ci, si = np.nonzero(use)
    xa = ax[ci, 0]
    r0, r1 = r[si], r[si + 1]
    z0, z1 = z[si], z[si + 1]
    t0, t1 = t[si], t[si + 1]
    # Clip a segment that leaves the circle |x| at the point where r = |x| (silhouette).
    out_a, out_b = r0 < xa, r1 < xa
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.clip((xa - r0) / (r1 - r0), 0.0, 1.0)
    zc, tc = z0 + f * (z1 - z0), t0 + f * (t1 - t0)
    z0, t0, r0 = np.where(out_a, zc, z0), np.where(out_a, tc, t0), np.where(out_a, xa, r0)
    z1, t1, r1 = np.where(out_b, zc, z1), np.where(out_b, tc, t1), np.where(out_b, xa, r1)
    q0 = np.sqrt(np.maximum(r0 * r0 - xa * xa, 0.0))
    q1 = np.sqrt(np.maximum(r1 * r1 - xa * xa, 0.0))

    zs, ts, rows, cis = [], [], [], []
    for sign in (-1.0, 1.0):  # front half, back half
        row0 = cy - (z0 * ce + sign * q0 * se - vc) * s.px_per_mm
        row1 = cy - (z1 * ce + sign * q1 * se - vc) * s.px_per_mm
        lo = np.maximum(np.ceil(np.minimum(row0, row1)), 0.0)
        hi = np.minimum(np.floor(np.maximum(row0, row1)), s.height_px - 1.0)
        n = np.maximum(hi - lo + 1.0, 0.0).astype(np.intp)
        seg = np.repeat(np.arange(n.size), n)
        start = np.cumsum(n) - n
        row = lo[seg] + (np.arange(seg.size) - start[seg])
        d = row1[seg] - row0[seg]
        g = np.divide(row - row0[seg], d, out=np.zeros_like(d), where=d != 0.0)
        zs.append(z0[seg] + g * (z1[seg] - z0[seg]))
        ts.append(t0[seg] + g * (t1[seg] - t0[seg]))
        rows.append(row.astype(np.intp))
        cis.append(ci[seg])
    zz, tt = np.concatenate(zs), np.concatenate(ts)
    row, col = np.concatenate(rows), np.concatenate(cis)
    if row.size == 0:
        return 0, 0, np.full((0, 0), np.nan)
    # z-buffer over the rows hit and the columns rendered (small: no whole-frame buffers)
    r_lo = int(row.min())
    n_r = int(row.max()) - r_lo + 1
    idx = (row - r_lo) * cols.size + col
    zbuf = np.full(n_r * cols.size, -np.inf)
    np.maximum.at(zbuf, idx, zz)
    win = zz >= zbuf[idx]
    tbuf = np.full(n_r * cols.size, np.nan)
    tbuf[idx[win]] = tt[win]
    all_cols = cols
    if mirror:
        twin = np.rint(2.0 * cx - cols).astype(np.intp)
        ok = (twin >= 0) & (twin < s.width_px) & (twin != cols)
        all_cols = np.concatenate([cols, twin[ok]])
        src = np.concatenate([np.arange(cols.size), np.nonzero(ok)[0]])
    else:
        src = np.arange(cols.size)
    c_lo = int(all_cols.min())
    t_win = np.full((n_r, int(all_cols.max()) - c_lo + 1), np.nan)
    t_win[:, all_cols - c_lo] = tbuf.reshape(n_r, cols.size)[:, src]
    return r_lo, c_lo, t_win


def _die_mask(s: CameraSettings) -> npt.NDArray[np.bool_]:
    """Mask of the pixels whose ray meets the lower die block.

    A ray meets it on its top face z = 0 or on its front face y = -hw; the part, drawn over
    these pixels, hides the die where it stands in front.
    """
    el = np.deg2rad(s.elevation_deg)
    ce, se = np.cos(el), np.sin(el)
    cols = np.arange(s.width_px)
    rows = np.arange(s.height_px)
    x = (cols - 0.5 * (s.width_px - 1) - s.axis_offset_px) / s.px_per_mm
    v = s.look_at_height_mm * ce - (rows - 0.5 * (s.height_px - 1)) / s.px_per_mm
    hw = s.die_half_width_mm
    y_top = v / se  # where the ray meets z = 0
    z_front = (v + hw * se) / ce  # where the ray meets the front face y = -hw
    sees = (np.abs(y_top) <= hw) | ((z_front <= 0.0) & (z_front >= -s.die_height_mm))
    return sees[:, None] & (np.abs(x) <= hw)[None, :]


def render_ir_image(
    r_mm: npt.ArrayLike,
    z_mm: npt.ArrayLike,
    temperature_c: npt.ArrayLike,
    settings: CameraSettings | None = None,
    rng: np.random.Generator | None = None,
) -> ImageArray:
    """Render the apparent-temperature image (height_px, width_px), float32, in C.

    The profile is a polyline of surface points (r_mm, z_mm, temperature_c) of the generating
    curve, e.g. the 21 lateral nodes bottom to top then the 11 top-face nodes outer edge to
    axis (repeated points are dropped), or the plant's finer surface; end it on the axis for a
    closed top. Temperature is interpolated linearly along it. ``rng`` draws the noise (a fresh
    default_rng() when None and noise_sigma_k > 0). About 2-4 ms per 240 x 320 frame.
    """
    s = settings if settings is not None else CameraSettings()
    r, z, t = _subdivide(*_validated_profile(r_mm, z_mm, temperature_c), s.px_per_mm)
    r_lo, c_lo, t_win = _zbuffer(r, z, t, s)
    part = np.isfinite(t_win)

    lam = s.wavelength_um
    eps_t, eps_a = s.surface_emissivity, s.assumed_emissivity
    l_refl = float(radiance_relative(np.float64(s.reflected_c), lam))
    image = np.full((s.height_px, s.width_px), s.background_c, dtype=np.float64)
    if s.die_temperature_c is not None:
        image[_die_mask(s)] = s.die_temperature_c
    # Background and die are given as apparent temperatures: the radiance that reads back as
    # them. Only a window around the part (plus the blur's reach) needs the radiometric chain,
    # unless a die adds edges of its own.
    pad = int(np.ceil(3.5 * s.blur_sigma_px)) + 1 if s.blur_sigma_px > 0.0 else 0
    if s.die_temperature_c is not None:
        rows, cols = slice(None), slice(None)
        pr, pc = r_lo, c_lo
    else:
        rows = slice(max(r_lo - pad, 0), r_lo + t_win.shape[0] + pad)
        cols = slice(max(c_lo - pad, 0), c_lo + t_win.shape[1] + pad)
        pr, pc = r_lo - rows.start, c_lo - cols.start
    sub = image[rows, cols]
    signal = eps_a * radiance_relative(sub, lam) + (1.0 - eps_a) * l_refl
    on = signal[pr:pr + t_win.shape[0], pc:pc + t_win.shape[1]]
    on[part] = eps_t * radiance_relative(t_win[part], lam) + (1.0 - eps_t) * l_refl
    if s.blur_sigma_px > 0.0:
        signal = ndimage.gaussian_filter(signal, s.blur_sigma_px, mode="nearest", truncate=3.5)
    image[rows, cols] = temperature_from_radiance(
        (signal - (1.0 - eps_a) * l_refl) / eps_a, lam)
    reading = image.astype(np.float32)
    if s.noise_sigma_k > 0.0:
        gen = rng if rng is not None else np.random.default_rng()
        noise = gen.standard_normal(reading.shape, dtype=np.float32)
        reading += np.float32(s.noise_sigma_k) * noise
    return reading


class IRCamera:
    """A camera with fixed settings and its own seeded noise stream (deterministic per seed)."""

    def __init__(self, settings: CameraSettings | None = None, seed: int | None = 0) -> None:
        self.settings = settings if settings is not None else CameraSettings()
        self._rng = np.random.default_rng(seed)

    def render(
        self, r_mm: npt.ArrayLike, z_mm: npt.ArrayLike, temperature_c: npt.ArrayLike
    ) -> ImageArray:
        """One frame of a surface profile (see render_ir_image)."""
        return render_ir_image(r_mm, z_mm, temperature_c, self.settings, self._rng)

    def render_state(
        self,
        state: npt.NDArray[np.floating],
        billet_radius_mm: float = BILLET_DIAMETER_MM / 2.0,
        billet_height_mm: float = BILLET_HEIGHT_MM,
    ) -> ImageArray:
        """One frame of a (6, 21, 11) state, from its 32 contour nodes.

        The profile is coarse, and after strokes 2 and 3 some of those nodes lie folded onto
        the die faces; a plant renders its own surface with ``render_plant``.
        """
        return self.render(*contour_profile_from_state(state, billet_radius_mm,
                                                       billet_height_mm))

    def render_plant(
        self, mesh: Mesh, coords_m: npt.ArrayLike, temperature_c: npt.ArrayLike
    ) -> ImageArray:
        """One frame of a plant state, from its whole surface (``surface_polyline``)."""
        return self.render(*surface_polyline(mesh, coords_m, temperature_c))
