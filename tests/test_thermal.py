"""Checks of the FE heat conduction against analytic solutions and conservation laws."""

from __future__ import annotations

import numpy as np
import pytest

from sim_plant.material import (
    KELVIN_OFFSET,
    STEFAN_BOLTZMANN_W_PER_M2_K4,
    ThermalProperties,
)
from sim_plant.mesh import Mesh, build_mesh
from sim_plant.thermal import (
    BoundaryConditions,
    ThermalSolver,
    edges_on_plane,
    exterior_edge_sides,
    exterior_edges,
    forging_contact,
    free_in_air,
    friction_flux_w_m2,
    resting_on_lower_die,
    volumetric_enthalpy_j_m3,
)
from tests.analytic import bessel_cylinder

RADIUS_M = 0.05
HEIGHT_M = 0.15
CONSTANT = ThermalProperties(rho_slope=0.0, cp_slope=0.0)  # rho cp = 7960 * 560


@pytest.fixture(scope="module")
def mesh() -> Mesh:
    return build_mesh(RADIUS_M, HEIGHT_M, refine=2)


def outer_only(mesh: Mesh, h: float, sink_c: float) -> BoundaryConditions:
    """Convective outer radius, insulated top and bottom (a slice of a long cylinder)."""
    edges = mesh.boundary_edges("outer")
    n = len(edges)
    return BoundaryConditions(
        edges=edges,
        h_w_m2_k=np.full(n, h),
        sink_c=np.full(n, sink_c),
        emissivity=np.zeros(n),
        radiation_ambient_c=sink_c,
    )


def insulated() -> BoundaryConditions:
    return BoundaryConditions(
        edges=np.zeros((0, 2), dtype=np.intp),
        h_w_m2_k=np.zeros(0),
        sink_c=np.zeros(0),
        emissivity=np.zeros(0),
        radiation_ambient_c=25.0,
    )


def deformed(mesh: Mesh, strain: float) -> np.ndarray:
    """Upset-like configuration: height reduced, volume kept, with some barrelling."""
    r0, z0 = mesh.coords0[:, 0], mesh.coords0[:, 1]
    squeeze = np.exp(-strain)
    bulge = 1.0 + 0.3 * strain * np.sin(np.pi * z0 / HEIGHT_M)
    return np.stack([r0 / np.sqrt(squeeze) * bulge, z0 * squeeze], axis=1)


# --------------------------------------------------------------------------- 1. analytic


def test_long_cylinder_matches_bessel_series(mesh: Mesh) -> None:
    h, t0, sink = 500.0, 1000.0, 25.0
    rho_cp = float(CONSTANT.volumetric_heat_capacity(np.array(0.0)))
    k = CONSTANT.conductivity_w_m_k
    biot = h * RADIUS_M / k
    solver = ThermalSolver(mesh, CONSTANT)
    bc = outer_only(mesh, h, sink)
    temp = np.full(mesh.n_nodes, t0)
    centre = mesh.boundary_nodes("axis")
    surface = mesh.boundary_nodes("outer")
    elapsed = 0.0
    for time_s in (60.0, 200.0, 400.0):
        temp = solver.simulate_interval(temp, time_s - elapsed, bc, dt_max_s=2.0).temperature_c
        elapsed = time_s
        fourier = k / rho_cp * time_s / RADIUS_M**2
        exact = sink + (t0 - sink) * bessel_cylinder(np.array([0.0, 1.0]), fourier, biot)
        for nodes, expected in ((centre, exact[0]), (surface, exact[1])):
            drop = t0 - expected
            assert drop > 20.0  # a meaningful comparison
            # z-independent (insulated ends) and within 1 % of the drop.
            assert np.ptp(temp[nodes]) < 1e-6 * drop
            assert abs(temp[nodes].mean() - expected) < 0.01 * drop, (time_s, nodes[0])


def test_trbdf2_is_second_order_and_backward_euler_first(mesh: Mesh) -> None:
    solver = ThermalSolver(mesh, CONSTANT)
    bc = outer_only(mesh, 2000.0, 25.0)
    temp0 = np.full(mesh.n_nodes, 1000.0)

    def run(scheme: str, dt: float) -> np.ndarray:
        temp = temp0.copy()
        for _ in range(round(40.0 / dt)):
            temp = solver.step(temp, dt, bc, scheme=scheme).temperature_c  # type: ignore[arg-type]
        return temp

    ref = run("trbdf2", 0.25)
    for scheme, order in (("trbdf2", 2.0), ("be", 1.0)):
        e_coarse = np.abs(run(scheme, 8.0) - ref).max()
        e_fine = np.abs(run(scheme, 4.0) - ref).max()
        assert np.log2(e_coarse / e_fine) == pytest.approx(order, abs=0.3), scheme


def test_steady_state_with_uniform_source(mesh: Mesh) -> None:
    """T(r) = T_inf + Q R / (2 h) + Q (R^2 - r^2) / (4 k): checks K, the 2 pi r weights and the
    source together (an infinitely long step of backward Euler is the steady equation)."""
    q, h, sink = 2.0e6, 800.0, 25.0
    k = CONSTANT.conductivity_w_m_k
    solver = ThermalSolver(mesh, CONSTANT)
    res = solver.step(
        np.full(mesh.n_nodes, sink),
        1e12,
        outer_only(mesh, h, sink),
        volumetric_w_m3=np.full((mesh.n_elements, 4), q),
    )
    r = mesh.coords0[:, 0]
    exact = sink + q * RADIUS_M / (2.0 * h) + q * (RADIUS_M**2 - r**2) / (4.0 * k)
    rise = exact.max() - sink
    assert np.abs(res.temperature_c - exact).max() < 2e-3 * rise
    # In steady state the boundary takes out what the source puts in.
    assert res.boundary_heat_w == pytest.approx(-res.source_heat_w, rel=1e-6)
    assert res.source_heat_w == pytest.approx(q * np.pi * RADIUS_M**2 * HEIGHT_M, rel=1e-12)


def test_boundary_heat_flow_of_an_isothermal_billet(mesh: Mesh) -> None:
    """Independent check of the surface integrals: q (2 pi R H + 2 pi R^2) in air."""
    props = ThermalProperties()
    solver = ThermalSolver(mesh, props)
    temp = 1150.0
    res = solver.step(np.full(mesh.n_nodes, temp), 1e-9, free_in_air(mesh, props))
    tk, ta = temp + KELVIN_OFFSET, props.ambient_c + KELVIN_OFFSET
    flux = props.h_conv_w_m2_k * (temp - props.ambient_c)
    flux += props.emissivity * STEFAN_BOLTZMANN_W_PER_M2_K4 * (tk**4 - ta**4)
    area = 2.0 * np.pi * RADIUS_M * HEIGHT_M + 2.0 * np.pi * RADIUS_M**2
    assert res.boundary_heat_w == pytest.approx(-flux * area, rel=1e-9)
    sides = exterior_edge_sides(mesh)
    top = res.edge_heat_w[sides["top"]].sum()
    assert top == pytest.approx(-flux * np.pi * RADIUS_M**2, rel=1e-9)


# --------------------------------------------------------------------------- 2. energy


@pytest.mark.parametrize("scheme", ["be", "trbdf2"])
def test_energy_conservation_on_a_deforming_mesh(mesh: Mesh, scheme: str) -> None:
    """Radiation, T-dependent rho cp and k, contact, sources, a new mesh every step."""
    props = ThermalProperties()

    def conductivity(temp_c: np.ndarray) -> np.ndarray:
        return 20.0 + 0.01 * temp_c

    solver = ThermalSolver(mesh, props, conductivity=conductivity)
    r, z = mesh.coords0[:, 0], mesh.coords0[:, 1]
    temp = 1150.0 + 50.0 * (1.0 - (r / RADIUS_M) ** 2) - 30.0 * z / HEIGHT_M
    base = forging_contact(mesh, props)
    rng = np.random.default_rng(3)
    for i in range(8):
        coords = deformed(mesh, 0.3 * (i + 1) / 8)
        folded = edges_on_plane(coords, base.edges, 0.0, 0.004)  # lateral edges near the die
        bc = base.with_contact(folded, props.h_contact_forging_w_m2_k, props.die_c)
        volumetric = rng.uniform(0.0, 5e8, size=(mesh.n_elements, 4))
        surface = np.zeros(len(bc.edges))
        surface[exterior_edge_sides(mesh)["top"]] = friction_flux_w_m2(
            np.full(mesh.nr, 40e6), np.linspace(0.0, 0.5, mesh.nr), props
        )
        before = solver.enthalpy_j(temp, coords)
        res = solver.step(
            temp,
            0.008,
            bc,
            coords=coords,
            volumetric_w_m3=volumetric,
            surface_flux_w_m2=surface,
            scheme=scheme,  # type: ignore[arg-type]
        )
        change = solver.enthalpy_j(res.temperature_c) - before
        inflow = 0.008 * (res.boundary_heat_w + res.source_heat_w)
        assert abs(change - inflow) < 1e-6 * abs(change)
        assert res.edge_heat_w.sum() == pytest.approx(res.boundary_heat_w, rel=1e-12)
        temp = res.temperature_c
    assert solver.assembly_count == 9


def test_energy_conservation_over_a_wait_with_radiation(mesh: Mesh) -> None:
    props = ThermalProperties()
    solver = ThermalSolver(mesh, props)
    coords = deformed(mesh, 0.3)
    temp = np.full(mesh.n_nodes, 1250.0)
    temp = solver.step(temp, 0.1, forging_contact(mesh, props), coords=coords).temperature_c
    before = solver.enthalpy_j(temp)
    res = solver.simulate_interval(temp, 30.0, resting_on_lower_die(mesh, props))
    change = solver.enthalpy_j(res.temperature_c) - before
    assert change < 0.0
    assert abs(change - res.boundary_energy_j) < 1e-6 * abs(change)
    assert res.edge_energy_j.sum() == pytest.approx(res.boundary_energy_j, rel=1e-12)
    die = res.edge_energy_j[exterior_edge_sides(mesh)["bottom"]].sum()
    assert change < die < 0.0  # the resting contact takes a large share, not all


# --------------------------------------------------------------------------- 3. sources


@pytest.mark.parametrize("props", [CONSTANT, ThermalProperties()], ids=["constant", "T-dep"])
def test_uniform_source_in_an_insulated_body(mesh: Mesh, props: ThermalProperties) -> None:
    q, dt, n_steps, t0 = 3.0e7, 0.5, 6, 900.0
    solver = ThermalSolver(mesh, props, newton_tol_k=1e-9)  # exact up to Newton's tolerance
    temp = np.full(mesh.n_nodes, t0)
    coords = deformed(mesh, 0.5)  # exact on any mesh: every node sees the same source density
    for _ in range(n_steps):
        temp = solver.step(
            temp, dt, insulated(), coords=coords, volumetric_w_m3=np.full((mesh.n_elements, 4), q)
        ).temperature_c
    assert np.ptp(temp) < 1e-9
    if props is CONSTANT:
        rho_cp = float(props.volumetric_heat_capacity(np.array(t0)))
        assert temp[0] == pytest.approx(t0 + q * n_steps * dt / rho_cp, rel=1e-12)
    gained = volumetric_enthalpy_j_m3(props, temp[:1]) - volumetric_enthalpy_j_m3(
        props, np.array([t0])
    )
    assert gained[0] == pytest.approx(q * n_steps * dt, rel=1e-10)


def test_enthalpy_is_the_integral_of_rho_cp() -> None:
    props = ThermalProperties()
    temp = np.array([0.0, 500.0, 1234.5])
    a, b = props.rho0_kg_m3, props.rho_slope
    c, d = props.cp0_j_kg_k, props.cp_slope
    exact = a * c * temp + (a * d + b * c) * temp**2 / 2.0 + b * d * temp**3 / 3.0
    assert volumetric_enthalpy_j_m3(props, temp) == pytest.approx(exact, rel=1e-13)


# --------------------------------------------------------------------------- 4. sanity


def test_forging_contact_is_mirror_symmetric(mesh: Mesh) -> None:
    props = ThermalProperties()
    solver = ThermalSolver(mesh, props)
    temp = np.full(mesh.n_nodes, 1200.0)
    bc = forging_contact(mesh, props)
    for _ in range(10):
        temp = solver.step(temp, 0.01, bc).temperature_c
    grid = temp.reshape(mesh.nz + 1, mesh.nr + 1)
    assert np.abs(grid - grid[::-1]).max() < 1e-9
    assert grid.min() < 1150.0  # the dies chill the faces
    assert grid[:, 0].max() <= 1200.0 + 1e-9  # no overshoot anywhere
    assert grid.max() <= 1200.0 + 1e-9


def test_contact_helpers(mesh: Mesh) -> None:
    props = ThermalProperties()
    sides = exterior_edge_sides(mesh)
    edges = exterior_edges(mesh)
    assert len(edges) == 2 * mesh.nr + mesh.nz
    air, rest, forge = (
        f(mesh, props) for f in (free_in_air, resting_on_lower_die, forging_contact)
    )
    assert np.all(air.emissivity == props.emissivity)
    assert np.all(rest.h_w_m2_k[sides["bottom"]] == props.h_contact_resting_w_m2_k)
    assert np.all(rest.emissivity[sides["bottom"]] == 0.0)
    assert np.all(rest.h_w_m2_k[sides["top"]] == props.h_conv_w_m2_k)
    assert np.all(forge.sink_c[sides["top"]] == props.die_c)
    assert np.all(forge.h_w_m2_k[sides["outer"]] == props.h_conv_w_m2_k)
    # Lateral edges folded onto the lower die: more heat leaves than without them.
    coords = deformed(mesh, 0.3)  # outer nodes at z = 0, 2.8, 5.6 mm, ...
    folded = edges_on_plane(coords, forge.edges, 0.0, 3e-3)
    assert folded[sides["outer"]].sum() == 1 and folded[sides["bottom"]].all()
    more = forge.with_contact(folded, props.h_contact_forging_w_m2_k, props.die_c)
    temp = np.full(mesh.n_nodes, 1200.0)
    solver = ThermalSolver(mesh, props)
    base = solver.step(temp, 0.01, forge, coords=coords).boundary_heat_w
    extra = solver.step(temp, 0.01, more, coords=coords).boundary_heat_w
    assert extra < base < 0.0


def test_wait_schedule_accuracy_history_and_cache(mesh: Mesh) -> None:
    props = ThermalProperties()
    solver = ThermalSolver(mesh, props)
    temp = np.full(mesh.n_nodes, 1200.0)
    forge = forging_contact(mesh, props)
    for _ in range(15):
        temp = solver.step(temp, 0.007, forge).temperature_c
    rest = resting_on_lower_die(mesh, props)
    fast = solver.simulate_interval(temp, 30.0, rest, record="gauss")
    assert fast.n_steps <= 15
    assert sum(dt for dt, _ in fast.history) == pytest.approx(30.0, rel=1e-12)
    assert fast.history[-1][1].shape == (mesh.n_elements, 4)
    fine = solver.simulate_interval(
        temp, 30.0, rest, dt_initial_s=0.002, growth=1.1, dt_max_s=0.1, record="nodes"
    )
    assert np.abs(fast.temperature_c - fine.temperature_c).max() < 0.5
    assert np.array_equal(fine.history[-1][1], fine.temperature_c)
    # Same coordinates (even a copy) reuse the assembly; only the stroke steps assembled.
    assembled = solver.assembly_count
    solver.step(temp, 1.0, rest, coords=mesh.coords0.copy())
    assert solver.assembly_count == assembled == 1
