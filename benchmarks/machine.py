"""A description of the machine a benchmark ran on, and the provenance of what it measured
(commit, dirty flag, model id, dataset hash: ``deepforge_ros.provenance``), stored beside every
recorded result."""

from __future__ import annotations

import os
import platform
from datetime import UTC, datetime
from importlib.metadata import version
from pathlib import Path
from typing import Any

from deepforge_ros.provenance import provenance


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _model(uses_model: bool, checkpoint: Path | str | None,
           model_id: str | None) -> dict[str, Any]:
    """model_id and training-set sha256 of the checkpoint (default: the shipped one)."""
    if not uses_model:
        return {}
    from deepforge_ros.model.checkpoint import load_checkpoint
    from deepforge_ros.model.inference import default_checkpoint_path

    ckpt = load_checkpoint(checkpoint or default_checkpoint_path())
    return {"model_id": model_id or ckpt.model_id, "dataset_sha256": ckpt.dataset.get("sha256"),
            "checkpoint": str(ckpt.path) if ckpt.path else None}


def describe(uses_model: bool = True, checkpoint: Path | str | None = None,
             model_id: str | None = None) -> dict[str, Any]:
    """The machine and its load, and the result's provenance (``commit``, ``dirty``,
    ``model_id``, ``dataset_sha256``: of ``checkpoint``, default the shipped soft sensor;
    ``uses_model=False`` for benchmarks without one)."""
    load = os.getloadavg()
    return {
        "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "cpu": _cpu_model(),
        "cpus": os.cpu_count(),
        "load_average_1min_at_start": round(load[0], 2),
        "python": platform.python_version(),
        "numpy": version("numpy"),
        "scipy": version("scipy"),
        "torch": version("torch"),
        **provenance(**_model(uses_model, checkpoint, model_id)),
    }
