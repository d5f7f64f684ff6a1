"""The dataset contract (deepforge_ros.dataset): validation, checksum, earlier versions."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deepforge_ros import layout
from deepforge_ros.dataset import (
    FORMAT_VERSION,
    DatasetFormatError,
    content_checksum,
    load,
    migrate,
    strategy_rows,
    write,
)
from deepforge_ros.model.data import prepare


def _arrays(n: int = 4, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "cycle_index": np.arange(n),
        "oven_temperature_c": rng.uniform(1100, 1300, n),
        "transport_time_s": rng.uniform(0, 30, n),
        "upsetting_times_s": rng.uniform(0.05, 0.15, (n, 3)),
        "wait_times_s": rng.uniform(1, 60, (n, 3)),
        "observed_contours_c": rng.uniform(900, 1200, (n, 4, 32)),
        "contours_c": rng.uniform(900, 1200, (n, 4, 32)),
        "states": rng.uniform(0, 1, (n, 3, *layout.STATE_SHAPE)),
    }


def test_write_load_round_trip_with_units_layout_and_checksum(tmp_path: Path) -> None:
    arrays = _arrays()
    meta = write(tmp_path / "d.npz", arrays, {"producer": "test", "seed": 3})
    data = load(tmp_path / "d.npz")
    assert data.format_version == FORMAT_VERSION == meta["format_version"]
    assert data.metadata["producer"] == "test" and data.metadata["seed"] == 3
    assert data.metadata["channels"] == list(layout.CHANNELS)
    assert data.metadata["channel_units"] == list(layout.CHANNEL_UNITS)
    assert data.metadata["node_layout"]["n_rows"] == 21
    assert data.metadata["units"]["wait_times_s"] == "s"
    assert data.content_sha256 == meta["content_sha256"] == content_checksum(arrays)
    np.testing.assert_array_equal(data.states, arrays["states"].astype(np.float32))
    assert data.states.dtype == np.float32 and data.cycle_index.dtype == np.int64
    assert data.below_ar3 is None and data.die_force_kn is None
    rows = data.strategy_rows()
    assert rows.shape == (4, 3, 3)
    np.testing.assert_allclose(rows[:, :, 1], arrays["wait_times_s"], rtol=1e-6)
    np.testing.assert_allclose(rows[:, 0, 2], arrays["transport_time_s"], rtol=1e-6)
    assert np.all(rows[:, 1:, 2] == 0)


def test_strategy_rows_rule() -> None:
    rows = strategy_rows([0.1, 0.12, 0.08], [5.0, 10.0, 20.0], 7.0)
    np.testing.assert_array_equal(rows, [[0.1, 5.0, 7.0], [0.12, 10.0, 0.0], [0.08, 20.0, 0.0]])


@pytest.mark.parametrize(("change", "message"), [
    (lambda a: a.pop("states"), "missing array(s) states"),
    (lambda a: a.update(extra=np.zeros(4)), "unknown array(s) extra"),
    (lambda a: a.update(states=np.zeros((4, 3, 6, 21, 10))), "states has shape"),
    (lambda a: a["contours_c"].__setitem__((0, 0, 0), np.nan), "contours_c holds NaN"),
    (lambda a: a.update(cycle_index=np.zeros(4, dtype=int)), "duplicate ids"),
    (lambda a: a["wait_times_s"].__setitem__((1, 1), -1.0), "negative times"),
    (lambda a: a.update(cycle_index=np.arange(4.0)), "cycle_index must be integer"),
])
def test_bad_arrays_are_refused_in_one_line(tmp_path: Path, change: Any, message: str) -> None:
    arrays = _arrays()
    change(arrays)
    with pytest.raises(DatasetFormatError, match=message.replace("(", r"\(").replace(")", r"\)")
                       ) as info:
        write(tmp_path / "bad.npz", arrays, {})
    assert "\n" not in str(info.value)
    assert not (tmp_path / "bad.npz").exists()


def test_changed_content_fails_the_checksum(tmp_path: Path) -> None:
    write(tmp_path / "d.npz", _arrays(), {})
    with np.load(tmp_path / "d.npz") as data:
        stored = {k: data[k] for k in data.files}
    stored["states"] = stored["states"] + np.float32(1.0)
    np.savez_compressed(tmp_path / "d.npz", **stored)
    with pytest.raises(DatasetFormatError, match="content checksum mismatch"):
        load(tmp_path / "d.npz")
    assert load(tmp_path / "d.npz", verify=False).states.shape == (4, 3, 6, 21, 11)


def _old_plant_file(path: Path, version: int) -> dict[str, Any]:
    """A file as the plant wrote it before the contract (format 2, or 1 without observed)."""
    arrays = _arrays(6, seed=1)
    if version == 1:
        arrays.pop("observed_contours_c")
    arrays["below_ar3"] = np.zeros((6, 3, 21, 11), dtype=bool)
    arrays["die_force_kn"] = np.ones((6, 3), dtype=np.float32)
    meta = {"n_cycles": 6, "seed": 1, "material_preset": "18CrNiMo7-6",
            "channels": list(layout.CHANNELS)}
    if version == 2:
        meta["format_version"] = 2
    np.savez_compressed(path, metadata=np.array(json.dumps(meta)), **arrays)
    return arrays


@pytest.mark.parametrize("version", [1, 2])
def test_earlier_plant_versions_load_and_train_inputs_build(tmp_path: Path, version: int) -> None:
    arrays = _old_plant_file(tmp_path / "old.npz", version)
    data = load(tmp_path / "old.npz")
    assert data.format_version == version
    assert data.below_ar3 is not None and data.die_force_kn is not None
    assert (data.observed_contours_c is None) == (version == 1)
    prepared = prepare(data)
    assert prepared.identity["contour_key"] == ("contours_c" if version == 1
                                                else "observed_contours_c")
    if version == 1:
        with pytest.raises(DatasetFormatError, match="version 1 has no observed contours"):
            migrate(tmp_path / "old.npz", tmp_path / "new.npz")
        return
    meta = migrate(tmp_path / "old.npz", tmp_path / "new.npz")
    new = load(tmp_path / "new.npz")
    assert new.format_version == FORMAT_VERSION and meta["migrated_from_version"] == 2
    np.testing.assert_array_equal(new.states, arrays["states"].astype(np.float32))
    np.testing.assert_array_equal(new.below_ar3, arrays["below_ar3"])


def test_unreadable_files_are_one_line_errors(tmp_path: Path) -> None:
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    for path, message in ((tmp_path / "missing.npz", "cannot read dataset"),
                          (tmp_path / "junk.npz", "cannot read dataset")):
        with pytest.raises(DatasetFormatError, match=message) as info:
            load(path)
        assert "\n" not in str(info.value)
    np.savez(tmp_path / "nometa.npz", states=np.zeros(3))
    with pytest.raises(DatasetFormatError, match="not a dataset"):
        load(tmp_path / "nometa.npz")
    np.savez(tmp_path / "future.npz", metadata=np.array(json.dumps(
        {"format": "deepforge-dataset", "format_version": 99})), **_arrays())
    with pytest.raises(DatasetFormatError, match="format version 99 is not readable"):
        load(tmp_path / "future.npz")
