"""The training-data contract: what a DeepForge dataset holds, in which units and layout.

A dataset is a set of forging cycles. Every cycle is three strokes, and for each it holds what
the soft sensor learns from and what it must predict (docs/dataset_format.md):

- the process strategy (oven temperature, transport time, three upsetting and three wait
  times), from which ``strategy_rows`` builds the network's (3, 3) strategy rows;
- the surface contours s0..s3 (before stroke 1 and after each wait, 32 points each, C): as a
  camera sees them (``observed_contours_c``, sampled by ``deepforge_ros.contour_sampling``)
  and at the contour material nodes (``contours_c``);
- the states y1..y3 at the end of each wait: the six fields of ``deepforge_ros.layout`` on
  the 21 x 11 material-node grid.

Neither the plant nor the network owns this format: the plant (``sim_plant.dataset``) and the
FE importer (``deepforge_ros.dataset.vtu``) write it, training and evaluation read it. Plain
numpy; the only project import is the layout.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout

FORMAT_NAME = "deepforge-dataset"
FORMAT_VERSION = 3
"""3: format name, units, node layout and a content checksum in the metadata (this contract);
2: the plant's format before it, with ``observed_contours_c``; 1: without them."""
READABLE_VERSIONS = (1, 2, 3)

N = "n_cycles"
PLANT_PARAMETERS: tuple[str, ...] = (
    "die_state_weight",  # - : dies at oven exit, 0 soaked at preheat .. 1 steady production
    "h_contact_resting_w_m2_k",
    "h_contact_forging_w_m2_k",
    "friction_factor",  # - : shear friction factor m
    "srx_rate_factor",  # - : multiplies the static-recrystallization rate
    "grain_growth_factor",  # - : multiplies the grain-growth rate constant
    "initial_grain_size_um",
    "surface_emissivity",  # - : the part's true emissivity
    "camera_emissivity",  # - : the emissivity the camera is set to
    "billet_diameter_mm",
    "billet_height_mm",
)
"""Columns of ``plant_parameters``: what a producer drew for each cycle's press (the plant's
``sim_plant.variation``; the names carry their units)."""


@dataclass(frozen=True)
class ArraySpec:
    """One array of the format: name, dtype kind, shape (``N`` = the number of cycles), unit."""

    name: str
    dtype: str
    shape: tuple[int | str, ...]
    unit: str
    required: bool
    meaning: str


_S = layout.N_STROKES
ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec("cycle_index", "int64", (N,), "-", True,
              "the cycle's id, unique in the dataset (the producer's numbering)"),
    ArraySpec("oven_temperature_c", "float64", (N,), "C", True, "oven temperature"),
    ArraySpec("transport_time_s", "float64", (N,), "s", True, "oven to stroke 1"),
    ArraySpec("upsetting_times_s", "float64", (N, _S), "s", True, "duration of strokes 1..3"),
    ArraySpec("wait_times_s", "float64", (N, _S), "s", True, "waits after strokes 1..3"),
    ArraySpec("observed_contours_c", "float32", (N, _S + 1, layout.N_CONTOUR), "C", True,
              "s0..s3 as a camera sees them (deepforge_ros.contour_sampling)"),
    ArraySpec("contours_c", "float32", (N, _S + 1, layout.N_CONTOUR), "C", True,
              "s0..s3 at the contour material nodes (layout.CONTOUR_NODES)"),
    ArraySpec("states", "float32", (N, _S, *layout.STATE_SHAPE),
              "C, mm, mm, -, -, um (layout.CHANNEL_UNITS)", True,
              "y1..y3 at the end of each wait, channels in layout.CHANNELS order"),
    ArraySpec("below_ar3", "bool", (N, _S, layout.N_ROWS, layout.N_COLS), "-", False,
              "nodes colder than Ar3 by the end of wait k (the plant's flag)"),
    ArraySpec("die_force_kn", "float32", (N, _S), "kN", False, "peak die force per stroke"),
    ArraySpec("die_thermocouple_c", "float32", (N, _S + 1), "C", False,
              "the lower-die thermocouple at s0..s3"),
    ArraySpec("plant_parameters", "float64", (N, len(PLANT_PARAMETERS)),
              "see PLANT_PARAMETERS", False,
              "the press each cycle ran on, columns in PLANT_PARAMETERS order"),
)
ARRAY_NAMES = tuple(a.name for a in ARRAYS)
_BY_NAME = {a.name: a for a in ARRAYS}


class DatasetFormatError(ValueError):
    """A file or arrays that do not follow the contract; the message is one line."""


def node_layout() -> dict[str, Any]:
    """The node layout the arrays refer to (stored in every file's metadata)."""
    return {
        "n_rows": layout.N_ROWS, "n_cols": layout.N_COLS,
        "rows": "bottom (lower die) to top (upper die), equally spaced in the initial billet",
        "cols": "axis to outer surface, equally spaced in the initial billet",
        "contour_nodes": [list(rc) for rc in layout.CONTOUR_NODES],
        "billet_diameter_mm": layout.BILLET_DIAMETER_MM,
        "billet_height_mm": layout.BILLET_HEIGHT_MM,
    }


def contract_metadata() -> dict[str, Any]:
    """The metadata every version-3 file carries about the format itself."""
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "channels": list(layout.CHANNELS),
        "channel_units": list(layout.CHANNEL_UNITS),
        "node_layout": node_layout(),
        "units": {a.name: a.unit for a in ARRAYS},
    }


def _expected_shape(spec: ArraySpec, n: int) -> tuple[int, ...]:
    return tuple(n if d == N else int(d) for d in spec.shape)


def validate_arrays(arrays: dict[str, Any], where: str = "dataset") -> int:
    """Check names, dtypes, shapes and values; return the number of cycles.

    Raises:
        DatasetFormatError: the first problem, in one line naming the array.
    """
    missing = [a.name for a in ARRAYS if a.required and a.name not in arrays]
    if missing:
        raise DatasetFormatError(f"{where}: missing array(s) {', '.join(missing)}")
    unknown = sorted(set(arrays) - set(ARRAY_NAMES))
    if unknown:
        raise DatasetFormatError(f"{where}: unknown array(s) {', '.join(unknown)}")
    n = int(np.shape(arrays["cycle_index"])[0]) if np.ndim(arrays["cycle_index"]) == 1 else -1
    if n < 1:
        raise DatasetFormatError(f"{where}: cycle_index must be a non-empty 1-D array")
    for name, value in arrays.items():
        spec = _BY_NAME[name]
        a = np.asarray(value)
        if a.shape != _expected_shape(spec, n):
            raise DatasetFormatError(f"{where}: {name} has shape {a.shape}, expected "
                                     f"{_expected_shape(spec, n)}")
        if spec.dtype == "bool":
            if a.dtype != np.bool_:
                raise DatasetFormatError(f"{where}: {name} must be bool, got {a.dtype}")
        elif spec.dtype.startswith("int"):
            if a.dtype.kind not in "iu":
                raise DatasetFormatError(f"{where}: {name} must be integer, got {a.dtype}")
        elif a.dtype.kind != "f":
            raise DatasetFormatError(f"{where}: {name} must be floating point, got {a.dtype}")
        elif not np.isfinite(a).all():
            raise DatasetFormatError(f"{where}: {name} holds NaN or inf")
    if len(np.unique(arrays["cycle_index"])) != n:
        raise DatasetFormatError(f"{where}: cycle_index holds duplicate ids")
    for name in ("transport_time_s", "upsetting_times_s", "wait_times_s"):
        if np.any(np.asarray(arrays[name]) < 0):
            raise DatasetFormatError(f"{where}: {name} holds negative times")
    return n


def canonical(arrays: dict[str, Any]) -> dict[str, np.ndarray]:
    """The arrays in the contract's dtypes (float32 fields, float64 strategy, int64 ids)."""
    return {a.name: np.ascontiguousarray(np.asarray(arrays[a.name], dtype=a.dtype))
            for a in ARRAYS if a.name in arrays}


def content_checksum(arrays: dict[str, Any]) -> str:
    """sha256 over every array's name, dtype, shape and bytes in the contract's order.

    Independent of the file's compression and metadata: two files with the same samples have
    the same checksum.
    """
    digest = hashlib.sha256()
    for name, a in canonical(arrays).items():
        digest.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def strategy_rows(upsetting_times_s: npt.ArrayLike, wait_times_s: npt.ArrayLike,
                  transport_time_s: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The soft sensor's strategy rows, (..., 3, 3), from the process times (s).

    One row per stroke: (upsetting time, wait time, transport time for stroke 1 else 0), from
    (..., 3) upsetting times, (..., 3) wait times and (...) transport times.
    """
    up = np.asarray(upsetting_times_s, dtype=np.float64)
    wait = np.asarray(wait_times_s, dtype=np.float64)
    out = np.zeros((*up.shape, 3))
    out[..., 0] = up
    out[..., 1] = wait
    out[..., 0, 2] = np.asarray(transport_time_s, dtype=np.float64)
    return out


@dataclass(frozen=True)
class Dataset:
    """A loaded dataset (arrays in memory, in the contract's dtypes).

    ``sha256`` is the file's sha256 (the identity training records), ``content_sha256`` the
    checksum of the arrays (``content_checksum``). ``below_ar3``, ``die_force_kn``,
    ``die_thermocouple_c`` and ``plant_parameters`` are the plant's extras, None when the
    producer had none (e.g. an FE import).
    """

    oven_temperature_c: npt.NDArray[np.float64]
    transport_time_s: npt.NDArray[np.float64]
    upsetting_times_s: npt.NDArray[np.float64]
    wait_times_s: npt.NDArray[np.float64]
    contours_c: npt.NDArray[np.float32]
    observed_contours_c: npt.NDArray[np.float32] | None
    states: npt.NDArray[np.float32]
    below_ar3: npt.NDArray[np.bool_] | None
    cycle_index: npt.NDArray[np.int64]
    metadata: dict[str, Any]
    sha256: str
    die_force_kn: npt.NDArray[np.float32] | None = None
    die_thermocouple_c: npt.NDArray[np.float32] | None = None
    plant_parameters: npt.NDArray[np.float64] | None = None
    content_sha256: str = ""

    def __len__(self) -> int:
        return len(self.cycle_index)

    @property
    def format_version(self) -> int:
        """The version of the file it was read from."""
        return int(self.metadata.get("format_version", 1))

    def arrays(self) -> dict[str, np.ndarray]:
        """The contract's arrays (the optional ones only when present)."""
        out = {name: getattr(self, name) for name in ARRAY_NAMES}
        return {k: v for k, v in out.items() if v is not None}

    def strategy_rows(self) -> npt.NDArray[np.float32]:
        """(N, 3, 3) strategy rows per cycle (``strategy_rows``)."""
        return strategy_rows(self.upsetting_times_s, self.wait_times_s,
                             self.transport_time_s).astype(np.float32)
