"""The workpiece's geometry from its silhouette: axis, faces, height and radius profile.

A least-squares fit of the whole silhouette by the union of the slices' ellipses of a solid of
revolution (``_SilhouetteModel``): the bottom face's centre, the height H and a spline radius
profile R(z), solved by ``deepforge_ros.ir.solver.levenberg_marquardt``. On a barrel upset with
friction the few mm next to each die face are seen edge-on or hidden behind the bulge, so the
faces' positions carry an uncertainty of about a px there (docs/ir_camera.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import interpolate

from deepforge_ros.ir.settings import ContourExtractionError, ContourExtractionSettings
from deepforge_ros.ir.solver import levenberg_marquardt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]

# The silhouette model (``_SilhouetteModel``); tuned on plant states s0..s3 (docs/ir_camera.md).
_PROFILE_SLICES = 161  # slices of the model solid, bottom face to top face
_KNOT_SPACING_PX = 3.0  # of the profile spline over image height, in the middle
_END_KNOT_SPACING_PX = 1.0  # near the first guesses of the faces, where barrels turn sharply
_KNOT_MARGIN_PX = 5.0  # the spline reaches this far beyond the first guesses of the faces
_SMOOTHING_STAGES_PX = (3.0, 0.3)  # weights of its coefficients' second differences
_HIDDEN_WEIGHT_PX = 10.0  # penalty on slopes steeper than the view (per unit of R' tan)
_MAX_TILT = 0.95  # |R' tan(el)| beyond which a slice has no outline point
_MAX_EVALUATIONS = 40  # per Levenberg-Marquardt stage
_STRAIGHT_SIDE_WIDTH = 0.98  # of the widest row: rows of a straight side
_STRAIGHT_SIDE_FRACTION = 0.5  # of the silhouette's height: a cylinder (the elevation check)


@dataclass(frozen=True)
class _Geometry:
    axis_col: float  # crop coordinates
    v0: float  # Y (= -row) of the bottom face centre
    height: float  # H, px of world length
    profile_r: FloatArray  # R at _PROFILE_SLICES heights xi = z / H equally spaced in [0, 1]
    top_apex: float  # Y of the highest silhouette point on the axis
    bottom_apex: float  # Y of the lowest silhouette point on the axis
    r_top_apex: float  # radius from the curvature of the top silhouette, aspect sin(el)
    r_top_side: float  # the top face's radius from the side silhouette; NaN if it is hidden
    asymmetry_px: float  # rms of the row mid-points about the axis

    def radius(self, xi: FloatArray) -> FloatArray:
        grid = np.linspace(0.0, 1.0, self.profile_r.size)
        return np.asarray(np.interp(xi, grid, self.profile_r))

    @property
    def r_top(self) -> float:
        return float(self.profile_r[-1])

    @property
    def r_bottom(self) -> float:
        return float(self.profile_r[0])

    @property
    def r_max(self) -> float:
        return float(self.profile_r.max())


def _fit_apex(d: FloatArray, y: FloatArray, sin_el: float, frac: float, r_guess: float,
              what: str) -> tuple[float, float]:
    """Fit (y - yc)^2 = sin^2 (R^2 - d^2) near d = 0; returns (apex height yc -+ s R, R)."""
    r_est = r_guess
    apex = np.nan
    for _ in range(3):
        use = np.isfinite(y) & (np.abs(d) <= frac * r_est)
        if use.sum() < 5:
            raise ContourExtractionError(f"cannot fit the {what} of the silhouette: only "
                                         f"{int(use.sum())} edge columns near the axis")
        a = np.stack([y[use], np.ones(int(use.sum()))], axis=1)
        rhs = y[use] ** 2 + (sin_el * d[use]) ** 2
        (c1, c0), *_ = np.linalg.lstsq(a, rhs, rcond=None)
        yc = 0.5 * c1
        r2 = (c0 + yc * yc) / sin_el**2
        if not np.isfinite(r2) or r2 <= 0.0:
            raise ContourExtractionError(f"cannot fit the {what} of the silhouette (no ellipse)")
        r_est = float(np.sqrt(r2))
        side = 1.0 if np.nanmedian(y[use]) > yc else -1.0
        apex = float(yc + side * sin_el * r_est)
    return apex, r_est


def _spline_pieces(knots: FloatArray) -> FloatArray:
    """Piecewise cubics of a cubic B-spline's basis, per knot interval.

    Per interval, the 4 basis functions that are non-zero there, as cubics in
    s = (y - t_mu) / (t_mu+1 - t_mu): (n_intervals, 4 functions, 4 powers); interval
    mu = 3, 4, ... carries functions mu - 3 .. mu. Sampled at 4 interior points of each interval
    (one scipy call for all) and solved for the cubics: exact, and well conditioned for s in
    [0, 1]. Evaluating these pieces is much cheaper than a BSpline call per residual.
    """
    n_coef = knots.size - 4
    mu = np.arange(3, n_coef)
    s = np.array([0.125, 0.375, 0.625, 0.875])
    y = knots[mu, None] + (knots[mu + 1] - knots[mu])[:, None] * s[None, :]
    design = interpolate.BSpline(knots, np.eye(n_coef), 3)(y.ravel()).reshape(mu.size, 4, n_coef)
    functions = (mu[:, None] - 3 + np.arange(4))[:, None, :]  # (interval, 1, function)
    values = np.take_along_axis(design, functions, axis=2)  # (interval, point, function)
    vander = s[:, None] ** np.arange(4)[None, :]  # (point, power)
    return np.asarray(np.linalg.solve(vander[None], values).transpose(0, 2, 1))


def _horner(c: FloatArray, s: FloatArray) -> FloatArray:
    """Cubics with coefficients c[..., power] at s (broadcast against c[..., 0])."""
    return ((c[..., 3] * s + c[..., 2]) * s + c[..., 1]) * s + c[..., 0]


def _horner_slope(c: FloatArray, s: FloatArray) -> FloatArray:
    """Derivatives in s of the cubics ``_horner`` evaluates."""
    return (3.0 * c[..., 3] * s + 2.0 * c[..., 2]) * s + c[..., 1]


@dataclass(slots=True)
class _ModelState:
    """The silhouette model evaluated at one parameter vector.

    It holds the residuals and what the normal equations need there
    (``_SilhouetteModel.evaluate``).
    """

    p: FloatArray
    residuals: FloatArray
    yc: FloatArray  # centre Y of every slice
    radius: FloatArray  # its radius R
    slope: FloatArray  # and dR/dY
    interval: IntArray  # its spline knot interval
    s: FloatArray  # and position there, in [0, 1]
    row_slice: IntArray  # the widest slice of every row (0 where none reaches it)
    width: FloatArray  # the half-width there
    cap_slices: tuple[IntArray, IntArray]  # the top (bottom) slice of every column (0: none)


class _SilhouetteModel:
    """Least-squares fit of a solid of revolution to the measured silhouette.

    The orthographic projection of a solid of revolution is the union of its slices' ellipses
    (centre z cos above the bottom centre v0, semi-axes R and R sin), so its outline is their
    envelope: per row the widest slice, per column the highest (top) or lowest (bottom) one.
    Parameters: v0, the top face centre v0 + H cos, and a cubic B-spline R(Y) over image
    height, reaching beyond both faces: moving a face then cuts the same profile elsewhere
    instead of stretching it, which keeps the fit out of the local minima where a barrel's
    steep ends are cut short. Rows are fitted where the outline is steeper than 45 degrees and
    columns where it is flatter, so every residual is close to a normal distance; the
    envelope theorem gives the Jacobian (only the slice that makes an edge moves it).
    Penalties: smoothness, and slopes steeper than the view (|R' tan| > _MAX_TILT), which
    the silhouette cannot see and which would otherwise let a face hide inside it.

    How it is computed (the fit is most of an extraction's time; all exact, so the residuals
    are those of a dense formulation up to rounding):
    * The spline is evaluated from per-interval cubics (``_spline_pieces``), not by a BSpline
      call per evaluation.
    * Widest slice per row: the maximum of w^2 = R^2 - ((Y - yc) / sin)^2, which orders the
      slices like the half-width w and needs no square root per slice.
    * Highest (lowest) slice per column: a slice is lower than any slice above (below) it that
      is at least as wide, at every column, so only the slices wider than all those above
      (below) them are searched: about half the slices on a barrel, a few on a cylinder.
    * Every data row of the Jacobian has 6 non-zeros (v0, the top face and the 4 spline
      coefficients of its slice), so the Jacobian is never formed: ``normal_equations``
      accumulates J^T J and J^T r from them for ``solver.levenberg_marquardt``.
    """

    def __init__(self, y_rows: FloatArray, w_rows: FloatArray, d_top: FloatArray,
                 y_top: FloatArray, d_bottom: FloatArray, y_bottom: FloatArray,
                 se: float, y_range: tuple[float, float]) -> None:
        self.se = se
        self.y_rows, self.w_rows = y_rows, w_rows
        # Per cap: squared column offsets from the axis, measured edges, up (+1) or down (-1).
        self.caps = ((d_top**2, y_top, 1.0), (d_bottom**2, y_bottom, -1.0))
        self.xi = np.linspace(0.0, 1.0, _PROFILE_SLICES)
        self.dyc_dp = np.stack([1.0 - self.xi, self.xi], axis=1)  # slice centre by (v0, y_top)
        lo, hi = y_range
        # dense knots near the first guesses of the faces, where barrels turn sharply
        m = _KNOT_MARGIN_PX
        ends = np.concatenate([np.arange(lo, lo + 2.0 * m, _END_KNOT_SPACING_PX),
                               np.arange(hi, hi - 2.0 * m, -_END_KNOT_SPACING_PX)])
        n_span = max(int(np.ceil((hi - lo - 4.0 * m) / _KNOT_SPACING_PX)), 1)
        middle = np.linspace(lo + 2.0 * m, hi - 2.0 * m, n_span + 1)
        inner = np.unique(np.concatenate([ends, middle, [lo, hi]]))
        inner = inner[(inner >= lo) & (inner <= hi)]
        knots = np.concatenate([np.full(3, lo), inner, np.full(3, hi)])
        self.n_coef = knots.size - 4
        self.pieces = _spline_pieces(knots)  # (interval, function, power)
        self.breaks = knots[4:self.n_coef]  # between the intervals
        self.starts = knots[3:self.n_coef]
        self.inv_width = 1.0 / (knots[4:self.n_coef + 1] - self.starts)
        self.windows = np.arange(inner.size - 1)[:, None] + np.arange(4)  # coefficients
        # Per interval and basis function: the cubic of the value and of the slope in Y.
        slope = np.zeros_like(self.pieces)
        slope[:, :, :3] = self.pieces[:, :, 1:] * np.arange(1.0, 4.0)
        slope *= self.inv_width[:, None, None]
        # (interval, kind and power, function): times the 4 coefficients, the two cubics.
        self.profile_pieces = np.ascontiguousarray(
            np.stack([self.pieces, slope], axis=2).transpose(0, 2, 3, 1).reshape(-1, 8, 4))
        self.y_rows_scaled = y_rows / se
        self.row_index = np.arange(y_rows.size)
        self.ones = np.ones(max(d_top.size, d_bottom.size))
        self.cap_columns = np.arange(self.ones.size)  # row indices into a cap's columns
        self.caps_se_d2 = (se**2 * d_top**2, se**2 * d_bottom**2)
        four = np.arange(4)
        self.pair_offsets = (four[:, None] * self.n_coef + four[None, :]).ravel()  # in J^T J
        self.face_offsets = np.array([[0], [self.n_coef]])  # rows v0, y_top of J^T J
        self.y_range = (lo, hi)
        self.n_data = y_rows.size + d_top.size + d_bottom.size
        self._state: _ModelState | None = None
        self.set_smoothing(_SMOOTHING_STAGES_PX[-1])

    def set_smoothing(self, weight_px: float) -> None:
        """The smoothness penalty: weight times the coefficients' second differences."""
        self.smoothing = weight_px
        eye = np.eye(self.n_coef)
        diff2 = weight_px * (eye[2:] - 2.0 * eye[1:-1] + eye[:-2])
        self.smoothing_normal = diff2.T @ diff2  # its constant block of J^T J
        self._state = None

    def _locate(self, p: FloatArray) -> tuple[FloatArray, IntArray, FloatArray]:
        """Centres Y of the slices, their spline intervals and positions s in them."""
        yc = p[0] + self.xi * (p[1] - p[0])
        y = np.minimum(np.maximum(yc, self.y_range[0]), self.y_range[1])
        interval = np.searchsorted(self.breaks, y, side="right")
        return yc, interval, (y - self.starts[interval]) * self.inv_width[interval]

    def slices(self, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centres Y, radii R and slopes dR/dY of the slices."""
        yc, interval, s = self._locate(p)
        return (yc, *self._radius(p, interval, s))

    def _radius(self, p: FloatArray, interval: IntArray,
                s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """R and dR/dY at the slices.

        The cubics of R and of its slope on every interval (``profile_pieces``) are evaluated
        together.
        """
        cubics = (self.profile_pieces @ p[2:][self.windows][:, :, None]).reshape(-1, 2, 4)
        both = _horner(cubics[interval], s[:, None])
        return np.maximum(both[:, 0], 1e-6), both[:, 1]

    def evaluate(self, p: FloatArray) -> _ModelState:
        """Residuals at p and what the normal equations need there.

        The result is kept for the next call: the solver asks for the normal equations where it
        last evaluated the residuals (and only there, so the Jacobian's factors wait for
        ``normal_equations``).
        """
        if self._state is not None and self._state.p.tobytes() == p.tobytes():  # same bits
            return self._state
        yc, interval, s = self._locate(p)
        radius, slope = self._radius(p, interval, s)
        r2 = radius * radius
        # Rows: the widest slice, by w^2 = R^2 - ((Y - yc) / sin)^2; none reaches the row:
        # width 0, slice 0.
        w2 = self.y_rows_scaled[:, None] - yc / self.se
        np.square(w2, out=w2)
        np.subtract(r2, w2, out=w2)
        k = w2.argmax(axis=1)
        w2 = w2[self.row_index, k]
        k[w2 <= 0.0] = 0
        w = np.sqrt(np.maximum(w2, 0.0))
        out = [w - self.w_rows]
        slices = []
        se_r2 = self.se**2 * r2
        for (_, y_edge, side), se_d2 in zip(self.caps, self.caps_se_d2, strict=True):
            edge, kc = self._cap(yc, radius, se_r2, se_d2, side)
            out.append(np.where(kc >= 0, edge - y_edge, -side * 10.0))
            kc[kc < 0] = 0
            slices.append(kc)
        coef = p[2:]
        out.append(self.smoothing * (coef[2:] - 2.0 * coef[1:-1] + coef[:-2]))
        # dR/dz tan = dR/dY cos tan = dR/dY sin
        out.append(_HIDDEN_WEIGHT_PX * np.maximum(np.abs(slope * self.se) - _MAX_TILT, 0.0))
        self._state = _ModelState(p=p.copy(), residuals=np.concatenate(out), yc=yc,
                                  radius=radius, slope=slope, interval=interval, s=s,
                                  row_slice=k, width=w, cap_slices=(slices[0], slices[1]))
        return self._state

    def _cap(self, yc: FloatArray, radius: FloatArray, se_r2: FloatArray, se_d2: FloatArray,
             side: float) -> tuple[FloatArray, IntArray]:
        """Silhouette above (side = +1) or below (-1) the columns at offsets d from the axis.

        It is the extreme of yc +- sqrt(sin^2 R^2 - sin^2 d^2) over the slices wider than |d|
        (given sin^2 R^2 and sin^2 d^2). A slice is dominated, at every column, by any slice
        above it (for the top; below it for the bottom) that is at least as wide; only the
        others are searched.

        Returns:
            The edge and its slice, -1 where none is that wide.
        """
        order = radius if side > 0 else radius[::-1]
        wider_after = np.maximum.accumulate(order[::-1])[-2::-1]  # widest after each slice
        keep = np.empty(order.size, dtype=bool)
        np.greater(order[:-1], wider_after, out=keep[:-1])
        keep[-1] = True
        cand = np.flatnonzero(keep if side > 0 else keep[::-1])
        q2 = se_r2[cand] - se_d2[:, None]
        valid = q2 >= 0.0
        np.maximum(q2, 0.0, out=q2)
        np.sqrt(q2, out=q2)
        q2 += side * yc[cand]
        q2[~valid] = -np.inf
        j = q2.argmax(axis=1)
        rows = self.cap_columns[:se_d2.size]
        return side * q2[rows, j], np.where(valid[rows, j], cand[j], -1)

    def residuals(self, p: FloatArray) -> FloatArray:
        """Silhouette residuals (rows, top columns, bottom columns, px), then the penalties."""
        return self.evaluate(p).residuals

    def normal_equations(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        """J^T J and J^T r at p, from the non-zeros of J, summed per slice.

        Data row i (slice k) is b_i dyc_k/dp + a_i dR_k/dp with dyc_k = (1 - xi_k, xi_k, 0)
        and dR_k = (slope_k (1 - xi_k), slope_k xi_k, basis_k), so it is e_i t_k on (v0, y_top)
        with t_k = (1 - xi_k, xi_k) and e_i = b_i + a_i slope_k, and a_i basis_k on the 4
        coefficients of slice k. Its products only need the sums over each slice's rows of
        e^2, e a, a^2, e r and a r. The hidden-slope penalty's active rows are
        sign 10 sin dbasis_k/dY; the smoothness penalty's block is constant.
        """
        st = self.evaluate(p)
        n, se = self.n_coef, self.se
        r = st.residuals
        # Per data row: its slice k, b (on dyc) and a (on dR), by the envelope theorem.
        k_row = st.row_slice
        wk = np.maximum(st.width, 1e-3)
        ks, bs = [k_row], [(self.y_rows - st.yc[k_row]) / (se * se * wk)]
        as_ = [st.radius[k_row] / wk]
        for (d2, _, side), kc in zip(self.caps, st.cap_slices, strict=True):
            ks.append(kc)
            bs.append(self.ones[:d2.size])
            as_.append(side * se * st.radius[kc]
                       / np.sqrt(np.maximum(st.radius[kc] ** 2 - d2, 1e-2)))
        k, a = np.concatenate(ks), np.concatenate(as_)
        e = np.concatenate(bs) + a * st.slope[k]
        r_data = r[:self.n_data]
        ee, ea, aa, er, ar = (np.bincount(k, w, minlength=self.xi.size)
                              for w in (e * e, e * a, a * a, e * r_data, a * r_data))
        basis = _horner(self.pieces[st.interval], st.s[:, None])  # (slice, 4)
        first, t = st.interval, self.dyc_dp
        hidden = r[self.n_data + n - 2:]
        active = np.flatnonzero(hidden > 0.0)
        if active.size:  # rows of their own, on the coefficients only
            sign = np.sign(st.slope[active]) * _HIDDEN_WEIGHT_PX * self.se
            dbasis = _horner_slope(self.pieces[st.interval[active]], st.s[active, None])
            dbasis *= (sign * self.inv_width[first[active]])[:, None]
            zero, one = np.zeros(active.size), np.ones(active.size)
            basis = np.concatenate([basis, dbasis])
            first = np.concatenate([first, first[active]])
            t = np.concatenate([t, np.zeros((active.size, 2))])
            ee, ea, er = (np.concatenate([v, zero]) for v in (ee, ea, er))
            aa = np.concatenate([aa, one])
            ar = np.concatenate([ar, hidden[active]])
        idx = first[:, None] + np.arange(4)  # coefficient of every basis value
        jtj = np.empty((n + 2, n + 2))
        jtj[:2, :2] = (t * ee[:, None]).T @ t
        cross = (t * ea[:, None])[:, :, None] * basis[:, None, :]  # (slice, face, coefficient)
        jtj[:2, 2:] = np.bincount((idx[:, None, :] + self.face_offsets).ravel(), cross.ravel(),
                                  minlength=2 * n).reshape(2, n)
        jtj[2:, :2] = jtj[:2, 2:].T
        pairs = (first * (n + 1))[:, None] + self.pair_offsets
        outer = (aa[:, None] * basis)[:, :, None] * basis[:, None, :]
        jtj[2:, 2:] = np.bincount(pairs.ravel(), outer.ravel(), minlength=n * n).reshape(n, n)
        jtj[2:, 2:] += self.smoothing_normal
        jtr = np.empty(n + 2)
        jtr[:2] = er @ t
        jtr[2:] = np.bincount(idx.ravel(), (ar[:, None] * basis).ravel(), minlength=n)
        jtr[2:] += self.smoothing_normal @ p[2:]
        return jtj, jtr



def _fit_geometry(
    left: FloatArray, right: FloatArray, top: FloatArray, bottom: FloatArray,
    s: ContourExtractionSettings,
) -> _Geometry:
    """Axis, bottom position v0, height H and radius profile R(xi) from the silhouette.

    The axis is the median mid-point of the rows. The top and bottom points on the axis are
    fitted with ellipses (they start the fit and report rows), then ``_SilhouetteModel`` fits
    v0, H and R to the whole outline: on a barrel the top and bottom edges come from slices
    inside the height (the bulge hides the die-side ends of the lateral surface), so neither
    the faces' ellipses nor a per-height side correction place the faces right.
    """
    el = np.deg2rad(s.elevation_deg)
    ce, se = np.cos(el), np.sin(el)
    half = 0.5 * (right - left)
    rows_ok = np.isfinite(half) & (half > 0.3 * np.nanmax(half))
    if rows_ok.sum() < 5:
        raise ContourExtractionError("cannot locate the axis: too few silhouette rows")
    axis = float(np.median(0.5 * (left + right)[rows_ok]))
    w_max = float(np.nanmax(half))
    d = np.arange(top.size, dtype=np.float64) - axis
    top_apex, r_top = _fit_apex(d, -top, se, 0.85, 0.6 * w_max, "top face ellipse")
    bottom_apex, r_bot = _fit_apex(d, -bottom, se, 0.6, 0.6 * w_max, "bottom edge")

    y_all = -np.arange(half.size, dtype=np.float64)
    side_rows = np.isfinite(half) & (np.abs(np.gradient(np.nan_to_num(half))) < 1.0)
    cols = {}
    for name, edge in (("top", -top), ("bottom", -bottom)):
        flat = np.isfinite(edge) & (np.abs(np.gradient(np.nan_to_num(edge))) < 1.0)
        cols[name] = flat & (np.abs(d) < w_max - 1.0)
    if side_rows.sum() < 8 or cols["top"].sum() < 5 or cols["bottom"].sum() < 5:
        raise ContourExtractionError("cannot measure the silhouette of the workpiece")
    v0 = bottom_apex + se * r_bot
    y_top = top_apex - se * r_top
    if y_top <= v0:
        raise ContourExtractionError("inconsistent silhouette: top below bottom")
    model = _SilhouetteModel(y_all[side_rows], half[side_rows], d[cols["top"]],
                             -top[cols["top"]], d[cols["bottom"]], -bottom[cols["bottom"]],
                             se, (v0 - _KNOT_MARGIN_PX, y_top + _KNOT_MARGIN_PX))
    x = np.concatenate([[v0, y_top], np.full(model.n_coef, float(np.median(half[side_rows])))])
    for smoothing in _SMOOTHING_STAGES_PX:  # stiff first, then let the data speak
        model.set_smoothing(smoothing)
        x = levenberg_marquardt(model, x, _MAX_EVALUATIONS)
    _, radius, _ = model.slices(x)
    v0, height = float(x[0]), float((x[1] - x[0]) / ce)
    if height <= 0.0 or not np.all(radius > 1e-3):
        raise ContourExtractionError("inconsistent silhouette: no positive height and radius "
                                     "profile fits it")
    # The elevation check needs the top face's radius independently of the elevation. On a
    # cylinder the side silhouette is straight from cap to cap, at the top face's radius. A
    # barrel hides the top face's rim behind its bulge, and its flexible profile trades the top
    # radius against the elevation: no check then (its widest rows are a band in the middle).
    wide = np.isfinite(half) & (half >= _STRAIGHT_SIDE_WIDTH * w_max)
    extent = top_apex - bottom_apex
    r_side = float("nan")
    if wide.sum() >= _STRAIGHT_SIDE_FRACTION * extent:
        r_side = float(np.median(half[wide]))
    mids = 0.5 * (left + right)[rows_ok]
    return _Geometry(axis_col=axis, v0=v0, height=height, profile_r=radius, top_apex=top_apex,
                     bottom_apex=bottom_apex, r_top_apex=r_top, r_top_side=r_side,
                     asymmetry_px=float(np.sqrt(np.mean((mids - axis) ** 2))))
