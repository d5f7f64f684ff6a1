"""Plant uncertainty (sim_plant.variation): presses, their ranges, and datasets across them."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from deepforge_ros import layout
from deepforge_ros.dataset import PLANT_PARAMETERS, load
from deepforge_ros.radiometry import SECOND_RADIATION_CONSTANT_UM_K
from deepforge_ros.spec import load_spec
from sim_plant.dataset import generate, press_plant
from sim_plant.material import DEFAULT_MATERIAL
from sim_plant.process import Plant, PlantSettings, Strategy
from sim_plant.variation import (
    CAMERA_WAVELENGTH_UM,
    NOMINAL,
    TRAINING_RANGES,
    VARIANTS,
    PlantVariation,
    outside_training,
)

COARSE = PlantSettings(refine=1)
CASE = Strategy(1200.0, 10.0, (0.1, 0.1, 0.1), (10.0, 10.0, 10.0))


def test_the_nominal_press_is_the_nominal_plant() -> None:
    assert NOMINAL.material() == DEFAULT_MATERIAL
    plant, dies = press_plant(NOMINAL, COARSE, DEFAULT_MATERIAL)
    reference = Plant(COARSE)
    assert dies is not None
    production = reference.production_dies()
    np.testing.assert_allclose(dies.lower_c, production.lower_c, atol=1e-9)
    a = plant.simulate(CASE, dies=dies)
    b = reference.simulate(CASE)
    np.testing.assert_allclose(a.states, b.states, atol=1e-6)
    np.testing.assert_allclose(NOMINAL.camera_reading_c(a.observed_contours_c),
                               a.observed_contours_c, atol=1e-9)


def test_camera_reading_follows_the_emissivity_error() -> None:
    """A camera set to 0.85 on a 0.75 surface reads colder: eps_a L(T_read) = eps_t L(T) with
    Planck's law at one wavelength (the 25 C surroundings' reflection is below 0.3 K)."""
    press = PlantVariation(surface_emissivity=0.75, camera_emissivity=0.85)
    true_c = np.array([900.0, 1000.0, 1100.0, 1200.0])
    read = press.camera_reading_c(true_c)
    x = SECOND_RADIATION_CONSTANT_UM_K / (CAMERA_WAVELENGTH_UM * (true_c + 273.15))
    planck = SECOND_RADIATION_CONSTANT_UM_K / (
        CAMERA_WAVELENGTH_UM * np.log1p(0.85 / 0.75 * np.expm1(x))) - 273.15
    np.testing.assert_allclose(read, planck, atol=0.3)
    assert np.all(true_c - read > 15.0)  # tens of kelvin: what the alarm must see


def test_training_ranges_hold_the_nominal_press_and_name_their_reasons() -> None:
    assert [p.name for p in TRAINING_RANGES] == list(PLANT_PARAMETERS)
    assert outside_training(NOMINAL) == []
    for p in TRAINING_RANGES:
        assert len(p.reason) > 30, p.name
    inside = [n for n, v in VARIANTS.items() if not outside_training(v)]
    outside = {n: outside_training(v) for n, v in VARIANTS.items() if outside_training(v)}
    assert len(VARIANTS) >= 10 and len(inside) >= 5 and len(outside) >= 5
    assert all(len(names) == 1 for names in outside.values())  # one cause each
    with pytest.raises(ValueError, match="surface_emissivity"):
        PlantVariation(surface_emissivity=1.2)
    with pytest.raises(ValueError, match="11 values"):
        PlantVariation.from_vector([1.0, 2.0])


def test_kinetics_are_invisible_to_the_camera_and_cold_dies_are_not() -> None:
    """Doubled grain growth changes the grain size by several um and the contours by under
    1.5 K (through the flow stress of coarser grains only: below the camera's noise); cold
    dies chill the bottom of the part, which the camera sees."""
    base = Plant(COARSE)
    nominal = base.simulate(CASE)
    growth, _ = press_plant(replace(NOMINAL, grain_growth_factor=2.0), COARSE, DEFAULT_MATERIAL)
    fast = growth.simulate(CASE)
    assert np.abs(fast.observed_contours_c - nominal.observed_contours_c).max() < 1.5
    g = layout.GRAIN_SIZE
    field_a = load_spec().mask
    assert (fast.states[-1][g][field_a].max()
            > nominal.states[-1][g][field_a].max() + 3.0)
    cold_plant, cold_dies = press_plant(VARIANTS["cold-dies"], COARSE, DEFAULT_MATERIAL)
    cold = cold_plant.simulate(CASE, dies=cold_dies)
    assert cold.die_thermocouple_c[0] == pytest.approx(DEFAULT_MATERIAL.die.preheat_c, abs=3.0)
    bottom = np.array(layout.CONTOUR_ROWS) == 0
    assert (nominal.observed_contours_c[1][bottom] - cold.observed_contours_c[1][bottom]).max() \
        > 5.0


def test_a_dataset_across_presses_records_each_press(tmp_path: Path) -> None:
    path = tmp_path / "presses.npz"
    meta = generate(path, 8, seed=4, workers=1, progress=False, settings=COARSE,
                    variation="training")
    data = load(path)
    assert data.plant_parameters is not None and data.plant_parameters.shape == (8, 11)
    assert data.die_thermocouple_c is not None and data.die_thermocouple_c.shape == (8, 4)
    assert meta["plant_variation"]["kind"] == "training"
    for row in data.plant_parameters:
        assert outside_training(PlantVariation.from_vector(row)) == []
    # a Latin hypercube: each parameter's 8 draws fall into 8 different eighths of its range
    for j, p in enumerate(TRAINING_RANGES):
        unit = (data.plant_parameters[:, j] - p.low) / (p.high - p.low)
        if p.scale == "log":
            unit = np.log(data.plant_parameters[:, j] / p.low) / np.log(p.high / p.low)
        assert len(set(np.floor(unit * 8).astype(int))) == 8, p.name
    # the same seed gives the same presses; a fixed press is recorded as that press
    again = tmp_path / "again.npz"
    generate(again, 8, seed=4, workers=1, progress=False, settings=COARSE, variation="training")
    assert load(again).content_sha256 == data.content_sha256
    fixed = tmp_path / "fixed.npz"
    generate(fixed, 2, seed=4, workers=1, progress=False, settings=COARSE,
             variation=VARIANTS["friction-dry-0.6"])
    rows = load(fixed).plant_parameters
    assert rows is not None
    np.testing.assert_array_equal(rows, np.tile(VARIANTS["friction-dry-0.6"].vector(), (2, 1)))


def test_the_docs_tables_are_the_code() -> None:
    """docs/uncertainty.md lists the training ranges and the variant suite as the code has
    them (one source of truth: the code; the page must not drift from it)."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "uncertainty.md").read_text()
    ranges = {}
    presses = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0].startswith("`"):
            low, high = (float(v) for v in cells[2].split(" - "))
            ranges[cells[0].strip("`")] = (float(cells[1]), low, high, cells[3])
        elif len(cells) == 3 and cells[2] in ("inside", "outside"):
            presses[cells[0]] = cells[2] == "outside"
    assert ranges == {p.name: (getattr(NOMINAL, p.name), p.low, p.high, p.scale)
                      for p in TRAINING_RANGES}
    assert presses == {name: bool(outside_training(v)) for name, v in VARIANTS.items()}
