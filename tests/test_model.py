"""The soft-sensor library: samples, split, normalization, network, checkpoint, training,
evaluation and inference, on a tiny dataset of real (coarse-mesh) plant cycles."""

from __future__ import annotations

import itertools
import json
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from deepforge_ros import layout
from deepforge_ros.model import data as mdata
from deepforge_ros.model.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    compute_model_id,
    load_checkpoint,
    save_checkpoint,
)
from deepforge_ros.model.evaluate import evaluate
from deepforge_ros.model.frozen import FrozenNetwork
from deepforge_ros.model.inference import SoftSensor, decision_inputs, validate_inputs
from deepforge_ros.model.network import NetworkConfig, build_network
from deepforge_ros.model.train import TrainSettings, mean_loss, resume_path, train
from sim_plant.dataset import Dataset, generate, load
from sim_plant.process import PlantSettings, Strategy

N_CYCLES = 12
SETTINGS = TrainSettings(num_threads=1, patience=50)


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 real plant cycles on the coarse internal mesh (same 21 x 11 output), ~3 s."""
    path = tmp_path_factory.mktemp("model") / "tiny.npz"
    generate(path, N_CYCLES, seed=3, workers=1, progress=False,
             settings=PlantSettings(refine=1))
    return path


@pytest.fixture(scope="module")
def dataset(dataset_path: Path) -> Dataset:
    return load(dataset_path)


@pytest.fixture(scope="module")
def prepared(dataset_path: Path) -> mdata.Prepared:
    return mdata.prepare(dataset_path)


@pytest.fixture(scope="module")
def trained(dataset_path: Path, prepared: mdata.Prepared,
            tmp_path_factory: pytest.TempPathFactory) -> Path:
    output = tmp_path_factory.mktemp("trained") / "model.pt"
    train(dataset_path, output, epochs=6, seed=0, settings=SETTINGS, progress=False,
          prepared=prepared)
    return output


# --------------------------------------------------------------------------- data
def test_split_is_by_cycle_disjoint_and_seeded(prepared: mdata.Prepared) -> None:
    ids = np.arange(2000) * 3 + 7
    split = mdata.split_cycles(ids, seed=5)
    sizes = {k: len(v) for k, v in split.items()}
    assert sizes == {"train": 1600, "val": 200, "test": 200}
    union = np.concatenate(list(split.values()))
    assert len(np.unique(union)) == 2000 and set(union) == set(ids)
    assert all(np.array_equal(split[k], mdata.split_cycles(ids, seed=5)[k]) for k in split)
    assert not np.array_equal(split["test"], mdata.split_cycles(ids, seed=6)["test"])
    # On the dataset: every sample of a cycle lands in the same split, none in two.
    owners: dict[int, set[str]] = {}
    for name, tensors in prepared.splits.items():
        for cycle in tensors.samples.cycle:
            owners.setdefault(int(cycle), set()).add(name)
    assert len(owners) == N_CYCLES and all(len(v) == 1 for v in owners.values())
    assert all(len(t) % 3 == 0 and len(t) > 0 for t in prepared.splits.values())


def test_samples_follow_the_paper_window(dataset: Dataset) -> None:
    key, contours = mdata.select_contours(dataset)
    assert key == ("observed_contours_c" if hasattr(dataset, "observed_contours_c")
                   else "contours_c")
    rows = mdata.strategy_rows(dataset)
    samples = mdata.make_samples(contours, rows, dataset.states, dataset.cycle_index)
    assert len(samples) == 3 * len(dataset)
    i = 4  # cycle position 4: samples 12, 13, 14 are k = 1, 2, 3
    s = samples.subset(np.arange(3 * i, 3 * i + 3))
    assert s.k.tolist() == [1, 2, 3] and set(s.cycle) == {dataset.cycle_index[i]}
    c, r = contours[i], rows[i]
    np.testing.assert_array_equal(s.contours_c[0], np.stack([0 * c[0], 0 * c[0], c[0]]))
    np.testing.assert_array_equal(s.contours_c[1], np.stack([0 * c[0], c[0], c[1]]))
    np.testing.assert_array_equal(s.contours_c[2], c[:3])
    np.testing.assert_array_equal(s.rows[0], np.stack([0 * r[0], 0 * r[0], r[0]]))
    np.testing.assert_array_equal(s.rows[2], r)
    assert s.rows[2, 0, 2] == pytest.approx(dataset.transport_time_s[i])
    assert s.rows[2, 1:, 2].tolist() == [0.0, 0.0]
    np.testing.assert_array_equal(s.targets, dataset.states[i])
    assert s.contour_present.tolist() == [[False, False, True], [False, True, True],
                                          [True, True, True]]
    # Strategy rows are Strategy.rows(); the run-time helper builds the same inputs.
    strategy = Strategy(float(dataset.oven_temperature_c[i]), float(dataset.transport_time_s[i]),
                        tuple(dataset.upsetting_times_s[i]), tuple(dataset.wait_times_s[i]))
    np.testing.assert_allclose(r, strategy.rows(), rtol=1e-6)
    for k in (1, 2, 3):
        hc, hr = decision_inputs(k, c, r)
        np.testing.assert_array_equal(hc, s.contours_c[k - 1])
        np.testing.assert_array_equal(hr, s.rows[k - 1])
    lost, _ = decision_inputs(3, [c[0], None, c[2]], r)
    assert (lost[1] == 0).all() and (lost[0] == c[0]).all()


def test_normalization_round_trip_and_absent_encoding(prepared: mdata.Prepared) -> None:
    norm = prepared.normalization
    train_set = prepared.splits["train"]
    physical = torch.from_numpy(train_set.samples.targets)
    back = norm.physical_outputs(norm.outputs(physical))
    scale = torch.from_numpy(norm.output_hi - norm.output_lo).clamp_min(1e-6)[:, None, None]
    assert float(((back - physical).abs() / scale).max()) < 1e-5
    # Fitted on the training split: its normalized targets span [0, 1] per channel.
    per_channel = train_set.targets.transpose(0, 1).reshape(layout.N_CHANNELS, -1)
    varying = (norm.output_hi - norm.output_lo) > 1e-6
    np.testing.assert_allclose(per_channel.min(1).values.numpy()[varying], 0.0, atol=1e-6)
    np.testing.assert_allclose(per_channel.max(1).values.numpy()[varying], 1.0, atol=1e-6)
    assert norm.contour_mode == "global" and np.ptp(norm.contour_lo) == 0
    present = train_set.contour_present
    assert float(train_set.contours[present].min()) >= 0.0
    assert float(train_set.contours[present].max()) == pytest.approx(1.0)
    assert (train_set.contours[~present] == 0).all()
    strategy = train_set.strategy.view(-1, 3, 3)
    k1 = torch.from_numpy(train_set.samples.k == 1)
    assert (strategy[k1, :2] == 0).all() and (strategy[k1, 2, 2] > 0).any()
    assert (strategy[~k1, -1, 2] == 0).all()  # transport only in stroke 1's row
    restored = mdata.Normalization.from_dict(norm.to_dict())
    assert restored == norm
    per_point = mdata.fit_normalization(train_set.samples, "per_point")
    assert per_point.contour_lo.shape == (32,) and np.ptp(per_point.contour_lo) > 0


def test_augmentation_noise_and_missing_contours(prepared: mdata.Prepared) -> None:
    tensors = prepared.splits["train"]
    norm = prepared.normalization
    generator = torch.Generator().manual_seed(0)
    contours = tensors.contours.repeat(40, 1, 1)
    present = tensors.contour_present.repeat(40, 1)
    out = mdata.Augmentation(5.0, 0.3).apply(contours, present, norm, generator)
    kelvin = (out - contours) * norm.contour_scale()
    kept = present & (out != 0).any(2)
    assert (out[~present] == 0).all() and (out[:, -1] != 0).any(1).all()
    sigma = kelvin[kept].std(dim=1)
    assert float(sigma.min()) > 0.0 and float(sigma.max()) < 7.0  # sigma ~ U[0, 5] K
    assert float(sigma.mean()) == pytest.approx(2.5, abs=0.4)
    dropped = present[:, :2] & ~kept[:, :2]
    assert float(dropped.sum() / present[:, :2].sum()) == pytest.approx(0.3, abs=0.05)


# --------------------------------------------------------------------------- network
def test_architecture_shapes_and_parameter_count() -> None:
    net = build_network(NetworkConfig(), seed=0)
    contours, strategy = torch.rand(5, 3, 32), torch.rand(5, 9)
    features = net.conv(contours)
    assert features.shape == (5, 32, 32)  # 32 channels, 32 points kept
    sequence, _ = net.gru(features.transpose(1, 2))
    assert sequence.shape == (5, 32, 16) and sequence.flatten(1).shape == (5, 512)
    out = net(contours, strategy)
    assert out.shape == (5, 6, 21, 11)
    widths = [net.head[i].out_features for i in range(0, len(net.head), 3)]
    assert widths == [1024, 512, 1024, 1386] and net.head[0].in_features == 521
    conv = 3 * 8 * 3 + 8 + 8 * 16 * 3 + 16 + 16 * 32 * 3 + 32
    gru = 3 * (16 * 32 + 16 * 16 + 2 * 16)
    linear = sum(a * b + b for a, b in [(521, 1024), (1024, 512), (512, 1024), (1024, 1386)])
    assert sum(p.numel() for p in net.parameters()) == conv + gru + linear == 3_009_738
    dropouts = [m.p for m in net.head if isinstance(m, torch.nn.Dropout)]
    assert dropouts == [0.1, 0.1, 0.1]
    variant = build_network(NetworkConfig(hidden_sizes=(64,), gru_hidden=8), seed=0)
    assert variant(contours, strategy).shape == (5, 6, 21, 11)
    with pytest.raises(ValueError, match="kernel_size"):
        NetworkConfig(kernel_size=4)


def test_same_seed_gives_identical_weights(dataset_path: Path, prepared: mdata.Prepared,
                                           tmp_path: Path) -> None:
    a = build_network(seed=7).state_dict()
    b = build_network(seed=7).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["head.0.weight"], build_network(seed=8).state_dict()
                           ["head.0.weight"])
    runs = []
    for name in ("a", "b"):
        train(dataset_path, tmp_path / f"{name}.pt", epochs=2, seed=3, settings=SETTINGS,
              progress=False, prepared=prepared)
        runs.append(torch.load(resume_path(tmp_path / f"{name}.pt"), weights_only=True)["model"])
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    start = build_network(seed=3).state_dict()  # and the steps did change the weights
    assert not torch.equal(runs[0]["head.0.weight"], start["head.0.weight"])


# --------------------------------------------------------------------------- training
def test_training_reduces_validation_loss(trained: Path, prepared: mdata.Prepared) -> None:
    untrained = mean_loss(build_network(seed=0), prepared.splits["val"])
    ckpt = load_checkpoint(trained)
    final = mean_loss(ckpt.network, prepared.splits["val"])
    assert final == pytest.approx(ckpt.metrics["best_val_loss"], rel=1e-5)
    assert final < 0.7 * untrained
    csv_path = trained.with_name("model.loss.csv")
    assert csv_path.is_file() and trained.with_name("model.loss.png").is_file()
    assert len(csv_path.read_text().splitlines()) == 1 + 6
    assert ckpt.training["epochs_run"] == 6 and ckpt.training["parameters"] == 3_009_738
    assert ckpt.dataset["contour_key"] == prepared.identity["contour_key"]
    assert ckpt.dataset["sha256"] == prepared.identity["sha256"]


def test_resume_equals_uninterrupted_run(dataset_path: Path, prepared: mdata.Prepared,
                                         trained: Path, tmp_path: Path) -> None:
    output = tmp_path / "resumed.pt"
    train(dataset_path, output, epochs=3, seed=0, settings=SETTINGS, progress=False,
          prepared=prepared)
    result = train(dataset_path, output, epochs=6, seed=0, settings=SETTINGS, progress=False,
                   prepared=prepared, resume=True)
    assert result.model_id == load_checkpoint(trained).model_id
    full = torch.load(resume_path(trained), weights_only=True)
    part = torch.load(resume_path(output), weights_only=True)
    assert all(torch.equal(full["model"][k], part["model"][k]) for k in full["model"])
    drop = lambda h: [{k: v for k, v in e.items() if k != "seconds"} for e in h]  # noqa: E731
    assert drop(full["history"]) == drop(part["history"])
    with pytest.raises(ValueError, match="other settings"):
        train(dataset_path, output, epochs=6, seed=0, lr=5e-4, settings=SETTINGS,
              progress=False, prepared=prepared, resume=True)


def test_channel_loss_weights(dataset_path: Path, prepared: mdata.Prepared, trained: Path,
                              tmp_path: Path) -> None:
    """The weighted loss is the weighted mean of the per-channel MAEs of normalized outputs
    (equal weights of any size: the plain MAE); a weighted run records its weights, trains
    differently and cannot resume an unweighted one; bad weights are refused by name."""
    from deepforge_ros.commands.train import parse_channel_weights

    network, val = load_checkpoint(trained).network, prepared.splits["val"]
    with torch.inference_mode():
        error = (network(val.contours, val.strategy) - val.targets).abs()
    per_channel = error.mean(dim=(0, 2, 3)).double().numpy()
    weights = (1.0, 1.0, 1.0, 1.0, 4.0, 2.0)
    weighted = replace(SETTINGS, loss_weights=weights)
    expected = float((per_channel * np.array(weights)).sum() / sum(weights))
    assert mean_loss(network, val, weights=weighted.channel_weights()) == pytest.approx(
        expected, rel=1e-5)
    assert mean_loss(network, val, weights=replace(
        SETTINGS, loss_weights=(3.0,) * 6).channel_weights()) == pytest.approx(
        mean_loss(network, val), rel=1e-6)
    output = tmp_path / "weighted.pt"
    result = train(dataset_path, output, epochs=2, seed=0, settings=weighted, progress=False,
                   prepared=prepared)
    assert load_checkpoint(output).training["loss_weights"] == list(weights)
    assert result.model_id != load_checkpoint(trained).model_id
    train(dataset_path, tmp_path / "plain.pt", epochs=1, seed=0, settings=SETTINGS,
          progress=False, prepared=prepared)
    with pytest.raises(ValueError, match=r"other settings.*loss_weights"):
        train(dataset_path, tmp_path / "plain.pt", epochs=2, seed=0, settings=weighted,
              progress=False, prepared=prepared, resume=True)
    with pytest.raises(ValueError, match="loss_weights must be 6"):
        TrainSettings(loss_weights=(1.0, 1.0, 1.0, 1.0, 0.0, 1.0))
    assert parse_channel_weights(["recrystallized_fraction=2.5"]) == (1, 1, 1, 1, 2.5, 1)
    for bad in ("grain=2", "grain_size_um", "ux_mm=fast"):
        with pytest.raises(ValueError, match="--channel-weight"):
            parse_channel_weights([bad])


# --------------------------------------------------------------------------- checkpoint
def test_checkpoint_round_trip_and_model_id(trained: Path, tmp_path: Path) -> None:
    ckpt = load_checkpoint(trained)
    x, s = torch.rand(4, 3, 32), torch.rand(4, 9)
    copy = tmp_path / "copy.pt"
    again = save_checkpoint(copy, ckpt.network, ckpt.normalization, ckpt.dataset,
                            ckpt.training, {"other": "metrics"})
    assert again == ckpt.model_id  # content hash: metrics and dates do not count
    loaded = load_checkpoint(copy)
    with torch.inference_mode():
        assert torch.equal(loaded.network(x, s), ckpt.network(x, s))
    assert loaded.normalization == ckpt.normalization and loaded.config == ckpt.config
    assert not loaded.network.training
    with torch.no_grad():
        ckpt.network.head[0].bias[0] += 1e-4
    changed = save_checkpoint(tmp_path / "changed.pt", ckpt.network, ckpt.normalization)
    assert changed != ckpt.model_id
    other_norm = replace(ckpt.normalization, output_hi=ckpt.normalization.output_hi * 1.01)
    assert compute_model_id(ckpt.network.state_dict(), other_norm, ckpt.config) != changed


def _blob(path: Path) -> dict:
    return torch.load(path, weights_only=True)


class _Evil:
    def __reduce__(self) -> tuple:
        return (print, ("executed",))


def test_checkpoint_errors_name_file_and_reason(trained: Path, tmp_path: Path) -> None:
    def fails(path: Path, reason: str) -> None:
        with pytest.raises(CheckpointError, match=reason) as info:
            load_checkpoint(path)
        assert str(path) in str(info.value)

    fails(tmp_path / "absent.pt", "not found")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is no checkpoint at all" * 10)
    fails(junk, "not a torch checkpoint")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(trained.read_bytes()[: trained.stat().st_size // 2])
    fails(truncated, "truncated")
    corrupt = tmp_path / "corrupt.pt"
    raw = bytearray(trained.read_bytes())
    with zipfile.ZipFile(trained) as archive:  # flip bytes inside the largest weight record
        big = max(archive.infolist(), key=lambda i: i.file_size)
    start = big.header_offset + 30 + len(big.filename) + len(big.extra) + 64
    raw[start:start + 16] = bytes(b ^ 0xFF for b in raw[start:start + 16])
    corrupt.write_bytes(bytes(raw))
    fails(corrupt, "corrupt|model_id mismatch")
    plain = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(3)}, plain)
    fails(plain, "not a soft-sensor checkpoint")
    blob = _blob(trained)
    for name, edit, reason in (
        ("version.pt", {"format_version": FORMAT_VERSION + 1}, "format version"),
        ("id.pt", {"model_id": "0" * 16}, "model_id mismatch"),
        ("shape.pt", {"architecture": {**blob["architecture"], "hidden_sizes": [512, 512,
                                                                                1024]}},
         "do not match the architecture"),
    ):
        torch.save({**blob, **edit}, tmp_path / name)
        fails(tmp_path / name, reason)
    evil = tmp_path / "evil.pt"
    torch.save({**blob, "metrics": _Evil()}, evil)
    fails(evil, "weights_only")


# --------------------------------------------------------------------------- inference
def test_predict_matches_network_and_validates(trained: Path, dataset: Dataset) -> None:
    sensor = SoftSensor.load(trained)
    rows = mdata.strategy_rows(dataset)
    _, contours = mdata.select_contours(dataset)
    inputs = [decision_inputs(k, contours[0], rows[0]) for k in (1, 2, 3)]
    c = np.stack([i[0] for i in inputs])
    r = np.stack([i[1] for i in inputs])
    torch.set_num_threads(2)
    out = sensor.predict(c, r)
    assert torch.get_num_threads() == 2  # the caller's setting survives the call
    assert out.shape == (3, 6, 21, 11) and out.dtype == np.float32
    assert np.array_equal(out, sensor.predict(c, r))  # deterministic
    # A single sample is a batch of 1 (equal up to float rounding: kernels depend on B).
    np.testing.assert_allclose(sensor.predict(c[2], r[2]), out[2:3], rtol=1e-5, atol=1e-4)
    # Same as the training path (normalize -> torch network -> denormalize), up to float
    # rounding: predict runs the frozen numpy copy of the network.
    prepared = mdata.prepare(dataset)
    norm = prepared.normalization
    cc, rr = torch.from_numpy(c), torch.from_numpy(r)
    with torch.inference_mode():
        ref = norm.physical_outputs(sensor.network(norm.contours(cc, (cc != 0).any(2)),
                                                   norm.strategy(rr, (rr != 0).any(2))))
    _, scale = norm.lo_and_scale("output")
    assert float((np.abs(out - ref.numpy()) / scale[:, None, None]).max()) < 1e-5

    def bad(contours: np.ndarray, strategy: np.ndarray, message: str) -> None:
        with pytest.raises(ValueError, match=message):
            sensor.predict(contours, strategy)

    bad(c[:, :2], r, "shape")
    bad(c, r[:2], "batch sizes differ")
    bad(np.where(np.arange(32) == 5, np.nan, c), r, "NaN or inf")
    bad(np.where(np.arange(32) == 5, 2000.0, c), r, "outside")
    bad(np.where(np.arange(32) == 5, 0.0, c), r, "outside")  # a zero inside a present contour
    latest_absent = c.copy()
    latest_absent[:, 2] = 0
    bad(latest_absent, r, "latest contour")
    hole = r.copy()
    hole[2, 1] = 0
    bad(c, hole, "absent")
    transport = r.copy()
    transport[2, 2, 2] = 5.0
    bad(c, transport, "transport")
    contour_without_row = c.copy()
    contour_without_row[0, 0] = c[2, 0]
    bad(contour_without_row, r, "row is absent")
    assert validate_inputs(c, r)[0].shape == (3, 3, 32)


@pytest.mark.parametrize("config", [
    NetworkConfig(),
    NetworkConfig(conv_channels=(4, 6), kernel_size=5, gru_hidden=8, hidden_sizes=(64, 32),
                  relu_after_gru=True),
    NetworkConfig(conv_channels=(5,), kernel_size=1, gru_hidden=3, hidden_sizes=(7,)),
])
def test_frozen_network_equals_the_torch_network(config: NetworkConfig) -> None:
    """The numpy copy computes the torch module's function (float rounding only), for the
    reference architecture and variants; and its factorized form is the same function."""
    net = build_network(config, seed=1).eval()
    frozen = FrozenNetwork(net)
    generator = torch.Generator().manual_seed(0)
    for batch in (1, 3, 40):
        contours = torch.rand(batch, 3, 32, generator=generator)
        contours[0, 0] = 0.0  # an absent contour
        strategy = torch.rand(batch, 9, generator=generator)
        with torch.inference_mode():
            ref = net(contours, strategy).reshape(batch, -1).numpy()
        out = frozen.forward(contours.numpy(), strategy.numpy())
        assert out.dtype == np.float32 and out.shape == ref.shape
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-5)
    # Shared encodings and an output subset: the same numbers.
    index = np.array([2, 0, 0, 1, 2])
    subset = frozen.output_subset([5, 0, 1385, 700])
    pre = frozen.encode(contours[:3].numpy())[index]
    pre += frozen.strategy_part(strategy[:5].numpy())
    part = frozen.decode(pre, subset)
    with torch.inference_mode():
        full = net(contours[index], strategy[:5]).reshape(5, -1).numpy()
    np.testing.assert_allclose(part, full[:, subset.indices], rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="output indices"):
        frozen.output_subset([1386])


def test_encode_decode_equals_predict_and_validates(trained: Path, dataset: Dataset) -> None:
    sensor = SoftSensor.load(trained)
    rows = mdata.strategy_rows(dataset)
    _, contours = mdata.select_contours(dataset)
    windows = np.stack([decision_inputs(k, contours[i], rows[i])[0]
                        for i in range(3) for k in (1, 2, 3)])  # 9 distinct windows
    strategy = np.stack([decision_inputs(k, contours[i], rows[i])[1]
                         for i in range(3) for k in (1, 2, 3)])
    index = np.array([8, 8, 3, 0, 5, 8])
    r = strategy[index].copy()
    r[:2, 2, 1] = [7.0, 55.0]  # other candidate waits of the same window
    encoding = sensor.encode(windows)
    full = sensor.decode(encoding, r, index)
    expected = sensor.predict(windows[index], r)
    _, scale = sensor.normalization.lo_and_scale("output")
    assert full.shape == (6, 6, 21, 11)
    assert float((np.abs(full - expected) / scale[:, None, None]).max()) < 1e-5
    grain_a = np.flatnonzero(np.arange(1386) // 231 == layout.GRAIN_SIZE)[::7]
    part = sensor.decode(encoding, r, index, grain_a)
    assert part.shape == (6, len(grain_a))
    np.testing.assert_allclose(part, expected.reshape(6, -1)[:, grain_a], rtol=0, atol=1e-4)
    assert np.array_equal(part, sensor.decode(encoding, r, index, grain_a))  # deterministic
    # decode = hidden + outputs; a kept hidden state gives some samples' other outputs.
    hidden = sensor.hidden(encoding, r, index)
    assert not hidden.activations.flags.writeable and len(hidden) == 6
    assert np.array_equal(sensor.outputs(hidden, grain_a), part)
    two = sensor.outputs(hidden, None, [4, 1])
    assert two.shape == (2, 6, 21, 11)
    assert float((np.abs(two - expected[[4, 1]]) / scale[:, None, None]).max()) < 1e-5
    with pytest.raises(ValueError, match="contour_index"):
        sensor.decode(encoding, r, index + 1)
    with pytest.raises(ValueError, match="contour_index"):
        sensor.decode(encoding, r, index[:-1])
    with pytest.raises(ValueError, match="row is absent"):  # k = 3 windows with k = 1 rows
        sensor.decode(encoding, strategy[[0, 0]], np.array([2, 0]))
    with pytest.raises(ValueError, match="outside"):
        sensor.encode(np.where(np.arange(32) == 3, 5000.0, windows))
    assert not encoding.pre_activation.flags.writeable


def test_row_check_scalar_and_vector_paths_agree() -> None:
    """The small-batch row check on Python floats accepts exactly what the vectorized one
    accepts (every presence pattern, with good and bad values), with the same flags."""
    from deepforge_ros.model import inference

    good = [0.1, 10.0, 5.0]
    values = [good, [0.1, 10.0, 0.0], [0.0, 10.0, 0.0], [0.1, -1.0, 0.0], [0.1, 0.0, 0.0],
              [0.1, np.nan, 0.0], [np.inf, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 3.0]]
    for rows in itertools.product(values, repeat=3):
        sample = np.array([rows], dtype=np.float32)
        batch = np.repeat(sample, inference._SCALAR_ROWS + 1, axis=0)  # the vectorized path
        scalar = inference._row_flags_scalar(sample)
        if scalar is None:  # the vectorized path rejects it too, naming the problem
            with pytest.raises(ValueError, match=r"strategy_rows\[0"):
                inference.check_rows(batch)
            continue
        present, first = inference.check_rows(batch)
        assert np.array_equal(scalar[0], present[:1]) and np.array_equal(scalar[1], first[:1])


def test_predict_restores_the_blas_thread_count(trained: Path, dataset: Dataset) -> None:
    from threadpoolctl import threadpool_info, threadpool_limits

    sensor = SoftSensor.load(trained)
    rows = mdata.strategy_rows(dataset)
    _, contours = mdata.select_contours(dataset)
    c, r = decision_inputs(3, contours[0], rows[0])
    with threadpool_limits(2, user_api="blas"):
        before = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
        one = sensor.predict(c, r)
        assert [i["num_threads"] for i in threadpool_info()
                if i["user_api"] == "blas"] == before
        sensor.num_threads = 2
        np.testing.assert_allclose(sensor.predict(c, r), one, rtol=0, atol=1e-3)


def test_default_checkpoint_lookup_names_the_places(monkeypatch: pytest.MonkeyPatch,
                                                    tmp_path: Path) -> None:
    from deepforge_ros.model import inference

    monkeypatch.setattr(inference, "DEFAULT_CHECKPOINT_NAME", "no_such_model.pt")
    with pytest.raises(FileNotFoundError, match=r"no_such_model\.pt"):
        SoftSensor.load()


# --------------------------------------------------------------------------- evaluation
def test_evaluate_report_and_cli(trained: Path, dataset_path: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "fields.png"
    report = evaluate(trained, dataset_path, split="test", noise_k=5.0, n_worst=4, plot=png)
    assert report["dataset_is_training_set"] and report["n_samples"] == 3 * report["n_cycles"]
    assert png.stat().st_size > 10_000 and report["plot_cases"][0]["k"] == 3
    temperature = report["channels"]["temperature_c"]
    assert temperature["mae_pct"] == pytest.approx(100 * temperature["mae"]
                                                   / temperature["range"])
    assert set(report["per_stroke"]) == {"1", "2", "3"}
    assert len(report["worst"]) == 4
    pct = [w["max_error_pct"] for w in report["worst"]]
    assert pct == sorted(pct, reverse=True)
    assert report["worst"][0]["max_error"] == pytest.approx(
        abs(report["worst"][0]["predicted"] - report["worst"][0]["true"]), rel=1e-5)
    noisy = report["ir_noise"]["channels"]["temperature_c"]["mae"]
    assert noisy != temperature["mae"]
    from deepforge_ros.cli import main

    assert main(["evaluate", "--checkpoint", str(trained), "--dataset", str(dataset_path),
                 "--split", "val", "--json"]) == 0
    val = json.loads(capsys.readouterr().out)
    assert val["split"] == "val" and val["model_id"] == report["model_id"]
    assert main(["evaluate", "--checkpoint", str(tmp_path / "none.pt"), "--dataset",
                 str(dataset_path)]) == 2
    assert "not found" in capsys.readouterr().out
