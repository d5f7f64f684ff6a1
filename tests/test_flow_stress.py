"""The plant's flow stress law (sim_plant.material.FlowStressLaw) against its formulas.

The formulas are evaluated here by hand (math, scalars) from the constants written out in this
file, so a wrong exponent, activation energy or unit in the law fails a test, and so does a
change of a shipped constant (the shipped soft sensor is trained on these values):

    Z       = eps_dot exp(Q / (R T)),                       Q = 380 kJ/mol
    sigma_p = asinh((Z / A)^(1/n)) / alpha,                 A = 4.05e14 1/s, n = 4.8,
                                                            alpha = 0.012 1/MPa
    eps_p   = a_p d0^0.5 Z^0.15,                            a_p = 4.9e-4
    sigma   = sigma_p (1 - 0.6 exp(-3 eps / eps_p))         eps < eps_p, sigma_p beyond.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_plant.material import DEFAULT_MATERIAL, FlowStressLaw
from sim_plant.mechanics import StrokeSolver, run_stroke
from sim_plant.mesh import build_mesh

R = 8.314462618  # J/(mol K)
Q = 380e3
A = 4.05e14
N = 4.8
ALPHA = 0.012
A_P = 4.9e-4
LAW = DEFAULT_MATERIAL.flow  # what the plant forges with

# (strain rate 1/s, temperature C, grain um): the plant's range (strokes of 0.1-1 s, 900-1250 C)
POINTS = [(10.0, 1000.0, 70.0), (3.0, 1200.0, 70.0), (3.0, 1000.0, 28.6), (0.1, 900.0, 40.0),
          (30.0, 1250.0, 70.0)]


def z_hand(rate: float, temp_c: float, q: float = Q) -> float:
    return rate * math.exp(q / (R * (temp_c + 273.15)))


def sigma_p_hand(rate: float, temp_c: float) -> float:
    return math.asinh((z_hand(rate, temp_c) / A) ** (1.0 / N)) / ALPHA


def eps_p_hand(rate: float, temp_c: float, grain_um: float, q: float = Q) -> float:
    return A_P * math.sqrt(grain_um) * z_hand(rate, temp_c, q) ** 0.15


def sigma_hand(strain: float, rate: float, temp_c: float, grain_um: float) -> float:
    sp, ep = sigma_p_hand(rate, temp_c), eps_p_hand(rate, temp_c, grain_um)
    return sp * (1.0 - 0.6 * math.exp(-3.0 * strain / ep)) if strain < ep else sp


def law_sigma(strain: float, rate: float, temp_c: float, grain_um: float) -> float:
    return float(LAW.flow_stress_mpa(np.array(strain), np.array(rate),
                                     np.array(temp_c + 273.15), np.array(grain_um)))


def test_shipped_constants_are_the_ones_written_here() -> None:
    assert (LAW.q_def_j_per_mol, LAW.a_f_per_s, LAW.n_f, LAW.alpha_per_mpa, LAW.a_p) == (
        Q, A, N, ALPHA, A_P)
    assert (LAW.hardening_drop, LAW.hardening_rate, LAW.critical_strain_ratio) == (0.6, 3.0, 0.8)


def test_peak_stress_is_140_mpa_at_1000_c_and_10_per_s() -> None:
    """The calibration point the constant A is tagged with (material.py)."""
    sigma = float(LAW.peak_stress_mpa(np.array(10.0), np.array(1273.15)))
    assert sigma == pytest.approx(140.0, abs=0.5)  # hand: 139.97 MPa
    assert sigma == pytest.approx(sigma_p_hand(10.0, 1000.0), rel=1e-12)


@pytest.mark.parametrize(("rate", "temp_c", "grain_um"), POINTS)
def test_zener_hollomon_peak_stress_and_peak_strain(rate: float, temp_c: float,
                                                    grain_um: float) -> None:
    t_k = np.array(temp_c + 273.15)
    assert float(LAW.zener_hollomon(np.array(rate), t_k)) == pytest.approx(
        z_hand(rate, temp_c), rel=1e-12)
    assert float(LAW.peak_stress_mpa(np.array(rate), t_k)) == pytest.approx(
        sigma_p_hand(rate, temp_c), rel=1e-12)
    assert float(LAW.peak_strain(np.array(rate), t_k, np.array(grain_um))) == pytest.approx(
        eps_p_hand(rate, temp_c, grain_um), rel=1e-12)


@pytest.mark.parametrize(("rate", "temp_c", "grain_um"), POINTS)
def test_flow_curve_matches_the_hardening_transient(rate: float, temp_c: float,
                                                    grain_um: float) -> None:
    ep = eps_p_hand(rate, temp_c, grain_um)
    sp = sigma_p_hand(rate, temp_c)
    for fraction in (0.0, 0.1, 0.33, 0.7, 0.999, 1.0, 1.5, 3.0):
        strain = fraction * ep
        assert law_sigma(strain, rate, temp_c, grain_um) == pytest.approx(
            sigma_hand(strain, rate, temp_c, grain_um), rel=1e-12), fraction
    assert law_sigma(0.0, rate, temp_c, grain_um) == pytest.approx(0.4 * sp, rel=1e-12)
    # Vectorised over mixed points, below and beyond the peak, as the FE calls it.
    strains = np.array([0.0, 0.5 * ep, 2.0 * ep])
    out = LAW.flow_stress_mpa(strains, np.full(3, rate), np.full(3, temp_c + 273.15),
                              np.full(3, grain_um))
    assert out.shape == (3,)
    np.testing.assert_allclose(
        out, [sigma_hand(float(s), rate, temp_c, grain_um) for s in strains], rtol=1e-12)


def test_flow_stress_falls_with_temperature_and_rises_with_rate() -> None:
    strain = 0.2
    by_t = [law_sigma(strain, 3.0, t, 70.0) for t in (900.0, 1000.0, 1100.0, 1200.0)]
    assert np.all(np.diff(by_t) < 0.0)
    by_rate = [law_sigma(strain, r, 1100.0, 70.0) for r in (0.1, 1.0, 10.0)]
    assert np.all(np.diff(by_rate) > 0.0)
    # Arrhenius: 1000 C at 10/s is as hard as 1100 C at 10 exp(Q/R (1/1273 - 1/1373)) /s.
    equivalent_rate = 10.0 * math.exp(Q / R * (1 / 1273.15 - 1 / 1373.15))
    assert float(LAW.peak_stress_mpa(np.array(equivalent_rate), np.array(1373.15))) == (
        pytest.approx(sigma_p_hand(10.0, 1000.0), rel=1e-12))


def test_the_stroke_solver_forges_with_this_law() -> None:
    """Frictionless, isothermal upsetting is homogeneous: F / A = sigma(eps, eps_dot, T, d0)."""
    mesh = build_mesh(0.05, 0.15, refine=1)
    temp_c, grain = 1100.0, 70.0
    res = run_stroke(StrokeSolver(mesh, friction_factor=0.0), mesh.coords0, 0.0, 0.3, 0.1,
                     temp_c, grain, n_increments=6)
    strain = 0.0
    for inc in res.increments:
        rate = float(np.mean(inc.strain_rate_gp_per_s))
        assert np.ptp(inc.strain_rate_gp_per_s) < 1e-6 * rate
        radius = float(inc.coords_mid_m[inc.contact.upper_nodes, 0].max())
        pressure_mpa = inc.die_force_n / (math.pi * radius**2) / 1e6
        assert pressure_mpa == pytest.approx(sigma_hand(strain, rate, temp_c, grain), rel=2e-3)
        strain += float(np.mean(inc.d_strain_gp))
    assert strain == pytest.approx(0.3, rel=1e-3)


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "sigma jumps by 3.0 % at eps_p: the transient reaches 1 - 0.6 exp(-3) = 0.970 sigma_p "
    "and the curve is capped at sigma_p beyond (material.py, flow_stress_mpa)"))
def test_flow_curve_is_continuous_at_the_peak_strain() -> None:
    for rate, temp_c, grain_um in POINTS:
        ep = eps_p_hand(rate, temp_c, grain_um)
        below = law_sigma(ep * (1.0 - 1e-9), rate, temp_c, grain_um)
        at = law_sigma(ep, rate, temp_c, grain_um)
        assert below == pytest.approx(at, rel=1e-3)


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "a_p = 4.9e-4 is Sellars' C-Mn peak-strain coefficient, fitted with Z built from "
    "Q_def = 312 kJ/mol; the law builds Z with Q = 380 kJ/mol: eps_p(1000 C, 3/s, 70 um) = 1.05 "
    "against 0.40 from Sellars' own pair (2.6x)"))
def test_peak_strain_agrees_with_sellars_c_mn_law() -> None:
    """Sellars' C-Mn peak strain: eps_p = 4.9e-4 d0^0.5 Z^0.15, Z = eps_dot exp(312 kJ / RT)."""
    reference = eps_p_hand(3.0, 1000.0, 70.0, q=312e3)
    assert reference == pytest.approx(0.40, abs=0.01)
    plant = float(LAW.peak_strain(np.array(3.0), np.array(1273.15), np.array(70.0)))
    assert plant == pytest.approx(reference, rel=0.15)


def test_an_own_law_reaches_the_solver() -> None:
    """A user's FlowStressLaw (another Material) is what the solver uses, not the preset."""
    soft = DEFAULT_MATERIAL.with_changes(flow=FlowStressLaw(a_f_per_s=4.05e15))
    mesh = build_mesh(0.05, 0.15, refine=1)
    runs = [run_stroke(StrokeSolver(mesh, material, friction_factor=0.0), mesh.coords0, 0.0,
                       0.1, 0.1, 1100.0, 70.0, n_increments=2).increments[-1]
            for material in (DEFAULT_MATERIAL, soft)]
    rate = float(np.mean(runs[0].strain_rate_gp_per_s))
    z = z_hand(rate, 1100.0)
    expected = math.asinh((z / 4.05e15) ** (1 / N)) / math.asinh((z / A) ** (1 / N))
    assert expected < 0.85  # a visible change
    assert runs[1].die_force_n / runs[0].die_force_n == pytest.approx(expected, rel=1e-3)
