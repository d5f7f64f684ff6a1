"""Run-to-run correction from measured parts, and the chance constraint's margin.

The soft sensor cannot see everything that sets the grain size: a press whose grain growth,
recrystallization kinetics or die contact differ from the trained plant gives parts whose grain
size in field A differs from the prediction by a bias the camera never shows
(docs/control.md, "Learning from measured parts"). Metallography of sample parts measures it,
hours later and for some parts only. This module learns that bias, per press, and turns it into
the margin the MPC plans with.

The model. The residual of a part, r = (largest measured grain size in field A) - (largest
predicted at the same nodes), is linear in the part's last wait w = wt_3 (s), the wait between
the last stroke and the quench:

    r = b0 + b1 (w - W_REF) / W_SCALE + e,    e ~ N(0, sigma^2),

b0 the press's bias at the nominal last wait W_REF, b1 how the bias changes with it (on a press
whose grain growth differs from the plant's, the grains grow after the last recrystallization
for as long as that wait lasts: the longer, the further beyond the prediction), sigma the
spread of the model's error from part to part. All are
unknown: beta = (b0, b1) | sigma^2 ~ N(m, sigma^2 V) and sigma^2 ~ scaled inverse chi-square
(nu, s^2), the conjugate normal-inverse-gamma prior of Bayesian linear regression. A measured
residual updates (m, V, nu, s^2) exactly (``GrainCorrection.apply``); the predictive law of a
part with features x = (1, (w - W_REF) / W_SCALE) is Student-t with nu degrees of freedom,
location x'm and scale s sqrt(1 + x'Vx).

Drift. Dies warm up, wear, get replaced: the bias moves. Every part forged (its prediction
recorded) moves the evidence toward the prior's: the precision V^-1 and nu become
lambda x themselves + (1 - lambda) x the prior's (``forgetting_per_part`` lambda; stabilized
forgetting), so old parts weigh less and the margin grows back toward the prior's while
nothing is measured, and never beyond it.

The margin. For a risk alpha the MPC holds a plan with last wait w to a predicted largest
grain size in A of at most limit - margin(alpha, w), with

    margin(alpha, w) = x'm + t_nu(1 - alpha) * s * sqrt(1 + x'Vx),

so that P(true largest grain size in A > limit) <= alpha under the predictive law: the chance
constraint P(any node of A above the limit) <= alpha as one deterministic constraint per
candidate, which the MPC's exact grid search keeps exact.

The prior (``CorrectionSettings``) is the trained plant as measured: on 300 held-out nominal
cycles the decision-time error of the largest grain size in A, near the limit, has mean -0.005
um and spread 1.50 um (docs/results/decision_errors.json). A press that differs from the plant
starts from that prior and learns from its own parts.

Plain Python (numpy, scipy): no rclpy. Persisted as one JSON file per press, written
atomically (``save``/``load``), so a restarted controller goes on where it stopped.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.stats import t as student_t

from deepforge_ros import layout
from deepforge_ros.spec import PartSpec

FORMAT_NAME = "deepforge-grain-correction"
FORMAT_VERSION = 1
# A measured or predicted austenite grain size outside this range (um) is a unit or typing
# error (mm for um, an ASTM number), never a grain size of a hot-forged part.
GRAIN_SIZE_RANGE_UM = (1.0, 1000.0)
RISK_RANGE = (1.0e-4, 0.5)  # the chance constraint's risk: (0, 0.5], 1e-4 the smallest
METHOD_MAX_CHARS = 200
ID_MAX_CHARS = 128  # a workpiece or press id (the press names its parts in about 30)
KEY_ID_MAX_CHARS = 64  # a signed measurement's key id (16 hex digits in use)
SIGNATURE_MAX_BYTES = 64  # an Ed25519 signature
PREDICTIONS_KEPT = 2000  # parts whose prediction is kept for a late measurement (~1.5 days)
MEASURED_KEPT = 2000  # workpiece ids of applied measurements (a repeat is refused)
LOG_KEPT = 200  # updates kept in the state file's log
ALARM_RISK_FACTOR = 0.1  # the mismatch alarm plans at risk x this factor
W_REF_S = 10.0  # the last wait (s) at which b0 is the bias: the nominal recipe's
W_SCALE_S = 10.0  # the last wait (s) per unit of the slope feature


class MeasurementError(ValueError):
    """A measurement that is refused; the message is one line with the reason."""


class CorrectionFileError(ValueError):
    """A correction state file that cannot be used (corrupt, wrong format, another press)."""


@dataclass(frozen=True)
class Measurement:
    """Grain sizes measured on one finished part (``deepforge_msgs/PartMeasurement``).

    Attributes:
        workpiece_id: the part, as the press named it.
        rows, cols: node indices (z from the lower die 0..20, r from the axis 0..10) of each
            measured position.
        grain_size_um: the measured mean grain size at each position (um).
        method: how it was measured (for example "ASTM E112 linear intercept").
        measured_at_ns: when the lab measured it (Unix ns; 0 if unknown).
        press_id: the press the part was forged on ("" = the receiver's press).
        key_id, signature: the lab's Ed25519 key id and signature of the other fields
            (``graph.auth.MeasurementSigner``; empty: unsigned). This module does not check
            them: the graph layer's ``MeasurementVerifier`` does, before a measurement is
            applied.
    """

    workpiece_id: str
    rows: tuple[int, ...]
    cols: tuple[int, ...]
    grain_size_um: tuple[float, ...]
    method: str = ""
    measured_at_ns: int = 0
    press_id: str = ""
    key_id: str = ""
    signature: bytes = b""

    def validated(self) -> Measurement:
        """This measurement, checked; raises ``MeasurementError`` naming the first problem."""
        for what, text in (("workpiece id", self.workpiece_id), ("press id", self.press_id)):
            if len(text) > ID_MAX_CHARS:
                raise MeasurementError(f"measurement with a {what} of {len(text)} characters "
                                       f"(at most {ID_MAX_CHARS}): {text[:40]!r}...")
        if not self.workpiece_id.strip():
            raise MeasurementError("measurement without a workpiece id")
        n = len(self.grain_size_um)
        if n == 0:
            raise MeasurementError(f"{self.workpiece_id}: measurement holds no grain size")
        if len(self.rows) != n or len(self.cols) != n:
            raise MeasurementError(f"{self.workpiece_id}: {n} grain sizes for {len(self.rows)} "
                                   f"rows and {len(self.cols)} columns")
        low, high = GRAIN_SIZE_RANGE_UM
        for row, col, value in zip(self.rows, self.cols, self.grain_size_um, strict=True):
            if not (0 <= row < layout.N_ROWS and 0 <= col < layout.N_COLS):
                raise MeasurementError(f"{self.workpiece_id}: node ({row}, {col}) is outside "
                                       f"the {layout.N_ROWS} x {layout.N_COLS} grid")
            if not (math.isfinite(value) and low <= value <= high):
                raise MeasurementError(f"{self.workpiece_id}: grain size {value} um at node "
                                       f"({row}, {col}) is outside [{low:g}, {high:g}] um")
        if len(set(zip(self.rows, self.cols, strict=True))) != n:
            raise MeasurementError(f"{self.workpiece_id}: a node is measured twice")
        if len(self.method) > METHOD_MAX_CHARS:
            raise MeasurementError(f"{self.workpiece_id}: method longer than "
                                   f"{METHOD_MAX_CHARS} characters")
        if not 0 <= self.measured_at_ns < 2**63:
            raise MeasurementError(f"{self.workpiece_id}: measured_at_ns {self.measured_at_ns} "
                                   "is not a time (0 to 2^63 - 1 ns since 1970)")
        if len(self.key_id) > KEY_ID_MAX_CHARS or len(self.signature) > SIGNATURE_MAX_BYTES:
            raise MeasurementError(f"{self.workpiece_id}: key id or signature too long (at "
                                   f"most {KEY_ID_MAX_CHARS} characters, "
                                   f"{SIGNATURE_MAX_BYTES} bytes)")
        return self


def read_measurements_csv(path: Path | str) -> list[Measurement]:
    """Read measurements from a CSV file, one row per measured position.

    Columns: ``workpiece_id, row, col, grain_size_um`` and optionally ``method``,
    ``measured_at`` (ISO 8601 or Unix seconds) and ``press_id``. Rows of one workpiece form one
    measurement, in the file's order.

    Raises:
        MeasurementError: a missing column, a value that is not a number, or an invalid
            measurement (with the file and line).
    """
    from datetime import datetime

    path = Path(path)
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as error:
        raise MeasurementError(f"{path}: {error.strerror or error}") from None
    rows: dict[str, dict[str, Any]] = {}
    with handle:
        reader = csv.DictReader(handle)
        missing = {"workpiece_id", "row", "col", "grain_size_um"} - set(reader.fieldnames or ())
        if missing:
            raise MeasurementError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
        for line, record in enumerate(reader, start=2):
            try:
                wid = (record["workpiece_id"] or "").strip()
                entry = rows.setdefault(wid, {"rows": [], "cols": [], "values": [],
                                              "method": "", "at": 0, "press": "", "line": line})
                entry["rows"].append(int(record["row"]))
                entry["cols"].append(int(record["col"]))
                entry["values"].append(float(record["grain_size_um"]))
                entry["method"] = (record.get("method") or entry["method"]).strip()
                entry["press"] = (record.get("press_id") or entry["press"]).strip()
                at = (record.get("measured_at") or "").strip()
                if at:
                    try:
                        seconds = float(at)
                    except ValueError:
                        seconds = datetime.fromisoformat(at).timestamp()
                    entry["at"] = int(seconds * 1e9)
            except (TypeError, ValueError) as error:
                raise MeasurementError(f"{path}:{line}: {error}") from None
    out = []
    for wid, entry in rows.items():
        measurement = Measurement(wid, tuple(entry["rows"]), tuple(entry["cols"]),
                                  tuple(entry["values"]), entry["method"], entry["at"],
                                  entry["press"])
        try:
            out.append(measurement.validated())
        except MeasurementError as error:
            raise MeasurementError(f"{path}:{entry['line']}: {error}") from None
    if not out:
        raise MeasurementError(f"{path}: no measurement in the file")
    return out


@dataclass(frozen=True)
class CorrectionSettings:
    """The prior and the forgetting of the run-to-run correction (module docstring).

    Attributes:
        prior_bias_um: prior mean of b0 (0: the model is unbiased on its plant; measured
            -0.005 um on 124 held-out nominal cycles near the limit).
        prior_bias_sd_um: prior spread of b0 (1 um: a press is assumed close to the plant
            until its parts say otherwise); with ``prior_residual_sd_um`` it sets the prior
            weight (residual sd / bias sd)^2 = 2.25 parts.
        prior_residual_sd_um: prior part-to-part spread s_0 of the model's error (1.50 um on
            the trained plant near the limit).
        prior_slope_sd_um: prior spread of b1, the bias's change per ``W_SCALE_S`` of last
            wait (prior mean 0). 3 um: wide enough that a few measured parts at two last
            waits can teach it (the doubled grain growth needs about 8), at the price of a
            wider prior margin away from the nominal last wait (docs/control.md: 2 um gave a
            slope too shrunk to restore that press's spec within 5 measured parts).
        prior_count: nu_0, how many parts the prior's spread is worth.
        forgetting_per_part: lambda, the evidence kept per part forged (0.98: a part 35 parts
            ago weighs half).
    """

    prior_bias_um: float = 0.0
    prior_bias_sd_um: float = 1.0
    prior_slope_sd_um: float = 3.0
    prior_residual_sd_um: float = 1.5
    prior_count: float = 10.0
    forgetting_per_part: float = 0.98

    def __post_init__(self) -> None:
        checks = (("prior_bias_um", abs(self.prior_bias_um) <= 100.0, "within +-100 um"),
                  ("prior_bias_sd_um", 0.0 < self.prior_bias_sd_um <= 100.0, "in (0, 100] um"),
                  ("prior_slope_sd_um", 0.0 < self.prior_slope_sd_um <= 100.0,
                   "in (0, 100] um"),
                  ("prior_residual_sd_um", 0.0 < self.prior_residual_sd_um <= 100.0,
                   "in (0, 100] um"),
                  ("prior_count", 1.0 <= self.prior_count <= 1.0e4, "in [1, 1e4]"),
                  ("forgetting_per_part", 0.5 <= self.forgetting_per_part <= 1.0,
                   "in [0.5, 1]"))
        for name, ok, text in checks:
            value = getattr(self, name)
            if not (math.isfinite(value) and ok):
                raise ValueError(f"correction {name} = {value} must be {text}")

    @property
    def prior_precision(self) -> npt.NDArray[np.float64]:
        """V_0^-1: the prior coefficients' weight in parts, (sigma / prior sd)^2 each."""
        sd = np.array([self.prior_bias_sd_um, self.prior_slope_sd_um])
        return np.diag((self.prior_residual_sd_um / sd) ** 2)


def features(last_wait_s: float | npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Features (1, (w - W_REF_S) / W_SCALE_S) of last waits w: (..., 2)."""
    w = np.asarray(last_wait_s, dtype=np.float64)
    return np.stack([np.ones_like(w), (w - W_REF_S) / W_SCALE_S], axis=-1)


@dataclass(frozen=True)
class Update:
    """One applied measurement: the residual and the correction before and after."""

    workpiece_id: str
    residual_um: float
    measured_max_um: float
    predicted_max_um: float
    last_wait_s: float
    nodes: int
    bias_before_um: float
    bias_um: float
    slope_um: float
    spread_um: float
    measurements: int
    received_at_ns: int
    method: str = ""


def predictive_scales(x: npt.NDArray[np.float64], cov: npt.NDArray[np.float64],
                      scale2_um2: float) -> npt.NDArray[np.float64]:
    """The predictive scales s sqrt(1 + x'Vx) of a residual with features x (..., 2)."""
    quad = np.einsum("...i,ij,...j->...", x, cov, x)
    return np.asarray(np.sqrt(scale2_um2 * (1.0 + quad)))


@dataclass(frozen=True)
class MarginLaw:
    """The correction's predictive law at one risk, frozen for one decision.

    The margins of many candidate plans in plain numpy: the Student-t quantile and the
    posterior's covariance are computed once (``GrainCorrection.margin_law``), not per batch
    of candidates (scipy's quantile alone costs about as much as a decision's last stroke).
    """

    risk: float
    coef_um: tuple[float, float]
    cov: tuple[tuple[float, float], tuple[float, float]]  # V
    scale2_um2: float
    quantile: float  # t_nu(1 - risk)

    def scales_um(self, last_wait_s: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The predictive scales s sqrt(1 + x'Vx) at last waits (any shape)."""
        return predictive_scales(features(last_wait_s), np.asarray(self.cov), self.scale2_um2)

    @functools.cached_property
    def spread_um(self) -> float:
        """The predictive scale at the reference last wait ``W_REF_S`` (um)."""
        return float(self.scales_um(W_REF_S))

    def bias_um(self, last_wait_s: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The expected residual x'm at last waits (any shape)."""
        return np.asarray(features(last_wait_s) @ np.asarray(self.coef_um))

    def margins_um(self, last_wait_s: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The (1 - risk) quantile of the residual at last waits: the chance constraint's."""
        return self.bias_um(last_wait_s) + self.quantile * self.scales_um(last_wait_s)

    def fallback_margins_um(self, last_wait_s: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The bias at each last wait plus the quantile of the scale at ``W_REF_S``."""
        return self.bias_um(last_wait_s) + self.quantile * self.spread_um


@dataclass
class GrainCorrection:
    """The correction of one press: its posterior, the predictions awaiting measurement.

    Use: ``record_prediction`` for every part forged (the prediction its measurement will be
    compared with, and its last wait), ``apply`` for every measurement that arrives,
    ``margin_um`` / ``margins_um`` at every decision.
    """

    press_id: str = "press"
    settings: CorrectionSettings = field(default_factory=CorrectionSettings)
    coef_um: list[float] = field(default_factory=list)  # m = (b0, b1)
    precision: list[list[float]] = field(default_factory=list)  # V^-1 (2, 2)
    nu: float = math.nan
    scale2_um2: float = math.nan  # s^2
    measurements: int = 0
    parts_recorded: int = 0
    # workpiece id -> (231,) predicted final grain sizes and the part's last wait as the last
    # entry
    predictions: dict[str, list[float]] = field(default_factory=dict)
    measured: list[str] = field(default_factory=list)
    log: list[Update] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.coef_um:
            self.reset()

    def reset(self) -> None:
        """Back to the prior (the predictions awaiting measurement are kept)."""
        s = self.settings
        self.coef_um = [s.prior_bias_um, 0.0]
        self.precision = s.prior_precision.tolist()
        self.nu = s.prior_count
        self.scale2_um2 = s.prior_residual_sd_um ** 2
        self.measurements = 0
        self.measured = []
        self.log = []

    # ------------------------------------------------------------------ queries
    @property
    def mean_um(self) -> float:
        """b0: the bias at the reference last wait ``W_REF_S`` (um)."""
        return float(self.coef_um[0])

    @property
    def slope_um(self) -> float:
        """b1: the bias's change per ``W_SCALE_S`` of last wait (um)."""
        return float(self.coef_um[1])

    def margin_law(self, risk: float) -> MarginLaw:
        """The predictive law at ``risk`` in [1e-4, 0.5], frozen (``MarginLaw``)."""
        low, high = RISK_RANGE
        if not (math.isfinite(risk) and low <= risk <= high):
            raise ValueError(f"risk {risk} must lie in [{low:g}, {high:g}]")
        cov = np.linalg.inv(np.asarray(self.precision, dtype=np.float64))
        return MarginLaw(risk, (float(self.coef_um[0]), float(self.coef_um[1])),
                         ((float(cov[0, 0]), float(cov[0, 1])),
                          (float(cov[1, 0]), float(cov[1, 1]))),
                         float(self.scale2_um2), float(student_t.ppf(1.0 - risk, self.nu)))

    def _scales(self, x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """The predictive scales s sqrt(1 + x'Vx) of features x (..., 2)."""
        return predictive_scales(x, np.linalg.inv(np.asarray(self.precision)), self.scale2_um2)

    @property
    def spread_um(self) -> float:
        """The predictive scale of a part's residual at the reference last wait (um)."""
        return float(self._scales(features(W_REF_S)))

    def margins_um(self, risk: float, last_wait_s: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The margins below the limit that hold P(largest grain in A > limit) <= ``risk``.

        The (1 - risk) quantile of the predictive Student-t law of the residual of a part with
        each last wait (any shape; the result has its shape).
        """
        return self.margin_law(risk).margins_um(last_wait_s)

    def exceedance_probability(self, predicted_max_um: npt.ArrayLike, last_wait_s: npt.ArrayLike,
                               limit_um: float) -> npt.NDArray[np.float64]:
        """P(true largest grain in A > limit) of parts predicted at ``predicted_max_um``.

        Under the predictive law of their residual, each with its last wait (broadcast).
        """
        x = features(last_wait_s)
        loc = np.asarray(predicted_max_um, dtype=np.float64) + x @ np.asarray(self.coef_um)
        return np.asarray(student_t.sf((limit_um - loc) / self._scales(x), self.nu))

    def fallback_margins_um(self, risk: float, last_wait_s: npt.ArrayLike
                            ) -> npt.NDArray[np.float64]:
        """Margins with the expected bias at each last wait, the spread at ``W_REF_S``.

        What the MPC ranks plans by when none meets the chance constraint: the learned bias
        counts, the doubt that grows away from the waits measured does not.
        """
        return self.margin_law(risk).fallback_margins_um(last_wait_s)

    def margin_um(self, risk: float, last_wait_s: float = W_REF_S) -> float:
        """``margins_um`` of one last wait (default: the reference wait)."""
        return float(self.margins_um(risk, last_wait_s))

    def describe(self) -> str:
        """One line: the bias, its slope and spread and the evidence behind it."""
        return (f"bias {self.mean_um:+.2f} um at {W_REF_S:g} s of waits, "
                f"{self.slope_um:+.2f} um per {W_SCALE_S:g} s more, spread "
                f"{self.spread_um:.2f} um, {self.measurements} measured part(s) on "
                f"{self.press_id}")

    # ------------------------------------------------------------------ updates
    def record_prediction(self, workpiece_id: str, grain_size_um: npt.ArrayLike,
                          last_wait_s: float) -> None:
        """Keep a forged part's predicted final grain-size field (21, 11) for its measurement.

        Recording a new part forgets a little (module docstring). Recording the same part
        again replaces its prediction and forgets nothing.

        Args:
            workpiece_id: the part.
            grain_size_um: the predicted final grain-size field (21, 11), um.
            last_wait_s: the part's last wait wt_3 as applied (s).

        Raises:
            ValueError: not a finite (21, 11) field, or a last wait that is not a time.
        """
        grain = np.asarray(grain_size_um, dtype=np.float64)
        if grain.shape != (layout.N_ROWS, layout.N_COLS) or not np.isfinite(grain).all():
            raise ValueError(f"{workpiece_id}: predicted grain size must be a finite "
                             f"({layout.N_ROWS}, {layout.N_COLS}) field, got {grain.shape}")
        low, high = GRAIN_SIZE_RANGE_UM
        if grain.min() < low or grain.max() > high:
            raise ValueError(f"{workpiece_id}: predicted grain size {grain.min():.3g}.."
                             f"{grain.max():.3g} um is outside [{low:g}, {high:g}] um")
        if not (math.isfinite(last_wait_s) and 0.0 <= last_wait_s <= 1.0e4):
            raise ValueError(f"{workpiece_id}: last wait {last_wait_s} s is not a time")
        if workpiece_id not in self.predictions:
            self.parts_recorded += 1
            lam = self.settings.forgetting_per_part
            prior = self.settings.prior_precision
            self.precision = (lam * np.asarray(self.precision) + (1.0 - lam) * prior).tolist()
            self.nu = lam * self.nu + (1.0 - lam) * self.settings.prior_count
        self.predictions.pop(workpiece_id, None)
        self.predictions[workpiece_id] = [*(float(v) for v in grain.reshape(-1)),
                                          float(last_wait_s)]
        while len(self.predictions) > PREDICTIONS_KEPT:
            del self.predictions[next(iter(self.predictions))]

    def residual(self, measurement: Measurement, spec: PartSpec
                 ) -> tuple[float, float, float, float, int]:
        """(residual, measured max, predicted max, last wait, nodes) of a measurement.

        Over the measured nodes that lie in field A.

        Raises:
            MeasurementError: invalid, no prediction of the part kept, or no node in field A.
        """
        m = measurement.validated()
        if m.press_id and m.press_id != self.press_id:
            raise MeasurementError(f"{m.workpiece_id}: measured on press {m.press_id!r}, "
                                   f"this correction is {self.press_id!r}'s")
        kept = self.predictions.get(m.workpiece_id)
        if kept is None:
            raise MeasurementError(f"{m.workpiece_id}: no prediction of this part is kept "
                                   "(unknown part, or older than the last "
                                   f"{PREDICTIONS_KEPT} parts)")
        mask = spec.mask
        inside = [i for i, (r, c) in enumerate(zip(m.rows, m.cols, strict=True)) if mask[r, c]]
        if not inside:
            raise MeasurementError(f"{m.workpiece_id}: no measured node lies in field A")
        field_pred = np.asarray(kept[:-1]).reshape(layout.N_ROWS, layout.N_COLS)
        measured_max = max(m.grain_size_um[i] for i in inside)
        predicted_max = max(float(field_pred[m.rows[i], m.cols[i]]) for i in inside)
        return (measured_max - predicted_max, measured_max, predicted_max, kept[-1],
                len(inside))

    def apply(self, measurement: Measurement, spec: PartSpec,
              received_at_ns: int | None = None) -> Update:
        """Update the posterior with one measured part (exact conjugate update).

        Raises:
            MeasurementError: refused (``residual``'s reasons, or the part was measured
                already); the correction is then unchanged.
        """
        if measurement.workpiece_id in self.measured:
            raise MeasurementError(f"{measurement.workpiece_id}: a measurement of this part "
                                   "was applied already")
        r, measured_max, predicted_max, wait, nodes = self.residual(measurement, spec)
        before = self.mean_um
        x = features(wait)
        precision = np.asarray(self.precision)
        coef = np.asarray(self.coef_um)
        innovation = r - float(x @ coef)
        gain = 1.0 + float(x @ np.linalg.solve(precision, x))  # 1 + x'Vx
        new_precision = precision + np.outer(x, x)
        self.coef_um = np.linalg.solve(new_precision, precision @ coef + x * r).tolist()
        self.precision = new_precision.tolist()
        self.scale2_um2 = (self.nu * self.scale2_um2 + innovation ** 2 / gain) / (self.nu + 1.0)
        self.nu += 1.0
        self.measurements += 1
        self.measured.append(measurement.workpiece_id)
        # Its prediction is spent: a part is learned from once, however long ago it was
        # measured (``measured`` keeps only the last MEASURED_KEPT ids).
        self.predictions.pop(measurement.workpiece_id, None)
        del self.measured[:-MEASURED_KEPT]
        update = Update(measurement.workpiece_id, r, measured_max, predicted_max, wait, nodes,
                        before, self.mean_um, self.slope_um, self.spread_um, self.measurements,
                        time.time_ns() if received_at_ns is None else received_at_ns,
                        measurement.method)
        self.log.append(update)
        del self.log[:-LOG_KEPT]
        return update

    # ------------------------------------------------------------------ persistence
    def to_json(self) -> dict[str, Any]:
        """The state as a JSON-ready document (``from_json`` reads it back)."""
        return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "press_id": self.press_id,
                "settings": asdict(self.settings),
                "posterior": {"coef_um": self.coef_um, "precision": self.precision,
                              "nu": self.nu, "scale2_um2": self.scale2_um2},
                "measurements": self.measurements, "parts_recorded": self.parts_recorded,
                "measured": self.measured, "predictions": self.predictions,
                "log": [asdict(u) for u in self.log]}

    @classmethod
    def from_json(cls, doc: Any, where: str = "correction") -> GrainCorrection:
        """The state of a ``to_json`` document.

        Raises:
            CorrectionFileError: not this format, a missing key or a value out of range.
        """
        try:
            if doc.get("format") != FORMAT_NAME or doc.get("version") != FORMAT_VERSION:
                raise CorrectionFileError(f"{where}: not a {FORMAT_NAME} v{FORMAT_VERSION} "
                                          "file")
            settings = CorrectionSettings(**doc["settings"])
            post = doc["posterior"]
            coef = np.asarray(post["coef_um"], dtype=np.float64)
            precision = np.asarray(post["precision"], dtype=np.float64)
            nu, scale2 = float(post["nu"]), float(post["scale2_um2"])
            if (coef.shape != (2,) or precision.shape != (2, 2)
                    or not np.isfinite([*coef, *precision.ravel(), nu, scale2]).all()
                    or nu <= 0.0 or scale2 <= 0.0 or not np.allclose(precision, precision.T)
                    or np.linalg.eigvalsh(precision).min() <= 0.0):
                raise CorrectionFileError(f"{where}: posterior {post} is not a finite, "
                                          "positive definite one")
            predictions = {str(k): [float(x) for x in v]
                           for k, v in doc["predictions"].items()}
            if any(len(v) != layout.N_ROWS * layout.N_COLS + 1 or not all(map(math.isfinite, v))
                   for v in predictions.values()):
                raise CorrectionFileError(f"{where}: a kept prediction is not a finite "
                                          f"{layout.N_ROWS} x {layout.N_COLS} field and wait")
            state = cls(press_id=str(doc["press_id"]), settings=settings,
                        coef_um=coef.tolist(), precision=precision.tolist(), nu=nu,
                        scale2_um2=scale2,
                        measurements=int(doc["measurements"]),
                        parts_recorded=int(doc["parts_recorded"]), predictions=predictions,
                        measured=[str(w) for w in doc["measured"]],
                        log=[Update(**u) for u in doc["log"]])
        except CorrectionFileError:
            raise
        except (AttributeError, KeyError, TypeError, ValueError) as error:
            raise CorrectionFileError(f"{where}: {type(error).__name__}: {error}") from None
        return state

    def save(self, path: Path | str) -> None:
        """Write the state to ``path`` atomically (a failed write leaves the old file whole).

        Raises:
            OSError: the file could not be written (a full disk: the old state stays).
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with tmp.open("w", encoding="utf-8") as handle:
                json.dump(self.to_json(), handle, separators=(",", ":"))
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)

    @classmethod
    def load(cls, path: Path | str, press_id: str | None = None) -> GrainCorrection:
        """Read a state file written by ``save``.

        Raises:
            CorrectionFileError: unreadable, corrupt, or another press's (``press_id``).
        """
        path = Path(path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise CorrectionFileError(f"{path}: {type(error).__name__}: {error}") from None
        state = cls.from_json(doc, str(path))
        if press_id is not None and state.press_id != press_id:
            raise CorrectionFileError(f"{path}: the correction of press {state.press_id!r}, "
                                      f"not {press_id!r}")
        return state

    @classmethod
    def open(cls, path: Path | str, press_id: str,
             settings: CorrectionSettings | None = None) -> tuple[GrainCorrection, str]:
        """Load the press's state, or start from the prior; never raises for a bad file.

        A corrupt or foreign file is moved aside (``<name>.corrupt-<ns>``, nothing is lost)
        and the correction starts from the prior. That is not always the conservative side:
        on a press whose parts came out finer than predicted the prior's margin is the
        larger, on one whose parts came out coarser (a learned positive bias) it is the
        smaller, until new measurements teach the bias again; the note says so, and the
        moved-aside file can be put back.

        Returns:
            The correction and a one-line note of what happened ("" when the file was read).
        """
        path = Path(path)
        if not path.exists():
            return cls(press_id, settings or CorrectionSettings()), (
                f"no correction state at {path}: starting from the prior")
        try:
            state = cls.load(path, press_id)
        except CorrectionFileError as error:
            aside = path.with_name(f"{path.name}.corrupt-{time.time_ns()}")
            try:
                path.rename(aside)
                kept = f"kept as {aside.name}"
            except OSError as move_error:
                kept = f"could not be moved aside: {move_error}"
            return cls(press_id, settings or CorrectionSettings()), (
                f"correction state refused ({error}); {kept}; starting from the prior")
        if settings is not None and settings != state.settings:
            state = replace(state, settings=settings)
        return state, ""


def field_a_max(grain_size_um: npt.ArrayLike, spec: PartSpec) -> float:
    """The largest grain size in field A of a (21, 11) field."""
    return float(np.asarray(grain_size_um)[spec.mask].max())


def all_nodes(spec: PartSpec) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(rows, cols) of every node of field A: a full cross-section through field A."""
    rows, cols = np.nonzero(spec.mask)
    return tuple(int(r) for r in rows), tuple(int(c) for c in cols)


def measurement_of(workpiece_id: str, grain_size_um: npt.ArrayLike,
                   nodes: tuple[Sequence[int], Sequence[int]], method: str,
                   measured_at_ns: int = 0, press_id: str = "") -> Measurement:
    """A measurement of the given nodes of a (21, 11) grain-size field (a lab's result)."""
    grain = np.asarray(grain_size_um, dtype=np.float64)
    rows, cols = nodes
    return Measurement(workpiece_id, tuple(int(r) for r in rows), tuple(int(c) for c in cols),
                       tuple(float(grain[r, c]) for r, c in zip(rows, cols, strict=True)),
                       method, measured_at_ns, press_id).validated()


def apply_all(correction: GrainCorrection, measurements: Iterable[Measurement],
              spec: PartSpec) -> list[Update | MeasurementError]:
    """Apply measurements in order; each refused one is returned as its error."""
    out: list[Update | MeasurementError] = []
    for measurement in measurements:
        try:
            out.append(correction.apply(measurement, spec))
        except MeasurementError as error:
            out.append(error)
    return out
