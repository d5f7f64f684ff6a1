"""A Levenberg-Marquardt least-squares solver on the normal equations (MINPACK's ``lmder``).

The silhouette fit (``deepforge_ros/ir/geometry.py``) is a least-squares problem with a banded
Jacobian whose normal equations it assembles directly; this solver takes them as they are and
reproduces MINPACK's path step for step (see ``levenberg_marquardt``).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import numpy.typing as npt
from scipy import linalg

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]


class LeastSquaresProblem(Protocol):
    """What the solver needs of a problem: its residuals and normal equations at x."""

    def residuals(self, x: FloatArray) -> FloatArray:
        """r(x), the residual vector."""
        ...

    def normal_equations(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(J^T J, J^T r) at x."""
        ...


def _cholesky(a: FloatArray) -> FloatArray | None:
    """Lower Cholesky factor of a symmetric positive definite matrix; None if it is not."""
    low, info = linalg.lapack.dpotrf(a, lower=1)
    return low if info == 0 else None


class _LMSubproblem:
    """The Levenberg-Marquardt step for one Jacobian and scaling.

    This is MINPACK's ``lmpar`` on the normal equations: x = (J^T J + par D^2)^-1 J^T r; the
    step is -x. The Gauss-Newton step (par = 0) and the bounds' ingredients do not depend on
    the step bound, so they are computed once and reused by the retries after a rejected step.
    """

    def __init__(self, jtj: FloatArray, jtr: FloatArray, diag: FloatArray) -> None:
        lapack = linalg.lapack
        self.jtj, self.jtr, self.diag = jtj, jtr, diag
        self.d2 = diag * diag
        low = _cholesky(jtj)
        if low is not None:
            self.x_gn = lapack.dpotrs(low, jtr, lower=1)[0]
        else:  # J is rank deficient: the minimum-norm Gauss-Newton step
            self.x_gn = np.linalg.lstsq(jtj, jtr, rcond=None)[0]
        dx = diag * self.x_gn
        self.dxnorm_gn = float(np.sqrt(dx @ dx))
        self.w2_gn = 0.0  # |L^-1 D (D x) / |D x||^2 for the lower bound (0: none)
        if low is not None and self.dxnorm_gn > 0.0:
            w = lapack.dtrtrs(low, diag * dx / self.dxnorm_gn, lower=1)[0]
            self.w2_gn = float(w @ w)
        scaled_gradient = jtr / diag
        self.gnorm = float(np.sqrt(scaled_gradient @ scaled_gradient))

    def step(self, delta: float, par: float) -> tuple[FloatArray, float]:
        """The step and par for the bound delta, starting from the previous par.

        par = 0 if the Gauss-Newton step stays within 1.1 delta in the scaled norm |D x|, else
        par such that |D x| is within 10 % of delta (at most 10 iterations of MINPACK's
        safeguarded Newton iteration on par).
        """
        lapack = linalg.lapack
        dwarf = np.finfo(float).tiny
        diag, jtj, jtr = self.diag, self.jtj, self.jtr
        fp = self.dxnorm_gn - delta
        if fp <= 0.1 * delta:
            return -self.x_gn, 0.0
        parl = fp / delta / self.w2_gn if self.w2_gn > 0.0 else 0.0  # lower bound
        paru = self.gnorm / delta  # upper bound
        if paru == 0.0:
            paru = dwarf / min(delta, 0.1)
        par = min(max(par, parl), paru)
        if par == 0.0:
            par = self.gnorm / self.dxnorm_gn
        diagonal = np.arange(diag.size)
        x = self.x_gn
        for iteration in range(1, 11):
            if par == 0.0:
                par = max(dwarf, 0.001 * paru)
            damped = jtj.copy()
            damped[diagonal, diagonal] += par * self.d2
            low = _cholesky(damped)
            if low is None:  # not positive definite in floating point: solve it directly
                x = np.linalg.solve(damped, jtr)
            else:
                x = lapack.dpotrs(low, jtr, lower=1)[0]
            dx = diag * x
            dxnorm = float(np.sqrt(dx @ dx))
            previous, fp = fp, dxnorm - delta
            if (abs(fp) <= 0.1 * delta or (parl == 0.0 and fp <= previous < 0.0)
                    or iteration == 10 or low is None):
                break
            w = lapack.dtrtrs(low, diag * dx / dxnorm, lower=1)[0]
            correction = fp / delta / float(w @ w)
            if fp > 0.0:
                parl = max(parl, par)
            elif fp < 0.0:
                paru = min(paru, par)
            par = max(parl, par + correction)
        return -x, par


def levenberg_marquardt(model: LeastSquaresProblem, x0: FloatArray, max_nfev: int,
                         tol: float = 1e-8) -> FloatArray:
    """Minimise |r(p)|^2 from x0 by Levenberg-Marquardt, step for step as MINPACK's ``lmder``.

    ``lmder`` is what ``scipy.optimize.least_squares`` runs for method="lm", x_scale="jac" and
    ftol = xtol = gtol = tol; this one works on the normal equations from
    ``model.normal_equations`` instead of a QR factorisation of the dense Jacobian. The same
    scaling (the Jacobian's column norms, never decreasing), initial step bound (100 |D x0|),
    step acceptance, updates of the bound and of par, the same stopping tests, and at most
    ``max_nfev`` residual evaluations.

    The step for step matters: the silhouette's envelope has a kink wherever the widest slice
    changes, which shrinks the step bound, and many fits stop there or at ``max_nfev``. Where
    they stop depends on the path, so another solver (or a different start) would give other
    contours, not just the same minimum faster.
    """
    eps = np.finfo(float).eps
    x = np.array(x0, dtype=np.float64)
    f = model.residuals(x)
    fnorm = float(np.sqrt(f @ f))
    nfev = 1
    par = 0.0
    first = True
    diag = np.ones_like(x)
    delta = xnorm = 0.0
    while True:
        jtj, jtr = model.normal_equations(x)
        col_norms = np.sqrt(np.maximum(np.diag(jtj), 0.0))
        if first:
            diag = np.where(col_norms == 0.0, 1.0, col_norms)
            xnorm = float(np.linalg.norm(diag * x))
            delta = 100.0 * xnorm if xnorm != 0.0 else 100.0
        gnorm = 0.0
        nonzero = col_norms != 0.0
        if fnorm != 0.0 and nonzero.any():
            gnorm = float(np.max(np.abs(jtr[nonzero]) / col_norms[nonzero])) / fnorm
        if gnorm <= tol:
            return x
        diag = np.maximum(diag, col_norms)
        subproblem = _LMSubproblem(jtj, jtr, diag)
        while True:  # until a step is accepted (or a test stops the fit)
            step, par = subproblem.step(delta, par)
            trial = x + step
            scaled_step = diag * step
            pnorm = float(np.sqrt(scaled_step @ scaled_step))
            if first:
                delta = min(delta, pnorm)
            f = model.residuals(trial)
            fnorm1 = float(np.sqrt(f @ f))
            nfev += 1
            actred = 1.0 - (fnorm1 / fnorm) ** 2 if 0.1 * fnorm1 < fnorm else -1.0
            temp1 = np.sqrt(max(float(step @ jtj @ step), 0.0)) / fnorm
            temp2 = float(np.sqrt(par)) * pnorm / fnorm
            prered = temp1**2 + temp2**2 / 0.5
            dirder = -(temp1**2 + temp2**2)
            ratio = actred / prered if prered != 0.0 else 0.0
            if ratio <= 0.25:
                temp = 0.5 if actred >= 0.0 else 0.5 * dirder / (dirder + 0.5 * actred)
                if 0.1 * fnorm1 >= fnorm or temp < 0.1:
                    temp = 0.1
                delta = temp * min(delta, pnorm / 0.1)
                par /= temp
            elif par == 0.0 or ratio >= 0.75:
                delta = pnorm / 0.5
                par *= 0.5
            accepted = ratio >= 1e-4
            if accepted:
                x, fnorm, first = trial, fnorm1, False
                xnorm = float(np.linalg.norm(diag * x))
            small_reduction = abs(actred) <= tol and prered <= tol and 0.5 * ratio <= 1.0
            if small_reduction or delta <= tol * xnorm or nfev >= max_nfev:
                return x
            if ((abs(actred) <= eps and prered <= eps and 0.5 * ratio <= 1.0)
                    or delta <= eps * xnorm or gnorm <= eps):
                return x
            if accepted:
                break

