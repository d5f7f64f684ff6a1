"""`deepforge calibrate`: a soft sensor's bounds and mismatch alarm on held-out cycles."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge calibrate`` to its parser."""
    parser.add_argument("--checkpoint", required=True,
                        help="checkpoint with the uncertainty heads (deepforge train "
                             "--uncertainty)")
    parser.add_argument("--dataset", required=True,
                        help="held-out cycles, e.g. `deepforge dataset --plant-variation "
                             "training` with a seed of its own, or your press's own FE results")
    parser.add_argument("--split", choices=("train", "val", "test", "all"), default="all",
                        help="which cycles of the dataset (default all; the checkpoint's own "
                             "training set is refused for all / train)")
    parser.add_argument("--output", required=True, help="the calibrated checkpoint to write "
                        "(a new model id; its ONNX sidecar next to it)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the IR noise draws")


def run(args: argparse.Namespace) -> int:
    """Calibrate and save; exit 2 on a bad checkpoint, dataset or split."""
    from deepforge_ros.model.checkpoint import CheckpointError
    from deepforge_ros.model.train import recalibrate

    try:
        ckpt = recalibrate(args.checkpoint, args.dataset, args.output, split=args.split,
                           seed=args.seed)
    except (CheckpointError, ValueError, FileNotFoundError) as error:
        print(f"deepforge calibrate: {error}", file=sys.stderr)
        return 2
    cal = ckpt.calibration
    assert cal is not None
    i = cal.index(0.9) if 0.9 in cal.levels else len(cal.levels) - 1
    print(f"{args.output}: model {ckpt.model_id}, calibrated on {cal.n_cycles} cycles; "
          f"field-A quantile at {cal.levels[i]:g} per stroke "
          f"{', '.join(f'{q:.2f}' for q in cal.field_a[i])}; alarm thresholds "
          f"{', '.join(f'{t:.2f}' for t in cal.alarm_threshold)}; finite levels "
          f"{', '.join(f'{v:g}' for v in cal.finite_levels) or 'none (too few cycles)'}")
    return 0
