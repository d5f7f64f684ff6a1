"""Provenance of a recorded result: the code, whether it was committed, the model, the data.

Every writer of a recorded result (``benchmarks/results/*.json``, ``docs/results/*.json``, a
closed-loop ``--output`` report) stores ``provenance(...)`` beside its numbers, so that a result
names the commit it was measured on, whether the working tree differed from that commit
(``dirty``: ``git status --porcelain`` not empty, untracked files included), the soft sensor's
``model_id`` and the sha256 of the dataset that model was trained on (or that was evaluated).
Plain Python (no model, no ROS); git is asked once per call, its absence reads as
``unknown``.
"""

from __future__ import annotations

import subprocess
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

_ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str, cwd: Path = _ROOT) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=30,
                             check=False, cwd=cwd)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def git_state(cwd: Path = _ROOT) -> dict[str, Any]:
    """The source tree's state: the commit and whether the tree differs from it.

    Returns:
        ``commit`` (full sha or ``unknown``), ``dirty`` (bool, or None outside a repository)
        and ``dirty_paths`` (how many entries ``git status --porcelain`` lists).
    """
    head = _git("rev-parse", "HEAD", cwd=cwd)
    status = _git("status", "--porcelain", cwd=cwd)
    lines = [line for line in (status or "").splitlines() if line.strip()]
    return {"commit": head.strip() if head else "unknown",
            "dirty": None if status is None else bool(lines),
            "dirty_paths": len(lines)}


def provenance(model_id: str | None = None, dataset_sha256: str | None = None,
               **extra: Any) -> dict[str, Any]:
    """The provenance block of a recorded result.

    Args:
        model_id: the soft sensor's id (None: the result involves no soft sensor).
        dataset_sha256: sha256 of the dataset the model was trained on (or evaluated on).
        **extra: further keys to record (e.g. the command line, the checkpoint's path).

    Returns:
        ``{"commit", "dirty", "dirty_paths", "model_id", "dataset_sha256", "date_utc", ...}``.
    """
    return {**git_state(), "model_id": model_id, "dataset_sha256": dataset_sha256,
            "date_utc": datetime.now(UTC).isoformat(timespec="seconds"), **extra}


__all__ = ["git_state", "provenance"]
