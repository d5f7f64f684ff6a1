"""Create an SROS2-style DDS security keystore for the DeepForge graph (``ros2 security`` is not
on PyPI; this writes the same layout with Debian's ``openssl`` command).

    python scripts/make_keystore.py KEYSTORE                       # one enclave per node role
    python scripts/make_keystore.py KEYSTORE --press press1 press2  # one per node and press

Layout (as ``ros2 security create_keystore`` + ``create_enclave`` write it)::

    KEYSTORE/public/ca.cert.pem          identity_ca.cert.pem, permissions_ca.cert.pem -> it
    KEYSTORE/private/ca.key.pem          identity_ca.key.pem, permissions_ca.key.pem -> it
    KEYSTORE/enclaves/governance.xml     + governance.p7s (S/MIME, signed by the CA)
    KEYSTORE/enclaves/<enclave>/         cert.pem, key.pem, permissions.xml, permissions.p7s,
                                         identity_ca.cert.pem, permissions_ca.cert.pem and
                                         governance.p7s (links)

Enclaves: ``/deepforge/<node>`` (or ``/deepforge/<press>/<node>`` with ``--press``) for plant,
soft_sensor, mpc and recorder, plus ``operator`` (an HMI: reads every topic and parameter,
writes nothing) and ``lab`` (the lab's client, ``deepforge measure``: publishes part
measurements and nothing else of the graph). Each grant allows exactly the topics the node
uses by the topic contract (deepforge_ros/graph/topics.py), its own parameter services and the
ROS graph topics, and denies everything else: only the mpc enclave may publish
``press/wait_time_cmd``, only the plant (its simulated lab) and the lab part measurements,
nobody may call ``set_parameters`` of another node. Governance: no unauthenticated
participants, join and read/write access control, discovery, liveliness and data encrypted
(SROS2's default). Keys are EC P-256, certificates SHA-256; private keys are mode 0600.

Command keys (application-level authentication, SECURITY.md, independent of DDS Security): per
press, the controller's Ed25519 key pair for signing wait-time commands, the private key in the
mpc enclave (``command.key``, mode 0600) and its public key in the plant enclave
(``command.pub``): ``mpc_node -p signing_key:=.../mpc/command.key`` and ``plant_node -p
command_public_keys:=.../plant/command.pub``. Measurement keys, the same way: per press, the
lab's Ed25519 key pair for signing part measurements, the private key in the lab enclave
(``measurement.key``, mode 0600) and its public key in the mpc enclave (``measurement.pub``):
``deepforge measure --key .../lab/measurement.key`` and ``mpc_node -p
measurement_public_keys:=.../mpc/measurement.pub`` (``--no-command-keys`` leaves both pairs
out).

A node uses its enclave with ``--ros-args --enclave /deepforge/mpc`` and
``ROS_SECURITY_KEYSTORE=KEYSTORE ROS_SECURITY_ENABLE=true ROS_SECURITY_STRATEGY=Enforce``, on
an rmw_fastrtps whose Fast DDS was built with security (not the PyPI wheels: SECURITY.md).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from xml.sax.saxutils import escape

from deepforge_ros.commands.measure import NODE_NAME as LAB_CLIENT_NODE
from deepforge_ros.graph import auth, topics

NODES = (topics.PLANT_NODE, topics.SOFT_SENSOR_NODE, topics.MPC_NODE, topics.RECORDER_NODE)
OPERATOR = "operator"
LAB = "lab"  # the enclave of the lab's client (deepforge measure, node LAB_CLIENT_NODE)
# Which contract topics each node publishes and subscribes (README, "The ROS 2 graph").
PUBLISHES: dict[str, tuple[topics.Topic, ...]] = {
    topics.PLANT_NODE: (topics.IR_IMAGE, topics.PRESS_EVENTS, topics.GROUND_TRUTH,
                        topics.DIE_TEMPERATURE, topics.PART_MEASUREMENTS, topics.CLOCK,
                        topics.DIAGNOSTICS),  # (part measurements: its simulated lab)
    topics.SOFT_SENSOR_NODE: (topics.SURFACE_TEMPERATURE, topics.FIELDS,
                              topics.GRAIN_SIZE_IMAGE, topics.DIAGNOSTICS),
    topics.MPC_NODE: (topics.WAIT_TIME_CMD, topics.GRAIN_CORRECTION, topics.DIAGNOSTICS),
    topics.RECORDER_NODE: (topics.DIAGNOSTICS,),
}
SUBSCRIBES: dict[str, tuple[topics.Topic, ...]] = {
    topics.PLANT_NODE: (topics.WAIT_TIME_CMD,),
    topics.SOFT_SENSOR_NODE: (topics.IR_IMAGE, topics.PRESS_EVENTS, topics.CLOCK),
    topics.MPC_NODE: (topics.SURFACE_TEMPERATURE, topics.PRESS_EVENTS, topics.FIELDS,
                      topics.PART_MEASUREMENTS, topics.CLOCK),
    topics.RECORDER_NODE: topics.TOPICS,
}
# Read-only parameter services an operator may call (never set_parameters*).
READ_SERVICES = ("describe_parameters", "get_parameter_types", "get_parameters",
                 "list_parameters", "get_type_description")
DOMAINS = (0, 232)  # every DDS domain id a ROS_DOMAIN_ID can map to
VALID_DAYS = 3650


@dataclass
class Grant:
    """One enclave's allowed DDS topics (ROS name mangling: rt/ topics, rq/ rr/ services)."""

    enclave: str
    publish: list[str] = field(default_factory=list)
    subscribe: list[str] = field(default_factory=list)


def dds_topic(topic: topics.Topic, press: str) -> list[str]:
    """The DDS names of a contract topic in a press namespace (``*`` = any namespace).
    ``/clock`` is also accepted in the press namespace (several presses in one domain)."""
    if topic.name.startswith("/"):
        names = [f"rt{topic.name}"]
        if topic is topics.CLOCK:
            names.append(f"rt/{press}/clock")
        return names
    return [f"rt/{press}/{topic.name}"]


def node_grant(node: str, press: str | None) -> Grant:
    """What one node of the graph may publish and subscribe."""
    ns = press or "*"
    enclave = f"/deepforge/{press}/{node}" if press else f"/deepforge/{node}"
    grant = Grant(enclave)
    for topic in PUBLISHES[node]:
        grant.publish += dds_topic(topic, ns)
    for topic in SUBSCRIBES[node]:
        grant.subscribe += dds_topic(topic, ns)
    # Every node: its log and parameter events, and serving its own parameter services.
    grant.publish += ["rt/rosout", "rt/parameter_events", f"rr/{ns}/{node}/*Reply"]
    grant.subscribe += ["rt/parameter_events", f"rq/{ns}/{node}/*Request"]
    return grant


def operator_grant(press: str | None) -> Grant:
    """An HMI: sees every topic and reads every parameter; publishes no topic of the graph."""
    ns = press or "*"
    grant = Grant(f"/deepforge/{press}/{OPERATOR}" if press else f"/deepforge/{OPERATOR}")
    for topic in topics.TOPICS:
        grant.subscribe += dds_topic(topic, ns)
    grant.subscribe += ["rt/rosout", "rt/parameter_events"]
    grant.publish += ["rt/rosout", "rt/parameter_events"]
    grant.publish += [f"rq/{ns}/*/{service}Request" for service in READ_SERVICES]
    grant.subscribe += [f"rr/{ns}/*/{service}Reply" for service in READ_SERVICES]
    return grant


def lab_grant(press: str | None) -> Grant:
    """The lab's client: publishes part measurements; reads and writes nothing else."""
    ns = press or "*"
    grant = Grant(f"/deepforge/{press}/{LAB}" if press else f"/deepforge/{LAB}")
    grant.publish += dds_topic(topics.PART_MEASUREMENTS, ns)
    grant.publish += ["rt/rosout", "rt/parameter_events", f"rr/{ns}/{LAB_CLIENT_NODE}/*Reply"]
    grant.subscribe += ["rt/parameter_events", f"rq/{ns}/{LAB_CLIENT_NODE}/*Request"]
    return grant


def _topics_xml(names: list[str]) -> str:
    unique = list(dict.fromkeys(names))
    return "".join(f"            <topic>{escape(n)}</topic>\n" for n in unique)


def permissions_xml(grant: Grant, not_before: datetime, not_after: datetime) -> str:
    """The grant in the OMG DDS Security permissions format (as SROS2 writes it)."""
    domains = (f"<id_range><min>{DOMAINS[0]}</min><max>{DOMAINS[1]}</max></id_range>")
    fmt = "%Y-%m-%dT%H:%M:%S"
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_permissions.xsd">
  <permissions>
    <grant name="{escape(grant.enclave)}">
      <subject_name>CN={escape(grant.enclave)}</subject_name>
      <validity>
        <not_before>{not_before.strftime(fmt)}</not_before>
        <not_after>{not_after.strftime(fmt)}</not_after>
      </validity>
      <allow_rule>
        <domains>{domains}</domains>
        <publish>
          <topics>
{_topics_xml(grant.publish)}          </topics>
        </publish>
        <subscribe>
          <topics>
{_topics_xml(grant.subscribe)}          </topics>
        </subscribe>
      </allow_rule>
      <allow_rule>
        <domains>{domains}</domains>
        <publish>
          <topics>
            <topic>ros_discovery_info</topic>
          </topics>
        </publish>
        <subscribe>
          <topics>
            <topic>ros_discovery_info</topic>
          </topics>
        </subscribe>
      </allow_rule>
      <default>DENY</default>
    </grant>
  </permissions>
</dds>
"""


GOVERNANCE_XML = f"""<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_governance.xsd">
  <domain_access_rules>
    <domain_rule>
      <domains>
        <id_range><min>{DOMAINS[0]}</min><max>{DOMAINS[1]}</max></id_range>
      </domains>
      <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
      <enable_join_access_control>true</enable_join_access_control>
      <discovery_protection_kind>ENCRYPT</discovery_protection_kind>
      <liveliness_protection_kind>ENCRYPT</liveliness_protection_kind>
      <rtps_protection_kind>SIGN</rtps_protection_kind>
      <topic_access_rules>
        <topic_rule>
          <topic_expression>*</topic_expression>
          <enable_discovery_protection>true</enable_discovery_protection>
          <enable_liveliness_protection>true</enable_liveliness_protection>
          <enable_read_access_control>true</enable_read_access_control>
          <enable_write_access_control>true</enable_write_access_control>
          <metadata_protection_kind>ENCRYPT</metadata_protection_kind>
          <data_protection_kind>ENCRYPT</data_protection_kind>
        </topic_rule>
      </topic_access_rules>
    </domain_rule>
  </domain_access_rules>
</dds>
"""


class Openssl:
    """The ``openssl`` command line (OpenSSL 1.1 or 3)."""

    def __init__(self) -> None:
        tool = shutil.which("openssl")
        if tool is None:
            raise SystemExit("make_keystore: no `openssl` command (Debian: apt-get install "
                             "openssl)")
        self.tool = tool

    def __call__(self, *args: str | Path) -> None:
        result = subprocess.run([self.tool, *map(str, args)], capture_output=True, text=True,
                                timeout=60, check=False)
        if result.returncode != 0:
            raise SystemExit(f"make_keystore: openssl {' '.join(map(str, args))} failed: "
                             f"{result.stderr.strip()}")

    def key(self, path: Path) -> None:
        """A P-256 private key (PKCS#8 PEM), readable by its owner only."""
        self("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256",
             "-out", path)
        path.chmod(0o600)

    def sign(self, document: Path, out: Path, cert: Path, key: Path) -> None:
        """S/MIME clear-signed document (text/plain), as DDS Security expects."""
        self("smime", "-sign", "-text", "-md", "sha256", "-in", document, "-out", out,
             "-signer", cert, "-inkey", key)


def _link(target: str, link: Path) -> None:
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(target)


def create_keystore(root: Path, presses: list[str], days: int = VALID_DAYS) -> list[str]:
    """Write the keystore (refuses a non-empty directory); returns the enclave names."""
    if root.exists() and any(root.iterdir()):
        raise SystemExit(f"make_keystore: {root} exists and is not empty")
    ssl = Openssl()
    public, private, enclaves = root / "public", root / "private", root / "enclaves"
    for directory in (public, private, enclaves):
        directory.mkdir(parents=True, exist_ok=True)
    private.chmod(0o700)
    ca_key, ca_cert = private / "ca.key.pem", public / "ca.cert.pem"
    ssl.key(ca_key)
    ssl("req", "-new", "-x509", "-sha256", "-days", str(days), "-key", ca_key, "-out", ca_cert,
        "-subj", "/CN=deepforge_ros keystore CA", "-addext", "basicConstraints=critical,CA:TRUE",
        # digitalSignature: the CA also signs governance and permissions (S/MIME).
        "-addext", "keyUsage=critical,digitalSignature,keyCertSign,cRLSign")
    for role in ("identity_ca", "permissions_ca"):
        _link("ca.cert.pem", public / f"{role}.cert.pem")
        _link("ca.key.pem", private / f"{role}.key.pem")
    (enclaves / "governance.xml").write_text(GOVERNANCE_XML, encoding="utf-8")
    ssl.sign(enclaves / "governance.xml", enclaves / "governance.p7s", ca_cert, ca_key)

    each: list[str | None] = [*presses] or [None]  # None: one enclave per role, any press
    grants = [g for press in each for g in
              [*(node_grant(n, press) for n in NODES), operator_grant(press), lab_grant(press)]]
    now = datetime.now(UTC).replace(microsecond=0)
    with tempfile.TemporaryDirectory() as scratch:
        extensions = Path(scratch) / "identity.ext"
        extensions.write_text("basicConstraints=critical,CA:FALSE\n"
                              "keyUsage=critical,digitalSignature,keyAgreement\n",
                              encoding="utf-8")
        for grant in grants:
            directory = enclaves / grant.enclave.strip("/")
            directory.mkdir(parents=True)
            up = "../" * (len(directory.relative_to(root).parts))  # back to the keystore root
            key, cert = directory / "key.pem", directory / "cert.pem"
            ssl.key(key)
            csr = Path(scratch) / "request.csr"
            subject = "/CN=" + grant.enclave.replace("/", "\\/")  # -subj separates RDNs by /
            ssl("req", "-new", "-sha256", "-key", key, "-out", csr, "-subj", subject)
            ssl("x509", "-req", "-sha256", "-days", str(days), "-in", csr, "-CA", ca_cert,
                "-CAkey", ca_key, "-set_serial", str(int.from_bytes(os.urandom(8), "big")),
                "-extfile", extensions, "-out", cert)
            (directory / "permissions.xml").write_text(
                permissions_xml(grant, now, now + timedelta(days=days)), encoding="utf-8")
            ssl.sign(directory / "permissions.xml", directory / "permissions.p7s", ca_cert,
                     ca_key)
            _link(f"{up}public/identity_ca.cert.pem", directory / "identity_ca.cert.pem")
            _link(f"{up}public/permissions_ca.cert.pem", directory / "permissions_ca.cert.pem")
            _link(f"{up}enclaves/governance.p7s", directory / "governance.p7s")
    return [g.enclave for g in grants]


# Application-level key pairs: (name, the enclave holding the private key, the one trusting it).
SIGNING_KEYS = (("command", topics.MPC_NODE, topics.PLANT_NODE),
                ("measurement", LAB, topics.MPC_NODE))


def create_command_keys(root: Path, presses: list[str]) -> list[str]:
    """Per press (or one for any press), the controller's command key pair (private key in the
    mpc enclave, public key in the plant's) and the lab's measurement key pair (private key in
    the lab enclave, public key in the mpc's); returns "press: name key id" lines."""
    made = []
    for press in presses or [""]:
        prefix = root / "enclaves" / "deepforge" / press
        for name, signer, verifier in SIGNING_KEYS:
            _, public, key_id = auth.generate_key_pair(prefix / signer, name)
            (prefix / verifier / public.name).write_bytes(public.read_bytes())
            public.unlink()  # the signer needs only its private key
            made.append(f"{press or 'any press'}: {name} key {key_id}")
    return made


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else "")
    parser.add_argument("keystore", type=Path, help="directory to create (must be empty)")
    parser.add_argument("--press", nargs="*", default=[],
                        help="press namespaces: one enclave per node and press, each limited "
                        "to its own press's topics (default: one per node, any press)")
    parser.add_argument("--days", type=int, default=VALID_DAYS, help="certificate validity")
    parser.add_argument("--no-command-keys", action="store_true",
                        help="no Ed25519 key pairs (mpc: command.key, plant: command.pub; "
                        "lab: measurement.key, mpc: measurement.pub)")
    args = parser.parse_args(argv)
    presses = [p.strip("/") for p in args.press]
    names = create_keystore(args.keystore, presses, args.days)
    print(f"keystore {args.keystore}: enclaves {' '.join(names)}")
    if not args.no_command_keys:
        for line in create_command_keys(args.keystore, presses):
            print(f"  {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
