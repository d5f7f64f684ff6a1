"""Closed-loop figure in the manner of the paper's Fig. 12.

Per scenario (rows), the final grain-size field of each controller (columns: the nominal recipe
blind to the disturbance, the MPC on the soft sensor, the oracle on the plant), each judged on
the plant, on the one fixed grain scale, with field A dashed and its violating nodes marked.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from deepforge_ros import plots
from deepforge_ros.spec import PartSpec

COLUMN_TITLES = {"open-loop": "open loop (nominal recipe, blind to the disturbance)",
                 "mpc": "MPC (soft sensor in the loop)",
                 "oracle": "oracle (exhaustive search on the plant)"}


def _scenario_label(scenario: Any) -> str:
    forced = scenario.forced_first_wait_s
    wait = "no forced wait" if forced is None else f"wait 1 forced to {forced:g} s"
    return (f"{scenario.name}\noven {scenario.oven_temperature_c:g} C, transport "
            f"{scenario.transport_time_s:g} s,\n{wait}, IR noise {scenario.ir_noise_k:g} K")


def plot_corrections(path: Path | str | None, report: dict[str, Any], spec: PartSpec,
                     max_rows: int = 4) -> Figure:
    """Plot the first ``max_rows`` scenarios of a suite report under every controller it holds.

    The report is ``run_suite``'s ``_results``; the figure is saved to ``path`` when given.

    Returns:
        The ``matplotlib.figure.Figure``.
    """
    results = report["_results"]
    controllers = [c for c in ("open-loop", "mpc", "oracle") if c in results]
    n_rows = min(max_rows, len(next(iter(results.values()))))
    n_cols = len(controllers)
    fig = Figure(figsize=(3.4 * n_cols + 1.6, 3.5 * n_rows + 1.4), layout="constrained")
    grid = fig.add_gridspec(n_rows, n_cols + 1, width_ratios=(*[1.0] * n_cols, 0.06))
    image = None
    for i in range(n_rows):
        for j, controller in enumerate(controllers):
            r = results[controller][i]
            ax = fig.add_subplot(grid[i, j])
            image = plots.draw_grain(ax, r.final_grain_um, spec)
            plots.node_axes(ax, xlabel=i == n_rows - 1, ylabel=j == 0)
            verdict = ("in spec" if r.spec_met
                       else f"OUT OF SPEC ({r.violating_nodes} "
                       f"node{'s' * (r.violating_nodes != 1)})")
            waits = "/".join(f"{w:g}" for w in r.waits_s)
            head = f"{COLUMN_TITLES.get(controller, controller)}\n" if i == 0 else ""
            ax.set_title(f"{head}waits {waits} s; max in A {r.max_grain_a_um:.1f} um, "
                         f"{verdict}", fontsize=7.5)
            if j == 0:
                ax.annotate(_scenario_label(r.scenario), (-0.34, 0.5),
                            xycoords="axes fraction", rotation=90, ha="center", va="center",
                            fontsize=7)
    assert image is not None
    plots.grain_colorbar(fig, image, spec, cax=fig.add_subplot(grid[:, n_cols]))
    fig.legend(handles=plots.legend_handles(spec), loc="outside lower center", ncols=2,
               fontsize=8)
    fig.suptitle("final grain size on the plant, one row per disturbed workpiece\n"
                 "(node grid: axis at the left, lower die at the bottom; limit "
                 f"{spec.grain_size_limit_um:g} um in field A)", fontsize=9)
    if path is not None:
        fig.savefig(path, dpi=100)
    return fig
