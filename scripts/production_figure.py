"""Draw the figure of a recorded production run (``deepforge closed-loop --scenario ...``).

Run: `source env.sh && python scripts/production_figure.py
docs/results/production50_grain_growth_2x.json docs/img/production50_grain_growth_2x.png`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from deepforge_ros.control.figures import plot_production
from deepforge_ros.spec import load_spec


def main() -> None:
    """Read the report, draw the figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report", type=Path)
    parser.add_argument("png", type=Path)
    args = parser.parse_args()
    plot_production(args.png, json.loads(args.report.read_text()), load_spec())
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
