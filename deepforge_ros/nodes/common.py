"""What every DeepForge node shares.

QoS from the topic contract, parameters declared with descriptors (defaults from
``config/deepforge.yaml``, validated at start and on every change), ``/diagnostics`` and the
Jazzy shutdown idiom.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import re
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from deepforge_ros.graph import topics
from deepforge_ros.graph.topics import QosSpec, Topic

DEFAULTS_FILE = Path(__file__).resolve().parents[1] / "config" / "deepforge.yaml"

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE
# A status message, a status value or a warning as logged: ids and texts come from other
# participants (a 4 MB workpiece id made an 8 MB warning), so they are cut to this length.
TEXT_MAX_CHARS = 500


def bounded(text: str, limit: int = TEXT_MAX_CHARS) -> str:
    """``text`` cut to ``limit`` characters, saying how long it was."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


class ParameterError(ValueError):
    """A parameter value the node refuses (at start: the node does not start)."""


def qos_profile(spec: QosSpec) -> QoSProfile:
    """The rclpy profile of a contract QoS."""
    profile = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=spec.depth,
        reliability=(ReliabilityPolicy.RELIABLE if spec.reliability == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE))
    if spec.deadline_s is not None:
        profile.deadline = Duration(nanoseconds=int(spec.deadline_s * 1e9))
    return profile


def node_defaults(node_name: str, path: Path = DEFAULTS_FILE) -> dict[str, Any]:
    """The defaults of one node from the shipped ROS parameter file (key ``/**/<node>``)."""
    with open(path, encoding="utf-8") as handle:
        content = yaml.safe_load(handle) or {}
    section = content.get(f"/**/{node_name}")
    if not isinstance(section, dict) or "ros__parameters" not in section:
        raise ParameterError(f"{path}: no '/**/{node_name}: ros__parameters:' section")
    return dict(section["ros__parameters"])


Check = Callable[[Any], "str | None"]  # returns the reason a value is refused, or None


@dataclass(frozen=True)
class Param:
    """One declared parameter: its description, optional numeric range and a check."""

    name: str
    description: str
    low: float | None = None
    high: float | None = None
    check: Check | None = None
    read_only: bool = False

    def reason_refused(self, value: Any) -> str | None:
        """Why ``value`` is refused (outside the range, or by the check), or None."""
        if self.low is not None or self.high is not None:
            if isinstance(value, bool) or not isinstance(value, int | float):
                return f"{self.name} must be a number, got {value!r}"
            if value != value:  # NaN
                return f"{self.name} must not be NaN"
            if self.low is not None and value < self.low:
                return f"{self.name} = {value} is below its minimum {self.low}"
            if self.high is not None and value > self.high:
                return f"{self.name} = {value} is above its maximum {self.high}"
        reason = self.check(value) if self.check else None
        return f"{self.name} {reason}" if reason else None

    def descriptor(self, default: Any) -> ParameterDescriptor:
        """The ROS parameter descriptor: description, read-only flag and typed range."""
        desc = ParameterDescriptor(name=self.name, description=self.description,
                                   read_only=self.read_only)
        if self.low is not None and self.high is not None:
            if isinstance(default, int) and not isinstance(default, bool):
                desc.integer_range = [IntegerRange(from_value=int(self.low),
                                                   to_value=int(self.high), step=0)]
            elif isinstance(default, float):
                desc.floating_point_range = [FloatingPointRange(
                    from_value=float(self.low), to_value=float(self.high), step=0.0)]
        return desc


def one_of(*choices: str) -> Check:
    """A check that a string parameter is one of ``choices``."""
    def check(value: Any) -> str | None:
        return None if value in choices else f"must be one of {', '.join(choices)}: {value!r}"
    return check


class CountingPublisher:
    """An rclpy publisher that counts its messages (everything else is delegated)."""

    def __init__(self, publisher: Any, counts: Counter[str], name: str) -> None:
        self._publisher = publisher
        self._counts = counts
        self._name = name

    def publish(self, msg: Any) -> None:
        """Publish ``msg`` and count it."""
        self._publisher.publish(msg)
        self._counts[self._name] += 1

    def __getattr__(self, attribute: str) -> Any:
        return getattr(self._publisher, attribute)


class GcMonitor:
    """Pauses of Python's garbage collector in this process (``gc.callbacks``), for /diagnostics.

    A collection stops every callback of the node while it runs.
    """

    def __init__(self) -> None:
        self.collections = 0
        self.max_pause_ms = 0.0
        self.total_pause_ms = 0.0
        self.frozen_objects = 0  # set once by run_node (``freeze_startup_objects``)
        self._started = 0.0
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, _info: dict[str, int]) -> None:
        if phase == "start":
            self._started = time.perf_counter()
            return
        pause = (time.perf_counter() - self._started) * 1000.0
        self.collections += 1
        self.total_pause_ms += pause
        self.max_pause_ms = max(self.max_pause_ms, pause)

    def values(self) -> dict[str, Any]:
        """The counts and pauses as /diagnostics key-values."""
        return {"gc_collections": self.collections, "gc_max_pause_ms": f"{self.max_pause_ms:.2f}",
                "gc_total_pause_ms": f"{self.total_pause_ms:.1f}",
                "gc_frozen_objects": self.frozen_objects}

    def close(self) -> None:
        """Stop watching the collector."""
        with contextlib.suppress(ValueError):
            gc.callbacks.remove(self._on_gc)


class DeepForgeNode(Node):
    """A node with validated parameters and a ``/diagnostics`` publisher."""

    def __init__(self, name: str, params: Sequence[Param], **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self._params = {p.name: p for p in params}
        defaults = node_defaults(name)
        missing = sorted(set(self._params) - set(defaults))
        if missing:
            raise ParameterError(f"{DEFAULTS_FILE}: no default for {', '.join(missing)}")
        for p in params:
            self.declare_parameter(p.name, defaults[p.name], p.descriptor(defaults[p.name]))
        problems = [reason for p in params
                    if (reason := p.reason_refused(self.get_parameter(p.name).value))]
        if not problems and (reason := self.check_config(self.values())):
            problems.append(reason)
        if problems:
            raise ParameterError("; ".join(problems))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.published: Counter[str] = Counter()  # per contract topic, logged at shutdown
        self._diagnostics = self.publisher(topics.DIAGNOSTICS, DiagnosticArray)
        self.gc = GcMonitor()

    def param(self, name: str) -> Any:
        """The current value of a declared parameter."""
        return self.get_parameter(name).value

    def values(self) -> dict[str, Any]:
        """The current values of the declared parameters."""
        return {name: self.get_parameter(name).value for name in self._params}

    def check_config(self, values: dict[str, Any]) -> str | None:
        """Hook: why a combination of parameter values is refused (None = fine).

        It runs at start and before every change, on the values the change would produce.
        """
        return None

    def _on_set_parameters(self, changed: list[Parameter]) -> SetParametersResult:
        for parameter in changed:
            spec = self._params.get(parameter.name)
            if spec is None:
                continue
            reason = spec.reason_refused(parameter.value)
            if reason:
                return self._refuse(reason)
        proposed = self.values() | {p.name: p.value for p in changed if p.name in self._params}
        reason = self.check_config(proposed)
        return self._refuse(reason) if reason else SetParametersResult(successful=True)

    def _refuse(self, reason: str) -> SetParametersResult:
        self.get_logger().warning(f"parameter refused: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def publisher(self, topic: Topic, msg_type: Any) -> CountingPublisher:
        """A publisher with the contract's QoS that counts what it sends."""
        return CountingPublisher(
            self.create_publisher(msg_type, topic.name, qos_profile(topic.qos)),
            self.published, topic.name)

    def subscription(self, topic: Topic, msg_type: Any, callback: Callable[[Any], None],
                     name: str | None = None, raw: bool = False) -> Any:
        """A subscription with the contract's QoS (``name`` overrides the topic's name)."""
        return self.create_subscription(msg_type, name or topic.name, callback,
                                        qos_profile(topic.qos), raw=raw)

    def report(self, level: int, text: str, values: dict[str, Any] | None = None,
               what: str = "") -> str:
        """Log ``text`` (an ERROR as an error, else a warning) and publish it on /diagnostics.

        Both are cut to ``TEXT_MAX_CHARS`` (``diagnose`` cuts its own); returns the text as
        logged.
        """
        logged = bounded(text)
        if level == ERROR:
            self.get_logger().error(logged)
        else:
            self.get_logger().warning(logged)
        self.diagnose(level, text, values, what)
        return logged

    def diagnose(self, level: int | bytes, message: str, values: dict[str, Any] | None = None,
                 what: str = "") -> None:
        """Publish one status on /diagnostics.

        Its name is ``<node>: <what>`` and its hardware id the namespace, i.e. the press; the
        garbage collector's pauses are added to ``values``. The message and every value are
        cut to ``TEXT_MAX_CHARS``.
        """
        status = DiagnosticStatus()
        status.level = level if isinstance(level, bytes) else bytes([level])
        status.name = f"{self.get_fully_qualified_name()}{': ' + what if what else ''}"
        status.message = bounded(message)
        status.hardware_id = self.get_namespace()
        status.values = [KeyValue(key=bounded(k), value=bounded(str(v)))
                         for k, v in {**(values or {}), **self.gc.values()}.items()]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self._diagnostics.publish(array)

    def close(self) -> None:
        """Release resources before the node is destroyed.

        Subclasses finalize files, stop threads, then call this. Logs what the node published,
        one JSON line on stdout, so a run can be checked against its bag.
        """
        self.gc.close()
        print(f"published {json.dumps(dict(sorted(self.published.items())))}", flush=True)


def publisher_names(node: Node, topic: str) -> list[str]:
    """The nodes publishing on ``topic`` (resolved name), fully qualified and sorted.

    What a node's graph check reports when a topic that must have one publisher has more.
    """
    return sorted(f"{info.node_namespace.rstrip('/')}/{info.node_name}"
                  for info in node.get_publishers_info_by_topic(topic))


def usage(executable: str, node_name: str, params: Sequence[Param], summary: str) -> str:
    """``--help`` of a node executable: how to run it and its parameters with their defaults."""
    defaults = node_defaults(node_name)
    lines = [f"usage: {executable} [--help] [--ros-args [-r __ns:=/NAMESPACE] "
             "[-p NAME:=VALUE ...] [--params-file FILE]]", "", summary.strip(), "",
             f"parameters (node {node_name}; defaults from {DEFAULTS_FILE.name}):"]
    lines += [f"  {p.name} (default {defaults.get(p.name)!r}): {p.description}" for p in params]
    return "\n".join(lines)


def wants_help(args: Sequence[str] | None) -> bool:
    """``-h`` / ``--help`` before any ``--ros-args``."""
    argv = list(sys.argv if args is None else args)
    ours = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    return "-h" in ours or "--help" in ours


def freeze_startup_objects() -> int:
    """Move everything allocated at start out of the garbage collector's reach (``gc.freeze``).

    That is rclpy, torch, scipy, the model: ~200 k objects; returns how many. They live as long
    as the process, and a full collection that scans them pauses a node for 100-200 ms on this
    machine: a stroke-start decision caught by one would miss its latency budget. Later objects
    are collected as usual. (Counting the frozen objects walks all of them, 20 ms here: done
    once, not per status.)
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


# rcl's messages for a ROS argument it cannot parse, and the form each argument must have.
_RCL_RULE = re.compile(r"Couldn't parse (?P<what>[^:']+): '(?P<argument>.*)'\. Error: "
                       r"(?P<detail>.*?)(?:, at /[^,]*)*$", re.DOTALL)
_RCL_TRAILING = re.compile(r"Couldn't parse trailing (?P<flag>\S+) flag\. (?P<detail>.*?)\.?"
                           r"(?:, at /[^,]*)*$", re.DOTALL)
_EXPECTED_FORM = {
    "parameter override rule": "-p NAME:=VALUE (VALUE in YAML)",
    "remap rule": "-r FROM:=TO (e.g. -r __ns:=/press1, -r __node:=name, -r topic:=other)",
    "log level": "--log-level [LOGGER:=]debug|info|warn|error|fatal",
    "params file": "--params-file FILE (a ROS parameter YAML file)",
}
_ROS_FLAGS_WITH_VALUE = ("-p", "--param", "-r", "--remap", "--params-file", "--log-level",
                         "-e", "--enclave", "--log-config-file", "--log-file-name")


def ros_arguments(argv: Sequence[str]) -> list[str]:
    """The words of every ``--ros-args`` section of ``argv``.

    Each section runs up to ``--`` or the next ``--ros-args``.
    """
    words: list[str] = []
    inside = False
    for word in argv:
        if word == "--ros-args":
            inside = True
        elif word == "--":
            inside = False
        elif inside:
            words.append(word)
    return words


def params_file_problem(argv: Sequence[str]) -> str | None:
    """Why a ``--params-file`` of ``argv`` cannot be used (missing or unreadable), or None.

    Checked before rcl sees it, to name the file instead of rcl's parser.
    """
    words = ros_arguments(argv)
    for flag, value in zip(words, [*words[1:], ""], strict=True):
        if flag != "--params-file" or not value or value in _ROS_FLAGS_WITH_VALUE:
            continue
        path = Path(value)
        if not path.is_file():
            return f"bad ROS argument '--params-file {value}': no such file"
        if not os.access(path, os.R_OK):
            return f"bad ROS argument '--params-file {value}': not readable"
    return None


def describe_rcl_argument_error(text: str) -> str:
    """One line for rcl's error about a malformed ROS argument.

    It names the argument and the form it must have (rcl's lexer positions and source
    locations left out).
    """
    text = " ".join(text.split())
    text = text.removeprefix("failed to initialize rcl: ")
    if match := _RCL_TRAILING.search(text):
        flag = match["flag"]
        return f"bad ROS argument '{flag}' at the end: {match['detail'].rstrip('.')}"
    if match := _RCL_RULE.search(text):
        what, argument = match["what"], match["argument"]
        form = _EXPECTED_FORM.get(what)
        if form is None or what == "params file":
            detail = match["detail"].rstrip(".")
            return f"bad ROS argument '{argument}': cannot parse the {what} ({detail})"
        return f"bad ROS argument '{argument}': not a valid {what}; expected {form}"
    return re.sub(r"(?:, at /[^,]*)+$", "", text)


def _init_rclpy(argv: list[str]) -> str | None:
    """``rclpy.init(args=argv)``; returns the one-line reason when rcl refuses the arguments.

    rcl also logs its own "Failed to parse global arguments" to stderr (file descriptor 2,
    from C): that is held back while rcl parses and shown only when the init succeeded.
    """
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            rclpy.init(args=argv)
            error: Exception | None = None
        except Exception as caught:  # noqa: BLE001 - rclpy's RCLError is not public API
            error = caught
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        if error is None:
            captured.seek(0)
            if text := captured.read():
                sys.stderr.buffer.write(text)
                sys.stderr.flush()
            return None
    message = str(error)
    if "rcl" not in type(error).__name__.lower() and "rcl" not in message:
        raise error
    return describe_rcl_argument_error(message)


def run_node(factory: Callable[[], DeepForgeNode], args: Sequence[str] | None = None,
             help_text: str = "") -> int:
    """The Jazzy idiom: init, spin until Ctrl-C / SIGTERM / external shutdown, then clean up.

    ``--help`` prints ``help_text``. A malformed ROS argument, a refused parameter or a failed
    start is printed as one clear line and exits with status 2.
    """
    if help_text and wants_help(args):
        print(help_text)
        return 0
    argv = list(args) if args is not None else list(sys.argv)
    program = Path(argv[0]).name if argv else getattr(factory, "__name__", "node")
    reason = params_file_problem(argv)
    if reason is None:
        reason = _init_rclpy(argv)
    if reason is not None:
        print(f"{program}: {reason}", file=sys.stderr)
        return 2
    node: DeepForgeNode | None = None
    try:
        try:
            node = factory()
        except (KeyboardInterrupt, ExternalShutdownException):
            return 0
        except Exception as error:  # noqa: BLE001 - any failed start is one clear line, exit 2
            name = getattr(factory, "__name__", "node")
            print(f"[{name}] cannot start: {type(error).__name__}: {error}", file=sys.stderr)
            return 2
        node.gc.frozen_objects = freeze_startup_objects()
        with contextlib.suppress(KeyboardInterrupt, ExternalShutdownException):
            rclpy.spin(node)
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
