"""Signed part measurements (SECURITY.md, "Signed measurements"): the Ed25519 encoding of a
measurement, the controller's keeper that applies only what a trusted lab signed, the simulated
lab's signatures, ``deepforge measure --key``, and across processes a controller with lab keys
attacked by a second participant (unsigned, signed with another key, changed after signing)."""

from __future__ import annotations

import json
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
from deepforge_msgs.msg import MicrostructureField, PartMeasurement
from rclpy.serialization import deserialize_message, serialize_message

from deepforge_ros.control.correction import GrainCorrection, Measurement, all_nodes
from deepforge_ros.graph import auth, topics
from deepforge_ros.graph.data import Command, Event, Phase
from deepforge_ros.graph.learning import CONFLICTS_KEPT, CorrectionKeeper, SimulatedLab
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


def signed_keeper(lab: auth.MeasurementSigner, path: Path) -> CorrectionKeeper:
    """A keeper at risk 0.1 that applies only what ``lab`` signed."""
    keeper, _ = CorrectionKeeper.open(path, "press1", SPEC, 0.1, 2.0, verifier_for(lab))
    return keeper


def forged_and_predicted(keeper: CorrectionKeeper, part: str, grain: np.ndarray) -> None:
    """The part's WAIT_END events and the soft sensor's y3 of it."""
    for event in wait_ends(part):
        keeper.on_event(event)
    keeper.on_fields(fields_of(part, 3, grain))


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


@pytest.mark.parametrize("forged_first", [False, True])
def test_a_forged_prediction_makes_a_conflict_never_a_smaller_margin(
        lab, tmp_path: Path, forged_first: bool) -> None:
    """The residual's other half: y3 and WAIT_END 3 are unauthenticated. A second, different
    y3 of a part (published before or after the genuine one) or a second WAIT_END 3 with
    another wait makes the part a conflict: the genuine signed measurement is refused and the
    correction does not move, instead of learning a bias the press does not have."""
    path = tmp_path / "c.json"
    keeper, _ = CorrectionKeeper.open(path, "press1", SPEC, 0.05, 2.0, verifier_for(lab))
    grain = predicted_grain()
    coarser = grain + 6.0  # the attacker's y3: the measured parts then look finer
    order = [coarser, grain] if forged_first else [grain, coarser]
    for event in wait_ends("wp-1"):
        keeper.on_event(event)
    first = keeper.on_fields(fields_of("wp-1", 3, order[0]))
    assert first.changed and not first.warnings  # kept: nothing tells them apart yet
    second = keeper.on_fields(fields_of("wp-1", 3, order[1]))
    [warning] = second.warnings
    assert warning.startswith("wp-1: a second final prediction differs from the first by up "
                              "to 6 um: the part is not learned from")
    assert "wp-1" not in keeper.correction.predictions
    assert not keeper.on_fields(fields_of("wp-1", 3, grain)).changed  # stays a conflict
    before = keeper.status(1)
    outcome = keeper.on_measurement(lab.sign(lab_measurement("wp-1", grain, bias=3.0)))
    assert not outcome.changed
    assert outcome.warnings[0].startswith("measurement refused: wp-1: a second final "
                                          "prediction differs")
    assert keeper.status(1) == before and GrainCorrection.load(path).measurements == 0
    # The same part delivered again (the soft sensor's history after a restart) is no conflict.
    for event in wait_ends("wp-2"):
        keeper.on_event(event)
    keeper.on_fields(fields_of("wp-2", 3, grain))
    again = keeper.on_fields(fields_of("wp-2", 3, grain))
    assert not again.changed and not again.warnings and "wp-2" in keeper.correction.predictions
    # A second WAIT_END 3 with another last wait is a conflict too.
    late = keeper.on_event(Event(99, "wp-2", 3, Phase.WAIT_END, wait_time_s=60.0))
    assert late.warnings and "a second WAIT_END 3 says 60 s, the first 20 s" in late.warnings[0]
    assert "wp-2" not in keeper.correction.predictions


@pytest.mark.parametrize("held", [True, False], ids=["measurement-held", "forged-before-wait-end"])
def test_a_measurement_compared_with_a_forged_prediction_is_undone_when_the_genuine_comes(
        lab, tmp_path: Path, held: bool) -> None:
    """The forger's y3 reaches the controller before the soft sensor's: the genuine signed
    measurement is compared with it and moves the bias (the attack review moved it by
    -0.5 um over 30 parts without a warning). The genuine y3 that follows is a second,
    different prediction of a part learned from: the update is taken back exactly, the part
    is a conflict, and the replayed measurement is refused."""
    grain = predicted_grain()
    keepers = []
    for name in ("attacked", "reference"):
        keeper = signed_keeper(lab, tmp_path / f"{name}.json")
        forged_and_predicted(keeper, "wp-0", grain)  # one honest part learned from first
        assert keeper.on_measurement(lab.sign(lab_measurement("wp-0", grain, bias=1.0))).changed
        keepers.append(keeper)
    keeper, honest = keepers
    forged_and_predicted(honest, "wp-1", grain)  # the reference: predicted, not measured
    reference = json.loads(json.dumps(honest.correction.to_json()))
    forged, signed = grain + 6.0, lab.sign(lab_measurement("wp-1", grain, bias=0.5))
    if held:  # the lab is faster than the soft sensor; the forger answers WAIT_END 3 first
        keeper.on_fields(fields_of("wp-1", 2, grain))
        assert "held" in keeper.on_measurement(signed).info[0]
        for event in wait_ends("wp-1"):
            keeper.on_event(event)
        applied = keeper.on_fields(fields_of("wp-1", 3, forged))
    else:  # the forged y3 before WAIT_END 3, the measurement before the genuine y3
        keeper.on_fields(fields_of("wp-1", 3, forged))
        for event in wait_ends("wp-1"):
            keeper.on_event(event)
        applied = keeper.on_measurement(signed)
    assert applied.changed and keeper.correction.measurements == 2
    assert keeper.correction.mean_um < honest.correction.mean_um  # moved down
    genuine = keeper.on_fields(fields_of("wp-1", 3, grain))
    assert genuine.changed
    assert any("a second final prediction differs from the first by up to 6 um" in w
               for w in genuine.warnings)
    assert any("its measurement's update is undone" in w for w in genuine.warnings)
    after = json.loads(json.dumps(keeper.correction.to_json()))
    for doc in (after, reference):  # (the receive times of wp-0's measurement differ)
        doc["log"] = [{k: v for k, v in u.items() if k != "received_at_ns"} for u in doc["log"]]
    assert {k: after[k] for k in ("posterior", "measurements", "measured", "log")} == {
        k: reference[k] for k in ("posterior", "measurements", "measured", "log")}
    assert GrainCorrection.load(tmp_path / "attacked.json").measurements == 1  # saved
    assert not keeper.on_measurement(signed).changed  # the replay: a conflict, refused


def test_an_update_later_parts_built_on_is_not_undone_but_said(lab, tmp_path: Path) -> None:
    keeper = signed_keeper(lab, tmp_path / "c.json")
    grain = predicted_grain()
    for part in ("wp-1", "wp-2"):
        forged_and_predicted(keeper, part, grain)
    assert keeper.on_measurement(lab.sign(lab_measurement("wp-1", grain, bias=1.0))).changed
    assert keeper.on_measurement(lab.sign(lab_measurement("wp-2", grain, bias=1.0))).changed
    state = keeper.correction.to_json()
    late = keeper.on_fields(fields_of("wp-1", 3, grain + 2.0))
    assert any("cannot be undone; check the correction" in w for w in late.warnings)
    assert keeper.correction.to_json()["posterior"] == state["posterior"]


def test_a_conflict_pushed_out_by_junk_conflicts_still_refuses_its_signed_measurement(
        lab, tmp_path: Path) -> None:
    """The conflict list is bounded (200): junk conflicts push a genuine one out, then a
    forged y3 and WAIT_END 3 make the part look new. The genuine signed measurement that was
    refused for the conflict stays refused when it is replayed (only the lab's verified
    measurements fill that list, which the forger cannot)."""
    keeper = signed_keeper(lab, tmp_path / "c.json")
    grain = predicted_grain()
    forged_and_predicted(keeper, "wp-1", grain)
    keeper.on_fields(fields_of("wp-1", 3, grain + 1.0))  # the conflict
    signed = lab.sign(lab_measurement("wp-1", grain, bias=0.0))
    assert not keeper.on_measurement(signed).changed
    for i in range(CONFLICTS_KEPT + 5):
        keeper.on_fields(fields_of(f"junk-{i}", 3, grain))
        keeper.on_fields(fields_of(f"junk-{i}", 3, grain + 1.0))
    assert "wp-1" not in keeper.conflicts
    for event in wait_ends("wp-1"):
        keeper.on_event(event)
    keeper.on_fields(fields_of("wp-1", 3, grain + 8.0))
    replay = keeper.on_measurement(signed)
    assert not replay.changed and keeper.correction.measurements == 0
    assert "its measurement was refused before" in replay.warnings[0]


def test_fields_and_events_with_huge_ids_are_ignored_in_one_short_line(
        lab, tmp_path: Path) -> None:
    keeper = signed_keeper(lab, tmp_path / "c.json")
    grain = predicted_grain()
    huge = "w" * 200_000
    for event in wait_ends(huge):
        assert not keeper.on_event(event).changed
    [warning] = keeper.on_fields(fields_of(huge, 3, grain)).warnings
    assert "a workpiece id of 200000 characters (at most 128)" in warning and len(warning) < 200
    assert not keeper.correction.predictions and not keeper.last_waits
    assert (tmp_path / "c.json").exists() is False  # nothing was saved for it
    from deepforge_ros.nodes.common import TEXT_MAX_CHARS, bounded
    assert bounded("x" * 10) == "x" * 10
    cut = bounded("x" * 8_000_000)
    assert len(cut) < TEXT_MAX_CHARS + 40 and cut.endswith("... (8000000 characters)")


def test_a_part_is_learned_from_once_and_ids_are_bounded(lab, tmp_path: Path) -> None:
    keeper = signed_keeper(lab, tmp_path / "c.json")
    grain = predicted_grain()
    forged_and_predicted(keeper, "wp-1", grain)
    signed = lab.sign(lab_measurement("wp-1", grain, bias=2.0))
    assert keeper.on_measurement(signed).changed
    # The prediction is spent: the y3 delivered again changes nothing, and a republished one
    # cannot bring the part back to be learned from again, however many measurements later.
    assert "wp-1" not in keeper.correction.predictions
    assert not keeper.on_fields(fields_of("wp-1", 3, grain)).changed
    keeper.correction.measured.clear()  # as if MEASURED_KEPT later parts had pushed it out
    replay = keeper.on_measurement(signed)
    assert not replay.changed and "no prediction of this part is kept" in replay.warnings[0]
    # A huge workpiece id is refused in one short line, and /diagnostics repeats little.
    huge = lab.sign(replace(lab_measurement("wp-1", grain), workpiece_id="w" * 1_000_000))
    [warning] = keeper.on_measurement(huge).warnings
    assert "workpiece id of 1000000 characters (at most 128)" in warning and len(warning) < 200
    assert len(keeper.values()["correction_last_refused"]) < 400


def test_measure_refuses_a_far_future_measurement_time_in_one_line(tmp_path: Path) -> None:
    csv = tmp_path / "lab.csv"
    csv.write_text("workpiece_id,row,col,grain_size_um,measured_at\n"
                   "press1-000001,10,3,33.0,1e12\n")  # Unix seconds: the year 33658
    private, _, _ = auth.generate_key_pair(tmp_path / "keys", "lab")
    result = subprocess.run([str(DEEPFORGE), "measure", str(csv), "--key", str(private),
                             "--timeout", "1"], capture_output=True, text=True, timeout=60,
                            env=dict(os.environ), check=False)
    assert result.returncode == 2 and result.stdout == ""
    [line] = result.stderr.splitlines()
    assert "measured_at_ns 1000000000000000000000 is not a time" in line


def test_key_files_a_verifier_must_not_trust(tmp_path: Path) -> None:
    private, public, key_id = auth.generate_key_pair(tmp_path / "keys", "lab")
    assert list(auth.load_public_keys([public], allow_private=False)) == [key_id]
    with pytest.raises(auth.KeyFileError, match="is a private key: give the verifier only"):
        auth.load_public_keys([private], allow_private=False)
    public.chmod(0o666)  # anyone may swap in a key of their own
    with pytest.raises(auth.KeyFileError, match=r"writable by anyone .*chmod 644"):
        auth.load_public_key(public)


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
    # Signed for this press (the file names none): no other press trusting the key takes it.
    assert f"signed by key {genuine.key_id} for press {NAMESPACE}" in result.stdout
    applied = probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: m.measurements == 1, 30.0)
    assert applied.last_workpiece_id == workpiece
    assert applied.measurements == start.measurements + 1
    assert applied.last_residual_um == pytest.approx(1.5, abs=1e-6)
    assert GrainCorrection.load(path, NAMESPACE).measurements == 1
    assert np.isfinite(applied.margin_um)


def test_a_second_publisher_of_predictions_cannot_steer_the_correction_either(
        defended: tuple[NodeGraph, Probe, Path, Path]) -> None:
    """The residual's other half across processes: an attacker participant re-publishes the
    part's y3 a few um coarser after the soft sensor (here the probe) published it. The part
    becomes a conflict with a WARN, and the lab's genuine signed measurement is refused."""
    graph, probe, path, lab_key = defended
    workpiece = f"{NAMESPACE}-test-000002"
    grain = predicted_grain()
    forge(probe, workpiece, grain)
    probe.wait_for(topics.GRAIN_CORRECTION.name, lambda m: workpiece in m.detail, 30.0)
    attacker = Probe(NAMESPACE, "attacker")
    try:
        attacker.publisher(topics.FIELDS, MicrostructureField)
        attacker.wait_matched(topics.FIELDS.name, 1)
        attacker.fields(convert.fields_to_msg(fields_of(workpiece, 3, grain + 6.0,
                                                        time.time_ns())))
        probe.wait_for(topics.DIAGNOSTICS.name, lambda a: any(
            level(s) == WARN and f"{workpiece}: a second final prediction differs" in s.message
            for s in a.status), 30.0)
    finally:
        attacker.close()
    time.sleep(1.0)
    count, saved = len(corrections(probe)), path.read_bytes()
    genuine = auth.MeasurementSigner.from_file(lab_key).sign(
        lab_measurement(workpiece, grain, bias=3.0))
    probe.measurement(convert.measurement_to_msg(genuine, time.time_ns(), "lab"))
    probe.wait_for(topics.DIAGNOSTICS.name, lambda a: any(
        level(s) == WARN and f"measurement refused: {workpiece}: a second final prediction"
        in s.message for s in a.status), 30.0)
    time.sleep(0.5)
    assert len(corrections(probe)) == count, "the refused measurement moved the correction"
    assert "the part is not learned from" in graph.processes["mpc"].output()
    assert GrainCorrection.from_json(json.loads(path.read_bytes())).measurements == (
        GrainCorrection.from_json(json.loads(saved)).measurements)
