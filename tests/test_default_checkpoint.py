"""The shipped soft-sensor checkpoint: it loads, its model_id matches its content, and it meets
the paper's accuracy on cycles generated fresh here with seeds no training data used.

Errors are in % of the channel's range in the training data (the checkpoint's fixed output
normalization), noise-free observed contours, all three strokes. The thresholds are the paper's
Table 4 values times MARGIN = 1.5: a 30-sample set estimates the MAE less precisely than the
600-sample test split, whose figures the model card reports (deepforge_ros/models/README.md:
every channel at or below the paper's value there)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepforge_ros import layout
from deepforge_ros.model.checkpoint import compute_model_id, load_checkpoint
from deepforge_ros.model.inference import SoftSensor, decision_inputs, default_checkpoint_path
from deepforge_ros.model.train import point_model_id
from sim_plant.dataset import sample_strategies
from sim_plant.process import Plant

PAPER_TARGET_PCT = {"temperature_c": 0.4, "ux_mm": 0.1, "uy_mm": 0.1, "eqplast": 0.2,
                    "recrystallized_fraction": 0.5, "grain_size_um": 0.8}
MARGIN = 1.5
FRESH_SEED = 4242  # the shipped model's data used seed 20261213 (see the model card)
FRESH_CYCLES = 10
POINT_MODEL_ID = "82fc65aed571b87a"


@pytest.fixture(scope="module")
def sensor() -> SoftSensor:
    return SoftSensor.load()


@pytest.fixture(scope="module")
def fresh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(contours, rows, true states) of the 3 samples of each fresh cycle."""
    plant = Plant()
    contours, rows, true = [], [], []
    for strategy in sample_strategies(FRESH_CYCLES, seed=FRESH_SEED):
        result = plant.simulate(strategy)
        for k in (1, 2, 3):
            c, r = decision_inputs(k, result.observed_contours_c, strategy.rows())
            contours.append(c)
            rows.append(r)
            true.append(result.states[k - 1])
    return np.array(contours), np.array(rows), np.array(true)


@pytest.fixture(scope="module")
def fresh_errors(sensor: SoftSensor, fresh: tuple[np.ndarray, np.ndarray, np.ndarray]
                 ) -> dict[str, float]:
    contours, rows, true = fresh
    pred = [sensor.predict(c, r)[0] for c, r in zip(contours, rows, strict=True)]
    error = np.abs(np.array(pred) - true)
    norm = sensor.normalization
    span = np.asarray(norm.output_hi, dtype=np.float64) - np.asarray(norm.output_lo)
    mae = error.transpose(1, 0, 2, 3).reshape(layout.N_CHANNELS, -1).mean(axis=1)
    return {name: float(100.0 * mae[i] / span[i]) for i, name in enumerate(layout.CHANNELS)}


def test_default_checkpoint_loads_and_its_id_matches_its_content() -> None:
    checkpoint = load_checkpoint(default_checkpoint_path())
    assert checkpoint.model_id == compute_model_id(checkpoint.network.state_dict(),
                                                   checkpoint.normalization,
                                                   checkpoint.network.config,
                                                   checkpoint.calibration)
    assert default_checkpoint_path().stat().st_size <= 15 * 1024 * 1024
    assert checkpoint.dataset["n_cycles"] >= 2000


def test_the_shipped_model_knows_its_uncertainty_and_runs_on_its_onnx_sidecar(
        sensor: SoftSensor) -> None:
    """Trained across presses, calibrated, and its ONNX sidecar exported from these weights
    (a stale sidecar would make the default sensor fall back to numpy)."""
    assert sensor.has_uncertainty and sensor.calibration is not None
    assert sensor.backend == "onnx", sensor.backend_note
    assert sensor.calibration.n_cycles >= 150
    assert np.all(np.isfinite(sensor.calibration.field_a))
    assert np.all(np.isfinite(sensor.calibration.alarm_threshold))


def test_the_shipped_fields_are_those_of_the_point_model_the_records_name() -> None:
    """The heads were trained on a frozen point predictor (``train_heads``): its fields are
    model 82fc65aed571b87a's, the model the closed-loop and production records were made with
    (docs/results/*: provenance), so those records stand for the shipped model."""
    checkpoint = load_checkpoint(default_checkpoint_path())
    assert point_model_id(checkpoint) == POINT_MODEL_ID
    assert checkpoint.training["point_model_id"] == POINT_MODEL_ID


@pytest.mark.parametrize("channel", list(PAPER_TARGET_PCT))
def test_meets_paper_accuracy_on_fresh_cycles(fresh_errors: dict[str, float],
                                              channel: str) -> None:
    assert fresh_errors[channel] <= MARGIN * PAPER_TARGET_PCT[channel], fresh_errors


def test_inference_equals_the_torch_network(sensor: SoftSensor,
                                            fresh: tuple[np.ndarray, np.ndarray, np.ndarray]
                                            ) -> None:
    """``predict`` (the frozen numpy network) gives the shipped torch network's fields up to
    float rounding: within 1e-5 of each channel's range, one sample at a time and batched."""
    contours, rows, _ = fresh
    norm = sensor.normalization
    c, r = torch.from_numpy(contours), torch.from_numpy(rows)
    with torch.inference_mode():
        ref = norm.physical_outputs(sensor.network(norm.contours(c, (c != 0).any(2)),
                                                   norm.strategy(r, (r != 0).any(2)))).numpy()
    _, scale = norm.lo_and_scale("output")
    single = np.array([sensor.predict(a, b)[0] for a, b in zip(contours, rows, strict=True)])
    for out in (sensor.predict(contours, rows), single):
        assert float((np.abs(out - ref) / scale[:, None, None]).max()) < 1e-5
