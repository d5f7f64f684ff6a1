"""IR contour extraction speed: ``extract_contour`` per frame on one core, median and p99 per
contour index s0..s3, now ("after") and at an earlier commit ("before"). Writes
benchmarks/results/contour.json.

The extraction sits on the critical path from the press's stroke-start event to the wait-time
command (target p99 <= 50 ms end to end across processes), so its tail matters as much as its
median. Frames are rendered from the plant's surface (``IRCamera.render_plant``, 2 K noise) at
s0..s3 of cycles across the Table 1 space, several noise draws each. Both extractors run on
every frame, one after the other in alternating order, so that load from other processes on
this shared machine hits both alike and the before/after ratio stays meaningful when the
absolute times do not. BLAS runs single-threaded (one core).

The "before" extractor is ``deepforge_ros/ir/contour.py`` as of ``--before`` (default: the
commit before the extraction was made faster), loaded from git into a temporary module.

Run: `source env.sh && python -m benchmarks.bench_contour [--rounds 8] [--before COMMIT]`.
Check `uptime` first: the 2-core machine is shared, and a load above about 1 inflates the tail.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt
from threadpoolctl import threadpool_limits

from benchmarks.machine import describe
from deepforge_ros.ir import extract_contour
from sim_plant.camera import CameraSettings, IRCamera
from sim_plant.process import Plant, Strategy

RESULTS = Path(__file__).with_name("results") / "contour.json"
TARGET_MEDIAN_MS = 20.0  # issue target for s1/s2 frames, one core of this machine
END_TO_END_P99_MS = 50.0  # stroke start -> wait-time command, across processes
BEFORE_COMMIT = "16b2b8b"  # the extractor before it was made faster (scipy MINPACK fit)
STRATEGIES = (
    Strategy(1180.0, 10.0, (0.1,) * 3, (10.0,) * 3),
    Strategy(1300.0, 10.0, (0.1,) * 3, (60.0,) * 3),
    Strategy(1100.0, 10.0, (0.1,) * 3, (1.0,) * 3),
    Strategy(1250.0, 30.0, (0.05, 0.15, 0.05), (5.0, 45.0, 20.0)),
)
Extractor = Callable[[npt.NDArray[np.float32]], object]


def frames(noise_draws: int) -> list[tuple[int, npt.NDArray[np.float32]]]:
    """(contour index k, frame) for s0..s3 of every strategy, ``noise_draws`` frames each."""
    plant = Plant()
    camera = IRCamera(CameraSettings(noise_sigma_k=2.0), seed=7)
    out = []
    for strategy in STRATEGIES:
        state = plant.start(strategy.oven_temperature_c, strategy.transport_time_s)
        for k in range(4):
            out += [(k, camera.render_plant(plant.mesh, state.coords, state.temperature_c))
                    for _ in range(noise_draws)]
            if k < 3:
                plant.stroke(state, strategy.upsetting_times_s[k])
                plant.wait(state, strategy.wait_times_s[k])
    return out


def extractor_at(commit: str, workdir: Path) -> ModuleType:
    """deepforge_ros/ir/contour.py of a commit, imported as a module of its own."""
    source = subprocess.run(["git", "show", f"{commit}:deepforge_ros/ir/contour.py"],
                            capture_output=True, text=True, check=True, timeout=30).stdout
    path = workdir / f"contour_{commit}.py"
    path.write_text(source)
    name = f"_contour_{commit}"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "min_ms": float(a.min()), "max_ms": float(a.max()), "n": int(a.size)}


def time_extractors(extractors: dict[str, Extractor], rounds: int,
                    noise_draws: int) -> dict[str, Any]:
    """Per-k statistics of ``rounds`` timed extractions of every frame by every extractor
    (after one warm-up pass), interleaved frame by frame in alternating order."""
    work = frames(noise_draws)
    times: dict[str, dict[int, list[float]]] = {n: {k: [] for k in range(4)} for n in extractors}
    loads = [os.getloadavg()[0]]
    with threadpool_limits(limits=1, user_api="blas"):
        for _, img in work:  # warm-up: imports, caches
            for extract in extractors.values():
                extract(img)
        order = list(extractors.items())
        for r in range(rounds):
            for k, img in work:
                for name, extract in (order if r % 2 == 0 else order[::-1]):
                    clock = time.perf_counter()
                    extract(img)
                    times[name][k].append((time.perf_counter() - clock) * 1e3)
            loads.append(os.getloadavg()[0])
    return {
        "frames_per_contour_index": len(STRATEGIES) * noise_draws,
        "rounds": rounds,
        "load_average_1min_during": [round(x, 2) for x in loads],
        "extractors": {
            name: {"per_contour": {f"s{k}": _stats(v) for k, v in per_k.items()},
                   "all": _stats([t for v in per_k.values() for t in v])}
            for name, per_k in times.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--noise-draws", type=int, default=3)
    parser.add_argument("--before", default=BEFORE_COMMIT,
                        help="commit of the 'before' extractor; 'none' to time only 'after'")
    args = parser.parse_args()
    record: dict[str, Any] = {
        "machine": describe(uses_model=False),
        "target_median_ms_s1_s2": TARGET_MEDIAN_MS,
        "end_to_end_p99_target_ms": END_TO_END_P99_MS,
        "frames": ("IRCamera.render_plant, 320 x 240, 2 K noise, s0..s3 of "
                   + "; ".join(f"{s.oven_temperature_c:.0f} C, transport "
                               f"{s.transport_time_s:g} s, upsetting "
                               f"{'/'.join(f'{t:g}' for t in s.upsetting_times_s)} s, "
                               f"waits {'/'.join(f'{t:g}' for t in s.wait_times_s)} s"
                               for s in STRATEGIES)),
    }
    with tempfile.TemporaryDirectory() as tmp:
        extractors: dict[str, Extractor] = {"after": extract_contour}
        if args.before != "none":
            extractors = {"before": extractor_at(args.before, Path(tmp)).extract_contour,
                          **extractors}
            record["before_commit"] = args.before
        record.update(time_extractors(extractors, args.rounds, args.noise_draws))
    per = record["extractors"]
    if "before" in per:
        record["speedup_median"] = {
            k: round(per["before"]["per_contour"][k]["median_ms"]
                     / per["after"]["per_contour"][k]["median_ms"], 2)
            for k in per["after"]["per_contour"]}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(record, indent=2) + "\n")
    for name, entry in per.items():
        print(name, "  ".join(f"{k}: median {st['median_ms']:.1f} p99 {st['p99_ms']:.1f} ms"
                              for k, st in entry["per_contour"].items()))
    print(f"load average (1 min) during: {record['load_average_1min_during']}")


if __name__ == "__main__":
    main()
