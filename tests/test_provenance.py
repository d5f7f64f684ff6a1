"""Provenance of recorded results: commit, dirty flag, model id and dataset hash."""

from __future__ import annotations

import subprocess
from pathlib import Path

from deepforge_ros.model.checkpoint import load_checkpoint
from deepforge_ros.model.inference import default_checkpoint_path
from deepforge_ros.provenance import git_state, provenance


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True,
                          text=True, timeout=30).stdout.strip()


def test_dirty_flag_follows_git_status(tmp_path: Path) -> None:
    _git(tmp_path, "init", "-q")
    (tmp_path / "a.txt").write_text("1")
    _git(tmp_path, "add", "a.txt")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "x")
    state = git_state(tmp_path)
    assert state["commit"] == _git(tmp_path, "rev-parse", "HEAD") and state["dirty"] is False
    (tmp_path / "a.txt").write_text("2")
    assert git_state(tmp_path)["dirty"] is True
    (tmp_path / "a.txt").write_text("1")
    (tmp_path / "new.txt").write_text("untracked counts too")
    assert git_state(tmp_path) == {**state, "dirty": True, "dirty_paths": 1}
    outside = git_state(Path("/"))
    assert outside["commit"] == "unknown" and outside["dirty"] is None


def test_model_and_dataset_are_recorded_as_given() -> None:
    ckpt = load_checkpoint(default_checkpoint_path())
    record = provenance(ckpt.model_id, ckpt.dataset["sha256"], command="x")
    assert record["model_id"] == ckpt.model_id
    assert record["dataset_sha256"] == ckpt.dataset["sha256"]
    assert {"commit", "dirty", "dirty_paths", "date_utc"} <= set(record)
    assert record["command"] == "x"
    plain = provenance()
    assert plain["model_id"] is None and plain["dataset_sha256"] is None


def test_every_recorded_result_names_its_code_model_and_data() -> None:
    """Each results file holds a provenance block (``machine`` in benchmarks, ``provenance`` or
    ``machine`` in docs/results) with the commit, the dirty flag, the model id and the dataset
    hash keys; a value may be None only where it was not recorded or does not apply."""
    import json

    root = Path(__file__).resolve().parents[1]
    files = sorted((root / "benchmarks" / "results").glob("*.json")) + sorted(
        (root / "docs" / "results").glob("*.json"))
    assert len(files) >= 10
    for path in files:
        record = json.loads(path.read_text())
        block = record.get("provenance") or record.get("machine")
        assert isinstance(block, dict), f"{path.name}: no provenance block"
        missing = {"commit", "dirty", "model_id", "dataset_sha256"} - set(block)
        assert not missing, f"{path.name}: provenance lacks {sorted(missing)}"
        assert len(str(block["commit"])) >= 7, f"{path.name}: commit {block['commit']!r}"
