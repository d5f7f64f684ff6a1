"""The one grain-size colour scale of every figure and of the ``grain_size_image`` topic.

Grain size is always drawn on ``RdYlBu_r`` over a fixed range centred on the part's limit
(limit - 20 um .. limit + 20 um, so 15..55 um for the 35 um limit): blue is finer than the
limit, pale yellow is at the limit, red is coarser. Values outside the range take the end
colours. Figures and images of different parts, rows or runs are therefore comparable by colour.

``GrainImageRenderer`` paints the rgb8 image the soft sensor publishes: the 21 x 11 field (upper
die at the top, axis at the left), field A dashed, an X on every node of field A above the limit,
and a colour bar with its numbers, the limit and the orientation burned in with a small bitmap
font, so that a viewer (Foxglove, rqt) shows a self-explaining picture. The static parts are
drawn once; a frame costs a LUT look-up and a few array copies. Plain Python (numpy; matplotlib
only once, for the colour map's table).
"""

from __future__ import annotations

import functools

import numpy as np
import numpy.typing as npt

from deepforge_ros.layout import N_COLS, N_ROWS

GRAIN_CMAP = "RdYlBu_r"
GRAIN_HALF_SPAN_UM = 20.0
"""The colour scale spans limit +- this (um)."""
GRAIN_TICK_STEP_UM = 10.0


def grain_range_um(limit_um: float) -> tuple[float, float]:
    """(low, high) of the fixed grain-size colour scale for a limit (um)."""
    return limit_um - GRAIN_HALF_SPAN_UM, limit_um + GRAIN_HALF_SPAN_UM


def grain_ticks_um(limit_um: float) -> list[float]:
    """Colour-bar ticks: every 10 um from the low end, the limit among them."""
    low, high = grain_range_um(limit_um)
    n = round((high - low) / GRAIN_TICK_STEP_UM)
    return [low + i * GRAIN_TICK_STEP_UM for i in range(n + 1)]


@functools.cache
def grain_lut() -> npt.NDArray[np.uint8]:
    """256 rgb8 entries of the grain-size colour map (built once: matplotlib's import ~0.3 s)."""
    from matplotlib import colormaps

    return (colormaps[GRAIN_CMAP](np.linspace(0.0, 1.0, 256))[:, :3] * 255.0 + 0.5).astype(
        np.uint8)


# 3 x 5 bitmap font: each glyph five rows of three bits (1 = ink).
_FONT: dict[str, tuple[str, ...]] = {
    " ": ("000", "000", "000", "000", "000"),
    "0": ("111", "101", "101", "101", "111"), "1": ("010", "110", "010", "010", "111"),
    "2": ("111", "001", "111", "100", "111"), "3": ("111", "001", "111", "001", "111"),
    "4": ("101", "101", "111", "001", "001"), "5": ("111", "100", "111", "001", "111"),
    "6": ("111", "100", "111", "101", "111"), "7": ("111", "001", "001", "010", "010"),
    "8": ("111", "101", "111", "101", "111"), "9": ("111", "101", "111", "001", "111"),
    "A": ("010", "101", "111", "101", "101"), "B": ("110", "101", "110", "101", "110"),
    "C": ("011", "100", "100", "100", "011"), "D": ("110", "101", "101", "101", "110"),
    "E": ("111", "100", "110", "100", "111"), "F": ("111", "100", "110", "100", "100"),
    "G": ("011", "100", "101", "101", "011"), "I": ("111", "010", "010", "010", "111"),
    "K": ("101", "101", "110", "101", "101"), "L": ("100", "100", "100", "100", "111"),
    "M": ("101", "111", "101", "101", "101"), "N": ("110", "101", "101", "101", "101"),
    "O": ("010", "101", "101", "101", "010"), "P": ("110", "101", "110", "100", "100"),
    "R": ("110", "101", "110", "101", "101"), "S": ("011", "100", "010", "001", "110"),
    "T": ("111", "010", "010", "010", "010"), "U": ("101", "101", "101", "101", "111"),
    "V": ("101", "101", "101", "101", "010"), "W": ("101", "101", "101", "111", "101"),
    "X": ("101", "101", "010", "101", "101"), "Z": ("111", "001", "010", "100", "111"),
    "-": ("000", "000", "111", "000", "000"), "=": ("000", "111", "000", "111", "000"),
    ">": ("100", "010", "001", "010", "100"), "<": ("001", "010", "100", "010", "001"),
    ".": ("000", "000", "000", "000", "010"), ":": ("000", "010", "000", "010", "000"),
}
GLYPH_SCALE = 2
ADVANCE_PX = 4 * GLYPH_SCALE
LINE_PX = 5 * GLYPH_SCALE


def text_mask(text: str) -> npt.NDArray[np.bool_]:
    """The ink of ``text`` (upper case, digits, a few signs) as a boolean (10, 8 n - 2) array.

    Raises:
        KeyError: a character the font does not have.
    """
    glyphs = [np.array([[bit == "1" for bit in row] for row in _FONT[ch]]) for ch in text.upper()]
    gap = np.zeros((5, 1), dtype=bool)
    parts: list[npt.NDArray[np.bool_]] = []
    for i, glyph in enumerate(glyphs):
        parts += [gap, glyph] if i else [glyph]
    ink = np.hstack(parts) if parts else np.zeros((5, 0), dtype=bool)
    return np.kron(ink, np.ones((GLYPH_SCALE, GLYPH_SCALE), dtype=bool))


class GrainImageRenderer:
    """Paints (21, 11) grain-size fields into a self-explaining rgb8 image.

    Args:
        limit_um: the part's grain-size limit; sets the colour scale and the X markers.
        field_a: boolean (21, 11) mask of field A (row 0 = lower die), or None.
        cell_px: pixels per node.
    """

    BACKGROUND = np.array([255, 255, 255], dtype=np.uint8)
    INK = np.array([0, 0, 0], dtype=np.uint8)
    MARGIN = 6

    def __init__(self, limit_um: float, field_a: npt.NDArray[np.bool_] | None = None,
                 cell_px: int = 10) -> None:
        self.limit_um = float(limit_um)
        self.low, self.high = grain_range_um(self.limit_um)
        self.field_a = (np.zeros((N_ROWS, N_COLS), dtype=bool) if field_a is None
                        else np.asarray(field_a, dtype=bool))
        self.cell = int(cell_px)
        self.lut = grain_lut()
        m, cell = self.MARGIN, self.cell
        self.field_h, self.field_w = N_ROWS * cell, N_COLS * cell
        line = LINE_PX + 4
        self.y0 = m + 2 * line  # field's top-left pixel
        self.x0 = m
        bar_x = self.x0 + self.field_w + 10
        self.bar = (bar_x, bar_x + 12)
        labels_x = self.bar[1] + 4
        width = labels_x + 2 * ADVANCE_PX + m
        legend = (f"X: A ABOVE {self.limit_um:g} UM", "- -: FIELD A")
        height = self.y0 + self.field_h + 4 + (2 + len(legend)) * line + m
        width = max(width, m + max(len(t) for t in legend) * ADVANCE_PX + m)
        canvas = np.empty((height, width, 3), dtype=np.uint8)
        canvas[:] = self.BACKGROUND
        self._text(canvas, "GRAIN SIZE UM", m, m)
        self._text(canvas, "UPPER DIE", self.x0, m + line)
        bottom = self.y0 + self.field_h + 4
        self._text(canvas, "LOWER DIE", self.x0, bottom)
        self._text(canvas, "AXIS", self.x0, bottom + line)
        self._text(canvas, "RIM", self.x0 + self.field_w - 3 * ADVANCE_PX + 2, bottom + line)
        for i, text in enumerate(legend):
            self._text(canvas, text, m, bottom + (2 + i) * line)
        # The colour bar: high at the top, one row of the LUT per pixel row.
        fraction = np.linspace(1.0, 0.0, self.field_h)
        canvas[self.y0:self.y0 + self.field_h, self.bar[0]:self.bar[1]] = self.lut[
            np.round(fraction * 255).astype(np.intp)][:, None, :]
        self._text(canvas, "UM", labels_x, m + line)
        for tick in grain_ticks_um(self.limit_um):
            y = self._bar_y(tick)
            if tick == self.limit_um:  # the limit: a heavy line across the bar
                canvas[y - 1:y + 1, self.bar[0] - 3:self.bar[1] + 1] = self.INK
            else:
                canvas[y, self.bar[0] - 3:self.bar[0]] = self.INK
            label = f"{tick:.0f}"
            self._text(canvas, label, labels_x, min(max(y - LINE_PX // 2, self.y0),
                                                   self.y0 + self.field_h - LINE_PX))
        self.template = canvas
        # Field A's dashed outline (black, 2 px) and the X drawn in a violating cell.
        self.outline = self._outline_mask()
        x = np.zeros((cell, cell), dtype=bool)
        idx = np.arange(1, cell - 1)
        x[idx, idx] = x[idx, cell - 1 - idx] = True
        x[idx[:-1], idx[1:]] = x[idx[:-1], cell - 2 - idx[:-1]] = True
        self.x_glyph = x

    @property
    def shape(self) -> tuple[int, int, int]:
        """(height, width, 3) of the images."""
        height, width, channels = self.template.shape
        return height, width, channels

    def _bar_y(self, value_um: float) -> int:
        fraction = (value_um - self.low) / (self.high - self.low)
        return round(self.y0 + (1.0 - fraction) * (self.field_h - 1))

    def _text(self, canvas: npt.NDArray[np.uint8], text: str, x: int, y: int) -> None:
        ink = text_mask(text)
        h, w = ink.shape
        canvas[y:y + h, x:x + w][ink] = self.INK

    def _outline_mask(self) -> npt.NDArray[np.bool_]:
        """Pixels of field A's outline, in image rows (top = row 20), dashed 4 on / 3 off."""
        mask = np.zeros((self.field_h, self.field_w), dtype=bool)
        if not self.field_a.any():
            return mask
        rows = np.flatnonzero(self.field_a.any(axis=1))
        cols = np.flatnonzero(self.field_a.any(axis=0))
        top = (N_ROWS - 1 - rows[-1]) * self.cell
        bottom = (N_ROWS - rows[0]) * self.cell - 1
        left, right = cols[0] * self.cell, (cols[-1] + 1) * self.cell - 1
        dash_x = (np.arange(self.field_w) % 7) < 4
        dash_y = (np.arange(self.field_h) % 7) < 4
        for y in (top, top + 1, bottom - 1, bottom):
            mask[y, left:right + 1] = dash_x[left:right + 1]
        for x in (left, left + 1, right - 1, right):
            mask[top:bottom + 1, x] = dash_y[top:bottom + 1]
        return mask

    def render(self, grain_um: npt.NDArray[np.floating]) -> npt.NDArray[np.uint8]:
        """(21, 11) grain size (row 0 = lower die) -> (height, width, 3) rgb8."""
        grain = np.asarray(grain_um, dtype=np.float64)
        scaled = (grain - self.low) / (self.high - self.low) * 255.0
        index = np.clip(np.nan_to_num(scaled, nan=0.0), 0, 255).astype(np.intp)[::-1]
        field = np.repeat(np.repeat(self.lut[index], self.cell, axis=0), self.cell, axis=1)
        over = (self.field_a & (grain > self.limit_um))[::-1]
        if over.any():
            field[np.kron(over, self.x_glyph)] = self.INK
        field[self.outline] = self.INK
        image = self.template.copy()
        image[self.y0:self.y0 + self.field_h, self.x0:self.x0 + self.field_w] = field
        return image

    def node_pixel(self, row: int, col: int) -> tuple[int, int]:
        """(y, x) image pixel at the centre of node (row, col), row 0 = lower die."""
        return (self.y0 + (N_ROWS - 1 - row) * self.cell + self.cell // 2,
                self.x0 + col * self.cell + self.cell // 2)
