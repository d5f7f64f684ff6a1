"""Radiometry of a thermal camera: black-body radiance at one wavelength, and back.

Neutral ground shared by the synthetic camera (``sim_plant/camera.py``) and the contour
extractor (``deepforge_ros/ir/``): numpy only, no knowledge of either.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

KELVIN_OFFSET = 273.15
SECOND_RADIATION_CONSTANT_UM_K = 14387.77  # [L] CODATA c2 = h c / k_B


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

