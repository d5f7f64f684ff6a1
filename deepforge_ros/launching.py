"""Starting and stopping the DeepForge nodes as OS processes.

``deepforge run``, the tests and the benchmarks use it: the stand-in for ``ros2 launch`` on a
machine without the launch packages, driven by the same parameter file as
``launch/deepforge_sim.launch.py``.

Every node is started as ``<prefix>/lib/deepforge_ros/<name>_node --ros-args -r __ns:=/<ns>
--params-file config/deepforge.yaml --params-file <run overrides>``, with its output in a log
file, on an isolated domain. Stopping sends SIGINT (the ROS shutdown path), then SIGTERM, then
SIGKILL, so no process outlives the graph; a launcher that dies without stopping them (killed)
takes them with it (SIGTERM on the parent's death, Linux).

A ``wrapper`` prefixes every command line, e.g. ``["ip", "netns", "exec", "cell"]`` to run the
nodes of one host in a network namespace (tests/test_two_hosts.py). The wrapper must ``exec``
the node in place (``ip netns exec`` does), so the process, its group and its signals stay the
node's own.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import yaml

DEFAULT_PARAMS = Path(__file__).resolve().parent / "config" / "deepforge.yaml"
NODE_EXECUTABLES = {"plant": "plant_node", "soft_sensor": "soft_sensor_node",
                    "mpc": "mpc_node", "recorder": "recorder_node"}


def executable(name: str) -> Path:
    """Where ``ros2 run deepforge_ros <name>`` would find an executable."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix("deepforge_ros"))
    except (PackageNotFoundError, KeyError, ValueError) as error:
        raise FileNotFoundError("package deepforge_ros is not in the ament index "
                                "(run `make setup` and `source env.sh`)") from error
    path = prefix / "lib" / "deepforge_ros" / name
    if not path.exists():
        raise FileNotFoundError(f"{path} missing: rebuild with `make setup`")
    return path


# Linux prctl(PR_SET_PDEATHSIG, SIGTERM): a node gets SIGTERM when the process that started it
# dies, however it dies (a test run or `deepforge run` killed by SIGKILL or a CI timeout). Each
# node runs in a session of its own (so a Ctrl-C reaches only the launcher), so nothing else
# would stop it, and it would go on using the domain the launcher's lock no longer holds.
_PR_SET_PDEATHSIG = 1
_PRCTL: Any = None
with contextlib.suppress(AttributeError, OSError):  # not Linux: only stop() stops the nodes
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the launcher dies (no allocation, no import)."""
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def write_overrides(path: Path, overrides: dict[str, dict[str, Any]]) -> Path:
    """A ROS parameter file with ``/**/<node>: ros__parameters:`` sections."""
    content = {f"/**/{node}": {"ros__parameters": values}
               for node, values in overrides.items() if values}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(content, sort_keys=True) if content else "{}\n",
                    encoding="utf-8")
    return path


@dataclass
class NodeProcess:
    """One node's OS process and its log file."""

    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    log: IO[bytes]

    @property
    def pid(self) -> int:
        """The process id (also its process group's: each node starts a new session)."""
        return self.popen.pid

    def running(self) -> bool:
        """Whether the process has not exited yet."""
        return self.popen.poll() is None

    def output(self) -> str:
        """Everything the node has written to its log so far."""
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text(encoding="utf-8", errors="replace")


class NodeGraph:
    """The nodes of one press (one namespace), each in its own process."""

    def __init__(self, log_dir: Path, env: dict[str, str], namespace: str = "press1",
                 overrides: dict[str, dict[str, Any]] | None = None,
                 remaps: dict[str, list[str]] | None = None, private_clock: bool = False,
                 wrapper: Sequence[str] = ()) -> None:
        self.log_dir = Path(log_dir)
        self.env = dict(env)
        self.namespace = "/" + namespace.strip("/") if namespace.strip("/") else "/"
        self.overrides = overrides or {}
        self.remaps = remaps or {}
        # Several presses in one domain: each press's sim time on <ns>/clock, not /clock.
        self.private_clock = private_clock
        # Prefix of every command line (e.g. ip netns exec NS): the nodes of another "host".
        self.wrapper = list(wrapper)
        self.params_file = write_overrides(self.log_dir / "params.yaml", self.overrides)
        self.processes: dict[str, NodeProcess] = {}
        self._starts: dict[str, int] = {}

    def command(self, node: str) -> list[str]:
        """The command line of a node: its executable, namespace, parameter files, remaps."""
        cmd = [*self.wrapper, str(executable(NODE_EXECUTABLES[node])), "--ros-args", "-r",
               f"__ns:={self.namespace}", "--params-file", str(DEFAULT_PARAMS),
               "--params-file", str(self.params_file)]
        if self.private_clock:
            cmd += ["-r", f"/clock:={self.namespace.rstrip('/')}/clock"]
        for remap in self.remaps.get(node, []):
            cmd += ["-r", remap]
        return cmd

    def start(self, nodes: Iterable[str]) -> None:
        """Start the named nodes, each with a fresh log file (``<node>.<n>.log`` on restarts).

        Raises:
            RuntimeError: a node is already running.
        """
        for node in nodes:
            if node in self.processes and self.processes[node].running():
                raise RuntimeError(f"{node} is already running")
            self._starts[node] = self._starts.get(node, 0) + 1
            suffix = "" if self._starts[node] == 1 else f".{self._starts[node]}"
            log_path = self.log_dir / f"{node}{suffix}.log"
            log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
            env = self.env | {"PYTHONUNBUFFERED": "1", "RCUTILS_COLORIZED_OUTPUT": "0"}
            popen = subprocess.Popen(self.command(node), stdout=log, stderr=subprocess.STDOUT,
                                     env=env, start_new_session=True,
                                     preexec_fn=_die_with_parent)
            self.processes[node] = NodeProcess(node, popen, log_path, log)

    def wait(self, node: str, timeout: float) -> int | None:
        """The node's exit code, or None if it still runs after ``timeout`` s."""
        try:
            return self.processes[node].popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def wait_for_output(self, node: str, text: str, timeout: float) -> bool:
        """Wait up to ``timeout`` s for ``text`` in a node's log; False if it never came."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.processes[node].output():
                return True
            if not self.processes[node].running():
                return text in self.processes[node].output()
            time.sleep(0.05)
        return False

    def wait_for_recording(self, names: Iterable[str], timeout: float,
                           recorder: str = "recorder") -> list[str]:
        """Wait up to ``timeout`` s until the recorder is matched to a publisher of each topic.

        ``names`` are contract names (resolved in the graph's namespace). Returns the topics
        still unmatched (empty: all matched), at once when a node of the graph has exited.
        It reads the recorder's own lines
        (``graph.topics.recorder_matched_line``), so it sees what the recorder's DDS
        endpoints see, not what another participant's graph view says.
        """
        from deepforge_ros.graph import topics

        wanted = {topics.resolve(name, self.namespace) for name in names}
        deadline = time.monotonic() + timeout
        while True:
            matched: dict[str, int] = {}  # the count each topic's latest line says
            for line in self.processes[recorder].output().splitlines():
                parsed = topics.parse_recorder_matched_line(line)
                if parsed is not None:
                    matched[parsed[0]] = parsed[1]
            missing = sorted(t for t in wanted if matched.get(t, 0) < 1)
            exited = any(not p.running() for p in self.processes.values())
            if not missing or exited or time.monotonic() >= deadline:
                return missing
            time.sleep(0.05)

    def signal(self, node: str, sig: int) -> None:
        """Send ``sig`` to a node's process, if it is still running."""
        proc = self.processes[node]
        if proc.running():
            os.kill(proc.pid, sig)

    def kill(self, node: str) -> int:
        """SIGKILL (a crash: nothing is cleaned up); returns the exit code."""
        proc = self.processes[node]
        if proc.running():
            os.killpg(proc.pid, signal.SIGKILL)
        code = proc.popen.wait()
        proc.log.close()
        return code

    def stop(self, node: str, timeout: float = 10.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit code."""
        proc = self.processes[node]
        for sig, wait_s in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0),
                            (signal.SIGKILL, 3.0)):
            if not proc.running():
                break
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                proc.popen.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                continue
        code = proc.popen.wait()
        if not proc.log.closed:
            proc.log.close()
        return code

    def stop_all(self, order: Iterable[str] = ("plant", "soft_sensor", "mpc", "recorder")
                 ) -> dict[str, int]:
        """Stop every node, in ``order`` first and then the rest; returns their exit codes."""
        codes = {}
        names = [n for n in order if n in self.processes]
        names += [n for n in self.processes if n not in names]
        for node in names:
            codes[node] = self.stop(node)
        return codes

    def __enter__(self) -> NodeGraph:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
