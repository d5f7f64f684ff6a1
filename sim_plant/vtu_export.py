"""The plant's cycles as an FE export: VTU time series, the layout ``deepforge import`` reads.

Per cycle a ParaView collection ``cycle_NNNNN.pvd`` with four ``.vtu`` steps of the whole FE
mesh of the half-section (x = r, y = z, z = 0, in m; Q4 cells): s0 after the transport and the
end of each wait, at times from the oven exit. Point data: ``temperature`` (C),
``displacement`` (m, total since the billet left the oven, 3 components),
``equivalent_plastic_strain``, ``recrystallized_fraction``, ``grain_size`` (um), recovered at
the nodes exactly as the plant's own 21 x 11 states are. A ``cycles.csv`` manifest names each
series with its process parameters (docs/fe_import.md). This is what a user's FE tool is asked
to write, and the round trip export -> import gives the plant's dataset back.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from deepforge_ros import layout
from sim_plant.process import CycleResult, Plant, PlantState, Strategy

MANIFEST_NAME = "cycles.csv"


def _fields(plant: Plant, state: PlantState) -> dict[str, np.ndarray]:
    coords, ms = state.coords, state.micro
    disp = coords - plant.mesh.coords0
    return {
        "temperature": state.temperature_c.copy(),
        "displacement": np.column_stack([disp, np.zeros(len(disp))]),
        "equivalent_plastic_strain": plant._nodal(coords, state.strain_gp),
        "recrystallized_fraction": plant._nodal(coords, ms.recrystallized_fraction),
        "grain_size": plant._nodal(coords, ms.grain_size_um),
    }


def _write_step(path: Path, plant: Plant, state: PlantState) -> None:
    import meshio  # type: ignore[import-untyped]

    points = np.column_stack([state.coords, np.zeros(len(state.coords))])
    mesh = meshio.Mesh(points, [("quad", plant.mesh.elements)],
                       point_data=_fields(plant, state))
    meshio.write(path, mesh, file_format="vtu", binary=True, compression=None)


def _write_collection(path: Path, steps: Sequence[tuple[float, str]]) -> None:
    entries = "\n".join(f'    <DataSet timestep="{t!r}" group="" part="0" file="{name}"/>'
                        for t, name in steps)
    path.write_text('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
                    f"  <Collection>\n{entries}\n  </Collection>\n</VTKFile>\n")


def export_cycles(directory: Path | str, strategies: Sequence[Strategy],
                  plant: Plant | None = None,
                  cycle_index: Sequence[int] | None = None) -> list[CycleResult]:
    """Simulate the cycles and write them as VTU series plus the manifest.

    Returns:
        The plant's results: the same cycles as ``Plant.simulate`` gives, bit for bit.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    plant = plant or Plant()
    ids = list(cycle_index) if cycle_index is not None else list(range(len(strategies)))
    results, rows = [], []
    for index, strategy in zip(ids, strategies, strict=True):
        strategy.validate()
        name = f"cycle_{index:05d}"
        (directory / name).mkdir(exist_ok=True)
        time_s = strategy.transport_time_s
        state = plant.start(strategy.oven_temperature_c, strategy.transport_time_s)
        steps = [(time_s, f"{name}/s0.vtu")]
        _write_step(directory / steps[0][1], plant, state)
        for k in range(layout.N_STROKES):
            plant.stroke(state, strategy.upsetting_times_s[k])
            plant.wait(state, strategy.wait_times_s[k])
            time_s += strategy.upsetting_times_s[k] + strategy.wait_times_s[k]
            steps.append((time_s, f"{name}/wait{k + 1}.vtu"))
            _write_step(directory / steps[-1][1], plant, state)
        _write_collection(directory / f"{name}.pvd", steps)
        results.append(plant.finish(state, strategy))
        rows.append([f"{name}.pvd", index, repr(strategy.oven_temperature_c),
                     repr(strategy.transport_time_s),
                     *(repr(t) for t in strategy.upsetting_times_s),
                     *(repr(t) for t in strategy.wait_times_s)])
    with (directory / MANIFEST_NAME).open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["series", "cycle_index", "oven_temperature_c", "transport_time_s",
                         "upsetting_time_1_s", "upsetting_time_2_s", "upsetting_time_3_s",
                         "wait_time_1_s", "wait_time_2_s", "wait_time_3_s"])
        writer.writerows(rows)
    return results


def dataset_arrays(results: Sequence[CycleResult],
                   cycle_index: Sequence[int] | None = None) -> dict[str, Any]:
    """The contract's arrays (``deepforge_ros.dataset``) of plant results.

    They are what the plant's dataset generation stores.
    """
    ids = list(cycle_index) if cycle_index is not None else list(range(len(results)))
    s = [r.strategy for r in results]
    return {
        "cycle_index": np.array(ids, dtype=np.int64),
        "oven_temperature_c": np.array([x.oven_temperature_c for x in s]),
        "transport_time_s": np.array([x.transport_time_s for x in s]),
        "upsetting_times_s": np.array([x.upsetting_times_s for x in s]),
        "wait_times_s": np.array([x.wait_times_s for x in s]),
        "contours_c": np.array([r.contours_c for r in results], dtype=np.float32),
        "observed_contours_c": np.array([r.observed_contours_c for r in results],
                                        dtype=np.float32),
        "states": np.array([r.states for r in results], dtype=np.float32),
        "below_ar3": np.array([r.below_ar3 for r in results]),
        "die_force_kn": np.array([r.die_force_kn for r in results], dtype=np.float32),
    }


__all__ = ["MANIFEST_NAME", "dataset_arrays", "export_cycles"]
