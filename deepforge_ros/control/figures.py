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


def plot_production(path: Path | str | None, report: dict[str, Any], spec: PartSpec) -> Figure:
    """Plot a production run with a lab: per part, what happened and what the MPC knew.

    Top: the true largest grain size in field A of every part under each controller, the
    limit, and the MPC's own prediction with the limit it held its plan to (35 um minus the
    correction's margin); the parts the lab measured are ringed, and a dotted line marks
    where their measurement reached the controller. Bottom: the correction in force (bias at
    the nominal last wait, the margin) and the total wait of each part. ``report`` is
    ``run_production``'s (JSON-ready rows).

    Returns:
        The ``matplotlib.figure.Figure``.
    """
    run = report["production"]
    fig = Figure(figsize=(11.0, 7.0), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    waits_ax = bottom.twinx()
    limit = spec.grain_size_limit_um
    colours = {"open-loop": "tab:gray", "mpc": "tab:blue", "oracle": "tab:green"}
    for controller, block in report["controllers"].items():
        rows = block["results"]
        parts = [r["part"] for r in rows]
        true = [r["max_grain_a_um"] for r in rows]
        top.plot(parts, true, "o-", ms=3.5, lw=1.0, color=colours.get(controller, "k"),
                 label=f"{controller}: true (met {block['spec_met']}/{block['parts']})")
        waits_ax.plot(parts, [r["total_wait_s"] for r in rows], "-", lw=1.0, alpha=0.6,
                      color=colours.get(controller, "k"),
                      label=f"{controller}: total wait (s, right axis)")
        if controller != "mpc":
            continue
        top.plot(parts, [r["predicted_max_grain_a_um"] for r in rows], "x", ms=4,
                 color="tab:orange", label="mpc: predicted by the soft sensor")
        held = [min(x for x in r["limits_um"]) if r["limits_um"] else float("nan")
                for r in rows]
        top.step(parts, held, where="mid", color="tab:orange", lw=0.8, ls="--",
                 label="mpc: limit the plan was held to (35 um - margin)")
        measured = [r for r in rows if r["measured"]]
        top.plot([r["part"] for r in measured], [r["max_grain_a_um"] for r in measured], "o",
                 ms=9, mfc="none", color="tab:red", label="measured by the lab")
        arrivals = [r["part"] + 0.5 for r in rows if r["updates"]]
        for k, x in enumerate(arrivals):
            top.axvline(x, color="tab:red", lw=0.6, ls=":",
                        label="a measurement reaches the MPC" if k == 0 else None)
        corr = [r["correction"] or {} for r in rows]
        bottom.plot(parts, [c.get("bias_um", float("nan")) for c in corr], "s-", ms=3,
                    color="tab:purple", label="mpc: learned bias at the nominal last wait (um)")
        bottom.plot(parts, [c.get("margin_um", float("nan")) for c in corr], "^-", ms=3,
                    color="tab:orange", label="mpc: margin at the nominal last wait (um)")
    top.axhline(limit, color="k", lw=1.2, label=f"limit {limit:g} um")
    top.set_ylabel("largest grain size in field A (um)")
    # above the panel, so that no part's point hides behind it
    top.legend(fontsize=7.5, ncols=3, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    top.grid(alpha=0.3)
    bottom.set_xlabel("part (in production order)")
    bottom.set_ylabel("correction in force (um)")
    waits_ax.set_ylabel("total wait of the part (s)")
    # head room for the legend: the curves keep to the lower two thirds
    waits_ax.set_ylim(0.0, 1.5 * waits_ax.get_ylim()[1])
    bottom.set_ylim(min(0.0, bottom.get_ylim()[0]), 1.5 * max(bottom.get_ylim()[1], 0.5))
    handles = bottom.get_legend_handles_labels()
    more = waits_ax.get_legend_handles_labels()
    bottom.legend(handles[0] + more[0], handles[1] + more[1], fontsize=7.5, ncols=2,
                  loc="upper right")
    bottom.grid(alpha=0.3)
    fig.suptitle(f"{run['name']} on press {run.get('press', 'nominal')}: dies preheated to "
                 f"{run['die_preheat_c']:g} C, a part measured every {run['measure_every']} "
                 f"(reaching the controller {run['lab_delay_parts']} part(s) later), risk "
                 f"{run.get('risk')}", fontsize=9.5)
    if path is not None:
        fig.savefig(path, dpi=100)
    return fig
