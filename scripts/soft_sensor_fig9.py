"""Redraw docs/img/soft_sensor_fig9.png without the 26 MB training set.

    python scripts/soft_sensor_fig9.py          # ~15 s: two FE cycles and two predictions

The figure shows the test cases ``deepforge evaluate --plot`` picked (a median and the worst
sample after stroke 3, recorded as ``plot_cases`` in docs/results/soft_sensor_test_eval.json).
Their strategies are rows of the training set's Latin hypercube (seed and size recorded in the
same report's dataset block); this script re-simulates just those cycles on the FE plant, feeds
their observable contours s0..s2 and strategy rows to the shipped soft sensor, and draws
prediction, truth and error with ``deepforge_ros.model.evaluate.plot_cases``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
RECORDED = ROOT / "docs" / "results" / "soft_sensor_test_eval.json"
OUTPUT = ROOT / "docs" / "img" / "soft_sensor_fig9.png"
DATASET_CYCLES, DATASET_SEED = 2000, 20261213  # README: deepforge dataset --cycles --seed


def main(argv: list[str] | None = None) -> int:
    from deepforge_ros import layout
    from deepforge_ros.model.evaluate import case_names, plot_cases
    from deepforge_ros.model.inference import SoftSensor
    from sim_plant.dataset import sample_strategies
    from sim_plant.process import Plant

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", default=str(OUTPUT))
    args = parser.parse_args(argv)
    cases = json.loads(RECORDED.read_text())["plot_cases"]
    strategies = sample_strategies(DATASET_CYCLES, DATASET_SEED)
    sensor, plant = SoftSensor.load(None), Plant()
    preds, trues = [], []
    for case in cases:
        cycle, k = int(case["cycle"]), int(case["k"])
        strategy = strategies[cycle]
        result = plant.simulate(strategy)
        window = np.arange(k - 3, k)  # contours s_(k-3)..s_(k-1), strokes k-2..k
        present = window >= 0
        contours = np.where(present[:, None], result.observed_contours_c[np.maximum(window, 0)],
                            0.0).astype(np.float32)
        rows = np.zeros((3, 3), dtype=np.float32)
        for i, stroke in enumerate(window):
            if stroke >= 0:
                rows[i] = (strategy.upsetting_times_s[stroke], strategy.wait_times_s[stroke],
                           strategy.transport_time_s if stroke == 0 else 0.0)
        preds.append(sensor.predict(contours[None], rows[None])[0])
        trues.append(result.states[k - 1].astype(np.float32))
        error = np.abs(preds[-1] - trues[-1]).mean(axis=(1, 2))
        print(f"cycle {cycle}, k = {k}: mean |error| " + ", ".join(
            f"{name} {e:.3g}" for name, e in zip(layout.CHANNELS, error, strict=True)))
    plot_cases(args.output, torch.from_numpy(np.array(preds)), torch.from_numpy(np.array(trues)),
               list(range(len(cases))), np.array([c["cycle"] for c in cases]),
               np.array([c["k"] for c in cases]), case_names(list(range(len(cases)))))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
