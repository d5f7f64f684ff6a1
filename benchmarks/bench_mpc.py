"""Controller speed and quality in one run: decision latency per decision point (median, p95)
and the cost reached, for the exact grid search and the paper's dual annealing, on the paper's
disturbance case (oven 1180 C, first wait 30 s) with the shipped soft sensor and contours
extracted from synthetic IR frames. Writes benchmarks/results/mpc.json.

Both optimizers evaluate candidates with the same factorized soft sensor (shared contour
encodings within a rollout, grain size in field A only at the last stroke; see
``deepforge_ros.control.mpc``), one BLAS thread. ``grid`` is the grid's bounded search (branch
and bound on the wait cost, the default), ``grid_exhaustive`` every candidate; ``hot_*`` the
same decisions with contours 80 K hotter, where no candidate meets the spec and the bounded
search must evaluate them all (its worst case). ``grid`` plans with the chance constraint
(risk 0.1, the correction's prior: one margin per candidate's last wait), ``grid_fixed_margin``
with the spec's fixed 2 um margin, for the constraint's cost in one run.
``grid_torch_reference`` is the exhaustive grid on the torch path the sensor had before
(every candidate through ``DeepForgeNet`` in full): the same decisions, for the speed-up in one
run. At each decision point the variants'
repetitions are interleaved (round-robin, rotating), so that their ratios hold when the load of
this shared machine drifts.

Run: `source env.sh && python -m benchmarks.bench_mpc [--repeats 20] [--annealing-repeats 3]`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.machine import describe
from deepforge_ros.control.closed_loop import PAPER_CASE
from deepforge_ros.control.mpc import History, MPCSettings, WaitTimeMPC
from deepforge_ros.control.reference import TorchReference
from deepforge_ros.control.reference import paper_case_histories as histories
from deepforge_ros.model.inference import SoftSensor

RESULTS = Path(__file__).with_name("results") / "mpc.json"
TARGETS_MS = {1: 100.0, 2: 20.0, 3: 20.0}  # issue targets on this CPU
TARGET_SPEEDUP = 20.0  # grid vs dual annealing, every decision point
PAPER_S_PER_DECISION = (1.0, 2.0)
HOT_OFFSET_K = 80.0  # contours this much hotter: no plan meets the spec (nothing is pruned)


def same_decision(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """The same waits at the same cost (to 1e-6: the violation penalty of an unsafe plan
    carries the float32 prediction, which differs in its last digits between batch sizes)."""
    return bool(a["waits_s"] == b["waits_s"] and abs(a["cost"] - b["cost"]) <= 1e-6)


def time_decisions(runs: dict[str, tuple[WaitTimeMPC, History, int]]) -> dict[str, Any]:
    """Median and p95 decision time of each named (controller, history, repeats), interleaved:
    round r runs every entry that still has repeats left, in an order that rotates with r, so
    that drifting load on this shared machine hits them alike and their ratios hold."""
    times: dict[str, list[float]] = {name: [] for name in runs}
    plans: dict[str, Any] = {}
    for mpc, history, _ in runs.values():
        mpc.plan(history)  # warm-up
    names = list(runs)
    for r in range(max(repeats for _, _, repeats in runs.values())):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            mpc, history, repeats = runs[name]
            if r >= repeats:
                continue
            clock = time.perf_counter()
            plans[name] = mpc.plan(history)
            times[name].append((time.perf_counter() - clock) * 1000.0)
    out = {}
    for name, values in times.items():
        plan = plans[name]
        out[name] = {"median_ms": statistics.median(values),
                     "p95_ms": float(np.percentile(values, 95)), "repeats": len(values),
                     "cost": plan.cost, "waits_s": plan.wait_times_s,
                     "violations": plan.violations, "evaluations": plan.evaluations,
                     "status": plan.status}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--checkpoint", help="soft sensor (default: shipped)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--annealing-repeats", type=int, default=3)
    args = parser.parse_args()
    sensor = SoftSensor.load(args.checkpoint)  # one intra-op thread (the default)
    grid = WaitTimeMPC(sensor, MPCSettings(optimizer="grid"))
    fixed = WaitTimeMPC(sensor, MPCSettings(optimizer="grid", risk=None))
    exhaustive = WaitTimeMPC(sensor, MPCSettings(optimizer="grid", grid_pruning=False))
    annealing = WaitTimeMPC(sensor, MPCSettings(optimizer="dual_annealing"))
    reference = WaitTimeMPC(TorchReference(sensor),
                            MPCSettings(optimizer="grid", grid_pruning=False))
    torch.set_num_threads(1)
    record: dict[str, Any] = {"machine": describe(checkpoint=args.checkpoint),
                              "model_id": sensor.model_id,
                              "case": PAPER_CASE.name, "targets_ms": TARGETS_MS,
                              "risk": grid.settings.risk,
                              "target_speedup": TARGET_SPEEDUP,
                              "hot_case": f"the same contours {HOT_OFFSET_K:+.0f} K: no candidate "
                                          "meets the spec, the bounded search's worst case",
                              "decisions": {}}
    for k, history in enumerate(histories(), start=1):
        hot = History([None if c is None else c + HOT_OFFSET_K for c in history.contours_c],
                      list(history.waits_done_s), history.transport_time_s)
        timed = time_decisions({
            "grid": (grid, history, args.repeats),
            "grid_fixed_margin": (fixed, history, args.repeats),
            "grid_exhaustive": (exhaustive, history, args.repeats),
            "dual_annealing": (annealing, history, args.annealing_repeats),
            "grid_torch_reference": (reference, history, max(3, args.repeats // 2)),
            "hot_grid": (grid, hot, args.repeats),
            "hot_grid_exhaustive": (exhaustive, hot, args.repeats)})
        g, e, a, ref = (timed[n] for n in ("grid", "grid_exhaustive", "dual_annealing",
                                           "grid_torch_reference"))
        g_hot, e_hot = timed["hot_grid"], timed["hot_grid_exhaustive"]
        speedup = a["median_ms"] / e["median_ms"]
        record["decisions"][k] = {
            **timed,
            "speedup_bounded_vs_exhaustive": e["median_ms"] / g["median_ms"],
            "risk_vs_fixed_margin_time": g["median_ms"] / timed["grid_fixed_margin"]["median_ms"],
            "speedup_grid_vs_annealing": speedup,
            "speedup_bounded_grid_vs_annealing": a["median_ms"] / g["median_ms"],
            "speedup_grid_vs_torch_reference": ref["median_ms"] / e["median_ms"],
            "grid_cost_not_worse": g["cost"] <= a["cost"] + 1e-12,
            "bounded_same_decision_as_exhaustive": same_decision(g, e)
            and same_decision(g_hot, e_hot),
            "grid_same_decision_as_torch_reference": same_decision(e, ref),
            "grid_within_target": g["median_ms"] <= TARGETS_MS[k],
            "exhaustive_within_target": e["median_ms"] <= TARGETS_MS[k],
            "hot_grid_within_target": g_hot["median_ms"] <= TARGETS_MS[k],
            "speedup_within_target": speedup >= TARGET_SPEEDUP,
        }
    record["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(record, indent=2, default=str) + "\n")
    print(json.dumps(record, indent=2, default=str))


if __name__ == "__main__":
    main()
