"""The data contract shared by the plant, the soft sensor, the controller and the nodes.

One source of truth for the state layout (six channels on 21 x 11 material nodes), the 32-point
surface contour, and the process parameter space of the paper's Table 1. Plain Python: no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

N_ROWS = 21  # nodes along z, bottom (lower die) to top (upper die)
N_COLS = 11  # nodes along r, axis to outer surface
N_STROKES = 3

CHANNELS: tuple[str, ...] = (
    "temperature_c",
    "ux_mm",
    "uy_mm",
    "eqplast",
    "recrystallized_fraction",
    "grain_size_um",
)
CHANNEL_UNITS: tuple[str, ...] = ("C", "mm", "mm", "-", "-", "um")
N_CHANNELS = len(CHANNELS)
TEMPERATURE, UX, UY, EQPLAST, RECRYSTALLIZED_FRACTION, GRAIN_SIZE = range(N_CHANNELS)
STATE_SHAPE = (N_CHANNELS, N_ROWS, N_COLS)


def _contour_nodes() -> tuple[tuple[int, int], ...]:
    lateral = tuple((row, N_COLS - 1) for row in range(N_ROWS))  # bottom to top
    top = tuple((N_ROWS - 1, col) for col in range(N_COLS - 1, -1, -1))  # outer edge to axis
    return lateral + top


CONTOUR_NODES: tuple[tuple[int, int], ...] = _contour_nodes()
"""(row, col) of the 32 contour points: 21 lateral nodes bottom to top, then 11 top-face nodes
from the outer edge to the axis. The corner node (20, 10) appears twice, as in the paper."""
N_CONTOUR = len(CONTOUR_NODES)
CONTOUR_ROWS = np.array([rc[0] for rc in CONTOUR_NODES], dtype=np.intp)
CONTOUR_COLS = np.array([rc[1] for rc in CONTOUR_NODES], dtype=np.intp)


def contour_of(temperature_c: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
    """The 32-point surface contour of a (21, 11) temperature field (or a batch (..., 21, 11))."""
    return temperature_c[..., CONTOUR_ROWS, CONTOUR_COLS]


@dataclass(frozen=True)
class ParameterRange:
    """A closed interval of one process parameter, with its unit in the name."""

    name: str
    low: float
    high: float

    def contains(self, value: float) -> bool:
        """Whether ``value`` is finite and within [low, high]."""
        return bool(np.isfinite(value)) and self.low <= value <= self.high


# Process parameter space (paper Table 1).
OVEN_TEMPERATURE_C = ParameterRange("oven_temperature_c", 1100.0, 1300.0)
TRANSPORT_TIME_S = ParameterRange("transport_time_s", 0.0, 30.0)
WAIT_TIME_S = ParameterRange("wait_time_s", 1.0, 60.0)
UPSETTING_TIME_S = ParameterRange("upsetting_time_s", 0.05, 0.15)
HEIGHT_STRAINS: tuple[float, float, float] = (0.3, 0.3, 0.4)  # true height strain per stroke

# Default billet (docs/material.md: large enough to stay hot over 60 s waits).
BILLET_DIAMETER_MM = 100.0
BILLET_HEIGHT_MM = 150.0
