"""Authenticated wait-time commands (SECURITY.md): the Ed25519 library, the press's gate, the
audit of a recorded run, the key files, and across processes a real graph attacked by other
participants on the isolated domain (a forger that copies each real command with another wait,
one posing under the controller's node name, one that replays old signed commands)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from deepforge_ros.graph import auth
from deepforge_ros.graph.audit import CommandAudit
from deepforge_ros.graph.data import Command, Event, Phase
from deepforge_ros.graph.press import (
    NOT_AUTHENTICATED_WARNING,
    CommandGate,
    is_authentication_failure,
    parse_wait_end_detail,
    wait_end_detail,
)

ROOT = Path(__file__).resolve().parents[1]
S = 1_000_000_000
WP = "press1-20261213T104025-000001"


def command(k: int = 2, wait: float = 5.0, wp: str = WP, stamp_ns: int = 100 * S) -> Command:
    plan = tuple([wait] + [20.0] * (3 - k))
    return Command(stamp_ns, wp, k, wait, plan, 0.35, 0.0, 0.35, 31.4, 11.5, "grid",
                   "model-abc", False, "optimal")


@pytest.fixture
def signer() -> auth.CommandSigner:
    return auth.CommandSigner(Ed25519PrivateKey.generate(), first_sequence=1000)


def verifier_for(*signers: auth.CommandSigner) -> auth.CommandVerifier:
    return auth.CommandVerifier({s.key_id: s._key.public_key() for s in signers})


# ---------------------------------------------------------------------- the library
def test_a_signed_command_verifies_after_a_cdr_round_trip(signer) -> None:
    from deepforge_msgs.msg import WaitTimeCommand
    from rclpy.serialization import deserialize_message, serialize_message

    from deepforge_ros.nodes import convert

    signed = signer.sign(replace(command(), detail="x" * 900))  # detail is cut to 500 on the wire
    assert signed.sequence == 1001 and len(signed.signature) == 64
    assert signed.key_id == signer.key_id and len(signer.key_id) == 16
    wire = deserialize_message(serialize_message(convert.command_to_msg(signed)),
                               WaitTimeCommand)
    received = convert.command_from_msg(wire)
    assert verifier_for(signer).verify(received) is None
    assert received.signature == signed.signature and received.sequence == signed.sequence


@pytest.mark.parametrize("change", [
    {"wait_time_s": 60.0}, {"planned_wait_times_s": (5.0, 25.0)}, {"workpiece_id": "other"},
    {"stroke_index": 3}, {"stamp_ns": 101 * S}, {"model_id": "another-model"},
    {"fallback": True}, {"detail": "changed"}, {"predicted_max_grain_size_um": 20.0},
    {"sequence": 5000}, {"optimizer": "dual_annealing"},
])
def test_any_changed_field_breaks_the_signature(signer, change) -> None:
    tampered = replace(signer.sign(command()), **change)
    reason = verifier_for(signer).verify(tampered)
    assert reason is not None and reason.startswith("bad signature"), reason


def test_a_replayed_command_is_refused_by_its_sequence_number(signer) -> None:
    verifier = verifier_for(signer)
    first, second = signer.sign(command(2)), signer.sign(command(3, 20.0))
    assert verifier.verify(first) is None and verifier.verify(second) is None
    for old in (first, second):  # the same bytes again, later: a replay
        reason = verifier.verify(old)
        assert reason is not None and "replayed" in reason and str(second.sequence) in reason


def test_unsigned_unknown_key_and_wrong_key_are_refused(signer) -> None:
    other = auth.CommandSigner(Ed25519PrivateKey.generate())
    verifier = verifier_for(signer)
    assert "unsigned" in (verifier.verify(command()) or "")
    assert "unknown key id" in (verifier.verify(other.sign(command())) or "")
    # Another key's signature under the trusted key id: a forgery.
    forged = replace(other.sign(command()), key_id=signer.key_id)
    assert (verifier.verify(forged) or "").startswith("bad signature")
    assert "64" in (verifier.verify(replace(signer.sign(command()), signature=b"x")) or "")


def test_a_restarted_controller_continues_above_its_earlier_sequence_numbers() -> None:
    key = Ed25519PrivateKey.generate()
    before = auth.CommandSigner(key).sign(command())
    time.sleep(0.001)
    after = auth.CommandSigner(key).sign(command(3))
    verifier = auth.CommandVerifier({auth.key_id_of(key.public_key()): key.public_key()})
    assert verifier.verify(before) is None and verifier.verify(after) is None


def test_the_stamp_window_refuses_stale_and_future_commands(signer) -> None:
    verifier = verifier_for(signer)
    now = 1000 * S
    assert "stale" in (verifier.verify(signer.sign(command(stamp_ns=now - 200 * S)), now) or "")
    assert "after" in (verifier.verify(signer.sign(command(stamp_ns=now + 60 * S)), now) or "")
    assert verifier.verify(signer.sign(command(stamp_ns=now - 2 * S)), now) is None


# ---------------------------------------------------------------------- the press's gate
def test_the_gate_authenticates_before_any_other_check(signer) -> None:
    gate = CommandGate(verifier=verifier_for(signer))
    gate.new_workpiece(WP)
    gate.begin_stroke(2)
    gate.begin_wait(2)
    forged = replace(signer.sign(command(2)), wait_time_s=60.0, planned_wait_times_s=(60.0, 20.0))
    reason = gate.offer(forged, 0.1)
    assert is_authentication_failure(reason) and "bad signature" in str(reason)
    assert gate.wait is not None and gate.wait.is_default  # nothing changed
    genuine = signer.sign(command(2))
    assert gate.offer(genuine, 0.1) is None
    assert gate.wait.wait_time_s == 5.0
    assert f"key {signer.key_id}, sequence {genuine.sequence}" in gate.wait.source
    assert "replayed" in str(gate.offer(genuine, 0.2))
    # A signed command for another workpiece or wait: authentic, and refused by the gate.
    other = gate.offer(signer.sign(command(2, wp="press1-20261213T104025-000002")), 0.2)
    assert other is not None and "holds" in other and not is_authentication_failure(other)
    assert "at stroke 2" in str(gate.offer(signer.sign(command(3, 20.0)), 0.2))


def test_without_keys_the_gate_applies_unsigned_commands() -> None:
    gate = CommandGate()
    gate.new_workpiece(WP)
    gate.begin_stroke(2)
    gate.begin_wait(2)
    assert not gate.authenticated and gate.offer(command(2), 0.1) is None


def test_the_wait_end_detail_round_trips_rejections_even_with_hostile_text() -> None:
    hostile = 'command for workpiece \'x; rejected commands: ["y"]\', the press holds ...'
    detail = wait_end_detail("from command for wait 2", ["bad signature", hostile])
    assert parse_wait_end_detail(detail) == ("from command for wait 2",
                                             ["bad signature", hostile])
    assert parse_wait_end_detail("from default") == ("from default", [])
    many = parse_wait_end_detail(wait_end_detail("from default", ["r"] * 50))[1]
    assert len(many) == 21 and many[-1] == "... and 30 more"


# ---------------------------------------------------------------------- the audit
def wait_end(k: int, wait: float, source: str, rejections: tuple[str, ...] = (),
             default: bool = False) -> Event:
    return Event(0, WP, k, Phase.WAIT_END, wait_time_s=wait, wait_time_is_default=default,
                 detail=wait_end_detail(source, list(rejections)))


def test_the_audit_finds_an_applied_forgery_without_keys() -> None:
    audit = CommandAudit()
    for c in (command(1, 5.0), command(2, 5.0), command(3, 20.0)):
        assert audit.on_command(c)
    assert not audit.on_command(replace(command(2, 60.0)))  # the forger's copy
    for e in (wait_end(1, 30.0, "from forced: a stalled handler"),
              wait_end(2, 60.0, "from command for wait 2"),
              wait_end(3, 20.0, "from command for wait 3")):
        audit.on_event(e)
    result = audit.result()
    assert [w["status"] for w in result["waits"]] == ["forced", "differs", "ok"]
    assert "applied 60 s, the controller commanded 5 s" in result["differences"][0]
    assert len(result["foreign_commands"]) == 1 and not result["ok"]


def test_the_audit_with_keys_counts_only_verified_commands(signer) -> None:
    key = {signer.key_id: signer._key.public_key()}
    audit = CommandAudit(key)
    genuine = [signer.sign(command(1, 5.0)), signer.sign(command(2, 5.0)),
               signer.sign(command(3, 20.0))]
    assert not audit.on_command(replace(command(2, 1.0), key_id=signer.key_id,
                                        signature=b"\0" * 64))  # a forgery, recorded first
    for c in genuine:
        assert audit.on_command(c)
    assert not audit.on_command(genuine[1])  # replayed
    audit.on_event(wait_end(1, 30.0, "from forced: a stalled handler"))
    audit.on_event(wait_end(2, 5.0, "from command for wait 2", ("not authenticated: bad",)))
    audit.on_event(wait_end(3, 20.0, "from command for wait 3"))
    result = audit.result()
    assert result["differences"] == [] and result["authenticated"]
    assert [f["reason"][:13] for f in result["foreign_commands"]] == ["bad signature",
                                                                       "replayed comm"]
    assert result["rejected"][0]["reason"] == "not authenticated: bad" and not result["ok"]


def test_a_clean_run_passes_and_missing_commands_are_not_differences() -> None:
    audit = CommandAudit()
    audit.on_command(command(1, 5.0))  # wait 1: (5, 20, 20); no command for waits 2 and 3
    audit.on_event(wait_end(1, 5.0, "from command for wait 1"))
    audit.on_event(wait_end(2, 20.0, "from plan of an earlier command for wait 2; no command "
                            "for wait 2 arrived"))
    audit.on_event(wait_end(3, 20.0, "from plan of an earlier command for wait 3"))
    assert audit.result()["ok"]
    lone = CommandAudit()
    lone.on_event(wait_end(1, 10.0, "from default", default=True))
    lone.on_event(wait_end(2, 7.0, "from command for wait 2"))  # nobody we know sent it
    result = lone.result()
    assert [w["status"] for w in result["waits"]] == ["default", "differs"]


# ---------------------------------------------------------------------- key files
def test_generated_keys_have_owner_only_private_files_and_a_derived_key_id(tmp_path) -> None:
    import hashlib

    from cryptography.hazmat.primitives import serialization

    private, public, key_id = auth.generate_key_pair(tmp_path / "keys")
    assert private.stat().st_mode & 0o777 == 0o600 and public.stat().st_mode & 0o777 == 0o644
    raw = auth.load_public_key(public).public_bytes(serialization.Encoding.Raw,
                                                    serialization.PublicFormat.Raw)
    assert key_id == hashlib.sha256(raw).digest()[:8].hex()
    assert auth.CommandSigner.from_file(private).key_id == key_id
    assert list(auth.load_public_keys([public])) == [key_id]
    with pytest.raises(auth.KeyFileError, match="exists"):
        auth.generate_key_pair(tmp_path / "keys")
    private.chmod(0o640)
    with pytest.raises(auth.KeyFileError, match=r"group or others \(mode 0640\).*chmod 600"):
        auth.load_private_key(private)
    with pytest.raises(auth.KeyFileError, match="not found"):
        auth.load_public_key(tmp_path / "none.pub")


def deepforge(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deepforge_ros.cli", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_the_keys_command_generates_and_shows_and_refuses_in_one_line(tmp_path) -> None:
    made = deepforge("keys", "generate", str(tmp_path / "k"), "--json")
    assert made.returncode == 0, made.stderr
    info = json.loads(made.stdout)
    shown = deepforge("keys", "show", info["public_key"])
    assert shown.returncode == 0 and info["key_id"] in shown.stdout
    again = deepforge("keys", "generate", str(tmp_path / "k"))
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1
    Path(info["private_key"]).chmod(0o644)
    loose = deepforge("keys", "show", info["private_key"])
    assert loose.returncode == 2 and "chmod 600" in loose.stderr
    assert "Traceback" not in loose.stderr + again.stderr


def test_mpc_node_refuses_a_private_key_others_can_read(tmp_path) -> None:
    from deepforge_ros.launching import executable

    private, _, _ = auth.generate_key_pair(tmp_path)
    private.chmod(0o644)
    result = subprocess.run([str(executable("mpc_node")), "--ros-args", "-p",
                             f"signing_key:={private}"], capture_output=True, text=True,
                            timeout=120, env=dict(os.environ))
    assert result.returncode == 2, result.stderr
    [line] = result.stderr.strip().splitlines()[-1:]
    assert "cannot start" in line and str(private) in line and "chmod 600" in line


# ---------------------------------------------------------------------- across processes
NS = "auth"
NODES = ("recorder", "mpc", "soft_sensor")
ATTACKER = ROOT / "tests" / "procs" / "attacker.py"
ERROR = b"\x02"


class Attackers:
    """Hostile participants, each its own OS process on the test run's domain."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[str]] = {}

    def start(self, label: str, *args: str) -> None:
        log = open(self.log_dir / f"{label}.log", "w")  # noqa: SIM115 - closed with the process
        self.procs[label] = subprocess.Popen(
            [sys.executable, str(ATTACKER), *args], stdout=log, stderr=subprocess.STDOUT,
            text=True, env=dict(os.environ) | {"PYTHONUNBUFFERED": "1"}, cwd=ROOT)

    def output(self, label: str) -> str:
        return (self.log_dir / f"{label}.log").read_text()

    def sent(self, label: str) -> list[dict[str, object]]:
        return [json.loads(line) for line in self.output(label).splitlines()
                if line.startswith("{")]

    def wait_ready(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        for label in self.procs:
            while "ready" not in self.output(label):
                assert self.procs[label].poll() is None, self.output(label)
                assert time.monotonic() < deadline, f"{label} not ready: {self.output(label)}"
                time.sleep(0.1)

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def attacked_run(root: Path, keys: bool, attackers: list[tuple[str, ...]]
                 ) -> tuple[Path, str, Attackers]:
    """One realtime paper-case cycle with the given attackers started before the press;
    returns (bag, plant log, attackers)."""
    from deepforge_ros.launching import NodeGraph

    bag = root / "bag"
    overrides: dict[str, dict[str, object]] = {
        "plant": {"mode": "realtime", "real_time_factor": 10.0, "scenario": "paper",
                  "cycles": 1, "exit_when_done": True, "graph_wait_s": 60.0,
                  "expected_nodes": ["soft_sensor", "mpc", "recorder"]},
        "soft_sensor": {"use_sim_time": True}, "mpc": {"use_sim_time": True},
        "recorder": {"output_dir": str(bag)},
    }
    if keys:
        private, public, _ = auth.generate_key_pair(root / "keys")
        overrides["mpc"]["signing_key"] = str(private)
        overrides["plant"]["command_public_keys"] = str(public)
    hostile = Attackers(root)
    with NodeGraph(root / "logs", dict(os.environ), NS, overrides) as graph:
        try:
            graph.start(NODES)
            for node in ("mpc", "soft_sensor"):
                assert graph.wait_for_output(node, "ready", 120.0), graph.processes[node].output()
            for label, *args in attackers:
                hostile.start(label, *args)
            hostile.wait_ready()
            graph.start(["plant"])
            code = graph.wait("plant", 240.0)
            plant_log = graph.processes["plant"].output()
            assert code == 0, plant_log[-3000:]
            time.sleep(0.5)
        finally:
            hostile.stop()
            graph.stop_all(order=("soft_sensor", "mpc", "recorder"))
    assert any(bag.glob("*.mcap")), "no bag"
    return bag, plant_log, hostile


def plant_statuses(bag: Path) -> list[tuple[bytes, str]]:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    from deepforge_ros.commands.run import bag_messages

    return [(s.level, s.message) for topic, _, cdr, _ in bag_messages(bag)
            if topic == "/diagnostics" for s in deserialize_message(cdr, DiagnosticArray).status
            if s.name.startswith(f"/{NS}/plant")]


def rerun(bag: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return deepforge("replay", str(bag), "--rerun", *args)


@pytest.fixture(scope="module")
def defended(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, Attackers]:
    root = tmp_path_factory.mktemp("defended")
    return attacked_run(root, True, [("intruder", "forge", NS, "intruder", "60", "1"),
                                    ("posing", "forge", NS, "mpc", "1", "60"),
                                    ("replayer", "replay", NS, "replayer", "60", "1")])


@pytest.mark.ros
def test_with_keys_every_forged_and_replayed_command_is_rejected_with_the_reason(defended):
    from deepforge_ros.commands.run import bag_messages
    from deepforge_ros.io import run_report

    bag, log, hostile = defended
    forged = hostile.sent("intruder") + hostile.sent("posing")
    replayed = hostile.sent("replayer")
    assert len(forged) >= 6 and len(replayed) >= 2, (forged, replayed)  # they did attack
    assert log.count("bad signature") >= len(forged)
    assert log.count("replayed command") >= len(replayed)
    [press] = run_report.read_run(bag_messages(bag), auth.load_public_keys(
        [bag.parent / "keys" / "controller.pub"])).values()
    [cycle] = press.cycles.values()
    # The part's waits are the MPC's: wait 1 forced by the disturbance, 2 and 3 commanded.
    assert cycle.applied_waits_s[1] == 30.0 and sorted(cycle.commands) == [1, 2, 3]
    for k in (2, 3):
        assert cycle.applied_waits_s[k] == cycle.commands[k].wait_time_s
        assert cycle.applied_waits_s[k] not in (1.0, 60.0)
    from deepforge_ros import layout
    from deepforge_ros.spec import load_spec

    assert load_spec().met(cycle.truth[3].data[layout.GRAIN_SIZE])
    result = press.audit.result()
    assert result["differences"] == []
    reasons = [r["reason"] for r in result["rejected"]]
    assert sum("bad signature" in r for r in reasons) >= len(forged) - 2  # all but any after
    assert any("replayed" in r for r in reasons)  # the last WAIT_END are recorded too


@pytest.mark.ros
def test_a_second_publisher_and_a_second_controller_name_are_errors(defended):
    bag, log, _ = defended
    errors = [m for level, m in plant_statuses(bag) if level == ERROR]
    assert any("publishers on" in m and f"/{NS}/intruder" in m for m in errors), errors[:5]
    assert any(f"2 nodes named /{NS}/mpc" in m for m in errors), errors[:5]
    assert "command path:" in log and "publishers on" in log
    assert NOT_AUTHENTICATED_WARNING not in log


@pytest.mark.ros
def test_rerun_of_the_defended_run_lists_the_rejections_and_fails(defended):
    bag, _, _ = defended
    result = rerun(bag, "--public-key", str(bag.parent / "keys" / "controller.pub"))
    assert result.returncode == 1, result.stdout + result.stderr
    assert "identical" in result.stdout.splitlines()[0]  # the decisions are reproduced
    assert "rejected (" in result.stdout and "bad signature" in result.stdout
    assert "DIFFERS" not in result.stdout


@pytest.mark.ros
def test_without_keys_a_forgery_is_applied_warned_about_and_caught_by_rerun(tmp_path):
    bag, log, hostile = attacked_run(tmp_path, False,
                                     [("intruder", "forge", NS, "intruder", "60")])
    assert hostile.sent("intruder"), hostile.output("intruder")
    assert f"{NOT_AUTHENTICATED_WARNING}: no command_public_keys" in log  # at start
    statuses = plant_statuses(bag)
    assert statuses and all(NOT_AUTHENTICATED_WARNING in m and level >= b"\x01"
                            for level, m in statuses)
    result = rerun(bag)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "DIFFERS" in result.stdout and "applied 60 s, the controller commanded" in \
        result.stdout, result.stdout
    assert "NOT verified" in result.stdout


@pytest.mark.ros
def test_deepforge_run_is_authenticated_by_default_and_its_rerun_is_clean(tmp_path):
    run = deepforge("run", "--mode", "lockstep", "--bags", str(tmp_path), "--no-plot",
                    timeout=400.0)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "all as commanded" in run.stdout and "verified with key" in run.stdout, run.stdout
    [bag] = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert (bag / auth.RUN_PUBLIC_KEY_NAME).is_file()
    assert not list(bag.rglob("*.key"))  # the run's private key is gone
    log = (bag / "logs" / "plant.log").read_text()
    assert "commands are authenticated" in log and NOT_AUTHENTICATED_WARNING not in log
    result = rerun(bag)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "applied the controller's commands" in result.stdout
