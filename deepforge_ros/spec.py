"""The part specification: field A, the grain-size limit and the controller's safety margin.

Loaded from ``config/spec.yaml`` (the one place these numbers live), used by the plant's
summaries, the controller's cost and the evaluation of closed-loop runs. Plain Python.

Every value is validated where a spec is made (``PartSpec`` itself, so a spec built in code is
checked as one read from a file): field A's rows and columns are integer node indices inside
the 21 x 11 grid (a 1.9 is refused, never truncated to 1), the numbers are finite and in the
ranges below, and a spec file with a missing or unknown key is refused. A refusal is a
``SpecError`` (a ``ValueError``) whose message is one line naming the key and the bad value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from deepforge_ros.layout import N_COLS, N_ROWS, WAIT_TIME_S

DEFAULT_SPEC_FILE = Path(__file__).with_name("config") / "spec.yaml"

# The accepted ranges (inclusive unless noted). A grain-size limit beyond 500 um or a wait
# weight beyond 1000 (one node of field A in violation would then be worth less than a
# thousandth of the wait cost) is a typo, not a specification.
GRAIN_SIZE_LIMIT_UM = (0.0, 500.0)  # low exclusive
WAIT_COST_WEIGHT = (0.0, 1000.0)
FIELD_A_KEYS = ("rows", "cols")
SPEC_KEYS = ("field_a", "grain_size_limit_um", "safety_margin_um", "wait_cost_weight")


class SpecError(ValueError):
    """A part specification that is refused; the message is one line naming the key."""


def _index_pair(key: str, value: Any, size: int) -> tuple[int, int]:
    """``[low, high]`` of integer node indices with 0 <= low <= high < size."""
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise SpecError(f"{key} must be a pair [first, last] of node indices, got {value!r}")
    for item in value:
        if isinstance(item, bool) or not isinstance(item, int | np.integer):
            raise SpecError(f"{key} must hold integer node indices, got {item!r} in {value!r}")
    low, high = int(value[0]), int(value[1])
    if not 0 <= low <= high < size:
        raise SpecError(f"{key} = [{low}, {high}] is not a range first <= last inside "
                        f"0..{size - 1}")
    return low, high


def _number(key: str, value: Any, low: float, high: float, low_open: bool = False,
            high_open: bool = False) -> float:
    """A finite real number in [low, high] (open ends as flagged)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise SpecError(f"{key} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise SpecError(f"{key} = {number} is not finite")
    if number < low or (low_open and number == low) or number > high or (
            high_open and number == high):
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise SpecError(f"{key} = {number:g} is outside {interval}")
    return number


@dataclass(frozen=True)
class PartSpec:
    """Field A (an inclusive block of nodes) and the grain-size limit it must meet.

    Raises:
        SpecError: a value out of range, not finite, or not an integer index (in
            ``__post_init__``, so no invalid spec exists).
    """

    rows: tuple[int, int]
    cols: tuple[int, int]
    grain_size_limit_um: float
    safety_margin_um: float
    wait_cost_weight: float

    def __post_init__(self) -> None:
        setter = object.__setattr__  # frozen: store the normalized values
        setter(self, "rows", _index_pair("field_a.rows", self.rows, N_ROWS))
        setter(self, "cols", _index_pair("field_a.cols", self.cols, N_COLS))
        limit = _number("grain_size_limit_um", self.grain_size_limit_um, *GRAIN_SIZE_LIMIT_UM,
                        low_open=True)
        setter(self, "grain_size_limit_um", limit)
        setter(self, "safety_margin_um", _number("safety_margin_um", self.safety_margin_um, 0.0,
                                                 limit, high_open=True))
        setter(self, "wait_cost_weight", _number("wait_cost_weight", self.wait_cost_weight,
                                                 *WAIT_COST_WEIGHT))

    @classmethod
    def from_mapping(cls, raw: Any) -> PartSpec:
        """The spec of a parsed spec document (the layout of ``config/spec.yaml``).

        Raises:
            SpecError: not a mapping, a missing or unknown key, or a bad value.
        """
        top = _keys("the spec", raw, SPEC_KEYS)
        field_a = _keys("field_a", top["field_a"], FIELD_A_KEYS)
        return cls(rows=field_a["rows"], cols=field_a["cols"],
                   grain_size_limit_um=top["grain_size_limit_um"],
                   safety_margin_um=top["safety_margin_um"],
                   wait_cost_weight=top["wait_cost_weight"])

    @property
    def mask(self) -> npt.NDArray[np.bool_]:
        """Boolean (21, 11) mask of field A."""
        mask = np.zeros((N_ROWS, N_COLS), dtype=bool)
        mask[self.rows[0]:self.rows[1] + 1, self.cols[0]:self.cols[1] + 1] = True
        return mask

    @property
    def n_nodes(self) -> int:
        """Number of nodes in field A."""
        return int(self.mask.sum())

    def violations(self, grain_size_um: npt.NDArray[np.floating], margin: bool = False) -> int:
        """Nodes of field A above the limit (minus the margin if ``margin``), (21, 11) input."""
        limit = self.grain_size_limit_um - (self.safety_margin_um if margin else 0.0)
        return int(np.count_nonzero(grain_size_um[self.mask] > limit))

    def wait_cost(self, wait_times_s: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """k_w * sum of the waits normalized to the Table 1 range, over the last axis.

        This is the second term of the controller's cost J (and of the oracle's).
        """
        waits = np.asarray(wait_times_s, dtype=np.float64)
        normalized = (waits - WAIT_TIME_S.low) / (WAIT_TIME_S.high - WAIT_TIME_S.low)
        return np.asarray(self.wait_cost_weight * normalized.sum(axis=-1))

    def met(self, grain_size_um: npt.NDArray[np.floating]) -> bool:
        """The specification: no node of field A above the limit."""
        return self.violations(grain_size_um) == 0


def _keys(what: str, raw: Any, keys: tuple[str, ...]) -> Mapping[str, Any]:
    if not isinstance(raw, Mapping):
        raise SpecError(f"{what} must be a mapping with keys {', '.join(keys)}, got {raw!r}")
    if missing := [k for k in keys if k not in raw]:
        raise SpecError(f"{what}: missing key {', '.join(missing)}")
    if unknown := [str(k) for k in raw if k not in keys]:
        raise SpecError(f"{what}: unknown key {', '.join(unknown)} (known: {', '.join(keys)})")
    return raw


def load_spec(path: Path | str = DEFAULT_SPEC_FILE) -> PartSpec:
    """Read and validate a spec YAML.

    Args:
        path: the spec file (layout of ``config/spec.yaml``).

    Returns:
        The validated spec.

    Raises:
        SpecError: one line naming the file and the key (unreadable file, not YAML, a missing,
            unknown or bad value).
    """
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
        return PartSpec.from_mapping(raw)
    except SpecError as error:
        raise SpecError(f"invalid part specification {path}: {error}") from None
    except OSError as error:
        raise SpecError(f"cannot read part specification {path}: {error.strerror or error}"
                        ) from None
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        first = " ".join(str(error).split())
        raise SpecError(f"invalid part specification {path}: not YAML ({first})") from None
