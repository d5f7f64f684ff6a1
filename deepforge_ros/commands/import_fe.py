"""`deepforge import`: a training set from FE results (VTU time series, docs/fe_import.md)."""

from __future__ import annotations

import argparse
import json
import sys

from deepforge_ros.dataset.vtu import FIELD_KEYS, LENGTH_UNITS, TEMPERATURE_UNITS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge import`` to its parser."""
    parser.add_argument("manifest", help="cycles.csv: one row per cycle (its .pvd series and "
                        "process parameters)")
    parser.add_argument("--output", required=True, help="dataset .npz to write")
    parser.add_argument("--field", action="append", default=[], metavar="KEY=ARRAY",
                        help="the export's point-data name of a field (KEY one of "
                        f"{', '.join(FIELD_KEYS)}; default: the key itself); repeatable")
    parser.add_argument("--length-unit", choices=tuple(LENGTH_UNITS), default="m",
                        help="unit of points and displacement (default m)")
    parser.add_argument("--temperature-unit", choices=TEMPERATURE_UNITS, default="C",
                        help="unit of the temperature (default C)")
    parser.add_argument("--time-tolerance", type=float, default=1e-3, metavar="S",
                        help="a moment of the cycle matches a step this close in time "
                        "(default 0.001 s)")
    parser.add_argument("--json", action="store_true", help="print the metadata as JSON")


def parse_fields(pairs: list[str]) -> dict[str, str]:
    """``KEY=ARRAY`` pairs -> {key: array}; a malformed pair raises ValueError (one line)."""
    out = {}
    for pair in pairs:
        key, sep, name = pair.partition("=")
        if not sep or not key or not name:
            raise ValueError(f"--field {pair!r}: expected KEY=ARRAY")
        if key not in FIELD_KEYS:
            raise ValueError(f"--field {pair!r}: KEY must be one of {', '.join(FIELD_KEYS)}")
        out[key] = name
    return out


def run(args: argparse.Namespace) -> int:
    """Import the FE series into a dataset; exit 2 on an export or option it cannot read."""
    from deepforge_ros.dataset.vtu import ImportSettings, import_series

    try:
        settings = ImportSettings(fields=parse_fields(args.field),
                                  length_unit=args.length_unit,
                                  temperature_unit=args.temperature_unit,
                                  time_tolerance_s=args.time_tolerance)
        meta = import_series(args.manifest, args.output, settings)
    except ValueError as error:  # FEImportError, DatasetFormatError, a bad --field
        print(f"deepforge import: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(meta, indent=2, default=str))
    else:
        print(f"{args.output}: {meta['n_cycles']} cycles from {args.manifest} (format "
              f"{meta['format']} v{meta['format_version']}, content "
              f"{meta['content_sha256'][:12]})")
    return 0
