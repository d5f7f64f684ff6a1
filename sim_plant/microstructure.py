"""Austenite microstructure at material points: recrystallization, grain refinement, growth.

Integrates the laws of docs/material.md (constants in ``material.RecrystallizationLaw`` and
``material.FlowStressLaw``) along the thermal history the caller supplies, vectorized over any
number of points (the plant: every 2x2 Gauss point of every element, flattened).

Model, per point and interpass (the time between two strokes):

- A stroke is instantaneous for the microstructure: static and metadynamic restoration *during*
  the 0.05-0.15 s stroke is neglected (dynamic recrystallization only selects the metadynamic
  branch afterwards). The stroke's accumulated strain is
  ``eps_a = eps_stroke + retained``, ``retained = eps_pending + (1 - X_prev) eps_a_prev``
  (docs/material.md; ``eps_pending`` is strain that was too small to start SRX, see below).
- ``eps_a >= min_strain`` starts a new interpass: ``d_in = d``, ``X = 0``, Avrami integral 0,
  target ``d_srx`` from the static law with ``d0 = d_in``, or the metadynamic branch when
  ``eps_a >= eps_c = 0.8 eps_p(eps_dot, T, d_in)``, with Z' from the stroke's rate and T.
- ``eps_a < min_strain`` starts nothing: the current interpass goes on unchanged (its
  recrystallization continues if X < 0.95, its grains keep growing if X >= 0.95) and the new
  strain is kept in ``eps_pending``, fully retained (no recovery), for the next stroke.
- Between strokes (``advance``): additivity rule ``I = sum dt / t05(T)``,
  ``X = 1 - exp(ln 0.5 I^n)``; the recrystallized grains have size ``d_rex``, equal to ``d_srx``
  until X reaches 0.95 and growing from then on, ``d_rex^m = d_srx^m + sum k_gg dt exp(-Q/RT)``;
  the mean size is the mixture ``d = X d_rex + (1 - X) d_in``. Undeformed material (no
  interpass yet, X = 1) grows from d0 by the same law. Within a substep of constant temperature
  I is linear in time, so the moment X crosses 0.95 is found exactly and only the rest of the
  substep grows grains: isothermal results do not depend on the step size.
- A substep's temperature is the mean of its start and end temperatures (midpoint rule) when
  both are given. Points whose temperature falls below Ms are frozen for good (martensite);
  ``quench`` freezes all. ``min_temperature_c`` records the coldest temperature seen so that
  points that went below Ar3 (where the austenite laws stop applying) can be flagged.

Functions update the state in place, arrays included (the plant calls ``advance`` hundreds of
times per cycle), and return it for chaining: copy an array you keep as a snapshot, or take
``MicrostructureState.copy``. Below Ar3 the laws still run (their rates are negligible there);
``below_ar3`` only flags such points. A state is meant to be used with one ``Material``.
Temperatures are in C at the API, in K internally; grain sizes in um, times in s.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt

from sim_plant.material import (
    DEFAULT_MATERIAL,
    GAS_CONSTANT_J_PER_MOL_K,
    KELVIN_OFFSET,
    FloatArray,
    Material,
)

BoolArray = npt.NDArray[np.bool_]
ModeArray = npt.NDArray[np.int8]
ArrayOrFloat = FloatArray | float

_LN_HALF = float(np.log(0.5))
_TINY = 1e-200  # guards 0/0 in the crossing fraction of a substep without progress
_EXP_FLOOR = -200.0  # exp(-200) = 1e-87: 1 - that is 1.0, and no slow underflow in exp


class RestorationMode(enum.IntEnum):
    """Kind of restoration running in the current interpass of a point."""

    NONE = 0  # undeformed since the start (or only sub-threshold strain): grains grow
    STATIC = 1
    METADYNAMIC = 2


@dataclass
class MicrostructureState:
    """Microstructure of n material points (all arrays share one shape)."""

    grain_size_um: FloatArray  # d: current mean austenite grain size
    d_in_um: FloatArray  # grain size at the start of the current interpass
    d_srx_um: FloatArray  # recrystallized grain size target of the current interpass
    d_rex_um: FloatArray  # recrystallized grains now: d_srx, growing once X >= 0.95
    d_rex_pow: FloatArray  # d_rex^m (um^m, m = gg_exponent): what grain growth adds to
    recrystallized_fraction: FloatArray  # X of the current interpass (1: undeformed)
    eps_a: FloatArray  # accumulated strain that drives the current interpass
    eps_pending: FloatArray  # sub-threshold strain since, fully retained for the next stroke
    avrami_integral: FloatArray  # sum dt / t05(T) of the current interpass (inf: none)
    mode: ModeArray  # RestorationMode of the current interpass
    eqplast: FloatArray  # cumulative equivalent plastic strain
    min_temperature_c: FloatArray  # coldest temperature seen (inf: none yet)
    frozen: BoolArray  # below Ms or quenched: no further evolution
    # 1/t05 = t05_rate_coeff_per_s * exp(-Q / (R T)), Q of the mode: fixed by the stroke
    # (0: no active interpass, or frozen).
    t05_rate_coeff_per_s: FloatArray

    @property
    def n_points(self) -> int:
        """Number of material points the state holds."""
        return int(self.grain_size_um.size)

    @property
    def retained_strain(self) -> FloatArray:
        """Strain a stroke now would add to: eps_pending + (1 - X) eps_a."""
        return self.eps_pending + (1.0 - self.recrystallized_fraction) * self.eps_a

    def copy(self) -> MicrostructureState:
        """An independent deep copy (the functions of this module update states in place)."""
        return MicrostructureState(**{f.name: getattr(self, f.name).copy() for f in fields(self)})


def initial_state(
    n_points: int | Sequence[int], material: Material = DEFAULT_MATERIAL
) -> MicrostructureState:
    """Undeformed, fully recrystallized austenite of size d0 (grain growth applies), no strain."""
    law = material.recrystallization
    d0 = float(material.initial_grain_size_um)

    def full(value: float) -> FloatArray:
        return np.full(n_points, value, dtype=np.float64)

    return MicrostructureState(
        grain_size_um=full(d0),
        d_in_um=full(d0),
        d_srx_um=full(d0),
        d_rex_um=full(d0),
        d_rex_pow=full(d0**law.gg_exponent),
        recrystallized_fraction=full(1.0),
        eps_a=full(0.0),
        eps_pending=full(0.0),
        avrami_integral=full(np.inf),
        mode=np.full(n_points, RestorationMode.NONE, dtype=np.int8),
        eqplast=full(0.0),
        min_temperature_c=full(np.inf),
        frozen=np.zeros(n_points, dtype=bool),
        t05_rate_coeff_per_s=full(0.0),
    )


def apply_stroke(
    state: MicrostructureState,
    stroke_strain: ArrayOrFloat,
    strain_rate_per_s: ArrayOrFloat,
    temperature_c: ArrayOrFloat,
    material: Material = DEFAULT_MATERIAL,
) -> MicrostructureState:
    """Deposit one stroke's equivalent plastic strain and start the new interpass where due.

    ``strain_rate_per_s`` and ``temperature_c`` are the stroke's (mean) equivalent strain rate
    and temperature at each point; they select the branch (eps_c) and set Z'. In place.
    """
    law = material.recrystallization
    shape = state.grain_size_um.shape
    eps = np.broadcast_to(np.asarray(stroke_strain, dtype=np.float64), shape)
    if np.any(eps < 0.0):
        raise ValueError("stroke strain must be >= 0")
    t_c = np.broadcast_to(np.asarray(temperature_c, dtype=np.float64), shape)
    t_k = t_c + KELVIN_OFFSET
    rate = np.broadcast_to(np.asarray(strain_rate_per_s, dtype=np.float64), shape)

    state.eqplast = state.eqplast + eps
    state.min_temperature_c = np.minimum(state.min_temperature_c, t_c)
    total = eps + state.retained_strain
    start = ~state.frozen & (total >= law.min_strain)
    state.eps_pending = np.where(start, 0.0, state.eps_pending + eps)
    if not np.any(start):
        return state

    d = state.grain_size_um
    strain = np.maximum(total, law.min_strain)  # only used where start (>= min_strain)
    if law.metadynamic:
        eps_c = material.flow.critical_strain_ratio * material.flow.peak_strain(
            np.maximum(rate, law.min_strain_rate_per_s), t_k, d
        )
        mrx = start & (total >= eps_c)
    else:
        mrx = np.zeros(shape, dtype=bool)
    d_new = np.where(
        mrx,
        law.mrx_grain_size_um(rate, t_k, d),
        law.srx_grain_size_um(strain, d),
    )
    prefactor_s = np.where(mrx, law.mrx_t05_prefactor_s(rate, t_k), law.t05_prefactor_s(strain, d))
    mode = np.where(mrx, RestorationMode.METADYNAMIC, RestorationMode.STATIC).astype(np.int8)

    state.d_in_um = np.where(start, d, state.d_in_um)
    state.d_srx_um = np.where(start, d_new, state.d_srx_um)
    state.d_rex_um = np.where(start, d_new, state.d_rex_um)
    state.d_rex_pow = np.where(start, d_new**law.gg_exponent, state.d_rex_pow)
    state.recrystallized_fraction = np.where(start, 0.0, state.recrystallized_fraction)
    state.eps_a = np.where(start, total, state.eps_a)
    state.avrami_integral = np.where(start, 0.0, state.avrami_integral)
    state.mode = np.where(start, mode, state.mode).astype(np.int8)
    state.t05_rate_coeff_per_s = np.where(start, 1.0 / prefactor_s, state.t05_rate_coeff_per_s)
    # d = X d_rex + (1 - X) d_in = d_in at X = 0: the mean size does not jump.
    return state


def _power(x: FloatArray, p: float) -> FloatArray:
    """x**p as a new array; the common exponents of these laws by sqrt and products (faster)."""
    if p == 4.0:
        y = x * x
        return y * y
    if p == 0.25:
        return np.sqrt(np.sqrt(x))
    if p == 1.5:
        return x * np.sqrt(x)
    if p == 2.0:
        return x * x
    if p == 1.0:
        return x.copy()
    if p == 0.5:
        return np.sqrt(x)
    return np.power(x, p)


def advance(
    state: MicrostructureState,
    dt_s: float,
    temperature_c: ArrayOrFloat,
    material: Material = DEFAULT_MATERIAL,
    temperature_end_c: ArrayOrFloat | None = None,
) -> MicrostructureState:
    """Advance all points by one substep of ``dt_s`` at ``temperature_c`` (C), in place.

    With ``temperature_end_c`` the substep runs at the mean of start and end temperatures (the
    end temperature decides freezing below Ms). Frozen points do not change.
    """
    if dt_s < 0.0:
        raise ValueError("dt_s must be >= 0")
    law = material.recrystallization
    t_start_c = np.asarray(temperature_c, dtype=np.float64)
    t_end_c = t_start_c if temperature_end_c is None else np.asarray(temperature_end_c)
    t_mid_c = t_start_c if temperature_end_c is None else 0.5 * (t_start_c + t_end_c)
    inv_t = 1.0 / (t_mid_c + KELVIN_OFFSET)
    r = GAS_CONSTANT_J_PER_MOL_K

    # Additivity rule I += dt / t05(T); frozen or inactive points have a zero rate coefficient.
    arrhenius = np.exp((-law.q_srx_j_per_mol / r) * inv_t)
    if law.q_mrx_j_per_mol != law.q_srx_j_per_mol:
        arrhenius = np.where(
            state.mode == RestorationMode.METADYNAMIC,
            np.exp((-law.q_mrx_j_per_mol / r) * inv_t),
            arrhenius,
        )
    di = state.t05_rate_coeff_per_s * (dt_s * arrhenius)
    i1 = np.add(state.avrami_integral, di, out=state.avrami_integral)
    # Part of the substep spent at X >= 0.95 (I is linear in time at constant T): exact
    # crossing, so isothermal growth does not depend on the step size. 1 where I = inf.
    after = np.subtract(i1, law.avrami_integral_at(law.complete_fraction))
    np.maximum(di, _TINY, out=di)
    np.divide(after, di, out=after)
    np.maximum(after, 0.0, out=after)
    np.minimum(after, 1.0, out=after)
    after *= (dt_s * law.k_gg_um4_per_s) * np.exp((-law.q_gg_j_per_mol / r) * inv_t)
    after[state.frozen] = 0.0
    d_rex_pow = np.add(state.d_rex_pow, after, out=state.d_rex_pow)  # frozen: unchanged
    state.d_rex_um = _power(d_rex_pow, 1.0 / law.gg_exponent)

    # Capped where X = 1 to machine precision: exp underflow (I = inf, long waits) is slow.
    x = _power(np.minimum(i1, (_EXP_FLOOR / _LN_HALF) ** (1.0 / law.avrami_n)), law.avrami_n)
    x *= _LN_HALF
    np.exp(x, out=x)
    np.subtract(1.0, x, out=x)
    state.recrystallized_fraction = x
    d = np.subtract(state.d_rex_um, state.d_in_um, out=state.grain_size_um)
    d *= x
    d += state.d_in_um

    t_low_c = t_end_c if temperature_end_c is None else np.minimum(t_start_c, t_end_c)
    np.minimum(state.min_temperature_c, t_low_c, out=state.min_temperature_c)
    if t_end_c.min() < material.ms_c:
        _freeze(state, np.broadcast_to(t_end_c < material.ms_c, state.frozen.shape))
    return state


def _freeze(state: MicrostructureState, where: BoolArray) -> None:
    state.frozen = state.frozen | where
    state.t05_rate_coeff_per_s = np.where(state.frozen, 0.0, state.t05_rate_coeff_per_s)


def quench(state: MicrostructureState) -> MicrostructureState:
    """Freeze all points: the prior-austenite grain size (and X) stay as they are. In place."""
    _freeze(state, np.ones(state.frozen.shape, dtype=bool))
    return state


def advance_history(
    state: MicrostructureState,
    steps: Iterable[tuple[float, ArrayOrFloat] | tuple[float, ArrayOrFloat, ArrayOrFloat]],
    material: Material = DEFAULT_MATERIAL,
) -> MicrostructureState:
    """Advance along substeps ``(dt_s, T_c)`` or ``(dt_s, T_start_c, T_end_c)``, in place."""
    for step in steps:
        if len(step) == 2:
            advance(state, step[0], step[1], material)
        else:
            advance(state, step[0], step[1], material, temperature_end_c=step[2])
    return state


def below_ar3(state: MicrostructureState, material: Material = DEFAULT_MATERIAL) -> BoolArray:
    """Points that have been below Ar3, where the austenite laws stop applying (a data flag)."""
    return state.min_temperature_c < material.ar3_c


__all__ = [
    "MicrostructureState",
    "RestorationMode",
    "advance",
    "advance_history",
    "apply_stroke",
    "below_ar3",
    "initial_state",
    "quench",
]
