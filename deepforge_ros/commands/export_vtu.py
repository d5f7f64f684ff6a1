"""`deepforge export-vtu`: plant cycles as VTU time series (what `deepforge import` reads)."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge export-vtu`` to its parser."""
    parser.add_argument("--cycles", type=int, required=True, help="number of cycles")
    parser.add_argument("--seed", type=int, required=True,
                        help="seed of the Latin hypercube (as `deepforge dataset`)")
    parser.add_argument("--output", required=True, help="directory to write (cycles.csv, "
                        "one .pvd and its .vtu steps per cycle)")
    parser.add_argument("--dataset", metavar="NPZ",
                        help="also write the plant's own dataset of these cycles (to compare)")


def run(args: argparse.Namespace) -> int:
    """Simulate and export the cycles as VTU series; exit 2 on bad options or output."""
    from deepforge_ros.dataset import write
    from sim_plant.dataset import sample_strategies
    from sim_plant.vtu_export import MANIFEST_NAME, dataset_arrays, export_cycles

    if args.cycles < 1:
        print(f"deepforge export-vtu: --cycles must be >= 1, got {args.cycles}", file=sys.stderr)
        return 2
    try:
        results = export_cycles(args.output, sample_strategies(args.cycles, args.seed))
        if args.dataset:
            write(args.dataset, dataset_arrays(results),
                  {"producer": "sim_plant", "seed": args.seed, "n_cycles": args.cycles})
    except (OSError, ValueError) as error:
        print(f"deepforge export-vtu: {error}", file=sys.stderr)
        return 2
    print(f"{args.output}/{MANIFEST_NAME}: {len(results)} cycles"
          + (f"; plant dataset {args.dataset}" if args.dataset else ""))
    return 0
