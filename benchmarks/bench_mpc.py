"""Controller speed and quality in one run: decision latency per decision point (median, p95)
and the cost reached, for the exact grid search and the paper's dual annealing, on the paper's
disturbance case (oven 1180 C, first wait 30 s) with the shipped soft sensor and contours
extracted from synthetic IR frames. Writes benchmarks/results/mpc.json.

Both optimizers evaluate candidates with the same factorized soft sensor (shared contour
encodings within a rollout, grain size in field A only at the last stroke; see
``deepforge_ros.control.mpc``), one BLAS thread; ``grid_2_threads`` gives the sensor two.
``grid_torch_reference`` is the grid on the torch path the sensor had before (every candidate
through ``DeepForgeNet`` in full, one thread): the same decisions, for the speed-up in one run.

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
import numpy.typing as npt
import torch

from benchmarks.machine import describe
from deepforge_ros.control.closed_loop import PAPER_CASE, measure_contour
from deepforge_ros.control.mpc import History, MPCSettings, WaitTimeMPC
from deepforge_ros.model.inference import SoftSensor, validate_inputs
from sim_plant.camera import CameraSettings, IRCamera
from sim_plant.process import Plant

RESULTS = Path(__file__).with_name("results") / "mpc.json"
TARGETS_MS = {1: 100.0, 2: 20.0, 3: 20.0}  # issue targets on this CPU
TARGET_SPEEDUP = 20.0  # grid vs dual annealing, every decision point
PAPER_S_PER_DECISION = (1.0, 2.0)


def histories() -> list[History]:
    """The three decision points of the paper case, with measured contours."""
    plant = Plant()
    camera = IRCamera(CameraSettings(noise_sigma_k=PAPER_CASE.ir_noise_k), seed=1)
    state = plant.start(PAPER_CASE.oven_temperature_c, PAPER_CASE.transport_time_s)
    contours = [measure_contour(camera, plant, state)]
    waits = [float(PAPER_CASE.forced_first_wait_s or 10.0), 10.0]
    out = [History(list(contours), [], PAPER_CASE.transport_time_s)]
    for k in (1, 2):
        plant.stroke(state, 0.1)
        plant.wait(state, waits[k - 1])
        contours.append(measure_contour(camera, plant, state))
        out.append(History(list(contours), waits[:k], PAPER_CASE.transport_time_s))
    return out


def time_decisions(mpc: WaitTimeMPC, history: History, repeats: int) -> dict[str, Any]:
    mpc.plan(history)  # warm-up
    times, plans = [], []
    for _ in range(repeats):
        clock = time.perf_counter()
        plans.append(mpc.plan(history))
        times.append((time.perf_counter() - clock) * 1000.0)
    plan = plans[-1]
    return {"median_ms": statistics.median(times), "p95_ms": float(np.percentile(times, 95)),
            "repeats": repeats, "cost": plan.cost, "waits_s": plan.wait_times_s,
            "violations": plan.violations, "evaluations": plan.evaluations,
            "status": plan.status}


class TorchReference:
    """The soft sensor's torch path (validate, normalize, ``DeepForgeNet`` under inference mode
    on one thread, denormalize): ``predict`` only, so the MPC evaluates it without shortcuts."""

    def __init__(self, sensor: SoftSensor) -> None:
        self.sensor = sensor

    def predict(self, contours_c: npt.ArrayLike, strategy_rows: npt.ArrayLike
                ) -> npt.NDArray[np.float32]:
        c, r = (torch.from_numpy(a) for a in validate_inputs(contours_c, strategy_rows))
        norm = self.sensor.normalization
        with torch.inference_mode():
            out = self.sensor.network(norm.contours(c, (c != 0).any(2)),
                                      norm.strategy(r, (r != 0).any(2)))
            return norm.physical_outputs(out).numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--checkpoint", help="soft sensor (default: shipped)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--annealing-repeats", type=int, default=3)
    args = parser.parse_args()
    sensor = SoftSensor.load(args.checkpoint)  # one intra-op thread (the default)
    grid = WaitTimeMPC(sensor, MPCSettings(optimizer="grid"))
    grid_2 = WaitTimeMPC(SoftSensor.load(args.checkpoint, num_threads=2),
                         MPCSettings(optimizer="grid"))
    annealing = WaitTimeMPC(sensor, MPCSettings(optimizer="dual_annealing"))
    reference = WaitTimeMPC(TorchReference(sensor), MPCSettings(optimizer="grid"))
    torch.set_num_threads(1)
    record: dict[str, Any] = {"machine": describe(), "model_id": sensor.model_id,
                              "case": PAPER_CASE.name, "targets_ms": TARGETS_MS,
                              "target_speedup": TARGET_SPEEDUP, "decisions": {}}
    for k, history in enumerate(histories(), start=1):
        g = time_decisions(grid, history, args.repeats)
        g2 = time_decisions(grid_2, history, args.repeats)
        a = time_decisions(annealing, history, args.annealing_repeats)
        ref = time_decisions(reference, history, max(3, args.repeats // 2))
        speedup = a["median_ms"] / g["median_ms"]
        record["decisions"][k] = {
            "grid": g, "grid_2_threads": g2, "dual_annealing": a, "grid_torch_reference": ref,
            "speedup_grid_vs_annealing": speedup,
            "speedup_grid_vs_torch_reference": ref["median_ms"] / g["median_ms"],
            "grid_cost_not_worse": g["cost"] <= a["cost"] + 1e-12,
            "grid_same_decision_as_torch_reference": g["waits_s"] == ref["waits_s"]
            and g["cost"] == ref["cost"],
            "grid_within_target": g["median_ms"] <= TARGETS_MS[k],
            "grid_2_threads_within_target": g2["median_ms"] <= TARGETS_MS[k],
            "speedup_within_target": speedup >= TARGET_SPEEDUP,
        }
    record["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(record, indent=2, default=str) + "\n")
    print(json.dumps(record, indent=2, default=str))


if __name__ == "__main__":
    main()
