"""Figures shared by the commands: 21 x 11 node fields that explain themselves.

Every field image is drawn the same way: node columns along x (0 = the axis of the billet at the
left, 10 = its outer surface), node rows along y (0 = the lower die at the bottom, 20 = the upper
die at the top), integer node ticks, field A dashed, and, on grain-size images, the fixed colour
scale of ``deepforge_ros.grain_map`` with the limit marked on the colour bar and an ``x`` on every
node of field A above the limit. The functions return the ``matplotlib.figure.Figure`` (made
without pyplot, so nothing stays registered) for callers and tests to inspect.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: F401  (re-exported: the loss-curve plots use it)
import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colorbar import Colorbar
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.image import AxesImage
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from deepforge_ros import layout
from deepforge_ros.grain_map import GRAIN_CMAP, grain_range_um, grain_ticks_um
from deepforge_ros.spec import PartSpec

TITLES = ("temperature (C)", "radial displacement (mm)", "axial displacement (mm)",
          "equivalent plastic strain (-)", "recrystallized fraction (-)", "grain size (um)")
COLORBAR_LABELS = ("temperature (C)", "u_r (mm)", "u_z (mm)", "plastic strain (-)",
                   "recrystallized (-)", "grain size (um)")
NODE_XLABEL = "radial node: 0 = axis, 10 = surface"
NODE_YLABEL = "axial node: 0 = lower die, 20 = upper"
X_TICKS = tuple(range(0, layout.N_COLS, 2))
Y_TICKS = tuple(range(0, layout.N_ROWS, 4))
VIOLATION_MARKER: dict[str, Any] = {"marker": "x", "color": "black", "markersize": 6.0,
                                    "markeredgewidth": 1.4, "linestyle": "none"}


def node_axes(ax: Axes, xlabel: bool = True, ylabel: bool = True, fontsize: float = 7) -> None:
    """Integer node ticks and (optionally) the orientation labels on a 21 x 11 field image."""
    ax.set_xticks(X_TICKS)
    ax.set_yticks(Y_TICKS)
    ax.tick_params(labelsize=fontsize)
    if xlabel:
        ax.set_xlabel(NODE_XLABEL, fontsize=fontsize)
    if ylabel:
        ax.set_ylabel(NODE_YLABEL, fontsize=fontsize)


def outline_field_a(ax: Axes, spec: PartSpec, color: str = "black") -> None:
    """Draw field A's node block dashed on an image of a (21, 11) field (row 0 at the bottom).

    The dashes lie over a white underlay so that they show on every colour.
    """
    (r0, r1), (c0, c1) = spec.rows, spec.cols
    box = (c0 - 0.5, r0 - 0.5), c1 - c0 + 1, r1 - r0 + 1
    under = "white" if color != "white" else "black"
    ax.add_patch(Rectangle(*box, fill=False, edgecolor=under, linewidth=2.4, zorder=3))
    ax.add_patch(Rectangle(*box, fill=False, edgecolor=color, linewidth=1.4, linestyle="--",
                           zorder=3, label="field A"))


def grain_norm(spec: PartSpec) -> Normalize:
    """The fixed grain-size colour scale (limit +- 20 um) shared by every grain image."""
    low, high = grain_range_um(spec.grain_size_limit_um)
    return Normalize(vmin=low, vmax=high)


def mark_violations(ax: Axes, grain_um: npt.NDArray[np.floating], spec: PartSpec) -> int:
    """An ``x`` on every node of field A above the limit; returns how many."""
    rows, cols = np.nonzero(spec.mask & (np.asarray(grain_um) > spec.grain_size_limit_um))
    if len(rows):
        ax.plot(cols, rows, zorder=4, **VIOLATION_MARKER)
    return len(rows)


def draw_grain(ax: Axes, grain_um: npt.NDArray[np.floating], spec: PartSpec,
               mark: bool = True) -> AxesImage:
    """A grain-size field on the shared scale, field A dashed, violating nodes marked."""
    image = ax.imshow(grain_um, origin="lower", aspect="auto", cmap=GRAIN_CMAP,
                      norm=grain_norm(spec))
    outline_field_a(ax, spec)
    if mark:
        mark_violations(ax, grain_um, spec)
    return image


def grain_colorbar(fig: Figure, image: ScalarMappable, spec: PartSpec, ax: Any = None,
                   cax: Axes | None = None, **kwargs: Any) -> Colorbar:
    """Colour bar of the shared grain scale: um, ticks every 10 um, the limit drawn and named."""
    limit = spec.grain_size_limit_um
    bar = fig.colorbar(image, ax=ax, cax=cax, extend="both", **kwargs)
    bar.set_label("grain size (um)", fontsize=8)
    ticks = grain_ticks_um(limit)
    bar.set_ticks(ticks, labels=[f"{t:g} limit" if t == limit else f"{t:g}" for t in ticks])
    bar.ax.tick_params(labelsize=7)
    bar.ax.axhline(limit, color="black", linewidth=2.0)
    return bar


def legend_handles(spec: PartSpec, violations: bool = True) -> list[Line2D]:
    """Legend entries of the field-A outline and the violation marker."""
    handles = [Line2D([], [], color="black", linestyle="--", linewidth=1.4,
                      label=f"field A (node rows {spec.rows[0]}-{spec.rows[1]}, "
                            f"columns {spec.cols[0]}-{spec.cols[1]})")]
    if violations:
        handles.append(Line2D([], [], label=f"node of field A above "
                                            f"{spec.grain_size_limit_um:g} um",
                              **VIOLATION_MARKER))
    return handles


def draw_fields(axes: Sequence[Axes], state: npt.NDArray[np.floating], spec: PartSpec | None,
                titles: Sequence[str] = TITLES, labels: bool = True,
                grain_scale: bool = True) -> list[Colorbar]:
    """Draw six fields into six axes, each with its colour bar (units).

    When ``spec`` is given, field A is outlined on every field, and the grain size is drawn on
    the shared grain scale with the limit and the violating nodes (unless ``grain_scale`` is
    False: an error field is no grain size).

    Returns:
        The six colour bars.
    """
    bars = []
    fig = axes[0].figure
    assert isinstance(fig, Figure)
    for channel, ax in enumerate(axes):
        ax.set_title(titles[channel], fontsize=8)
        node_axes(ax, xlabel=labels, ylabel=labels, fontsize=6)
        if spec is not None and grain_scale and channel == layout.GRAIN_SIZE:
            image = draw_grain(ax, state[channel], spec)
            bars.append(grain_colorbar(fig, image, spec, ax=ax, fraction=0.08))
            continue
        image = ax.imshow(state[channel], origin="lower", aspect="auto", cmap="inferno")
        bar = fig.colorbar(image, ax=ax, fraction=0.08)
        bar.set_label(COLORBAR_LABELS[channel], fontsize=7)
        bar.ax.tick_params(labelsize=6)
        bars.append(bar)
        if spec is not None:
            outline_field_a(ax, spec, color="white")
    return bars


CONTOUR_SEGMENTS = (
    (0, layout.N_ROWS - 1, "lateral surface, lower die (0) to upper die (20)"),
    (layout.N_ROWS, layout.N_CONTOUR - 1, "top face (upper die), surface (21) to axis (31)"),
)


def plot_cycle(path: Path | str | None, final_state: npt.NDArray[np.floating],
               contours_c: npt.NDArray[np.floating], spec: PartSpec, title: str) -> Figure:
    """Plot the six final fields and the contour history s0..s3 of one cycle.

    Field A is dashed and its violating nodes are marked. The figure is saved to ``path`` when
    given and returned either way.
    """
    fig = Figure(figsize=(14, 8.2), layout="constrained")
    grid = fig.add_gridspec(2, 4, width_ratios=(1, 1, 1, 1.1))
    axes = [fig.add_subplot(grid[i // 3, i % 3]) for i in range(6)]
    draw_fields(axes, final_state, spec)
    ax = fig.add_subplot(grid[:, 3])
    names = ["s0: before stroke 1"] + [f"s{k}: end of wait {k}"
                                       for k in range(1, len(contours_c))]
    for k, contour in enumerate(contours_c):
        ax.plot(contour, np.arange(layout.N_CONTOUR), marker=".", label=names[k])
    ax.axhspan(layout.N_ROWS - 0.5, layout.N_CONTOUR - 0.5, color="grey", alpha=0.12)
    ax.set_yticks(range(0, layout.N_CONTOUR, 2))
    ax.set_ylim(-0.5, layout.N_CONTOUR - 0.5)
    ax.tick_params(labelsize=7)
    ax.set_ylabel("contour point: 0-20 lateral (lower die to upper), "
                  "21-31 top face (surface to axis)", fontsize=7)
    ax.set_xlabel("surface temperature (C)", fontsize=8)
    ax.set_title("surface-temperature contours (shaded: top face)", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    fig.legend(handles=legend_handles(spec), loc="outside lower center", ncols=2, fontsize=8)
    fig.suptitle(title, fontsize=10)
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
