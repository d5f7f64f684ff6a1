"""`deepforge dataset`: generate (or resume) a training set of plant cycles."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Literal

from deepforge_ros.parallel import add_cluster_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge dataset`` to its parser."""
    parser.add_argument("--cycles", type=int, required=True, help="number of cycles")
    parser.add_argument("--seed", type=int, required=True, help="seed of the Latin hypercube")
    parser.add_argument("--output", required=True, help="output .npz file")
    add_cluster_arguments(parser, default_workers=os.cpu_count() or 1)
    parser.add_argument("--chunk-size", type=int, default=None,
                        help="cycles per task and chunk file (default 10; smaller chunks even "
                             "out the end of a run on many workers)")
    parser.add_argument("--plant-variation", default="nominal",
                        help="the press(es) the cycles run on: 'nominal' (the nominal plant), "
                             "'training' (a press per cycle, its uncertain parameters drawn "
                             "over the training ranges of sim_plant.variation) or the name of "
                             "one press of the variant suite (sim_plant.variation.VARIANTS)")
    parser.add_argument("--keep-parts", action="store_true",
                        help="keep the per-chunk files after merging")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the metadata as JSON")


def run(args: argparse.Namespace) -> int:
    """Generate (or resume) the dataset; exit 2 on bad options or a cluster error."""
    from deepforge_ros.parallel import ClusterError
    from sim_plant.dataset import CHUNK_SIZE, generate
    from sim_plant.variation import VARIANTS, PlantVariation

    if args.cycles < 1:
        print(f"deepforge dataset: --cycles must be >= 1, got {args.cycles}", file=sys.stderr)
        return 2
    chunk_size = CHUNK_SIZE if args.chunk_size is None else args.chunk_size
    if chunk_size < 1:
        print(f"deepforge dataset: --chunk-size must be >= 1, got {chunk_size}",
              file=sys.stderr)
        return 2
    choice = args.plant_variation
    if choice not in ("nominal", "training", *VARIANTS):
        print(f"deepforge dataset: --plant-variation {choice!r} is not 'nominal', 'training' "
              f"or one of {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    variation: PlantVariation | Literal["training"] | None = (
        None if choice == "nominal" else "training" if choice == "training"
        else VARIANTS[choice])
    try:
        meta = generate(args.output, args.cycles, args.seed, workers=args.workers,
                        progress=not args.no_progress, keep_parts=args.keep_parts,
                        scheduler=args.scheduler, chunk_size=chunk_size,
                        variation=variation)
    except (ClusterError, ValueError) as error:  # unreachable cluster, parts of another dataset
        print(f"deepforge dataset: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(meta, indent=2, default=str))
    else:
        print(f"{args.output}: {meta['n_valid']} of {args.cycles} cycles "
              f"({len(meta['failed_cycles'])} failed), seed {args.seed}, "
              f"{meta['seconds_per_cycle_median']:.2f} s per cycle (median), "
              f"{meta['wall_time_s']:.0f} s wall on "
              f"{args.scheduler or f'{args.workers} local worker(s)'}")
    return 0
