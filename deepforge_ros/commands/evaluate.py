"""`deepforge evaluate`: accuracy of a soft-sensor checkpoint on a dataset split."""

from __future__ import annotations

import argparse
import json
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge evaluate`` to its parser."""
    parser.add_argument("--checkpoint", required=True, help="soft-sensor checkpoint (.pt)")
    parser.add_argument("--dataset", required=True, help="dataset .npz")
    parser.add_argument("--split", choices=("train", "val", "test", "all"), default="test",
                        help="which cycles (the checkpoint's split by cycle; default test)")
    parser.add_argument("--noise", type=float, default=5.0, metavar="K",
                        help="IR noise sigma for the noisy-input evaluation (default 5 K)")
    parser.add_argument("--worst", type=int, default=10, help="number of worst cases listed")
    parser.add_argument("--plot", metavar="PNG", help="predicted / true / error fields figure")
    parser.add_argument("--json", action="store_true", help="print the full report as JSON")


def _table(title: str, channels: dict[str, dict[str, float]]) -> list[str]:
    lines = [title, f"  {'channel':<24} {'MAE +- std':>22} {'% of range':>16} {'max':>10}"]
    for name, row in channels.items():
        lines.append(f"  {name:<24} {row['mae']:>10.4g} +- {row['std']:<8.3g}{row['unit']:<2}"
                     f" {row['mae_pct']:>6.2f} +- {row['std_pct']:<6.2f} {row['max']:>10.4g}")
    return lines


def _uncertainty_lines(u: dict[str, Any]) -> list[str]:
    lines = [f"calibrated bounds (split-conformal on {u['calibration']['n_cycles']} held-out "
             f"cycles, IR noise up to {u['calibration']['noise_max_k']:g} K): nominal vs "
             "empirical coverage",
             f"  {'level':>6} {'grain A max':>12} {'bound - pred':>13}  per channel"]
    for row in u["coverage"]:
        channels = " ".join(f"{v:.3f}" for v in row["channels"].values())
        lines.append(f"  {row['level']:>6.2f} {row['grain_a_max']:>12.3f} "
                     f"{row['grain_a_bound_above_prediction_um']:>10.2f} um  {channels}")
    alarm = u["alarm"]
    per_check = ", ".join(f"s{k} {v['rate']:.3f} (median T {v['statistic_median']:.2f})"
                          for k, v in alarm["per_check"].items())
    lines.append(f"mismatch alarm (thresholds {', '.join(f'{t:.2f}' for t in alarm['thresholds'])}"
                 f" at {alarm['false_rate_per_check_calibrated']:g} per check): flagged "
                 f"{per_check}; cycles with an alarm {alarm['cycle_rate']:.3f} of "
                 f"{alarm['cycles']}")
    return lines


def run(args: argparse.Namespace) -> int:
    """Evaluate the checkpoint and print the report; exit 2 on a bad checkpoint or input."""
    from deepforge_ros.model.checkpoint import CheckpointError
    from deepforge_ros.model.evaluate import evaluate

    try:
        report = evaluate(args.checkpoint, args.dataset, split=args.split, noise_k=args.noise,
                          n_worst=args.worst, plot=args.plot)
    except (CheckpointError, ValueError) as error:
        print(f"deepforge evaluate: {error}")
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    lines = [f"model {report['model_id']} on {report['dataset']} ({report['split']}: "
             f"{report['n_cycles']} cycles, {report['n_samples']} samples, contours "
             f"{report['contour_key']})"]
    if not report["dataset_is_training_set"]:
        lines.append("  (not the dataset the model was trained on: all its cycles are unseen)")
    lines += _table("all strokes:", report["channels"])
    for k, part in report["per_stroke"].items():
        lines += _table(f"stroke k = {k} ({part['n_samples']} samples):", part["channels"])
    if "ir_noise" in report:
        lines += _table(f"with {report['ir_noise']['sigma_k']:g} K IR noise on the contours:",
                        report["ir_noise"]["channels"])
    lines.append("worst cases (largest nodal error, % of range):")
    for case in report["worst"]:
        lines.append(f"  cycle {case['cycle']:>5} k {case['k']} {case['channel']:<24} "
                     f"{case['max_error']:.4g} {case['unit']} ({case['max_error_pct']:.1f} %) "
                     f"at node ({case['row']}, {case['col']})")
    if "uncertainty" in report:
        lines += _uncertainty_lines(report["uncertainty"])
    if "plot" in report:
        lines.append(f"figure: {report['plot']}")
    print("\n".join(lines))
    return 0
