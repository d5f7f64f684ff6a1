"""DDS security (SECURITY.md): what the middleware here can and cannot do, and the keystore the
project ships the means to make.

The Fast DDS in the PyPI wheels is built without the DDS Security plugins, and rmw_fastrtps
refuses to start a participant that asks for security (Enforce or Permissive) instead of
running it unprotected; these tests record that. The keystore of scripts/make_keystore.py (the
SROS2 layout, for a deployment whose Fast DDS has the plugins) is checked with openssl: the
certificates chain to its CA, the governance and permissions are signed by it, and the grants
let only the mpc enclave publish ``press/wait_time_cmd`` and nobody set another node's
parameters, while covering every endpoint the real nodes create.
"""

from __future__ import annotations

import fnmatch
import os
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from rclpy.node import Node, NodeNameNonExistentError

from deepforge_ros.launching import NodeGraph, executable

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "make_keystore.py"
NODES = ("plant", "soft_sensor", "mpc", "recorder")
ENCLAVES = [f"/deepforge/{n}" for n in (*NODES, "operator", "lab")]
LAB_CLIENT = "deepforge_measure"  # the node `deepforge measure` runs as, in the lab enclave
# What rmw_fastrtps loads from an enclave directory (rmw_fastrtps_shared_cpp, security files).
RMW_FILES = ("identity_ca.cert.pem", "cert.pem", "key.pem", "permissions_ca.cert.pem",
             "governance.p7s", "permissions.p7s")
NO_SECURITY = "This Fast DDS version doesn't have the security libraries"

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl command")


def openssl(*args: str | Path, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["openssl", *map(str, args)], capture_output=True, text=True,
                          timeout=60, check=check)


def make_keystore(path: Path, *extra: str) -> Path:
    result = subprocess.run([sys.executable, str(SCRIPT), str(path), *extra], cwd=ROOT,
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    return path


@pytest.fixture(scope="module")
def keystore(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One enclave per node role, for any press."""
    return make_keystore(tmp_path_factory.mktemp("keystore") / "ks")


@pytest.fixture(scope="module")
def press_keystore(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One enclave per node and press (sec1, sec2), each limited to its own press."""
    return make_keystore(tmp_path_factory.mktemp("keystore") / "ks", "--press", "sec1", "sec2")


# ---------------------------------------------------------------------- permissions, read back
@dataclass
class Rule:
    allow: bool
    domains: list[tuple[int, int]]
    publish: list[str] = field(default_factory=list)
    subscribe: list[str] = field(default_factory=list)


@dataclass
class Grant:
    subject: str
    rules: list[Rule]
    default_allow: bool

    def allows(self, action: str, topic: str, domain: int = 0) -> bool:
        """DDS Security semantics: the first rule whose domains and topic expressions (fnmatch
        patterns) match decides, else the default."""
        for rule in self.rules:
            patterns = rule.publish if action == "publish" else rule.subscribe
            in_domain = any(lo <= domain <= hi for lo, hi in rule.domains)
            if in_domain and any(fnmatch.fnmatchcase(topic, p) for p in patterns):
                return rule.allow
        return self.default_allow


def verified(p7s: Path, ca: Path) -> str:
    """The content of an S/MIME document whose signature by ``ca`` verifies (else fails)."""
    result = openssl("smime", "-verify", "-text", "-in", p7s, "-CAfile", ca, check=False)
    assert result.returncode == 0 and "Verification successful" in result.stderr, result.stderr
    return result.stdout


def grant_of(enclave_dir: Path) -> Grant:
    """The grant as the middleware would read it: from the signed permissions."""
    xml = verified(enclave_dir / "permissions.p7s", enclave_dir / "permissions_ca.cert.pem")
    [grant] = ET.fromstring(xml).iter("grant")
    rules = []
    for element in grant:
        if element.tag not in ("allow_rule", "deny_rule"):
            continue
        domains = [(int(d.text or 0), int(d.text or 0)) for d in element.iter("id")]
        domains += [(int(r.findtext("min") or 0), int(r.findtext("max") or 232))
                    for r in element.iter("id_range")]
        rules.append(Rule(element.tag == "allow_rule", domains,
                          [t.text or "" for p in element.iter("publish") for t in p.iter("topic")],
                          [t.text or "" for s in element.iter("subscribe")
                           for t in s.iter("topic")]))
    return Grant(grant.findtext("subject_name") or "", rules,
                 (grant.findtext("default") or "").strip() == "ALLOW")


def grants(keystore: Path) -> dict[str, Grant]:
    found = {}
    for permissions in sorted((keystore / "enclaves").rglob("permissions.p7s")):
        directory = permissions.parent
        found["/" + directory.relative_to(keystore / "enclaves").as_posix()] = grant_of(directory)
    return found


def who(grants_: dict[str, Grant], action: str, topic: str, domain: int = 0) -> set[str]:
    return {name for name, g in grants_.items() if g.allows(action, topic, domain)}


# ---------------------------------------------------------------------- the middleware here
def _fastdds_wheel_files() -> tuple[Path, Path, Path]:
    prefix = Path(sys.prefix)
    config = prefix / "include" / "fastrtps" / "config.h"
    library = next(iter(sorted((prefix / "lib").glob("libfastrtps.so.*.*.*"))), None)
    rmw = prefix / "lib" / "librmw_fastrtps_shared_cpp.so"
    if not config.exists() or library is None or not rmw.exists():
        pytest.skip(f"not the PyPI wheels' Fast DDS under {prefix} (a ROS install?): these "
                    "facts are about the wheels")
    return config, library, rmw


def test_the_pypi_fast_dds_is_built_without_the_dds_security_plugins() -> None:
    config, library, rmw = _fastdds_wheel_files()
    assert "#define HAVE_SECURITY 0" in config.read_text(encoding="utf-8")
    data = library.read_bytes()
    # A -DSECURITY=ON build registers these plugins by name; this one only knows that
    # security is disabled (it drops the security tokens of remote participants).
    for plugin in (b"builtin.PKI-DH", b"builtin.Access-Permissions", b"builtin.AES-GCM-GMAC"):
        assert plugin not in data, plugin
    assert b"Received PID_PERMISSIONS_TOKEN but security is disabled" in data
    # rmw_fastrtps was compiled against it: only the refusal, no dds.sec.* properties.
    rmw_data = rmw.read_bytes()
    assert NO_SECURITY.encode() in rmw_data and b"dds.sec.auth.plugin" not in rmw_data


def _try_node(keystore: Path, strategy: str, enclave: str) -> subprocess.CompletedProcess[str]:
    code = ("import rclpy\n"
            f"rclpy.init(args=['--ros-args', '--enclave', {enclave!r}])\n"
            "node = rclpy.create_node('probe')\n"
            "print('NODE CREATED', flush=True)\n")
    env = dict(os.environ) | {"ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": strategy,
                              "ROS_SECURITY_KEYSTORE": str(keystore)}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=60, check=False)


def test_a_node_asked_for_security_is_refused_never_started_unprotected(
        keystore: Path, tmp_path: Path) -> None:
    _fastdds_wheel_files()
    # The project's own node, with its enclave in a complete keystore: one line, exit 2.
    env = dict(os.environ) | {"ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": "Enforce",
                              "ROS_SECURITY_KEYSTORE": str(keystore)}
    mpc = subprocess.run([str(executable("mpc_node")), "--ros-args", "--enclave",
                          "/deepforge/mpc"], capture_output=True, text=True, env=env, timeout=60,
                         check=False)
    assert mpc.returncode == 2 and "[MPCNode] cannot start" in mpc.stderr, mpc.stderr
    assert NO_SECURITY in mpc.stderr and "-DSECURITY=ON" in mpc.stderr
    # Permissive does not help: rmw_fastrtps refuses any security directory it is given.
    permissive = _try_node(keystore, "Permissive", "/deepforge/mpc")
    assert permissive.returncode != 0 and NO_SECURITY in permissive.stderr
    assert "NODE CREATED" not in permissive.stdout
    # An enclave missing from the keystore: rcl refuses under Enforce ...
    missing = _try_node(keystore, "Enforce", "/deepforge/rogue")
    assert missing.returncode != 0 and "SECURITY ERROR" in missing.stderr, missing.stderr
    # ... but Permissive then runs WITHOUT security: why a deployment must use Enforce.
    unprotected = _try_node(keystore, "Permissive", "/deepforge/rogue")
    assert unprotected.returncode == 0 and "NODE CREATED" in unprotected.stdout


# ---------------------------------------------------------------------- the keystore
def test_the_keystore_has_the_sros2_layout(keystore: Path) -> None:
    public, private, enclaves = keystore / "public", keystore / "private", keystore / "enclaves"
    ca_cert, ca_key = public / "ca.cert.pem", private / "ca.key.pem"
    for role in ("identity_ca", "permissions_ca"):
        assert (public / f"{role}.cert.pem").resolve() == ca_cert.resolve()
        assert (private / f"{role}.key.pem").resolve() == ca_key.resolve()
    assert (enclaves / "governance.xml").is_file() and (enclaves / "governance.p7s").is_file()
    assert sorted(grants(keystore)) == sorted(ENCLAVES)
    for enclave in ENCLAVES:
        directory = enclaves / enclave.strip("/")
        for name in (*RMW_FILES, "permissions.xml"):
            assert (directory / name).is_file(), (enclave, name)
        assert (directory / "identity_ca.cert.pem").resolve() == ca_cert.resolve()
        assert (directory / "governance.p7s").resolve() == (enclaves / "governance.p7s").resolve()
        # Links are relative: the keystore can be moved or mounted elsewhere.
        assert not os.readlink(directory / "identity_ca.cert.pem").startswith("/")
        assert (directory / "key.pem").stat().st_mode & 0o777 == 0o600
    assert ca_key.stat().st_mode & 0o777 == 0o600 and private.stat().st_mode & 0o777 == 0o700
    # No private key of the CA below enclaves/ (what is deployed to a host).
    assert not [p for p in enclaves.rglob("*") if p.name.startswith("ca.key")]


def test_the_keystore_holds_a_command_and_a_lab_key_pair_per_press_each_split_in_two(
        keystore: Path, press_keystore: Path) -> None:
    from deepforge_ros.graph import auth

    ids = set()
    for root, prefixes in ((keystore, [""]), (press_keystore, ["sec1/", "sec2/"])):
        for prefix in prefixes:
            base = root / "enclaves" / "deepforge" / prefix
            private, public = base / "mpc" / "command.key", base / "plant" / "command.pub"
            assert private.stat().st_mode & 0o777 == 0o600
            signer = auth.CommandSigner.from_file(private)
            assert list(auth.load_public_keys([public])) == [signer.key_id]
            assert not (base / "mpc" / "command.pub").exists()
            assert not list((base / "plant").glob("*.key"))  # the press holds no private key
            ids.add(signer.key_id)
    assert len(ids) == 3  # one controller key per press: press1's cannot command press2
    # And one lab key per press: the private key in the lab enclave, the public key in the mpc
    # enclave (the controller verifies, it cannot sign a measurement).
    lab_ids = set()
    for root, prefixes in ((keystore, [""]), (press_keystore, ["sec1/", "sec2/"])):
        for prefix in prefixes:
            base = root / "enclaves" / "deepforge" / prefix
            private = base / "lab" / "measurement.key"
            assert private.stat().st_mode & 0o777 == 0o600
            lab_signer = auth.MeasurementSigner.from_file(private)
            assert list(auth.load_public_keys([base / "mpc" / "measurement.pub"])) == [
                lab_signer.key_id]
            assert not (base / "mpc" / "measurement.key").exists()
            assert not (base / "lab" / "measurement.pub").exists()
            lab_ids.add(lab_signer.key_id)
    assert len(lab_ids) == 3 and not lab_ids & ids


def test_certificates_and_signed_documents_verify_against_the_keystore_ca(
        keystore: Path, tmp_path: Path) -> None:
    enclaves = keystore / "enclaves"
    ca = keystore / "public" / "ca.cert.pem"
    ca_text = openssl("x509", "-in", ca, "-noout", "-text").stdout
    assert "CA:TRUE" in ca_text and "Certificate Sign" in ca_text
    governance = verified(enclaves / "governance.p7s", ca)
    assert governance == (enclaves / "governance.xml").read_text(encoding="utf-8")
    rule = ET.fromstring(governance).find(".//domain_rule")
    assert rule is not None
    assert rule.findtext("allow_unauthenticated_participants") == "false"
    assert rule.findtext("enable_join_access_control") == "true"
    topic_rule = rule.find(".//topic_rule")
    assert topic_rule is not None
    for flag in ("enable_read_access_control", "enable_write_access_control"):
        assert topic_rule.findtext(flag) == "true"
    assert topic_rule.findtext("data_protection_kind") == "ENCRYPT"
    for enclave in ENCLAVES:
        directory = enclaves / enclave.strip("/")
        cert = directory / "cert.pem"
        assert openssl("verify", "-CAfile", ca, cert).stdout.strip() == f"{cert}: OK"
        subject = openssl("x509", "-in", cert, "-noout", "-subject", "-nameopt",
                          "RFC2253").stdout.strip()
        assert subject == f"subject=CN={enclave}"
        assert grant_of(directory).subject == f"CN={enclave}"  # the grant names this cert
        public_key = openssl("x509", "-in", cert, "-noout", "-pubkey").stdout
        assert openssl("pkey", "-in", directory / "key.pem", "-pubout").stdout == public_key
        signed = verified(directory / "permissions.p7s", directory / "permissions_ca.cert.pem")
        assert signed == (directory / "permissions.xml").read_text(encoding="utf-8")
    # A recorder that grants itself the command topic no longer verifies.
    original = (enclaves / "deepforge" / "recorder" / "permissions.p7s").read_text()
    forged = tmp_path / "permissions.p7s"
    forged.write_text(original.replace("<topic>rt/diagnostics</topic>",
                                       "<topic>rt/*/press/wait_time_cmd</topic>", 1))
    assert forged.read_text() != original
    result = openssl("smime", "-verify", "-in", forged, "-CAfile", ca, check=False)
    assert result.returncode != 0 and "Verification failure" in result.stderr
    # So does a grant signed by another CA (another keystore's).
    other = make_keystore(tmp_path / "other")
    result = openssl("smime", "-verify", "-in", other / "enclaves/deepforge/mpc/permissions.p7s",
                     "-CAfile", ca, check=False)
    assert result.returncode != 0


def test_only_the_mpc_enclave_may_publish_wait_time_commands(keystore: Path,
                                                             press_keystore: Path) -> None:
    shared = grants(keystore)
    for domain in (0, 42, 232):
        assert who(shared, "publish", "rt/press1/press/wait_time_cmd", domain) == {
            "/deepforge/mpc"}
    assert who(shared, "subscribe", "rt/press1/press/wait_time_cmd") == {
        "/deepforge/plant", "/deepforge/recorder", "/deepforge/operator"}
    # The rest of the command path: only the plant tells the cell's state, only the soft
    # sensor the contours and fields the MPC decides on.
    assert who(shared, "publish", "rt/press1/press/events") == {"/deepforge/plant"}
    assert who(shared, "publish", "rt/press1/deepforge/surface_temperature") == {
        "/deepforge/soft_sensor"}
    assert who(shared, "publish", "rt/press1/deepforge/fields") == {"/deepforge/soft_sensor"}
    # Nobody may change the press's bounds (set_parameters of the plant); the operator may
    # read them.
    for service in ("set_parameters", "set_parameters_atomically"):
        assert who(shared, "publish", f"rq/press1/plant/{service}Request") == set()
    assert who(shared, "publish", "rq/press1/plant/get_parametersRequest") == {
        "/deepforge/operator"}
    assert all(not g.default_allow for g in shared.values())
    # Part measurements move the controller's margin: only the plant's simulated lab and the
    # lab's client may publish them, and the lab's client nothing else of the graph.
    assert who(shared, "publish", "rt/press1/quality/part_measurements") == {
        "/deepforge/plant", "/deepforge/lab"}
    lab = shared["/deepforge/lab"]
    for topic in ("press/wait_time_cmd", "press/events", "deepforge/fields",
                  "deepforge/grain_correction", "ir_camera/image"):
        assert not lab.allows("publish", f"rt/press1/{topic}")
        assert not lab.allows("subscribe", f"rt/press1/{topic}")
    # Per press: the MPC of press sec1 cannot command press sec2.
    per_press = grants(press_keystore)
    assert len(per_press) == 12
    for press in ("sec1", "sec2"):
        assert who(per_press, "publish", f"rt/{press}/press/wait_time_cmd") == {
            f"/deepforge/{press}/mpc"}
    assert who(per_press, "publish", "rt/press1/press/wait_time_cmd") == set()


@pytest.mark.ros
def test_the_grants_cover_every_endpoint_the_real_nodes_create(
        press_keystore: Path, tmp_path: Path) -> None:
    """Started without security (it cannot be enabled here), the four nodes of press sec1
    and the lab's client (`deepforge measure`, waiting for a controller that never comes)
    show the DDS endpoints they create; each must be allowed by its enclave's grant, or the
    node would be cut off on a secured deployment."""
    import rclpy
    from rclpy.context import Context

    per_press = grants(press_keystore)
    graph = NodeGraph(tmp_path / "logs", dict(os.environ), "sec1", {
        "plant": {"mode": "lockstep", "scenario": "custom", "cycles": 1, "graph_wait_s": 0.0,
                  "expected_nodes": [], "command_timeout_s": 0.1},
        "soft_sensor": {"use_sim_time": True}, "mpc": {"use_sim_time": True},
        "recorder": {"output_dir": str(tmp_path / "bag")}})
    context = Context()
    rclpy.init(context=context)
    probe = rclpy.create_node("security_probe", context=context)
    endpoints: dict[str, dict[str, set[str]]] = {}
    enclave = dict.fromkeys(NODES) | {LAB_CLIENT: "lab"}
    csv = tmp_path / "lab.csv"
    csv.write_text("workpiece_id,row,col,grain_size_um\nsec1-000001,10,3,33.0\n")
    lab = None
    try:
        graph.start(NODES)
        lab = subprocess.Popen([str(executable("deepforge")), "measure", str(csv),
                                "--namespace", "sec1", "--controller", "nobody", "--timeout",
                                "90"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               env=dict(os.environ))
        for node in ("mpc", "soft_sensor"):  # endpoints made, models loaded
            assert graph.wait_for_output(node, "ready", 60.0), graph.processes[node].output()
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            endpoints = {node: _endpoints(probe, node, "/sec1") for node in enclave}
            if "rt/sec1/press/wait_time_cmd" in endpoints["mpc"]["publish"] and all(
                    e["subscribe"] and any(t.startswith("rq/") for t in e["subscribe"])
                    for e in endpoints.values()):
                time.sleep(1.0)  # discovery settles: take the final picture
                endpoints = {node: _endpoints(probe, node, "/sec1") for node in enclave}
                break
            time.sleep(0.2)
    finally:
        if lab is not None:
            lab.terminate()
            lab.wait(timeout=30)
        probe.destroy_node()
        rclpy.try_shutdown(context=context)
        graph.stop_all()
    assert "rt/sec1/press/wait_time_cmd" in endpoints["plant"]["subscribe"], endpoints
    assert len(endpoints["recorder"]["subscribe"]) >= 9
    assert "rt/sec1/quality/part_measurements" in endpoints[LAB_CLIENT]["publish"], endpoints
    for node, actions in endpoints.items():
        grant = per_press[f"/deepforge/sec1/{enclave[node] or node}"]
        for action, names in actions.items():
            refused = sorted(n for n in names if not grant.allows(action, n))
            assert not refused, (node, action, refused)


def _endpoints(probe: Node, node: str, namespace: str) -> dict[str, set[str]]:
    """The raw DDS topic names a node writes and reads (rt/ topics, rq/ rr/ service topics);
    empty while discovery has not seen the node yet."""
    try:
        return {"publish": {name for name, _ in probe.get_publisher_names_and_types_by_node(
                    node, namespace, no_demangle=True)},
                "subscribe": {name for name, _ in probe.get_subscriber_names_and_types_by_node(
                    node, namespace, no_demangle=True)}}
    except NodeNameNonExistentError:
        return {"publish": set(), "subscribe": set()}
