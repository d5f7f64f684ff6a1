"""Soft-sensor speed: batch-1 latency and batch-1728 throughput of ``SoftSensor.predict`` and
``SoftSensor.estimate`` (the prediction with its bounds and next contour), beside the FE
plant's time for the same prediction, and training seconds per epoch at 6000 samples.
Writes benchmarks/results/soft_sensor.json.

Three paths are timed side by side in one process: the checkpoint's ONNX sidecar on
onnxruntime (one thread, ``deepforge_ros.model.onnx_runtime``: what the graph uses), the frozen
numpy copy of the network (``deepforge_ros.model.frozen``: the MPC's factorized rollouts, and
the fallback) and torch eager (validate, normalize, ``DeepForgeNet`` under
``torch.inference_mode`` on one thread, denormalize) as ``torch_reference``, with the parts of
the numpy and torch paths. ``--compare-dataset NPZ`` adds the largest difference of numpy and
ONNX to torch over every sample of a dataset (physical units and % of the channel's range).

Run: `source env.sh && python -m benchmarks.bench_soft_sensor [--checkpoint PT]
[--compare-dataset NPZ] [--dataset NPZ --train-epochs 3]`. Without a checkpoint (none trained
yet) an untrained network of the reference architecture is timed: the speed does not depend on
the weight values.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from benchmarks.machine import describe
from deepforge_ros import layout
from deepforge_ros.model.checkpoint import Checkpoint
from deepforge_ros.model.data import Normalization
from deepforge_ros.model.inference import (
    SoftSensor,
    decision_inputs,
    default_checkpoint_path,
    validate_inputs,
)
from deepforge_ros.model.network import build_network, parameter_count
from sim_plant.dataset import Dataset, load
from sim_plant.process import Plant, Strategy

RESULTS = Path(__file__).with_name("results") / "soft_sensor.json"
TARGET_BATCH1_MS = 0.5  # point prediction, issue target, this CPU
TARGET_ESTIMATE_MS = 1.0  # prediction with its uncertainty, issue target, this CPU
MPC_GRID_BATCH = 1728  # 12^3 wait-time combinations (multiples of 5 s)
PAPER_MS_PER_STROKE = 4.0  # DeepForge in the paper (i9-10900K)


def _sensor(path: str | None) -> tuple[SoftSensor, str]:
    try:
        return SoftSensor.load(path), str(path or default_checkpoint_path())
    except FileNotFoundError:
        if path is not None:
            raise
    norm = Normalization(np.full(32, 600.0), np.full(32, 1300.0), np.array([0.05, 1.0, 0.0]),
                         np.array([0.15, 60.0, 30.0]), np.array([600, 0, -95, 0, 0, 15.0]),
                         np.array([1300, 40, 0, 2, 1, 90.0]))
    return SoftSensor(Checkpoint(build_network(seed=0).eval(), norm)), "untrained (none yet)"


def _times_ms(call: Callable[[], object], n: int, warmup: int) -> np.ndarray:
    for _ in range(warmup):
        call()
    out = np.empty(n)
    for i in range(n):
        clock = time.perf_counter()
        call()
        out[i] = time.perf_counter() - clock
    return out * 1e3


def _stats(ms: np.ndarray) -> dict[str, float]:
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "min_ms": float(ms.min()), "n": len(ms)}


def torch_reference(sensor: SoftSensor, contours: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The torch path ``predict`` had before the frozen network: the same checks, the torch
    normalization and ``DeepForgeNet`` under inference mode (the caller sets the threads)."""
    c, r = (torch.from_numpy(a) for a in validate_inputs(contours, rows))
    norm = sensor.normalization
    with torch.inference_mode():
        out = sensor.network(norm.contours(c, (c != 0).any(2)), norm.strategy(r, (r != 0).any(2)))
        return norm.physical_outputs(out).numpy()


def latency(sensor: SoftSensor, contours: np.ndarray, rows: np.ndarray,
            n: int, numpy_sensor: SoftSensor) -> dict[str, Any]:
    out: dict[str, Any] = {"backend": sensor.backend}
    out["predict_batch1_numpy"] = _stats(_times_ms(
        lambda: numpy_sensor.predict(contours, rows), n, 200))
    if sensor.has_uncertainty:
        out["estimate_batch1"] = _stats(_times_ms(lambda: sensor.estimate(contours, rows), n,
                                                  200))
        out["estimate_batch1_numpy"] = _stats(_times_ms(
            lambda: numpy_sensor.estimate(contours, rows), n, 200))
    with threadpool_limits(2, user_api="blas"):  # a caller with its own setting: predict
        out["predict_batch1_caller_2_threads"] = _stats(  # switches to 1 and back
            _times_ms(lambda: sensor.predict(contours, rows), n, 200))
    out["predict_batch1"] = _stats(_times_ms(lambda: sensor.predict(contours, rows), n, 200))
    frozen, norm = sensor.frozen, sensor.normalization
    c, r = torch.from_numpy(contours[None]), torch.from_numpy(rows[None])
    with torch.inference_mode():
        x = norm.contours(c, (c != 0).any(2))
        s = norm.strategy(r, (r != 0).any(2))
    xn, sn = x.numpy(), s.numpy()
    with threadpool_limits(1, user_api="blas"):
        pre = frozen.encode(xn)
        shape = (1, layout.N_CONTOUR, frozen.config.conv_channels[-1])
        features = np.random.default_rng(0).random(shape, dtype=np.float32)
        out["parts_batch1"] = {
            "validation": _stats(_times_ms(lambda: validate_inputs(contours, rows), n, 200)),
            "network_only": _stats(_times_ms(lambda: frozen.forward(xn, sn), n, 200)),
            "encode_conv_gru_first_layer": _stats(_times_ms(lambda: frozen.encode(xn), n, 200)),
            "gru_32_steps": _stats(_times_ms(lambda: frozen.gru(features), n, 200)),
            "decode_linear_head": _stats(_times_ms(lambda: frozen.decode(pre.copy()), n, 200)),
        }
    torch.set_num_threads(1)
    ref: dict[str, Any] = {"predict_batch1": _stats(_times_ms(
        lambda: torch_reference(sensor, contours[None], rows[None]), n, 200))}
    net = sensor.network
    with torch.inference_mode():
        tfeatures = net.conv(x).transpose(1, 2).contiguous()
        joint = torch.rand(1, layout.N_CONTOUR * net.config.gru_hidden + 9)
        ref["parts_batch1"] = {
            "network_only": _stats(_times_ms(lambda: net(x, s), n, 200)),
            "conv": _stats(_times_ms(lambda: net.conv(x), n, 200)),
            "gru_32_steps": _stats(_times_ms(lambda: net.gru(tfeatures), n, 200)),
            "linear_head": _stats(_times_ms(lambda: net.head(joint), n, 200)),
        }
    out["torch_reference"] = ref
    return out


def throughput(sensor: SoftSensor, contours: np.ndarray, rows: np.ndarray,
               reps: int, numpy_sensor: SoftSensor) -> dict[str, Any]:
    batch_c = np.repeat(contours[None], MPC_GRID_BATCH, axis=0)
    batch_r = np.repeat(rows[None], MPC_GRID_BATCH, axis=0)
    batch_r[:, 2, 1] = np.linspace(5.0, 60.0, MPC_GRID_BATCH)  # candidate waits
    out: dict[str, Any] = {"batch": MPC_GRID_BATCH, "backend": sensor.backend}
    ms = _times_ms(lambda: numpy_sensor.predict(batch_c, batch_r), reps, 3)
    out["numpy_threads_1"] = {**_stats(ms),
                              "samples_per_s": MPC_GRID_BATCH / (np.median(ms) / 1e3)}
    for threads in (1, 2):
        sensor.num_threads = threads
        ms = _times_ms(lambda: sensor.predict(batch_c, batch_r), reps, 3)
        out[f"threads_{threads}"] = {**_stats(ms),
                                     "samples_per_s": MPC_GRID_BATCH / (np.median(ms) / 1e3)}
    sensor.num_threads = 1
    torch.set_num_threads(1)
    ms = _times_ms(lambda: torch_reference(sensor, batch_c, batch_r), reps, 3)
    out["torch_reference_threads_1"] = {**_stats(ms),
                                        "samples_per_s": MPC_GRID_BATCH / (np.median(ms) / 1e3)}
    return out


def frozen_vs_torch(sensor: SoftSensor, dataset_path: str) -> dict[str, Any]:
    """Largest |prediction - torch| over every (cycle, k) sample of a dataset, per channel
    (the sensor's backend: ONNX or numpy)."""
    from deepforge_ros.model.data import make_samples, select_contours, strategy_rows

    dataset = load(dataset_path)
    _, contours = select_contours(dataset)
    samples = make_samples(contours, strategy_rows(dataset), dataset.states,
                           dataset.cycle_index)
    torch.set_num_threads(1)
    worst = np.zeros(layout.N_CHANNELS)
    for start in range(0, len(samples), 500):
        c = samples.contours_c[start:start + 500]
        r = samples.rows[start:start + 500]
        diff = np.abs(sensor.predict(c, r) - torch_reference(sensor, c, r))
        worst = np.maximum(worst, diff.max(axis=(0, 2, 3)))
    _, scale = sensor.normalization.lo_and_scale("output")
    return {"dataset": dataset_path, "samples": len(samples), "backend": sensor.backend,
            "max_abs_diff": dict(zip(layout.CHANNELS, worst.tolist(), strict=True)),
            "max_abs_diff_pct_of_range": dict(zip(
                layout.CHANNELS, (100.0 * worst / scale).tolist(), strict=True))}


def plant_time(strategy: Strategy, reps: int) -> tuple[dict[str, Any], np.ndarray]:
    plant = Plant()
    result = plant.simulate(strategy)  # warm-up
    seconds = []
    for _ in range(reps):
        clock = time.perf_counter()
        result = plant.simulate(strategy)
        seconds.append(time.perf_counter() - clock)
    median = statistics.median(seconds)
    return {"cycle_median_s": median, "per_stroke_s": median / layout.N_STROKES,
            "reps": reps}, result.contours_c.astype(np.float32)


def replicate(dataset: Dataset, n_cycles: int) -> Dataset:
    """The dataset's cycles repeated to n_cycles (new cycle ids), for timing only."""
    n = len(dataset)
    index = np.arange(n_cycles) % n
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(dataset):
        value = getattr(dataset, f.name)
        if isinstance(value, np.ndarray) and value.ndim >= 1 and len(value) == n:
            changes[f.name] = value[index]
    changes["cycle_index"] = np.arange(n_cycles, dtype=np.int64)
    return dataclasses.replace(dataset, **changes)


def training_speed(dataset_path: str, epochs: int) -> dict[str, Any]:
    from deepforge_ros.model.data import prepare
    from deepforge_ros.model.train import TrainSettings, train

    data = prepare(replicate(load(dataset_path), 2000))
    out: dict[str, Any] = {"samples": {k: len(v) for k, v in data.splits.items()},
                           "source": dataset_path, "epochs": epochs}
    with tempfile.TemporaryDirectory() as tmp:
        for threads in (1, 2):
            result = train(dataset_path, Path(tmp) / f"t{threads}.pt", epochs=epochs, seed=0,
                           settings=TrainSettings(num_threads=threads), progress=False,
                           prepared=data)
            seconds = [h["seconds"] for h in result.history]
            out[f"threads_{threads}"] = {"seconds_per_epoch": seconds,
                                         "median_s": statistics.median(seconds)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--plant-reps", type=int, default=3)
    parser.add_argument("--dataset", default=None, help="replicated to 6000 samples to time "
                        "training (skipped without)")
    parser.add_argument("--train-epochs", type=int, default=3)
    parser.add_argument("--compare-dataset", default=None, help="max |frozen - torch| over "
                        "every sample of this dataset")
    args = parser.parse_args()
    threads = torch.get_num_threads()
    sensor, source = _sensor(args.checkpoint)
    numpy_sensor = SoftSensor(sensor.checkpoint, backend="numpy")
    strategy = Strategy(1200.0, 10.0, (0.1, 0.1, 0.1), (10.0, 10.0, 10.0))
    plant, contours_c = plant_time(strategy, args.plant_reps)
    contours, rows = decision_inputs(3, contours_c, strategy.rows())
    record: dict[str, Any] = {
        "machine": describe(uses_model=bool(sensor.model_id), checkpoint=args.checkpoint),
        "checkpoint": source, "model_id": sensor.model_id or None,
        "parameters": parameter_count(sensor.network),
        "target_batch1_ms": TARGET_BATCH1_MS, "target_estimate_ms": TARGET_ESTIMATE_MS,
        "latency": latency(sensor, contours, rows, args.calls, numpy_sensor),
        "throughput": throughput(sensor, contours, rows, 20, numpy_sensor),
        "plant": plant,
    }
    if args.checkpoint or source != "untrained (none yet)":
        record["checkpoint_bytes"] = Path(source).stat().st_size
    median_ms = record["latency"]["predict_batch1"]["median_ms"]
    record["ratios"] = {
        "batch1_vs_target": median_ms / TARGET_BATCH1_MS,
        "plant_stroke_vs_predict": plant["per_stroke_s"] * 1e3 / median_ms,
        "paper_ms_per_stroke_vs_ours": PAPER_MS_PER_STROKE / median_ms,
        "plant_cycle_s_vs_grid_batch_s": plant["cycle_median_s"] / (
            record["throughput"]["threads_1"]["median_ms"] / 1e3),
    }
    lat = record["latency"]
    record["ratios"]["torch_reference_vs_predict_batch1"] = (
        lat["torch_reference"]["predict_batch1"]["median_ms"] / median_ms)
    record["ratios"]["numpy_vs_predict_batch1"] = (
        lat["predict_batch1_numpy"]["median_ms"] / median_ms)
    record["ratios"]["numpy_vs_backend_batch1728"] = (
        record["throughput"]["numpy_threads_1"]["median_ms"]
        / record["throughput"]["threads_1"]["median_ms"])
    if "estimate_batch1" in lat:
        record["ratios"]["estimate_batch1_vs_target"] = (
            lat["estimate_batch1"]["median_ms"] / TARGET_ESTIMATE_MS)
        record["ratios"]["estimate_numpy_vs_backend_batch1"] = (
            lat["estimate_batch1_numpy"]["median_ms"] / lat["estimate_batch1"]["median_ms"])
    if args.compare_dataset:
        record["frozen_vs_torch"] = frozen_vs_torch(numpy_sensor, args.compare_dataset)
        record["backend_vs_torch"] = frozen_vs_torch(sensor, args.compare_dataset)
    if args.dataset:
        record["training"] = training_speed(args.dataset, args.train_epochs)
    torch.set_num_threads(threads)
    record["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
