"""Plant speed: time per cycle on one core (median of repeated cycles) and dataset throughput
with parallel workers. Writes benchmarks/results/plant.json.

Run: `source env.sh && python -m benchmarks.bench_plant [--cycles 10] [--dataset-cycles 20]`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.machine import describe
from sim_plant.dataset import generate, sample_strategies
from sim_plant.process import Plant, PlantSettings

RESULTS = Path(__file__).with_name("results") / "plant.json"
TARGET_S_PER_CYCLE = 1.0  # issue target, one core
PAPER_S_PER_STROKE = 20.0  # Abaqus/Standard + MATLAB, i9-10900K (paper)


def time_cycles(n: int, refine: int) -> dict[str, Any]:
    """Median time of ``n`` cycles, this process pinned to one core (restored afterwards)."""
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cores)})
    try:
        out = _time_cycles(n, refine)
    finally:
        os.sched_setaffinity(0, cores)
    out["pinned_to_one_core"] = True
    return out


def _time_cycles(n: int, refine: int) -> dict[str, Any]:
    plant = Plant(PlantSettings(refine=refine))
    strategies = sample_strategies(n, seed=12345)
    plant.simulate(strategies[0])  # warm-up: caches, first assembly
    seconds = []
    phases: dict[str, list[float]] = {}
    for strategy in strategies:
        clock = time.perf_counter()
        result = plant.simulate(strategy)
        seconds.append(time.perf_counter() - clock)
        for key, value in result.timings_s.items():
            phases.setdefault(key, []).append(value)
    out: dict[str, Any] = {
        "cycles": n,
        "refine": refine,
        "median_s": statistics.median(seconds),
        "p90_s": float(np.percentile(seconds, 90)),
        "min_s": min(seconds),
        "max_s": max(seconds),
        "phase_median_s": {k: statistics.median(v) for k, v in phases.items()},
    }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cycles", type=int, default=10)
    parser.add_argument("--dataset-cycles", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    cycle = time_cycles(args.cycles, refine=2)
    record: dict[str, object] = {"machine": describe(uses_model=False),
                                 "target_s_per_cycle_one_core": TARGET_S_PER_CYCLE,
                                 "cycle": cycle}
    record["cycle_refine_1"] = time_cycles(max(3, args.cycles // 2), refine=1)
    with tempfile.TemporaryDirectory() as tmp:
        clock = time.perf_counter()
        meta = generate(Path(tmp) / "bench.npz", args.dataset_cycles, seed=7,
                        workers=args.workers, progress=False)
        wall = time.perf_counter() - clock
    record["dataset"] = {"cycles": args.dataset_cycles, "workers": args.workers,
                         "wall_s": wall, "cycles_per_s": args.dataset_cycles / wall,
                         "failed": len(meta["failed_cycles"])}
    median = cycle["median_s"]
    record["ratios"] = {
        "cycle_vs_target": median / TARGET_S_PER_CYCLE,
        "paper_cycle_vs_ours": 3 * PAPER_S_PER_STROKE / median,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
