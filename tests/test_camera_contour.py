"""Synthetic IR camera and the camera-side contour extraction: geometry, radiometry, round trip.

The synthetic test parts are built here (not by the plant): an undeformed billet (R 50 x 150 mm)
and a barrelled one (80 mm high, r(z) = R_mid - c (z - H/2)^2 with a slightly smaller top
radius), with smooth surface temperatures colder near the die faces and at the top rim. The
contour truth is the temperature field at the 21 lateral nodes (equally spaced in height) and
the 11 top-face nodes (equally spaced in radius). The last section uses real plant states
(s0..s3 of one cycle), whose truth is the observable contour (docs/ir_camera.md).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from deepforge_ros.ir import (
    ContourExtractionError,
    ContourExtractionSettings,
    contour_sample_indices,
    estimate_elevation_deg,
    extract_contour,
    radiance_relative,
    resample_contour,
    temperature_from_radiance,
)
from deepforge_ros.layout import N_CONTOUR, STATE_SHAPE, TEMPERATURE
from sim_plant.camera import (
    CameraSettings,
    IRCamera,
    contour_profile_from_state,
    observable_contour,
    render_ir_image,
    surface_polyline,
)
from sim_plant.mesh import Mesh
from sim_plant.process import Plant, Strategy

FloatArray = npt.NDArray[np.float64]
C2_UM_K = 14387.77  # second radiation constant, written out again for an independent check


@dataclasses.dataclass(frozen=True)
class Part:
    """A test workpiece: radius profile r(z) on [0, H] and surface temperature functions."""

    height_mm: float
    r_mid_mm: float
    r_bottom_mm: float
    r_top_mm: float

    def radius(self, z: FloatArray) -> FloatArray:
        """Parabolic barrel through r(0), r(H/2) = r_mid, with a linear tilt for r(H)."""
        h = self.height_mm
        xi = z / h
        sym = self.r_mid_mm - (self.r_mid_mm - self.r_bottom_mm) * (2.0 * xi - 1.0) ** 2
        return sym + (self.r_top_mm - self.r_bottom_mm) * xi

    def t_lateral(self, z: FloatArray) -> FloatArray:
        h = self.height_mm
        return (1120.0 - 20.0 * (2.0 * z / h - 1.0) ** 2 - 90.0 * np.exp(-z / 8.0)
                - 60.0 * np.exp(-(h - z) / 10.0))

    def t_top(self, rho: FloatArray) -> FloatArray:
        corner = self.t_lateral(np.array(self.height_mm))
        return corner + 70.0 * (1.0 - np.exp(-(self.r_top_mm - rho) / 12.0))

    def surface(
        self, n_lat: int = 200, n_top: int = 100
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Fine surface polyline (r, z, T): lateral bottom to top, then top face to the axis."""
        z = np.linspace(0.0, self.height_mm, n_lat)
        rho = np.linspace(self.r_top_mm, 0.0, n_top)
        return (np.concatenate([self.radius(z), rho]),
                np.concatenate([z, np.full(n_top, self.height_mm)]),
                np.concatenate([self.t_lateral(z), self.t_top(rho)]))

    def contour_truth(self) -> FloatArray:
        z = np.linspace(0.0, self.height_mm, 21)
        rho = self.r_top_mm * np.linspace(1.0, 0.0, 11)
        return np.concatenate([self.t_lateral(z), self.t_top(rho)])


CYLINDER = Part(height_mm=150.0, r_mid_mm=50.0, r_bottom_mm=50.0, r_top_mm=50.0)
BARREL = Part(height_mm=80.0, r_mid_mm=71.0, r_bottom_mm=65.0, r_top_mm=63.0)
PARTS = {"cylinder": CYLINDER, "barrel": BARREL}
CLEAN = CameraSettings(noise_sigma_k=0.0)  # blur 1 px, Planck 3.9 um, emissivity 0.8


def _render(
    part: Part, settings: CameraSettings = CLEAN, seed: int = 0
) -> npt.NDArray[np.float32]:
    return render_ir_image(*part.surface(), settings, np.random.default_rng(seed))


# --- the camera ------------------------------------------------------------------------------


def test_image_format_and_background() -> None:
    img = _render(CYLINDER)
    assert img.shape == (CLEAN.height_px, CLEAN.width_px) and img.dtype == np.float32
    assert img[0, 0] == pytest.approx(CLEAN.background_c, abs=1e-3)
    assert np.all(np.isfinite(img))
    assert 1000.0 < img.max() < 1125.0


def test_cylinder_silhouette_matches_orthographic_projection() -> None:
    """Unblurred cylinder: projected area 2RH cos + pi R^2 sin, extreme rows and columns."""
    s = dataclasses.replace(CLEAN, blur_sigma_px=0.0)
    img = _render(CYLINDER, s)
    mask = img > 500.0
    el = np.deg2rad(s.elevation_deg)
    r, h = CYLINDER.r_mid_mm, CYLINDER.height_mm
    area = 2.0 * r * h * np.cos(el) + np.pi * r**2 * np.sin(el)
    assert mask.sum() == pytest.approx(area * s.px_per_mm**2, rel=0.005)
    rows, cols = np.nonzero(mask)
    cy, cx = 0.5 * (s.height_px - 1), 0.5 * (s.width_px - 1)
    vc = s.look_at_height_mm * np.cos(el)
    top_row = cy - (h * np.cos(el) + r * np.sin(el) - vc) * s.px_per_mm
    bottom_row = cy - (-r * np.sin(el) - vc) * s.px_per_mm
    assert abs(rows.min() - top_row) <= 1.0 and abs(rows.max() - bottom_row) <= 1.0
    assert cols.min() == pytest.approx(cx - r, abs=1.0) and cols.max() == pytest.approx(cx + r,
                                                                                         abs=1.0)


def test_front_meridian_shows_the_lateral_profile_and_the_top_face() -> None:
    """On the axis column, row -> height: v = z cos - R sin (lateral), H cos + rho sin (top)."""
    s = dataclasses.replace(CLEAN, blur_sigma_px=0.0, axis_offset_px=0.5)  # no mirroring path
    r_mm, z_mm = CYLINDER.surface()[:2]
    t_lin = 900.0 + 2.0 * z_mm + 1.0 * (CYLINDER.r_top_mm - r_mm) * (z_mm == 150.0)
    img = render_ir_image(r_mm, z_mm, t_lin, s)
    el = np.deg2rad(s.elevation_deg)
    col = round(0.5 * (s.width_px - 1) + s.axis_offset_px)
    x = col - (0.5 * (s.width_px - 1) + s.axis_offset_px)
    rows = np.arange(s.height_px)
    v = s.look_at_height_mm * np.cos(el) - (rows - 0.5 * (s.height_px - 1)) / s.px_per_mm
    q = np.sqrt(50.0**2 - x**2)
    z = (v + q * np.sin(el)) / np.cos(el)
    lateral = (z > 1.0) & (z < 149.0)
    np.testing.assert_allclose(img[lateral, col], 900.0 + 2.0 * z[lateral], atol=0.05)
    y = (v - 150.0 * np.cos(el)) / np.sin(el)  # on the top face
    top = np.abs(y) < 48.0
    rho = np.hypot(x, y[top])
    np.testing.assert_allclose(img[top, col], 1200.0 + (50.0 - rho), atol=0.05)


def test_noise_is_seeded_and_has_the_set_sigma() -> None:
    s = dataclasses.replace(CLEAN, noise_sigma_k=5.0)
    a = IRCamera(s, seed=3).render(*CYLINDER.surface())
    b = IRCamera(s, seed=3).render(*CYLINDER.surface())
    np.testing.assert_array_equal(a, b)
    background = a[:20, :20]  # empty corner
    assert np.std(background) == pytest.approx(5.0, rel=0.15)
    cam = IRCamera(s, seed=3)
    assert not np.array_equal(cam.render(*CYLINDER.surface()), cam.render(*CYLINDER.surface()))


def test_die_is_drawn_below_the_part() -> None:
    s = dataclasses.replace(CLEAN, die_temperature_c=250.0)
    img = _render(CYLINDER, s)
    bottom = int(np.nonzero(img[:, 160] > 500.0)[0].max())
    assert img[bottom + 10, 160] == pytest.approx(250.0, abs=0.5)  # die top face in front
    assert img[5, 160] == pytest.approx(25.0, abs=0.5)  # background above


def test_radiance_inverse() -> None:
    t = np.linspace(20.0, 1400.0, 50)
    for lam in (3.9, 1.0, None):
        np.testing.assert_allclose(temperature_from_radiance(radiance_relative(t, lam), lam), t,
                                   atol=1e-9)


@pytest.mark.parametrize("error", [0.1, -0.1])
def test_emissivity_error_shifts_apparent_temperature(error: float) -> None:
    """Uniform 1100 C part: reading = Planck inverse of (eps_t L(T) + (1-eps_t) L(T_r) -
    (1-eps_a) L(T_r)) / eps_a; assumed emissivity too high reads colder, too low hotter."""
    r, z, _ = CYLINDER.surface()
    t_true = np.full_like(r, 1100.0)
    s = dataclasses.replace(CLEAN, emissivity_error=error)
    img = render_ir_image(r, z, t_true, s)
    lam = s.wavelength_um
    assert lam is not None
    eps_t, eps_a = s.surface_emissivity, s.surface_emissivity + error

    def planck(t_c: float) -> float:
        return float(1.0 / np.expm1(C2_UM_K / (lam * (t_c + 273.15))))

    lum = (eps_t * planck(1100.0) + (1 - eps_t - (1 - eps_a)) * planck(s.reflected_c)) / eps_a
    expected = C2_UM_K / (lam * np.log1p(1.0 / lum)) - 273.15
    centre = img[120, 160]
    assert centre == pytest.approx(expected, abs=0.01)
    assert (centre < 1100.0) == (error > 0.0)
    assert abs(centre - 1100.0) > 30.0  # 0.1 in emissivity is tens of kelvin at 3.9 um
    contour, _ = extract_contour(img)
    # The shift survives extraction (the extrapolated bottom node carries the blur-tail bias).
    np.testing.assert_allclose(contour[1:], expected, atol=0.5)
    assert contour[0] == pytest.approx(expected, abs=4.0)


def test_state_profile_helper() -> None:
    state = np.zeros(STATE_SHAPE)
    state[TEMPERATURE] = 1100.0
    r, z, t = contour_profile_from_state(state)
    assert r.shape == z.shape == t.shape == (N_CONTOUR,)
    np.testing.assert_allclose(r[:21], 50.0)
    np.testing.assert_allclose(z[:21], np.linspace(0.0, 150.0, 21))
    np.testing.assert_allclose(z[21:], 150.0)
    np.testing.assert_allclose(r[21:], np.linspace(50.0, 0.0, 11))
    img = IRCamera(CLEAN).render_state(state)
    contour, quality = extract_contour(img)
    np.testing.assert_allclose(contour[1:], 1100.0, atol=0.5)
    assert contour[0] == pytest.approx(1100.0, abs=4.0)  # extrapolated across the blur tail
    assert quality.ok


def test_bad_profiles_are_rejected() -> None:
    with pytest.raises(ValueError, match="equal-length"):
        render_ir_image([1.0, 2.0], [0.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="NaN"):
        render_ir_image([1.0, np.nan], [0.0, 1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="elevation"):
        CameraSettings(elevation_deg=0.0)


# --- extraction round trip -------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PARTS))
def test_noise_free_round_trip_within_3_k(name: str) -> None:
    part = PARTS[name]
    contour, quality = extract_contour(_render(part))
    err = contour - part.contour_truth()
    assert contour.shape == (N_CONTOUR,)
    assert np.mean(np.abs(err)) < 1.0  # measured 0.3 (cylinder), 0.4 (barrel)
    assert np.max(np.abs(err)) < 8.0  # the blurred bottom node and corner are extrapolated
    assert quality.ok, quality.message
    assert quality.height_px == pytest.approx(part.height_mm, abs=0.5)
    assert quality.top_radius_px == pytest.approx(part.r_top_mm, abs=0.5)
    assert quality.bottom_radius_px == pytest.approx(part.r_bottom_mm, abs=0.5)
    assert quality.extrapolated[0] and quality.extrapolated[20] and quality.extrapolated[21]
    assert quality.samples[5] > 20


@pytest.mark.parametrize("name", sorted(PARTS))
def test_round_trip_with_5_k_noise(name: str) -> None:
    part = PARTS[name]
    s = dataclasses.replace(CLEAN, noise_sigma_k=5.0)
    errs = np.array([extract_contour(_render(part, s, seed))[0] - part.contour_truth()
                     for seed in range(8)])
    assert np.mean(np.abs(errs)) < 1.5  # measured about 0.6-0.7 K
    assert np.max(np.abs(errs)) < 15.0  # measured <= 8 K (bottom node, top centre)
    # Averaging along the rings beats the 5 K pixel noise for the interior lateral nodes.
    assert np.std(errs[:, 3:18]) < 1.5


def test_round_trip_with_a_warm_die_and_an_offset_camera() -> None:
    s = dataclasses.replace(CLEAN, die_temperature_c=250.0, axis_offset_px=-23.3,
                            look_at_height_mm=55.0)
    contour, quality = extract_contour(_render(BARREL, s))
    assert np.mean(np.abs(contour - BARREL.contour_truth())) < 1.0
    assert quality.axis_col == pytest.approx(159.5 - 23.3, abs=0.2)


def test_elevation_estimate_and_mismatch_flag() -> None:
    img = _render(CYLINDER, dataclasses.replace(CLEAN, elevation_deg=24.0))
    assert estimate_elevation_deg(img, ContourExtractionSettings(elevation_deg=30.0)) == (
        pytest.approx(24.0, abs=0.5))
    _, quality = extract_contour(img, ContourExtractionSettings(elevation_deg=30.0))
    assert not quality.ok and "elevation" in quality.message
    contour, quality = extract_contour(img, ContourExtractionSettings(elevation_deg=24.0))
    assert quality.ok
    assert np.mean(np.abs(contour - CYLINDER.contour_truth())) < 1.0


def test_dead_pixels_tolerated_when_allowed() -> None:
    img = _render(CYLINDER).copy()
    img[100, 150] = np.nan  # inside the part
    img[10, 10] = np.inf
    with pytest.raises(ContourExtractionError, match="NaN/inf"):
        extract_contour(img)
    contour, quality = extract_contour(img, ContourExtractionSettings(max_invalid_fraction=1e-3))
    assert quality.invalid_px == 2
    assert np.mean(np.abs(contour - CYLINDER.contour_truth())) < 1.0


# --- error paths -----------------------------------------------------------------------------


def test_error_paths() -> None:
    img = _render(CYLINDER)
    with pytest.raises(ContourExtractionError, match="numpy array"):
        extract_contour(img.tolist())
    with pytest.raises(ContourExtractionError, match="2D"):
        extract_contour(img[None])
    with pytest.raises(ContourExtractionError, match="empty"):
        extract_contour(np.zeros((0, 320), dtype=np.float32))
    with pytest.raises(ContourExtractionError, match="dtype"):
        extract_contour(img.astype(np.uint16))
    with pytest.raises(ContourExtractionError, match="no workpiece found: no pixel above"):
        extract_contour(np.full((240, 320), 25.0, dtype=np.float32))
    speck = np.full((240, 320), 25.0, dtype=np.float32)
    speck[100:105, 100:105] = 1000.0
    with pytest.raises(ContourExtractionError, match="fewer than min_workpiece_px"):
        extract_contour(speck)
    cut = _render(CYLINDER, dataclasses.replace(CLEAN, look_at_height_mm=20.0))
    with pytest.raises(ContourExtractionError, match="touches the image border"):
        extract_contour(cut)
    blob = np.full((240, 320), 25.0, dtype=np.float32)
    yy, xx = np.mgrid[:240, :320]
    blob[(yy - 120) ** 2 + (xx - 160) ** 2 < 6**2] = 1000.0  # a disc too small to measure
    with pytest.raises(ContourExtractionError):
        extract_contour(blob, ContourExtractionSettings(min_workpiece_px=10))


# --- the observable contour: one sampling rule for the camera and the plant ------------------


def test_sampling_rule_on_a_folded_outline() -> None:
    """An outline whose ends lie folded onto the die planes: the lateral points start where it
    leaves the bottom plane and end where it reaches the top plane; T linear in z on the side
    and in r on the top face is reproduced exactly at the rule's points."""
    r = np.array([40.0, 46.0, 50.0, 56.0, 58.0, 56.0, 52.0, 47.0, 30.0, 0.0])
    z = np.array([0.0, 0.0, 0.0, 20.0, 50.0, 78.0, 80.0, 80.0, 80.0, 80.0])
    lateral = z < 80.0
    t = np.where(lateral, 1000.0 + 0.5 * z, 1040.0 + (52.0 - r))  # continuous at (52, 80)
    r32, z32, t32 = resample_contour(r, z, t)
    np.testing.assert_allclose(z32[:21], np.linspace(0.0, 80.0, 21))
    assert r32[0] == 50.0 and r32[20] == r32[21] == 52.0  # bottom edge and top corner
    np.testing.assert_allclose(r32[21:], np.linspace(52.0, 0.0, 11))
    np.testing.assert_allclose(z32[21:], 80.0)
    np.testing.assert_allclose(t32[:21], 1000.0 + 0.5 * z32[:21])
    np.testing.assert_allclose(t32[21:], 1040.0 + (52.0 - r32[21:]))
    # fractional indices: first lateral point on vertex 2, corner on vertex 6, axis on the end
    u = contour_sample_indices(r, z)
    assert u[0] == 2.0 and u[20] == u[21] == 6.0 and u[-1] == 9.0
    np.testing.assert_allclose(np.interp(u[:21], np.arange(10.0), z), z32[:21])
    with pytest.raises(ValueError, match="lateral surface or no top face"):
        contour_sample_indices([50.0, 50.0, 50.0], [0.0, 40.0, 80.0])  # no top face


def test_sampling_rule_on_the_undeformed_layout() -> None:
    """On the initial grid the rule returns the material nodes themselves."""
    state = np.zeros(STATE_SHAPE)
    state[TEMPERATURE] = np.linspace(900.0, 1100.0, 21)[:, None] + np.arange(11.0)[None, :]
    r, z, t = contour_profile_from_state(state)
    r32, z32, t32 = resample_contour(r, z, t)
    np.testing.assert_allclose(np.stack([r32, z32, t32]), np.stack([r, z, t]), atol=1e-9)


@dataclasses.dataclass(frozen=True)
class PlantStates:
    mesh: Mesh
    coords_m: list[FloatArray]  # s0..s3
    temperature_c: list[FloatArray]
    nodal_c: FloatArray  # (4, 32) CycleResult.contours_c
    profiles_mm: FloatArray  # (4, 32, 2)

    def surface(self, k: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        return surface_polyline(self.mesh, self.coords_m[k], self.temperature_c[k])


@pytest.fixture(scope="module")
def plant_states() -> PlantStates:
    """s0..s3 of one cycle (the plant's own start/stroke/wait steps, which ``simulate`` runs),
    keeping the whole state at each s_k. About 0.8 s."""
    plant = Plant()
    strategy = Strategy(1200.0, 10.0, (0.1,) * 3, (10.0,) * 3)
    state = plant.start(strategy.oven_temperature_c, strategy.transport_time_s)
    coords, temps = [state.coords.copy()], [state.temperature_c.copy()]
    for k in range(3):
        plant.stroke(state, strategy.upsetting_times_s[k])
        plant.wait(state, strategy.wait_times_s[k])
        coords.append(state.coords.copy())
        temps.append(state.temperature_c.copy())
    result = plant.finish(state, strategy)
    return PlantStates(plant.mesh, coords, temps, result.contours_c, result.profiles_mm)


def test_surface_polyline_runs_up_the_side_and_across_the_top(plant_states: PlantStates) -> None:
    mesh = plant_states.mesh
    r, z, t = plant_states.surface(3)
    outer, top = mesh.boundary_nodes("outer"), mesh.boundary_nodes("top")
    assert r.shape == z.shape == t.shape == (outer.size + top.size - 1,)
    coords = plant_states.coords_m[3]
    assert (r[0], z[0]) == (coords[outer[0], 0] * 1e3, 0.0)  # bottom-outer corner, on the die
    assert r[-1] == 0.0 and z[-1] == pytest.approx(z.max())  # ends on the axis, on the top
    np.testing.assert_allclose(t[outer.size - 1:], plant_states.temperature_c[3][top[::-1]])
    # the 32 contour material nodes are on this outline, in its order
    on = [int(np.argmin(np.hypot(r - p[0], z - p[1]))) for p in plant_states.profiles_mm[3]]
    assert np.all(np.diff(on) >= 0)
    np.testing.assert_allclose(t[on], plant_states.nodal_c[3], atol=1e-9)


def test_observable_contour_is_nodal_before_forging_and_not_after(
    plant_states: PlantStates,
) -> None:
    """s0: the lateral nodes are equally spaced in height, so both coincide. s3: the first
    contour nodes lie folded onto the lower die (and the last ones onto the upper die); the
    observable contour starts where the surface leaves the lower die, climbs evenly in height
    to where it meets the upper die, and crosses the top face from there."""
    obs0 = observable_contour(*plant_states.surface(0))
    np.testing.assert_allclose(obs0, plant_states.nodal_c[0], atol=0.5)
    r, z, t = plant_states.surface(3)
    profile = plant_states.profiles_mm[3]
    assert np.sum(profile[:21, 1] == 0.0) >= 2  # fold-over: nodes on the bottom face
    assert np.sum(profile[:21, 1] == z.max()) >= 2  # and on the top face
    edge = int(np.argmax(z > 0.0)) - 1  # last outline vertex on the lower die
    corner = int(np.argmax(z == z.max()))  # first on the upper die
    r32, z32, t32 = resample_contour(r, z, t)
    assert (r32[0], z32[0], t32[0]) == (r[edge], 0.0, t[edge])
    assert (r32[20], z32[20]) == (r[corner], z.max()) and r32[21] == r[corner]
    assert r[edge] > profile[0, 0] + 5.0  # the bottom edge moved out along the die face
    np.testing.assert_allclose(np.diff(z32[:21]), z.max() / 20.0)
    np.testing.assert_allclose(np.diff(r32[21:]), -r[corner] / 10.0)
    np.testing.assert_array_equal(observable_contour(r, z, t), t32)
    assert np.max(np.abs(t32 - plant_states.nodal_c[3])) > 1.0  # not the nodal contour


@pytest.mark.parametrize("k", range(4))
def test_extraction_matches_the_observable_contour_on_plant_states(
    plant_states: PlantStates, k: int
) -> None:
    """Rendered from the plant's whole surface: measured 0.3 / 0.2 / 0.5 / 0.4 K MAE for
    s0..s3 (up to 2.6 K with an earlier calibration's stronger die chill), the largest errors
    at the bottom node (the die-chilled edge, seen edge-on) and at the corner."""
    r, z, t = plant_states.surface(k)
    truth = observable_contour(r, z, t)
    contour, quality = extract_contour(render_ir_image(r, z, t, CLEAN))
    assert np.mean(np.abs(contour - truth)) < 3.0
    assert np.median(np.abs(contour - truth)) < 1.0
    assert quality.ok, quality.message
    assert quality.height_px == pytest.approx(z.max(), abs=3.0)
    if k == 0:  # a cylinder: the elevation check applies
        assert quality.elevation_check_deg == pytest.approx(30.0, abs=0.5)
    else:  # a barrel hides its top face's radius: no check, and no false alarm
        assert np.isnan(quality.elevation_check_deg)


def test_extraction_on_a_plant_state_with_5_k_noise(plant_states: PlantStates) -> None:
    r, z, t = plant_states.surface(3)
    truth = observable_contour(r, z, t)
    cam = IRCamera(dataclasses.replace(CLEAN, noise_sigma_k=5.0), seed=11)
    errs = np.array([extract_contour(cam.render_plant(plant_states.mesh,
                                                      plant_states.coords_m[3],
                                                      plant_states.temperature_c[3]))[0] - truth
                     for _ in range(2)])
    assert np.mean(np.abs(errs)) < 3.0  # measured 1.0-1.5 K per frame


def test_elevation_is_calibrated_on_the_billet_not_on_a_barrel(
    plant_states: PlantStates,
) -> None:
    barrel = render_ir_image(*plant_states.surface(2), CLEAN)
    with pytest.raises(ContourExtractionError, match="undeformed billet"):
        estimate_elevation_deg(barrel)
    tilted = dataclasses.replace(CLEAN, elevation_deg=34.0)
    billet = render_ir_image(*plant_states.surface(0), tilted)
    _, quality = extract_contour(billet)
    assert not quality.ok and "elevation" in quality.message
    assert estimate_elevation_deg(billet) == pytest.approx(34.0, abs=0.7)


def test_observable_contours_of_predicted_states_match_the_plant() -> None:
    """The controller's rollouts see predicted states on the 21 x 11 grid only: the batched
    rule on that coarse outline must agree with the plant's fine observable contour."""
    from deepforge_ros.contour_sampling import STATE_PLANE_TOLERANCE
    from deepforge_ros.ir import observable_contours_of_states, outline_of_states
    from sim_plant.process import Plant, Strategy

    result = Plant().simulate(Strategy(1180.0, 10.0, (0.1,) * 3, (30.0, 10.0, 10.0)))
    batch = observable_contours_of_states(result.states, 50.0, 150.0)
    single = np.stack([resample_contour(*(a[0] for a in outline_of_states(y[None], 50.0,
                                                                           150.0)),
                                        plane_tolerance=STATE_PLANE_TOLERANCE)[2]
                       for y in result.states])
    np.testing.assert_allclose(batch, single, atol=1e-12)
    error = np.abs(batch - result.observed_contours_c[1:])
    assert error.mean() < 1.0 and error.max() < 6.0


def test_observable_contour_of_a_noisy_predicted_state_is_defined() -> None:
    """A predicted state's top row is not exactly flat: the rule must still find the top face
    (the upper die's plane), not fail on the noise."""
    from deepforge_ros.ir import observable_contours_of_states
    from sim_plant.process import Plant, Strategy

    result = Plant().simulate(Strategy(1200.0, 1.0, (0.1,) * 3, (10.0, 10.0, 10.0)))
    noisy = result.states.copy()
    rng = np.random.default_rng(3)
    noisy[:, 2] += rng.normal(0.0, 0.05, noisy[:, 2].shape)  # uy prediction noise, mm
    noisy[:, 2, -1, 0] += 0.1  # the top row's highest node at the axis: no flat top face left
    contours = observable_contours_of_states(noisy, 50.0, 150.0)
    assert np.all(np.isfinite(contours))
    assert np.abs(contours - result.observed_contours_c[1:]).mean() < 2.0


# --- regression: the extraction against stored reference contours ----------------------------
#
# ``tests/data/contour_reference.npz`` holds the contours (and geometry) that the extractor gave
# on a fixed set of frames when it was made. Any change to the extractor must reproduce them to
# within numerical noise. The frames are not stored: they are rendered here from stored plant
# surfaces (``surface_polyline`` of s0..s3 of seeded plant cycles across the Table 1 space) and
# the synthetic test parts, with seeded noise and dead pixels, so the file stays small and the
# test does not depend on later plant recalibrations. A fingerprint of every frame guards
# against a changed camera.
#
# Numerical noise: on a few frames (barrels at s3) the silhouette fit itself is chaotic. Its
# Levenberg-Marquardt path crosses kinks of the envelope and stops where the step bound
# collapses, so rounding-level changes (1e-12 of a px in the measured edges) move the contour by
# up to several K there. The reference stores, per frame, how far the contour moved under such
# perturbations when it was made (``rounding_spread_k``, 24 runs); the tolerance is 0.05 K plus
# twice that spread (24 runs see most, not all, of the outcomes), so it is 0.05 K on every frame
# where the extractor is numerically stable (all but 4 of 93).
#
# Regenerate (only with an extractor known to be right, as it defines "right"):
# `python -m tests.test_camera_contour --write-reference`.

REFERENCE = Path(__file__).with_name("data") / "contour_reference.npz"
REFERENCE_CONTOUR_TOLERANCE_K = 0.05
REFERENCE_GEOMETRY_TOLERANCE_PX = 0.01
REFERENCE_PERTURBED_RUNS = 24  # per frame, to measure the extractor's own rounding spread
REFERENCE_SPREAD_FACTOR = 2.0  # the tolerance's allowance for that spread
REFERENCE_EDGE_PERTURBATION = 1e-12  # relative, on the measured silhouette edges
REFERENCE_STRATEGIES = (
    Strategy(1200.0, 10.0, (0.1,) * 3, (10.0,) * 3),
    Strategy(1180.0, 10.0, (0.1,) * 3, (30.0, 10.0, 10.0)),
    Strategy(1300.0, 10.0, (0.1,) * 3, (60.0,) * 3),
    Strategy(1100.0, 10.0, (0.1,) * 3, (1.0,) * 3),
    Strategy(1250.0, 30.0, (0.05, 0.15, 0.05), (5.0, 45.0, 20.0)),
    Strategy(1150.0, 0.0, (0.15, 0.05, 0.15), (45.0, 3.0, 30.0)),
)
# Frame variants: changes to CLEAN, extraction settings, whether dead pixels are added.
REFERENCE_VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any], bool]] = {
    "clean": ({}, {}, False),
    "noise2": ({"noise_sigma_k": 2.0}, {}, False),
    "noise5": ({"noise_sigma_k": 5.0}, {}, False),
    "die": ({"die_temperature_c": 250.0, "noise_sigma_k": 1.0}, {}, False),
    "dead": ({"noise_sigma_k": 2.0}, {"max_invalid_fraction": 1e-3}, True),
    "offset": ({"axis_offset_px": -23.3, "look_at_height_mm": 55.0, "noise_sigma_k": 1.0}, {},
               False),
    "el40": ({"elevation_deg": 40.0, "noise_sigma_k": 1.0}, {"elevation_deg": 40.0}, False),
    "scale": ({"px_per_mm": 1.5, "width_px": 400, "height_px": 320, "look_at_height_mm": 45.0,
               "noise_sigma_k": 1.0}, {"px_per_mm": 1.5}, False),
    "noblur": ({"blur_sigma_px": 0.0}, {}, False),
    "t4": ({"wavelength_um": None, "noise_sigma_k": 2.0}, {"wavelength_um": None}, False),
}
_GEOMETRY_FIELDS = ("axis_col", "bottom_row", "top_row", "height_px", "top_radius_px",
                    "bottom_radius_px")


def _plant_surfaces() -> list[tuple[FloatArray, FloatArray, FloatArray]]:
    """Surfaces (r_mm, z_mm, T_C) of s0..s3 of every reference strategy. Runs the plant (a few
    seconds): only to write the reference, which stores them."""
    out = []
    plant = Plant()
    for strategy in REFERENCE_STRATEGIES:
        state = plant.start(strategy.oven_temperature_c, strategy.transport_time_s)
        out.append(surface_polyline(plant.mesh, state.coords, state.temperature_c))
        for k in range(3):
            plant.stroke(state, strategy.upsetting_times_s[k])
            plant.wait(state, strategy.wait_times_s[k])
            out.append(surface_polyline(plant.mesh, state.coords, state.temperature_c))
    return out


def _reference_frames(n_plant_states: int) -> list[tuple[int, str, int]]:
    """(surface index, variant, seed) of every reference frame: each plant state clean and
    noisy; all variants on the s0..s3 of the first strategy and s2, s3 of the 1100 C one
    (1.5 px/mm only on barrels: the billet does not fit the frame); the synthetic parts."""
    frames = []
    for i in range(n_plant_states):
        frames += [(i, "clean", 0), (i, "noise2" if i % 8 < 4 else "noise5", 0)]
    for i in (0, 1, 2, 3, 14, 15):
        for variant in ("die", "dead", "offset", "el40", "noblur", "t4", "scale"):
            if not (variant == "scale" and i % 4 == 0):
                frames.append((i, variant, 0))
    frames += [(n_plant_states, "clean", 0), (n_plant_states + 1, "clean", 0),
               (n_plant_states, "noise5", 0), (n_plant_states + 1, "noise5", 0)]
    return [(i, v, seed + 1 + j) for j, (i, v, seed) in enumerate(frames)]


def _reference_frame(
    surface: tuple[FloatArray, FloatArray, FloatArray], variant: str, seed: int
) -> tuple[npt.NDArray[np.float32], ContourExtractionSettings]:
    camera, extraction, dead = REFERENCE_VARIANTS[variant]
    img = render_ir_image(*surface, dataclasses.replace(CLEAN, **camera),
                          np.random.default_rng(seed))
    if dead:  # 40 dead pixels anywhere (on the part, its edge or the background), NaN or inf
        rng = np.random.default_rng(seed + 10_000)
        rows = rng.integers(0, img.shape[0], 40)
        cols = rng.integers(0, img.shape[1], 40)
        img[rows[:20], cols[:20]] = np.nan
        img[rows[20:], cols[20:]] = np.inf
    return img, ContourExtractionSettings(**extraction)


def _fingerprint(img: npt.NDArray[np.float32]) -> FloatArray:
    finite = img[np.isfinite(img)].astype(np.float64)
    return np.array([finite.size, finite.sum(), np.sum(finite**2), np.sum(finite > 500.0)])


def _perturbed_extraction(
    img: npt.NDArray[np.float32], settings: ContourExtractionSettings, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """Contour and geometry with the measured silhouette edges perturbed at rounding level
    (``REFERENCE_EDGE_PERTURBATION``): what numerical noise alone can do to the result."""
    from deepforge_ros.ir import contour as module

    measured = module._silhouette

    def perturbed(*args: Any) -> tuple[FloatArray, ...]:
        return tuple(e * (1.0 + REFERENCE_EDGE_PERTURBATION * rng.standard_normal(e.shape))
                     for e in measured(*args))

    module._silhouette = perturbed  # type: ignore[assignment]
    try:
        contour, quality = extract_contour(img, settings)
    finally:
        module._silhouette = measured
    return contour, np.array([getattr(quality, name) for name in _GEOMETRY_FIELDS])


def write_contour_reference(path: Path = REFERENCE) -> None:
    """Extract every reference frame with the current extractor and store the results, with
    the spread of ``REFERENCE_PERTURBED_RUNS`` extractions under rounding-level perturbations
    (several minutes)."""
    plant = _plant_surfaces()
    surfaces = [*plant, CYLINDER.surface(), BARREL.surface()]
    frames = _reference_frames(len(plant))
    contours, geometry, ok, prints, spread_k, spread_px = [], [], [], [], [], []
    rng = np.random.default_rng(2024)
    for i, variant, seed in frames:
        img, settings = _reference_frame(surfaces[i], variant, seed)
        contour, quality = extract_contour(img, settings)
        geo = np.array([getattr(quality, name) for name in _GEOMETRY_FIELDS])
        runs = [_perturbed_extraction(img, settings, rng)
                for _ in range(REFERENCE_PERTURBED_RUNS)]
        contours.append(contour)
        geometry.append(geo)
        ok.append(quality.ok)
        prints.append(_fingerprint(img))
        spread_k.append(max(float(np.max(np.abs(c - contour))) for c, _ in runs))
        spread_px.append(max(float(np.max(np.abs(g - geo))) for _, g in runs))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path, plant_surfaces=np.array(plant),
        frame_surface=np.array([f[0] for f in frames]),
        frame_variant=np.array([f[1] for f in frames]),
        frame_seed=np.array([f[2] for f in frames]), contours=np.array(contours),
        geometry=np.array(geometry), ok=np.array(ok), fingerprints=np.array(prints),
        geometry_fields=np.array(_GEOMETRY_FIELDS), rounding_spread_k=np.array(spread_k),
        rounding_spread_px=np.array(spread_px))


def test_extraction_reproduces_the_reference_contours() -> None:
    """Every reference frame (s0..s3 of six plant cycles across Table 1, clean and noisy, with
    dead pixels, a warm die in view, an off-centre axis, 40 deg elevation, 1.5 px/mm, no blur,
    T^4 radiometry; the synthetic parts) gives the stored contour to 0.05 K and geometry to
    0.01 px, plus twice the frame's own rounding spread (0 on all but a few s3 barrels): a
    faster extractor must not change the results beyond numerical noise."""
    ref = np.load(REFERENCE)
    assert tuple(ref["geometry_fields"]) == _GEOMETRY_FIELDS
    surfaces = [*(tuple(s) for s in ref["plant_surfaces"]), CYLINDER.surface(), BARREL.surface()]
    stable = ref["rounding_spread_k"] < 1e-3
    assert stable.mean() > 0.9  # the chaotic frames are the exception
    worst_stable_k, worst_px = 0.0, 0.0
    for j, (i, variant, seed) in enumerate(zip(ref["frame_surface"], ref["frame_variant"],
                                               ref["frame_seed"], strict=True)):
        img, settings = _reference_frame(surfaces[i], str(variant), int(seed))
        np.testing.assert_allclose(
            _fingerprint(img), ref["fingerprints"][j], rtol=1e-6,
            err_msg=f"frame {j} ({variant}) renders differently from when the reference was "
                    "made: the camera changed, so the stored contours no longer apply")
        contour, quality = extract_contour(img, settings)
        geometry = np.array([getattr(quality, name) for name in _GEOMETRY_FIELDS])
        what = f"frame {j} ({variant}, surface {i})"
        np.testing.assert_allclose(
            contour, ref["contours"][j], rtol=0.0,
            atol=REFERENCE_CONTOUR_TOLERANCE_K
            + REFERENCE_SPREAD_FACTOR * ref["rounding_spread_k"][j], err_msg=what)
        np.testing.assert_allclose(
            geometry, ref["geometry"][j], rtol=0.0,
            atol=REFERENCE_GEOMETRY_TOLERANCE_PX
            + REFERENCE_SPREAD_FACTOR * ref["rounding_spread_px"][j], err_msg=what)
        assert quality.ok == ref["ok"][j], what
        if stable[j]:
            worst_stable_k = max(worst_stable_k,
                                 float(np.max(np.abs(contour - ref["contours"][j]))))
            worst_px = max(worst_px, float(np.max(np.abs(geometry - ref["geometry"][j]))))
    print(f"{int(stable.sum())} numerically stable frames: largest difference from the "
          f"reference {worst_stable_k:.2e} K, {worst_px:.2e} px")


if __name__ == "__main__" and "--write-reference" in sys.argv:
    write_contour_reference()
    print(f"wrote {REFERENCE}")
