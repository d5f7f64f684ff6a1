"""The soft sensor's decision-time error of the largest grain size in field A, per dataset.

At each decision k = 1..3 of each cycle the MPC's rollout predicts the final largest grain
size in A from the measured contours s0..s_(k-1) and the cycle's own waits (``WaitTimeMPC
.evaluate``); the error is true minus predicted. Reported per dataset: mean, spread and
quantiles per k, and for the cycles predicted near the limit (24-40 um) at decision 1. These
figures set the run-to-run correction's prior (``deepforge_ros.control.correction``,
docs/control.md). Writes docs/results/decision_errors.json.

Run: `source env.sh && python scripts/decision_errors.py data/nominal_300.npz
data/calib_300.npz data/variants/*.npz` (about 10 s; the datasets: docs/uncertainty.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from deepforge_ros import layout
from deepforge_ros.control.mpc import History, MPCSettings, WaitTimeMPC
from deepforge_ros.dataset.store import load
from deepforge_ros.model.inference import SoftSensor
from deepforge_ros.provenance import provenance
from deepforge_ros.spec import load_spec

NEAR_LIMIT_UM = (24.0, 40.0)
OUTPUT = Path(__file__).resolve().parents[1] / "docs" / "results" / "decision_errors.json"


def errors(sensor: SoftSensor, path: Path) -> tuple[np.ndarray, np.ndarray, str]:
    """(n, 3) true - predicted at decisions 1..3, (n,) the prediction at decision 1, and the
    dataset file's sha256."""
    dataset = load(path)
    data = dataset.arrays()
    mask = load_spec().mask
    base = MPCSettings(risk=None)
    mpc = WaitTimeMPC(sensor, base)
    n = len(data["oven_temperature_c"])
    out = np.zeros((n, layout.N_STROKES))
    first = np.zeros(n)
    for i in range(n):
        up = [float(x) for x in data["upsetting_times_s"][i]]
        mpc.settings = dataclasses.replace(base, upsetting_times_s=(up[0], up[1], up[2]))
        true = float(data["states"][i, -1, layout.GRAIN_SIZE][mask].max())
        waits = [float(w) for w in data["wait_times_s"][i]]
        for k in range(1, layout.N_STROKES + 1):
            history = History([data["observed_contours_c"][i, j] for j in range(k)],
                              waits[:k - 1], float(data["transport_time_s"][i]))
            predicted = mpc.evaluate(history, waits[k - 1:]).max_grain_size_um
            out[i, k - 1] = true - predicted
            if k == 1:
                first[i] = predicted
    return out, first, dataset.sha256


def summary(err: np.ndarray, first: np.ndarray, sha256: str) -> dict[str, Any]:
    """Mean, spread and quantiles per decision; the same near the limit at decision 1."""
    near = (first > NEAR_LIMIT_UM[0]) & (first < NEAR_LIMIT_UM[1])
    per_k = [{"k": k + 1, "mean_um": float(err[:, k].mean()), "sd_um": float(err[:, k].std()),
              "q90_um": float(np.quantile(err[:, k], 0.9)),
              "q95_um": float(np.quantile(err[:, k], 0.95)),
              "q99_um": float(np.quantile(err[:, k], 0.99))} for k in range(err.shape[1])]
    return {"sha256": sha256, "cycles": len(err), "per_decision": per_k,
            "near_limit_cycles": int(near.sum()),
            "near_limit_mean_um": float(err[near, 0].mean()) if near.any() else None,
            "near_limit_sd_um": float(err[near, 0].std()) if near.sum() > 1 else None}


def main() -> None:
    """Evaluate each dataset and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="+", type=Path)
    parser.add_argument("--output", type=Path, default=OUTPUT)
    args = parser.parse_args()
    sensor = SoftSensor.load()
    training = sensor.checkpoint.dataset.get("sha256")
    command = "python scripts/decision_errors.py " + " ".join(str(p) for p in args.datasets)
    report: dict[str, Any] = {"provenance": provenance(model_id=sensor.model_id,
                                                       dataset_sha256=training,
                                                       command=command),
                              "what": "true minus predicted largest grain size in field A at "
                                      "each decision of each cycle (the MPC's rollout with the "
                                      "cycle's own waits); dataset_sha256 in the provenance is "
                                      "the model's training set, each dataset's own is with it",
                              "near_limit_um": NEAR_LIMIT_UM, "datasets": {}}
    for path in args.datasets:
        report["datasets"][path.stem] = summary(*errors(sensor, path))
        d = report["datasets"][path.stem]
        print(f"{path.stem:<32} mean {d['per_decision'][0]['mean_um']:+6.2f} sd "
              f"{d['per_decision'][0]['sd_um']:5.2f}  near the limit ({d['near_limit_cycles']}): "
              f"{d['near_limit_mean_um']} +- {d['near_limit_sd_um']}", flush=True)
    args.output.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
