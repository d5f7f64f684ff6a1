"""Rigid-viscoplastic upsetting against analytic references and conservation laws."""

from __future__ import annotations

import numpy as np
import pytest

from deepforge_ros.layout import N_COLS, N_ROWS
from sim_plant.mechanics import (
    FREE_SURFACE,
    LOWER_DIE,
    UPPER_DIE,
    IncrementResult,
    StrokeResult,
    StrokeSolver,
    find_contact,
    gauss_to_nodes,
    nodal_eqplast,
    output_eqplast,
    run_stroke,
)
from sim_plant.mesh import GAUSS_2X2, FloatArray, IntArray, Mesh, build_mesh, quadrature
from sim_plant.thermal import exterior_edges

RADIUS_M = 0.05
HEIGHT_M = 0.15
FLOW_STRESS_MPA = 100.0
STROKES = (0.3, 0.3, 0.4)
UPSETTING_TIME_S = 0.1
TEMPERATURE_C = 1150.0
GRAIN_UM = 70.0


def perfectly_plastic(
    strain: FloatArray, strain_rate: FloatArray, temperature_k: FloatArray, grain_um: FloatArray
) -> FloatArray:
    """Rate- and strain-independent flow stress (the slab method's material)."""
    return np.full_like(strain_rate, FLOW_STRESS_MPA)


def forge(mesh: Mesh, solver: StrokeSolver, strokes: tuple[float, ...]) -> list[StrokeResult]:
    coords = mesh.coords0
    strain = np.zeros((mesh.n_elements, 4))
    out = []
    for eps in strokes:
        res = run_stroke(solver, coords, strain, eps, UPSETTING_TIME_S, TEMPERATURE_C, GRAIN_UM)
        coords, strain = res.coords_m, res.strain_gp
        out.append(res)
    return out


def volume(mesh: Mesh, coords: FloatArray) -> float:
    return float(np.sum(quadrature(coords, mesh.elements, GAUSS_2X2).dvol))


def edge_area(coords: FloatArray, edges: IntArray) -> FloatArray:
    """Area of the surfaces of revolution of straight edges (exact: r is linear along them)."""
    x = coords[edges]
    length = np.linalg.norm(x[:, 1] - x[:, 0], axis=1)
    return np.asarray(2.0 * np.pi * x[:, :, 0].mean(axis=1) * length, dtype=np.float64)


def mean_die_pressure(inc: IncrementResult) -> tuple[float, float, float]:
    """(die force / contact area, contact diameter, height) on the mid-increment shape."""
    mid = inc.coords_mid_m
    radius = float(mid[inc.contact.upper_nodes, 0].max())
    height = float(mid[:, 1].max())
    return inc.die_force_n / (np.pi * radius**2), 2.0 * radius, height


def slab_pressure_ratio(m: float, diameter: float, height: float) -> float:
    return 1.0 + m * diameter / (3.0 * np.sqrt(3.0) * height)


def outer_radius(mesh: Mesh, coords: FloatArray) -> FloatArray:
    return np.asarray(coords[mesh.boundary_nodes("outer"), 0], dtype=np.float64)


@pytest.fixture(scope="module")
def mesh() -> Mesh:
    return build_mesh(RADIUS_M, HEIGHT_M, refine=2)


@pytest.fixture(scope="module")
def frictionless(mesh: Mesh) -> StrokeResult:
    return forge(mesh, StrokeSolver(mesh, friction_factor=0.0), (0.3,))[0]


@pytest.fixture(scope="module")
def lubricated(mesh: Mesh) -> list[StrokeResult]:
    """Three strokes with the real (Garofalo) flow law, m = 0.3."""
    return forge(mesh, StrokeSolver(mesh, friction_factor=0.3), STROKES)


@pytest.fixture(scope="module")
def plastic_runs(mesh: Mesh) -> dict[float, list[StrokeResult]]:
    """Perfectly plastic billet: one stroke with m = 0.3, three strokes with m = 0.7."""
    return {
        m: forge(mesh, StrokeSolver(mesh, flow_stress_mpa=perfectly_plastic, friction_factor=m),
                 strokes)
        for m, strokes in ((0.3, (0.3,)), (0.7, STROKES))
    }


def test_frictionless_upsetting_is_homogeneous(mesh: Mesh, frictionless: StrokeResult) -> None:
    x0 = mesh.coords0
    x = frictionless.coords_m
    h = frictionless.die_top_z_m
    assert h == pytest.approx(HEIGHT_M * np.exp(-0.3), rel=1e-9)
    assert np.allclose(x[:, 0], x0[:, 0] * np.sqrt(HEIGHT_M / h), rtol=5e-3, atol=1e-12)
    assert np.allclose(x[:, 1], x0[:, 1] * h / HEIGHT_M, rtol=5e-3, atol=1e-9)
    # Homogeneous strain equals the true height strain everywhere (time-integrated rates).
    assert np.allclose(frictionless.strain_gp, np.log(HEIGHT_M / h), rtol=1e-2)
    assert np.ptp(outer_radius(mesh, x)) < 1e-5


def test_volume_conserved_over_three_strokes(mesh: Mesh, lubricated: list[StrokeResult]) -> None:
    v0 = np.pi * RADIUS_M**2 * HEIGHT_M
    assert volume(mesh, lubricated[-1].coords_m) == pytest.approx(v0, rel=5e-3)
    total_strain = sum(STROKES)
    assert lubricated[-1].die_top_z_m == pytest.approx(HEIGHT_M * np.exp(-total_strain))


def disc_pressures(height_m: float, m: float) -> list[tuple[float, float]]:
    """(p / sigma, upper-bound friction term) per increment of a 10 % stroke of a flat disc."""
    disc = build_mesh(RADIUS_M, height_m, refine=2)
    solver = StrokeSolver(disc, flow_stress_mpa=perfectly_plastic, friction_factor=m)
    res = run_stroke(solver, disc.coords0, 0.0, 0.1, UPSETTING_TIME_S, TEMPERATURE_C,
                     GRAIN_UM, n_increments=10)
    out = []
    for inc in res.increments:
        p, d, h = mean_die_pressure(inc)
        out.append((p / (FLOW_STRESS_MPA * 1e6), slab_pressure_ratio(m, d, h) - 1.0))
    return out


def test_frictionless_disc_pressure_is_the_flow_stress() -> None:
    for ratio, term in disc_pressures(0.02, 0.0):
        assert term == 0.0
        assert ratio == pytest.approx(1.0, abs=1e-3)  # measured 1.0000


# d/h = 10 and 5. Reference: the load of the homogeneous velocity field with shear friction
# (Avitzur's upper bound, also the slab method), F / (A sigma) = 1 + m d / (3 sqrt(3) h). That
# field is linear, so the Q4 space contains it: the FE load can only be lower (a better
# kinematically admissible field), and the gap closes as m h / d -> 0. Measured FE friction term
# over the formula's: 0.991 / 0.974 / 0.935 (d/h 10) and 0.983 / 0.946-0.966 / 0.867-0.896
# (d/h 5) for m = 0.1 / 0.3 / 0.7; the same at refine 4 (mesh-converged).
@pytest.mark.parametrize(("height_m", "m", "lowest"), [
    (0.01, 0.1, 0.97), (0.01, 0.3, 0.95), (0.01, 0.7, 0.90),
    (0.02, 0.1, 0.95), (0.02, 0.3, 0.90), (0.02, 0.7, 0.83),
])
def test_disc_friction_load_matches_the_upper_bound(height_m: float, m: float,
                                                     lowest: float) -> None:
    frictionless = disc_pressures(height_m, 0.0)
    runs = disc_pressures(height_m, m)
    for (ratio, term), (ratio0, _) in zip(runs, frictionless, strict=True):
        assert term > 0.09  # friction is a visible part of the load (10-137 %)
        friction = ratio - ratio0  # what friction adds to the same stroke without it
        # Never above the upper bound (0.5 % for the arctan regularisation and quadrature),
        # and within a few per cent below it: m = 0 (friction 0) and a friction term 10 % off
        # both fail.
        assert lowest * term <= friction <= 1.005 * term, (ratio, ratio0, term)


def test_disc_friction_gap_to_the_upper_bound_grows_with_m_h_over_d() -> None:
    """The homogeneous field is exact as m h / d -> 0: the FE's shortfall shrinks with it."""
    shortfall = {}
    for height_m, m in ((0.01, 0.1), (0.01, 0.3), (0.02, 0.3), (0.02, 0.7)):
        (ratio, term), (ratio0, _) = disc_pressures(height_m, m)[0], disc_pressures(
            height_m, 0.0)[0]
        shortfall[height_m, m] = 1.0 - (ratio - ratio0) / term
    assert 0.0 < shortfall[0.01, 0.1] < shortfall[0.01, 0.3] < shortfall[0.02, 0.3]
    assert shortfall[0.02, 0.3] < shortfall[0.02, 0.7]


@pytest.mark.parametrize("m", [0.3, 0.7])
def test_billet_pressure_and_barrelling(
    mesh: Mesh, plastic_runs: dict[float, list[StrokeResult]], m: float
) -> None:
    stroke = plastic_runs[m][0]
    p, d, h = mean_die_pressure(stroke.increments[0])  # still a cylinder
    ratio = p / (FLOW_STRESS_MPA * 1e6)
    term = slab_pressure_ratio(m, d, h) - 1.0  # 0.039 / 0.091 for d/h = 0.67
    # A tall billet barrels at once, so the face pressure is no clean friction measure (the
    # disc tests above are); it must still stay below the homogeneous field's load (rigorous)
    # and show friction: measured 1.019 (m = 0.3) against 1.0000 without friction.
    assert 1.01 < ratio <= 1.0 + 1.005 * term
    if m == 0.7:
        p3 = mean_die_pressure(plastic_runs[0.3][0].increments[0])[0]
        assert p > p3  # more friction, more load
    r_outer = outer_radius(mesh, stroke.coords_m)
    bulge = r_outer[mesh.nz // 2] - max(r_outer[0], r_outer[-1])
    assert bulge > 0.1 * RADIUS_M  # 5 mm and more on a 50 mm radius
    # Mid-height radius beyond the homogeneous one: the barrel, not just a smaller face.
    assert r_outer[mesh.nz // 2] > RADIUS_M * np.exp(0.15) * 1.02


def test_power_balance(
    mesh: Mesh, lubricated: list[StrokeResult], plastic_runs: dict[float, list[StrokeResult]]
) -> None:
    largest_friction_share = 0.0
    for run in (lubricated, plastic_runs[0.7]):
        for inc in (i for stroke in run for i in stroke.increments):
            q = quadrature(inc.coords_mid_m, mesh.elements, GAUSS_2X2)
            plastic_w = float(np.sum(inc.plastic_power_gp_w_m3 * q.dvol))
            c = inc.contact
            friction_w = float(
                np.sum(inc.friction_power_lower_w_m2 * edge_area(inc.coords_mid_m, c.lower_edges))
                + np.sum(inc.friction_power_upper_w_m2
                         * edge_area(inc.coords_mid_m, c.upper_edges)))
            press_w = inc.die_force_n * inc.die_speed_m_s
            assert plastic_w + friction_w == pytest.approx(press_w, rel=0.02)
            assert inc.lower_die_force_n == pytest.approx(inc.die_force_n, rel=1e-3)
            assert np.all(inc.friction_power_upper_w_m2 >= 0.0)
            largest_friction_share = max(largest_friction_share, friction_w / press_w)
    assert largest_friction_share > 0.05  # friction power matters in the balance


def test_dead_metal_zone(mesh: Mesh, plastic_runs: dict[float, list[StrokeResult]],
                         frictionless: StrokeResult) -> None:
    final = plastic_runs[0.7][-1]
    eq = output_eqplast(mesh, final.coords_m, final.strain_gp)  # the state's 21 x 11 nodes
    assert eq.shape == (N_ROWS, N_COLS)
    centre = eq[N_ROWS // 2, 0]
    assert centre > sum(STROKES)  # strain concentrates in the core
    for face_row in (0, N_ROWS - 1):  # die-face centres
        assert eq[face_row, 0] < 0.1 * centre
    # Without friction there is no dead zone at all.
    eq0 = nodal_eqplast(mesh, frictionless.coords_m, frictionless.strain_gp)
    assert np.allclose(eq0, 0.3, rtol=1e-2)


def test_side_folding_adds_die_contact(plastic_runs: dict[float, list[StrokeResult]],
                                       mesh: Mesh) -> None:
    final = plastic_runs[0.7][-1]
    contact = find_contact(mesh, final.coords_m, final.die_top_z_m)
    outer = mesh.boundary_nodes("outer")
    folded_top = np.setdiff1d(contact.upper_nodes, mesh.boundary_nodes("top"))
    assert len(folded_top) > 0 and np.all(np.isin(folded_top, outer))
    assert np.allclose(final.coords_m[folded_top, 1], final.die_top_z_m)
    # Folded nodes lie beyond the original top face, and carry friction edges.
    top_face_r = final.coords_m[mesh.boundary_nodes("top"), 0].max()
    assert final.coords_m[folded_top, 0].min() > top_face_r
    assert len(contact.upper_edges) > mesh.nr
    # Per-edge classification in the thermal solver's exterior-edge order.
    exterior = exterior_edges(mesh)
    assert np.array_equal(contact.upper_edges, exterior[contact.exterior_die == UPPER_DIE])
    assert np.array_equal(contact.lower_edges, exterior[contact.exterior_die == LOWER_DIE])
    assert np.array_equal(contact.free_edges, exterior[contact.exterior_die == FREE_SURFACE])
    inc = final.increments[-1]
    assert inc.friction_power_w_m2.shape == (len(exterior),)
    assert np.all(inc.friction_power_w_m2[inc.contact.exterior_die == FREE_SURFACE] == 0.0)


def test_gauss_to_nodes_is_exact_for_linear_fields(mesh: Mesh) -> None:
    q = quadrature(mesh.coords0, mesh.elements, GAUSS_2X2)
    field_gp = 2.0 + 30.0 * q.r - 7.0 * q.z
    nodal = gauss_to_nodes(mesh, mesh.coords0, field_gp)
    expected = 2.0 + 30.0 * mesh.coords0[:, 0] - 7.0 * mesh.coords0[:, 1]
    assert np.allclose(nodal, expected, rtol=0, atol=1e-12)


def test_warm_start_does_not_change_the_answer() -> None:
    coarse = build_mesh(RADIUS_M, HEIGHT_M, refine=1)
    solver = StrokeSolver(coarse, friction_factor=0.7)
    first = run_stroke(solver, coarse.coords0, 0.0, 0.3, 0.1, 1200.0, 70.0)
    again = run_stroke(solver, coarse.coords0, 0.0, 0.3, 0.1, 1200.0, 70.0)  # cached start
    fresh = run_stroke(StrokeSolver(coarse, friction_factor=0.7), coarse.coords0, 0.0, 0.3,
                       0.1, 1200.0, 70.0)
    assert np.allclose(again.coords_m, fresh.coords_m, rtol=0, atol=1e-6)
    assert np.allclose(first.coords_m, fresh.coords_m, rtol=0, atol=1e-9)
    assert sum(i.newton_iterations for i in again.increments) < sum(
        i.newton_iterations for i in fresh.increments)


def test_invalid_friction_factor_rejected(mesh: Mesh) -> None:
    with pytest.raises(ValueError, match="friction factor"):
        StrokeSolver(mesh, friction_factor=1.5)
