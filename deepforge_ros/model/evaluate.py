"""Accuracy of a soft sensor on a dataset split, in the paper's terms (its Tables 5-6, Fig. 9).

For a calibrated checkpoint (``uncertainty``) also the nominal vs empirical coverage of its
bounds and the rates of its mismatch alarm, with IR noise on the inputs as in calibration.

Per channel: MAE +- std of the absolute nodal errors (over all nodes of all samples) in
physical units and in % of the channel's range, the range being max - min of the true values in
the evaluated split (as the paper's Table "limit values and ranges"); the same per stroke k
(same range); the worst cases (largest nodal error per sample and channel, ranked in % of
range); the same metrics with sigma = 5 K Gaussian IR noise on the input contours; a figure
with predicted / true / error fields for a few cases.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from deepforge_ros import layout
from deepforge_ros.dataset import Dataset
from deepforge_ros.model.checkpoint import Checkpoint, load_checkpoint
from deepforge_ros.model.data import (
    Augmentation,
    Normalization,
    Prepared,
    TensorSet,
    concat_tensors,
    prepare,
)
from deepforge_ros.model.network import DeepForgeNet
from deepforge_ros.model.uncertainty import Calibration, bounds, consistency
from deepforge_ros.provenance import provenance

DEFAULT_NOISE_K = 5.0


@dataclass(frozen=True)
class HeadOutputs:
    """A network's heads on a split, in physical units, inputs with IR noise (numpy)."""

    states: npt.NDArray[np.float32]  # (S, 6, 21, 11)
    scale: npt.NDArray[np.float32]  # (S, 6, 21, 11)
    contour_c: npt.NDArray[np.float32]  # (S, 32) the predicted next contour
    contour_scale_k: npt.NDArray[np.float32]  # (S, 32)
    measured_contour_c: npt.NDArray[np.float32]  # (S, 32) the next contour with the IR noise


def heads_physical(network: DeepForgeNet, data: TensorSet, norm: Normalization,
                   noise_max_k: float, seed: int, batch_size: int = 1024) -> HeadOutputs:
    """All heads of a network on a split, the inputs with IR noise as the camera gives them.

    Each sample gets one sigma, uniform in [0, ``noise_max_k``] K (seeded); its input contours
    and its measured next contour carry Gaussian noise of that sigma (no missing contours).
    """
    generator = torch.Generator().manual_seed(seed)
    noise = Augmentation(noise_max_k, 0.0)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("mu", "b", "c", "cb", "cm")}
    out_scale = norm.lo_and_scale("output")[1][None, :, None, None]
    c_scale = norm.contour_scale().numpy()
    network.eval()
    with torch.inference_mode():
        for start in range(0, len(data), batch_size):
            index = torch.arange(start, min(start + batch_size, len(data)))
            noisy, sigma = noise.apply_with_sigma(data.contours[index],
                                                  data.contour_present[index], norm, generator)
            out = network.forward_all(noisy, data.strategy[index])
            if out.contour is None or out.state_scale is None or out.contour_scale is None:
                raise ValueError("the network has no contour and scale heads")
            clean = torch.from_numpy(data.samples.next_contour_c[index.numpy()])
            measured = clean + torch.randn(clean.shape, generator=generator) * sigma[:, :, 0]
            parts["mu"].append(norm.physical_outputs(out.states).numpy())
            parts["b"].append(out.state_scale.numpy() * out_scale)
            parts["c"].append(norm.physical_contour(out.contour).numpy())
            parts["cb"].append(out.contour_scale.numpy() * c_scale)
            parts["cm"].append(measured.numpy())
    joined = {k: np.concatenate(v).astype(np.float32) for k, v in parts.items()}
    return HeadOutputs(joined["mu"], joined["b"], joined["c"], joined["cb"], joined["cm"])


def uncertainty_report(calibration: Calibration, heads: HeadOutputs,
                       targets: npt.NDArray[np.floating], ks: np.ndarray,
                       cycles: np.ndarray) -> dict[str, Any]:
    """Nominal vs empirical coverage of the bounds and the alarm rates on one split.

    Coverage per level: per channel the fraction of node values inside mu +- q b, and for
    field A the fraction of samples (all k, and per k) whose largest true grain size is below
    the bound. Alarm: the fraction of checks (per k) and of cycles (any of their online checks,
    s1 and s2) above the threshold; on presses like the calibration ones that is the
    false-alarm rate, on others the detection rate.
    """
    g = layout.GRAIN_SIZE
    mask = calibration.field_a_mask
    true_max = targets[:, g][:, mask].max(axis=1)
    coverage = []
    for level in calibration.levels:
        b = bounds(calibration, heads.states, heads.scale, ks, level)
        inside = np.abs(targets - heads.states) <= b.half_width
        coverage.append({
            "level": level,
            "channels": {name: float(inside[:, c].mean())
                         for c, name in enumerate(layout.CHANNELS)},
            "grain_a_max": float(np.mean(true_max <= b.grain_a_upper_um)),
            "grain_a_max_per_stroke": {
                str(k): float(np.mean((true_max <= b.grain_a_upper_um)[ks == k]))
                for k in range(1, layout.N_STROKES + 1) if np.any(ks == k)},
            "grain_a_bound_above_prediction_um": float(np.mean(
                b.grain_a_upper_um - heads.states[:, g][:, mask].max(axis=1))),
        })
    stat = consistency(heads.measured_contour_c, heads.contour_c, heads.contour_scale_k)
    flagged = stat > calibration.alarm_threshold[np.asarray(ks) - 1]
    per_k = {str(k): {"checks": int(np.sum(ks == k)),
                      "rate": float(np.mean(flagged[ks == k])) if np.any(ks == k) else 0.0,
                      "statistic_median": float(np.median(stat[ks == k]))
                      if np.any(ks == k) else float("nan")}
             for k in range(1, layout.N_STROKES + 1)}
    ids = np.unique(cycles)
    # A part is flagged online by the checks of s1 and s2 (s3 comes after the last stroke
    # start, the graph does not check it); the offline rate over all three is given too.
    online = np.asarray(ks) < layout.N_STROKES
    any_flag = np.array([flagged[(cycles == c) & online].any() for c in ids])
    any_flag_3 = np.array([flagged[cycles == c].any() for c in ids])
    return {"levels": list(calibration.levels), "coverage": coverage,
            "alarm": {"false_rate_per_check_calibrated": calibration.alarm_false_rate,
                      "thresholds": calibration.alarm_threshold.tolist(),
                      "per_check": per_k, "cycles": len(ids),
                      "cycle_rate": float(any_flag.mean()) if len(ids) else 0.0,
                      "cycle_rate_with_s3": float(any_flag_3.mean()) if len(ids) else 0.0},
            "calibration": {"n_cycles": calibration.n_cycles,
                            "noise_max_k": calibration.noise_max_k}}


def predict_physical(network: DeepForgeNet, norm: Normalization, contours: torch.Tensor,
                     strategy: torch.Tensor, batch_size: int = 2048) -> torch.Tensor:
    """Normalized inputs -> (S, 6, 21, 11) physical outputs (eval mode, no gradients)."""
    network.eval()
    out = []
    with torch.inference_mode():
        for start in range(0, len(contours), batch_size):
            stop = start + batch_size
            out.append(norm.physical_outputs(network(contours[start:stop],
                                                     strategy[start:stop])))
    if not out:
        return torch.empty((0, *layout.STATE_SHAPE))
    return torch.cat(out)


def channel_table(pred: torch.Tensor, true: torch.Tensor,
                  ranges: torch.Tensor | None = None) -> dict[str, dict[str, Any]]:
    """Per channel MAE, std and max of |error| (physical and % of range)."""
    error = (pred - true).abs().transpose(0, 1).reshape(layout.N_CHANNELS, -1).double()
    if ranges is None:
        ranges = split_ranges(true)
    table = {}
    for channel, name in enumerate(layout.CHANNELS):
        span = float(ranges[channel])
        mae, std = float(error[channel].mean()), float(error[channel].std(correction=0))
        maximum = float(error[channel].max())
        pct = 100.0 / span if span > 0 else float("nan")
        table[name] = {"unit": layout.CHANNEL_UNITS[channel], "mae": mae, "std": std,
                       "max": maximum, "range": span, "mae_pct": mae * pct,
                       "std_pct": std * pct, "max_pct": maximum * pct}
    return table


def split_ranges(true: torch.Tensor) -> torch.Tensor:
    """(6,) max - min of the true values per channel."""
    flat = true.transpose(0, 1).reshape(layout.N_CHANNELS, -1)
    return (flat.max(dim=1).values - flat.min(dim=1).values).double()


def summary(network: DeepForgeNet, tensors: TensorSet, norm: Normalization) -> dict[str, Any]:
    """Per-channel table of a split (what training stores in the checkpoint's metrics)."""
    pred = predict_physical(network, norm, tensors.contours, tensors.strategy)
    return {"n_samples": len(tensors),
            "channels": channel_table(pred, torch.from_numpy(tensors.samples.targets))}


def noisy_contours(tensors: TensorSet, norm: Normalization, sigma_k: float,
                   seed: int) -> torch.Tensor:
    """The normalized contours with Gaussian IR noise (sigma K) on every present point."""
    generator = torch.Generator().manual_seed(seed)
    noise = torch.randn(tensors.contours.shape, generator=generator) * sigma_k
    noise = noise / norm.contour_scale()
    return tensors.contours + torch.where(tensors.contour_present[:, :, None], noise,
                                          torch.zeros(()))


def worst_cases(pred: torch.Tensor, true: torch.Tensor, cycles: np.ndarray, ks: np.ndarray,
                ranges: torch.Tensor, n: int) -> list[dict[str, Any]]:
    """The n (sample, channel) pairs with the largest nodal error in % of the channel range."""
    error = (pred - true).abs().flatten(2)  # (S, 6, 231)
    peak, where = error.max(dim=2)
    pct = peak.double() * 100.0 / ranges.clamp_min(1e-12)[None, :]
    order = torch.argsort(pct.flatten(), descending=True)[:n]
    out = []
    for flat in order.tolist():
        sample, channel = divmod(flat, layout.N_CHANNELS)
        row, col = divmod(int(where[sample, channel]), layout.N_COLS)
        out.append({"cycle": int(cycles[sample]), "k": int(ks[sample]),
                    "channel": layout.CHANNELS[channel],
                    "unit": layout.CHANNEL_UNITS[channel],
                    "max_error": float(peak[sample, channel]),
                    "max_error_pct": float(pct[sample, channel]), "row": row, "col": col,
                    "true": float(true[sample, channel, row, col]),
                    "predicted": float(pred[sample, channel, row, col])})
    return out


def _report(pred: torch.Tensor, true: torch.Tensor, ks: np.ndarray, cycles: np.ndarray,
            ranges: torch.Tensor, n_worst: int) -> dict[str, Any]:
    per_k = {}
    for k in range(1, layout.N_STROKES + 1):
        mask = torch.from_numpy(ks == k)
        if bool(mask.any()):
            per_k[str(k)] = {"n_samples": int(mask.sum()),
                             "channels": channel_table(pred[mask], true[mask], ranges)}
    return {"channels": channel_table(pred, true, ranges), "per_stroke": per_k,
            "worst": worst_cases(pred, true, cycles, ks, ranges, n_worst)}


def checkpoint_split(ckpt: Checkpoint, dataset: Dataset | Path | str, split: str
                     ) -> tuple[Prepared, TensorSet]:
    """A dataset prepared as a checkpoint was, and one of its splits.

    The checkpoint's normalization, split seed and fractions; ``split`` is ``train``, ``val``,
    ``test`` or ``all`` of them.

    Raises:
        ValueError: an unknown split, or a split without samples.
    """
    info = ckpt.dataset
    data = prepare(dataset, contour_key=info.get("contour_key"),
                   split_seed=int(info.get("split_seed", 0)),
                   fractions=tuple(info.get("fractions", (0.8, 0.1, 0.1))),
                   normalization=ckpt.normalization)
    if split == "all":
        tensors = concat_tensors([data.splits[name] for name in ("train", "val", "test")])
    elif split in data.splits:
        tensors = data.splits[split]
    else:
        raise ValueError(f"unknown split {split!r} (train, val, test or all)")
    if len(tensors) == 0:
        raise ValueError(f"split {split!r} of {data.identity['path']} holds no samples")
    return data, tensors


def evaluate(checkpoint: Checkpoint | Path | str, dataset: Dataset | Path | str,
             split: str = "test", noise_k: float = DEFAULT_NOISE_K, noise_seed: int = 0,
             n_worst: int = 10, plot: Path | str | None = None) -> dict[str, Any]:
    """The full report of one split (``train``, ``val``, ``test`` or ``all``) as plain data.

    The split is rebuilt from the checkpoint's split seed and fractions; on the dataset the
    model was trained on, this gives exactly its held-out cycles (checked).
    """
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
    info = ckpt.dataset
    data, tensors = checkpoint_split(ckpt, dataset, split)
    same_dataset = data.identity["sha256"] == info.get("sha256")
    if same_dataset and info.get("split_cycles") not in (None, data.identity["split_cycles"]):
        raise ValueError("the split rebuilt from the checkpoint's seed differs from the one it "
                         "was trained with")
    norm = ckpt.normalization
    true = torch.from_numpy(tensors.samples.targets)
    ranges = split_ranges(true)
    cycles, ks = tensors.samples.cycle, tensors.samples.k
    pred = predict_physical(ckpt.network, norm, tensors.contours, tensors.strategy)
    report: dict[str, Any] = {
        "model_id": ckpt.model_id, "checkpoint": str(ckpt.path) if ckpt.path else None,
        "dataset": data.identity["path"], "dataset_sha256": data.identity["sha256"],
        "dataset_is_training_set": same_dataset, "contour_key": data.identity["contour_key"],
        "split": split, "n_samples": len(tensors), "n_cycles": len(np.unique(cycles)),
        "ranges": {name: float(ranges[c]) for c, name in enumerate(layout.CHANNELS)},
        **_report(pred, true, ks, cycles, ranges, n_worst),
        "provenance": provenance(model_id=ckpt.model_id, dataset_sha256=info.get("sha256"),
                                 evaluated_on_sha256=data.identity["sha256"]),
    }
    if noise_k > 0:
        noisy = predict_physical(ckpt.network, norm, noisy_contours(tensors, norm, noise_k,
                                                                    noise_seed),
                                 tensors.strategy)
        report["ir_noise"] = {"sigma_k": noise_k, "seed": noise_seed,
                              **_report(noisy, true, ks, cycles, ranges, n_worst)}
    if ckpt.calibration is not None:
        heads = heads_physical(ckpt.network, tensors, norm, ckpt.calibration.noise_max_k,
                               seed=noise_seed + 1)
        report["uncertainty"] = uncertainty_report(ckpt.calibration, heads,
                                                   tensors.samples.targets, ks, cycles)
    if plot is not None:
        cases = pick_cases(pred, true, ks, ranges)
        plot_cases(plot, pred, true, cases, cycles, ks, case_names(cases))
        report["plot"] = str(plot)
        report["plot_cases"] = [{"cycle": int(cycles[i]), "k": int(ks[i])} for i in cases]
    return report


def pick_cases(pred: torch.Tensor, true: torch.Tensor, ks: np.ndarray,
               ranges: torch.Tensor) -> list[int]:
    """A median and the worst sample (mean error in % of range), after stroke 3 if any."""
    score = ((pred - true).abs().mean(dim=(2, 3)).double() / ranges.clamp_min(1e-12)).mean(1)
    pool = np.flatnonzero(ks == layout.N_STROKES)
    if len(pool) == 0:
        pool = np.arange(len(ks))
    ranked = pool[np.argsort(score[pool].numpy(), kind="stable")]
    cases = [int(ranked[len(ranked) // 2]), int(ranked[-1])]
    return list(dict.fromkeys(cases))


def case_names(cases: list[int]) -> list[str]:
    """What ``pick_cases``'s cases are, for the figure's titles."""
    if len(cases) == 1:
        return ["the median and worst test sample"]
    return ["the median test sample (mean error in % of range)", "the worst test sample"]


def plot_cases(path: Path | str | None, pred: torch.Tensor, true: torch.Tensor,
               cases: list[int], cycles: np.ndarray, ks: np.ndarray,
               names: list[str] | None = None) -> Any:
    """Like the paper's Fig. 9: per case a row of predicted, true and |error| fields.

    Predicted and true share a colour scale per channel (the grain size the fixed scale of
    ``deepforge_ros.grain_map``, with the limit, field A and violating nodes); saved to
    ``path`` when given. ``names``: what each case is (``case_names``), in its block's title.

    Returns:
        The ``matplotlib.figure.Figure``.
    """
    from matplotlib.figure import Figure

    from deepforge_ros.plots import TITLES, draw_fields, legend_handles
    from deepforge_ros.spec import load_spec

    spec = load_spec()
    n_rows = 3 * len(cases)
    fig = Figure(figsize=(20, 2.9 * n_rows + 0.5))
    axes = fig.subplots(n_rows, layout.N_CHANNELS, squeeze=False)
    for i, sample in enumerate(cases):
        label = (f"{names[i] + ': ' if names else ''}cycle {int(cycles[sample])}, after "
                 f"stroke {int(ks[sample])}'s wait (rows: predicted, true, |error|)")
        error = (pred[sample] - true[sample]).abs().numpy()
        for j, (kind, state) in enumerate((("predicted", pred[sample].numpy()),
                                           ("true (FE plant)", true[sample].numpy()),
                                           ("|error|", error))):
            titles = [f"{kind}: {t}" for t in TITLES]
            draw_fields(axes[3 * i + j], state, spec, titles, labels=j == 2,
                        grain_scale=kind != "|error|")
        for channel in range(layout.N_CHANNELS):  # predicted and true on one colour scale
            if channel == layout.GRAIN_SIZE:
                continue  # already on the fixed grain scale
            both = torch.stack((pred[sample, channel], true[sample, channel]))
            for j in (0, 1):
                axes[3 * i + j][channel].images[0].set_clim(float(both.min()),
                                                            float(both.max()))
        axes[3 * i][0].annotate(label, (0, 1.25), xycoords="axes fraction", fontsize=10,
                                fontweight="bold")
    fig.legend(handles=legend_handles(spec), loc="lower center", ncols=2, fontsize=9)
    # Fixed spacing: tight_layout over 72 axes (fields + colour bars) costs seconds.
    fig.subplots_adjust(left=0.035, right=0.97, bottom=0.45 / n_rows, top=1 - 0.35 / n_rows,
                        wspace=0.45, hspace=0.55)
    if path is not None:
        fig.savefig(path, dpi=90)
    return fig
