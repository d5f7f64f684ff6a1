"""Training of the soft sensor: MAE on normalized outputs, Adam, early stopping, resumable.

Reproducible from its seed: the weights come from ``build_network(seed)``, dropout draws from
the global torch generator seeded with ``seed``, shuffling and augmentation from a separate
generator seeded with ``seed + 1``; deterministic algorithms are on during training. Bit-identical
reruns also need the same torch build and thread count (``num_threads`` is recorded).

After every epoch ``<output>.resume.pt`` holds the model, optimizer, scheduler, both generator
states, the best weights so far and the history; ``resume=True`` continues from it exactly as if
the run had not stopped (same settings required; ``epochs`` may be raised). It stays after the
run so that a finished run can be extended; delete it when no longer needed. It is about 4x the
checkpoint and also ends in ``.pt``: train into a work directory and copy only the checkpoint to
``deepforge_ros/models/`` (whose ``*.pt`` files setup.py installs).
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from deepforge_ros import layout
from deepforge_ros.dataset import Dataset
from deepforge_ros.model import evaluate as evaluation
from deepforge_ros.model.checkpoint import Checkpoint, save_checkpoint
from deepforge_ros.model.data import (
    Augmentation,
    ContourNorm,
    Normalization,
    Prepared,
    TensorSet,
    prepare,
)
from deepforge_ros.model.network import (
    N_OUTPUTS,
    DeepForgeNet,
    NetworkConfig,
    build_network,
    parameter_count,
)
from deepforge_ros.model.uncertainty import Calibration, calibrate

LrSchedule = Literal["none", "plateau", "cosine"]
RESUME_FORMAT = "deepforge-train-resume"
RESUME_VERSION = 1


@dataclass(frozen=True)
class TrainSettings:
    """Everything that determines a training run (stored in the checkpoint).

    Defaults are the paper's (batch 128, Adam lr 1e-3, 1000 epochs, 80/10/10 split); early
    stopping with ``patience`` epochs on the validation loss keeps the best weights.
    """

    epochs: int = 1000
    batch_size: int = 128
    lr: float = 1e-3
    seed: int = 0
    patience: int = 100
    min_delta: float = 0.0  # an improvement must beat the best by more than this
    split_seed: int = 0
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    contour_key: str | None = None  # None: observed_contours_c if present, else contours_c
    contour_mode: ContourNorm = "global"
    noise_max_k: float = 5.0
    p_missing: float = 0.1
    weight_decay: float = 0.0
    lr_schedule: LrSchedule = "none"
    lr_factor: float = 0.5  # plateau: multiply the lr by this ...
    lr_patience: int = 20  # ... after this many epochs without improvement
    lr_min: float = 1e-5  # floor of plateau and cosine
    num_threads: int = 1  # 2 ran 3x slower than 1 while the other core was busy
    # Per-channel weights of the MAE (layout.CHANNELS order); all 1 is the paper's plain MAE.
    # The loss is their weighted mean, so equal weights of any size give the same loss.
    loss_weights: tuple[float, ...] = (1.0,) * layout.N_CHANNELS
    # Weight of the contour head's MAE (its 32 outputs against the 1386 fields' mean); the
    # scale head learns from a Laplace likelihood on detached features and moves nothing else.
    contour_loss_weight: float = 0.1

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.patience < 1:
            raise ValueError("epochs, batch_size and patience must be >= 1")
        if self.lr <= 0 or not 0 <= self.p_missing < 1 or self.noise_max_k < 0:
            raise ValueError("lr must be > 0, p_missing in [0, 1), noise_max_k >= 0")
        if self.lr_schedule not in ("none", "plateau", "cosine"):
            raise ValueError(f"unknown lr_schedule {self.lr_schedule!r}")
        object.__setattr__(self, "fractions", tuple(float(f) for f in self.fractions))
        weights = tuple(float(w) for w in self.loss_weights)
        if (len(weights) != layout.N_CHANNELS or not all(math.isfinite(w) and w > 0
                                                          for w in weights)):
            raise ValueError(f"loss_weights must be {layout.N_CHANNELS} finite values > 0 "
                             f"({', '.join(layout.CHANNELS)}), got {self.loss_weights}")
        object.__setattr__(self, "loss_weights", weights)

    def channel_weights(self) -> torch.Tensor:
        """(6, 1, 1) loss weights scaled to mean 1, to broadcast over (B, 6, 21, 11)."""
        weights = torch.tensor(self.loss_weights, dtype=torch.float32)
        return (weights / weights.mean())[:, None, None]

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (stored in the checkpoint's training record)."""
        out = asdict(self)
        out["fractions"] = list(self.fractions)
        out["loss_weights"] = list(self.loss_weights)
        return out

    def must_match_on_resume(self) -> dict[str, Any]:
        """Settings a resumed run must share (epochs may grow, except for cosine)."""
        out = self.to_dict()
        if self.lr_schedule != "cosine":
            out.pop("epochs")
        return out


@dataclass
class TrainResult:
    """What a run produced."""

    checkpoint: Path
    model_id: str
    best_epoch: int
    best_val_loss: float
    epochs_run: int
    stopped_early: bool
    seconds_per_epoch: float
    history: list[dict[str, float]] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)


def resume_path(output: Path | str) -> Path:
    """The resume file of a checkpoint path: ``<output>.resume.pt``, next to it."""
    output = Path(output)
    return output.with_name(output.name + ".resume.pt")


def history_paths(output: Path | str) -> tuple[Path, Path]:
    """(CSV, PNG) of the loss curves, next to the checkpoint."""
    output = Path(output)
    stem = output.with_suffix("") if output.suffix else output
    return stem.with_name(stem.name + ".loss.csv"), stem.with_name(stem.name + ".loss.png")


def mean_loss(network: DeepForgeNet, tensors: TensorSet, batch_size: int = 1024,
              weights: torch.Tensor | None = None) -> float:
    """The training loss without augmentation, in eval mode.

    It is the MAE on normalized outputs, each channel weighted by ``weights`` ((6, 1, 1),
    mean 1; None: unweighted).
    """
    if len(tensors) == 0:
        return math.nan
    network.eval()
    total = 0.0
    with torch.inference_mode():
        for start in range(0, len(tensors), batch_size):
            stop = start + batch_size
            pred = network(tensors.contours[start:stop], tensors.strategy[start:stop])
            error = (pred - tensors.targets[start:stop]).abs()
            total += float((error if weights is None else error * weights).sum())
    return total / tensors.targets.numel()


def _heads_loss(network: DeepForgeNet, data: TensorSet, batch: torch.Tensor,
                augmentation: Augmentation, norm: Normalization, generator: torch.Generator,
                weights: torch.Tensor, contour_weight: float) -> torch.Tensor:
    """The loss of a network with the contour and scale heads, on one augmented batch.

    The fields' weighted MAE (the paper's loss), plus ``contour_weight`` x the contour head's
    MAE against the noise-free next contour, plus the Laplace negative log-likelihood of the
    scales given the (detached) predictions; the contour's scale sees the next contour with
    the batch's IR noise, as the camera will measure it.
    """
    noisy, sigma = augmentation.apply_with_sigma(data.contours[batch],
                                                 data.contour_present[batch], norm, generator)
    out = network.forward_all(noisy, data.strategy[batch])
    targets = data.targets[batch]
    loss = ((out.states - targets).abs() * weights).mean()
    if out.contour is not None:
        target_contour = data.next_contour[batch]
        loss = loss + contour_weight * (out.contour - target_contour).abs().mean()
        measured = target_contour + torch.randn(target_contour.shape, generator=generator) \
            * sigma[:, :, 0] / norm.contour_scale()
        if out.contour_scale is not None:
            loss = loss + _laplace_nll(out.contour.detach(), out.contour_scale, measured)
    if out.state_scale is not None:
        loss = loss + _laplace_nll(out.states.detach(), out.state_scale, targets)
    return loss


def _laplace_nll(mean: torch.Tensor, scale: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean negative log-likelihood of a Laplace distribution (up to log 2)."""
    return ((target - mean).abs() / scale + torch.log(scale)).mean()


def calibrate_network(network: DeepForgeNet, data: TensorSet, norm: Normalization,
                      noise_max_k: float, seed: int) -> Calibration:
    """Split-conformal calibration of a network's bounds and alarm on held-out samples.

    The inputs and the measured next contour carry IR noise as in training (sigma uniform in
    [0, ``noise_max_k``] per sample, seeded), no missing contours
    (``evaluate.heads_physical``).
    """
    from deepforge_ros.spec import load_spec

    heads = evaluation.heads_physical(network, data, norm, noise_max_k, seed)
    return calibrate(data.samples.targets, heads.states, heads.scale, heads.measured_contour_c,
                     heads.contour_c, heads.contour_scale_k, data.samples.k, load_spec().mask,
                     n_cycles=len(np.unique(data.samples.cycle)), noise_max_k=noise_max_k)


def point_model_id(checkpoint: Checkpoint) -> str:
    """The model id of a checkpoint's point predictor alone (the paper network inside it).

    A network with heads whose point predictor came from another checkpoint
    (``train_heads``) has that checkpoint's id here: its fields are that model's.
    """
    from deepforge_ros.model.checkpoint import compute_model_id

    config = replace(checkpoint.config, contour_head=False, scale_rank=0)
    state = {k: v for k, v in checkpoint.network.state_dict().items()
             if not k.startswith("scale.")}
    last = f"head.{len(checkpoint.network.head) - 1}"
    state[f"{last}.weight"] = state[f"{last}.weight"][:N_OUTPUTS]
    state[f"{last}.bias"] = state[f"{last}.bias"][:N_OUTPUTS]
    return compute_model_id(state, checkpoint.normalization, config)


def train_heads(base: Path | str, dataset: Path | str, output: Path | str, epochs: int = 300,
                scale_rank: int = 32, lr: float = 1e-3, seed: int = 0,
                settings: TrainSettings | None = None, progress: bool = True,
                onnx: bool = False) -> TrainResult:
    """Give a trained point predictor the contour and scale heads, trained on other cycles.

    The base checkpoint's network predicts the fields, bit for bit as before: its weights are
    frozen (eval mode, no dropout). Only the new heads learn, on ``dataset`` (typically cycles
    across presses, ``--plant-variation training``): the contour head (32 new rows of the last
    layer) the next contour, the scale head the Laplace scales of the base network's own errors
    there. So the point prediction keeps the accuracy it has on the plant it was trained on,
    and the bounds learn how far it can be off on the presses the dataset spans. The
    calibration is then done on the dataset's validation split (``calibrate_network``; use
    ``recalibrate`` with cycles of their own for a clean one).

    Raises:
        ValueError: the base network already has heads, or the dataset is unusable.
    """
    from deepforge_ros.model.checkpoint import load_checkpoint

    settings = replace(settings or TrainSettings(), epochs=epochs, lr=lr, seed=seed,
                       patience=epochs, lr_schedule="cosine")
    base_ckpt = load_checkpoint(base)
    if base_ckpt.config.contour_head or base_ckpt.config.scale_rank:
        raise ValueError(f"{base}: the network has heads already")
    config = replace(base_ckpt.config, contour_head=True, scale_rank=scale_rank)
    norm = base_ckpt.normalization
    data = prepare(dataset, settings.contour_key, settings.split_seed, settings.fractions,
                   normalization=norm)
    network = build_network(config, seed)
    fresh = network.state_dict()
    weights = dict(base_ckpt.network.state_dict())
    last = f"head.{len(network.head) - 1}"
    for name in (f"{last}.weight", f"{last}.bias"):  # the fields' rows, then new contour rows
        weights[name] = torch.cat((weights[name], fresh[name][N_OUTPUTS:]))
    weights.update({k: v for k, v in fresh.items() if k.startswith("scale.")})
    network.load_state_dict(weights)
    network.eval()  # the frozen point predictor runs as at inference: no dropout
    out_layer = network.head[-1]
    assert network.scale is not None and isinstance(out_layer, torch.nn.Linear)
    trained = [out_layer.weight, out_layer.bias, *network.scale.parameters()]
    for parameter in network.parameters():
        parameter.requires_grad_(any(parameter is t for t in trained))
    keep = torch.zeros(config.n_head_outputs, 1)
    keep[N_OUTPUTS:] = 1.0  # only the contour rows of the shared last layer learn
    out_layer.weight.register_hook(lambda grad: grad * keep)
    out_layer.bias.register_hook(lambda grad: grad * keep[:, 0])
    optimizer = torch.optim.Adam(trained, lr=lr)
    scheduler = _scheduler(optimizer, settings)
    generator = torch.Generator().manual_seed(seed + 1)
    augmentation = Augmentation(settings.noise_max_k, settings.p_missing)
    train_set, val_set = data.splits["train"], data.splits["val"]
    weights_c = settings.channel_weights()
    history: list[dict[str, float]] = []
    threads = torch.get_num_threads()
    torch.set_num_threads(settings.num_threads)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=epochs, unit="epoch", desc="heads")
    try:
        for epoch in range(epochs):
            clock = time.perf_counter()
            total = 0.0
            for batch in torch.randperm(len(train_set), generator=generator).split(
                    settings.batch_size):
                loss = _heads_loss(network, train_set, batch, augmentation, norm, generator,
                                   weights_c, 1.0)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                total += float(loss.detach()) * len(batch)
            if scheduler is not None:
                scheduler.step()
            history.append({"epoch": epoch + 1, "train_loss": total / len(train_set),
                            "val_loss": mean_loss(network, val_set, weights=weights_c),
                            "lr": optimizer.param_groups[0]["lr"],
                            "seconds": time.perf_counter() - clock})
            if bar is not None:
                bar.set_postfix(loss=f"{history[-1]['train_loss']:.4f}", refresh=False)
                bar.update(1)
    finally:
        torch.set_num_threads(threads)
        if bar is not None:
            bar.close()
    for parameter in network.parameters():
        parameter.requires_grad_(False)
    calibration = calibrate_network(network, val_set, norm, settings.noise_max_k, seed + 2)
    metrics: dict[str, Any] = {"point_prediction": base_ckpt.metrics}
    for split in ("val", "test"):
        if len(data.splits[split]):
            metrics[f"heads_dataset_{split}"] = evaluation.summary(network, data.splits[split],
                                                                   norm)
    seconds = [h["seconds"] for h in history]
    training = {
        **base_ckpt.training,
        "point_model_id": base_ckpt.model_id,
        "heads": {**settings.to_dict(), "scale_rank": scale_rank,
                  "epochs_run": len(history), "dataset": data.identity,
                  "seconds_per_epoch_median": float(np.median(seconds)),
                  "loss": "contour MAE + Laplace NLL of the scales, the point predictor frozen",
                  "history_final": history[-1]},
        "parameters": parameter_count(network),
    }
    output = Path(output)
    model_id = save_checkpoint(output, network, norm, dataset=base_ckpt.dataset,
                               training=training, metrics=metrics, calibration=calibration)
    write_history(output, history, "heads on a frozen point predictor")
    if onnx:
        from deepforge_ros.model.onnx_runtime import export_onnx, sidecar_path

        export_onnx(network, model_id, sidecar_path(output))
    return TrainResult(checkpoint=output, model_id=model_id, best_epoch=len(history),
                       best_val_loss=history[-1]["val_loss"], epochs_run=len(history),
                       stopped_early=False, seconds_per_epoch=float(np.median(seconds)),
                       history=history, metrics=metrics)


def recalibrate(checkpoint: Path | str, dataset: Path | str, output: Path | str,
                split: str = "all", seed: int = 0, onnx: bool = True) -> Checkpoint:
    """Calibrate a checkpoint's bounds and alarm anew on held-out cycles, and save it.

    The network and normalization are the checkpoint's; the calibration is computed on
    ``split`` of ``dataset`` (default every cycle: a set of its own, never trained on nor used
    for early stopping), with the training's IR noise (``calibrate_network``). The new
    checkpoint has a new model id (the calibration is part of it) and records where its
    calibration came from; ``onnx`` writes its sidecar.

    Raises:
        ValueError: a network without the heads, an unknown split, or a split of no cycles.
    """
    from deepforge_ros.model.checkpoint import load_checkpoint

    ckpt = load_checkpoint(checkpoint, calibration=False)
    if not ckpt.config.has_uncertainty:
        raise ValueError(f"{checkpoint}: the network has no contour and scale heads")
    noise = float(ckpt.training.get("noise_max_k", TrainSettings().noise_max_k))
    data, tensors = evaluation.checkpoint_split(ckpt, dataset, split)
    if data.identity["sha256"] == ckpt.dataset.get("sha256") and split in ("all", "train"):
        raise ValueError("calibrating on cycles the network was trained on gives bounds that "
                         "are too narrow: use another dataset, or its val / test split")
    calibration = calibrate_network(ckpt.network, tensors, ckpt.normalization, noise, seed)
    record = {"dataset": data.identity["path"], "sha256": data.identity["sha256"],
              "split": split, "seed": seed, "samples": len(tensors),
              "replaces_model_id": ckpt.model_id}
    metrics = dict(ckpt.metrics, calibration=record)
    save_checkpoint(output, ckpt.network, ckpt.normalization, dataset=ckpt.dataset,
                    training=ckpt.training, metrics=metrics, calibration=calibration)
    fresh = load_checkpoint(output)
    if onnx:
        from deepforge_ros.model.onnx_runtime import export_onnx, sidecar_path

        export_onnx(fresh.network, fresh.model_id, sidecar_path(output))
    return fresh


def _scheduler(optimizer: torch.optim.Optimizer, settings: TrainSettings) -> Any:
    if settings.lr_schedule == "plateau":
        return torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, factor=settings.lr_factor, patience=settings.lr_patience,
            min_lr=settings.lr_min)
    if settings.lr_schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizer, T_max=settings.epochs, eta_min=settings.lr_min)
    return None


def _copy_state(network: DeepForgeNet) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in network.state_dict().items()}


def _save_resume(path: Path, blob: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def _load_resume(path: Path, settings: TrainSettings, config: NetworkConfig,
                 dataset_sha: str) -> dict[str, Any]:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # any unreadable file gets the same message
        raise ValueError(f"cannot read resume state {path}: {error}") from error
    if not isinstance(blob, dict) or blob.get("format") != RESUME_FORMAT:
        raise ValueError(f"{path} is not a training resume state")
    if blob.get("format_version") != RESUME_VERSION:
        raise ValueError(f"{path}: resume format {blob.get('format_version')} != "
                         f"{RESUME_VERSION}")
    stored = TrainSettings(**{**blob["settings"],
                              "fractions": tuple(blob["settings"]["fractions"])})
    mismatched = [k for k, v in settings.must_match_on_resume().items()
                  if stored.must_match_on_resume().get(k) != v]
    if mismatched:
        raise ValueError(f"{path} was written with other settings ({', '.join(mismatched)}); "
                         "resume with the same ones or start afresh")
    if blob["architecture"] != config.to_dict():
        raise ValueError(f"{path} was written for another architecture")
    if blob["dataset_sha256"] != dataset_sha:
        raise ValueError(f"{path} was written for another dataset "
                         f"(sha256 {blob['dataset_sha256'][:12]}...)")
    return blob


def write_history(output: Path | str, history: list[dict[str, float]],
                  title: str = "") -> tuple[Path, Path]:
    """Write the loss curves as CSV and PNG (log scale) next to the checkpoint.

    ``title`` goes above the plot (the channel weights of a weighted loss).
    """
    csv_path, png_path = history_paths(output)
    if not history:
        return csv_path, png_path
    with csv_path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(history[0]))
        writer.writeheader()
        writer.writerows(history)
    from deepforge_ros.plots import plt

    fig, ax = plt.subplots(figsize=(7, 4))
    epochs = [h["epoch"] for h in history]
    train_loss = [h["train_loss"] for h in history]
    if min(train_loss) > 0:
        ax.semilogy(epochs, train_loss, label="train (augmented)")
    else:
        # With the uncertainty heads the training loss adds a negative log-likelihood (it
        # goes below 0): it gets its own linear axis; validation stays the fields' MAE.
        ax.set_yscale("log")
        twin = ax.twinx()
        twin.plot(epochs, train_loss, color="C0", alpha=0.6,
                  label="train (augmented): MAE + contour MAE + Laplace NLL")
        twin.set_ylabel("training loss (right)")
        twin.legend(loc="upper center", fontsize=8)
    ax.semilogy(epochs, [h["val_loss"] for h in history], color="C1", label="validation")
    best = min(history, key=lambda h: h["val_loss"])
    ax.axvline(best["epoch"], color="grey", linestyle=":", label=f"best (epoch {best['epoch']})")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MAE of normalized outputs")
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return csv_path, png_path


def train(
    dataset_path: Path | str | Dataset,
    output: Path | str,
    epochs: int = 1000,
    batch_size: int = 128,
    lr: float = 1e-3,
    seed: int = 0,
    patience: int = 100,
    *,
    resume: bool = False,
    config: NetworkConfig | None = None,
    settings: TrainSettings | None = None,
    progress: bool = True,
    prepared: Prepared | None = None,
    onnx: bool = False,
) -> TrainResult:
    """Train, keep the best validation weights, write the checkpoint and the loss curves.

    ``settings`` (if given) supplies the other options; the explicit arguments override its
    epochs, batch size, lr, seed and patience. ``prepared`` skips loading the dataset again
    (tests, sweeps); it must come from ``dataset_path``. ``onnx`` also writes the ONNX sidecar
    (``onnx_runtime``, about 10 s), what ``deepforge train`` does.
    """
    base = settings or TrainSettings()
    settings = replace(base, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                       patience=patience)
    config = config or NetworkConfig()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    data = prepared or prepare(dataset_path, settings.contour_key, settings.split_seed,
                               settings.fractions, settings.contour_mode)
    train_set, val_set = data.splits["train"], data.splits["val"]
    dataset_sha = str(data.identity["sha256"])
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(settings.num_threads)
    torch.use_deterministic_algorithms(True)
    try:
        result = _run(settings, config, output, data, train_set, val_set, dataset_sha, resume,
                      progress)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)
    if onnx:
        from deepforge_ros.model.checkpoint import load_checkpoint
        from deepforge_ros.model.onnx_runtime import export_onnx, sidecar_path

        export_onnx(load_checkpoint(output).network, result.model_id, sidecar_path(output))
    return result


def _run(settings: TrainSettings, config: NetworkConfig, output: Path, data: Prepared,
         train_set: TensorSet, val_set: TensorSet, dataset_sha: str, resume: bool,
         progress: bool) -> TrainResult:
    norm = data.normalization
    augmentation = Augmentation(settings.noise_max_k, settings.p_missing)
    network = build_network(config, settings.seed)
    # The fused CPU kernel is about 2.5x faster than the default loop for 3 M parameters.
    optimizer = torch.optim.Adam(network.parameters(), lr=settings.lr,
                                 weight_decay=settings.weight_decay, fused=True)
    scheduler = _scheduler(optimizer, settings)
    torch.manual_seed(settings.seed)  # dropout
    generator = torch.Generator().manual_seed(settings.seed + 1)  # shuffling, augmentation
    start_epoch, best_val, best_epoch, bad_epochs = 0, math.inf, 0, 0
    best_state = _copy_state(network)
    history: list[dict[str, float]] = []
    state_path = resume_path(output)
    if resume and state_path.exists():
        blob = _load_resume(state_path, settings, config, dataset_sha)
        network.load_state_dict(blob["model"])
        optimizer.load_state_dict(blob["optimizer"])
        if scheduler is not None:
            scheduler.load_state_dict(blob["scheduler"])
        torch.set_rng_state(blob["torch_rng"])
        generator.set_state(blob["generator"])
        start_epoch, best_val = int(blob["epoch"]), float(blob["best_val"])
        best_epoch, bad_epochs = int(blob["best_epoch"]), int(blob["bad_epochs"])
        best_state, history = blob["best_state"], list(blob["history"])
    elif resume:
        raise FileNotFoundError(f"--resume: no resume state {state_path}")
    stopped_early = bad_epochs >= settings.patience
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=settings.epochs, initial=start_epoch, unit="epoch", desc="train")
    n_train = len(train_set)
    weights = settings.channel_weights()
    heads = config.contour_head or config.scale_rank > 0
    for epoch in range(start_epoch, settings.epochs):
        if stopped_early:
            break
        clock = time.perf_counter()
        network.train()
        total = 0.0
        for batch in torch.randperm(n_train, generator=generator).split(settings.batch_size):
            if heads:
                loss = _heads_loss(network, train_set, batch, augmentation, norm, generator,
                                   weights, settings.contour_loss_weight)
            else:
                contours = augmentation.apply(train_set.contours[batch],
                                              train_set.contour_present[batch], norm,
                                              generator)
                pred = network(contours, train_set.strategy[batch])
                loss = ((pred - train_set.targets[batch]).abs() * weights).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(batch)
        val_loss = mean_loss(network, val_set, weights=weights)
        lr_now = optimizer.param_groups[0]["lr"]
        if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
            scheduler.step(val_loss)
        elif scheduler is not None:
            scheduler.step()
        if val_loss < best_val - settings.min_delta:
            best_val, best_epoch, bad_epochs = val_loss, epoch + 1, 0
            best_state = _copy_state(network)
        else:
            bad_epochs += 1
        stopped_early = bad_epochs >= settings.patience
        history.append({"epoch": epoch + 1, "train_loss": total / max(n_train, 1),
                        "val_loss": val_loss, "lr": lr_now,
                        "seconds": time.perf_counter() - clock})
        _save_resume(state_path, {
            "format": RESUME_FORMAT, "format_version": RESUME_VERSION, "epoch": epoch + 1,
            "model": network.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "torch_rng": torch.get_rng_state(), "generator": generator.get_state(),
            "best_val": best_val, "best_epoch": best_epoch, "bad_epochs": bad_epochs,
            "best_state": best_state, "history": history, "settings": settings.to_dict(),
            "architecture": config.to_dict(), "dataset_sha256": dataset_sha,
        })
        if bar is not None:
            bar.set_postfix(train=f"{history[-1]['train_loss']:.4f}", val=f"{val_loss:.4f}",
                            best=f"{best_val:.4f}", refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()
    network.load_state_dict(best_state)
    network.eval()
    calibration = None
    if config.has_uncertainty and len(val_set):
        calibration = calibrate_network(network, val_set, norm, settings.noise_max_k,
                                        seed=settings.seed + 2)
    metrics: dict[str, Any] = {"best_val_loss": best_val, "best_epoch": best_epoch}
    for split in ("val", "test"):
        if len(data.splits[split]):
            metrics[split] = evaluation.summary(network, data.splits[split], norm)
    seconds = [h["seconds"] for h in history]
    training = {
        **settings.to_dict(),
        "epochs_run": len(history),
        "stopped_early": stopped_early,
        "seconds_per_epoch_median": float(np.median(seconds)) if seconds else math.nan,
        "parameters": parameter_count(network),
        "n_samples": {name: len(s) for name, s in data.splits.items()},
        "torch_version": str(torch.__version__),
        "loss": "MAE of min-max normalized outputs, channels weighted by loss_weights",
        "optimizer": "Adam (fused)",
        "history_final": history[-1] if history else {},
    }
    model_id = save_checkpoint(output, network, norm, dataset=data.identity, training=training,
                               metrics=metrics, calibration=calibration)
    weighted = {name: w for name, w in zip(layout.CHANNELS, settings.loss_weights, strict=True)
                if w != 1.0}
    write_history(output, history, "loss weights: " + ", ".join(
        f"{name} x{w:g}" for name, w in weighted.items()) if weighted else "")
    return TrainResult(checkpoint=output, model_id=model_id, best_epoch=best_epoch,
                       best_val_loss=best_val, epochs_run=len(history),
                       stopped_early=stopped_early,
                       seconds_per_epoch=training["seconds_per_epoch_median"],
                       history=history, metrics=metrics)
