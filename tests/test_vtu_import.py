"""FE import round trip: plant cycles -> VTU time series -> import -> the same dataset.

Tolerance: the imported samples equal the plant's to 1e-5 of each channel's range (they are
bitwise equal here: the material nodes are mesh nodes of the export, and interpolation at a
node returns its value); on a re-cut mesh (triangles, mm, kelvin, other array names) to 1e-4.
Evaluation of the shipped model on the imported set reproduces its metrics to 1e-6 relative.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deepforge_ros import layout
from deepforge_ros.dataset import load, write
from deepforge_ros.dataset.vtu import FEImportError, ImportSettings, import_series
from deepforge_ros.model.evaluate import evaluate
from deepforge_ros.model.inference import default_checkpoint_path
from sim_plant.dataset import sample_strategies
from sim_plant.vtu_export import dataset_arrays, export_cycles

N_CYCLES = 3


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("fe")
    results = export_cycles(root / "fe", sample_strategies(N_CYCLES, 11))
    write(root / "plant.npz", dataset_arrays(results), {"producer": "sim_plant"})
    import_series(root / "fe" / "cycles.csv", root / "imported.npz")
    return {"root": root, "plant": root / "plant.npz", "imported": root / "imported.npz",
            "manifest": root / "fe" / "cycles.csv"}


def _ranges(states: np.ndarray) -> np.ndarray:
    return np.maximum(np.ptp(states, axis=(0, 1, 3, 4)), 1e-6)


def test_round_trip_gives_the_plant_samples(exported: dict[str, Path]) -> None:
    plant, imported = load(exported["plant"]), load(exported["imported"])
    assert imported.metadata["producer"] == "vtu-import" and len(imported) == N_CYCLES
    np.testing.assert_array_equal(imported.cycle_index, plant.cycle_index)
    for name in ("oven_temperature_c", "transport_time_s", "upsetting_times_s", "wait_times_s"):
        np.testing.assert_array_equal(getattr(imported, name), getattr(plant, name))
    err = np.abs(imported.states - plant.states).max(axis=(0, 1, 3, 4))
    assert np.all(err <= 1e-5 * _ranges(plant.states)), err
    assert imported.observed_contours_c is not None and plant.observed_contours_c is not None
    np.testing.assert_allclose(imported.observed_contours_c, plant.observed_contours_c,
                               atol=1e-3)
    np.testing.assert_allclose(imported.contours_c, plant.contours_c, atol=1e-3)
    # Folding: after stroke 3 the observed contour is not the nodal one (a real check of the
    # sampling rule, not a copy of the node temperatures).
    assert np.abs(plant.observed_contours_c[:, 3] - plant.contours_c[:, 3]).max() > 1.0


def _recut(src: Path, dst: Path) -> None:
    """The same series as triangles, lengths in mm, temperature in K, Abaqus-like names."""
    import meshio

    dst.mkdir()
    for pvd in src.glob("*.pvd"):
        (dst / pvd.name).write_text(pvd.read_text())
    for vtu in src.glob("*/*.vtu"):
        mesh = meshio.vtu.read(str(vtu))
        quads = mesh.cells_dict["quad"]
        # Alternate the diagonal so that no material node relies on one cut only.
        flip = (np.arange(len(quads)) % 2).astype(bool)
        tri = np.concatenate([np.where(flip[:, None], quads[:, [0, 1, 2]], quads[:, [0, 1, 3]]),
                              np.where(flip[:, None], quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])])
        data = mesh.point_data
        out = meshio.Mesh(mesh.points * 1000.0, [("triangle", tri)], point_data={
            "NT11": data["temperature"] + 273.15, "U": data["displacement"] * 1000.0,
            "PEEQ": data["equivalent_plastic_strain"], "SDV1": data["recrystallized_fraction"],
            "SDV2": data["grain_size"]})
        (dst / vtu.parent.name).mkdir(exist_ok=True)
        meshio.vtu.write(str(dst / vtu.parent.name / vtu.name), out)
    text = (src / "cycles.csv").read_text()
    (dst / "cycles.csv").write_text(text)


def test_other_mesh_units_and_names_give_the_same_samples(exported: dict[str, Path],
                                                           tmp_path: Path) -> None:
    _recut(exported["manifest"].parent, tmp_path / "fe")
    settings = ImportSettings(
        fields={"temperature": "NT11", "displacement": "U", "equivalent_plastic_strain": "PEEQ",
                "recrystallized_fraction": "SDV1", "grain_size": "SDV2"},
        length_unit="mm", temperature_unit="K")
    import_series(tmp_path / "fe" / "cycles.csv", tmp_path / "abaqus.npz", settings)
    plant, other = load(exported["plant"]), load(tmp_path / "abaqus.npz")
    err = np.abs(other.states - plant.states).max(axis=(0, 1, 3, 4))
    assert np.all(err <= 1e-4 * _ranges(plant.states)), err
    np.testing.assert_allclose(other.observed_contours_c, plant.observed_contours_c, atol=1e-2)


def test_evaluate_on_the_import_reproduces_the_plant_metrics(exported: dict[str, Path]) -> None:
    checkpoint = default_checkpoint_path()
    ref = evaluate(checkpoint, exported["plant"], split="all", noise_k=0.0)
    got = evaluate(checkpoint, exported["imported"], split="all", noise_k=0.0)
    assert got["n_samples"] == ref["n_samples"] == 3 * N_CYCLES
    for name in layout.CHANNELS:
        assert got["channels"][name]["mae"] == pytest.approx(ref["channels"][name]["mae"],
                                                             rel=1e-6, abs=1e-9)


def test_cli_import_then_train_one_epoch(exported: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cli.npz"
    run = subprocess.run([sys.executable, "-m", "deepforge_ros.cli", "import",
                          str(exported["manifest"]), "--output", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert load(out).content_sha256 == load(exported["imported"]).content_sha256
    from deepforge_ros.model.checkpoint import load_checkpoint
    from deepforge_ros.model.train import train

    train(out, tmp_path / "model.pt", epochs=1, batch_size=4, progress=False)
    checkpoint = load_checkpoint(tmp_path / "model.pt")
    assert checkpoint.dataset["sha256"] == load(out).sha256
    assert checkpoint.dataset["producer"] == "vtu-import"


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: (d / "cycles.csv").write_text("series,oven_temperature_c\nx.pvd,1200\n"),
     "missing column"),
    (lambda d: (d / "cycle_00000.pvd").write_text("<VTKFile><Collection/></VTKFile>"),
     "no DataSet entries"),
    (lambda d: (d / "cycles.csv").write_text(
        (d / "cycles.csv").read_text().splitlines()[0] + "\n"
        + "cycle_00000.pvd,0,1200,29,0.1,0.1,0.1,10,10,10\n"), "no step at t ="),
    (lambda d: (d / "cycle_00000" / "s0.vtu").write_bytes(b"junk"), "cannot read"),
])
def test_bad_exports_are_one_line_errors(exported: dict[str, Path], tmp_path: Path,
                                         edit: Any, message: str) -> None:
    import shutil

    fe = tmp_path / "fe"
    shutil.copytree(exported["manifest"].parent, fe)
    edit(fe)
    run = subprocess.run([sys.executable, "-m", "deepforge_ros.cli", "import",
                          str(fe / "cycles.csv"), "--output", str(tmp_path / "x.npz")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2
    assert message in run.stderr and len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert not (tmp_path / "x.npz").exists()
    with pytest.raises(FEImportError):
        import_series(fe / "cycles.csv", tmp_path / "y.npz")
