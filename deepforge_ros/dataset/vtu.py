"""Training data from a user's FE results: VTU time series (ParaView ``.pvd``) via meshio.

What ParaView and the post-processors of DEFORM, FORGE or Abaqus users can write: per cycle one
``.pvd`` collection of ``.vtu`` files of the axisymmetric half-section (x = r, y = z; cells
quads or triangles), each a moment of the cycle with nodal (point) data

- temperature (C or K), displacement (2 or 3 components, total since before stroke 1),
  equivalent plastic strain, recrystallized fraction, grain size (um);

and one manifest (``cycles.csv``) naming each cycle's series and its process parameters. The
layout, the default array names and the options are in docs/fe_import.md.

Per cycle the importer takes four moments: s0 (after the transport, right before stroke 1) and
the end of each wait, at times the manifest's parameters give (time 0 at the oven exit, or
``time_offset_s``). At each moment it follows the 21 x 11 material nodes of the contract: their
positions in the initial billet are a uniform grid of the reference configuration
X = x - u (points minus displacement), which it locates in the mesh's cells in that
configuration and interpolates every field there with the cell's shape functions (so a
remeshed series works too). The observed contour is the true surface, the boundary chain from
the bottom-outer corner material point up the side and across the top to the axis, sampled by
the camera's rule (``deepforge_ros.contour_sampling.resample_contour``).
"""

from __future__ import annotations

import csv
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout
from deepforge_ros.contour_sampling import resample_contour
from deepforge_ros.dataset.schema import DatasetFormatError
from deepforge_ros.dataset.store import write

FloatArray = npt.NDArray[np.float64]

FIELD_KEYS = ("temperature", "displacement", "equivalent_plastic_strain",
              "recrystallized_fraction", "grain_size")
DEFAULT_FIELDS: dict[str, str] = {key: key for key in FIELD_KEYS}
MANIFEST_COLUMNS = ("series", "oven_temperature_c", "transport_time_s", "upsetting_time_1_s",
                    "upsetting_time_2_s", "upsetting_time_3_s", "wait_time_1_s",
                    "wait_time_2_s", "wait_time_3_s")
OPTIONAL_COLUMNS = ("cycle_index", "time_offset_s")
LENGTH_UNITS = {"m": 1000.0, "mm": 1.0}  # to mm
TEMPERATURE_UNITS = ("C", "K")
_CELL_TYPES = ("quad", "triangle")
_LOCATE_TOLERANCE = 1e-6  # of the billet's size, in the reference configuration


class FEImportError(DatasetFormatError):
    """A series, manifest or option that cannot be imported; the message is one line."""


@dataclass(frozen=True)
class ImportSettings:
    """How to read the export: array names, units, time matching.

    Attributes:
        fields: contract key (``FIELD_KEYS``) -> the export's point-data array name.
        length_unit: of the points and the displacement, ``m`` or ``mm``.
        temperature_unit: ``C`` or ``K``.
        time_tolerance_s: a moment matches a series step this close in time.
    """

    fields: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_FIELDS))
    length_unit: str = "m"
    temperature_unit: str = "C"
    time_tolerance_s: float = 1e-3

    def __post_init__(self) -> None:
        unknown = sorted(set(self.fields) - set(FIELD_KEYS))
        if unknown:
            raise FEImportError(f"unknown field key(s) {', '.join(unknown)} (one of "
                                f"{', '.join(FIELD_KEYS)})")
        object.__setattr__(self, "fields", {**DEFAULT_FIELDS, **self.fields})
        if self.length_unit not in LENGTH_UNITS:
            raise FEImportError(f"length unit {self.length_unit!r} is not one of m, mm")
        if self.temperature_unit not in TEMPERATURE_UNITS:
            raise FEImportError(f"temperature unit {self.temperature_unit!r} is not C or K")
        if not (math.isfinite(self.time_tolerance_s) and self.time_tolerance_s > 0):
            raise FEImportError(f"time tolerance must be > 0 s, got {self.time_tolerance_s}")


@dataclass(frozen=True)
class CycleRecord:
    """One manifest row: the series and the cycle's process parameters."""

    series: Path
    cycle_index: int
    oven_temperature_c: float
    transport_time_s: float
    upsetting_times_s: tuple[float, float, float]
    wait_times_s: tuple[float, float, float]
    time_offset_s: float = 0.0

    def moments_s(self) -> list[float]:
        """Series times of s0 and of the end of waits 1..3."""
        t = self.time_offset_s + self.transport_time_s
        out = [t]
        for up, wait in zip(self.upsetting_times_s, self.wait_times_s, strict=True):
            t += up + wait
            out.append(t)
        return out


def read_manifest(path: Path | str) -> list[CycleRecord]:
    """The cycles of a manifest CSV (``MANIFEST_COLUMNS``, optional ``OPTIONAL_COLUMNS``)."""
    path = Path(path)
    try:
        with path.open(newline="") as handle:
            rows = list(csv.DictReader(handle))
    except OSError as error:
        raise FEImportError(f"cannot read manifest {path}: {error.strerror or error}") from None
    if not rows:
        raise FEImportError(f"{path}: no cycles (a header and one row per cycle)")
    missing = [c for c in MANIFEST_COLUMNS if c not in rows[0]]
    if missing:
        raise FEImportError(f"{path}: missing column(s) {', '.join(missing)}")
    out = []
    for line, row in enumerate(rows, start=2):
        try:
            values = {c: float(row[c]) for c in MANIFEST_COLUMNS[1:]}
            index = int(row.get("cycle_index") or line - 2)
            offset = float(row.get("time_offset_s") or 0.0)
        except ValueError as error:
            raise FEImportError(f"{path}:{line}: {error}") from None
        if not all(math.isfinite(v) for v in (*values.values(), offset)):
            raise FEImportError(f"{path}:{line}: non-finite value")
        out.append(CycleRecord(
            series=(path.parent / row["series"]).resolve(), cycle_index=index,
            oven_temperature_c=values["oven_temperature_c"],
            transport_time_s=values["transport_time_s"],
            upsetting_times_s=tuple(values[f"upsetting_time_{k}_s"] for k in (1, 2, 3)),  # type: ignore[arg-type]
            wait_times_s=tuple(values[f"wait_time_{k}_s"] for k in (1, 2, 3)),  # type: ignore[arg-type]
            time_offset_s=offset))
    return out


def read_collection(path: Path) -> list[tuple[float, Path]]:
    """(time, file) of every dataset of a ParaView ``.pvd`` collection, in time order."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as error:
        raise FEImportError(f"cannot read series {path}: {error}") from None
    steps = []
    for item in root.iter("DataSet"):
        try:
            steps.append((float(item.attrib["timestep"]), path.parent / item.attrib["file"]))
        except (KeyError, ValueError):
            raise FEImportError(f"{path}: a DataSet without a numeric timestep and a file") \
                from None
    if not steps:
        raise FEImportError(f"{path}: no DataSet entries")
    return sorted(steps, key=lambda s: s[0])


@dataclass(frozen=True)
class Moment:
    """One step of a series in the importer's units.

    It holds the current and reference coordinates (mm), the cells (node ids), and the nodal
    fields (temperature C, displacement mm, ...).
    """

    x_mm: FloatArray  # (n, 2)
    ref_mm: FloatArray  # (n, 2)
    cells: list[npt.NDArray[np.intp]]  # (m, 4) quads and/or (m, 3) triangles
    values: dict[str, FloatArray]  # temperature, ux, uy, eqplast, fraction, grain: (n,)


def read_moment(path: Path, settings: ImportSettings) -> Moment:
    """One ``.vtu`` of a series, checked and converted (meshio reads it)."""
    import meshio  # type: ignore[import-untyped]
    import meshio.vtu  # type: ignore[import-untyped]

    where = str(path)
    if not path.is_file():
        raise FEImportError(f"cannot read {where}: no such file")
    try:  # the VTU reader itself: meshio.read prints and exits on a bad file
        mesh = meshio.vtu.read(str(path))
    except (meshio.ReadError, OSError, ValueError, KeyError, IndexError, TypeError,
            ET.ParseError) as error:  # meshio's errors on a bad file are of these kinds
        raise FEImportError(f"cannot read {where}: {type(error).__name__}: {error}") from None
    scale = LENGTH_UNITS[settings.length_unit]
    points = np.asarray(mesh.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 2:
        raise FEImportError(f"{where}: points must be (n, 2) or (n, 3), got {points.shape}")
    data: dict[str, FloatArray] = {}
    for key in FIELD_KEYS:
        name = settings.fields[key]
        if name not in mesh.point_data:
            raise FEImportError(f"{where}: no point data {name!r} ({key}); name it with "
                                f"--field {key}=ARRAY (present: "
                                f"{', '.join(sorted(mesh.point_data)) or 'none'})")
        value = np.asarray(mesh.point_data[name], dtype=np.float64)
        if value.shape[0] != len(points) or not np.isfinite(value).all():
            raise FEImportError(f"{where}: point data {name!r} must be finite, one row per "
                                "point")
        data[key] = value
    disp = data["displacement"]
    if disp.ndim != 2 or disp.shape[1] < 2:
        raise FEImportError(f"{where}: displacement must have 2 or 3 components")
    x_mm = points[:, :2] * scale
    u_mm = disp[:, :2] * scale
    cells = [np.asarray(block.data, dtype=np.intp) for block in mesh.cells
             if block.type in _CELL_TYPES]
    if not cells:
        raise FEImportError(f"{where}: no quad or triangle cells (found "
                            f"{', '.join(b.type for b in mesh.cells) or 'none'})")
    temperature = data["temperature"].reshape(len(points))
    if settings.temperature_unit == "K":
        temperature = temperature - 273.15
    values = {
        "temperature": temperature, "ux": u_mm[:, 0], "uy": u_mm[:, 1],
        "eqplast": data["equivalent_plastic_strain"].reshape(len(points)),
        "fraction": data["recrystallized_fraction"].reshape(len(points)),
        "grain": data["grain_size"].reshape(len(points)),
    }
    return Moment(x_mm=x_mm, ref_mm=x_mm - u_mm, cells=cells, values=values)


def _locate(ref: FloatArray, cells: list[npt.NDArray[np.intp]], targets: FloatArray,
            tol: float, where: str) -> tuple[npt.NDArray[np.intp], FloatArray]:
    """Locate every target point (reference configuration) in a cell of the mesh.

    Returns:
        The nodes of a cell containing each point and their shape-function weights: (t, 4)
        node ids, (t, 4) weights (triangles pad with a zero weight).
    """
    nodes = np.zeros((len(targets), 4), dtype=np.intp)
    weights = np.zeros((len(targets), 4))
    found = np.zeros(len(targets), dtype=bool)
    for block in cells:
        xy = ref[block]  # (m, k, 2)
        lo, hi = xy.min(axis=1) - tol, xy.max(axis=1) + tol
        for t in np.flatnonzero(~found):
            p = targets[t]
            cand = np.flatnonzero(np.all((lo <= p) & (p <= hi), axis=1))
            for c in cand:
                w = (_triangle_weights(xy[c], p) if block.shape[1] == 3
                     else _quad_weights(xy[c], p))
                if w is not None and np.all(w >= -tol):
                    k = block.shape[1]
                    nodes[t, :k], weights[t, :k] = block[c], w
                    found[t] = True
                    break
    if not found.all():
        lost = int(np.flatnonzero(~found)[0])
        raise FEImportError(f"{where}: material point at r = {targets[lost, 0]:.3f} mm, z = "
                            f"{targets[lost, 1]:.3f} mm (reference configuration) lies in no cell;"
                            " is the displacement total, and in the points' unit?")
    return nodes, weights


def _triangle_weights(xy: FloatArray, p: FloatArray) -> FloatArray | None:
    a, b, c = xy
    m = np.array([b - a, c - a]).T
    det = np.linalg.det(m)
    if abs(det) < 1e-300:
        return None
    s, t = np.linalg.solve(m, p - a)
    return np.array([1.0 - s - t, s, t])


def _quad_weights(xy: FloatArray, p: FloatArray) -> FloatArray | None:
    """Bilinear shape functions at p: the inverse isoparametric map by Newton's method."""
    xi = np.zeros(2)
    sx, sy = np.array([-1.0, 1.0, 1.0, -1.0]), np.array([-1.0, -1.0, 1.0, 1.0])
    for _ in range(30):
        n = 0.25 * (1 + sx * xi[0]) * (1 + sy * xi[1])
        dn = np.stack([0.25 * sx * (1 + sy * xi[1]), 0.25 * sy * (1 + sx * xi[0])])  # (2, 4)
        jac = dn @ xy  # (2, 2): d(x, y) / d(xi, eta), transposed
        r = n @ xy - p
        try:
            step = np.linalg.solve(jac.T, r)
        except np.linalg.LinAlgError:
            return None
        xi = xi - step
        if np.max(np.abs(step)) < 1e-13:
            break
    if np.max(np.abs(xi)) > 1.0 + 1e-6:
        return None
    xi = np.clip(xi, -1.0, 1.0)
    return np.asarray(0.25 * (1 + sx * xi[0]) * (1 + sy * xi[1]))


def _boundary_chain(moment: Moment, where: str) -> npt.NDArray[np.intp]:
    """The boundary nodes of the mesh, in the plant's ``surface_polyline`` order.

    The chain runs from the bottom-outer corner material point up the side and across the top
    to the axis.
    """
    edges: dict[tuple[int, int], int] = {}
    for block in moment.cells:
        k = int(block.shape[1])
        for i in range(k):
            first, second = block[:, i], block[:, (i + 1) % k]
            for e in zip(np.minimum(first, second).tolist(), np.maximum(first, second).tolist(),
                         strict=True):
                edges[e] = edges.get(e, 0) + 1
    neighbours: dict[int, list[int]] = {}
    for (n1, n2), count in edges.items():
        if count == 1:
            neighbours.setdefault(n1, []).append(n2)
            neighbours.setdefault(n2, []).append(n1)
    if not neighbours or any(len(v) != 2 for v in neighbours.values()):
        raise FEImportError(f"{where}: the mesh's boundary is not one closed outline")
    ref = moment.ref_mm
    size = float(np.ptp(ref, axis=0).max())
    axis_tol = 1e-6 * size
    boundary = np.array(sorted(neighbours))
    r0, z0 = ref[:, 0].max(), ref[:, 1].min()
    start = int(boundary[np.argmin(np.hypot(ref[boundary, 0] - r0, ref[boundary, 1] - z0))])
    a, b = neighbours[start]
    nxt = a if ref[a, 1] > ref[b, 1] else b  # up the side, away from the bottom face
    chain, prev, cur = [start], start, nxt
    while True:
        chain.append(cur)
        if moment.x_mm[cur, 0] <= axis_tol:
            break
        following = [n for n in neighbours[cur] if n != prev]
        prev, cur = cur, following[0]
        if cur == start:
            raise FEImportError(f"{where}: the outline never reaches the axis (r = 0)")
    return np.asarray(chain, dtype=np.intp)


def _material_grid(moment: Moment) -> FloatArray:
    """The 21 x 11 material nodes' reference positions (mm): a uniform grid of the billet."""
    ref = moment.ref_mm
    r = np.linspace(0.0, ref[:, 0].max(), layout.N_COLS)
    z = np.linspace(ref[:, 1].min(), ref[:, 1].max(), layout.N_ROWS)
    rr, zz = np.meshgrid(r, z)
    return np.stack([rr.ravel(), zz.ravel()], axis=1)


def sample_moment(moment: Moment, where: str) -> tuple[FloatArray, FloatArray]:
    """The (6, 21, 11) state at the material nodes and the 32-point observed contour."""
    grid = _material_grid(moment)
    size = float(np.ptp(moment.ref_mm, axis=0).max())
    nodes, w = _locate(moment.ref_mm, moment.cells, grid, _LOCATE_TOLERANCE * size, where)
    v = moment.values

    def at(name: str) -> FloatArray:
        return np.sum(v[name][nodes] * w, axis=1).reshape(layout.N_ROWS, layout.N_COLS)

    state = np.empty(layout.STATE_SHAPE)
    state[layout.TEMPERATURE] = at("temperature")
    state[layout.UX] = at("ux")
    state[layout.UY] = at("uy")
    state[layout.EQPLAST] = at("eqplast")
    state[layout.RECRYSTALLIZED_FRACTION] = at("fraction")
    state[layout.GRAIN_SIZE] = at("grain")
    chain = _boundary_chain(moment, where)
    x = moment.x_mm[chain]
    try:
        observed = resample_contour(x[:, 0], x[:, 1], v["temperature"][chain])[2]
    except ValueError as error:
        raise FEImportError(f"{where}: surface outline: {error}") from None
    return state, observed


def import_cycle(record: CycleRecord, settings: ImportSettings) -> dict[str, Any]:
    """One cycle's contract rows: contours (4, 32), observed contours (4, 32), states (3, ...)."""
    steps = read_collection(record.series)
    times = np.array([t for t, _ in steps])
    contours, observed, states = [], [], []
    for k, moment_s in enumerate(record.moments_s()):
        i = int(np.argmin(np.abs(times - moment_s)))
        if abs(times[i] - moment_s) > settings.time_tolerance_s:
            name = "s0 (end of transport)" if k == 0 else f"the end of wait {k}"
            raise FEImportError(f"{record.series}: no step at t = {moment_s:.4f} s ({name}); "
                                f"the series has {times.min():.4f}..{times.max():.4f} s (set "
                                "time_offset_s in the manifest if its time 0 is not the oven "
                                "exit)")
        state, contour = sample_moment(read_moment(steps[i][1], settings), str(steps[i][1]))
        contours.append(layout.contour_of(state[layout.TEMPERATURE]))
        observed.append(contour)
        if k > 0:
            states.append(state)
    return {"contours_c": np.array(contours), "observed_contours_c": np.array(observed),
            "states": np.array(states)}


def import_series(manifest: Path | str, output: Path | str,
                  settings: ImportSettings | None = None,
                  cycles: Sequence[CycleRecord] | None = None) -> dict[str, Any]:
    """Import every cycle of a manifest into one dataset file (the contract's format).

    Returns:
        The metadata written.

    Raises:
        FEImportError: a manifest, series or step that cannot be imported (one line).
    """
    settings = settings or ImportSettings()
    records = list(cycles) if cycles is not None else read_manifest(manifest)
    rows = [import_cycle(record, settings) for record in records]
    arrays = {
        "cycle_index": np.array([r.cycle_index for r in records], dtype=np.int64),
        "oven_temperature_c": np.array([r.oven_temperature_c for r in records]),
        "transport_time_s": np.array([r.transport_time_s for r in records]),
        "upsetting_times_s": np.array([r.upsetting_times_s for r in records]),
        "wait_times_s": np.array([r.wait_times_s for r in records]),
        **{key: np.stack([row[key] for row in rows]) for key in rows[0]},
    }
    meta = {"producer": "vtu-import", "manifest": str(manifest), "n_cycles": len(records),
            "import_settings": {"fields": settings.fields, "length_unit": settings.length_unit,
                                "temperature_unit": settings.temperature_unit,
                                "time_tolerance_s": settings.time_tolerance_s}}
    return write(output, arrays, meta)


__all__ = ["FIELD_KEYS", "MANIFEST_COLUMNS", "CycleRecord", "FEImportError", "ImportSettings",
           "import_series", "read_manifest"]
