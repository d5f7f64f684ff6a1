"""Coverage of the soft sensor's bounds and rates of its mismatch alarm, press by press.

    python scripts/press_coverage.py [--checkpoint PT] [--data DIR]   # ~1 min

Reads the variant test sets (one ``.npz`` per press of ``sim_plant.variation.VARIANTS``, made
by ``deepforge dataset --plant-variation NAME``; the README lists the commands) and a nominal
set, evaluates the checkpoint on every cycle of each (``deepforge_ros.model.evaluate``: IR
noise up to the calibration's on the inputs), and writes
``docs/results/soft_sensor_presses.json`` (with provenance) and the figure
``docs/img/soft_sensor_presses.png``: per press, the empirical coverage of the 0.9 bound of the
largest grain size in field A (over every estimate: parts x y1..y3), and the share of parts the
alarm flags.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "docs" / "results" / "soft_sensor_presses.json"
FIGURE = ROOT / "docs" / "img" / "soft_sensor_presses.png"
LEVEL = 0.9


def press_rows(checkpoint: str | None, data: Path) -> list[dict[str, Any]]:
    """One row per press with a dataset in ``data``: accuracy, coverage and alarm rates."""
    from deepforge_ros.model.checkpoint import load_checkpoint
    from deepforge_ros.model.evaluate import evaluate
    from deepforge_ros.model.inference import default_checkpoint_path
    from sim_plant.variation import VARIANTS, outside_training

    ckpt = load_checkpoint(checkpoint or default_checkpoint_path())
    rows = []
    for name, press in VARIANTS.items():
        path = data / f"{name}.npz"
        if not path.exists():
            print(f"press_coverage: no {path}, skipped", file=sys.stderr)
            continue
        report = evaluate(ckpt, path, split="all", noise_k=0.0)
        u = report["uncertainty"]
        at = next(r for r in u["coverage"] if abs(r["level"] - LEVEL) < 1e-9)
        rows.append({
            "press": name, "outside_training": outside_training(press),
            "cycles": report["n_cycles"],
            "mae_pct": {c: v["mae_pct"] for c, v in report["channels"].items()},
            "grain_a_bound_coverage": at["grain_a_max"],
            "grain_a_bound_above_prediction_um": at["grain_a_bound_above_prediction_um"],
            "channel_coverage": at["channels"],
            "alarm_cycle_rate": u["alarm"]["cycle_rate"],
            "alarm_per_check": {k: v["rate"] for k, v in u["alarm"]["per_check"].items()},
            "dataset_sha256": report["dataset_sha256"],
        })
    return rows


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Coverage of the 0.9 bound and the alarm's share of parts, per press."""
    import numpy as np

    from deepforge_ros.plots import plt

    names = [r["press"] for r in rows]
    y = np.arange(len(rows))
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 0.38 * len(rows) + 1.6), sharey=True)
    colors = ["tab:red" if r["outside_training"] else "tab:blue" for r in rows]
    left.barh(y, [r["grain_a_bound_coverage"] for r in rows], color=colors)
    for i, r in enumerate(rows):  # how far above the prediction the bound sits, on average
        left.text(0.02, i, f"bound {r['grain_a_bound_above_prediction_um']:+.1f} um above the "
                  "prediction", va="center", fontsize=7, color="white")
    left.axvline(LEVEL, color="black", linestyle="--", linewidth=1)
    left.set_xlim(0, 1.02)
    left.set_xlabel(f"share of estimates (parts x y1..y3) whose largest true grain size in A "
                    f"is below the bound (dashed: {LEVEL:g})", fontsize=8)
    left.set_title(f"{LEVEL:g} bound of the largest grain size in A: coverage\n"
                   f"({rows[0]['cycles']} parts per press)", fontsize=9)
    right.barh(y, [r["alarm_cycle_rate"] for r in rows], color=colors)
    for i, r in enumerate(rows):  # the parts behind each share
        flagged = round(r["alarm_cycle_rate"] * r["cycles"])
        right.text(r["alarm_cycle_rate"] + 0.01, i, f"{flagged} / {r['cycles']} parts",
                   va="center", fontsize=7)
    right.set_xlim(0, 1.02)
    right.set_xlabel("share of parts flagged by the checks of s1 and s2", fontsize=8)
    right.set_title("mismatch alarm: parts flagged\n(on a press inside the training ranges "
                    "every flag is a false alarm)", fontsize=9)
    left.set_yticks(y, names, fontsize=8)
    left.invert_yaxis()
    for ax in (left, right):
        ax.grid(axis="x", alpha=0.3)
    handles = [plt.Rectangle((0, 0), 1, 1, color="tab:blue"),
               plt.Rectangle((0, 0), 1, 1, color="tab:red")]
    fig.legend(handles, ["inside the training ranges", "outside them"], loc="lower center",
               ncols=2, fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from deepforge_ros.provenance import provenance

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="default: the shipped model")
    parser.add_argument("--data", default=str(ROOT / "data" / "variants"),
                        help="directory with one <press>.npz per press")
    parser.add_argument("--replot", action="store_true",
                        help=f"only redraw the figure from {OUTPUT.relative_to(ROOT)}")
    args = parser.parse_args(argv)
    if args.replot:
        plot(json.loads(OUTPUT.read_text())["presses"], FIGURE)
        print(FIGURE)
        return 0
    rows = press_rows(args.checkpoint, Path(args.data))
    if not rows:
        print("press_coverage: no press datasets found", file=sys.stderr)
        return 2
    from deepforge_ros.model.checkpoint import load_checkpoint
    from deepforge_ros.model.inference import default_checkpoint_path

    ckpt = load_checkpoint(args.checkpoint or default_checkpoint_path())
    record = {"provenance": provenance(model_id=ckpt.model_id,
                                       dataset_sha256=ckpt.dataset.get("sha256"),
                                       command="python scripts/press_coverage.py"),
              "level": LEVEL, "presses": rows}
    OUTPUT.write_text(json.dumps(record, indent=1) + "\n")
    plot(rows, FIGURE)
    print(f"{'press':<30} {'':<4} {'bound covers':>12} {'alarm':>6}  grain MAE %")
    for r in rows:
        print(f"{r['press']:<30} {'out' if r['outside_training'] else 'in':<4} "
              f"{r['grain_a_bound_coverage']:>12.2f} {r['alarm_cycle_rate']:>6.2f}  "
              f"{r['mae_pct']['grain_size_um']:.2f}")
    print(f"{OUTPUT}, {FIGURE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
