"""Dataset throughput on Dask distributed (deepforge_ros.parallel) with 1 and 2 local workers,
against the forked ``multiprocessing.Pool`` it replaced at the same worker count, and the
per-task overhead of both (empty tasks), from which the growth with more workers is estimated.
Writes benchmarks/results/distributed.json.

The old pool path is reproduced here (and only here) as it was: a fork-context Pool whose
initializer builds one plant per worker (and, unlike the old one, resets SIGINT/SIGTERM),
``imap_unordered`` over the same chunks, each chunk written as it arrives. Both paths run the
same chunk function and merge, timed from the cluster's or pool's start to the merged file,
and after the start (the throughput a long run sees: the cluster's start, spawned workers
importing their modules, is paid once per run; its share of the paper's 2000-cycle dataset is
recorded too). The variants alternate within each repetition so that drifting load from other
users of the machine hits all of them alike.

Run: `source env.sh && python -m benchmarks.bench_distributed [--cycles 40] [--repeats 2]`.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import signal
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.machine import describe
from deepforge_ros.parallel import Task, cluster, run_tasks
from sim_plant import dataset as ds
from sim_plant.process import PlantSettings

RESULTS = Path(__file__).with_name("results") / "distributed.json"
PLANT_RESULTS = Path(__file__).with_name("results") / "plant.json"  # one cycle, unloaded core
SEED = 20261217
TARGET_OVERHEAD = 0.10  # Dask within 10 % of the pool's throughput at the same worker count
SCALING_WORKERS = (1, 2, 4, 8, 16, 32, 64, 128)
PAPER_DATASET_CYCLES = 2000


def _noop(i: int) -> int:
    return i


def _pool_generate(output: Path, n_cycles: int, workers: int,
                   settings: PlantSettings) -> dict[str, float]:
    """The former generate(): a forked pool (timings of its start and its whole run)."""
    clock = time.perf_counter()
    spec = ds.DatasetSpec(n_cycles, SEED, ds.DEFAULT_MATERIAL, settings)
    parts = output.with_name(output.name + ".parts")
    parts.mkdir(parents=True)
    strategies = ds.sample_strategies(n_cycles, SEED)
    jobs = list(ds._chunks(strategies, ds.CHUNK_SIZE))
    with mp.get_context("fork").Pool(workers, initializer=_pool_init,
                                      initargs=(settings, spec.material)) as pool:
        ready = time.perf_counter()
        for chunk, result in pool.imap_unordered(_pool_chunk, jobs):
            ds._write_npz(ds.chunk_path(parts, chunk),
                          failed=np.array(json.dumps(result["failed"])),
                          **{k: np.array(v) for k, v in result["rows"].items()})
    meta = ds._merge(output, parts, strategies, spec)
    return {"start_s": ready - clock, "wall_s": time.perf_counter() - clock,
            "cycle_s_median": meta["seconds_per_cycle_median"]}


_pool_settings: Any = None


def _default_signals() -> None:
    """A forked worker ends on SIGINT/SIGTERM whatever handlers its parent had (the pool's
    hang: a worker that inherited rclpy's handler ignored Pool.terminate())."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _pool_init(settings: PlantSettings, material: Any) -> None:
    global _pool_settings  # the old initializer: one plant per worker, built at its start
    _default_signals()
    _pool_settings = (settings, material)
    ds._chunk_plant(settings, material)


def _pool_chunk(job: tuple[int, list[Any]]) -> tuple[int, dict[str, Any]]:
    chunk, items = job
    return chunk, ds.run_chunk(items, *_pool_settings)


def _dask_generate(output: Path, n_cycles: int, workers: int,
                   settings: PlantSettings) -> dict[str, float]:
    clock = time.perf_counter()
    with cluster(workers) as client:
        ready = time.perf_counter()
        meta = ds.generate(output, n_cycles, SEED, settings=settings, progress=False,
                           client=client)
        wall = time.perf_counter() - clock
    return {"start_s": ready - clock, "wall_s": wall,
            "cycle_s_median": meta["seconds_per_cycle_median"]}


def per_task_overhead(workers: int, n_tasks: int) -> dict[str, float]:
    """Seconds per empty task, through the same submission and completion loop as the real
    work (Dask) and through the old pool's imap_unordered."""
    with cluster(workers) as client:
        run_tasks(client, [Task(f"warm-{i}", _noop, (i,)) for i in range(workers * 4)],
                  lambda t, r: None)
        clock = time.perf_counter()
        run_tasks(client, [Task(f"noop-{i}", _noop, (i,)) for i in range(n_tasks)],
                  lambda t, r: None)
        dask_s = (time.perf_counter() - clock) / n_tasks
        clock = time.perf_counter()
        client.submit(_noop, 0, key="round-trip", pure=False).result()
        round_trip_s = time.perf_counter() - clock
    with mp.get_context("fork").Pool(workers, initializer=_default_signals) as pool:
        list(pool.imap_unordered(_noop, range(workers * 4)))
        clock = time.perf_counter()
        list(pool.imap_unordered(_noop, range(n_tasks)))
        pool_s = (time.perf_counter() - clock) / n_tasks
    return {"tasks": n_tasks, "dask_s_per_task": dask_s, "dask_round_trip_s": round_trip_s,
            "pool_s_per_task": pool_s}


def scaling_estimate(chunk_s: float, overhead_s: float, start_s: float, n_cycles: int,
                     chunk_size: int = ds.CHUNK_SIZE) -> dict[str, Any]:
    """Cycles/s with W workers, from the measured task size and overheads:

    each worker computes its chunks one after the other, each costing ``chunk_s`` plus the
    per-task overhead; the scheduler serializes the overhead of all tasks, so it caps the rate
    at 1 / overhead_s tasks/s; a run of n cycles in C chunks takes ceil(C / W) rounds plus the
    cluster's start.
    """
    chunks = -(-n_cycles // chunk_size)
    rows = []
    for w in SCALING_WORKERS:
        rate_tasks = min(w / (chunk_s + overhead_s), 1.0 / overhead_s)
        rounds = -(-chunks // w)
        wall = start_s + max(rounds * (chunk_s + overhead_s), chunks * overhead_s)
        rows.append({"workers": w, "steady_cycles_per_s": rate_tasks * chunk_size,
                     f"dataset_{n_cycles}_wall_s": wall,
                     f"dataset_{n_cycles}_cycles_per_s": n_cycles / wall,
                     "efficiency": n_cycles / wall / (w * chunk_size / chunk_s)})
    return {"model": "W / (chunk_s + overhead_s) tasks/s, at most 1 / overhead_s; "
                     "a run: start_s + ceil(chunks / W) * (chunk_s + overhead_s)",
            "chunk_size": chunk_size, "chunk_s": chunk_s, "overhead_s": overhead_s,
            "start_s": start_s,
            "scheduler_cap_workers": chunk_s / overhead_s, "rows": rows}


def dedicated_estimates(overhead_s: float, start_s: float) -> dict[str, Any]:
    """The estimate on dedicated cores (the plant benchmark's cycle time, not this loaded
    machine's), for the default chunks of 10 cycles and for chunks of 2."""
    if not PLANT_RESULTS.exists():
        return {}
    cycle_s = json.loads(PLANT_RESULTS.read_text())["cycle"]["median_s"]
    return {f"scaling_estimate_dedicated_cores_chunk_{size}": scaling_estimate(
        cycle_s * size, overhead_s, start_s, PAPER_DATASET_CYCLES, chunk_size=size)
        for size in (ds.CHUNK_SIZE, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cycles", type=int, default=40, help="cycles per run (default 40)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--noop-tasks", type=int, default=500)
    args = parser.parse_args()
    settings = PlantSettings()
    machine = describe(uses_model=False)
    runs: dict[str, list[dict[str, float]]] = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench_distributed_"))
    try:
        for rep in range(args.repeats):
            for workers in (1, 2):
                for name, produce in (("dask", _dask_generate), ("pool", _pool_generate)):
                    out = tmp / f"{name}_{workers}_{rep}.npz"
                    timing = produce(out, args.cycles, workers, settings)
                    timing["load_average_1min"] = os.getloadavg()[0]
                    runs.setdefault(f"{name}_{workers}", []).append(timing)
                    print(f"{name} {workers} worker(s): {timing['wall_s']:.1f} s "
                          f"(start {timing['start_s']:.2f} s)", flush=True)
        reference = ds.load(tmp / "pool_1_0.npz")
        identical = all(
            ds.load(path).states.tobytes() == reference.states.tobytes()
            for path in tmp.glob("*.npz") if not path.name.endswith(".tmp.npz"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    summary: dict[str, Any] = {}
    for key, timings in runs.items():
        wall = statistics.median(t["wall_s"] for t in timings)
        work = statistics.median(t["wall_s"] - t["start_s"] for t in timings)
        summary[key] = {"wall_s": [t["wall_s"] for t in timings], "median_wall_s": wall,
                        "start_s": statistics.median(t["start_s"] for t in timings),
                        "cycles_per_s": args.cycles / wall,
                        "cycles_per_s_after_start": args.cycles / work,
                        # inside the tasks: the worker process's own speed, whatever the load
                        "cycle_s_in_task": [t["cycle_s_median"] for t in timings],
                        "load_average_1min": [round(t["load_average_1min"], 2)
                                              for t in timings]}

    def loss(w: int, rate: str) -> float:  # > 0: Dask slower than the pool
        return float(summary[f"pool_{w}"][rate] / summary[f"dask_{w}"][rate] - 1)

    overhead = {f"dask_vs_pool_{w}_workers": loss(w, "cycles_per_s_after_start") for w in (1, 2)}
    overhead_with_start = {f"dask_vs_pool_{w}_workers": loss(w, "cycles_per_s") for w in (1, 2)}
    in_task = {f"dask_vs_pool_{w}_workers": float(
        statistics.median(summary[f"dask_{w}"]["cycle_s_in_task"])
        / statistics.median(summary[f"pool_{w}"]["cycle_s_in_task"]) - 1) for w in (1, 2)}
    # The cluster's start (spawned workers import their modules; the forked pool's inherit
    # them) is paid once per run: its share of the paper's 2000-cycle dataset on 2 workers.
    extra_start = summary["dask_2"]["start_s"] - summary["pool_2"]["start_s"]
    start_share = extra_start / (PAPER_DATASET_CYCLES
                                 / summary["pool_2"]["cycles_per_s_after_start"])
    tasks = per_task_overhead(2, args.noop_tasks)
    one = summary["dask_1"]
    chunk_s = (one["median_wall_s"] - one["start_s"]) / -(-args.cycles // ds.CHUNK_SIZE)
    record = {
        "machine": machine,
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        "note": "2-core machine, possibly shared with other jobs: the load average is recorded "
                "per run; 2 workers cannot show more than 2 cores' worth",
        "cycles_per_run": args.cycles, "chunk_size": ds.CHUNK_SIZE, "refine": settings.refine,
        "repeats": args.repeats, "runs": summary,
        "throughput_loss_vs_pool": overhead,
        "throughput_loss_vs_pool_including_start": overhead_with_start,
        "cycle_time_in_task_vs_pool": in_task,
        "extra_start_s_2_workers": extra_start,
        "extra_start_share_of_2000_cycle_dataset": start_share,
        "target_loss": TARGET_OVERHEAD,
        "within_target": all(v <= TARGET_OVERHEAD for v in overhead.values())
        and start_share <= TARGET_OVERHEAD,
        "bit_identical_all_runs": identical,
        "per_task_overhead": tasks,
        "scaling_estimate": scaling_estimate(chunk_s, tasks["dask_s_per_task"],
                                             one["start_s"], PAPER_DATASET_CYCLES),
    }
    record.update(dedicated_estimates(tasks["dask_s_per_task"], one["start_s"]))
    RESULTS.write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps({"runs": {k: round(v["cycles_per_s"], 3) for k, v in summary.items()},
                      "loss_vs_pool": overhead, "with_start": overhead_with_start,
                      "in_task": in_task,
                      "start_share_2000": start_share, "per_task": tasks,
                      "identical": identical}, indent=1))


if __name__ == "__main__":
    main()
