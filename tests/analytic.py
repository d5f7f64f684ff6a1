"""Closed-form heat-conduction references shared by the thermal tests."""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq
from scipy.special import j0, j1, jn_zeros


def bessel_cylinder(r_over_r: np.ndarray, fourier: float, biot: float) -> np.ndarray:
    """theta / theta_0 of an infinite cylinder cooled by h (Carslaw and Jaeger 7.7)."""
    zeros0 = jn_zeros(0, 60)
    zeros1 = np.concatenate([[1e-12], jn_zeros(1, 59)])
    theta = np.zeros_like(r_over_r, dtype=np.float64)
    for lo, hi in zip(zeros1, zeros0, strict=True):
        lam = brentq(lambda x: x * j1(x) - biot * j0(x), lo, hi)
        coeff = 2.0 * j1(lam) / (lam * (j0(lam) ** 2 + j1(lam) ** 2))
        theta += coeff * np.exp(-(lam**2) * fourier) * j0(lam * r_over_r)
    return theta
