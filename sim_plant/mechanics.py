"""Rigid-viscoplastic (flow formulation) FE of upsetting on the axisymmetric Q4 mesh.

The unknowns are nodal velocities (v_r, v_z). Each increment solves the stationarity of the
flow functional (Kobayashi, Oh & Altan, "Metal Forming and the Finite-Element Method", 1989)

    int sigma_bar(epsdot_bar) delta(epsdot_bar) dV + K int epsdot_v delta(epsdot_v) dV
        + int tau(v_slip) delta(v_slip) dS = 0

with the deviatoric part at 2 x 2 Gauss points and the incompressibility penalty with one
constraint per element (mean dilatation, see ``MechanicsSettings.volumetric``), die shear
friction tau = m (sigma_bar / sqrt 3) (2 / pi) arctan(|v_slip| / v0), Newton-Raphson with a
line search (secant steps where the tangent is singular), and an updated Lagrangian midpoint
update of the coordinates. Barrelling and dead-metal zones are not imposed: they follow from
the friction.

Choices (numbers measured on the 100 x 150 mm billet, strokes 0.3/0.3/0.4 in 0.1 s each):
- Time: the velocity is solved on the mid-increment shape x + v_guess dt/2 and applied over
  the whole increment (second order: homogeneous upsetting keeps its volume to 2e-4 after a
  true strain of 1). ``DEFAULT_N_INCREMENTS`` = 15 per stroke: against 40 increments the die
  force differs by 1.5 % and node positions by 0.13 mm (10: 3 %, 0.28 mm).
- The flow stress takes the strain at the start of the increment and the current strain rate;
  the rate sensitivity d ln sigma / d ln epsdot of the pluggable law enters the tangent by a
  finite difference, so any callable works (a constant one too).
- Side folding: a free side node that would cross a die plane is put on it (z clipped) and is
  a contact node (v_z fixed, friction) from the next increment on. The clipped penetration
  costs 0.05-0.3 % of the volume over three strokes (m = 0.3-1.0). Contact nodes never
  separate from a die (the upsetting pressure is compressive).
- Friction regularisation v0 = 1e-3 die speed: the strain of the die-face nodes (row 0 of the
  state) is 0.03 above its v0 -> 0 limit with m = 0.7 (0.082 against 0.049 after three
  strokes); one output row above the face it is converged (0.350 against 0.348).
- Mesh: at refine 2 the strain one output row above the die face is within 1-4 % of refine 4,
  the die-face nodes within 0.015-0.05 (they converge from above), the core within 1 %.
- Nodal strain: Gauss-point values extrapolated bilinearly to the element corners, then
  volume-weighted averaging of the elements around each node (``gauss_to_nodes``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import numpy.typing as npt
import scipy.linalg

from sim_plant.material import DEFAULT_MATERIAL, KELVIN_OFFSET, Material
from sim_plant.mesh import GAUSS_1, GAUSS_2X2, Mesh, quadrature, shape_functions

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
FlowStressFn = Callable[[FloatArray, FloatArray, FloatArray, FloatArray], FloatArray]
"""(strain, strain_rate_per_s, temperature_k, grain_size_um) -> flow stress in MPa."""

N_GP = 4  # 2 x 2 Gauss points per element
DEFAULT_N_INCREMENTS = 15
FREE_SURFACE, LOWER_DIE, UPPER_DIE = -1, 0, 1
_EXTERIOR_SIDES = ("bottom", "outer", "top")
_MPA = 1.0e6
_SQRT3 = float(np.sqrt(3.0))
_RATE_STEP = 1.001  # relative strain-rate step of the rate-sensitivity difference
_STEP_LIMIT = 1.0  # a Newton correction larger than |v| is taken as a singular tangent

# epsdot_bar^2 = e^T D e for e = (e_rr, e_zz, e_tt, gamma_rz): (2/3) of the deviatoric e'_ij e'_ij.
_DEV = (2.0 / 3.0) * np.array(
    [
        [2.0 / 3.0, -1.0 / 3.0, -1.0 / 3.0, 0.0],
        [-1.0 / 3.0, 2.0 / 3.0, -1.0 / 3.0, 0.0],
        [-1.0 / 3.0, -1.0 / 3.0, 2.0 / 3.0, 0.0],
        [0.0, 0.0, 0.0, 0.5],
    ]
)
# Two-point Gauss rule on an edge, s in [0, 1]: linear shape functions (1 - s, s), weights 1/2.
_EDGE_S = 0.5 + np.array([-0.5, 0.5]) / _SQRT3
_EDGE_N = np.stack([1.0 - _EDGE_S, _EDGE_S], axis=1)  # (gp, node)
# Bilinear extrapolation from the 2 x 2 Gauss points to the element corners.
_GP_TO_NODE = shape_functions(_SQRT3 * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0],
                                                 [-1.0, 1.0]]))[0]  # (node, gp)


class MechanicsConvergenceError(RuntimeError):
    """Newton-Raphson did not converge within the iteration limit."""


@dataclass(frozen=True)
class MechanicsSettings:
    """Numerical settings of the flow formulation (numerics, not material data).

    Attributes:
        penalty_factor: K = penalty_factor * sigma_mean / epsdot_nominal; 1e5 keeps the
            volumetric strain rate below about 1e-5 of the effective one while the banded
            Cholesky factor stays well conditioned.
        volumetric: 'mean' (default) penalises the element-mean dilatation int(epsdot_v dV) / V_e:
            one constraint per element like 1-point reduced integration (the same in plane
            strain, so no locking), but in axisymmetry it makes each element's volume rate
            vanish, which the centroid value (biased by the r-weight near the axis) does not;
            'centroid' is classic 1-point reduced integration (volume drift 1.5-5x larger).
        rate_cutoff_ratio: epsdot_0 / epsdot_nominal; below epsdot_0 the material is linear
            viscous with sigma_bar(epsdot_0) / epsdot_0, so rigid zones keep a finite viscosity.
        slip_velocity_ratio: v0 / die speed of the arctan friction law; with 1e-3, tau reaches
            99 % of m k at a slip of 0.064 die speed (slip at the die edge is about 0.1 die
            speed); much smaller v0 only stiffens the stick-slip transition for Newton.
        max_iterations, force_tolerance, velocity_tolerance: Newton stops when the free-dof
            residual is below force_tolerance * |reaction forces| and the last velocity
            correction below velocity_tolerance * |v| (DEFORM's defaults are 1e-2 and 1e-3).
            Against 1e-6 / 1e-5, 1e-3 / 1e-3 moves nodes by under 1e-3 mm over three strokes,
            the power balance closes to 3e-4, and it saves about 10 % of the iterations.
    """

    penalty_factor: float = 1.0e5
    volumetric: Literal["mean", "centroid"] = "mean"
    rate_cutoff_ratio: float = 1.0e-3
    slip_velocity_ratio: float = 1.0e-3
    max_iterations: int = 60
    force_tolerance: float = 1.0e-3
    velocity_tolerance: float = 1.0e-3
    contact_tolerance_m: float = 1.0e-9


@dataclass(frozen=True)
class ContactSet:
    """Which boundary nodes and edges touch which die, and which edges are free surface.

    Edges are node pairs (n, 2) along the bottom, outer and top sides of the half-section
    (the axis is a symmetry line, never a surface). Side nodes that fold onto a die plane
    are contact nodes like the die faces themselves. ``exterior_die`` classifies every
    exterior edge in the order bottom, outer, top (that of ``thermal.exterior_edges``):
    LOWER_DIE, UPPER_DIE or FREE_SURFACE; the edge lists keep that order.
    """

    lower_nodes: IntArray
    upper_nodes: IntArray
    lower_edges: IntArray
    upper_edges: IntArray
    free_edges: IntArray
    exterior_die: IntArray


@dataclass(frozen=True)
class IncrementResult:
    """Everything the coupled thermal and microstructure steps need from one increment.

    Gauss-point arrays are (n_el, 4) in the order of ``mesh.GAUSS_2X2``; they are evaluated on
    the mid-increment configuration ``coords_mid_m`` (midpoint rule), which is also the one to
    integrate powers on. Friction power tau |v_slip| per edge is the area average over the edge
    (W/m2, all of it: the caller splits it between billet and die), so its integral is
    value * 2 pi r_mid * length on ``coords_mid_m``; ``friction_power_w_m2`` covers every
    exterior edge (zero on free surface, order of ``ContactSet.exterior_die``), the lower and
    upper arrays follow ``contact.lower_edges`` and ``contact.upper_edges``.
    """

    coords_m: FloatArray
    coords_mid_m: FloatArray
    velocity_m_s: FloatArray
    strain_rate_gp_per_s: FloatArray
    stress_gp_pa: FloatArray
    plastic_power_gp_w_m3: FloatArray
    d_strain_gp: FloatArray
    contact: ContactSet
    friction_power_w_m2: FloatArray
    friction_power_lower_w_m2: FloatArray
    friction_power_upper_w_m2: FloatArray
    die_force_n: float
    lower_die_force_n: float
    die_top_z_m: float
    die_speed_m_s: float
    dt_s: float
    plastic_power_w: float
    friction_power_w: float
    penalty_power_w: float
    newton_iterations: int


@dataclass(frozen=True)
class StrokeResult:
    """One stroke: the increments in order and the state at its end."""

    increments: list[IncrementResult]
    coords_m: FloatArray
    strain_gp: FloatArray
    die_top_z_m: float
    die_speed_m_s: float

    @property
    def die_force_n(self) -> FloatArray:
        """Upper-die force (N) of every increment, in order."""
        return np.array([inc.die_force_n for inc in self.increments])


def die_speed_m_s(height_m: float, height_strain: float, upsetting_time_s: float) -> float:
    """Constant die speed that gives a true height strain in the upsetting time."""
    if upsetting_time_s <= 0.0 or height_strain <= 0.0:
        raise ValueError("upsetting time and height strain must be positive")
    return float(height_m * (1.0 - np.exp(-height_strain)) / upsetting_time_s)


def find_contact(
    mesh: Mesh, coords_m: FloatArray, die_top_z_m: float | None, tolerance_m: float = 1.0e-9
) -> ContactSet:
    """Die contact from geometry: bottom (top) face plus side nodes on the die plane.

    ``die_top_z_m = None`` means the upper die is away (waits: the billet rests on the lower
    die, top face free).
    """
    bottom, top, outer = (mesh.boundary_nodes(s) for s in ("bottom", "top", "outer"))
    z_outer = coords_m[outer, 1]
    lower = np.union1d(bottom, outer[z_outer <= tolerance_m])
    if die_top_z_m is None:
        upper = np.empty(0, dtype=np.intp)
    else:
        upper = np.union1d(top, outer[z_outer >= die_top_z_m - tolerance_m])
    edges = np.concatenate([mesh.boundary_edges(s) for s in _EXTERIOR_SIDES])
    on_lower = np.isin(edges, lower).all(axis=1)
    on_upper = np.isin(edges, upper).all(axis=1) & ~on_lower
    die = np.full(len(edges), FREE_SURFACE, dtype=np.intp)
    die[on_lower] = LOWER_DIE
    die[on_upper] = UPPER_DIE
    return ContactSet(
        lower_nodes=lower.astype(np.intp),
        upper_nodes=upper.astype(np.intp),
        lower_edges=edges[on_lower],
        upper_edges=edges[on_upper],
        free_edges=edges[die == FREE_SURFACE],
        exterior_die=die,
    )


_VOLUMES: list[tuple[IntArray, FloatArray, FloatArray]] = []  # (elements, coords, volumes)


def _element_volumes(mesh: Mesh, coords_m: FloatArray) -> FloatArray:
    """Element volumes on ``coords_m``, remembered for the last configuration.

    The plant recovers several nodal fields on one configuration in a row (the state after a
    wait): one quadrature serves them all.
    """
    for elements, coords, vol in _VOLUMES:
        if elements is mesh.elements and np.array_equal(coords, coords_m):
            return vol
    vol = quadrature(coords_m, mesh.elements, GAUSS_2X2).dvol.sum(axis=1)
    _VOLUMES[:] = [(mesh.elements, coords_m.copy(), vol)]
    return vol


def gauss_to_nodes(mesh: Mesh, coords_m: FloatArray, values_gp: FloatArray) -> FloatArray:
    """Nodal values from 2 x 2 Gauss-point values.

    Each element's bilinear fit through its four Gauss points is extrapolated to its corners,
    and a node takes the volume-weighted mean over its elements. Exact for bilinear fields, and
    unlike plain element averaging it does not pull die-face nodes half an element inward,
    which matters for the near-die layer the controller watches.
    """
    vol = _element_volumes(mesh, np.asarray(coords_m, dtype=np.float64))
    corner = np.asarray(values_gp, dtype=np.float64) @ _GP_TO_NODE.T  # (n_el, 4 nodes)
    idx = mesh.elements.ravel()
    num = np.bincount(idx, weights=(corner * vol[:, None]).ravel(), minlength=mesh.n_nodes)
    den = np.bincount(idx, weights=np.repeat(vol, 4), minlength=mesh.n_nodes)
    out: FloatArray = num / den
    return out


def nodal_eqplast(mesh: Mesh, coords_m: FloatArray, strain_gp: FloatArray) -> FloatArray:
    """Equivalent plastic strain at the nodes (extrapolation clipped at zero)."""
    out: FloatArray = np.maximum(gauss_to_nodes(mesh, coords_m, strain_gp), 0.0)
    return out


def output_eqplast(mesh: Mesh, coords_m: FloatArray, strain_gp: FloatArray) -> FloatArray:
    """Equivalent plastic strain at the 21 x 11 output nodes of the state, shape (21, 11)."""
    out: FloatArray = nodal_eqplast(mesh, coords_m, strain_gp)[mesh.output_nodes]
    return out


@dataclass(frozen=True)
class _Geometry:
    """Element geometry of one increment (mid configuration), fixed during Newton."""

    b: FloatArray  # (n_el, gp, 32): B rows (e_rr, e_zz, e_tt, gamma_rz) x 8 dofs, flattened
    dvol: FloatArray  # (n_el, gp)
    bdb: FloatArray  # (n_el, gp, 36): B^T D B, the entries of the lower triangle
    bvol: FloatArray  # (n_el, 8): element dilatation operator
    vol_e: FloatArray  # (n_el,)


_Kinematics = tuple[FloatArray, FloatArray, FloatArray, FloatArray]
"""D e (n_el, gp, 4), strain rate, cut-off strain rate and flow stress (Pa) at one field."""


@dataclass(frozen=True)
class _Inputs:
    """Material state and numerical scales of one increment."""

    flow_mpa: Callable[[FloatArray], FloatArray]  # strain rate -> flow stress at this state
    rate_cutoff: float
    penalty: float
    slip_v0: float


@dataclass(frozen=True)
class _Friction:
    """Friction edges of one increment: quadrature and shear yield stress k."""

    rdofs: IntArray  # (n_edges, 2) radial dofs of the edge nodes
    dsurf: FloatArray  # (n_edges, 2 gp): 2 pi r ds on the mid configuration
    k_shear_pa: FloatArray  # (n_edges,)


@dataclass
class _Eval:
    """Residual (internal forces, N) at one velocity field, and its tangents on demand.

    The tangents (``StrokeSolver._tangent``) are built only for the iterates Newton factors:
    the converged state and rejected line-search trials never need them.
    """

    residual: FloatArray
    rate: FloatArray
    stress_pa: FloatArray
    friction_w_m2: FloatArray
    friction_w: float
    penalty_w: float
    rate_c: FloatArray  # strain rate with the rigid-zone cutoff (n_el, gp)
    flow_pa: FloatArray  # flow stress at rate_c (n_el, gp)
    w: FloatArray  # secant viscosity times volume (n_el, gp)
    qv: FloatArray  # (D e)^T B (n_el, gp, 8)
    slip: FloatArray  # slip velocity at the edge Gauss points (n_edges, 2)
    k_secant: FloatArray | None = None  # (n_el, 36) lower triangle, incl. penalty
    k_rank1: FloatArray | None = None  # (n_el, 36) consistent softening along epsdot
    k_edge: FloatArray | None = None  # (n_edges, 2, 2) friction tangent


@dataclass(frozen=True)
class _Assembly:
    """Banded assembly for one set of fixed dofs (rows and columns eliminated)."""

    index: IntArray  # bin of each lower element entry in ``StrokeSolver._band_pattern``,
    # one past the last bin for the entries of eliminated rows and columns
    fixed: IntArray  # the fixed dofs
    free: IntArray  # the free dofs


@dataclass
class StrokeSolver:
    """Velocity solver for upsetting increments on one mesh topology.

    Holds what depends only on the topology (dof maps, banded assembly index) and the previous
    increment's velocity field as the warm start of Newton-Raphson. The caller advances the
    coordinates increment by increment and may interleave a thermal step between them.
    The tangent is symmetric (positive definite for a rate-sensitive flow law; a secant step
    covers the rate-insensitive limit) with a bandwidth of 2 (nr + 2) + 1 dofs under the
    mesh's row-wise numbering, so it is assembled straight into LAPACK band storage through a
    precomputed index map and factored by banded Cholesky (dpbtrf, lower form): about 0.5 ms at
    refine 2, where scipy.sparse splu takes about 7 ms and the upper band form 1.3 ms.
    A solver is not reentrant: the element operators and the band live in work arrays that
    every increment overwrites.
    """

    mesh: Mesh
    material: Material = DEFAULT_MATERIAL
    flow_stress_mpa: FlowStressFn | None = None
    friction_factor: float | None = None
    settings: MechanicsSettings = field(default_factory=MechanicsSettings)

    def __post_init__(self) -> None:
        if self.settings.volumetric not in ("mean", "centroid"):
            raise ValueError("settings.volumetric must be 'mean' or 'centroid'")
        mesh = self.mesh
        self._m = float(self.material.friction_factor if self.friction_factor is None
                        else self.friction_factor)
        if not 0.0 <= self._m <= 1.0:
            raise ValueError(f"friction factor must be in [0, 1], got {self._m}")
        self.n_dofs = 2 * mesh.n_nodes
        el = mesh.elements
        self._edofs = np.stack([2 * el, 2 * el + 1], axis=2).reshape(len(el), 8)
        # Lower band storage for LAPACK dpbtrf: ab[i - j, j] = A[i, j] for i >= j.
        self._bw = int((self._edofs.max(axis=1) - self._edofs.min(axis=1)).max())
        gi = np.broadcast_to(self._edofs[:, :, None], (len(el), 8, 8))
        gj = np.broadcast_to(self._edofs[:, None, :], (len(el), 8, 8))
        lower = (gi >= gj).reshape(len(el), 64)
        self._band_shape = (self._bw + 1, self.n_dofs)
        # The lower-triangle element entries in assembly order (element by element, the same
        # 36 of the 64 entries of each): global row and column.
        self._low_i = gi.reshape(len(el), 64)[lower]
        self._low_j = gj.reshape(len(el), 64)[lower]
        if not np.all(lower == lower[0]):
            raise ValueError("the element node order must be the same in every element")
        self._low_cols = np.flatnonzero(lower[0])  # the same 36 of 64 in every element
        # Band positions that can be non-zero (ab[i - j, j], Fortran order), numbered compactly:
        # the assembly sums into these bins and scatters them into one reused band buffer
        # (a fresh band per solve costs more in page faults than the factorization's fill-in).
        low_flat = self._low_j * self._band_shape[0] + (self._low_i - self._low_j)
        self._band_pattern = np.unique(low_flat)
        self._low_index = np.searchsorted(self._band_pattern, low_flat)
        self._band_buffer = np.zeros(self._band_shape[0] * self.n_dofs)
        self._assemblies: dict[bytes, _Assembly] = {}
        # Exterior edges and their adjacent elements (for the friction shear yield stress k).
        nr, nz = mesh.nr, mesh.nz
        self._exterior_edges = np.concatenate(
            [mesh.boundary_edges(side) for side in _EXTERIOR_SIDES]).astype(np.intp)
        adjacent = {"bottom": np.arange(nr), "outer": np.arange(nz) * nr + nr - 1,
                    "top": (nz - 1) * nr + np.arange(nr)}
        self._exterior_element = np.concatenate(
            [adjacent[side] for side in _EXTERIOR_SIDES]).astype(np.intp)
        self._axis_nodes = mesh.boundary_nodes("axis")
        # Work arrays reused from increment to increment (see ``_geometry``).
        n_el = len(el)
        self._buffers = {
            "b": np.zeros((n_el, N_GP, 4, 8)),
            "db": np.zeros((n_el, N_GP, 4, 8)),
            "bdb": np.zeros((n_el, N_GP, 8, 8)),
            "bdb_low": np.zeros((n_el, N_GP, len(self._low_cols))),
            "k_el": np.zeros((n_el, len(self._low_cols))),
        }
        # Warm start: the last velocity field, valid while the caller continues from the
        # coordinates the last increment returned (waits in between change nothing here).
        self._v_prev: FloatArray | None = None
        self._speed_prev = 0.0
        self._coords_end: FloatArray | None = None
        # The converged first increment from a cold start, reused when a new workpiece starts
        # from the same coordinates (the initial billet): saves about 15 Newton iterations.
        self._cold_start: tuple[FloatArray, float, FloatArray] | None = None

    def reset(self) -> None:
        """Forget the warm starts (the next increment starts from homogeneous upsetting)."""
        self._v_prev = None
        self._coords_end = None
        self._cold_start = None

    # ----------------------------------------------------------------------------- geometry
    def _geometry(self, coords: FloatArray) -> _Geometry:
        """Element operators on ``coords``.

        The large arrays live in buffers of the solver that the next call overwrites (only one
        increment's geometry is in use at a time): allocating them afresh for every increment
        costs more in page faults than computing them.
        """
        els = self.mesh.elements
        q = quadrature(coords, els, GAUSS_2X2)
        buf = self._buffers
        b = _b_matrix(q.dn_dx, q.n, q.r, out=buf["b"])  # (n_el, gp, 4, 8)
        bdb = np.matmul(np.swapaxes(b, 2, 3), np.matmul(_DEV, b, out=buf["db"]),
                        out=buf["bdb"])
        if self.settings.volumetric == "mean":
            bv = b[:, :, 0] + b[:, :, 1] + b[:, :, 2]
            vol_e = q.dvol.sum(axis=1)
            bvol = (q.dvol[:, None, :] @ bv)[:, 0] / vol_e[:, None]
        else:
            q1 = quadrature(coords, els, GAUSS_1)
            b1 = _b_matrix(q1.dn_dx, q1.n, q1.r)[:, 0]
            bvol = b1[:, 0] + b1[:, 1] + b1[:, 2]
            vol_e = q1.dvol[:, 0]
        n_el = len(els)
        bdb_low = np.take(bdb.reshape(n_el, N_GP, 64), self._low_cols, axis=2,
                          out=buf["bdb_low"])
        return _Geometry(b=b.reshape(n_el, N_GP, 32), dvol=q.dvol, bdb=bdb_low, bvol=bvol,
                         vol_e=vol_e)

    def _friction(self, contact: ContactSet, coords: FloatArray, flow_pa: FloatArray
                  ) -> _Friction:
        edges = self._exterior_edges[contact.exterior_die != FREE_SURFACE]
        element = self._exterior_element[contact.exterior_die != FREE_SURFACE]
        x = coords[edges]  # (n_edges, 2 nodes, 2)
        length = np.linalg.norm(x[:, 1] - x[:, 0], axis=1)
        r_gp = x[:, :, 0] @ _EDGE_N.T
        dsurf = 2.0 * np.pi * r_gp * (0.5 * length)[:, None]
        # k = sigma_bar / sqrt 3 of the adjacent element at the material's flow stress (not the
        # viscous stress of a rigid zone), frozen over the increment so the tangent is exact.
        k_shear = flow_pa[element].mean(axis=1) / _SQRT3
        return _Friction(rdofs=2 * edges, dsurf=dsurf, k_shear_pa=k_shear)

    # ---------------------------------------------------------------------------- physics
    def _flow_at(self, strain: FloatArray, temp_k: FloatArray, grain: FloatArray
                 ) -> Callable[[FloatArray], FloatArray]:
        """The flow law at this increment's material state, as a function of the rate only."""
        law = self.flow_stress_mpa
        if law is None:
            return self.material.flow.at_state(strain, temp_k, grain)
        return lambda rate: law(strain, rate, temp_k, grain)

    def _flow_pa(self, rate: FloatArray, inputs: _Inputs) -> FloatArray:
        out = inputs.flow_mpa(rate)
        return np.broadcast_to(np.asarray(out, dtype=np.float64) * _MPA, rate.shape)

    def _strain_rate(self, v: FloatArray, geo: _Geometry
                     ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Strain-rate components e (n_el, gp, 4), D e and the effective rate (n_el, gp)."""
        ve = v[self._edofs]
        n_el = len(ve)
        e = (geo.b.reshape(n_el, N_GP * 4, 8) @ ve[:, :, None]).reshape(n_el, N_GP, 4)
        de = (e.reshape(-1, 4) @ _DEV).reshape(e.shape)
        rate = np.sqrt(np.maximum(np.einsum("egc,egc->eg", e, de), 0.0))
        return e, de, rate

    def _evaluate(self, v: FloatArray, geo: _Geometry, fric: _Friction, inputs: _Inputs,
                  known: _Kinematics | None = None) -> _Eval:
        """Residual at ``v``; ``known``: (D e, rate, cut-off rate, flow stress) at ``v``."""
        n_el = len(self._edofs)
        ve = v[self._edofs]
        if known is None:
            _, de, rate = self._strain_rate(v, geo)
            rate_c = np.maximum(rate, inputs.rate_cutoff)
            flow = self._flow_pa(rate_c, inputs)
        else:
            de, rate, rate_c, flow = known
        eta = flow / rate_c  # secant viscosity sigma / epsdot, finite in rigid zones
        w = eta * geo.dvol
        qv = (de[:, :, None, :] @ geo.b.reshape(n_el, N_GP, 4, 8))[:, :, 0]  # (De)^T B
        f_el = (w[:, None, :] @ qv)[:, 0]
        div = np.einsum("ei,ei->e", geo.bvol, ve)
        kv = inputs.penalty * geo.vol_e
        f_el += (kv * div)[:, None] * geo.bvol
        residual = np.bincount(self._edofs.ravel(), weights=f_el.ravel(),
                               minlength=self.n_dofs).astype(np.float64, copy=False)
        friction_w_m2 = np.zeros(len(fric.rdofs))
        friction_w = 0.0
        vs = np.zeros((0, 2))
        if len(fric.rdofs) and self._m > 0.0:
            vs = v[fric.rdofs] @ _EDGE_N.T  # slip = v_r: the dies are flat and do not slide
            v0 = inputs.slip_v0
            amp = self._m * fric.k_shear_pa[:, None] * (2.0 / np.pi)
            tau = amp * np.arctan(vs / v0)
            f_edge = (tau * fric.dsurf) @ _EDGE_N
            np.add.at(residual, fric.rdofs.ravel(), f_edge.ravel())
            power = tau * vs * fric.dsurf
            friction_w_m2 = power.sum(axis=1) / fric.dsurf.sum(axis=1)
            friction_w = float(power.sum())
        return _Eval(residual=residual, rate=rate, stress_pa=eta * rate,
                     friction_w_m2=friction_w_m2, friction_w=friction_w,
                     penalty_w=float(np.sum(kv * div**2)), rate_c=rate_c, flow_pa=flow, w=w,
                     qv=qv, slip=vs)

    def _tangent(self, ev: _Eval, geo: _Geometry, fric: _Friction, inputs: _Inputs,
                 k_pen: FloatArray) -> None:
        """Element and friction tangents of ``ev`` (stored on it; built once)."""
        if ev.k_secant is not None:
            return
        n_el = len(self._edofs)
        ev.k_secant = (ev.w[:, None, :] @ geo.bdb)[:, 0] + k_pen
        # Consistent part along the current strain-rate direction: (m - 1) eta / epsdot^2,
        # m = d ln sigma / d ln epsdot by a finite difference of the pluggable flow law.
        flow_up = self._flow_pa(ev.rate_c * _RATE_STEP, inputs)
        m_rate = np.clip(np.log(flow_up / ev.flow_pa) / np.log(_RATE_STEP), 0.0, 1.0)
        plastic = ev.rate > inputs.rate_cutoff
        coef = np.where(plastic, (m_rate - 1.0) * ev.w / np.maximum(ev.rate, 1e-300) ** 2,
                        0.0)
        qv = ev.qv
        ev.k_rank1 = (np.swapaxes(qv * coef[:, :, None], 1, 2) @ qv).reshape(
            n_el, 64)[:, self._low_cols]
        ev.k_edge = np.zeros((0, 2, 2))
        if len(fric.rdofs) and self._m > 0.0:
            vs = ev.slip
            v0 = inputs.slip_v0
            amp = self._m * fric.k_shear_pa[:, None] * (2.0 / np.pi)
            dtau = amp / v0 / (1.0 + (vs / v0) ** 2) * fric.dsurf
            ev.k_edge = np.einsum("eg,gn,gm->enm", dtau, _EDGE_N, _EDGE_N)

    def _assembly(self, fixed: npt.NDArray[np.bool_]) -> _Assembly:
        """Element entries that survive the elimination of ``fixed`` (cached per pattern)."""
        key = fixed.tobytes()
        plan = self._assemblies.get(key)
        if plan is None:
            drop = fixed[self._low_i] | fixed[self._low_j]
            plan = _Assembly(index=np.where(drop, len(self._band_pattern), self._low_index),
                             fixed=np.flatnonzero(fixed), free=np.flatnonzero(~fixed))
            if len(self._assemblies) >= 16:  # contact patterns of a few strokes (0.3 MB each)
                self._assemblies.clear()
            self._assemblies[key] = plan
        return plan

    def _band(self, ev: _Eval, plan: _Assembly, k_edge_select: IntArray, edge_bins: IntArray,
              newton: bool) -> FloatArray:
        """Assemble the Newton tangent or the secant matrix in banded storage.

        The secant (direct-iteration) matrix is the tangent without the rank-one softening
        along the strain-rate direction: both are symmetric, the second positive definite
        whatever the flow law. Entries in a row or column of a fixed dof are left out (they
        are eliminated); the band is Fortran-ordered so LAPACK factors it in place.
        """
        assert ev.k_secant is not None and ev.k_rank1 is not None and ev.k_edge is not None
        k_el = (np.add(ev.k_secant, ev.k_rank1, out=self._buffers["k_el"]) if newton
                else ev.k_secant)
        n_bins = len(self._band_pattern)
        values = np.bincount(plan.index, weights=k_el.ravel(), minlength=n_bins + 1)
        if len(edge_bins):  # in order after the element entries
            np.add.at(values, edge_bins, ev.k_edge.ravel()[k_edge_select])
        flat = self._band_buffer
        flat.fill(0.0)
        flat[self._band_pattern] = values[:n_bins]
        band: FloatArray = flat.reshape(self.n_dofs, self._band_shape[0]).T
        return band

    def _solve(self, ab: FloatArray, rhs: FloatArray, plan: _Assembly) -> FloatArray | None:
        """Solve the banded system by Cholesky with the fixed dofs eliminated.

        The rows and columns of the fixed dofs are replaced by identity (``ab`` has none of
        their entries, and is overwritten). Returns None if the matrix is not positive
        definite.
        """
        ab[0, plan.fixed] = float(np.mean(ab[0, plan.free]))
        chol, info = scipy.linalg.lapack.dpbtrf(ab, lower=1, overwrite_ab=1)
        if info != 0:
            return None
        b = rhs.copy()
        b[plan.fixed] = 0.0
        out, info = scipy.linalg.lapack.dpbtrs(chol, b, lower=1, overwrite_b=1)
        return np.asarray(out, dtype=np.float64) if info == 0 else None

    def _newton(self, v: FloatArray, geo: _Geometry, fric: _Friction, inputs: _Inputs,
                fixed: npt.NDArray[np.bool_], start: _Kinematics | None = None
                ) -> tuple[FloatArray, _Eval, int]:
        """Newton-Raphson with line search from ``v``; ``start``: its kinematics, if known."""
        tol_f = self.settings.force_tolerance
        tol_v = self.settings.velocity_tolerance
        plan = self._assembly(fixed)
        # Friction tangent entries (lower triangle, free dofs) after the element entries.
        k_edge_select = edge_bins = np.zeros(0, dtype=np.intp)
        if len(fric.rdofs) and self._m > 0.0:
            i_idx = np.broadcast_to(fric.rdofs[:, :, None], (len(fric.rdofs), 2, 2)).ravel()
            j_idx = np.broadcast_to(fric.rdofs[:, None, :], (len(fric.rdofs), 2, 2)).ravel()
            keep = (i_idx >= j_idx) & ~fixed[i_idx] & ~fixed[j_idx]
            k_edge_select = np.flatnonzero(keep)
            edge_flat = j_idx[keep] * self._band_shape[0] + (i_idx[keep] - j_idx[keep])
            edge_bins = np.minimum(np.searchsorted(self._band_pattern, edge_flat),
                                   len(self._band_pattern) - 1)
            if not np.array_equal(self._band_pattern[edge_bins], edge_flat):
                raise ValueError("a friction edge couples dofs of no common element")
        kv = inputs.penalty * geo.vol_e
        rows, cols = np.divmod(self._low_cols, 8)
        k_pen = kv[:, None] * geo.bvol[:, rows] * geo.bvol[:, cols]  # lower triangle
        free = ~fixed
        ev = self._evaluate(v, geo, fric, inputs, start)
        r_free = r_ref = 0.0
        for it in range(1, self.settings.max_iterations + 1):
            # Newton step; where the flow law is (nearly) rate insensitive the tangent is
            # singular along the strain-rate direction and the step can explode: then take a
            # direct-iteration (secant) step, which is always a descent direction.
            self._tangent(ev, geo, fric, inputs, k_pen)
            dv = self._solve(self._band(ev, plan, k_edge_select, edge_bins, newton=True),
                             -ev.residual, plan)
            if dv is None or not np.linalg.norm(dv) <= _STEP_LIMIT * np.linalg.norm(v):
                dv = self._solve(self._band(ev, plan, k_edge_select, edge_bins, newton=False),
                                 -ev.residual, plan)
                if dv is None:
                    raise MechanicsConvergenceError("secant matrix not positive definite")
            g0 = float(ev.residual[free] @ dv[free])
            alpha = 1.0
            trial = self._evaluate(v + dv, geo, fric, inputs)
            g1 = float(trial.residual[free] @ dv[free])
            # The functional is convex, so g(alpha) = R(v + alpha dv) . dv increases with alpha:
            # on an overshoot, find its zero by a few regula falsi steps.
            if g0 < 0.0 and g1 > 0.8 * abs(g0):
                lo, glo, hi, ghi = 0.0, g0, 1.0, g1
                for _ in range(8):
                    alpha = lo - glo * (hi - lo) / (ghi - glo)
                    trial = self._evaluate(v + alpha * dv, geo, fric, inputs)
                    ga = float(trial.residual[free] @ dv[free])
                    if abs(ga) <= 0.5 * abs(g0):
                        break
                    if ga > 0.0:
                        hi, ghi = alpha, ga
                    else:
                        lo, glo = alpha, ga
            v = v + alpha * dv
            ev = trial
            r_free = float(np.linalg.norm(ev.residual[free]))
            r_ref = float(np.linalg.norm(ev.residual[fixed])) or 1.0
            if r_free <= tol_f * r_ref and alpha * np.linalg.norm(dv) <= tol_v * np.linalg.norm(v):
                return v, ev, it
        raise MechanicsConvergenceError(
            f"Newton did not converge in {self.settings.max_iterations} iterations "
            f"(free residual {r_free:.3e} N vs reactions {r_ref:.3e} N)")

    # ------------------------------------------------------------------------------- step
    def step(
        self,
        coords_m: FloatArray,
        temperature_gp_c: npt.ArrayLike,
        strain_gp: npt.ArrayLike,
        grain_gp_um: npt.ArrayLike,
        dt_s: float,
        die_top_z_m: float,
        die_speed_m_s: float,
    ) -> IncrementResult:
        """Advance one increment of the upper die moving down at constant speed.

        Args:
            coords_m: node coordinates (n_nodes, 2) at the start of the increment.
            temperature_gp_c: temperature (°C) at the 2 x 2 Gauss points, (n_el, 4) or
                broadcastable.
            strain_gp: equivalent strain at the Gauss points, same shape; the flow stress
                takes the strain at the start of the increment (explicit in strain, implicit
                in strain rate).
            grain_gp_um: grain size (µm) at the Gauss points, same shape.
            dt_s: increment duration.
            die_top_z_m: upper die plane at the start of the increment (lower die at z = 0).
            die_speed_m_s: downward speed of the upper die.

        Returns:
            The increment: end coordinates, mid-increment fields, contact, powers and forces.

        Raises:
            ValueError: a non-positive increment, die speed or die height, or a flow law that
                gives a non-positive or non-finite stress.
            MechanicsConvergenceError: the Newton iteration did not converge.
        """
        if dt_s <= 0.0 or die_speed_m_s <= 0.0 or die_top_z_m <= 0.0:
            raise ValueError("dt, die speed and die height must be positive")
        mesh = self.mesh
        shape = (mesh.n_elements, N_GP)
        coords = np.asarray(coords_m, dtype=np.float64)
        s = self.settings
        contact = find_contact(mesh, coords, die_top_z_m, s.contact_tolerance_m)
        fixed = np.zeros(self.n_dofs, dtype=bool)
        fixed[2 * self._axis_nodes] = True
        fixed[2 * contact.lower_nodes + 1] = True
        fixed[2 * contact.upper_nodes + 1] = True
        v_bc = np.zeros(self.n_dofs)
        v_bc[2 * contact.upper_nodes + 1] = -die_speed_m_s

        rate_nominal = die_speed_m_s / die_top_z_m
        inputs = _Inputs(
            flow_mpa=self._flow_at(
                np.broadcast_to(np.asarray(strain_gp, dtype=np.float64), shape),
                np.broadcast_to(np.asarray(temperature_gp_c, dtype=np.float64), shape)
                + KELVIN_OFFSET,
                np.broadcast_to(np.asarray(grain_gp_um, dtype=np.float64), shape)),
            rate_cutoff=rate_nominal * s.rate_cutoff_ratio,
            penalty=0.0,
            slip_v0=s.slip_velocity_ratio * die_speed_m_s,
        )
        warm = (self._v_prev is not None and self._coords_end is not None
                and np.array_equal(coords, self._coords_end))
        cached = (not warm and self._cold_start is not None
                  and np.array_equal(coords, self._cold_start[0]))
        passes = 1
        if warm:
            assert self._v_prev is not None
            v = self._v_prev * (die_speed_m_s / self._speed_prev)
        elif cached:
            assert self._cold_start is not None
            v = self._cold_start[2] * (die_speed_m_s / self._cold_start[1])
        else:
            v = np.zeros(self.n_dofs)
            v[0::2] = coords[:, 0] * 0.5 * rate_nominal
            v[1::2] = -coords[:, 1] * rate_nominal
            passes = 2  # the homogeneous guess is a poor midpoint predictor: correct it once
        v = np.where(fixed, v_bc, v)

        iterations = 0
        for _ in range(passes):
            mid = self._fold(coords + 0.5 * dt_s * v.reshape(-1, 2),
                             die_top_z_m - 0.5 * dt_s * die_speed_m_s, contact)
            geo = self._geometry(mid)
            # Penalty and friction scales from the flow stress of the current guess.
            _, de, rate = self._strain_rate(v, geo)
            rate_c = np.maximum(rate, inputs.rate_cutoff)
            flow = self._flow_pa(rate_c, inputs)
            if not np.all(np.isfinite(flow) & (flow > 0.0)):
                raise ValueError("the flow law gave a non-positive or non-finite stress")
            inputs = replace(inputs, penalty=s.penalty_factor * float(np.mean(flow))
                             / rate_nominal)
            fric = self._friction(contact, mid, flow)
            v, ev, its = self._newton(v, geo, fric, inputs, fixed, (de, rate, rate_c, flow))
            iterations += its
        if not warm and not cached:
            self._cold_start = (coords.copy(), die_speed_m_s, v.copy())
        self._v_prev = v.copy()
        self._speed_prev = die_speed_m_s
        vel = v.reshape(-1, 2)
        die_top_new = die_top_z_m - dt_s * die_speed_m_s
        new_coords = self._fold(coords + dt_s * vel, die_top_new, contact)
        self._coords_end = new_coords
        friction = np.zeros(len(contact.exterior_die))
        friction[contact.exterior_die != FREE_SURFACE] = ev.friction_w_m2
        plastic = ev.stress_pa * ev.rate
        return IncrementResult(
            coords_m=new_coords,
            coords_mid_m=mid,
            velocity_m_s=vel.copy(),
            strain_rate_gp_per_s=ev.rate,
            stress_gp_pa=ev.stress_pa,
            plastic_power_gp_w_m3=plastic,
            d_strain_gp=ev.rate * dt_s,
            contact=contact,
            friction_power_w_m2=friction,
            friction_power_lower_w_m2=friction[contact.exterior_die == LOWER_DIE],
            friction_power_upper_w_m2=friction[contact.exterior_die == UPPER_DIE],
            die_force_n=-float(ev.residual[2 * contact.upper_nodes + 1].sum()),
            lower_die_force_n=float(ev.residual[2 * contact.lower_nodes + 1].sum()),
            die_top_z_m=die_top_new,
            die_speed_m_s=die_speed_m_s,
            dt_s=dt_s,
            plastic_power_w=float(np.sum(plastic * geo.dvol)),
            friction_power_w=ev.friction_w,
            penalty_power_w=ev.penalty_w,
            newton_iterations=iterations,
        )

    def _fold(self, coords: FloatArray, die_top_z_m: float, contact: ContactSet) -> FloatArray:
        """Keep nodes inside the die gap; contact nodes sit exactly on their die plane.

        A side node that would cross a die plane lands on it and becomes a contact node of the
        next increment (side folding).
        """
        out = coords.copy()
        out[:, 1] = np.clip(out[:, 1], 0.0, die_top_z_m)
        out[contact.lower_nodes, 1] = 0.0
        out[contact.upper_nodes, 1] = die_top_z_m
        out[self._axis_nodes, 0] = 0.0
        return out


def _b_matrix(dn_dx: FloatArray, n: FloatArray, r: FloatArray, out: FloatArray | None = None
              ) -> FloatArray:
    """Axisymmetric strain-rate operator (n_el, gp, 4, 8), dofs ordered (v_r, v_z) per node.

    ``out`` (zero where B is structurally zero, e.g. from an earlier call) is filled in place.
    """
    n_el, n_gp = r.shape
    b = np.zeros((n_el, n_gp, 4, 8)) if out is None else out
    b[:, :, 0, 0::2] = dn_dx[:, :, 0]  # e_rr = d v_r / d r
    b[:, :, 1, 1::2] = dn_dx[:, :, 1]  # e_zz = d v_z / d z
    b[:, :, 2, 0::2] = n[None, :, :] / r[:, :, None]  # e_tt = v_r / r
    b[:, :, 3, 0::2] = dn_dx[:, :, 1]  # gamma_rz = d v_r / d z + d v_z / d r
    b[:, :, 3, 1::2] = dn_dx[:, :, 0]
    return b


def run_stroke(
    solver: StrokeSolver,
    coords_m: FloatArray,
    strain_gp: npt.ArrayLike,
    height_strain: float,
    upsetting_time_s: float,
    temperature_gp_c: npt.ArrayLike,
    grain_gp_um: npt.ArrayLike,
    n_increments: int = DEFAULT_N_INCREMENTS,
    after_increment: Callable[[IncrementResult], npt.ArrayLike | None] | None = None,
) -> StrokeResult:
    """One upsetting stroke of a true height strain at constant die speed.

    The upper die starts on the current top face. ``after_increment`` (e.g. a thermal step)
    sees every increment and may return new Gauss-point temperatures for the next one.
    """
    if n_increments < 1:
        raise ValueError("n_increments must be >= 1")
    coords = np.asarray(coords_m, dtype=np.float64).copy()
    mesh = solver.mesh
    shape = (mesh.n_elements, N_GP)
    strain = np.broadcast_to(np.asarray(strain_gp, dtype=np.float64), shape).copy()
    temperature = np.broadcast_to(np.asarray(temperature_gp_c, dtype=np.float64), shape)
    die_top = float(coords[mesh.boundary_nodes("top"), 1].max())
    speed = die_speed_m_s(die_top, height_strain, upsetting_time_s)
    dt = upsetting_time_s / n_increments
    increments: list[IncrementResult] = []
    for _ in range(n_increments):
        inc = solver.step(coords, temperature, strain, grain_gp_um, dt, die_top, speed)
        coords = inc.coords_m
        die_top = inc.die_top_z_m
        strain = strain + inc.d_strain_gp
        increments.append(inc)
        if after_increment is not None:
            new_t = after_increment(inc)
            if new_t is not None:
                temperature = np.broadcast_to(np.asarray(new_t, dtype=np.float64), shape)
    return StrokeResult(increments=increments, coords_m=coords, strain_gp=strain,
                        die_top_z_m=die_top, die_speed_m_s=speed)


__all__ = [
    "DEFAULT_N_INCREMENTS",
    "FREE_SURFACE",
    "LOWER_DIE",
    "UPPER_DIE",
    "ContactSet",
    "FlowStressFn",
    "IncrementResult",
    "MechanicsConvergenceError",
    "MechanicsSettings",
    "StrokeResult",
    "StrokeSolver",
    "die_speed_m_s",
    "find_contact",
    "gauss_to_nodes",
    "nodal_eqplast",
    "output_eqplast",
    "run_stroke",
]
