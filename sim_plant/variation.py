"""Plant uncertainty: the parameters a real press differs in from the nominal FE plant.

A real cell is never the nominal plant. Its dies are colder after a break or hotter after a
fast run, its contact conductances and friction depend on the lubricant and the scale, the
recrystallization and grain-growth kinetics of a heat differ from the fitted laws, the initial
grain size depends on the oven, the surface emissivity on the scale, the camera is set to an
emissivity from a table, and sawn bar stock has a tolerance. ``PlantVariation`` is one draw of
all of them; ``TRAINING_RANGES`` are the ranges the soft sensor is trained across, each with
its source or reason (docs/material.md, "Plant uncertainty"). A variation turns into the
plant's ``Material`` and ``PlantSettings``, its die state at oven exit, and the camera's
reading of a true surface temperature.

The names of the parameters are the dataset contract's (``deepforge_ros.dataset``
``PLANT_PARAMETERS``): every training cycle records what it drew.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.stats import qmc

from deepforge_ros import layout
from deepforge_ros.dataset import PLANT_PARAMETERS
from deepforge_ros.radiometry import radiance_relative, temperature_from_radiance
from sim_plant.camera import CameraSettings
from sim_plant.dies import DieState
from sim_plant.material import DEFAULT_MATERIAL, Material

FloatArray = npt.NDArray[np.float64]
CAMERA_WAVELENGTH_UM = 3.9  # the synthetic camera's band (``camera.CameraSettings``)
REFLECTED_C = 25.0  # surroundings reflected by the part (``camera.CameraSettings``)


@dataclass(frozen=True)
class PlantVariation:
    """One press: how it differs from the nominal plant (the defaults are the nominal plant).

    Attributes:
        die_state_weight: the dies at oven exit, between soaked at their preheat (0) and the
            nominal plant's steady production (1); above 1 hotter than steady production,
            below 0 colder than the preheat (dies that cooled over a long stop).
        h_contact_resting_w_m2_k: contact conductance of the billet resting on the lower die.
        h_contact_forging_w_m2_k: contact conductance under forging pressure.
        friction_factor: the shear friction factor m.
        srx_rate_factor: multiplies the static-recrystallization rate (divides t0.5).
        grain_growth_factor: multiplies the grain-growth rate constant.
        initial_grain_size_um: the grain size after the oven (d0).
        surface_emissivity: the part's true emissivity (radiation and what the camera sees).
        camera_emissivity: the emissivity the camera is set to.
        billet_diameter_mm, billet_height_mm: the sawn billet.
    """

    die_state_weight: float = 1.0
    h_contact_resting_w_m2_k: float = DEFAULT_MATERIAL.thermal.h_contact_resting_w_m2_k
    h_contact_forging_w_m2_k: float = DEFAULT_MATERIAL.thermal.h_contact_forging_w_m2_k
    friction_factor: float = DEFAULT_MATERIAL.friction_factor
    srx_rate_factor: float = 1.0
    grain_growth_factor: float = 1.0
    initial_grain_size_um: float = DEFAULT_MATERIAL.initial_grain_size_um
    surface_emissivity: float = DEFAULT_MATERIAL.thermal.emissivity
    camera_emissivity: float = DEFAULT_MATERIAL.thermal.emissivity
    billet_diameter_mm: float = layout.BILLET_DIAMETER_MM
    billet_height_mm: float = layout.BILLET_HEIGHT_MM

    def __post_init__(self) -> None:
        for f in fields(self):
            value = float(getattr(self, f.name))
            if not np.isfinite(value):
                raise ValueError(f"plant variation {f.name} = {value} is not finite")
            object.__setattr__(self, f.name, value)
        if not -1.0 <= self.die_state_weight <= 2.0:
            raise ValueError(f"die_state_weight must be in [-1, 2], got {self.die_state_weight}")
        for name in ("surface_emissivity", "camera_emissivity"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {getattr(self, name)}")
        positive = [f.name for f in fields(self)
                    if f.name not in ("die_state_weight",) and getattr(self, f.name) <= 0.0]
        if positive:
            raise ValueError(f"plant variation {positive[0]} must be positive")

    @classmethod
    def from_vector(cls, values: npt.ArrayLike) -> PlantVariation:
        """The variation of one row of a dataset's ``plant_parameters`` (contract order)."""
        row = np.asarray(values, dtype=np.float64).ravel()
        if row.shape != (len(PLANT_PARAMETERS),):
            raise ValueError(f"a plant-parameter row has {len(PLANT_PARAMETERS)} values, got "
                             f"{row.shape}")
        return cls(**dict(zip(PLANT_PARAMETERS, (float(v) for v in row), strict=True)))

    def vector(self) -> FloatArray:
        """The values in the contract's order (``PLANT_PARAMETERS``)."""
        return np.array([getattr(self, name) for name in PLANT_PARAMETERS])

    def material(self, base: Material = DEFAULT_MATERIAL) -> Material:
        """The plant's material law with this press's contact, friction and kinetics."""
        thermal = replace(base.thermal, h_contact_resting_w_m2_k=self.h_contact_resting_w_m2_k,
                          h_contact_forging_w_m2_k=self.h_contact_forging_w_m2_k,
                          emissivity=self.surface_emissivity)
        recryst = replace(base.recrystallization,
                          a_srx_s_per_um2=base.recrystallization.a_srx_s_per_um2
                          / self.srx_rate_factor,
                          k_gg_um4_per_s=base.recrystallization.k_gg_um4_per_s
                          * self.grain_growth_factor)
        return replace(base, thermal=thermal, recrystallization=recryst,
                       friction_factor=self.friction_factor,
                       initial_grain_size_um=self.initial_grain_size_um)

    def geometry(self) -> tuple[float, float]:
        """(diameter, height) of the billet in mm."""
        return self.billet_diameter_mm, self.billet_height_mm

    def dies(self, production: DieState, preheat_c: float) -> DieState:
        """The die state at oven exit: ``preheat + w (production - preheat)``, w the weight.

        ``production`` is the nominal plant's steady-production state, ``preheat_c`` the
        dies' soak temperature (``DieSteel.preheat_c``).
        """
        w = self.die_state_weight
        return DieState(preheat_c + w * (production.lower_c - preheat_c),
                        preheat_c + w * (production.upper_c - preheat_c), production.elapsed_s)

    def camera_settings(self, noise_sigma_k: float) -> CameraSettings:
        """The synthetic camera on this press: the part's true emissivity, the camera's setting.

        The nominal press gives the camera's defaults (emissivity 0.8, set correctly).
        """
        return CameraSettings(noise_sigma_k=noise_sigma_k,
                              surface_emissivity=self.surface_emissivity,
                              emissivity_error=self.camera_emissivity - self.surface_emissivity)

    def camera_reading_c(self, true_c: npt.ArrayLike) -> FloatArray:
        """What the camera reads for a true surface temperature (C), blur and noise aside.

        The surface emits with its true emissivity and reflects the surroundings; the camera
        inverts the signal with the emissivity it is set to (``camera.render``'s radiometry at
        one point).
        """
        lam = CAMERA_WAVELENGTH_UM
        eps_t, eps_a = self.surface_emissivity, self.camera_emissivity
        l_refl = float(radiance_relative(np.float64(REFLECTED_C), lam))
        signal = eps_t * radiance_relative(true_c, lam) + (1.0 - eps_t) * l_refl
        return temperature_from_radiance((signal - (1.0 - eps_a) * l_refl) / eps_a, lam)


NOMINAL = PlantVariation()


@dataclass(frozen=True)
class UncertainParameter:
    """The range a parameter is drawn from, how, and why that range."""

    name: str
    low: float
    high: float
    scale: Literal["linear", "log"]
    reason: str

    def __post_init__(self) -> None:
        if self.name not in PLANT_PARAMETERS:
            raise ValueError(f"unknown plant parameter {self.name!r}")
        if not self.low <= self.high or (self.scale == "log" and self.low <= 0.0):
            raise ValueError(f"bad range [{self.low}, {self.high}] for {self.name}")

    def value(self, unit: FloatArray) -> FloatArray:
        """Map uniform [0, 1) draws onto the range (linearly or log-uniformly)."""
        if self.scale == "log":
            return np.exp(np.log(self.low) + unit * (np.log(self.high) - np.log(self.low)))
        return self.low + unit * (self.high - self.low)

    def contains(self, value: float) -> bool:
        """Whether a value lies inside the range (with a relative slack of 1e-9)."""
        slack = 1e-9 * max(abs(self.low), abs(self.high), 1.0)
        return self.low - slack <= value <= self.high + slack


TRAINING_RANGES: tuple[UncertainParameter, ...] = (
    UncertainParameter(
        "die_state_weight", 0.0, 1.2, "linear",
        "from dies soaked at their 250 C preheat (a cold start: lower-die thermocouple 250 C) "
        "to somewhat above steady production (433 C: a faster cadence or shorter handling); "
        "the production run shows the thermocouple passing 250-444 C"),
    UncertainParameter(
        "h_contact_resting_w_m2_k", 300.0, 900.0, "log",
        "the calibration holds the paper's cases for 440-600 W/m2K; scale thickness and "
        "lubricant residue move a resting contact by a factor 1.5 either way (no direct "
        "measurement found)"),
    UncertainParameter(
        "h_contact_forging_w_m2_k", 5000.0, 20000.0, "log",
        "the 5 000-20 000 W/m2K band under forging pressure; about 30 000-40 000 is the "
        "limit a 50 um FeO scale sets"),
    UncertainParameter(
        "friction_factor", 0.2, 0.45, "linear",
        "graphite-lubricated hot forging of alloy steel (0.29-0.46 quoted as friction "
        "coefficients); dry contact (about 0.6-0.7) is outside"),
    UncertainParameter(
        "srx_rate_factor", 0.6, 1.6, "log",
        "t0.5 fits of static recrystallization scatter by about a factor 2 between heats and "
        "laws; no SRX law for this steel was found"),
    UncertainParameter(
        "grain_growth_factor", 0.6, 1.6, "log",
        "the grain-growth rate constant is an assumption calibrated on one case; Q spans "
        "175-353 kJ/mol over case-hardening steels, a factor 2 at a fixed temperature is "
        "taken as outside"),
    UncertainParameter(
        "initial_grain_size_um", 55.0, 85.0, "linear",
        "the paper's 70 um after the oven, +-15 um for oven time and heat"),
    UncertainParameter(
        "surface_emissivity", 0.72, 0.88, "linear",
        "oxidized steel at 3.9 um: 0.6-0.9 (iron) and 0.8-0.9 (steel, short waves); a "
        "polished or scale-free surface (0.55-0.6) is outside"),
    UncertainParameter(
        "camera_emissivity", 0.75, 0.85, "linear",
        "the value an integrator takes from a table for oxidized steel, 0.8 +- 0.05 "
        "(an error of 0.05 moves the reading by about 20-35 K at 900-1200 C)"),
    UncertainParameter(
        "billet_diameter_mm", 99.5, 100.5, "linear",
        "sawn bar stock, diameter tolerance +-0.5 mm"),
    UncertainParameter(
        "billet_height_mm", 149.5, 150.5, "linear",
        "sawing tolerance on the length, +-0.5 mm"),
)
_BY_NAME = {p.name: p for p in TRAINING_RANGES}
assert tuple(p.name for p in TRAINING_RANGES) == PLANT_PARAMETERS


VARIANTS: dict[str, PlantVariation] = {
    # inside the training ranges
    "twin": NOMINAL,
    "cold-dies": PlantVariation(die_state_weight=0.0),
    "hot-dies": PlantVariation(die_state_weight=1.15),
    "resting-contact-750": PlantVariation(h_contact_resting_w_m2_k=750.0),
    "friction-0.42": PlantVariation(friction_factor=0.42),
    "srx-slow-0.7": PlantVariation(srx_rate_factor=0.7),
    "grain-growth-1.5": PlantVariation(grain_growth_factor=1.5),
    "d0-60": PlantVariation(initial_grain_size_um=60.0),
    "emissivity-0.74-camera-0.84": PlantVariation(surface_emissivity=0.74,
                                                  camera_emissivity=0.84),
    # outside them
    "dies-cooled-stop": PlantVariation(die_state_weight=-0.5),
    "resting-contact-2x": PlantVariation(h_contact_resting_w_m2_k=1000.0),
    "friction-dry-0.6": PlantVariation(friction_factor=0.6),
    "srx-slow-0.4": PlantVariation(srx_rate_factor=0.4),
    "grain-growth-2x": PlantVariation(grain_growth_factor=2.0),
    "emissivity-0.62-camera-0.85": PlantVariation(surface_emissivity=0.62,
                                                  camera_emissivity=0.85),
    "billet-1mm-thicker": PlantVariation(billet_diameter_mm=101.0),
}
"""Named presses of the variant suite (``docs/results/variants*``): each differs from the
nominal plant in one respect (the emissivity pairs in two), half of them beyond the training
ranges."""


def training_range(name: str) -> UncertainParameter:
    """The training range of one plant parameter."""
    return _BY_NAME[name]


def sample_variations(unit: FloatArray,
                      ranges: tuple[UncertainParameter, ...] = TRAINING_RANGES
                      ) -> list[PlantVariation]:
    """The variations of an (n, len(ranges)) array of uniform [0, 1) draws."""
    unit = np.asarray(unit, dtype=np.float64)
    if unit.ndim != 2 or unit.shape[1] != len(ranges):
        raise ValueError(f"need (n, {len(ranges)}) unit draws, got {unit.shape}")
    columns = {p.name: p.value(unit[:, i]) for i, p in enumerate(ranges)}
    return [PlantVariation(**{name: float(col[j]) for name, col in columns.items()})
            for j in range(len(unit))]


def latin_hypercube_variations(n: int, seed: int) -> list[PlantVariation]:
    """A seeded Latin hypercube of ``n`` variations over the training ranges."""
    unit = qmc.LatinHypercube(d=len(TRAINING_RANGES), seed=np.random.default_rng(seed)).random(n)
    return sample_variations(unit)


def outside_training(variation: PlantVariation) -> list[str]:
    """The parameters of a variation that lie outside the training ranges."""
    return [p.name for p in TRAINING_RANGES if not p.contains(getattr(variation, p.name))]


__all__ = ["NOMINAL", "TRAINING_RANGES", "VARIANTS", "PlantVariation", "UncertainParameter",
           "latin_hypercube_variations", "outside_training", "sample_variations",
           "training_range"]
