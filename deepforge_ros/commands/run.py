"""`deepforge run`: the closed loop as a ROS 2 graph.

The plant, soft sensor, MPC and recorder nodes each run as their own OS process on an isolated
domain (loopback only) for one or more cycles of a scenario; the run is always recorded to
``bags/<run-id>/``; afterwards every process is stopped and the bag is read back into a
per-cycle summary (and a PNG), with the die thermocouple of every part (s0..s3).

``--scenario production-30``: a production run, nominal parts one after the other from dies
preheated below their steady temperature, the dies carried from part to part by the press
(``--cycles`` sets the number of parts, default the run's); the summary shows the dies' drift.

Commands are authenticated: each run gets a fresh Ed25519 key pair (``graph.auth``); the MPC
signs with the private key (deleted after the run), the press trusts only the public key, which
stays in the bag directory as ``controller.pub`` for the report and ``replay --rerun`` (the
lab's, likewise, as ``lab.pub``).
``--param mpc.signing_key='""' --param plant.command_public_keys='""'`` runs unauthenticated.

Learning from measured parts: ``--press NAME`` simulates a press of the variant suite instead
of the nominal plant, ``--measure-every N`` lets the plant's simulated lab measure every N-th
part (published ``--lab-delay D`` parts later) and ``--risk R`` is the controller's chance
constraint. The lab signs its measurements with a key pair of the run's own (deleted after
the run, like the controller's), and the controller applies only measurements that key signed.
The controller's correction state is the run's own (``grain_correction.json`` in
the bag directory) unless ``--param mpc.correction_file=...`` names one, so nothing a run
learned leaks into the next. The report gives per part the correction in force at its first
decision and which parts were measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from deepforge_ros.commands.options import add_lab_arguments, risk_option
from deepforge_ros.graph.topics import IR_IMAGE

CAMERA_TOPIC = IR_IMAGE.name
CAMERA_NODES = ("plant", "soft_sensor", "recorder")  # every node that publishes or reads it


def camera_remaps(camera_topic: str) -> dict[str, list[str]]:
    """The remappings that put every node using the camera on ``camera_topic``.

    There are none for the default topic.

    Raises:
        ValueError: with the reason, for a name that is no valid ROS topic name.
    """
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_topic_name import validate_topic_name

    try:
        validate_topic_name(camera_topic)
    except InvalidTopicNameException as error:
        reason = str(error).splitlines()[0].removeprefix("Invalid topic name: ")
        raise ValueError(f"--camera-topic {camera_topic!r}: {reason}") from None
    if camera_topic == CAMERA_TOPIC:
        return {}
    return {node: [f"{CAMERA_TOPIC}:={camera_topic}"] for node in CAMERA_NODES}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge run`` to its parser."""
    from deepforge_ros.control.closed_loop import PRODUCTION_RUNS, SUITES

    parser.add_argument("--scenario", default="paper",
                        choices=[*SUITES, *PRODUCTION_RUNS, "custom"],
                        help="cycles to run (default: the paper's disturbance case; "
                        "production-N: N nominal parts from preheated dies)")
    parser.add_argument("--cycles", type=int, default=None,
                        help="workpieces to forge (default 1; a production run: its parts)")
    parser.add_argument("--namespace", default="press1", help="ROS namespace of the press")
    parser.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                        help="sim clock at --rtf x wall time, or lockstep (as fast as possible)")
    parser.add_argument("--rtf", type=float, default=10.0, help="real-time factor (realtime)")
    parser.add_argument("--optimizer", choices=("grid", "dual_annealing"), default="grid")
    parser.add_argument("--checkpoint", default="", help="soft sensor checkpoint (default: "
                        "the shipped model)")
    parser.add_argument("--image-encoding", choices=("32FC1", "16UC1", "mono16"),
                        default="32FC1", help="IR frames of the simulated camera")
    parser.add_argument("--camera-topic", default=CAMERA_TOPIC, metavar="TOPIC",
                        help="the IR camera's topic, for every node that uses it (the plant's "
                        "simulated camera, the soft sensor, the recorder), like the launch "
                        f"file's camera_topic:= (default {CAMERA_TOPIC})")
    parser.add_argument("--press", default="nominal", choices=press_choices(),
                        help="the press simulated: the nominal plant or a press of the variant "
                        "suite (sets plant.press; default nominal)")
    add_lab_arguments(parser)  # plant.lab_every_n, plant.lab_delay_parts
    parser.add_argument("--risk", type=risk_option, default=None, metavar="R",
                        help="the controller's risk of a part above the limit, in [1e-4, 0.5], "
                        "under the correction learned from measured parts; 0 or 'none': the "
                        "spec's fixed margin (mpc.risk; default the parameter file's)")
    parser.add_argument("--bags", default="bags", help="where the run's bag directory goes")
    parser.add_argument("--param", action="append", default=[], metavar="NODE.NAME=VALUE",
                        help="any node parameter, e.g. plant.ir_noise_k=3.0 (YAML value)")
    parser.add_argument("--timeout", type=float, default=600.0,
                        help="give up (and stop everything) after this many seconds")
    parser.add_argument("--no-plot", action="store_true", help="skip the summary PNG")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON (only "
                        "JSON on stdout; progress and errors go to stderr)")


def press_choices() -> list[str]:
    """``nominal`` and the presses of the variant suite (``sim_plant.variation.VARIANTS``)."""
    from sim_plant.variation import VARIANTS

    return ["nominal", *VARIANTS]


CORRECTION_FILE = "grain_correction.json"  # the run's correction state, in its bag directory
RECORDER_MATCH_TIMEOUT_S = 120.0  # the soft sensor and the controller load their models first


def parse_param(text: str) -> tuple[str, str, Any]:
    """Parse ``--param NODE.NAME=VALUE`` into (node, name, value), the value read as YAML.

    Raises:
        ValueError: the text is not of the form NODE.NAME=VALUE.
    """
    import yaml

    key, sep, value = text.partition("=")
    node, dot, name = key.partition(".")
    if not (sep and dot and node and name):
        raise ValueError(f"--param {text!r}: expected NODE.NAME=VALUE")
    return node, name, yaml.safe_load(value)


def cycles_of(scenario: str, cycles: int | None) -> int:
    """The number of workpieces: as given, else a production run's parts, else 1."""
    if cycles is not None:
        return int(cycles)
    from sim_plant.scenarios import PRODUCTION_RUNS

    run = PRODUCTION_RUNS.get(scenario)
    return run.parts if run is not None else 1


def bag_messages(bag: Path) -> Iterator[tuple[str, str, bytes, int]]:
    """(topic, type, cdr, log time ns) of every message of a bag, in log-time order."""
    from deepforge_ros.io.bag import BagReader

    reader = BagReader(bag)
    try:
        for message in reader.messages():
            yield message.topic, message.type, message.data, message.log_time_ns
    finally:
        reader.close()


def run(args: argparse.Namespace) -> int:
    """Run the graph, record it and print the per-cycle summary.

    Exit status: 0 when every cycle was quenched and every node stopped cleanly, 1 when not or
    when no bag was written, 2 for bad options, 130 when interrupted.
    """
    from deepforge_ros.io import run_report
    from deepforge_ros.io.bag import bag_decoder
    from deepforge_ros.isolation import claim_domain, clean_shared_memory, isolated_env
    from deepforge_ros.launching import NodeGraph

    cycles = cycles_of(args.scenario, args.cycles)
    overrides: dict[str, dict[str, Any]] = {
        "plant": {"mode": args.mode, "real_time_factor": float(args.rtf),
                  "scenario": args.scenario, "cycles": cycles,
                  "image_encoding": args.image_encoding, "exit_when_done": True,
                  "expected_nodes": ["soft_sensor", "mpc", "recorder"], "press": args.press,
                  "lab_every_n": int(args.measure_every),
                  "lab_delay_parts": int(args.lab_delay)},
        "soft_sensor": {"use_sim_time": True, "checkpoint": args.checkpoint},
        "mpc": {"use_sim_time": True, "checkpoint": args.checkpoint,
                "optimizer": args.optimizer},
        "recorder": {},
    }
    if args.risk is not None:
        overrides["mpc"]["risk"] = float(args.risk)
    try:
        for text in args.param:
            node, name, value = parse_param(text)
            if node not in overrides:
                raise ValueError(f"--param {text!r}: unknown node {node!r} "
                                 f"({', '.join(overrides)})")
            overrides[node][name] = value
        remaps = camera_remaps(args.camera_topic)
    except ValueError as error:
        print(f"deepforge run: {error}", file=sys.stderr)
        return 2
    from deepforge_ros.graph import auth, topics
    from deepforge_ros.io.bag import new_run_id

    run_id = new_run_id()
    bag_dir = Path(args.bags).resolve() / run_id
    overrides["recorder"]["output_dir"] = str(bag_dir)
    # The run's own correction state (a run must not learn from another's parts).
    overrides["mpc"].setdefault("correction_file", str(bag_dir / CORRECTION_FILE))
    log_dir = bag_dir.parent / f".{run_id}-logs"
    private_key, public_key, _ = auth.generate_key_pair(log_dir / "keys")
    # The simulated lab signs its measurements with a key of its own; the controller trusts
    # only that one (a run's measurements come from its plant's lab and nowhere else).
    lab_key, lab_public, _ = auth.generate_key_pair(log_dir / "keys", "lab")
    for node, name, value in (("mpc", "signing_key", str(private_key)),
                              ("plant", "command_public_keys", str(public_key)),
                              ("plant", "lab_signing_key", str(lab_key)),
                              ("mpc", "measurement_public_keys", str(lab_public))):
        overrides[node].setdefault(name, value)  # --param may have set them (or "")
    domain, lock = claim_domain()
    lab = (f", lab every {args.measure_every} part(s) (delay {args.lab_delay})"
           if args.measure_every else "")
    print(f"run {run_id}: scenario {args.scenario}, {cycles} cycle(s), press {args.press}{lab}, "
          f"{args.mode}{f' x{args.rtf:g}' if args.mode == 'realtime' else ''}, "
          f"ROS_DOMAIN_ID {domain} "
          f"(loopback), bag {bag_dir}", file=sys.stderr if args.json else sys.stdout,
          flush=True)
    graph = NodeGraph(log_dir, isolated_env(domain), args.namespace, overrides, remaps)
    clock = time.monotonic()
    code = 0
    try:
        graph.start(["recorder", "mpc", "soft_sensor"])
        # The press starts once the recorder is matched to the soft sensor and the controller:
        # what they publish before that reaches the bag late, with a later log time than its
        # subscribers saw (and the re-run would place it there).
        missing = graph.wait_for_recording(
            [t.name for t in (*topics.SOFT_SENSOR_OUTPUTS, *topics.MPC_OUTPUTS)],
            RECORDER_MATCH_TIMEOUT_S)
        dead = {n: p.popen.returncode for n, p in graph.processes.items() if not p.running()}
        for node, returned in dead.items():  # no press without them
            last = (graph.processes[node].output().strip().splitlines() or [""])[-1]
            print(f"deepforge run: {node} exited with {returned} before the press started: "
                  f"{last[:300]}", file=sys.stderr)
            code = 1
        if not dead:
            if missing:
                print(f"deepforge run: the recorder is not matched to {', '.join(missing)} "
                      f"after {RECORDER_MATCH_TIMEOUT_S:g} s; starting the press anyway (their "
                      "first messages may be recorded late)", file=sys.stderr)
            graph.start(["plant"])
            exit_code = graph.wait("plant", args.timeout)
            if exit_code is None:
                print(f"deepforge run: timed out after {args.timeout:g} s", file=sys.stderr)
                code = 1
            elif exit_code != 0:
                print(f"deepforge run: plant_node exited with {exit_code}:\n"
                      f"{graph.processes['plant'].output()[-2000:]}", file=sys.stderr)
                code = 1
        # The last messages reach the recorder (and the last measurements' corrections it).
        time.sleep(1.5 if args.measure_every else 0.5)
    except KeyboardInterrupt:
        code = 130
    finally:
        codes = graph.stop_all(order=("plant", "soft_sensor", "mpc", "recorder"))
        clean_shared_memory()
        lock.close()
        private_key.unlink(missing_ok=True)  # this run's keys: nothing may sign with them
        lab_key.unlink(missing_ok=True)  # later
    failed = {n: c for n, c in codes.items() if c not in (0, -2)}
    for node, c in failed.items():
        print(f"deepforge run: {node} exited with {c}; log: {graph.processes[node].log_path}",
              file=sys.stderr)
    if not any(bag_dir.glob("*.mcap")):
        print(f"deepforge run: no bag was written in {bag_dir}; logs in {log_dir}",
              file=sys.stderr)
        return 1
    logs = bag_dir / "logs"
    log_dir.rename(logs)

    def trusted_keys(node: str, param: str, generated: Path, beside_bag: str) -> list[Path]:
        """The public key files a node trusted (the run's own as moved with the logs).

        The run's own is also left beside the bag as ``beside_bag``, for the report and
        ``replay --rerun``.
        """
        moved = logs / "keys" / generated.name
        files = [moved if Path(f) == generated else Path(f)
                 for f in auth.split_paths(str(overrides[node][param] or ""))]
        if moved in files:
            (bag_dir / beside_bag).write_bytes(moved.read_bytes())
        return files

    trusted = trusted_keys("plant", "command_public_keys", public_key, auth.RUN_PUBLIC_KEY_NAME)
    labs = trusted_keys("mpc", "measurement_public_keys", lab_public, auth.LAB_PUBLIC_KEY_NAME)
    presses = run_report.read_run(bag_messages(bag_dir), auth.load_public_keys(trusted) or None,
                                  bag_decoder(bag_dir), auth.load_public_keys(labs) or None)
    summary = run_report.summarize(presses)
    summary.update(run_id=run_id, bag=str(bag_dir), wall_s=time.monotonic() - clock,
                   exit_codes=codes)
    (bag_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    if not args.no_plot:
        try:
            run_report.plot_run(bag_dir / "summary.png", presses)
        except ValueError as error:
            print(f"deepforge run: no summary plot: {error}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(run_report.format_summary(summary))
        print(f"bag: {bag_dir}  (summary.json, summary.png, logs/)  {summary['wall_s']:.1f} s")
    complete = all(c.get("quenched") for p in summary["presses"].values() for c in p["cycles"])
    return code or (0 if complete and not failed else 1)
