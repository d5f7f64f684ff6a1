"""The `deepforge` command: one entry point with a subcommand per job.

Subcommands import their modules lazily so that `deepforge doctor` works even when a heavy or
broken dependency (torch, rclpy) does not import.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module under deepforge_ros.commands, help); each module has add_arguments and run.
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("simulate", "run one cycle on the FE plant and judge it against the spec"),
    "dataset": ("dataset", "generate (or resume) a training set of plant cycles"),
    "import": ("import_fe", "a training set from FE results (VTU time series of each cycle)"),
    "export-onnx": ("export_onnx", "a checkpoint's network as ONNX next to it (onnxruntime)"),
    "export-vtu": ("export_vtu", "plant cycles as VTU time series (the layout `import` reads)"),
    "train": ("train", "train the DeepForge soft sensor on a dataset"),
    "calibrate": ("calibrate", "calibrate a soft sensor's bounds and alarm on held-out cycles"),
    "evaluate": ("evaluate", "accuracy of a soft-sensor checkpoint on a dataset split"),
    "closed-loop": ("closed_loop", "plant + IR camera + soft sensor + controller, judged on "
                    "the plant"),
    "run": ("run", "the closed loop as a ROS 2 graph of processes, recorded to a bag"),
    "replay": ("replay", "play a recorded bag back onto the graph with its timing and /clock"),
    "bag-info": ("bag_info", "what a recorded bag holds (like ros2 bag info)"),
    "keys": ("keys", "generate the key pair the controller signs its commands with"),
    "measure": ("measure", "send measured parts (a CSV of grain sizes) to a press's controller"),
}


def _doctor(args: argparse.Namespace) -> int:
    from deepforge_ros import doctor

    return doctor.main(as_json=args.json)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``deepforge`` argument parser, with every subcommand.

    With ``only``, just that subcommand's module is imported; the others are listed with their
    help, so ``deepforge --help`` still shows every command.
    """
    parser = argparse.ArgumentParser(
        prog="deepforge",
        description="DeepForge ROS: microstructure control of three-stroke hot upsetting.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    doctor = sub.add_parser("doctor", help="check the installation and the ROS environment")
    doctor.add_argument("--json", action="store_true", help="print the report as JSON")
    doctor.set_defaults(handler=_doctor)
    for name, (module_name, help_text) in COMMANDS.items():
        command = sub.add_parser(name, help=help_text, description=help_text)
        if only is not None and name != only:
            continue
        module = importlib.import_module(f"deepforge_ros.commands.{module_name}")
        module.add_arguments(command)
        command.set_defaults(handler=module.run)
    return parser


def _command_name(argv: Sequence[str]) -> str | None:
    """The subcommand named on the command line (the first word that is not an option)."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``deepforge`` command line; returns the exit status.

    A bad part spec is one line on stderr and exit status 2, and Ctrl-C exits with 130.
    """
    words = list(sys.argv[1:] if argv is None else argv)
    name = _command_name(words)
    parser = build_parser(only=name if name in COMMANDS or name == "doctor" else None)
    args = parser.parse_args(words)
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        return 130
    except ValueError as error:  # a bad part spec read anywhere below (run, replay, evaluate)
        from deepforge_ros.spec import SpecError

        if not isinstance(error, SpecError):
            raise
        print(f"deepforge {name}: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
