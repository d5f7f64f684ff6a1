"""Two hosts: the press cell (plant_node + recorder_node) in one network namespace, the
controller (soft_sensor_node + mpc_node) in another, joined by a private veth pair. DDS runs
over real UDP between them: UDPv4 is the only Fast DDS transport (no shared memory, which would
short-cut the link because /dev/shm is common to both namespaces), discovery is
ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET on the test run's ROS_DOMAIN_ID, and nothing can leave the
machine (each namespace holds only its loopback and its end of the pair).

The link is cut in the middle of a lockstep cycle and restored: the press must bridge the outage
with its safe fallbacks (the last valid plan or its default, within its bounds, never a late or
stale command), keep running, say so in its record, and apply three optimized commands per
cycle again once the link is back.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from deepforge_ros.commands.run import bag_messages
from deepforge_ros.graph import topics
from deepforge_ros.io import run_report
from deepforge_ros.isolation import isolated_env
from deepforge_ros.launching import DEFAULT_PARAMS, NodeGraph

PRESS = "twohosts"
CYCLES = 5
COMMAND_TIMEOUT_S = 3.0  # lockstep: wall time the press waits for a command before falling back
MIN_WAIT_S, MAX_WAIT_S, DEFAULT_WAIT_S = 1.0, 60.0, 10.0  # config/deepforge.yaml (the press)
FRAME_BYTES = 320 * 240 * 4  # one 32FC1 IR frame, published by the press, used by the sensor
UDP_PROFILE = DEFAULT_PARAMS.parent / "fastdds_udpv4.xml"
PREFIX = "dfnet"  # namespace names: dfnet-<pid>-<token>-{cell,ctrl}


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30,
                          check=check)


@dataclass
class TwoHosts:
    """Two network namespaces joined by a veth pair (cell 10.231.0.1/30, ctrl 10.231.0.2/30).
    The addresses may repeat across parallel runs: every pair is its own private segment; the
    names are unique per run (pid + random token) so runs never touch each other's links."""

    cell: str
    ctrl: str
    cell_if: str
    ctrl_if: str

    @classmethod
    def create(cls) -> TwoHosts:
        token = secrets.token_hex(3)
        hosts = cls(f"{PREFIX}-{os.getpid()}-{token}-cell", f"{PREFIX}-{os.getpid()}-{token}-ctrl",
                    f"dfc{token}", f"dfk{token}")  # interface names: at most 15 characters
        try:
            _ip("netns", "add", hosts.cell)
            _ip("netns", "add", hosts.ctrl)
            # Created inside the namespaces: the pair never exists in the host's namespace.
            _ip("link", "add", hosts.cell_if, "netns", hosts.cell, "type", "veth", "peer",
                "name", hosts.ctrl_if, "netns", hosts.ctrl)
            for ns, dev, address in ((hosts.cell, hosts.cell_if, "10.231.0.1/30"),
                                     (hosts.ctrl, hosts.ctrl_if, "10.231.0.2/30")):
                _ip("-n", ns, "addr", "add", address, "dev", dev)
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("-n", ns, "link", "set", dev, "up")
        except BaseException:
            hosts.delete()
            raise
        return hosts

    def wrapper(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def set_link(self, up: bool) -> None:
        """Cut or restore the link at the controller's end (the cell's end loses carrier)."""
        _ip("-n", self.ctrl, "link", "set", self.ctrl_if, "up" if up else "down")

    def counters(self, ns: str, dev: str) -> dict[str, int]:
        """The interface's byte and packet counters (rx_bytes, tx_bytes, ...)."""
        [link] = json.loads(_ip("-s", "-j", "-n", ns, "link", "show", dev).stdout)
        stats = link["stats64"]
        return {f"{d}_{k}": int(stats[d][k]) for d in ("rx", "tx") for k in ("bytes", "packets")}

    def private(self) -> bool:
        """Each namespace holds only its loopback and its end of the pair, and has no route
        but the pair's /30: no packet can leave the machine."""
        for ns, dev in ((self.cell, self.cell_if), (self.ctrl, self.ctrl_if)):
            links = {link["ifname"] for link in json.loads(_ip("-j", "-n", ns, "link").stdout)}
            routes = [r["dst"] for r in json.loads(_ip("-j", "-n", ns, "route").stdout)]
            if links != {"lo", dev} or routes != ["10.231.0.0/30"]:
                return False
        return True

    def delete(self) -> None:
        for ns in (self.cell, self.ctrl):  # deleting a namespace destroys its end of the pair
            _ip("netns", "del", ns, check=False)


def _remove_stale_namespaces() -> None:
    """Namespaces left by an earlier run of this test that was killed before its finalizers
    (its pid is gone); those of live runs are never touched."""
    listing = _ip("netns", "list", check=False).stdout
    for name in re.findall(rf"^({PREFIX}-(\d+)-\w+-(?:cell|ctrl))", listing, re.MULTILINE):
        ns, pid = name
        if not Path(f"/proc/{pid}").exists():
            _ip("netns", "del", ns, check=False)


@pytest.fixture
def two_hosts() -> Iterator[TwoHosts]:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2): network namespaces cannot be made here")
    _remove_stale_namespaces()
    try:
        hosts = TwoHosts.create()
    except subprocess.CalledProcessError as error:
        pytest.skip(f"network namespaces not permitted here: `{' '.join(error.cmd)}` failed "
                    f"with exit {error.returncode}: {error.stderr.strip()}")
    try:
        assert hosts.private()
        yield hosts
    finally:
        hosts.delete()
        assert not {hosts.cell, hosts.ctrl} & set(_ip("netns", "list").stdout.split())


def _shared_memory_maps(pid: int) -> list[str]:
    """Fast DDS shared-memory segments (transport or data sharing) mapped by a process."""
    with open(f"/proc/{pid}/maps", encoding="utf-8") as maps:
        return [line.split()[-1] for line in maps
                if "/dev/shm/fastrtps" in line or "/dev/shm/fast_datasharing" in line]


def _latest_plan(cycle: run_report.CycleReport, k: int) -> float | None:
    """Wait k in the plan of the latest command for an earlier wait of the cycle."""
    earlier = [j for j in cycle.commands if j < k]
    if not earlier:
        return None
    j = max(earlier)
    return cycle.commands[j].planned_wait_times_s[k - j]


def _check_safe(cycle: run_report.CycleReport) -> list[int]:
    """Every wait of a cycle was safe: its own command's value, or (no command arrived) the
    plan of the latest earlier command, or the press's default; always within its bounds.
    Returns the waits that ran without a command."""
    missing = []
    for k in (1, 2, 3):
        wait, source = cycle.applied_waits_s[k], cycle.wait_sources[k]
        assert MIN_WAIT_S <= wait <= MAX_WAIT_S, (cycle.workpiece_id, k, wait)
        if f"no command for wait {k} arrived" in source:
            missing.append(k)
            if cycle.default_waits[k]:
                assert source.startswith("from default") and wait == DEFAULT_WAIT_S
            else:
                assert "plan of an earlier command" in source, source
                assert wait == _latest_plan(cycle, k), (cycle.workpiece_id, k, source)
        else:
            assert cycle.commands[k].wait_time_s == wait, (cycle.workpiece_id, k, source)
    return missing


def _optimized_and_applied(cycle: run_report.CycleReport) -> bool:
    return (sorted(cycle.commands) == [1, 2, 3]
            and not any(c.fallback for c in cycle.commands.values())
            and not any(cycle.default_waits.values()) and not _check_safe(cycle))


def _plant_warnings(messages: list[tuple[str, str, bytes, int]]) -> list[str]:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    return [f"{s.name}: {s.message}" for topic, _, cdr, _ in messages if topic == "/diagnostics"
            for s in deserialize_message(cdr, DiagnosticArray).status
            if s.name.startswith(f"/{PRESS}/plant") and s.level == b"\x01"]


@pytest.mark.ros
def test_the_loop_runs_over_udp_between_two_hosts_and_survives_a_cut_link(
        tmp_path: Path, two_hosts: TwoHosts, ros_domain: int) -> None:
    # Both hosts: the run's domain, subnet discovery (multicast on the veth), UDPv4 only.
    env = isolated_env(ros_domain) | {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
                                      "FASTRTPS_DEFAULT_PROFILES_FILE": str(UDP_PROFILE)}
    cell = NodeGraph(tmp_path / "cell", env, PRESS, {
        "plant": {"mode": "lockstep", "command_timeout_s": COMMAND_TIMEOUT_S,
                  "scenario": "custom", "cycles": CYCLES, "exit_when_done": True,
                  "min_wait_s": MIN_WAIT_S, "max_wait_s": MAX_WAIT_S,
                  "default_wait_s": DEFAULT_WAIT_S,
                  "expected_nodes": ["soft_sensor", "mpc", "recorder"]},
        "recorder": {"output_dir": str(tmp_path / "bag"), "flush_period_s": 0.5}},
        wrapper=two_hosts.wrapper(two_hosts.cell))
    ctrl = NodeGraph(tmp_path / "ctrl", env, PRESS, {
        "soft_sensor": {"use_sim_time": True}, "mpc": {"use_sim_time": True}},
        wrapper=two_hosts.wrapper(two_hosts.ctrl))
    t0 = time.monotonic()
    before = two_hosts.counters(two_hosts.cell, two_hosts.cell_if)
    timeline: dict[str, float] = {}
    try:
        ctrl.start(["mpc", "soft_sensor"])
        # As deepforge run does: the press starts once the cell's recorder is matched to the
        # controller host's topics (one CI run had a recorder that matched the controller's
        # command writer too late to hold part 1's first command).
        cell.start(["recorder"])
        assert not cell.wait_for_recording(
            [t.name for t in (*topics.SOFT_SENSOR_OUTPUTS, *topics.MPC_OUTPUTS)], 90.0), \
            cell.processes["recorder"].output()[-3000:]
        cell.start(["plant"])
        # Mid-cycle: the controller has just answered wait 1 of the second part.
        answered = "-000002 wait 1:"
        assert ctrl.wait_for_output("mpc", answered, 90.0), ctrl.processes["mpc"].output()
        two_hosts.set_link(False)
        timeline["cut_s"] = time.monotonic() - t0
        shm = {name: _shared_memory_maps(proc.pid)
               for graph in (cell, ctrl) for name, proc in graph.processes.items()}
        # The press finishes that part alone and starts the next one; then the link returns.
        assert cell.wait_for_output("plant", "-000003:", 60.0), \
            cell.processes["plant"].output()
        two_hosts.set_link(True)
        restored_ns = time.time_ns()
        timeline["restored_s"] = time.monotonic() - t0
        code = cell.wait("plant", 90.0)
        timeline["done_s"] = time.monotonic() - t0
        assert code == 0, cell.processes["plant"].output()[-3000:]
        for node in ("soft_sensor", "mpc"):  # the controller's side rode out the outage
            assert ctrl.processes[node].running(), ctrl.processes[node].output()[-3000:]
    finally:
        codes = {**cell.stop_all(), **ctrl.stop_all()}
    after = two_hosts.counters(two_hosts.cell, two_hosts.cell_if)
    sent = {key: after[key] - before[key] for key in after}
    assert codes == dict.fromkeys(codes, 0), codes
    # No shared memory anywhere: every message between the hosts crossed the veth.
    assert not any(shm.values()), shm

    messages = list(bag_messages(tmp_path / "bag"))  # recorded in the cell
    cycles = list(run_report.read_run(iter(messages))[f"/{PRESS}"].cycles.values())
    assert [c.workpiece_id.split("-")[-1] for c in cycles] == [f"{n:06d}" for n in range(1, 6)]
    assert all(c.workpiece_id.startswith(f"{PRESS}-") for c in cycles)
    assert all(c.quenched and not c.aborted for c in cycles)
    missing = {c.workpiece_id: _check_safe(c) for c in cycles}  # never an unsafe wait
    # Before the cut: a whole cycle across the link, three optimized commands applied.
    assert _optimized_and_applied(cycles[0]), missing
    # During the outage the press bridged the waits of part 2 from wait 2 or 3 on (its
    # STROKE_START 3 left after the cut): the last valid plan, or its default.
    assert 3 in missing[cycles[1].workpiece_id], missing
    warnings = _plant_warnings(messages)
    assert any("-000002 wait 3 ran" in w and "no command for wait 3 arrived" in w
               for w in warnings), warnings
    assert "-000002 wait 3 ran" in cell.processes["plant"].output()
    # After the restore the loop resumes: the last part is fully optimized again.
    assert _optimized_and_applied(cycles[-1]), missing
    # The frames behind the valid contours crossed the link (the soft sensor is on the other
    # host): the cell's veth sent at least that many frame bytes.
    contours = _valid_contours(messages)
    assert contours >= 3 and sent["tx_bytes"] >= contours * FRAME_BYTES, (contours, sent)
    recovery_ms = min((log_ns - restored_ns) / 1e6 for topic, _, _, log_ns in messages
                      if topic.endswith("press/wait_time_cmd") and log_ns > restored_ns)
    print(f"two hosts: {json.dumps(timeline | {'first_command_after_restore_ms': recovery_ms})}"
          f"; cell veth {json.dumps(sent)}; valid contours {contours}; waits without a "
          f"command {json.dumps(missing)}")


def _valid_contours(messages: list[tuple[str, str, bytes, int]]) -> int:
    from deepforge_msgs.msg import SurfaceTemperature
    from rclpy.serialization import deserialize_message

    return sum(deserialize_message(cdr, SurfaceTemperature).valid
               for topic, _, cdr, _ in messages if topic.endswith("surface_temperature"))


@pytest.mark.ros
def test_static_peers_discover_across_the_link_with_the_udp_profile(
        two_hosts: TwoHosts, ros_domain: int) -> None:
    """Unicast discovery to listed peers (LOCALHOST + ROS_STATIC_PEERS, what SECURITY.md
    suggests where multicast discovery is not wanted): with the project's UDP profile the two
    hosts find each other and messages arrive intact across the veth."""
    pubsub = Path(__file__).parent / "procs" / "pubsub.py"
    base = isolated_env(ros_domain) | {"FASTRTPS_DEFAULT_PROFILES_FILE": str(UDP_PROFILE)}
    before = two_hosts.counters(two_hosts.ctrl, two_hosts.ctrl_if)
    sub = subprocess.Popen([*two_hosts.wrapper(two_hosts.ctrl), sys.executable, str(pubsub),
                            "sub", "3"], env=base | {"ROS_STATIC_PEERS": "10.231.0.1"},
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pub = subprocess.run([*two_hosts.wrapper(two_hosts.cell), sys.executable, str(pubsub),
                              "pub", "3"], env=base | {"ROS_STATIC_PEERS": "10.231.0.2"},
                             capture_output=True, text=True, timeout=60, check=False)
        out, err = sub.communicate(timeout=60)
    finally:
        if sub.poll() is None:
            sub.kill()
            sub.wait()
    assert pub.returncode == 0 and sub.returncode == 0, (pub.stderr, err)
    received = [json.loads(line) for line in out.splitlines()]
    assert [m["workpiece_id"] for m in received] == ["wp-000", "wp-001", "wp-002"]
    assert received[2]["data"][:2] == [2.0, 2.25]  # contents as published (procs/pubsub.py)
    grown = two_hosts.counters(two_hosts.ctrl, two_hosts.ctrl_if)["rx_bytes"] - before["rx_bytes"]
    assert grown >= 3 * 6 * 21 * 11 * 4  # the three 1386-float messages came over the veth
