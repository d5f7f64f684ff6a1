"""`deepforge train`: train the soft sensor on a dataset (resumable, early stopping)."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge train`` to its parser."""
    parser.add_argument("--dataset", required=True, help="dataset .npz (deepforge dataset)")
    parser.add_argument("--output", required=True,
                        help="checkpoint file to write (.pt); <output>.resume.pt, .loss.csv and "
                             ".loss.png go beside it, so use a work directory, not models/")
    parser.add_argument("--epochs", type=int, default=1000, help="maximum epochs (default 1000)")
    parser.add_argument("--batch-size", type=int, default=128, help="batch size (default 128)")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (1e-3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of weights, dropout, batches")
    parser.add_argument("--patience", type=int, default=100,
                        help="early stopping: epochs without validation improvement (100)")
    parser.add_argument("--split-seed", type=int, default=0,
                        help="seed of the 80/10/10 split by cycle (default 0)")
    parser.add_argument("--contour-key", default=None,
                        help="dataset key of the input contours (default: observed_contours_c "
                             "if present, else contours_c)")
    parser.add_argument("--contour-norm", choices=("global", "per_point"), default="global",
                        help="contour min-max range: one global or one per point")
    parser.add_argument("--noise-max", type=float, default=5.0, metavar="K",
                        help="IR noise augmentation: sigma ~ U[0, K] per sample (default 5)")
    parser.add_argument("--p-missing", type=float, default=0.1,
                        help="probability of dropping an earlier contour (default 0.1)")
    parser.add_argument("--lr-schedule", choices=("none", "plateau", "cosine"), default="none",
                        help="learning-rate schedule (default none, the paper's)")
    parser.add_argument("--channel-weight", action="append", default=[], metavar="NAME=W",
                        help="weight of one output channel in the MAE loss (default 1 each; "
                             "repeatable), e.g. recrystallized_fraction=2")
    parser.add_argument("--uncertainty", action="store_true",
                        help="add the contour head and the scale head: the next contour for "
                             "the mismatch alarm, Laplace scales that a split-conformal "
                             "calibration on the validation split turns into bounds")
    parser.add_argument("--heads-on", metavar="CHECKPOINT", default=None,
                        help="keep this trained point predictor frozen (its fields bit for "
                             "bit) and train only the contour and scale heads on --dataset "
                             "(e.g. cycles across presses); implies --uncertainty")
    parser.add_argument("--scale-rank", type=int, default=32,
                        help="width of the scale head's low-rank layer (default 32)")
    parser.add_argument("--no-onnx", action="store_true",
                        help="do not write the ONNX sidecar <output minus .pt>.onnx (the "
                             "soft sensor then runs on its numpy copy)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1; 2 helps only on an otherwise idle "
                             "2-core machine)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from <output>.resume.pt (same settings)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def parse_channel_weights(pairs: list[str]) -> tuple[float, ...]:
    """``["name=w", ...]`` -> the six loss weights in layout order (unnamed channels 1)."""
    from deepforge_ros import layout

    weights = dict.fromkeys(layout.CHANNELS, 1.0)
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or name not in weights:
            raise ValueError(f"--channel-weight {pair!r}: expected NAME=W with NAME one of "
                             f"{', '.join(layout.CHANNELS)}")
        try:
            weights[name] = float(value)
        except ValueError:
            raise ValueError(f"--channel-weight {pair!r}: {value!r} is not a number") from None
    return tuple(weights.values())


def run(args: argparse.Namespace) -> int:
    """Train the soft sensor and print its metrics; exit 2 on a bad dataset or option."""
    from deepforge_ros.model.network import NetworkConfig
    from deepforge_ros.model.train import TrainSettings, history_paths, train

    try:
        config = (NetworkConfig(contour_head=True, scale_rank=args.scale_rank)
                  if args.uncertainty else NetworkConfig())
        if args.heads_on:
            from deepforge_ros.model.train import train_heads

            result = train_heads(
                args.heads_on, args.dataset, args.output, epochs=args.epochs,
                scale_rank=args.scale_rank, lr=args.lr, seed=args.seed,
                settings=TrainSettings(loss_weights=parse_channel_weights(args.channel_weight),
                                       split_seed=args.split_seed,
                                       contour_key=args.contour_key,
                                       noise_max_k=args.noise_max, p_missing=args.p_missing,
                                       num_threads=args.threads),
                progress=not args.no_progress, onnx=not args.no_onnx)
            print(f"{result.checkpoint}: model_id {result.model_id}, heads trained "
                  f"{result.epochs_run} epochs ({result.seconds_per_epoch:.2f} s/epoch) on a "
                  f"frozen point predictor")
            return 0
        settings = TrainSettings(
            loss_weights=parse_channel_weights(args.channel_weight),
            split_seed=args.split_seed, contour_key=args.contour_key,
            contour_mode=args.contour_norm, noise_max_k=args.noise_max,
            p_missing=args.p_missing, lr_schedule=args.lr_schedule, num_threads=args.threads)
        result = train(args.dataset, args.output, epochs=args.epochs,
                       batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                       patience=args.patience, resume=args.resume, settings=settings,
                       config=config, progress=not args.no_progress, onnx=not args.no_onnx)
    except (ValueError, FileNotFoundError) as error:
        print(f"deepforge train: {error}")
        return 2
    csv_path, png_path = history_paths(args.output)
    summary = {"checkpoint": str(result.checkpoint), "model_id": result.model_id,
               "best_epoch": result.best_epoch, "best_val_loss": result.best_val_loss,
               "epochs_run": result.epochs_run, "stopped_early": result.stopped_early,
               "seconds_per_epoch": result.seconds_per_epoch,
               "loss_csv": str(csv_path), "loss_png": str(png_path),
               "test": result.metrics.get("test")}
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{result.checkpoint}: model_id {result.model_id}, best epoch {result.best_epoch} "
          f"of {result.epochs_run} (val MAE {result.best_val_loss:.5f} normalized"
          f"{', stopped early' if result.stopped_early else ''}), "
          f"{result.seconds_per_epoch:.2f} s/epoch")
    test = result.metrics.get("test")
    if test:
        print("test MAE: " + ", ".join(f"{name} {row['mae']:.3g} {row['unit']} "
                                       f"({row['mae_pct']:.2f} %)"
                                       for name, row in test["channels"].items()))
    print(f"loss curves: {csv_path}, {png_path}")
    return 0
