"""The figures explain themselves: node ticks and orientation, one fixed grain scale shared by
every panel and row with the limit marked, field A, violating nodes and legends for every
colour; and the rgb8 grain-size image carries its scale in its pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.image import AxesImage

from deepforge_ros import layout
from deepforge_ros.control.closed_loop import Scenario, ScenarioResult
from deepforge_ros.control.figures import plot_corrections
from deepforge_ros.grain_map import GrainImageRenderer, grain_lut, grain_range_um
from deepforge_ros.graph.data import Command, Fields, Source
from deepforge_ros.io.run_report import CycleReport, PressReport, plot_run
from deepforge_ros.model.evaluate import plot_cases
from deepforge_ros.plots import plot_cycle
from deepforge_ros.spec import load_spec

SPEC = load_spec()
LIMIT = SPEC.grain_size_limit_um


def grain_field(max_in_a: float, hot_nodes: tuple[tuple[int, int], ...] = ()) -> np.ndarray:
    """A smooth field below the limit, its maximum in A ``max_in_a``, plus coarse nodes."""
    rows, cols = np.meshgrid(np.arange(layout.N_ROWS), np.arange(layout.N_COLS), indexing="ij")
    grain = 20.0 + 0.3 * rows + 0.2 * cols
    grain = grain / grain[SPEC.mask].max() * max_in_a
    grain[0, :] = 60.0  # the lower die face (outside A) is coarse, as on the plant
    for node in hot_nodes:
        grain[node] = LIMIT + 3.0
    return grain


def state_with(grain: np.ndarray) -> np.ndarray:
    state = np.zeros(layout.STATE_SHAPE)
    state[layout.TEMPERATURE] = 1000.0 + np.arange(layout.N_COLS)
    state[layout.GRAIN_SIZE] = grain
    return state


def field_axes(fig: Figure) -> list[Axes]:
    """Axes that show a 21 x 11 node field."""
    return [ax for ax in fig.axes if ax.images and ax.images[0].get_array().shape
            == (layout.N_ROWS, layout.N_COLS)]


def grain_images(fig: Figure) -> list[AxesImage]:
    return [ax.images[0] for ax in field_axes(fig) if ax.images[0].cmap.name == "RdYlBu_r"]


def legend_texts(fig: Figure) -> list[str]:
    return [t.get_text() for legend in fig.legends for t in legend.get_texts()]


def n_violation_marks(ax: Axes) -> int:
    return sum(len(line.get_xdata()) for line in ax.lines if line.get_marker() == "x")


def assert_node_axes(fig: Figure) -> None:
    axes = field_axes(fig)
    assert axes
    for ax in axes:
        for ticks, n in ((ax.get_xticks(), layout.N_COLS), (ax.get_yticks(), layout.N_ROWS)):
            assert len(ticks) >= 3 and all(float(t).is_integer() and 0 <= t < n for t in ticks)
    xlabels = [ax.get_xlabel() for ax in axes if ax.get_xlabel()]
    ylabels = [ax.get_ylabel() for ax in axes if ax.get_ylabel()]
    assert xlabels and all("axis" in label for label in xlabels)
    assert ylabels and all("lower die" in label for label in ylabels)


def assert_grain_colorbar(fig: Figure) -> None:
    """A colour bar in um on the fixed scale, the limit a tick and a line."""
    bars = [ax for ax in fig.axes if "grain size (um)" in ax.get_ylabel()
            and not ax.images and ax.collections]
    assert bars
    for bar in bars:
        assert LIMIT in list(bar.get_yticks())
        assert any(list(line.get_ydata()) == [LIMIT, LIMIT] for line in bar.lines)
        assert any("limit" in t.get_text() for t in bar.get_yticklabels())


def test_plot_cycle_marks_violations_on_the_shared_scale(tmp_path: Path) -> None:
    hot = ((1, 0), (1, 3), (5, 10))
    fig = plot_cycle(tmp_path / "cycle.png", state_with(grain_field(30.0, hot)),
                     np.full((layout.N_STROKES + 1, layout.N_CONTOUR), 1000.0), SPEC, "t")
    assert (tmp_path / "cycle.png").stat().st_size > 20_000
    assert_node_axes(fig)
    assert_grain_colorbar(fig)
    (image,) = grain_images(fig)
    assert (image.norm.vmin, image.norm.vmax) == grain_range_um(LIMIT)
    grain_ax = image.axes
    assert n_violation_marks(grain_ax) == len(hot)  # not the coarse die face outside A
    texts = legend_texts(fig)
    assert any("field A" in t for t in texts)
    assert any(f"above {LIMIT:g} um" in t for t in texts)
    contour_ax = next(ax for ax in fig.axes if ax.get_xlabel() == "surface temperature (C)")
    assert "lower die" in contour_ax.get_ylabel() and contour_ax.get_legend() is not None


def fields(workpiece: str, k: int, source: Source, grain: np.ndarray) -> Fields:
    return Fields(0, workpiece, k, source, "m", state_with(grain).astype(np.float32))


def run_presses() -> dict[str, PressReport]:
    """Two parts: 34.9 um (in spec) and 25 um; one forced first wait, one default wait."""
    press = PressReport("/press1")
    for i, (max_a, sources, defaults) in enumerate(
            ((34.9, ("forced first wait", "", ""), (False, False, False)),
             (25.0, ("", "", ""), (False, True, False)))):
        cycle = CycleReport(f"wp-{i}", scenario="test")
        for k in range(1, layout.N_STROKES + 1):
            cycle.applied_waits_s[k] = 10.0 * k
            cycle.wait_sources[k] = sources[k - 1]
            cycle.default_waits[k] = defaults[k - 1]
            cycle.commands[k] = Command(0, cycle.workpiece_id, k, 5.0)
        grain = grain_field(max_a)
        cycle.truth[layout.N_STROKES] = fields(cycle.workpiece_id, 3, Source.GROUND_TRUTH, grain)
        cycle.predicted[layout.N_STROKES] = fields(cycle.workpiece_id, 3, Source.SOFT_SENSOR,
                                                   grain + 0.5 * (i + 1))
        press.cycles[cycle.workpiece_id] = cycle
    return {"/press1": press}


def test_plot_run_one_scale_for_every_row_and_a_legend_for_every_wait_source(
        tmp_path: Path) -> None:
    fig = plot_run(tmp_path / "summary.png", run_presses(), SPEC)
    assert (tmp_path / "summary.png").stat().st_size > 20_000
    assert_node_axes(fig)
    assert_grain_colorbar(fig)
    images = grain_images(fig)
    assert len(images) == 4  # true and estimate, two rows
    assert {(im.norm.vmin, im.norm.vmax) for im in images} == {grain_range_um(LIMIT)}
    # 34.9 um and 25 um get different colours: the scale is not stretched per row.
    top = [im.cmap(im.norm(im.get_array()[SPEC.mask].max())) for im in images[::2]]
    assert top[0] != top[1]
    diffs = [ax.images[0] for ax in field_axes(fig) if ax.images[0].cmap.name == "RdBu_r"]
    assert len(diffs) == 2 and len({im.get_clim() for im in diffs}) == 1
    texts = legend_texts(fig)
    for words in ("commanded by the MPC", "forced", "press default", "MPC's command",
                  "field A", f"above {LIMIT:g} um"):
        assert any(words in t for t in texts), words
    waits = [ax for ax in fig.axes if ax.get_ylabel() == "wait time (s)"]
    assert len(waits) == 2
    colors = [[tuple(np.round(p.get_facecolor(), 3)) for p in ax.patches] for ax in waits]
    assert colors[0][0] != colors[0][1]  # forced wait 1 vs the MPC's wait 2
    assert colors[1][1] not in (colors[1][0], colors[0][0])  # the default wait: a third colour
    assert [t.get_text() for t in waits[0].get_xticklabels()] == ["wait 1", "wait 2", "wait 3"]


def test_plot_run_needs_ground_truth() -> None:
    with pytest.raises(ValueError, match="ground truth"):
        plot_run(None, {"/p": PressReport("/p", {"w": CycleReport("w")})}, SPEC)


def test_closed_loop_figure(tmp_path: Path) -> None:
    scenario = Scenario("s", 1180.0, 10.0, 30.0, 2.0)
    results = {}
    for controller, max_a in (("open-loop", LIMIT + 3.0), ("mpc", 30.0)):
        grain = grain_field(min(max_a, 30.0), ((2, 2),) if max_a > LIMIT else ())
        results[controller] = [ScenarioResult(
            scenario=scenario, controller=controller, waits_s=[30.0, 10.0, 10.0], decisions=[],
            spec_met=max_a <= LIMIT, violating_nodes=int(max_a > LIMIT),
            max_grain_a_um=float(grain[SPEC.mask].max()), predicted_max_grain_a_um=30.0,
            final_grain_um=grain)]
    fig = plot_corrections(tmp_path / "cl.png", {"_results": results}, SPEC)
    assert (tmp_path / "cl.png").stat().st_size > 10_000
    assert_node_axes(fig)
    assert_grain_colorbar(fig)
    images = grain_images(fig)
    assert len(images) == 2
    assert {(im.norm.vmin, im.norm.vmax) for im in images} == {grain_range_um(LIMIT)}
    assert [n_violation_marks(im.axes) for im in images] == [1, 0]
    assert any("OUT OF SPEC" in ax.get_title() for ax in fig.axes)


def test_evaluate_figure_grain_panels_on_the_fixed_scale(tmp_path: Path) -> None:
    true = torch.from_numpy(state_with(grain_field(30.0, ((3, 3),)))[None].astype(np.float32))
    pred = true + 0.4
    fig = plot_cases(None, pred, true, [0], np.array([7]), np.array([3]))
    assert_node_axes(fig)
    images = grain_images(fig)
    assert len(images) == 2  # predicted and true; the |error| panel has its own scale
    assert {(im.norm.vmin, im.norm.vmax) for im in images} == {grain_range_um(LIMIT)}
    assert all(n_violation_marks(im.axes) == 1 for im in images)


def test_grain_image_carries_its_scale() -> None:
    renderer = GrainImageRenderer(LIMIT, SPEC.mask)
    low, high = grain_range_um(LIMIT)
    grain = np.full((layout.N_ROWS, layout.N_COLS), LIMIT - 5.0)
    grain[10, 0], grain[10, 1], grain[10, 2] = low - 5.0, high + 5.0, LIMIT + 1.0
    grain[0, 5] = LIMIT + 10.0  # the die face: outside A, no X
    image = renderer.render(grain)
    assert image.dtype == np.uint8 and image.shape == renderer.shape
    lut = grain_lut()
    corner = renderer.node_pixel(10, 0)
    assert (image[corner[0] - 3, corner[1]] == lut[0]).all()  # clipped to the ends
    y, x = renderer.node_pixel(10, 1)
    assert (image[y - 3, x] == lut[255]).all()  # (an X in this node: off its strokes)
    # An X at the centre of the violating node of A, none on the coarse die face.
    assert (image[renderer.node_pixel(10, 2)] == 0).all()
    y, x = renderer.node_pixel(0, 5)
    assert (image[y, x] != 0).any()
    # The same value gets the same colour whatever the rest of the field holds.
    other = renderer.render(np.full((layout.N_ROWS, layout.N_COLS), LIMIT - 5.0))
    y, x = renderer.node_pixel(5, 5)
    assert (other[y - 3, x] == image[y - 3, x]).all()
    # The colour bar: the limit a black line across it, its numbers burned in beside it.
    bar0, bar1 = renderer.bar
    limit_y = renderer._bar_y(LIMIT)
    assert (image[limit_y, bar0:bar1] == 0).all()
    assert (image[limit_y + 20, bar0:bar1] != 0).any()
    labels = image[renderer.y0:renderer.y0 + renderer.field_h, bar1 + 2:]
    assert (labels == 0).all(axis=2).sum() > 100  # tick numbers
    assert (renderer.render(grain) == image).all()
