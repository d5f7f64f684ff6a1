"""The soft sensor at run time: physical contours + strategy rows -> the six fields.

``SoftSensor.predict`` is what the soft-sensor node and the MPC call. It validates its inputs
(clear errors instead of silent garbage), normalizes them, runs the network and returns physical
units. Inference runs on ``frozen.FrozenNetwork``, a float32 numpy copy of the checkpoint's torch
network made at load (the same computation without torch's per-operator overhead: a batch-1
call takes about a third of torch's time; results equal torch's up to float rounding). It is
deterministic (the same inputs and thread count give the same bits on every call) and, by
default, runs on one BLAS thread: the network is small, so batch-1 calls gain little from more
threads and should not compete with the ROS executor. The thread count is set only for the
duration of the call and restored afterwards, so a caller that chose its own setting is not
disturbed (``num_threads=None`` leaves it alone entirely); the switch is process-global while it
lasts, and is skipped when the count already matches.

``SoftSensor.encode`` + ``SoftSensor.decode`` are the same prediction split in two, for many
samples that share a few contour windows (the MPC's rollouts: every continuation of a prefix
has the prefix's contours), optionally for some outputs only (the grain size in field A): the
contour branch runs once per distinct window and unused outputs are not computed. ``decode``
is itself ``hidden`` + ``outputs``, so that the other outputs of a chosen sample cost one
product of the output layer.

The checks are done on the whole batch in a few vectorized operations; only when they fail is
the first offending sample located for the message.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from deepforge_ros import layout
from deepforge_ros.model.checkpoint import Checkpoint, load_checkpoint
from deepforge_ros.model.data import window
from deepforge_ros.model.frozen import BlasThreads, FrozenNetwork, OutputSubset
from deepforge_ros.model.network import N_CONTOURS, N_STRATEGY_COLS, N_STRATEGY_ROWS
from deepforge_ros.model.onnx_runtime import OnnxError, OnnxNetwork, sidecar_path
from deepforge_ros.model.uncertainty import DEFAULT_LEVEL, Bounds, bounds, consistency

DEFAULT_CHECKPOINT_NAME = "deepforge_default.pt"
PACKAGE = "deepforge_ros"
# Plausibility bounds of a measured surface temperature (C); 0 marks an absent contour.
CONTOUR_MIN_C = 20.0
CONTOUR_MAX_C = 1600.0
ArrayLike = npt.ArrayLike | torch.Tensor
BACKENDS = ("auto", "onnx", "numpy")


def default_checkpoint_candidates() -> list[Path]:
    """The paths where the shipped checkpoint is looked for, in order.

    First the package directory (source checkout or installed module), then
    ``share/deepforge_ros/models`` of the ament index.
    """
    candidates = [Path(__file__).resolve().parents[1] / "models" / DEFAULT_CHECKPOINT_NAME]
    try:
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )

        try:
            share = Path(get_package_share_directory(PACKAGE))
            candidates.append(share / "models" / DEFAULT_CHECKPOINT_NAME)
        except (PackageNotFoundError, ValueError, KeyError):
            pass
    except ImportError:
        pass
    return candidates


def default_checkpoint_path() -> Path:
    """The shipped checkpoint: the first of ``default_checkpoint_candidates`` that exists.

    Raises:
        FileNotFoundError: none exists; the message names the places looked in.
    """
    candidates = default_checkpoint_candidates()
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError("no default soft-sensor checkpoint; looked in "
                            + ", ".join(str(p) for p in candidates)
                            + " (train one with `deepforge train` or pass a path)")


def _as_array(value: ArrayLike, name: str) -> npt.NDArray[np.float32]:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: not a numeric array ({error})") from error
    return array


def _batch(array: npt.NDArray[np.float32], original: ArrayLike, name: str,
           shape: tuple[int, int], need_one: bool) -> npt.NDArray[np.float32]:
    """(n, m) -> (1, n, m); (B, n, m) kept; anything else is a ValueError."""
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[1:] != shape or (need_one and len(array) == 0):
        raise ValueError(f"{name} must have shape (B, {shape[0]}, {shape[1]})"
                         f"{' with B >= 1' if need_one else ''}, got "
                         f"{tuple(np.shape(original))}")
    return array


def _locate(mask: npt.NDArray[np.bool_]) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(mask)[0])


def check_contours(contours: npt.NDArray[np.float32]) -> npt.NDArray[np.bool_]:
    """Check (B, 3, 32) contour windows (C) and tell which contours are present.

    Each contour must be absent (all 0) or have every value within the plausible surface
    temperatures [CONTOUR_MIN_C, CONTOUR_MAX_C] (which excludes NaN and inf), and the latest
    one must be present.

    Returns:
        (B, 3) flags, True where a contour is present.

    Raises:
        ValueError: naming the first problem.
    """
    # NaN counts as present, and then fails the range check.
    present = np.asarray(contours.any(axis=2))
    plausible = (contours >= CONTOUR_MIN_C) & (contours <= CONTOUR_MAX_C)
    if (plausible.all(axis=2) | ~present).all() and present[:, -1].all():
        return present
    if not np.isfinite(contours).all():
        b, j = _locate(~np.isfinite(contours))[:2]
        raise ValueError(f"contours_c[{b}, {j}] holds NaN or inf")
    bad = present[:, :, None] & ~plausible
    if bad.any():
        b, j, p = _locate(bad)
        raise ValueError(f"contours_c[{b}, {j}, {p}] = {contours[b, j, p]:.1f} C is outside "
                         f"[{CONTOUR_MIN_C:g}, {CONTOUR_MAX_C:g}] C (an absent contour is all 0)")
    b = int(np.flatnonzero(~present[:, -1])[0])
    raise ValueError(f"contours_c[{b}, 2] (s_(k-1), the latest contour) is absent")


_SCALAR_ROWS = 16  # up to this batch size the row rule runs on Python floats (1 row: 13 -> 2 us)


def _row_flags_scalar(rows: npt.NDArray[np.float32]
                      ) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]] | None:
    """``check_rows``'s rule on Python floats, for small batches.

    There numpy's per-call overhead dominates. Returns the (present, stroke 1) flags, or None
    when any sample breaks the rule (``check_rows`` then names the problem).
    """
    present: list[bool] = []
    first: list[bool] = []
    for sample in rows.tolist():
        seen = False
        for upsetting, wait, transport in sample:
            if upsetting == 0.0 and wait == 0.0 and transport == 0.0:  # absent
                if seen:
                    return None
                present.append(False)
                first.append(False)
                continue
            # NaN fails every comparison; inf fails "< inf".
            if not (0.0 < upsetting < math.inf and 0.0 <= wait < math.inf
                    and 0.0 <= transport < math.inf) or (transport != 0.0 and seen):
                return None
            present.append(True)
            first.append(not seen)
            seen = True
        if not present[-1]:
            return None
    shape = (len(rows), N_STRATEGY_ROWS)
    return (np.array(present, dtype=bool).reshape(shape),
            np.array(first, dtype=bool).reshape(shape))


def check_rows(rows: npt.NDArray[np.float32]
               ) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """Check (B, 3, 3) strategy rows (s) and tell which are present and which is stroke 1.

    The rule: absent (all-zero) rows first, the last row present, finite values, upsetting
    time > 0 and wait / transport >= 0 in present rows, a transport time only in stroke 1's row
    (the first present one).

    Returns:
        (B, 3) flags of the present rows and (B, 3) flags of stroke 1's row.

    Raises:
        ValueError: naming the first problem.
    """
    if len(rows) <= _SCALAR_ROWS:
        flags = _row_flags_scalar(rows)
        if flags is not None:
            return flags
    # NaN counts as present, and then fails the value checks.
    present = np.asarray(rows.any(axis=2))
    first = present.copy()
    first[:, 1:] &= ~present[:, :-1]
    ordered = bool((present[:, :-1] <= present[:, 1:]).all() and present[:, -1].all())
    if rows.size == 0:
        return present, first
    # min() and max() are NaN when a value is; then the comparisons fail.
    if (ordered and rows.min() >= 0.0 and rows.max() < np.inf
            and ((rows[:, :, 0] > 0.0) == present).all()
            and ((rows[:, :, 2] == 0.0) | first).all()):
        return present, first
    if not np.isfinite(rows).all():
        b, j = _locate(~np.isfinite(rows))[:2]
        raise ValueError(f"strategy_rows[{b}, {j}] holds NaN or inf")
    if not ordered:
        b = int(np.flatnonzero((present[:, :-1] & ~present[:, 1:]).any(1) | ~present[:, -1])[0])
        raise ValueError(f"strategy_rows[{b}]: absent (all-zero) rows must come first and the "
                         "row of stroke k (the last) must be present")
    negative = present & ((rows[:, :, 0] <= 0) | (rows < 0).any(axis=2))
    if negative.any():
        b, j = _locate(negative)
        raise ValueError(f"strategy_rows[{b}, {j}] = {rows[b, j].tolist()}: upsetting time "
                         "must be > 0 and wait / transport times >= 0")
    b, j = _locate((rows[:, :, 2] != 0) & ~first)
    raise ValueError(f"strategy_rows[{b}, {j}]: transport time given for a stroke other "
                     "than stroke 1 (the first present row)")


def check_pairing(contour_present: npt.NDArray[np.bool_], row_present: npt.NDArray[np.bool_]
                  ) -> None:
    """A contour may only be given where its window position's stroke row is present."""
    orphan = contour_present & ~row_present
    if orphan.any():
        b = _locate(orphan)[0]
        raise ValueError(f"sample {b}: a contour is given for a window position whose stroke "
                         "row is absent (before stroke 1)")


def _batched(contours_c: ArrayLike, strategy_rows: ArrayLike
             ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    contours = _batch(_as_array(contours_c, "contours_c"), contours_c, "contours_c",
                      (N_CONTOURS, layout.N_CONTOUR), need_one=True)
    rows = _batch(_as_array(strategy_rows, "strategy_rows"), strategy_rows, "strategy_rows",
                  (N_STRATEGY_ROWS, N_STRATEGY_COLS), need_one=False)
    return contours, rows


def validate_inputs(contours_c: ArrayLike, strategy_rows: ArrayLike
                    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Check and batch the inputs of a prediction: (B, 3, 32) C and (B, 3, 3) s.

    A single (3, 32) / (3, 3) sample becomes B = 1.

    Returns:
        The contours and the strategy rows as float32 batches.

    Raises:
        ValueError: naming the first problem.
    """
    contours, rows = _batched(contours_c, strategy_rows)
    if len(rows) != len(contours):
        raise ValueError(f"batch sizes differ: {len(contours)} contours, {len(rows)} strategies")
    check_pairing(check_contours(contours), check_rows(rows)[0])
    return contours, rows


def decision_contours(k: int, contours_c: Sequence[ArrayLike | None] | ArrayLike
                      ) -> npt.NDArray[np.float32]:
    """The (..., 3, 32) contour window for predicting y_k from the contour history s0, s1, ...

    Args:
        k: the stroke whose state is predicted (1..3).
        contours_c: at least k contours, (..., n, 32); a list may hold None for a lost frame,
            encoded as an absent, all-zero contour.

    Raises:
        ValueError: fewer than k contours, or contours that are not of 32 points.
    """
    index = window(k)
    if isinstance(contours_c, Sequence) and not isinstance(contours_c, np.ndarray):
        contours_c = np.stack([np.zeros(layout.N_CONTOUR, dtype=np.float32) if c is None
                               else _as_array(c, "contours_c") for c in contours_c])
    contours = _as_array(contours_c, "contours_c")
    if contours.ndim < 2 or contours.shape[-2] < k or contours.shape[-1] != layout.N_CONTOUR:
        raise ValueError(f"need at least {k} contours of {layout.N_CONTOUR} points, got shape "
                         f"{contours.shape}")
    present = index >= 0
    safe = np.where(present, index, 0)
    return np.where(present[:, None], contours[..., safe, :], 0.0).astype(np.float32)


def decision_rows(k: int, strategy_rows: ArrayLike) -> npt.NDArray[np.float32]:
    """The (..., 3, 3) strategy rows of strokes k-2..k from the rows of strokes 1, 2, ...

    Absent strokes are 0, and the transport time stays only in stroke 1's row.

    Args:
        k: the stroke whose state is predicted (1..3).
        strategy_rows: at least k rows, (..., m, 3), as ``Strategy.rows()`` builds them.

    Raises:
        ValueError: fewer than k rows, or rows that are not of 3 values.
    """
    index = window(k)
    rows = _as_array(strategy_rows, "strategy_rows")
    if rows.ndim < 2 or rows.shape[-2] < k or rows.shape[-1] != N_STRATEGY_COLS:
        raise ValueError(f"need at least {k} strategy rows of 3 values, got shape {rows.shape}")
    present = index >= 0
    safe = np.where(present, index, 0)
    out = np.where(present[:, None], rows[..., safe, :], 0.0).astype(np.float32)
    out[..., :, 2] = np.where(index == 0, out[..., :, 2], 0.0)  # transport: stroke 1 only
    return out


def decision_inputs(k: int, contours_c: Sequence[ArrayLike | None] | ArrayLike,
                    strategy_rows: ArrayLike
                    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Inputs for predicting y_k: from the contours s0..s_{k-1} and the rows of strokes 1..k.

    Args:
        k: stroke 1..3 (the decision point after s_{k-1}).
        contours_c: at least k contours s0, s1, ... as (n, 32) (or (..., n, 32) for a batch);
            a list may hold None for a lost frame (encoded as an absent, all-zero contour).
        strategy_rows: at least k rows (..., m, 3) of strokes 1, 2, ... as
            ``Strategy.rows()`` builds them (the candidate wait of stroke k in row k - 1).

    Returns:
        (..., 3, 32) contours and (..., 3, 3) rows for ``SoftSensor.predict``.
    """
    return decision_contours(k, contours_c), decision_rows(k, strategy_rows)


@dataclass(frozen=True, eq=False)
class ContourEncoding:
    """P checked contour windows through the network's contour branch (``SoftSensor.encode``).

    Attributes:
        present: (P, 3) which contours of each window are present.
        pre_activation: (P, H1) read-only: the contours' share of the first linear layer's
            pre-activation (bias included).
    """

    present: npt.NDArray[np.bool_]
    pre_activation: npt.NDArray[np.float32]

    def __len__(self) -> int:
        return len(self.pre_activation)


@dataclass(frozen=True, eq=False)
class HiddenState:
    """M samples through the network up to its output layer (``SoftSensor.hidden``).

    Attributes:
        activations: (M, H_last) read-only, the last hidden layer after its ReLU.
    """

    activations: npt.NDArray[np.float32]

    def __len__(self) -> int:
        return len(self.activations)


@dataclass(frozen=True, eq=False)
class Estimate:
    """A prediction with what the sensor knows about its own error (physical units).

    Attributes:
        states: (B, 6, 21, 11) the fields.
        scale: (B, 6, 21, 11) their Laplace scales (the spread before calibration).
        next_contour_c: (B, 32) the contour s_k the camera should see at the end of wait k.
        contour_scale_k: (B, 32) its scale, IR noise included.
        bounds: the calibrated bounds at the sensor's coverage level (None: the checkpoint
            was not calibrated).
    """

    states: npt.NDArray[np.float32]
    scale: npt.NDArray[np.float32]
    next_contour_c: npt.NDArray[np.float32]
    contour_scale_k: npt.NDArray[np.float32]
    bounds: Bounds | None


class SoftSensor:
    """A loaded soft sensor (network + normalization).

    ``network`` is the checkpoint's torch module (training, evaluation); predictions use the
    float32 numpy copy made here (``frozen``), so later edits of ``network`` are not seen.

    ``backend`` chooses what runs ``predict`` and ``estimate`` (the graph's batch-1 calls):
    "onnx" the checkpoint's ONNX sidecar on onnxruntime (``onnx_runtime``; an error if it is
    missing or stale), "numpy" the frozen copy, "auto" (default) the sidecar when it is there
    and current, else numpy (``backend_note`` says why). The MPC's factorized calls
    (``encode``, ``hidden``, ``outputs``) always run on the frozen copy.
    """

    def __init__(self, checkpoint: Checkpoint, num_threads: int | None = 1,
                 backend: str = "auto") -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.checkpoint = checkpoint
        self.network = checkpoint.network.eval()
        self.normalization = checkpoint.normalization
        self.num_threads = num_threads
        for parameter in self.network.parameters():
            parameter.requires_grad_(False)
        self.frozen = FrozenNetwork(self.network)
        self._threads = BlasThreads()
        norm = self.normalization
        self._contour_lo, self._contour_scale = norm.lo_and_scale("contour")
        self._strategy_lo, self._strategy_scale = norm.lo_and_scale("strategy")
        # Per flat output (channel-major like the (6, 21, 11) state).
        lo, scale = norm.lo_and_scale("output")
        cells = layout.N_ROWS * layout.N_COLS
        self._output_lo, self._output_scale = np.repeat(lo, cells), np.repeat(scale, cells)
        self._subsets: dict[bytes, OutputSubset] = {}
        self.calibration = checkpoint.calibration
        self.level = DEFAULT_LEVEL
        self._onnx: OnnxNetwork | None = None
        self.backend_note = ""
        if backend != "numpy":
            try:
                if checkpoint.path is None:
                    raise OnnxError("the checkpoint has no file, so no ONNX sidecar")
                onnx_path = sidecar_path(checkpoint.path)
                if not onnx_path.is_file():
                    raise OnnxError(f"no ONNX sidecar {onnx_path} (deepforge export-onnx)")
                self._onnx = OnnxNetwork(onnx_path, checkpoint.model_id, num_threads or 1)
            except OnnxError as error:
                if backend == "onnx":
                    raise
                self.backend_note = f"numpy backend: {error}"

    @classmethod
    def load(cls, path: Path | str | None = None, num_threads: int | None = 1,
             backend: str = "auto") -> SoftSensor:
        """From a checkpoint file (default: the shipped ``deepforge_default.pt``)."""
        return cls(load_checkpoint(path if path is not None else default_checkpoint_path()),
                   num_threads, backend)

    @property
    def backend(self) -> str:
        """What runs ``predict`` and ``estimate``: "onnx" or "numpy"."""
        return "onnx" if self._onnx is not None else "numpy"

    @property
    def has_uncertainty(self) -> bool:
        """Whether the network has the contour and scale heads (``estimate`` works)."""
        return self.checkpoint.config.has_uncertainty

    def alarm_threshold(self, contour_index: int) -> float:
        """The mismatch alarm's threshold for contour s_k (k = 1..3; NaN: not calibrated)."""
        if self.calibration is None or not 1 <= contour_index <= layout.N_STROKES:
            return math.nan
        return float(self.calibration.alarm_threshold[contour_index - 1])

    @staticmethod
    def consistency(measured_c: npt.ArrayLike, estimate: Estimate, sample: int = 0) -> float:
        """The mismatch statistic of a measured contour against an estimate's prediction."""
        return float(consistency(measured_c, estimate.next_contour_c[sample],
                                 estimate.contour_scale_k[sample]))

    @property
    def model_id(self) -> str:
        """The checkpoint's model id (what results and plans record)."""
        return self.checkpoint.model_id

    def info(self) -> dict[str, Any]:
        """JSON-ready identity of the model: id, path, architecture, contour key, dataset hash."""
        return {"model_id": self.model_id, "path": str(self.checkpoint.path),
                "backend": self.backend, "uncertainty": self.has_uncertainty,
                "calibrated": self.calibration is not None,
                "architecture": self.checkpoint.config.to_dict(),
                "contour_key": self.checkpoint.dataset.get("contour_key"),
                "dataset_sha256": self.checkpoint.dataset.get("sha256")}

    def predict(self, contours_c: ArrayLike, strategy_rows: ArrayLike
                ) -> npt.NDArray[np.float32]:
        """Predict the (B, 6, 21, 11) fields in physical units (layout.CHANNELS).

        Args:
            contours_c: (B, 3, 32) contours (C; an absent one all 0), or one (3, 32) sample.
            strategy_rows: (B, 3, 3) strategy rows (s; absent rows all 0), or one (3, 3).

        Raises:
            ValueError: inputs that break the rules of ``check_contours``, ``check_rows`` or
                ``check_pairing``, or batches of different sizes.
        """
        c, s, _ = self._checked_normalized(contours_c, strategy_rows)
        if self._onnx is not None:
            out = np.asarray(self._onnx.run(c, s)[0]).reshape(len(c), -1)
        else:
            out = self._frozen_forward(c, s)[0]
        return self._physical(out, None).reshape(-1, *layout.STATE_SHAPE)

    def estimate(self, contours_c: ArrayLike, strategy_rows: ArrayLike) -> Estimate:
        """``predict`` with the next contour, the scales and the calibrated bounds.

        The inputs and their checks are ``predict``'s.

        Raises:
            ValueError: bad inputs (as ``predict``), or a network without the heads.
        """
        if not self.has_uncertainty:
            raise ValueError("this soft sensor has no uncertainty heads (train it with "
                             "--uncertainty)")
        c, s, k = self._checked_normalized(contours_c, strategy_rows)
        if self._onnx is not None and self._onnx.has_heads:
            states, contour, state_scale, contour_scale = (
                np.asarray(a).reshape(len(c), -1) for a in self._onnx.run(c, s))
        else:
            states, heads = self._frozen_forward(c, s, heads=True)
            assert heads is not None
            contour, state_scale, contour_scale = heads
        shape = (-1, *layout.STATE_SHAPE)
        physical = self._physical(states, None).reshape(shape)
        scale = (state_scale * self._output_scale).reshape(shape)
        contour_c = contour * self._contour_scale + self._contour_lo
        contour_k = contour_scale * self._contour_scale
        bound = (bounds(self.calibration, physical, scale, k, self.level)
                 if self.calibration is not None else None)
        return Estimate(physical, scale.astype(np.float32), contour_c.astype(np.float32),
                        contour_k.astype(np.float32), bound)

    def _frozen_forward(self, c: npt.NDArray[np.float32], s: npt.NDArray[np.float32],
                        heads: bool = False
                        ) -> tuple[npt.NDArray[np.float32],
                                   tuple[npt.NDArray[np.float32], ...] | None]:
        """Normalized inputs through the numpy copy, on the sensor's BLAS threads.

        Returns the normalized flat fields and, with ``heads``, the next contour and the
        scales (``frozen.heads``).
        """
        changed = self._threads.set(self.num_threads)
        try:
            pre = self.frozen.encode(c)
            pre += self.frozen.strategy_part(s)
            hidden = self.frozen.hidden(pre)
            return self.frozen.output(hidden), (self.frozen.heads(hidden) if heads else None)
        finally:
            self._threads.restore(changed)

    def _checked_normalized(self, contours_c: ArrayLike, strategy_rows: ArrayLike
                            ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32],
                                       npt.NDArray[np.intp]]:
        """Checked, normalized (B, 3, 32) contours, (B, 9) strategy and (B,) strokes k.

        A sample's k is its number of present strategy rows (``data.window``).
        """
        contours, rows = _batched(contours_c, strategy_rows)
        if len(rows) != len(contours):
            raise ValueError(f"batch sizes differ: {len(contours)} contours, {len(rows)} "
                             "strategies")
        contour_present = check_contours(contours)
        row_present, stroke_one = check_rows(rows)
        check_pairing(contour_present, row_present)
        return (self._normalized_contours(contours, contour_present),
                self._normalized_rows(rows, row_present, stroke_one),
                row_present.sum(axis=1).astype(np.intp))

    def encode(self, contours_c: ArrayLike) -> ContourEncoding:
        """Run checked (P, 3, 32) contour windows (C) through the network's contour branch.

        The result, for ``decode``, is the part of a prediction that depends on the contours
        only.
        """
        contours = _batch(_as_array(contours_c, "contours_c"), contours_c, "contours_c",
                          (N_CONTOURS, layout.N_CONTOUR), need_one=True)
        present = check_contours(contours)
        changed = self._threads.set(self.num_threads)
        try:
            pre = self.frozen.encode(self._normalized_contours(contours, present))
        finally:
            self._threads.restore(changed)
        pre.flags.writeable = False
        return ContourEncoding(present, pre)

    def decode(self, encoding: ContourEncoding, strategy_rows: ArrayLike,
               contour_index: npt.ArrayLike, outputs: npt.ArrayLike | None = None
               ) -> npt.NDArray[np.float32]:
        """Predict M samples from encoded contour windows.

        Sample i has the contours encoded at ``contour_index[i]`` and the strategy rows
        ``strategy_rows[i]``.

        ``decode(encode(c), r, index)`` equals ``predict(c[index], r)`` up to float rounding,
        but each distinct window goes through the conv + GRU once (the MPC's rollouts: all
        continuations of a prefix share its contours), and with ``outputs`` only those outputs
        are computed (the output layer's other columns are skipped). The same as
        ``outputs(hidden(encoding, strategy_rows, contour_index), outputs)``.

        Args:
            encoding: from ``encode`` (P windows).
            strategy_rows: (M, 3, 3) strategy rows in s, checked as in ``predict``.
            contour_index: (M,) integers in 0..P-1.
            outputs: flat indices into the (6, 21, 11) state (``np.ravel_multi_index``), or None
                for all of them.

        Returns:
            (M, 6, 21, 11) states, or (M, len(outputs)) physical values of those outputs.
        """
        return self.outputs(self.hidden(encoding, strategy_rows, contour_index), outputs)

    def hidden(self, encoding: ContourEncoding, strategy_rows: ArrayLike,
               contour_index: npt.ArrayLike) -> HiddenState:
        """The first part of ``decode``: M samples through the network up to its output layer.

        The arguments are as in ``decode``; the result is for ``outputs``.
        """
        rows = _batch(_as_array(strategy_rows, "strategy_rows"), strategy_rows, "strategy_rows",
                      (N_STRATEGY_ROWS, N_STRATEGY_COLS), need_one=False)
        index = np.asarray(contour_index)
        p = len(encoding)
        if (index.shape != (len(rows),) or not np.issubdtype(index.dtype, np.integer)
                or (len(index) and (index.min() < 0 or index.max() >= p))):
            raise ValueError(f"contour_index must be {len(rows)} integers in 0..{p - 1}, got "
                             f"shape {index.shape} {index.dtype}")
        row_present, stroke_one = check_rows(rows)
        check_pairing(encoding.present[index], row_present)
        changed = self._threads.set(self.num_threads)
        try:
            pre = encoding.pre_activation[index]  # a copy: the layers work in place
            pre += self.frozen.strategy_part(self._normalized_rows(rows, row_present,
                                                                   stroke_one))
            activations = self.frozen.hidden(pre)
        finally:
            self._threads.restore(changed)
        activations.flags.writeable = False
        return HiddenState(activations)

    def outputs(self, hidden: HiddenState, outputs: npt.ArrayLike | None = None,
                samples: npt.ArrayLike | None = None) -> npt.NDArray[np.float32]:
        """The second part of ``decode``: the output layer of some samples of ``hidden``.

        Only the requested columns and rows are computed, so a caller can rank many samples on
        a few outputs and then get one sample's full state for a single product (the MPC's
        chosen plan).

        Args:
            hidden: from ``hidden``.
            outputs: flat indices into the (6, 21, 11) state, or None for all of them.
            samples: indices of the samples of ``hidden`` to compute, or None for all.

        Returns:
            (S, 6, 21, 11) states for all outputs, or (S, len(outputs)) physical values.
        """
        activations = hidden.activations
        if samples is not None:
            activations = activations[np.asarray(samples, dtype=np.intp).reshape(-1)]
        subset = None if outputs is None else self._subset(outputs)
        changed = self._threads.set(self.num_threads)
        try:
            out = self.frozen.output(activations, subset)
        finally:
            self._threads.restore(changed)
        out = self._physical(out, subset)
        return out.reshape(-1, *layout.STATE_SHAPE) if subset is None else out

    # ------------------------------------------------------------------ helpers
    def _normalized_contours(self, contours: npt.NDArray[np.float32],
                             present: npt.NDArray[np.bool_]) -> npt.NDArray[np.float32]:
        """(B, 3, 32) C -> normalized; absent contours are 0 (``Normalization.contours``)."""
        x = (contours - self._contour_lo) / self._contour_scale
        x *= present[:, :, None]
        return x

    def _normalized_rows(self, rows: npt.NDArray[np.float32], present: npt.NDArray[np.bool_],
                         stroke_one: npt.NDArray[np.bool_]) -> npt.NDArray[np.float32]:
        """(M, 3, 3) s -> normalized (M, 9).

        Absent rows are 0 and the transport time counts only in stroke 1's row
        (``Normalization.strategy``).
        """
        s = (rows - self._strategy_lo) / self._strategy_scale
        s[:, :, :2] *= present[:, :, None]
        s[:, :, 2] *= stroke_one
        return s.reshape(len(s), -1)

    def _physical(self, out: npt.NDArray[np.float32], subset: OutputSubset | None
                  ) -> npt.NDArray[np.float32]:
        """Normalized flat outputs -> physical units, in place."""
        if subset is None:
            out *= self._output_scale
            out += self._output_lo
        else:
            out *= self._output_scale[subset.indices]
            out += self._output_lo[subset.indices]
        return out

    def _subset(self, outputs: npt.ArrayLike) -> OutputSubset:
        """The output-layer columns of ``outputs``, cached per selection (the MPC reuses one)."""
        index = np.asarray(outputs, dtype=np.intp).reshape(-1)
        key = index.tobytes()
        subset = self._subsets.get(key)
        if subset is None:
            if len(self._subsets) >= 16:
                self._subsets.clear()
            subset = self._subsets[key] = self.frozen.output_subset(index)
        return subset
