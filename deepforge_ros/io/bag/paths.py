"""Run ids and bag paths: where a recording goes and how its files are named."""

from __future__ import annotations

import secrets
from datetime import UTC, datetime
from pathlib import Path

from deepforge_ros.io.bag.format import DEFAULT_BAG_ROOT


def new_run_id(now: datetime | None = None) -> str:
    """A new run id: UTC timestamp plus 4 random hex digits, e.g. ``20261213T071500Z-3f2a``.

    Run ids sort by time; two recorders started in the same second still differ.
    """
    stamp = (now or datetime.now(UTC)).astimezone(UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}-{secrets.token_hex(2)}"


def default_bag_directory(root: Path = DEFAULT_BAG_ROOT, run_id: str | None = None) -> Path:
    """``<root>/<run-id>``: where a recording goes when no directory is given."""
    return root / (run_id or new_run_id())


def bag_file_name(directory: Path, index: int = 0) -> str:
    """rosbag2's file naming: ``<directory name>_<index>.mcap``."""
    return f"{directory.name}_{index}.mcap"
