"""Training data for the soft sensor: many plant cycles over the Table 1 parameter space.

Strategies are a Latin-hypercube design (scipy.stats.qmc, seeded), so a dataset is fully
determined by (seed, number of cycles, material, plant settings, plant variation, code). The
plant variation (``sim_plant.variation``) is the nominal plant, one fixed press (a variant test
set), or ``"training"``: every cycle on its own press, the uncertain plant parameters drawn
from their training ranges in the same Latin hypercube as the strategy; each cycle records
what it drew in ``plant_parameters``. Cycles run in chunks of
``CHUNK_SIZE``, one Dask task each (``deepforge_ros.parallel``: a local cluster of worker
processes, or a running one); a chunk is a pure function of its cycles' strategies (taken from
the whole run's design by index), so the data are bit-identical whatever the number of workers
and their order. Every finished chunk is written at once to ``<output>.parts/``, so an
interrupted run resumes without redoing finished cycles; a task lost with its worker is re-run.
The result is one compressed ``.npz``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.stats import qmc

from deepforge_ros import dataset as contract
from deepforge_ros import layout
from deepforge_ros.dataset import Dataset, load
from sim_plant.dies import DieState
from sim_plant.material import DEFAULT_MATERIAL, Material
from sim_plant.mechanics import MechanicsConvergenceError
from sim_plant.process import Plant, PlantSettings, Strategy
from sim_plant.variation import TRAINING_RANGES, PlantVariation, sample_variations

FloatArray = npt.NDArray[np.float64]
FORMAT_VERSION = contract.FORMAT_VERSION  # the file format: deepforge_ros.dataset
CHUNK_SIZE = 10
# Per-cycle arrays of a chunk file (merged in cycle order into the dataset).
ARRAYS = ("cycle_index", "contours_c", "observed_contours_c", "states", "below_ar3",
          "die_force_kn", "die_thermocouple_c", "plant_parameters", "seconds")
Variation = PlantVariation | Literal["training"] | None
"""None: the nominal plant; a ``PlantVariation``: that press for every cycle; "training": a
press per cycle drawn over ``variation.TRAINING_RANGES``."""
# Order of the Latin-hypercube dimensions, with their ranges.
DIMENSIONS: tuple[layout.ParameterRange, ...] = (
    layout.OVEN_TEMPERATURE_C,
    layout.TRANSPORT_TIME_S,
    *(layout.UPSETTING_TIME_S,) * layout.N_STROKES,
    *(layout.WAIT_TIME_S,) * layout.N_STROKES,
)


def _design(n_cycles: int, seed: int, extra: int = 0) -> FloatArray:
    if n_cycles < 1:
        raise ValueError(f"n_cycles must be >= 1, got {n_cycles}")
    return qmc.LatinHypercube(d=len(DIMENSIONS) + extra,
                              seed=np.random.default_rng(seed)).random(n_cycles)


def sample_strategies(n_cycles: int, seed: int) -> list[Strategy]:
    """A Latin-hypercube design of n strategies over Table 1 (deterministic per seed and n)."""
    return _strategies(_design(n_cycles, seed))


def sample_design(n_cycles: int, seed: int, variation: Variation = None
                  ) -> tuple[list[Strategy], list[PlantVariation] | None]:
    """The strategies of a dataset and, for ``"training"``, each cycle's press.

    The nominal and fixed-press designs are ``sample_strategies``'; the training design is one
    Latin hypercube over the strategy and the uncertain plant parameters together, so the
    presses are spread evenly across every strategy dimension too.
    """
    if variation != "training":
        return sample_strategies(n_cycles, seed), None
    unit = _design(n_cycles, seed, extra=len(TRAINING_RANGES))
    return (_strategies(unit[:, :len(DIMENSIONS)]),
            sample_variations(unit[:, len(DIMENSIONS):]))


def _strategies(unit: FloatArray) -> list[Strategy]:
    low = np.array([d.low for d in DIMENSIONS])
    high = np.array([d.high for d in DIMENSIONS])
    x = low + unit * (high - low)
    n = layout.N_STROKES
    return [Strategy(float(row[0]), float(row[1]), tuple(row[2:2 + n]), tuple(row[2 + n:]))
            for row in x]


def code_version() -> str:
    """The installed deepforge_ros version, or "unknown"."""
    try:
        return version("deepforge_ros")
    except PackageNotFoundError:
        return "unknown"


@dataclass(frozen=True)
class DatasetSpec:
    """What identifies a dataset; stored in its metadata and in the resume manifest."""

    n_cycles: int
    seed: int
    material: Material
    settings: PlantSettings
    variation: Variation = None

    def metadata(self) -> dict[str, Any]:
        """JSON-ready: format version, design, material, plant settings, variation, code."""
        extra: dict[str, Any] = {}
        if self.variation == "training":
            extra["plant_variation"] = {
                "kind": "training", "sampler": "the same Latin hypercube as the strategy",
                "ranges": [asdict(p) for p in TRAINING_RANGES]}
        elif isinstance(self.variation, PlantVariation):
            extra["plant_variation"] = {"kind": "fixed", "press": asdict(self.variation)}
        return {
            "format_version": FORMAT_VERSION,
            "n_cycles": self.n_cycles,
            "seed": self.seed,
            "sampler": "scipy.stats.qmc.LatinHypercube over Table 1",
            "dimensions": [d.name for d in DIMENSIONS],
            "material_preset": self.material.name,
            "material": asdict(self.material),
            "plant_settings": asdict(self.settings),
            "code_version": code_version(),
            "channels": list(layout.CHANNELS),
            **extra,
        }

    def fingerprint(self) -> str:
        """16 hex digits of the SHA-256 of the metadata without the code version.

        A resumed run accepts only parts with the same fingerprint.
        """
        blob = json.dumps({k: v for k, v in self.metadata().items() if k != "code_version"},
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _chunk_plant(settings: PlantSettings, material: Material) -> Plant:
    """The worker process's plant for these settings (built once, reused by its chunks)."""
    from deepforge_ros.parallel import worker_cached

    return worker_cached(("dataset-plant", settings, material),
                         lambda: Plant(settings, material))


def press_plant(press: PlantVariation, settings: PlantSettings, material: Material
                ) -> tuple[Plant, DieState | None]:
    """The plant of one press and its dies at oven exit.

    The dies blend the nominal plant's steady production (``settings`` and ``material``,
    cached per worker) with their preheat by the press's die-state weight.
    """
    diameter, height = press.geometry()
    plant = Plant(replace(settings, diameter_mm=diameter, height_mm=height),
                  press.material(material))
    if plant.dies is None:
        return plant, None
    production = _chunk_plant(settings, material).production_dies()
    return plant, press.dies(production, material.die.preheat_c)


def run_chunk(items: list[tuple[int, Strategy]], settings: PlantSettings,
              material: Material,
              presses: list[PlantVariation | None] | None = None) -> dict[str, Any]:
    """Simulate one chunk of cycles (a Dask task).

    Deterministic: a function of its arguments only. ``presses`` gives each cycle's press
    (None or absent: the nominal plant); the camera-side contours are what a camera set to the
    press's assumed emissivity reads.

    Returns:
        The rows of its chunk file, and the cycles that failed with why.
    """
    rows: dict[str, list[Any]] = {k: [] for k in ARRAYS}
    failed = []
    for j, (index, strategy) in enumerate(items):
        press = presses[j] if presses is not None else None
        clock = time.perf_counter()
        try:
            if press is None:
                result = _chunk_plant(settings, material).simulate(strategy)
                observed = result.observed_contours_c
            else:
                plant, dies = press_plant(press, settings, material)
                result = plant.simulate(strategy, dies=dies)
                observed = press.camera_reading_c(result.observed_contours_c)
        except (MechanicsConvergenceError, ValueError, FloatingPointError) as error:
            failed.append({"cycle_index": index, "error": f"{type(error).__name__}: {error}"})
            continue
        rows["cycle_index"].append(index)
        rows["contours_c"].append(result.contours_c.astype(np.float32))
        rows["observed_contours_c"].append(np.asarray(observed, dtype=np.float32))
        rows["states"].append(result.states.astype(np.float32))
        rows["below_ar3"].append(result.below_ar3)
        rows["die_force_kn"].append(result.die_force_kn.astype(np.float32))
        if len(result.die_thermocouple_c):  # conducting dies
            rows["die_thermocouple_c"].append(
                np.asarray(result.die_thermocouple_c, dtype=np.float32))
        if press is not None:
            rows["plant_parameters"].append(press.vector())
        rows["seconds"].append(time.perf_counter() - clock)
    return {"rows": rows, "failed": failed}


def _chunks(strategies: list[Strategy], size: int
            ) -> Iterator[tuple[int, list[tuple[int, Strategy]]]]:
    for chunk in range(math.ceil(len(strategies) / size)):
        start = chunk * size
        yield chunk, list(enumerate(strategies[start:start + size], start=start))


def _write_npz(path: Path, **arrays: Any) -> None:
    """Atomic: a killed run never leaves a half-written file under the final name."""
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def chunk_path(parts: Path, chunk: int) -> Path:
    """Where a finished chunk is kept until the merge."""
    return parts / f"chunk_{chunk:05d}.npz"


def generate(
    output: Path | str,
    n_cycles: int,
    seed: int,
    workers: int = 2,
    material: Material = DEFAULT_MATERIAL,
    settings: PlantSettings | None = None,
    variation: Variation = None,
    progress: bool = True,
    keep_parts: bool = False,
    scheduler: str | None = None,
    client: Any = None,
    chunk_size: int = CHUNK_SIZE,
) -> dict[str, Any]:
    """Make (or resume) a dataset; return its metadata with run statistics.

    Args:
        output: the ``.npz`` to write; finished chunks are kept in ``<output>.parts/``.
        n_cycles: cycles in the Latin-hypercube design.
        seed: seed of the design.
        workers: worker processes of the local Dask cluster.
        material: the plant's material.
        settings: the plant's geometry and numerics (default ``PlantSettings()``).
        variation: the press(es): None the nominal plant, a ``PlantVariation`` one fixed
            press, ``"training"`` a press per cycle over the training ranges.
        progress: a progress bar (cycles).
        keep_parts: keep the chunk files after the merge.
        scheduler: a running Dask scheduler (``tcp://HOST:8786``) instead of a local cluster.
        client: an existing ``dask.distributed.Client`` to use (then ``workers`` and
            ``scheduler`` are ignored).
        chunk_size: cycles per task and chunk file (the data do not depend on it; a resumed
            run must use the one its parts were made with).

    Raises:
        ValueError: ``<output>.parts/`` holds parts of another dataset or another chunk size.
        deepforge_ros.parallel.ClusterError: the cluster cannot be started or reached.
    """
    from deepforge_ros.parallel import Task, cluster, run_tasks

    output = Path(output)
    spec = DatasetSpec(n_cycles, seed, material, settings or PlantSettings(), variation)
    parts = output.with_name(output.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    manifest_path = parts / "manifest.json"
    fingerprint = spec.fingerprint()
    if manifest_path.exists():
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("fingerprint") != fingerprint:
            raise ValueError(
                f"{parts} holds parts of another dataset (fingerprint "
                f"{manifest.get('fingerprint')} != {fingerprint}); remove it or change --output")
        if manifest.get("chunk_size", CHUNK_SIZE) != chunk_size:
            raise ValueError(f"{parts} holds chunks of {manifest.get('chunk_size', CHUNK_SIZE)}"
                             f" cycles, not {chunk_size}; resume with the same chunk size")
    else:
        manifest_path.write_text(json.dumps({"fingerprint": fingerprint, "chunk_size": chunk_size,
                                             **spec.metadata()}, indent=1, default=str))
    strategies, drawn = sample_design(n_cycles, seed, variation)

    def presses(items: list[tuple[int, Strategy]]) -> list[PlantVariation | None] | None:
        if drawn is not None:
            return [drawn[i] for i, _ in items]
        if isinstance(variation, PlantVariation):
            return [variation] * len(items)
        return None

    todo = [Task(f"dataset-{fingerprint}-chunk-{chunk:05d}", run_chunk,
                 (items, spec.settings, spec.material, presses(items)), weight=len(items))
            for chunk, items in _chunks(strategies, chunk_size)
            if not chunk_path(parts, chunk).exists()]
    done_cycles = n_cycles - sum(t.weight for t in todo)
    clock = time.perf_counter()

    def keep(task: Task, result: dict[str, Any]) -> None:
        chunk = int(task.key.rsplit("-", 1)[1])
        _write_npz(chunk_path(parts, chunk), failed=np.array(json.dumps(result["failed"])),
                   **{k: np.array(v) for k, v in result["rows"].items()})

    if todo:
        if client is not None:
            run_tasks(client, todo, keep, progress=progress, desc="dataset", unit="cycle",
                      total=n_cycles, initial=done_cycles)
        else:
            with cluster(workers, scheduler) as own:
                run_tasks(own, todo, keep, progress=progress, desc="dataset", unit="cycle",
                          total=n_cycles, initial=done_cycles)
    meta = _merge(output, parts, strategies, spec)
    meta["wall_time_s"] = time.perf_counter() - clock
    meta["cycles_computed_now"] = n_cycles - done_cycles
    if not keep_parts:
        for path in parts.iterdir():
            path.unlink()
        parts.rmdir()
    return meta


def _merge(output: Path, parts: Path, strategies: list[Strategy],
           spec: DatasetSpec) -> dict[str, Any]:
    arrays: dict[str, list[Any]] = {}
    failed: list[dict[str, Any]] = []
    for path in sorted(parts.glob("chunk_*.npz")):
        with np.load(path) as data:
            failed += json.loads(str(data["failed"]))
            if len(data["cycle_index"]) == 0:
                continue
            for key in ARRAYS:
                if key in data.files and len(data[key]) == len(data["cycle_index"]):
                    arrays.setdefault(key, []).append(data[key])
    n = sum(len(c) for c in arrays["cycle_index"])
    # An extra the plant did not produce (isothermal dies, the nominal plant) is left out.
    merged = {k: np.concatenate(v) for k, v in arrays.items()
              if sum(len(c) for c in v) == n}
    index = merged["cycle_index"]
    chosen = [strategies[i] for i in index]
    meta = spec.metadata()
    meta["failed_cycles"] = failed
    meta["n_valid"] = len(index)
    meta["seconds_per_cycle_median"] = float(np.median(merged.pop("seconds")))
    return contract.write(output, {
        "oven_temperature_c": np.array([s.oven_temperature_c for s in chosen]),
        "transport_time_s": np.array([s.transport_time_s for s in chosen]),
        "upsetting_times_s": np.array([s.upsetting_times_s for s in chosen]),
        "wait_times_s": np.array([s.wait_times_s for s in chosen]),
        **merged,
    }, dict(meta, producer="sim_plant"))


__all__ = ["Dataset", "DatasetSpec", "generate", "load", "sample_strategies"]
