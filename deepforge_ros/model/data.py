"""Training samples of the soft sensor: (cycle, stroke k) -> inputs and target, split by cycle.

Sample (cycle, k), k = 1..3, predicts y_k (the state at the end of wait k) from
- contours (s_{k-3}, s_{k-2}, s_{k-1}), 3 x 32 values, absent ones (before s0) 0;
- strategy rows of strokes (k-2, k-1, k), each (upsetting time, wait time, transport time if the
  stroke is stroke 1 else 0), rows of absent strokes (before stroke 1) 0.
Window position j (0..2) holds contour s_i and the row of stroke i + 1 with i = k - 3 + j; both
are present iff i >= 0, so stroke 1 is always the first present row.

Normalization (min-max with fixed ranges fitted on the training split, stored in checkpoints):
- contours: one global temperature range over all present training contour values (default,
  ``"global"``: keeps the shape of a contour, and an IR noise of sigma K has the same normalized
  size at every point), or one range per contour point (``"per_point"``);
- strategy: one range per column (upsetting, wait, transport), over present values only;
- outputs: one range per channel (the six fields).
Absent contours and rows are 0 after normalization (the paper's encoding), whatever the range;
transport is 0 outside stroke 1's row. The loss is computed on normalized outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from deepforge_ros import layout
from deepforge_ros.dataset import Dataset, load
from deepforge_ros.model.network import N_CONTOURS, N_STRATEGY_COLS, N_STRATEGY_ROWS

FloatArray = npt.NDArray[np.float32]
BoolArray = npt.NDArray[np.bool_]
ContourNorm = Literal["global", "per_point"]
CONTOUR_KEYS = ("observed_contours_c", "contours_c")  # preferred first
SPLITS = ("train", "val", "test")
DEFAULT_FRACTIONS = (0.8, 0.1, 0.1)
_MIN_SCALE = 1e-6  # a channel with a single value (e.g. constant grain size) keeps scale 1


# --------------------------------------------------------------------------- dataset access
def select_contours(dataset: Dataset, key: str | None = None) -> tuple[str, FloatArray]:
    """The (N, 4, 32) contours s0..s3 the sensor learns from, and the key they came from.

    ``key=None`` takes ``observed_contours_c`` (what the IR camera sees), the default; the true
    nodal ``contours_c`` can be chosen for comparison.
    """
    if key is not None and key not in CONTOUR_KEYS:
        raise ValueError(f"contour key {key!r} is not one of {list(CONTOUR_KEYS)}")
    candidates = CONTOUR_KEYS if key is None else (key,)
    for name in candidates:
        values = getattr(dataset, name, None)
        if values is None:
            continue
        values = np.asarray(values, dtype=np.float32)
        if values.shape != (len(dataset), layout.N_STROKES + 1, layout.N_CONTOUR):
            raise ValueError(f"dataset key {name!r} has shape {values.shape}, expected "
                             f"({len(dataset)}, {layout.N_STROKES + 1}, {layout.N_CONTOUR})")
        if not np.isfinite(values).all():
            raise ValueError(f"dataset key {name!r} holds non-finite contour values")
        return name, values
    raise ValueError(f"dataset has none of the contour keys {list(candidates)}")


def strategy_rows(dataset: Dataset) -> FloatArray:
    """(N, 3, 3) strategy rows per cycle, by the contract's rule (``Dataset.strategy_rows``)."""
    return dataset.strategy_rows().reshape(len(dataset), N_STRATEGY_ROWS, N_STRATEGY_COLS)


# --------------------------------------------------------------------------- samples
@dataclass(frozen=True)
class Samples:
    """Physical-unit samples; ``cycle`` is the dataset's cycle_index, ``k`` the stroke 1..3."""

    contours_c: FloatArray  # (S, 3, 32), 0 where absent
    contour_present: BoolArray  # (S, 3)
    rows: FloatArray  # (S, 3, 3), 0 where absent
    row_present: BoolArray  # (S, 3)
    targets: FloatArray  # (S, 6, 21, 11)
    cycle: npt.NDArray[np.int64]  # (S,)
    k: npt.NDArray[np.int64]  # (S,)
    next_contour_c: FloatArray  # (S, 32): s_k, the contour the camera sees after wait k

    def __len__(self) -> int:
        return len(self.cycle)

    def subset(self, mask: BoolArray | npt.NDArray[np.intp]) -> Samples:
        """The samples a boolean mask or an index array selects."""
        return Samples(self.contours_c[mask], self.contour_present[mask], self.rows[mask],
                       self.row_present[mask], self.targets[mask], self.cycle[mask],
                       self.k[mask], self.next_contour_c[mask])


def window(k: int) -> npt.NDArray[np.intp]:
    """Contour / stroke indices (0-based, -1 = absent) of window positions 0..2 at stroke k."""
    if not 1 <= k <= layout.N_STROKES:
        raise ValueError(f"stroke k must be in 1..{layout.N_STROKES}, got {k}")
    return np.arange(k - N_CONTOURS, k, dtype=np.intp)


def make_samples(contours_c: FloatArray, rows: FloatArray, states: FloatArray,
                 cycle_index: npt.NDArray[np.integer]) -> Samples:
    """All (cycle, k) samples of N cycles: 3 N samples, ordered cycle-major.

    Args:
        contours_c: (N, 4, 32) contours s0..s3 (C).
        rows: (N, 3, 3) strategy rows (s).
        states: (N, 3, 6, 21, 11) states y1..y3.
        cycle_index: (N,) the dataset's cycle ids.
    """
    n = len(cycle_index)
    parts: dict[str, list[Any]] = {k: [] for k in ("c", "cp", "r", "rp", "y", "cyc", "k",
                                                   "nc")}
    for k in range(1, layout.N_STROKES + 1):
        index = window(k)
        present = index >= 0
        safe = np.where(present, index, 0)
        parts["c"].append(np.where(present[None, :, None], contours_c[:, safe], 0.0))
        parts["r"].append(np.where(present[None, :, None], rows[:, safe], 0.0))
        parts["cp"].append(np.broadcast_to(present, (n, N_CONTOURS)))
        parts["rp"].append(np.broadcast_to(present, (n, N_STRATEGY_ROWS)))
        parts["y"].append(states[:, k - 1])
        parts["cyc"].append(np.asarray(cycle_index, dtype=np.int64))
        parts["k"].append(np.full(n, k, dtype=np.int64))
        parts["nc"].append(contours_c[:, k])
    order = np.argsort(np.concatenate(parts["cyc"]) * 8 + np.concatenate(parts["k"]),
                       kind="stable")
    return Samples(
        contours_c=np.concatenate(parts["c"]).astype(np.float32)[order],
        contour_present=np.concatenate(parts["cp"])[order],
        rows=np.concatenate(parts["r"]).astype(np.float32)[order],
        row_present=np.concatenate(parts["rp"])[order],
        targets=np.concatenate(parts["y"]).astype(np.float32)[order],
        cycle=np.concatenate(parts["cyc"])[order],
        k=np.concatenate(parts["k"])[order],
        next_contour_c=np.concatenate(parts["nc"]).astype(np.float32)[order],
    )


def split_cycles(cycle_index: npt.NDArray[np.integer], seed: int,
                 fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
                 ) -> dict[str, npt.NDArray[np.int64]]:
    """Disjoint train/val/test sets of cycle ids, from a seeded permutation.

    Val and test get round(fraction * n) cycles, at least one each when there are 3 or more
    cycles.

    Raises:
        ValueError: ``fractions`` are not three non-negative numbers summing to 1.
    """
    if len(fractions) != 3 or min(fractions) < 0 or not np.isclose(sum(fractions), 1.0):
        raise ValueError(f"fractions must be three non-negative numbers summing to 1: {fractions}")
    cycles = np.unique(np.asarray(cycle_index, dtype=np.int64))
    n = len(cycles)
    permuted = cycles[np.random.default_rng(seed).permutation(n)]
    n_val, n_test = (max(1 if n >= 3 and f > 0 else 0, round(f * n)) for f in fractions[1:])
    n_train = n - n_val - n_test
    if n_train < 1:
        raise ValueError(f"{n} cycles are too few for a train/val/test split")
    return {"train": np.sort(permuted[:n_train]),
            "val": np.sort(permuted[n_train:n_train + n_val]),
            "test": np.sort(permuted[n_train + n_val:])}


# --------------------------------------------------------------------------- normalization
def stroke_one_mask(row_present: torch.Tensor) -> torch.Tensor:
    """(B, 3) True at the window position holding stroke 1 (the first present row)."""
    before = torch.zeros_like(row_present[:, :1])
    return row_present & ~torch.cat((before, row_present[:, :-1]), dim=1)


_RANGE_NAMES = ("contour_lo", "contour_hi", "strategy_lo", "strategy_hi", "output_lo",
                "output_hi")


@dataclass(frozen=True, eq=False)
class Normalization:
    """Fixed min-max ranges (physical units) of inputs and outputs; see the module docstring."""

    contour_lo: FloatArray  # (32,)
    contour_hi: FloatArray  # (32,)
    strategy_lo: FloatArray  # (3,) upsetting, wait, transport
    strategy_hi: FloatArray  # (3,)
    output_lo: FloatArray  # (6,)
    output_hi: FloatArray  # (6,)
    contour_mode: ContourNorm = "global"
    _cache: dict[str, torch.Tensor] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        shapes = {"contour_lo": (layout.N_CONTOUR,), "contour_hi": (layout.N_CONTOUR,),
                  "strategy_lo": (N_STRATEGY_COLS,), "strategy_hi": (N_STRATEGY_COLS,),
                  "output_lo": (layout.N_CHANNELS,), "output_hi": (layout.N_CHANNELS,)}
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name), dtype=np.float32)
            if value.shape != shape or not np.isfinite(value).all():
                raise ValueError(f"normalization {name} must be {shape} finite, got "
                                 f"{value.shape}")
            object.__setattr__(self, name, value)
        if self.contour_mode not in ("global", "per_point"):
            raise ValueError(f"unknown contour normalization {self.contour_mode!r}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Normalization):
            return NotImplemented
        return self.contour_mode == other.contour_mode and all(
            np.array_equal(getattr(self, n), getattr(other, n)) for n in _RANGE_NAMES)

    __hash__ = None  # type: ignore[assignment]

    def lo_and_scale(self, group: Literal["contour", "strategy", "output"]
                     ) -> tuple[FloatArray, FloatArray]:
        """float32 (lo, scale) of a group: normalized = (physical - lo) / scale.

        A range narrower than 1e-6 (a constant channel) keeps scale 1.
        """
        lo = getattr(self, group + "_lo")
        span = getattr(self, group + "_hi") - lo
        return lo, np.asarray(np.where(span > _MIN_SCALE, span, 1.0), dtype=np.float32)

    def _tensor(self, name: str) -> torch.Tensor:
        if name not in self._cache:
            group, _, kind = name.partition(":")
            lo, scale = self.lo_and_scale(group)  # type: ignore[arg-type]
            value = lo if kind == "lo" else scale
            with torch.inference_mode(False):  # a normal tensor, usable in training too
                self._cache[name] = torch.tensor(np.asarray(value, dtype=np.float32))
        return self._cache[name]

    def contour_scale(self) -> torch.Tensor:
        """(32,) K per normalized unit (for noise in normalized space)."""
        return self._tensor("contour:scale")

    def contours(self, contours_c: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """(B, 3, 32) C -> normalized; absent contours (present False) are 0."""
        norm = (contours_c - self._tensor("contour:lo")) / self._tensor("contour:scale")
        return torch.where(present[:, :, None], norm, torch.zeros((), dtype=norm.dtype))

    def contour_values(self, contour_c: torch.Tensor) -> torch.Tensor:
        """(B, 32) C -> normalized, every point present (the contour head's target)."""
        return (contour_c - self._tensor("contour:lo")) / self._tensor("contour:scale")

    def physical_contour(self, normalized: torch.Tensor) -> torch.Tensor:
        """(B, 32) normalized -> C (inverse of ``contour_values``)."""
        return normalized * self._tensor("contour:scale") + self._tensor("contour:lo")

    def strategy(self, rows: torch.Tensor, row_present: torch.Tensor) -> torch.Tensor:
        """(B, 3, 3) physical rows -> normalized (B, 9).

        Absent rows and the transport time of rows other than stroke 1's are 0.
        """
        norm = (rows - self._tensor("strategy:lo")) / self._tensor("strategy:scale")
        valid = row_present[:, :, None].expand_as(norm).clone()
        valid[:, :, 2] = stroke_one_mask(row_present)
        return torch.where(valid, norm, torch.zeros((), dtype=norm.dtype)).flatten(1)

    def outputs(self, states: torch.Tensor) -> torch.Tensor:
        """(B, 6, 21, 11) physical -> normalized."""
        lo = self._tensor("output:lo")[:, None, None]
        return (states - lo) / self._tensor("output:scale")[:, None, None]

    def physical_outputs(self, normalized: torch.Tensor) -> torch.Tensor:
        """(B, 6, 21, 11) normalized -> physical units (inverse of ``outputs``)."""
        lo = self._tensor("output:lo")[:, None, None]
        return normalized * self._tensor("output:scale")[:, None, None] + lo

    def to_dict(self) -> dict[str, Any]:
        """Tensors and strings only (checkpoint storage, weights_only-loadable)."""
        out: dict[str, Any] = {name: torch.from_numpy(getattr(self, name).copy())
                               for name in _RANGE_NAMES}
        out["contour_mode"] = self.contour_mode
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Normalization:
        """Rebuild the ranges from ``to_dict``'s output (a checkpoint's)."""
        def array(name: str) -> FloatArray:
            value = data[name]
            value = value.numpy() if isinstance(value, torch.Tensor) else value
            return np.asarray(value, dtype=np.float32)

        return cls(array("contour_lo"), array("contour_hi"), array("strategy_lo"),
                   array("strategy_hi"), array("output_lo"), array("output_hi"),
                   contour_mode=data["contour_mode"])


def fit_normalization(samples: Samples, contour_mode: ContourNorm = "global") -> Normalization:
    """Ranges from (training) samples: present values only."""
    present = samples.contour_present
    values = samples.contours_c[present]  # (M, 32)
    if len(values) == 0:
        raise ValueError("no contours to fit the normalization on")
    if contour_mode == "global":
        c_lo = np.full(layout.N_CONTOUR, values.min())
        c_hi = np.full(layout.N_CONTOUR, values.max())
    else:
        c_lo, c_hi = values.min(axis=0), values.max(axis=0)
    rows = samples.rows[samples.row_present]  # (M, 3)
    first = stroke_one_mask(torch.from_numpy(samples.row_present)).numpy()
    transport = samples.rows[first][:, 2]
    s_lo = np.array([rows[:, 0].min(), rows[:, 1].min(), transport.min()])
    s_hi = np.array([rows[:, 0].max(), rows[:, 1].max(), transport.max()])
    o_lo = samples.targets.min(axis=(0, 2, 3))
    o_hi = samples.targets.max(axis=(0, 2, 3))
    return Normalization(c_lo, c_hi, s_lo, s_hi, o_lo, o_hi, contour_mode)


# --------------------------------------------------------------------------- tensors
@dataclass(frozen=True)
class TensorSet:
    """Normalized tensors of one split, ready for batching (no per-batch preprocessing)."""

    contours: torch.Tensor  # (S, 3, 32) normalized, 0 where absent
    contour_present: torch.Tensor  # (S, 3) bool
    strategy: torch.Tensor  # (S, 9) normalized
    targets: torch.Tensor  # (S, 6, 21, 11) normalized
    samples: Samples  # the physical values they came from
    next_contour: torch.Tensor  # (S, 32) normalized s_k (the contour head's target)

    def __len__(self) -> int:
        return len(self.samples)


def to_tensors(samples: Samples, norm: Normalization) -> TensorSet:
    """Normalize a split's samples once into contiguous tensors for batching."""
    present = torch.from_numpy(np.ascontiguousarray(samples.contour_present))
    row_present = torch.from_numpy(np.ascontiguousarray(samples.row_present))
    return TensorSet(
        contours=norm.contours(torch.from_numpy(samples.contours_c), present).contiguous(),
        contour_present=present,
        strategy=norm.strategy(torch.from_numpy(samples.rows), row_present).contiguous(),
        targets=norm.outputs(torch.from_numpy(samples.targets)).contiguous(),
        samples=samples,
        next_contour=norm.contour_values(torch.from_numpy(samples.next_contour_c)).contiguous(),
    )


def concat_tensors(parts: list[TensorSet]) -> TensorSet:
    """Several splits as one (e.g. ``all``)."""
    names = ("contours_c", "contour_present", "rows", "row_present", "targets", "cycle", "k",
             "next_contour_c")
    samples = Samples(*(np.concatenate([getattr(p.samples, n) for p in parts]) for n in names))
    return TensorSet(contours=torch.cat([p.contours for p in parts]),
                     contour_present=torch.cat([p.contour_present for p in parts]),
                     strategy=torch.cat([p.strategy for p in parts]),
                     targets=torch.cat([p.targets for p in parts]), samples=samples,
                     next_contour=torch.cat([p.next_contour for p in parts]))


@dataclass(frozen=True)
class Augmentation:
    """Training-time input perturbations (none at validation and test).

    Attributes:
        noise_max_k: per sample, an IR noise sigma is drawn uniformly from [0, noise_max_k] K
            and Gaussian noise of that sigma is added to every present contour point.
        p_missing: each present earlier contour (s_{k-3}, s_{k-2}; never the latest s_{k-1})
            is independently set to 0, the paper's encoding of an absent contour (a lost frame).
    """

    noise_max_k: float = 5.0
    p_missing: float = 0.1

    def apply(self, contours: torch.Tensor, present: torch.Tensor, norm: Normalization,
              generator: torch.Generator) -> torch.Tensor:
        """Perturbed copy of a normalized (B, 3, 32) batch; draws only from ``generator``."""
        return self.apply_with_sigma(contours, present, norm, generator)[0]

    def apply_with_sigma(self, contours: torch.Tensor, present: torch.Tensor,
                         norm: Normalization, generator: torch.Generator
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """``apply``, and the (B, 1, 1) noise sigma (K) each sample was given."""
        batch = contours.shape[0]
        out = contours
        sigma = torch.zeros(batch, 1, 1)
        if self.noise_max_k > 0:
            sigma = torch.rand(batch, 1, 1, generator=generator) * self.noise_max_k
            noise = torch.randn(contours.shape, generator=generator) * sigma
            out = out + torch.where(present[:, :, None], noise / norm.contour_scale(),
                                    torch.zeros(()))
        if self.p_missing > 0:
            drop = torch.rand(batch, N_CONTOURS, generator=generator) < self.p_missing
            drop[:, -1] = False
            out = torch.where(drop[:, :, None], torch.zeros(()), out)
        return out, sigma


@dataclass(frozen=True)
class Prepared:
    """A dataset ready for training or evaluation."""

    splits: dict[str, TensorSet]
    normalization: Normalization
    identity: dict[str, Any]  # sha256, seed, n cycles, contour key, split ids, ...


def prepare(dataset: Dataset | Path | str, contour_key: str | None = None, split_seed: int = 0,
            fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
            contour_mode: ContourNorm = "global",
            normalization: Normalization | None = None) -> Prepared:
    """Load, build samples, split by cycle, fit (or reuse) the normalization, make tensors."""
    path = None
    if not isinstance(dataset, Dataset):
        path = Path(dataset)
        dataset = load(path)
    key, contours = select_contours(dataset, contour_key)
    samples = make_samples(contours, strategy_rows(dataset), dataset.states, dataset.cycle_index)
    cycles = split_cycles(dataset.cycle_index, split_seed, fractions)
    parts = {name: samples.subset(np.isin(samples.cycle, ids)) for name, ids in cycles.items()}
    norm = normalization or fit_normalization(parts["train"], contour_mode)
    meta = dataset.metadata
    identity = {
        "path": str(path) if path is not None else None,
        "sha256": dataset.sha256,
        "seed": meta.get("seed"),
        "n_cycles": len(dataset),
        "n_cycles_requested": meta.get("n_cycles"),
        "contour_key": key,
        "material_preset": meta.get("material_preset"),
        "code_version": meta.get("code_version"),
        "format_version": dataset.format_version,
        "content_sha256": dataset.content_sha256,
        "producer": meta.get("producer"),
        "split_seed": int(split_seed),
        "fractions": [float(f) for f in fractions],
        "split_cycles": {name: [int(c) for c in ids] for name, ids in cycles.items()},
    }
    return Prepared({name: to_tensors(part, norm) for name, part in parts.items()}, norm,
                    identity)
