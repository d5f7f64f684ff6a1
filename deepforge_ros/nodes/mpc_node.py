"""``mpc_node``: contours + press events in, wait-time commands out.

Subscribes ``deepforge/surface_temperature``, ``press/events``, ``deepforge/fields`` and
``quality/part_measurements``; publishes ``press/wait_time_cmd`` (the wait to apply now, the
whole remaining plan, predicted cost and grain size, solve time, model id, fallback flag),
``deepforge/grain_correction`` and ``/diagnostics``. The logic is
``deepforge_ros.graph.decider.Decider`` over ``WaitTimeMPC``; this file only adapts it to ROS.

Learning from measured parts (``deepforge_ros.graph.learning.CorrectionKeeper`` over
``control.correction``): the soft sensor's final prediction y3 of every part is kept, each
measured part updates the press's grain-size bias, and with ``risk`` > 0 the controller plans
against the limit minus the margin that keeps P(a part above the limit) <= ``risk``. The state
lives in ``correction_file`` (default ``$ROS_HOME/deepforge/grain_correction_<press_id>.json``),
read at start (a corrupt one is moved aside, the prior is used) and rewritten atomically after
every change; ``deepforge/grain_correction`` gives the correction at start and after every
change. A refused measurement or a failed save is a warning on ``/diagnostics``.

With ``signing_key`` (an Ed25519 private key file, mode 0600: ``deepforge keys generate``) every
command is signed (``deepforge_ros.graph.auth``): key id, sequence number and signature, which
the press checks against the public key it trusts. Empty: commands go out unsigned.

With ``measurement_public_keys`` (the lab's Ed25519 public key files) only measurements signed
by one of those keys and unchanged since are applied; any other is refused with the reason on
``/diagnostics``. Empty: every valid measurement is applied, and the log says so at start.
"""

from __future__ import annotations

import math
from typing import Any

from deepforge_msgs.msg import (
    GrainCorrection,
    MicrostructureField,
    PartMeasurement,
    PressEvent,
    SurfaceTemperature,
    WaitTimeCommand,
)

from deepforge_ros import layout
from deepforge_ros.control.correction import RISK_RANGE, MeasurementError
from deepforge_ros.control.mpc import MPCSettings, WaitTimeMPC
from deepforge_ros.graph import auth, topics
from deepforge_ros.graph.auth import CommandSigner
from deepforge_ros.graph.data import Command
from deepforge_ros.graph.decider import Decider
from deepforge_ros.graph.learning import (
    CorrectionKeeper,
    Outcome,
    default_correction_file,
    press_id_of,
)
from deepforge_ros.model.inference import SoftSensor
from deepforge_ros.nodes import convert
from deepforge_ros.nodes.common import (
    OK,
    WARN,
    DeepForgeNode,
    Param,
    one_of,
    run_node,
    usage,
)
from deepforge_ros.nodes.event_sources import EventSourceMonitor
from deepforge_ros.spec import DEFAULT_SPEC_FILE, load_spec


def _risk_problem(value: object) -> str | None:
    if isinstance(value, int | float) and not isinstance(value, bool) and (
            value == 0.0 or value >= RISK_RANGE[0]):
        return None
    return f"must be 0 (fixed margin) or at least {RISK_RANGE[0]:g}, got {value!r}"


def risk_of(value: float) -> float | None:
    """The ``risk`` parameter as ``MPCSettings.risk``: 0 -> None (the fixed margin)."""
    return None if float(value) == 0.0 else float(value)


PARAMS = (
    Param("checkpoint", "soft sensor checkpoint the controller plans with; empty = shipped "
          "default", read_only=True),
    Param("spec_file", "part spec YAML (field A, limit, margin, wait weight); empty = shipped",
          read_only=True),
    Param("optimizer", "grid (exact) or dual_annealing (the paper's reference)",
          check=one_of("grid", "dual_annealing")),
    Param("grid_pruning", "grid: branch and bound on the wait cost (true) or every candidate "
          "(false); the same plan"),
    Param("min_wait_s", "shortest wait the controller commands", layout.WAIT_TIME_S.low,
          layout.WAIT_TIME_S.high),
    Param("max_wait_s", "longest wait the controller commands", layout.WAIT_TIME_S.low,
          layout.WAIT_TIME_S.high),
    Param("grid_step_s", "wait grid step", 0.5, 30.0),
    Param("fallback_wait_s", "wait of the fallback plan (no valid plan possible)",
          layout.WAIT_TIME_S.low, layout.WAIT_TIME_S.high),
    Param("use_margin", "plan against limit - safety margin"),
    Param("upsetting_time_s", "the press's planned upsetting time per stroke",
          layout.UPSETTING_TIME_S.low, layout.UPSETTING_TIME_S.high),
    Param("num_threads", "BLAS threads for the rollouts", 1, 16, read_only=True),
    Param("diagnostics_period_s", "period of the /diagnostics status", 0.1, 60.0),
    Param("signing_key", "Ed25519 private key file (mode 0600) to sign every command with; "
          "empty = unsigned commands", read_only=True),
    Param("risk", "chance constraint: plans keep P(largest grain size in field A > limit) <= "
          f"risk under the correction learned from measured parts, in [{RISK_RANGE[0]:g}, "
          f"{RISK_RANGE[1]:g}]; 0 = the spec's fixed safety margin (with use_margin)",
          0.0, RISK_RANGE[1], check=_risk_problem),
    Param("press_id", "the press the correction belongs to; empty = the namespace "
          "(/press1 -> press1; the root: press)", read_only=True),
    Param("correction_file", "state file of the correction learned from measured parts; "
          "empty = $ROS_HOME/deepforge/grain_correction_<press_id>.json (ROS_HOME default "
          "~/.ros)", read_only=True),
    Param("measurement_public_keys", "Ed25519 public key files of the lab(s) whose signed "
          "measurements are applied, comma-separated; empty = unsigned measurements are "
          "applied", read_only=True),
)


class MPCNode(DeepForgeNode):
    """The controller node: ``Decider`` over ``WaitTimeMPC``, adapted to ROS (module docstring)."""

    def __init__(self) -> None:
        super().__init__(topics.MPC_NODE, PARAMS)
        key_file = str(self.param("signing_key"))
        self.signer = CommandSigner.from_file(key_file) if key_file else None
        self.sensor = SoftSensor.load(self.param("checkpoint") or None,
                                      num_threads=int(self.param("num_threads")))
        self.spec = load_spec(self.param("spec_file") or DEFAULT_SPEC_FILE)
        settings = self._settings(self.values())
        self.press_id = str(self.param("press_id")) or press_id_of(self.get_namespace())
        path = str(self.param("correction_file")) or default_correction_file(self.press_id)
        labs = auth.load_public_keys(auth.split_paths(str(self.param(
            "measurement_public_keys"))), allow_private=False)
        self.keeper, note = CorrectionKeeper.open(path, self.press_id, self.spec,
                                                  settings.risk, self._fixed_margin(settings),
                                                  auth.MeasurementVerifier.of(labs))
        if note:
            self.get_logger().warning(note)
        self.decider = Decider(WaitTimeMPC(self.sensor, settings,
                                           correction=self.keeper.correction),
                               self.sensor.model_id)
        self.counts = {"commands": 0, "fallbacks": 0, "events_ignored": 0}
        self.sources = EventSourceMonitor(self, self.decider.tracker)  # flood, second press
        self.last: Command | None = None
        self.pub = self.publisher(topics.WAIT_TIME_CMD, WaitTimeCommand)
        self.correction_pub = self.publisher(topics.GRAIN_CORRECTION, GrainCorrection)
        self.subscription(topics.SURFACE_TEMPERATURE, SurfaceTemperature, self.on_contour)
        self.subscription(topics.PRESS_EVENTS, PressEvent, self.on_event)
        self.subscription(topics.FIELDS, MicrostructureField, self.on_fields)
        self.subscription(topics.PART_MEASUREMENTS, PartMeasurement, self.on_measurement)
        self._publish_correction()  # transient local: a recorder matched later gets it too
        if self.keeper.start_problem:
            self._warn(self.keeper.start_problem, "correction")
        self.create_timer(float(self.param("diagnostics_period_s")), self.on_diagnostics)
        self.add_post_set_parameters_callback(lambda _changed: self._reconfigure())
        self._warm_up()  # after the endpoints exist, so discovery runs meanwhile
        self.get_logger().info(f"MPC ready: {self.decider.mpc.settings.optimizer} on model "
                               f"{self.sensor.model_id}, commands "
                               + (f"signed with key {self.signer.key_id}" if self.signer
                                  else "unsigned")
                               + f"; {self._planning()}; correction {self.keeper.path}; "
                               f"measurement keys: {self.keeper.trusted_labs()}")

    def _warm_up(self) -> None:
        """Make one throw-away decision, so the first real one does not pay for warming up.

        Torch's lazy initialization costs hundreds of ms. A second decision warms the path of
        the mismatch check (the soft sensor's ``estimate``), which the first has none of.
        """
        import numpy as np

        from deepforge_ros.control.mpc import History

        contour = np.full(layout.N_CONTOUR, 1100.0, dtype=np.float32)
        self.decider.mpc.plan(History([contour], [], 10.0))
        self.decider.mpc.plan(History([contour, contour - 50.0], [10.0], 10.0))

    def _settings(self, v: dict[str, Any]) -> MPCSettings:
        up = float(v["upsetting_time_s"])
        spec = getattr(self, "spec", None) or load_spec(v["spec_file"] or DEFAULT_SPEC_FILE)
        return MPCSettings(spec=spec, wait_bounds_s=(float(v["min_wait_s"]),
                                                     float(v["max_wait_s"])),
                           grid_step_s=float(v["grid_step_s"]), optimizer=str(v["optimizer"]),
                           grid_pruning=bool(v["grid_pruning"]),
                           fallback_wait_s=float(v["fallback_wait_s"]),
                           upsetting_times_s=(up, up, up),
                           use_margin=bool(v["use_margin"]), risk=risk_of(v["risk"]))

    def _fixed_margin(self, settings: MPCSettings) -> float:
        """The margin of ``settings`` without the correction (``risk`` 0)."""
        return settings.spec.grain_size_limit_um - settings.limit_um

    def _planning(self) -> str:
        risk = self.keeper.risk
        how = "fixed margin" if risk is None else f"risk {risk:g}"
        return (f"plans with a {self.keeper.margin_um():.2f} um margin ({how}; "
                f"{self.keeper.correction.describe()})")

    def check_config(self, values: dict[str, Any]) -> str | None:
        """Refuse parameter values that make no valid controller settings or spec."""
        try:
            self._settings(values)
        except (ValueError, OSError) as error:
            return f"controller settings refused: {error}"
        return None

    def _reconfigure(self) -> None:
        settings = self._settings(self.values())
        self.decider.mpc.settings = settings
        if (settings.risk, self._fixed_margin(settings)) != (self.keeper.risk,
                                                             self.keeper.fixed_margin_um):
            self.keeper.risk, self.keeper.fixed_margin_um = (settings.risk,
                                                             self._fixed_margin(settings))
            self.keeper.detail = f"planning changed: {self._planning()}"
            self._publish_correction()

    def on_event(self, msg: PressEvent) -> None:
        """A press event: send the commands of the decisions it completes."""
        try:
            event = convert.event_from_msg(msg)
        except ValueError as error:
            self._warn(f"event ignored: {error}")
            return
        self._send(self.decider.on_event(event))
        self._report(self.keeper.on_event(event))  # the applied waits of the part

    def on_contour(self, msg: SurfaceTemperature) -> None:
        """A contour: send the commands of the decisions it completes."""
        self._send(self.decider.on_contour(convert.contour_from_msg(msg)))

    def on_fields(self, msg: MicrostructureField) -> None:
        """The soft sensor's fields: the keeper keeps a part's y3 for its measurement."""
        try:
            fields = convert.fields_from_msg(msg)
        except ValueError as error:
            self._warn(f"fields ignored: {error}")
            return
        self._report(self.keeper.on_fields(fields))

    def on_measurement(self, msg: PartMeasurement) -> None:
        """A measured part: update the correction, save it and publish it (or refuse it)."""
        try:
            measurement = convert.measurement_from_msg(msg)
        except MeasurementError as error:
            self._report(Outcome(warnings=[f"measurement refused: {error}"]))
            return
        self._report(self.keeper.on_measurement(measurement))

    def _report(self, outcome: Outcome) -> None:
        """Log an outcome of the correction, diagnose its warnings, publish a change."""
        for line in outcome.info:
            self.get_logger().info(line)
        for line in outcome.warnings:
            self._warn(line, "correction")
        if outcome.changed:
            self._publish_correction()

    def _publish_correction(self) -> None:
        status = self.keeper.status(self.get_clock().now().nanoseconds)
        self.correction_pub.publish(convert.correction_to_msg(status, self.press_id))

    def _send(self, commands: list[Command]) -> None:
        for command in commands:
            if self.signer is not None:
                command = self.signer.sign(command)
            self.pub.publish(convert.command_to_msg(command))
            self.counts["commands"] += 1
            self.counts["fallbacks"] += command.fallback
            self.last = command
            text = (f"{command.workpiece_id} wait {command.stroke_index}: "
                    f"{command.wait_time_s:g} s (plan {list(command.planned_wait_times_s)}, "
                    f"solve {command.solve_time_ms:.1f} ms, {command.detail})")
            if command.fallback:
                self._warn(f"fallback plan: {text}")
            else:
                self.get_logger().info(text)
        for warning in self.decider.drain_warnings():
            self._warn(warning)

    def _warn(self, text: str, what: str = "input") -> None:
        self.counts["events_ignored"] += text.startswith("event ignored")
        self.report(WARN, text, self._values(), what)

    def _values(self) -> dict[str, Any]:
        last = self.last
        return {"model_id": self.sensor.model_id,
                "optimizer": self.decider.mpc.settings.optimizer,
                "solve_time_ms": f"{last.solve_time_ms:.2f}" if last else "nan",
                "last_fallback": str(last.fallback) if last else "",
                "signing_key_id": self.signer.key_id if self.signer else "",
                **self.counts, **self.keeper.values()}

    def on_diagnostics(self) -> None:
        """Publish the node's status (a fallback plan warns) and the event sources' status."""
        last = self.last
        if last is not None and last.fallback:
            self.diagnose(WARN, f"last plan was a fallback: {last.detail}", self._values())
        elif last is not None and not math.isfinite(last.solve_time_ms):
            self.diagnose(WARN, "solve time not finite", self._values())
        else:
            self.diagnose(OK, "running", self._values())
        if self.keeper.problem:
            self.diagnose(WARN, self.keeper.problem, self._values(), "correction")
        source = self.sources.status()
        if source is not None:
            self.diagnose(source[0], source[1], {**self._values(), **self.sources.values()},
                          "events")


def main(args: list[str] | None = None) -> int:
    """Run ``mpc_node``; returns the exit status."""
    help_text = usage("mpc_node", topics.MPC_NODE, PARAMS, __doc__ or "")
    return run_node(MPCNode, args, help_text)


if __name__ == "__main__":
    raise SystemExit(main())
