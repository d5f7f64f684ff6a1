"""What the die thermocouple tells about the soft sensor's error on each press of the variant
suite, from a recorded suite (no simulation).

    python scripts/thermocouple_vs_sensor_error.py [docs/results/presses_closed_loop.json]

Per press, over its open-loop parts: the lower die's thermocouple before the part (s0), its rise
over the part's first stroke and wait (s1 - s0) and over the whole part (s3 - s0), and the
soft sensor's error on the part's final largest grain size in field A (true minus estimated
with y3). The camera cannot tell a press that chills the part more (a higher resting contact
conductance, colder dies) from the trained one; the thermocouple in the die can, because the
die takes the heat the part loses.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "docs" / "results" / "presses_closed_loop.json"


def rows(suite: dict) -> list[dict[str, float | str | bool]]:
    """One row per press: thermocouple readings and the sensor's error (means over parts)."""
    out = []
    for name, press in suite["presses"].items():
        parts = [r for r in press["controllers"]["open-loop"]["results"]
                 if r.get("die_thermocouple_c") and (r.get("sensor") or {}).get(
                     "grain_a_estimate_um") is not None]
        if not parts:
            continue
        tc = [r["die_thermocouple_c"] for r in parts]
        out.append({
            "press": name, "outside_training": bool(press["outside_training"]),
            "tc_s0_c": statistics.mean(t[0] for t in tc),
            "tc_rise_s1_k": statistics.mean(t[1] - t[0] for t in tc),
            "tc_rise_s3_k": statistics.mean(t[3] - t[0] for t in tc),
            "error_um": statistics.mean(r["max_grain_a_um"] - r["sensor"]["grain_a_estimate_um"]
                                        for r in parts),
            "parts": len(parts)})
    return sorted(out, key=lambda r: float(r["tc_rise_s1_k"]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("suite", nargs="?", default=str(DEFAULT))
    args = parser.parse_args(argv)
    table = rows(json.loads(Path(args.suite).read_text()))
    if not table:
        print("no parts with a thermocouple reading and a sensor estimate", file=sys.stderr)
        return 2
    print(f"{'press':<30} {'':<4} {'TC s0 (C)':>9} {'s1-s0 (K)':>9} {'s3-s0 (K)':>9} "
          f"{'true - estimated A (um)':>24}")
    for r in table:
        print(f"{r['press']:<30} {'out' if r['outside_training'] else 'in':<4} "
              f"{r['tc_s0_c']:>9.1f} {r['tc_rise_s1_k']:>9.1f} {r['tc_rise_s3_k']:>9.1f} "
              f"{r['error_um']:>+24.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
