"""Material and process constants of 18CrNiMo7-6 (DIN 1.6587): the plant's single source of truth.

Every constant carries its provenance tag: [L] literature form or value, [A] assumption or
calibration (only these may be re-calibrated). Units are SI unless the name says otherwise;
the microstructure laws use the customary units of their sources (grain size in um, time in s,
temperature in K). A user swaps in their own calibration by building another ``Material``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

GAS_CONSTANT_J_PER_MOL_K = 8.314462618  # [L] CODATA
STEFAN_BOLTZMANN_W_PER_M2_K4 = 5.670374419e-8  # [L] CODATA
KELVIN_OFFSET = 273.15


@dataclass(frozen=True)
class FlowStressLaw:
    """Garofalo / Zener-Hollomon flow stress with a Voce-type hardening transient.

    Peak stress: sigma_p = (1/alpha) asinh((Z/A_f)^(1/n_f)), Z = eps_dot exp(Q_def / (R T)).
    Peak strain: Sellars' C-Mn law eps_p = a_p d0^0.5 Z_p^0.15, with Z_p = eps_dot
    exp(Q_p / (R T)) built from the activation energy that law was fitted with (312 kJ/mol),
    not from Q_def: a_p and the exponent 0.15 only hold together with that Z_p.

    Hardening up to the peak (r = eps / eps_p, D = hardening_drop, k = hardening_rate):
    sigma = sigma_p (1 - D g(r) / g(0)) with g(r) = exp(-k r) - exp(-k) - k exp(-k) (1 - r),
    a Voce transient minus its tangent at the peak. So sigma(0) = (1 - D) sigma_p = 0.4 sigma_p,
    sigma(eps_p) = sigma_p and d sigma / d eps = 0 at eps_p (the peak is a maximum): value and
    slope are continuous there, and the curve rises monotonically below it.

    Beyond eps_p the stress stays at sigma_p. Limitation: the law has no dynamic
    recrystallization (DRX) softening branch, so past the peak it overestimates the flow stress
    of a steel that softens towards its lower DRX steady state; eps_c = 0.8 eps_p is only used
    to choose the metadynamic branch between strokes (microstructure.py).
    """

    q_def_j_per_mol: float = 380e3  # [A] typical 350-420 kJ/mol for Cr-Ni-Mo steels
    alpha_per_mpa: float = 0.012  # [A]
    n_f: float = 4.8  # [A]
    a_f_per_s: float = 4.05e14  # [A] sigma_p = 140 MPa at 1000 C, 10/s
    a_p: float = 4.9e-4  # [L] Sellars' C-Mn peak strain, with q_peak_strain_j_per_mol
    # [L] the activation energy of the Z that Sellars' C-Mn peak-strain law (a_p, Z^0.15) was
    # fitted with (C. M. Sellars, Mater. Sci. Technol. 6 (1990) 1072); eps_p = 0.40 at 1000 C,
    # 3/s, 70 um (1.05 when built with q_def)
    q_peak_strain_j_per_mol: float = 312e3
    critical_strain_ratio: float = 0.8  # [L] eps_c = 0.8 eps_p
    hardening_drop: float = 0.6  # [A] sigma(0) = (1 - 0.6) sigma_p
    hardening_rate: float = 3.0  # [A] Voce rate k of the transient in eps / eps_p

    def zener_hollomon(self, strain_rate: FloatArray, temperature_k: FloatArray) -> FloatArray:
        """Z = eps_dot exp(Q_def / (R T)) in 1/s (the peak stress's Z)."""
        return strain_rate * self._arrhenius(self.q_def_j_per_mol, temperature_k)

    def peak_strain_zener_hollomon(
        self, strain_rate: FloatArray, temperature_k: FloatArray
    ) -> FloatArray:
        """Z_p = eps_dot exp(Q_p / (R T)) in 1/s, the Z of the peak-strain law."""
        return strain_rate * self._arrhenius(self.q_peak_strain_j_per_mol, temperature_k)

    def peak_stress_mpa(self, strain_rate: FloatArray, temperature_k: FloatArray) -> FloatArray:
        """sigma_p = (1/alpha) asinh((Z/A)^(1/n)) in MPa."""
        return self._peak_stress_of_z(self.zener_hollomon(strain_rate, temperature_k))

    def peak_strain(
        self, strain_rate: FloatArray, temperature_k: FloatArray, grain_size_um: FloatArray
    ) -> FloatArray:
        """eps_p = a_p d0^0.5 Z_p^0.15 with Z_p from q_peak_strain_j_per_mol."""
        z = self.peak_strain_zener_hollomon(strain_rate, temperature_k)
        return self.a_p * np.sqrt(grain_size_um) * z**0.15

    def flow_stress_mpa(
        self,
        strain: FloatArray,
        strain_rate: FloatArray,
        temperature_k: FloatArray,
        grain_size_um: FloatArray,
    ) -> FloatArray:
        """sigma(eps): the tangent-corrected Voce transient below eps_p, sigma_p beyond."""
        return self.at_state(strain, temperature_k, grain_size_um)(strain_rate)

    def at_state(
        self, strain: FloatArray, temperature_k: FloatArray, grain_size_um: FloatArray
    ) -> Callable[[FloatArray], FloatArray]:
        """The flow stress (MPa) of one material state as a function of the strain rate alone.

        The FE solver evaluates the law many times per increment at a fixed strain,
        temperature and grain size (Newton iterations, line search, the rate-sensitivity
        difference): the Arrhenius factors and the grain-size term are computed once here.
        The result is bit-identical to ``flow_stress_mpa`` with the same arguments.
        """
        arrhenius = self._arrhenius(self.q_def_j_per_mol, temperature_k)
        arrhenius_p = self._arrhenius(self.q_peak_strain_j_per_mol, temperature_k)
        grain_term = self.a_p * np.sqrt(grain_size_um)
        k = self.hardening_rate
        tail = np.exp(-k)

        def g(r: FloatArray | float) -> FloatArray:
            return np.asarray(np.exp(-k * r) - tail - k * tail * (1.0 - r))

        g0 = g(0.0)

        def flow(strain_rate: FloatArray) -> FloatArray:
            sigma_p = self._peak_stress_of_z(strain_rate * arrhenius)
            eps_p = grain_term * (strain_rate * arrhenius_p) ** 0.15
            ratio = np.minimum(strain / eps_p, 1.0)  # the transient ends at 1 (g(1) = 0)
            return np.asarray(sigma_p * (1.0 - self.hardening_drop * g(ratio) / g0))

        return flow

    def _peak_stress_of_z(self, z: FloatArray) -> FloatArray:
        return np.asarray(np.arcsinh((z / self.a_f_per_s) ** (1.0 / self.n_f))
                          / self.alpha_per_mpa)

    @staticmethod
    def _arrhenius(q_j_per_mol: float, temperature_k: FloatArray) -> FloatArray:
        return np.asarray(np.exp(q_j_per_mol / (GAS_CONSTANT_J_PER_MOL_K * temperature_k)))


@dataclass(frozen=True)
class ThermalProperties:
    """Temperature-dependent thermophysical properties and boundary data."""

    rho0_kg_m3: float = 7960.0  # [A] rho = 7960 - 0.40 T_C
    rho_slope: float = -0.40  # [A] kg/(m3 C)
    cp0_j_kg_k: float = 560.0  # [L] EN 1993-1-2 order: cp = 560 + 0.09 T_C
    cp_slope: float = 0.09  # [L] J/(kg K C)
    conductivity_w_m_k: float = 27.0  # [L] EN 1993-1-2, 800-1200 C
    emissivity: float = 0.8  # [L] oxidised surface (0.6-0.9)
    h_conv_w_m2_k: float = 20.0  # [A] still air
    h_contact_forging_w_m2_k: float = 10_000.0  # [A] under forging pressure (5 000-20 000)
    # [A] resting on the lower die during waits; calibrated: only the billet's weight presses
    # it (kPa), so heat crosses a scale/lubricant gap (~0.1 mm of gas plus radiation, a few
    # hundred W/m2K), not a forging contact; 500 keeps the near-die layer above Ar3 (was 1000)
    h_contact_resting_w_m2_k: float = 500.0
    ambient_c: float = 25.0  # [A]
    # [A] preheated dies; calibrated: hot-work tool-steel dies are preheated to 250-400 C, the
    # upper half limits the die chill over waits of up to 60 s (was 250, see docs/calibration.md)
    die_c: float = 350.0
    taylor_quinney: float = 0.9  # [L] fraction of plastic work turned into heat
    friction_heat_to_workpiece: float = 0.5  # [A] even split: billet and die of similar effusivity

    def density(self, temperature_c: FloatArray) -> FloatArray:
        """Density rho (kg/m3), linear in the temperature (°C)."""
        return self.rho0_kg_m3 + self.rho_slope * temperature_c

    def heat_capacity(self, temperature_c: FloatArray) -> FloatArray:
        """Specific heat capacity cp (J/(kg K)), linear in the temperature (°C)."""
        return self.cp0_j_kg_k + self.cp_slope * temperature_c

    def volumetric_heat_capacity(self, temperature_c: FloatArray) -> FloatArray:
        """Volumetric heat capacity rho cp (J/(m3 K)) at the temperature (°C)."""
        return self.density(temperature_c) * self.heat_capacity(temperature_c)


@dataclass(frozen=True)
class DieSteel:
    """Hot-work tool-steel dies (1.2344 / X40CrMoV5-1 / AISI H13) and their surroundings.

    Properties are constant (the die works between about 150 and 600 C, where the data below
    change by 10-20 %); sources in docs/material.md.
    """

    name: str = "1.2344 (H13)"
    # [L] 22.9 / 25.1 W/mK at 250 / 500 C (a 1.2344 datasheet); other sheets 17.6-28.6
    conductivity_w_m_k: float = 25.0
    density_kg_m3: float = 7800.0  # [L] 7.80-7.83 g/cm3 at 20 C
    # [A] no H13 cp found; the close hot-work grade 1.2714 has 0.46 / 0.55 / 0.59 J/gK at
    # 20 / 500 / 600 C: its 400-500 C value
    heat_capacity_j_kg_k: float = 550.0
    emissivity: float = 0.7  # [A] oxidised, lubricated die face (0.6-0.9)
    face_h_w_m2_k: float = 20.0  # [A] free die face to still air (as the billet's h_conv)
    side_h_w_m2_k: float = 20.0  # [A] outer side of the die block to air
    # [A] the die block's back face on the bolster / die holder: a bolted steel-steel joint
    back_conductance_w_m2_k: float = 1000.0
    bolster_c: float = 150.0  # [A] bolster plate under the die block in production
    preheat_c: float = 250.0  # [L] H13 forging dies are preheated to 200-300 C
    # [A] between two parts the dies stand free: the forged part is taken out and the next
    # billet placed (its transport from the oven comes on top, from the strategy)
    handling_time_s: float = 15.0

    @property
    def effusivity_w_s05_m2_k(self) -> float:
        """sqrt(k rho cp): what sets a die's face temperature in a short contact."""
        return float(np.sqrt(self.conductivity_w_m_k * self.density_kg_m3
                             * self.heat_capacity_j_kg_k))


@dataclass(frozen=True)
class RecrystallizationLaw:
    """Static (and metadynamic) recrystallization, grain refinement and grain growth."""

    # [A] calibrated: 15x Hodgson-Gibbs C-Mn (was 5x), solute drag of Mo/Cr/Ni; t05 = 0.5 s at
    # 1200 C and 9 s at 1000 C (eps 0.3, d0 70 um), so waits of 5-60 s decide SRX near the die
    a_srx_s_per_um2: float = 3.45e-14
    strain_exponent: float = -2.5  # [L] Hodgson-Gibbs
    grain_exponent: float = 2.0  # [L] Hodgson-Gibbs (d0^2)
    q_srx_j_per_mol: float = 230e3  # [L] Hodgson-Gibbs
    avrami_n: float = 1.5  # [A] between literature sets 1-2
    min_strain: float = 0.05  # [A] no SRX below this accumulated strain
    d_srx_coeff: float = 0.5  # [L] Sellars C-Mn: d_srx = D d0^0.67 eps^-1
    d_srx_grain_exponent: float = 0.67  # [L]
    d_min_um: float = 15.0  # [A] floor of the recrystallized grain size
    complete_fraction: float = 0.95  # [L] X above which grains grow
    # Metadynamic branch (eps_a >= eps_c).
    # [A] an optional branch (docs/material.md); False: always static. Calibrated: off, the C-Mn
    # d_mrx law gives 48-72 um at 1100-1200 C and 3/s (no refinement of the hot body)
    metadynamic: bool = False
    f_mrx: float = 1.0  # [A]
    mrx_coeff_s: float = 1.12  # [L]
    mrx_rate_exponent: float = -0.8  # [L]
    q_mrx_j_per_mol: float = 230e3  # [L]
    q_mrx_z_j_per_mol: float = 300e3  # [L]
    d_mrx_coeff_um: float = 2.6e4  # [L]
    d_mrx_exponent: float = -0.23  # [L]
    # [A] floor of the stroke strain rate in Z and Z' (a point at rest would give Z' = 0).
    min_strain_rate_per_s: float = 1e-3
    # Grain growth d^m = d^m_start + k t exp(-Q/(RT)).
    gg_exponent: float = 4.0  # [A]
    k_gg_um4_per_s: float = 1.0e19  # [A] 28.6 um grows to about 40 um in 30 s at 1200 C
    q_gg_j_per_mol: float = 400e3  # [A]

    def t05_s(
        self, strain: FloatArray, grain_size_um: FloatArray, temperature_k: FloatArray
    ) -> FloatArray:
        """Time to 50 % static recrystallization."""
        return self.t05_prefactor_s(strain, grain_size_um) * np.exp(
            self.q_srx_j_per_mol / (GAS_CONSTANT_J_PER_MOL_K * temperature_k)
        )

    def t05_prefactor_s(self, strain: FloatArray, grain_size_um: FloatArray) -> FloatArray:
        """A_srx eps^-2.5 d0^2: t05 without its Arrhenius factor (fixed by the stroke)."""
        return (
            self.a_srx_s_per_um2
            * strain**self.strain_exponent
            * grain_size_um**self.grain_exponent
        )

    def srx_grain_size_um(self, strain: FloatArray, grain_size_um: FloatArray) -> FloatArray:
        """d_srx = D d0^0.67 / eps, capped at d0, floored at d_min."""
        d = self.d_srx_coeff * grain_size_um**self.d_srx_grain_exponent / strain
        return np.maximum(np.minimum(d, grain_size_um), self.d_min_um)

    def mrx_zener_hollomon(self, strain_rate: FloatArray, temperature_k: FloatArray) -> FloatArray:
        """Z' = eps_dot exp(Q'/(R T)) at the stroke's strain rate (floored) and temperature."""
        rate = np.maximum(strain_rate, self.min_strain_rate_per_s)
        return rate * np.exp(self.q_mrx_z_j_per_mol / (GAS_CONSTANT_J_PER_MOL_K * temperature_k))

    def mrx_t05_prefactor_s(
        self, strain_rate: FloatArray, deformation_temperature_k: FloatArray
    ) -> FloatArray:
        """F_mrx 1.12 Z'^-0.8: metadynamic t05 without its Arrhenius factor exp(Q_mrx/(R T))."""
        z = self.mrx_zener_hollomon(strain_rate, deformation_temperature_k)
        return self.f_mrx * self.mrx_coeff_s * z**self.mrx_rate_exponent

    def mrx_grain_size_um(
        self,
        strain_rate: FloatArray,
        deformation_temperature_k: FloatArray,
        grain_size_um: FloatArray,
    ) -> FloatArray:
        """d_mrx = 2.6e4 Z'^-0.23, with the same cap (d0) and floor (d_min) as d_srx."""
        z = self.mrx_zener_hollomon(strain_rate, deformation_temperature_k)
        d = self.d_mrx_coeff_um * z**self.d_mrx_exponent
        return np.maximum(np.minimum(d, grain_size_um), self.d_min_um)

    def avrami_fraction(self, integral: FloatArray) -> FloatArray:
        """X = 1 - exp(ln 0.5 I^n) with I = sum dt / t05 (additivity rule)."""
        return np.asarray(1.0 - np.exp(np.log(0.5) * integral**self.avrami_n))

    def avrami_integral_at(self, fraction: float) -> float:
        """The I = sum dt / t05 at which X reaches ``fraction`` (inverse of avrami_fraction)."""
        return float((np.log(1.0 - fraction) / np.log(0.5)) ** (1.0 / self.avrami_n))

    def grain_growth_rate(self, temperature_k: FloatArray) -> FloatArray:
        """k_gg exp(-Q/(RT)) in um^m/s."""
        return self.k_gg_um4_per_s * np.exp(
            -self.q_gg_j_per_mol / (GAS_CONSTANT_J_PER_MOL_K * temperature_k)
        )


@dataclass(frozen=True)
class Material:
    """One material preset: flow stress, thermal properties, microstructure laws."""

    name: str = "18CrNiMo7-6"
    flow: FlowStressLaw = field(default_factory=FlowStressLaw)
    thermal: ThermalProperties = field(default_factory=ThermalProperties)
    die: DieSteel = field(default_factory=DieSteel)
    recrystallization: RecrystallizationLaw = field(default_factory=RecrystallizationLaw)
    initial_grain_size_um: float = 70.0  # paper: d0
    friction_factor: float = 0.3  # [A] shear friction factor m, lubricated (0.7 dry)
    ar3_c: float = 780.0  # [A] below about 750-800 C austenite starts to transform
    ms_c: float = 392.0  # [L] martensite start; grain size frozen at quench

    def with_changes(self, **changes: object) -> Material:
        """A copy with some top-level fields replaced (for calibration studies)."""
        return replace(self, **changes)  # type: ignore[arg-type]


DEFAULT_MATERIAL = Material()


def celsius_to_kelvin(temperature_c: FloatArray | float) -> FloatArray | float:
    """Convert a temperature from °C to K."""
    return temperature_c + KELVIN_OFFSET


__all__ = [
    "DEFAULT_MATERIAL",
    "GAS_CONSTANT_J_PER_MOL_K",
    "KELVIN_OFFSET",
    "STEFAN_BOLTZMANN_W_PER_M2_K4",
    "DieSteel",
    "FlowStressLaw",
    "Material",
    "RecrystallizationLaw",
    "ThermalProperties",
    "celsius_to_kelvin",
]
