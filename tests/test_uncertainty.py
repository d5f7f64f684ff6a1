"""The soft sensor's uncertainty: conformal quantiles, the heads, the ONNX path, calibration.

The calibration maths is checked against its definition and on synthetic exchangeable data
(where the coverage it promises can be measured exactly); the heads and the ONNX sidecar on a
tiny network trained on real (coarse-mesh) plant cycles of presses drawn over the training
ranges.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from deepforge_ros import layout
from deepforge_ros.dataset import load
from deepforge_ros.model.checkpoint import compute_model_id, load_checkpoint
from deepforge_ros.model.evaluate import evaluate
from deepforge_ros.model.frozen import FrozenNetwork
from deepforge_ros.model.inference import SoftSensor, decision_inputs
from deepforge_ros.model.network import NetworkConfig, build_network
from deepforge_ros.model.onnx_runtime import OnnxError, export_onnx, sidecar_path
from deepforge_ros.model.train import (
    TrainSettings,
    point_model_id,
    recalibrate,
    train,
    train_heads,
)
from deepforge_ros.model.uncertainty import (
    Calibration,
    bounds,
    calibrate,
    conformal_quantile,
    consistency,
)
from deepforge_ros.spec import load_spec
from sim_plant.dataset import generate
from sim_plant.process import PlantSettings

HEADS = NetworkConfig(contour_head=True, scale_rank=8)


# ---------------------------------------------------------------------- conformal maths
def test_conformal_quantile_is_the_ceil_n_plus_one_rank() -> None:
    scores = np.array([5.0, 1.0, 4.0, 2.0, 3.0, 9.0, 7.0, 8.0, 6.0])  # n = 9
    assert conformal_quantile(scores, 0.5) == 5.0  # ceil(10 * 0.5) = 5th smallest
    assert conformal_quantile(scores, 0.8) == 8.0
    assert conformal_quantile(scores, 0.9) == 9.0
    assert conformal_quantile(scores, 0.95) == math.inf  # rank 10 > n: no finite bound
    with pytest.raises(ValueError, match="finite"):
        conformal_quantile([1.0, math.nan], 0.5)


def test_conformal_bounds_cover_exchangeable_data_even_with_wrong_scales() -> None:
    """The promise of split conformal: coverage >= the level whatever the scale head learned.

    Residuals are Laplace with a per-sample spread; the "network" reports scales 3x too
    small. The naive Laplace interval mu +- b ln(1 / (1 - level)) then covers far less than
    promised, the conformal one covers the level (to sampling error).
    """
    rng = np.random.default_rng(7)
    n_cal, n_test = 3000, 30000
    spread = rng.uniform(0.5, 2.0, n_cal + n_test)
    residual = rng.laplace(0.0, spread)
    reported = spread / 3.0
    scores = np.abs(residual[:n_cal]) / reported[:n_cal]
    for level in (0.8, 0.9, 0.95):
        q = conformal_quantile(scores, level)
        covered = np.abs(residual[n_cal:]) <= q * reported[n_cal:]
        assert level - 0.01 <= covered.mean() <= level + 0.015
        naive = np.abs(residual[n_cal:]) <= np.log(1.0 / (1.0 - level)) * reported[n_cal:]
        assert naive.mean() < level - 0.2


def _synthetic_fields(n_cycles: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Three samples (k = 1, 2, 3) per cycle; at k = 3 the errors are twice what the scales
    say (as the hardest stroke), and a cycle's three errors share a common part."""
    n = 3 * n_cycles
    k = np.tile(np.arange(1, layout.N_STROKES + 1), n_cycles)
    shape = (n, *layout.STATE_SHAPE)
    mean = rng.normal(30.0, 3.0, shape).astype(np.float32)
    scale = rng.uniform(0.5, 1.5, shape).astype(np.float32)
    common = np.repeat(rng.laplace(0.0, 1.0, (n_cycles, *layout.STATE_SHAPE)), 3, axis=0)
    wrong = np.where(k == 3, 2.0, 1.0)[:, None, None, None]
    error = (0.5 * common + rng.laplace(0.0, 1.0, shape)) * scale * wrong
    targets = (mean + error).astype(np.float32)
    contour_mean = rng.normal(1000.0, 30.0, (n, layout.N_CONTOUR))
    contour_scale = rng.uniform(2.0, 4.0, (n, layout.N_CONTOUR))
    measured = contour_mean + rng.laplace(0.0, contour_scale)
    return {"targets": targets, "mean": mean, "scale": scale, "measured": measured,
            "contour_mean": contour_mean, "contour_scale": contour_scale, "k": k}


def test_field_a_bound_covers_each_stroke_and_alarm_rate_is_as_calibrated() -> None:
    """Calibrated per stroke: y3, whose scales are 2x too small here, is covered as well as
    y1 and y2 (a quantile pooled over the strokes would under-cover y3)."""
    rng = np.random.default_rng(11)
    mask = load_spec().mask
    cal, test = _synthetic_fields(1500, rng), _synthetic_fields(3000, rng)
    calibration = calibrate(cal["targets"], cal["mean"], cal["scale"], cal["measured"],
                            cal["contour_mean"], cal["contour_scale"], cal["k"], mask,
                            n_cycles=1500, noise_max_k=0.0)
    g = layout.GRAIN_SIZE
    true_max = test["targets"][:, g][:, mask].max(axis=1)
    mu, sd = test["mean"][:, g][:, mask], test["scale"][:, g][:, mask]
    at = np.argmax(mu, axis=1)[:, None]
    cal_mu, cal_sd = cal["mean"][:, g][:, mask], cal["scale"][:, g][:, mask]
    cal_at = np.argmax(cal_mu, axis=1)[:, None]
    pooled_scores = ((cal["targets"][:, g][:, mask].max(axis=1)
                      - np.take_along_axis(cal_mu, cal_at, 1)[:, 0])
                     / np.take_along_axis(cal_sd, cal_at, 1)[:, 0])
    for level in (0.8, 0.9, 0.95):
        i = calibration.index(level)
        b = bounds(calibration, test["mean"], test["scale"], test["k"], level)
        for k in (1, 2, 3):
            covered = (true_max <= b.grain_a_upper_um)[test["k"] == k]
            assert level - 0.025 <= covered.mean() <= level + 0.025, (level, k)
        assert np.all(b.grain_a_upper_um >= mu.max(axis=1))
        # One quantile pooled over the strokes under-covers the stroke whose errors are
        # larger: what per-stroke calibration is for.
        pooled = conformal_quantile(pooled_scores, level)
        upper = np.take_along_axis(mu, at, 1)[:, 0] + pooled * np.take_along_axis(sd, at, 1)[:, 0]
        assert np.mean((true_max <= upper)[test["k"] == 3]) < level - 0.04
        # The per-node (marginal) quantile at the largest prediction covers much less: the
        # true maximum of many nodes is often at another node or above the predicted one.
        # That is why field A has its own score.
        marginal = (np.take_along_axis(mu, at, 1)[:, 0]
                    + calibration.channel[i, test["k"] - 1, g]
                    * np.take_along_axis(sd, at, 1)[:, 0])
        assert np.mean(true_max <= marginal) < level - 0.05
    stat = consistency(test["measured"], test["contour_mean"], test["contour_scale"])
    flagged = stat > calibration.alarm_threshold[test["k"] - 1]
    assert 0.002 <= flagged.mean() <= 0.025  # calibrated to 1 % per check
    shifted = consistency(test["measured"] + 6.0, test["contour_mean"], test["contour_scale"])
    assert np.mean(shifted > calibration.alarm_threshold[test["k"] - 1]) > 0.9
    again = Calibration.from_dict(calibration.to_dict())
    np.testing.assert_array_equal(again.field_a, calibration.field_a)
    assert again.finite_levels == (0.5, 0.8, 0.9, 0.95, 0.99)
    with pytest.raises(ValueError, match="incomplete"):
        Calibration.from_dict({"levels": [0.9]})


# ---------------------------------------------------------------------- heads
def test_heads_leave_the_point_prediction_and_train_only_their_own_weights() -> None:
    network = build_network(HEADS, seed=1).eval()
    contours, strategy = torch.rand(4, 3, 32), torch.rand(4, 9)
    out = network.forward_all(contours, strategy)
    torch.testing.assert_close(out.states, network(contours, strategy))
    assert out.contour is not None and out.contour.shape == (4, layout.N_CONTOUR)
    assert out.state_scale is not None and bool((out.state_scale > 0).all())
    # The scale head reads detached features: its loss moves no weight of the point predictor.
    out.state_scale.sum().backward()
    assert network.head[-1].weight.grad is None and network.conv[0].weight.grad is None
    assert network.scale is not None and network.scale[0].weight.grad is not None
    # A paper network keeps its architecture dictionary (and so its model id).
    assert "contour_head" not in NetworkConfig().to_dict()


def test_frozen_heads_equal_the_torch_heads() -> None:
    network = build_network(HEADS, seed=2).eval()
    frozen = FrozenNetwork(network)
    contours, strategy = torch.rand(5, 3, 32), torch.rand(5, 9)
    with torch.inference_mode():
        ref = network.forward_all(contours, strategy)
    pre = frozen.encode(contours.numpy())
    pre += frozen.strategy_part(strategy.numpy())
    hidden = frozen.hidden(pre)
    contour, state_scale, contour_scale = frozen.heads(hidden)
    np.testing.assert_allclose(frozen.output(hidden), ref.states.reshape(5, -1), atol=2e-6)
    np.testing.assert_allclose(contour, ref.contour, atol=2e-6)
    np.testing.assert_allclose(state_scale, ref.state_scale.reshape(5, -1), rtol=1e-5)
    np.testing.assert_allclose(contour_scale, ref.contour_scale, rtol=1e-5)
    with pytest.raises(ValueError, match="no contour and scale heads"):
        FrozenNetwork(build_network()).heads(hidden)


# ---------------------------------------------------------------------- trained tiny model
@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """15 real coarse-mesh cycles, each on its own press drawn over the training ranges."""
    root = tmp_path_factory.mktemp("uncertain")
    dataset = root / "presses.npz"
    generate(dataset, 15, seed=5, workers=1, progress=False, settings=PlantSettings(refine=1),
             variation="training")
    output = root / "model.pt"
    train(dataset, output, epochs=4, settings=TrainSettings(num_threads=1), config=HEADS,
          progress=False, onnx=True)
    return dataset, output


def test_training_calibrates_and_the_calibration_is_part_of_the_model_id(
        trained: tuple[Path, Path]) -> None:
    dataset_path, output = trained
    data = load(dataset_path)
    assert data.plant_parameters is not None and data.plant_parameters.shape == (15, 11)
    checkpoint = load_checkpoint(output)
    calibration = checkpoint.calibration
    assert calibration is not None and calibration.levels == (0.5, 0.8, 0.9, 0.95, 0.99)
    assert np.array_equal(calibration.field_a_mask, load_spec().mask)
    state = checkpoint.network.state_dict()
    assert compute_model_id(state, checkpoint.normalization, checkpoint.config,
                            calibration) == checkpoint.model_id
    changed = Calibration.from_dict({**calibration.to_dict(),
                                     "field_a": [v + 1.0 for v in calibration.field_a]})
    assert compute_model_id(state, checkpoint.normalization, checkpoint.config,
                            changed) != checkpoint.model_id


def test_onnx_backend_equals_numpy_and_refuses_a_stale_sidecar(
        trained: tuple[Path, Path], tmp_path: Path) -> None:
    dataset_path, output = trained
    data = load(dataset_path)
    onnx = SoftSensor.load(output)
    numpy_ = SoftSensor.load(output, backend="numpy")
    assert onnx.backend == "onnx" and numpy_.backend == "numpy"
    rows = data.strategy_rows()
    batch = [decision_inputs(k, list(data.observed_contours_c[i, :k]), rows[i])
             for i in range(5) for k in (1, 2, 3)]
    c = np.stack([b[0] for b in batch])
    r = np.stack([b[1] for b in batch])
    onnx.level = numpy_.level = 0.5  # finite with the 2 validation cycles of this tiny set
    a, b = onnx.estimate(c, r), numpy_.estimate(c, r)
    span = np.ptp(data.states, axis=(0, 1, 3, 4))  # each channel's range in the dataset
    for channel in range(layout.N_CHANNELS):
        assert np.abs(a.states[:, channel] - b.states[:, channel]).max() <= 1e-4 * span[channel]
    np.testing.assert_allclose(a.next_contour_c, b.next_contour_c, atol=1e-3)
    assert a.bounds is not None and b.bounds is not None
    assert np.isfinite(a.bounds.grain_a_upper_um).all()
    np.testing.assert_allclose(a.bounds.grain_a_upper_um, b.bounds.grain_a_upper_um, atol=1e-2)
    np.testing.assert_allclose(onnx.predict(c, r), a.states, atol=1e-5)
    # A sidecar exported from another network is refused (auto falls back, onnx raises).
    copy = tmp_path / "model.pt"
    copy.write_bytes(output.read_bytes())
    export_onnx(build_network(HEADS, seed=9), "0123456789abcdef", sidecar_path(copy))
    fallback = SoftSensor.load(copy)
    assert fallback.backend == "numpy" and "0123456789abcdef" in fallback.backend_note
    with pytest.raises(OnnxError, match="re-export"):
        SoftSensor.load(copy, backend="onnx")
    sidecar_path(copy).unlink()
    with pytest.raises(OnnxError, match="no ONNX sidecar"):
        SoftSensor.load(copy, backend="onnx")


def test_evaluate_reports_coverage_and_alarm_rates(trained: tuple[Path, Path]) -> None:
    dataset_path, output = trained
    report = evaluate(output, dataset_path, split="all", noise_k=0.0)
    u = report["uncertainty"]
    assert [row["level"] for row in u["coverage"]] == [0.5, 0.8, 0.9, 0.95, 0.99]
    for row in u["coverage"]:
        assert set(row["channels"]) == set(layout.CHANNELS)
        assert all(0.0 <= v <= 1.0 for v in row["channels"].values())
    assert u["alarm"]["cycles"] == 15 and set(u["alarm"]["per_check"]) == {"1", "2", "3"}
    assert set(u["coverage"][0]["grain_a_max_per_stroke"]) == {"1", "2", "3"}


def test_recalibration_on_other_cycles_gives_a_new_model(trained: tuple[Path, Path],
                                                         tmp_path: Path) -> None:
    dataset_path, output = trained
    with pytest.raises(ValueError, match="trained on"):
        recalibrate(output, dataset_path, tmp_path / "no.pt")
    others = tmp_path / "others.npz"
    generate(others, 4, seed=77, workers=1, progress=False, settings=PlantSettings(refine=1),
             variation="training")
    fresh = recalibrate(output, others, tmp_path / "recalibrated.pt")
    assert fresh.model_id != load_checkpoint(output).model_id
    assert fresh.calibration is not None and fresh.calibration.n_cycles == 4
    assert fresh.metrics["calibration"]["sha256"] == load(others).sha256
    assert SoftSensor.load(tmp_path / "recalibrated.pt").backend == "onnx"


def test_heads_on_a_frozen_point_predictor_keep_its_fields_bit_for_bit(
        trained: tuple[Path, Path], tmp_path: Path) -> None:
    """train_heads: the base network's fields are unchanged (same point-model id; the numpy
    path the MPC runs gives the same bits, torch's wider output product rounds within 1e-7),
    only the new heads learned, and the result is calibrated."""
    dataset_path, _ = trained
    base = tmp_path / "base.pt"
    train(dataset_path, base, epochs=2, settings=TrainSettings(num_threads=1), progress=False)
    output = tmp_path / "heads.pt"
    train_heads(base, dataset_path, output, epochs=3, scale_rank=8, progress=False)
    with_heads, plain = load_checkpoint(output), load_checkpoint(base)
    assert point_model_id(with_heads) == plain.model_id != with_heads.model_id
    assert with_heads.training["point_model_id"] == plain.model_id
    contours, strategy = torch.rand(6, 3, 32), torch.rand(6, 9)
    with torch.inference_mode():
        out = with_heads.network.forward_all(contours, strategy)
        torch.testing.assert_close(out.states, plain.network(contours, strategy), rtol=0,
                                   atol=1e-6)
    data = load(dataset_path)
    rows = data.strategy_rows()
    c = np.stack([decision_inputs(3, data.observed_contours_c[i], rows[i])[0] for i in range(5)])
    r = np.stack([decision_inputs(3, data.observed_contours_c[i], rows[i])[1] for i in range(5)])
    np.testing.assert_array_equal(SoftSensor.load(output, backend="numpy").predict(c, r),
                                  SoftSensor.load(base, backend="numpy").predict(c, r))
    assert out.contour is not None and with_heads.calibration is not None
    fresh = build_network(replace_config(with_heads.config), seed=0)
    last = f"head.{len(fresh.head) - 1}.weight"
    moved = with_heads.network.state_dict()[last][-layout.N_CONTOUR:]
    assert not torch.equal(moved, fresh.state_dict()[last][-layout.N_CONTOUR:])
    with pytest.raises(ValueError, match="heads already"):
        train_heads(output, dataset_path, tmp_path / "twice.pt", epochs=1, progress=False)


def replace_config(config: NetworkConfig) -> NetworkConfig:
    """The same architecture (to rebuild the freshly initialized heads of ``train_heads``)."""
    return NetworkConfig.from_dict(config.to_dict())
