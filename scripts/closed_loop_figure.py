"""Redraw docs/img/closed_loop_disturbed50.png: the first rows of the disturbed-50 suite.

    python scripts/closed_loop_figure.py            # 4 scenarios x open loop, MPC, oracle

Runs only the scenarios the figure shows (the suite is seeded: its first n scenarios are the
same for any suite length), checks that every controller's waits and verdict agree with the
recorded suite report docs/results/closed_loop_disturbed50.json, and draws them with
``deepforge_ros.control.figures.plot_corrections``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORDED = ROOT / "docs" / "results" / "closed_loop_disturbed50.json"
OUTPUT = ROOT / "docs" / "img" / "closed_loop_disturbed50.png"
CONTROLLERS = ["open-loop", "mpc", "oracle"]


def main(argv: list[str] | None = None) -> int:
    from deepforge_ros.control.closed_loop import ClosedLoop, disturbed_suite, run_suite
    from deepforge_ros.control.figures import plot_corrections
    from deepforge_ros.control.mpc import MPCSettings
    from deepforge_ros.model.inference import SoftSensor
    from deepforge_ros.spec import load_spec

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=4, help="scenarios drawn")
    parser.add_argument("--output", default=str(OUTPUT))
    args = parser.parse_args(argv)
    spec = load_spec()
    loop = ClosedLoop(SoftSensor.load(None), MPCSettings(spec=spec))
    report = run_suite(loop, disturbed_suite()[:args.rows], CONTROLLERS)
    recorded = json.loads(RECORDED.read_text())["controllers"]
    mismatches = []
    for controller in CONTROLLERS:
        for now, then in zip(report["controllers"][controller]["results"],
                             recorded[controller]["results"], strict=False):
            if (now["waits_s"], now["spec_met"]) != (then["waits_s"], then["spec_met"]):
                mismatches.append(f"{controller} {now['scenario']['name']}: waits "
                                  f"{now['waits_s']} {now['spec_met']} now, recorded "
                                  f"{then['waits_s']} {then['spec_met']}")
    plot_corrections(Path(args.output), report, spec, max_rows=args.rows)
    print(f"wrote {args.output}")
    for line in mismatches:
        print(f"differs from {RECORDED.name}: {line}", file=sys.stderr)
    return 1 if mismatches else 0


if __name__ == "__main__":
    sys.exit(main())
