"""One self-describing soft-sensor file: weights, normalization, architecture, provenance.

Stored with ``torch.save`` as a dict of tensors and plain containers, and read back with
``torch.load(weights_only=True)``, which refuses anything that would execute code on unpickling.
``model_id`` is a content hash of the weights, the normalization ranges and the architecture:
the same network saved twice (other metrics, dates or paths) keeps its id, any weight change
gives a new one. ``load_checkpoint`` recomputes it, so a file edited by hand is caught.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import zipfile
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch

from deepforge_ros.model.data import Normalization
from deepforge_ros.model.network import DeepForgeNet, NetworkConfig
from deepforge_ros.model.uncertainty import Calibration

FORMAT = "deepforge-soft-sensor"
FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; the message names the file and the reason."""

    def __init__(self, path: Path | str, reason: str) -> None:
        super().__init__(f"checkpoint {path}: {reason}")
        self.path = Path(path)
        self.reason = reason


def _hash_tensor(digest: Any, name: str, tensor: torch.Tensor) -> None:
    value = tensor.detach().to("cpu").contiguous()
    digest.update(f"{name}|{value.dtype}|{tuple(value.shape)}|".encode())
    digest.update(value.numpy().tobytes())


def compute_model_id(state_dict: dict[str, torch.Tensor], normalization: Normalization,
                     config: NetworkConfig,
                     calibration: Calibration | dict[str, Any] | None = None) -> str:
    """16 hex digits of a SHA-256 over weights + normalization + architecture (sorted names).

    The conformal calibration, when there is one, is hashed too (as stored: its plain
    dictionary): it decides the bounds.
    """
    digest = hashlib.sha256()
    digest.update(json.dumps(config.to_dict(), sort_keys=True).encode())
    if calibration is not None:
        plain = calibration.to_dict() if isinstance(calibration, Calibration) else calibration
        digest.update(json.dumps(_plain(plain), sort_keys=True).encode())
    norm = normalization.to_dict()
    digest.update(str(norm.pop("contour_mode")).encode())
    for name in sorted(norm):
        _hash_tensor(digest, "norm." + name, norm[name])
    for name in sorted(state_dict):
        _hash_tensor(digest, "w." + name, state_dict[name])
    return digest.hexdigest()[:16]


@dataclass
class Checkpoint:
    """A loaded (or about to be saved) soft sensor."""

    network: DeepForgeNet
    normalization: Normalization
    dataset: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    model_id: str = ""
    path: Path | None = None
    created_utc: str = ""
    calibration: Calibration | None = None  # conformal bounds and alarm (``uncertainty``)

    @property
    def config(self) -> NetworkConfig:
        """The network's architecture."""
        return self.network.config


def _plain(value: Any) -> Any:
    """JSON round trip: plain dicts/lists/numbers only (weights_only accepts them)."""
    return json.loads(json.dumps(value, default=str))


def save_checkpoint(path: Path | str, network: DeepForgeNet, normalization: Normalization,
                    dataset: dict[str, Any] | None = None,
                    training: dict[str, Any] | None = None,
                    metrics: dict[str, Any] | None = None,
                    calibration: Calibration | None = None) -> str:
    """Write the checkpoint atomically (temp file + rename); return its model_id."""
    path = Path(path)
    state = {k: v.detach().to("cpu").clone() for k, v in network.state_dict().items()}
    model_id = compute_model_id(state, normalization, network.config, calibration)
    blob = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_id": model_id,
        "architecture": network.config.to_dict(),
        "state_dict": state,
        "normalization": normalization.to_dict(),
        "dataset": _plain(dataset or {}),
        "training": _plain(training or {}),
        "metrics": _plain(metrics or {}),
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "torch_version": str(torch.__version__),
    }
    if calibration is not None:
        blob["calibration"] = _plain(calibration.to_dict())
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    return model_id


def _read(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise CheckpointError(path, "file not found")
    if not path.is_file():
        raise CheckpointError(path, "not a regular file")
    if not zipfile.is_zipfile(path):
        with path.open("rb") as handle:
            head = handle.read(4)
        reason = ("empty file" if not head else
                  "truncated (zip archive cut short)" if head == b"PK\x03\x04" else
                  "not a torch checkpoint (no torch.save zip archive)")
        raise CheckpointError(path, reason)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        detail = next((line.strip() for line in str(error).splitlines()
                       if "WeightsUnpickler error" in line), str(error).splitlines()[0])
        raise CheckpointError(path, "holds objects other than tensors and plain containers, "
                              f"refused by weights_only loading ({detail})") from error
    except (RuntimeError, OSError, EOFError, ValueError, zipfile.BadZipFile) as error:
        raise CheckpointError(path, f"corrupt or truncated ({error})") from error
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(path, f"not a soft-sensor checkpoint (no format {FORMAT!r})")
    return blob


def load_checkpoint(path: Path | str, calibration: bool = True) -> Checkpoint:
    """Read, verify (format version, shapes, model_id) and build the network in eval mode.

    ``calibration=False`` leaves a stored calibration unread (its model id is still checked):
    to calibrate a checkpoint anew (``train.recalibrate``), whatever format its old one had.
    """
    path = Path(path)
    blob = _read(path)
    version = blob.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(path, f"format version {version}, this code reads "
                              f"{FORMAT_VERSION}")
    try:
        config = NetworkConfig.from_dict(dict(blob["architecture"]))
        normalization = Normalization.from_dict(dict(blob["normalization"]))
        state = blob["state_dict"]
        stored_id = str(blob["model_id"])
        raw_calibration = dict(blob["calibration"]) if "calibration" in blob else None
        parsed = (Calibration.from_dict(raw_calibration)
                  if raw_calibration is not None and calibration else None)
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(path, f"incomplete or invalid entry ({error!r})") from error
    network = DeepForgeNet(config)
    expected = network.state_dict()
    problems = [f"missing {k}" for k in expected if k not in state]
    problems += [f"unexpected {k}" for k in state if k not in expected]
    problems += [f"{k}: {tuple(state[k].shape)} != {tuple(v.shape)}"
                 for k, v in expected.items() if k in state and state[k].shape != v.shape]
    if problems:
        raise CheckpointError(path, "weights do not match the architecture: "
                              + "; ".join(problems[:5]))
    actual_id = compute_model_id(state, normalization, config, raw_calibration)
    if actual_id != stored_id:
        raise CheckpointError(path, f"model_id mismatch: stored {stored_id}, content hashes to "
                              f"{actual_id} (modified after saving?)")
    network.load_state_dict(state)
    network.eval()
    return Checkpoint(network=network, normalization=normalization,
                      dataset=dict(blob.get("dataset", {})),
                      training=dict(blob.get("training", {})),
                      metrics=dict(blob.get("metrics", {})), model_id=stored_id, path=path,
                      created_utc=str(blob.get("created_utc", "")), calibration=parsed)
