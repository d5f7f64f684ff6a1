"""Signed part measurements (SECURITY.md, "Signed measurements"): the Ed25519 encoding of a
measurement, the controller's keeper that applies only what a trusted lab signed, the simulated
lab's signatures, ``deepforge measure --key``, and across processes a controller with lab keys
attacked by a second participant (unsigned, signed with another key, changed after signing)."""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from deepforge_msgs.msg import PartMeasurement
from rclpy.serialization import deserialize_message, serialize_message

from deepforge_ros.control.correction import GrainCorrection, Measurement, all_nodes
from deepforge_ros.graph import auth, topics
from deepforge_ros.graph.data import Command
from deepforge_ros.graph.learning import CorrectionKeeper, SimulatedLab
from deepforge_ros.launching import NodeGraph
from deepforge_ros.nodes import convert
from deepforge_ros.spec import load_spec
from tests.graph_probe import Probe
from tests.test_measurement_graph import (
    DEEPFORGE,
    WAITS_S,
    corrections,
    fields_of,
    forge,
    lab_measurement,
    level,
    predicted_grain,
    wait_ends,
)

SPEC = load_spec()
NAMESPACE = "signed1"
WARN = 1


@pytest.fixture
def lab() -> auth.MeasurementSigner:
    return auth.MeasurementSigner(Ed25519PrivateKey.generate())


def verifier_for(*signers: auth.MeasurementSigner) -> auth.MeasurementVerifier:
    return auth.MeasurementVerifier({s.key_id: s._key.public_key() for s in signers})


def measurement() -> Measurement:
    rows, cols = all_nodes(SPEC)
    return Measurement("press1-20261222T090000-000007", rows[:4], cols[:4],
                       (31.5, 32.25, 33.0, 34.125), "ASTM E112 linear intercept",
                       1_797_000_000_000_000_001, "press1")


# ---------------------------------------------------------------------- the library
def test_a_signed_measurement_verifies_after_a_cdr_round_trip(lab) -> None:
    signed = lab.sign(measurement())
    assert signed.key_id == lab.key_id and len(signed.signature) == auth.SIGNATURE_BYTES
    msg = deserialize_message(serialize_message(convert.measurement_to_msg(signed, 5, "lab")),
                              PartMeasurement)
    back = convert.measurement_from_msg(msg)
    assert back == signed
    assert verifier_for(lab).verify(back) is None


@pytest.mark.parametrize("change", [
    {"workpiece_id": "press1-20261222T090000-000008"}, {"press_id": "press2"},
    {"method": "ASTM E112 planimetric"}, {"measured_at_ns": 1_797_000_000_000_000_002},
    {"rows": (11, 11, 12, 12)}, {"cols": (1, 2, 3, 4)},
    {"grain_size_um": (31.5, 32.25, 33.0, 30.125)},  # the largest value made finer
    {"key_id": "0123456789abcdef"},
])
def test_any_changed_field_breaks_the_measurement_signature(lab, change: dict[str, Any]
                                                            ) -> None:
    signed = lab.sign(measurement())
    reason = verifier_for(lab).verify(replace(signed, **change))
    assert reason is not None
    assert ("bad signature" in reason) or ("unknown key id" in reason)


def test_unsigned_unknown_key_short_signature_and_a_command_signature_are_refused(lab) -> None:
    verifier = verifier_for(lab)
    assert verifier.verify(measurement()) == "unsigned measurement (no signature)"
    rogue = auth.MeasurementSigner(Ed25519PrivateKey.generate())
    reason = verifier.verify(rogue.sign(measurement()))
    assert reason is not None and reason.startswith(f"unknown key id '{rogue.key_id}'")
    assert lab.key_id in reason  # says which keys it trusts
    short = replace(lab.sign(measurement()), signature=b"\x00" * 10)
    assert verifier.verify(short) == "bad signature: 10 bytes, Ed25519 has 64"
    # The lab's key signs commands too: no signed command is a signed measurement (the domain
    # tags differ), whatever bytes an attacker lines up.
    command = Command(1, "wp", 2, 5.0, (5.0, 20.0), 0.3, 0.0, 0.3, 31.0, 10.0, "grid", "m",
                      False, "optimal")
    forged = lab._key.sign(auth.canonical(command, lab.key_id, 7))
    reason = verifier.verify(replace(measurement(), key_id=lab.key_id, signature=forged))
    assert reason is not None and "bad signature" in reason
    assert auth.canonical_measurement(measurement()).startswith(auth.MEASUREMENT_TAG)


# ---------------------------------------------------------------------- the keeper
def test_the_keeper_with_lab_keys_applies_only_what_the_lab_signed(lab, tmp_path: Path
                                                                  ) -> None:
    path = tmp_path / "c.json"
    keeper, _ = CorrectionKeeper.open(path, "press1", SPEC, 0.1, 2.0, verifier_for(lab))
    grain = predicted_grain()
    for event in wait_ends("wp-1"):
        keeper.on_event(event)
    keeper.on_fields(fields_of("wp-1", 3, grain))
    saved = path.read_bytes()
    before = keeper.status(1)
    rogue = auth.MeasurementSigner(Ed25519PrivateKey.generate())
    genuine = lab.sign(lab_measurement("wp-1", grain, bias=2.0))
    attacks = {
        "unsigned measurement (no signature)": lab_measurement("wp-1", grain, bias=-6.0),
        f"unknown key id '{rogue.key_id}'": rogue.sign(lab_measurement("wp-1", grain, -6.0)),
        "bad signature for key": replace(genuine, grain_size_um=tuple(
            v - 8.0 for v in genuine.grain_size_um)),  # finer than measured: a smaller margin
    }
    for reason, forged in attacks.items():
        outcome = keeper.on_measurement(forged)
        assert not outcome.changed
        [warning] = outcome.warnings
        assert warning.startswith(f"measurement refused: wp-1: {reason}") and "\n" not in warning
    assert keeper.status(1) == before and path.read_bytes() == saved
    assert keeper.values()["measurement_keys"] == lab.key_id
    # The genuine one is applied, with the library's numbers.
    outcome = keeper.on_measurement(genuine, 7)
    assert outcome.changed and not outcome.warnings
    reference = GrainCorrection("press1")
    reference.record_prediction("wp-1", grain, WAITS_S[-1])
    reference.apply(genuine, SPEC, 7)
    assert keeper.status(2).bias_um == pytest.approx(reference.mean_um)
    assert GrainCorrection.load(path).measurements == 1
    # Without keys the keeper applies unsigned measurements, and says so.
    open_keeper, _ = CorrectionKeeper.open(tmp_path / "o.json", "press1", SPEC, 0.1, 2.0)
    assert open_keeper.values()["measurement_keys"].startswith("none: unsigned")


def test_the_simulated_lab_signs_what_it_releases(lab) -> None:
    simulated = SimulatedLab(1, 0, "simulated", SPEC, "press1", lab)
    [released] = simulated.part_finished("press1-000001", predicted_grain(), now_ns=42)
    assert released.measured_at_ns == 42 and released.key_id == lab.key_id
    assert verifier_for(lab).verify(released) is None


def test_measure_refuses_a_key_file_it_cannot_use_before_joining_the_graph(tmp_path: Path
                                                                          ) -> None:
    csv = tmp_path / "lab.csv"
    csv.write_text("workpiece_id,row,col,grain_size_um\npress1-000001,10,3,33.0\n")
    private, _, _ = auth.generate_key_pair(tmp_path / "keys", "lab")
    private.chmod(0o644)
    for key, expected in ((private, "is accessible by group or others"),
                          (tmp_path / "missing.key", "not found")):
        result = subprocess.run([str(DEEPFORGE), "measure", str(csv), "--key", str(key),
                                 "--timeout", "1"], capture_output=True, text=True, timeout=60,
                                env=dict(os.environ), check=False)
        assert result.returncode == 2 and result.stdout == ""
        [line] = result.stderr.splitlines()
        assert line.startswith("deepforge measure: ") and expected in line


# ------------------------------------------------------------------ across processes
@pytest.fixture(scope="module")
def defended(tmp_path_factory: pytest.TempPathFactory
             ) -> Iterator[tuple[NodeGraph, Probe, Path, Path]]:
    """mpc_node in its own process trusting one lab key; a probe as the second participant."""
    root = tmp_path_factory.mktemp("signed")
    private, public, _ = auth.generate_key_pair(root / "keys", "lab")
    path = root / "grain_correction.json"
    graph = NodeGraph(root / "logs", dict(os.environ), NAMESPACE,
                      {"mpc": {"correction_file": str(path), "diagnostics_period_s": 0.5,
                               "measurement_public_keys": str(public)}})
    probe = Probe(NAMESPACE)
    try:
        graph.start(["mpc"])
        assert graph.wait_for_output("mpc", "MPC ready", 120.0), graph.processes["mpc"].output()
        yield graph, probe, path, private
    finally:
        probe.close()
        graph.stop_all()


def test_a_second_participant_cannot_move_the_correction_only_the_signed_lab_can(
        defended: tuple[NodeGraph, Probe, Path, Path], tmp_path: Path) -> None:
    graph, probe, path, lab_key = defended
    log = graph.processes["mpc"].output()
    assert "measurement keys: " + auth.key_id_of(auth.load_public_key(lab_key)) in log
    start = probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: True, 60.0)
    workpiece = f"{NAMESPACE}-test-000001"
    grain = predicted_grain()
    forge(probe, workpiece, grain)
    probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: workpiece in m.detail, 30.0)
    time.sleep(1.0)
    count = len(corrections(probe))
    saved = path.read_bytes()
    genuine = auth.MeasurementSigner.from_file(lab_key).sign(
        lab_measurement(workpiece, grain, bias=1.5))
    rogue = auth.MeasurementSigner(Ed25519PrivateKey.generate())
    finer = lab_measurement(workpiece, grain, bias=-6.0)  # what an attacker wants applied
    attacks = [
        (finer, "unsigned measurement (no signature)"),
        (rogue.sign(finer), f"unknown key id '{rogue.key_id}'"),
        (replace(genuine, grain_size_um=tuple(v - 7.5 for v in genuine.grain_size_um)),
         "bad signature for key"),
    ]
    probe.publisher(topics.PART_MEASUREMENTS, PartMeasurement)
    probe.wait_matched(topics.PART_MEASUREMENTS.name, 1)
    for forged, reason in attacks:
        probe.measurement(convert.measurement_to_msg(forged, time.time_ns(), "rogue-lab"))
        probe.wait_for(topics.DIAGNOSTICS.name, lambda a, reason=reason: any(
            level(s) == WARN and "measurement refused" in s.message and reason in s.message
            for s in a.status), 30.0)
    time.sleep(0.5)
    assert len(corrections(probe)) == count, "a forged measurement changed the correction"
    assert path.read_bytes() == saved
    assert all(reason in graph.processes["mpc"].output() for _, reason in attacks)
    # The lab, with its key, through `deepforge measure --key`.
    csv = tmp_path / "lab.csv"
    csv.write_text("workpiece_id,row,col,grain_size_um,method\n" + "".join(
        f"{workpiece},{r},{c},{v!r},ASTM E112\n" for r, c, v in zip(
            genuine.rows, genuine.cols, genuine.grain_size_um, strict=True)))
    result = subprocess.run([str(DEEPFORGE), "measure", str(csv), "--namespace", NAMESPACE,
                             "--key", str(lab_key), "--timeout", "60"], capture_output=True,
                            text=True, timeout=120, env=dict(os.environ), check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"signed by key {genuine.key_id}" in result.stdout
    applied = probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: m.measurements == 1, 30.0)
    assert applied.last_workpiece_id == workpiece
    assert applied.measurements == start.measurements + 1
    assert applied.last_residual_um == pytest.approx(1.5, abs=1e-6)
    assert GrainCorrection.load(path, NAMESPACE).measurements == 1
    assert np.isfinite(applied.margin_um)
