"""`deepforge replay BAG`: play a recorded bag back onto the graph, like ``ros2 bag play``.

Every selected topic gets a publisher of its recorded type with its recorded QoS, and the
recorded CDR bytes are published as they are (rclpy's ``Publisher.publish`` takes ``bytes`` and
publishes them raw, so nothing is deserialized), with the recorded spacing of the log times
divided by ``--rate``. Before the first message the player waits (``--wait-for-subscribers``)
until every topic has a matched subscriber, so discovery does not eat the first messages.

``/clock``: if the bag recorded ``/clock`` (the plant's sim time), those messages are replayed
as recorded, also when ``--topics`` does not name it, and no other clock is published: they are
the time the recorded stamps refer to. Otherwise a clock is generated from the recorded log
times (before each message and at ``--clock-hz`` in between), so ``use_sim_time`` nodes follow
the bag's timeline. ``--no-clock`` publishes no ``/clock`` at all.

``--namespace NS`` moves the graph's relative topics (``press/events`` of any recorded press)
to the namespace NS; ``/clock``, ``/diagnostics`` and topics outside the contract keep their
names.

``--rerun`` re-runs the soft sensor and the MPC offline on the recorded IR frames and events
(the nodes' own logic, ``deepforge_ros.graph.rerun``) and diffs the contours, fields and
commands against the recorded ones: identical for the same checkpoint and settings. It also
checks that the press applied the controller's commands (the waits of the recorded
``WAIT_END`` events against the commands whose signature verifies with ``--public-key``, by
default the bag directory's ``controller.pub`` that ``deepforge run`` leaves there) and lists
every command the press rejected; exit status 1 on any difference or rejection. The recorded
part measurements update the re-run controller's correction only when they verify with
``--lab-public-key`` (default: the bag directory's ``lab.pub``, if there; none: every valid one
is applied), as the controller applied only those; the report counts the applied and lists
the refused.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from deepforge_ros.graph import topics
from deepforge_ros.graph.topics import QosSpec
from deepforge_ros.io.bag import BagError, BagMessage, BagReader, BagSummary

DEFAULT_WAIT_FOR_SUBSCRIBERS_S = 5.0
DEFAULT_CLOCK_HZ = 40.0  # ros2 bag play --clock's default
SETTLE_S = 0.2  # after matching: let the subscribers' side of discovery finish too
ACK_TIMEOUT_S = 5.0  # reliable topics: wait at most this long (all together) for the last
# messages to be acknowledged
NODE_NAME = "deepforge_replay"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge replay`` to its parser."""
    parser.add_argument("bag", help="bag directory (with metadata.yaml or .mcap files) or an "
                        ".mcap file")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="playback speed: recorded spacing / RATE (default 1)")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC",
                        help="only these topics: recorded names, or contract names such as "
                        "press/events (matched in any namespace)")
    parser.add_argument("--namespace", metavar="NS",
                        help="publish the graph's relative topics in namespace NS")
    parser.add_argument("--no-clock", action="store_true",
                        help="publish no /clock (neither the recorded nor a generated one)")
    parser.add_argument("--clock-hz", type=float, default=DEFAULT_CLOCK_HZ,
                        help=f"rate of the generated /clock (default {DEFAULT_CLOCK_HZ:g} Hz)")
    parser.add_argument("--wait-for-subscribers", type=float,
                        default=DEFAULT_WAIT_FOR_SUBSCRIBERS_S, metavar="S",
                        help="wait up to S seconds for every topic to have a subscriber "
                        f"(default {DEFAULT_WAIT_FOR_SUBSCRIBERS_S:g}; 0 = start at once)")
    parser.add_argument("--rerun", action="store_true",
                        help="re-run the soft sensor and MPC offline on the recorded inputs and "
                        "diff their decisions (exit status 1 if any differs)")
    parser.add_argument("--checkpoint", default="",
                        help="--rerun: soft sensor checkpoint (default: the shipped model)")
    parser.add_argument("--camera-topic", metavar="TOPIC",
                        help="--rerun: the recorded topic of the IR frames, for a camera "
                        "remapped with `deepforge run --camera-topic` or camera_topic:= "
                        "(default: ir_camera/image of each press); the frames' encoding is "
                        "read from each frame, as the soft sensor does")
    parser.add_argument("--raw-scale", type=float, default=10.0,
                        help="--rerun: counts per kelvin of 16UC1/mono16 frames")
    parser.add_argument("--raw-offset", type=float, default=1000.0,
                        help="--rerun: count that reads 0 C in 16UC1/mono16 frames")
    parser.add_argument("--public-key", action="append", default=[], metavar="FILE",
                        help="--rerun: the controller's public key file (repeatable); only "
                        "commands it verifies count as the controller's (default: "
                        "controller.pub in the bag directory, if there)"),
    parser.add_argument("--lab-public-key", action="append", default=[], metavar="FILE",
                        help="--rerun: the lab's public key file (repeatable); only "
                        "measurements it verifies update the correction (default: lab.pub "
                        "in the bag directory, if there; none: every valid measurement)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


# --- what to play -----------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayTopic:
    """One recorded topic and where and how it is played."""

    recorded: str  # name in the bag
    output: str  # name it is published on
    type: str
    qos: QosSpec
    message_count: int


def retarget(name: str, namespace: str) -> str:
    """The name of a recorded topic when it is played into ``namespace``.

    A contract topic (``<any ns>/press/events``) moves into it; absolute contract topics and
    unknown topics keep their name.
    """
    split = topics.split_name(name)
    if split is None or split[1].startswith("/"):
        return name
    return topics.resolve(split[1], namespace)


def _matches(selector: str, name: str) -> bool:
    if selector.startswith("/"):
        return selector.rstrip("/") == name
    return name == f"/{selector}" or name.endswith(f"/{selector}")


def select_topics(summary: BagSummary, selectors: Sequence[str] | None = None,
                  namespace: str | None = None, clock: bool = True) -> list[ReplayTopic]:
    """The topics to play: all recorded ones with messages, or those ``selectors`` name.

    ``/clock`` is played only if ``clock``, and then the recorded one whether or not it is
    selected (the time the recorded stamps refer to).

    Raises:
        ValueError: a selector that matches no recorded topic.
    """
    recorded = [t for t in summary.topics if t.message_count > 0]
    clock_recorded = any(t.name == topics.CLOCK.name for t in recorded)
    if selectors:
        unmatched = [s for s in selectors if not any(_matches(s, t.name) for t in recorded)]
        if unmatched:
            names = ", ".join(t.name for t in recorded) or "none"
            raise ValueError(f"no recorded topic matches {', '.join(unmatched)} (recorded with "
                             f"messages: {names})")
        recorded = [t for t in recorded if any(_matches(s, t.name) for s in selectors)
                    or (clock and clock_recorded and t.name == topics.CLOCK.name)]
    if not clock:
        recorded = [t for t in recorded if t.name != topics.CLOCK.name]
    return [ReplayTopic(t.name, retarget(t.name, namespace) if namespace is not None else t.name,
                        t.type, t.qos, t.message_count) for t in recorded]


def schedule_offset_s(log_time_ns: int, first_log_time_ns: int, rate: float) -> float:
    """When (s after the start) a message recorded at ``log_time_ns`` is published."""
    return (log_time_ns - first_log_time_ns) / 1e9 / rate


# --- playing ----------------------------------------------------------------------------------


@dataclass
class ReplayReport:
    """What a replay published."""

    bag: str
    rate: float
    clock: str  # "recorded", "generated" or "none"
    published: dict[str, int] = field(default_factory=dict)  # per output topic
    clock_messages: int = 0  # generated ones
    bag_duration_s: float = 0.0
    wall_s: float = 0.0
    waited_for_subscribers_s: float = 0.0
    without_subscriber: list[str] = field(default_factory=list)
    interrupted: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: every field (``deepforge replay --json``)."""
        return asdict(self)


def replay(reader: BagReader, plan: Sequence[ReplayTopic], *, rate: float = 1.0,
           generate_clock: bool = True, clock_hz: float = DEFAULT_CLOCK_HZ,
           wait_for_subscribers_s: float = DEFAULT_WAIT_FOR_SUBSCRIBERS_S,
           node: Any = None) -> ReplayReport:
    """Publish the planned topics of ``reader`` with their recorded timing scaled by ``rate``.

    ``generate_clock``: publish a /clock from the log times unless the plan replays the
    recorded /clock. ``node``: an rclpy node to publish from (default: one is created, which
    needs ``rclpy.init`` to have been called).
    """
    import rclpy
    from rclpy.duration import Duration
    from rosgraph_msgs.msg import Clock

    from deepforge_ros.io.msg_types import message_class
    from deepforge_ros.nodes.common import qos_profile

    if not rate > 0:
        raise ValueError(f"--rate must be > 0, got {rate}")
    if not clock_hz > 0:
        raise ValueError(f"--clock-hz must be > 0, got {clock_hz}")
    replays_clock = any(t.output == topics.CLOCK.name for t in plan)
    mode = "recorded" if replays_clock else ("generated" if generate_clock else "none")
    report = ReplayReport(str(reader.path), rate, mode,
                          published={t.output: 0 for t in plan},
                          bag_duration_s=reader.summary.duration_ns / 1e9)
    own_node = node is None
    if own_node:
        node = rclpy.create_node(NODE_NAME)
    try:
        publishers = {t.recorded: node.create_publisher(message_class(t.type), t.output,
                                                        qos_profile(t.qos)) for t in plan}
        outputs = {t.recorded: t.output for t in plan}
        clock_pub = (node.create_publisher(Clock, topics.CLOCK.name,
                                           qos_profile(topics.CLOCK.qos))
                     if mode == "generated" else None)
        report.waited_for_subscribers_s, report.without_subscriber = _wait_for_subscribers(
            {t.output: publishers[t.recorded] for t in plan if t.output != topics.CLOCK.name},
            wait_for_subscribers_s)

        def publish_clock(time_ns: int) -> None:
            if clock_pub is not None:
                msg = Clock()
                msg.clock.sec, msg.clock.nanosec = divmod(int(time_ns), 1_000_000_000)
                clock_pub.publish(msg)
                report.clock_messages += 1

        start = time.monotonic()
        first_ns: int | None = None
        clock_period = 1.0 / clock_hz
        try:
            for message in reader.messages([t.recorded for t in plan]):
                if first_ns is None:
                    first_ns = message.log_time_ns
                due = start + schedule_offset_s(message.log_time_ns, first_ns, rate)
                while (now := time.monotonic()) < due and rclpy.ok(context=node.context):
                    if clock_pub is not None:
                        publish_clock(first_ns + int((now - start) * rate * 1e9))
                    time.sleep(min(due - now, clock_period))
                if not rclpy.ok(context=node.context):  # SIGTERM: rclpy shut the context down
                    report.interrupted = True
                    break
                publish_clock(message.log_time_ns)
                publishers[message.topic].publish(message.data)
                report.published[outputs[message.topic]] += 1
        except KeyboardInterrupt:
            report.interrupted = True
        report.wall_s = time.monotonic() - start
        if not report.interrupted:  # one deadline for all: a subscriber that left never acks
            deadline = time.monotonic() + ACK_TIMEOUT_S
            for topic in plan:
                if topic.qos.reliability == "reliable":
                    left = max(deadline - time.monotonic(), 0.0)
                    publishers[topic.recorded].wait_for_all_acked(
                        Duration(nanoseconds=int(left * 1e9)))
    finally:
        if own_node:
            node.destroy_node()
    return report


def _wait_for_subscribers(publishers: dict[str, Any], timeout_s: float
                          ) -> tuple[float, list[str]]:
    """Wait until every publisher has a matched subscription, or the timeout.

    Returns:
        The time waited and the topics still without a subscription.
    """
    start = time.monotonic()
    deadline = start + max(timeout_s, 0.0)
    lonely = sorted(n for n, p in publishers.items() if p.get_subscription_count() == 0)
    while lonely and time.monotonic() < deadline:
        time.sleep(0.02)
        lonely = [n for n in lonely if publishers[n].get_subscription_count() == 0]
    if len(lonely) < len(publishers):
        time.sleep(SETTLE_S)
    return time.monotonic() - start, lonely


# --- the --rerun hook -------------------------------------------------------------------------

# The recorded messages an offline re-run needs: the soft sensor's inputs and outputs and the
# MPC's inputs and decisions (relative contract names, matched in any namespace).
RERUN_TOPICS: tuple[str, ...] = (topics.IR_IMAGE.name, topics.PRESS_EVENTS.name,
                                 topics.SURFACE_TEMPERATURE.name, topics.FIELDS.name,
                                 topics.WAIT_TIME_CMD.name, topics.GROUND_TRUTH.name,
                                 topics.PART_MEASUREMENTS.name, topics.GRAIN_CORRECTION.name)


def recorded_inputs(reader: BagReader, names: Iterable[str] = RERUN_TOPICS
                    ) -> Iterator[tuple[BagMessage, Any]]:
    """The recorded messages of ``names`` (contract names, any namespace), decoded.

    Each is decoded by the definition the bag recorded for its type, so bags of earlier message
    versions re-run too.

    They come in log-time order: what ``rerun_decisions`` feeds to the soft sensor and MPC.
    """
    from deepforge_ros.io.bag import MessageDecoder

    decode = MessageDecoder(reader.definitions())  # the bag's own message versions
    wanted = list(names)
    selected = [t.name for t in reader.summary.topics if any(_matches(n, t.name) for n in wanted)]
    for message in reader.messages(selected):
        yield message, decode(message.type, message.data)


def rerun_decisions(reader: BagReader, args: argparse.Namespace) -> dict[str, Any]:
    """``deepforge replay --rerun``: re-run the soft sensor and the MPC offline on a bag.

    The recorded inputs (``recorded_inputs``: IR frames and press events, in log-time order) go
    through the nodes' own logic (``deepforge_ros.graph.rerun``), and the contours, fields and
    wait-time commands are diffed against the recorded ones.
    """
    from deepforge_ros.graph import auth
    from deepforge_ros.graph.rerun import RerunSettings, rerun
    from deepforge_ros.model.inference import SoftSensor

    folder = Path(reader.path)
    folder = folder if folder.is_dir() else folder.parent

    def key_files_of(option: str, beside: str) -> list[Path]:
        given = [Path(f) for f in getattr(args, option, [])]
        return given or ([folder / beside] if (folder / beside).is_file() else [])

    key_files = key_files_of("public_key", auth.RUN_PUBLIC_KEY_NAME)
    lab_files = key_files_of("lab_public_key", auth.LAB_PUBLIC_KEY_NAME)
    # KeyFileError is a ValueError: one line, exit 2.
    keys = auth.load_public_keys(key_files)
    labs = auth.load_public_keys(lab_files, allow_private=False)
    camera = camera_source(reader.summary, getattr(args, "camera_topic", None))
    sensor = SoftSensor.load(args.checkpoint or None)
    settings = RerunSettings(raw_scale=args.raw_scale, raw_offset=args.raw_offset)
    names = RERUN_TOPICS if camera is None else (
        camera[0], *(n for n in RERUN_TOPICS if n != topics.IR_IMAGE.name))

    def contract_name(topic: str) -> tuple[str, str]:
        if camera is not None and topic == camera[0]:
            return camera[1], topics.IR_IMAGE.name
        return topics.split_name(topic) or ("", topic)

    stream = ((*contract_name(message.topic), decoded, message.log_time_ns)
              for message, decoded in recorded_inputs(reader, names))
    result = rerun(stream, sensor, settings, keys or None, labs or None)
    result["bag"] = str(reader.path)
    result["public_keys"] = [str(f) for f in key_files]
    result["lab_public_keys"] = [str(f) for f in lab_files]
    return result


def camera_source(summary: BagSummary, selector: str | None) -> tuple[str, str] | None:
    """Resolve ``--camera-topic`` to (recorded topic, namespace of the press it belongs to).

    None stands for the contract's ``ir_camera/image``. The press is the one whose namespace
    the topic lies in, else the bag's only press.

    Raises:
        ValueError: no recorded topic or no single press fits.
    """
    if selector is None:
        return None
    recorded = [t.name for t in summary.topics if t.message_count > 0]
    matching = [name for name in recorded if _matches(selector, name)]
    if len(matching) != 1:
        found = "no recorded topic" if not matching else f"{len(matching)} recorded topics"
        raise ValueError(f"--camera-topic {selector}: {found} matches (recorded with "
                         f"messages: {', '.join(recorded) or 'none'})")
    presses = sorted({split[0] for name in recorded if (split := topics.split_name(name))
                      and split[1] == topics.PRESS_EVENTS.name})
    inside = [ns for ns in presses if matching[0].startswith(ns.rstrip("/") + "/")]
    if inside:
        return matching[0], max(inside, key=len)
    if len(presses) == 1:
        return matching[0], presses[0]
    raise ValueError(f"--camera-topic {selector}: {matching[0]} lies in none of the presses' "
                     f"namespaces ({', '.join(presses) or 'no press events recorded'})")


def _equality(value: float, unit: str = "") -> str:
    """A diff as exact equality or its size: what the re-run's numbers mean."""
    return "exactly equal" if value == 0.0 else f"max abs diff {value:.3g}{unit}"


def _verdict(result: dict[str, Any]) -> str:
    """The verdict line of a re-run: whether its decisions are identical to the recorded ones.

    "Decisions identical": every recorded command's plan and fallback flag equal to the
    re-run's and no recorded contour or field missing from it (their values are reported
    separately, as exactly equal or with their largest difference).
    """
    return "decisions identical" if result["identical"] else "DIFFERENT decisions"


def format_rerun(result: dict[str, Any]) -> str:
    """The diff as a table: one line per decision (``_verdict``, ``_equality``)."""
    from deepforge_ros.graph.audit import format_audit

    applied = result.get("applied_as_commanded", True)
    lines = [f"re-run of {result['bag']} with model {result['model_id']}: "
             f"{_verdict(result)}; the press "
             + ("applied the controller's commands" if applied else
                "did NOT apply exactly the controller's commands (see below)")]
    for namespace, press in result["presses"].items():
        lines.append(f"press {namespace}: contours "
                     f"{_equality(press['contours']['max_abs_diff_c'], ' C')} "
                     f"({press['contours']['compared']} compared), fields "
                     f"{_equality(press['fields']['max_abs_diff'])} "
                     f"({press['fields']['compared']} compared)")
        for d in press["decisions"]:
            mark = "" if d["same"] else "  <- differs"
            lines.append(f"  {d['workpiece_id']} wait {d['stroke_index']}: recorded "
                         f"{d['recorded']} rerun {d['rerun']}{mark}")
        measured = press.get("measurements", {})
        if measured.get("applied") or measured.get("refused"):
            checked = ("verified with the lab's key" if result.get("lab_public_keys") else
                       "NOT verified: no lab public key (--lab-public-key)")
            lines.append(f"  measurements ({checked}): {measured['applied']} applied to the "
                         f"correction, {len(measured['refused'])} refused")
            lines += [f"    {reason}" for reason in measured["refused"]]
        if "commands_audit" in press:
            lines += format_audit(press["commands_audit"])
    return "\n".join(lines)


# --- the command ------------------------------------------------------------------------------


def format_report(report: ReplayReport) -> str:
    """The replay's report for a terminal: messages per topic, the clock, late subscribers."""
    lines = [f"replayed {report.bag} at rate {report.rate:g}: {sum(report.published.values())} "
             f"messages in {report.wall_s:.2f} s (bag duration {report.bag_duration_s:.2f} s), "
             f"/clock {report.clock}"
             + (f" ({report.clock_messages} messages)" if report.clock == "generated" else "")]
    width = max((len(n) for n in report.published), default=0)
    for name, count in report.published.items():
        lines.append(f"  {name:<{width}}  {count}")
    if report.without_subscriber:
        lines.append(f"no subscriber after {report.waited_for_subscribers_s:.1f} s: "
                     f"{', '.join(report.without_subscriber)}")
    if report.interrupted:
        lines.append("interrupted before the end of the bag")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Play the bag back, or re-run its decisions with ``--rerun``.

    Exit status: 0 when all went well (and, with ``--rerun``, the decisions are identical and
    applied as commanded), 1 for an unreadable or corrupt bag or a re-run that differs, 2 for
    bad options, 130 when interrupted.
    """
    try:
        reader = BagReader(args.bag)
    except BagError as error:
        print(f"deepforge replay: {error}", file=sys.stderr)
        return 1
    with reader:
        for note in reader.summary.notes:
            print(f"deepforge replay: note: {note}", file=sys.stderr)
        for problem in reader.summary.problems:  # corruption skipped on opening
            print(f"deepforge replay: problem: {problem}", file=sys.stderr)
        if args.rerun:
            try:
                result = rerun_decisions(reader, args)
            except BagError as error:  # a chunk found corrupt while reading
                print(f"deepforge replay: {error}", file=sys.stderr)
                return 1
            except (LookupError, RuntimeError, ValueError) as error:
                print(f"deepforge replay: {error}", file=sys.stderr)
                return 2
            print(json.dumps(result, indent=2, default=str) if args.json
                  else format_rerun(result))
            ok = result["identical"] and result["applied_as_commanded"]
            return 0 if ok and not reader.summary.problems else 1
        try:
            plan = select_topics(reader.summary, args.topics, args.namespace,
                                 clock=not args.no_clock)
            if not args.rate > 0 or not args.clock_hz > 0:
                raise ValueError("--rate and --clock-hz must be > 0")
        except ValueError as error:
            print(f"deepforge replay: {error}", file=sys.stderr)
            return 2
        import rclpy

        rclpy.init(args=None)
        try:
            report = replay(reader, plan, rate=args.rate, generate_clock=not args.no_clock,
                            clock_hz=args.clock_hz,
                            wait_for_subscribers_s=args.wait_for_subscribers)
        except (LookupError, BagError) as error:  # BagError: a chunk found corrupt
            print(f"deepforge replay: {error}", file=sys.stderr)
            return 1
        finally:
            rclpy.try_shutdown()
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(format_report(report))
    return 130 if report.interrupted else (1 if reader.summary.problems else 0)
