"""Offline re-run of the soft sensor and the controller on a recorded run.

``deepforge replay BAG --rerun``: the recorded IR frames and press events go through the same
``Estimator`` and ``Decider`` the nodes use, in the recorded (log-time) order, and the
re-computed contours, fields and wait-time commands are compared with the recorded ones.

With the same checkpoint and settings the decisions are identical: what the graph did is
reproducible from its bag. With another checkpoint or settings (``--checkpoint``, a retrained
model) the diff shows what would have changed. Time inside the estimator (the grace period of
a late frame) runs on the recorded receive times.

It also checks that the press applied what the controller commanded (``graph.audit``): the
waits in the recorded ``WAIT_END`` events against the controller's recorded commands (only
those whose signature verifies, when the controller's public key is given), with every
command the press rejected. ``applied_as_commanded`` is false on any difference, rejection or
foreign command.

Measured parts: the recorded ``quality/part_measurements`` update the controller's correction
as they did in the run (``graph.learning.CorrectionKeeper``, in memory), from the prior: a run
of ``deepforge run`` starts from its own, empty state. The controller's risk is the one its
recorded ``deepforge/grain_correction`` states (0: the fixed margin), from then on. A
measurement is applied where its log time puts it: one that reached the controller between two
decisions of a part, in a bag whose recorder matched the soft sensor or the lab late (their
messages then carry later log times than the controller saw them), can land on the other side
of a decision, and the diff then shows that decision as different (``deepforge run`` starts
the press only once the recorder is matched to both, so its bags have the nodes' order; a
graph started otherwise may not). Given the
lab's public keys, only measurements they verify are applied, as a controller with
``measurement_public_keys`` applied only those; the diff counts the applied measurements and
lists the refused with their reasons.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from deepforge_ros.control.correction import GrainCorrection, MeasurementError
from deepforge_ros.control.mpc import MPCSettings, WaitTimeMPC
from deepforge_ros.graph import decode, topics
from deepforge_ros.graph.audit import CommandAudit
from deepforge_ros.graph.auth import MeasurementVerifier, PublicKeys
from deepforge_ros.graph.data import Command, Contour, Fields, Frame, Source
from deepforge_ros.graph.decider import Decider
from deepforge_ros.graph.estimator import Estimator, Predictor
from deepforge_ros.graph.learning import CorrectionKeeper, Outcome, press_id_of
from deepforge_ros.ir import ContourExtractionSettings
from deepforge_ros.ir.image import ImageDecodeError, decode_temperature_image

NS = 1_000_000_000


@dataclass
class _Press:
    estimator: Estimator
    decider: Decider
    audit: CommandAudit
    keeper: CorrectionKeeper
    recorded_commands: dict[tuple[str, int], Command] = field(default_factory=dict)
    recorded_contours: dict[tuple[str, int], Contour] = field(default_factory=dict)
    recorded_fields: dict[tuple[str, int], Fields] = field(default_factory=dict)
    commands: dict[tuple[str, int], Command] = field(default_factory=dict)
    contours: dict[tuple[str, int], Contour] = field(default_factory=dict)
    fields: dict[tuple[str, int], Fields] = field(default_factory=dict)
    frames_rejected: int = 0
    measurements_refused: list[str] = field(default_factory=list)

    def learn(self, outcome: Outcome) -> None:
        """Keep the measurement refusals of one keeper call (whichever input caused them)."""
        self.measurements_refused += [w for w in outcome.warnings
                                      if w.startswith("measurement refused")]


@dataclass(frozen=True)
class RerunSettings:
    """What the re-run needs of the nodes' settings.

    The camera's raw-count conversion (``raw_scale``, ``raw_offset``), the contour extraction
    and the controller.
    """

    raw_scale: float = 10.0
    raw_offset: float = 1000.0
    extraction: ContourExtractionSettings = field(default_factory=ContourExtractionSettings)
    mpc: MPCSettings = field(default_factory=MPCSettings)


def rerun(messages: Iterable[tuple[str, str, Any, int]], predictor: Predictor,
          settings: RerunSettings | None = None,
          public_keys: PublicKeys | None = None,
          lab_keys: PublicKeys | None = None) -> dict[str, Any]:
    """Re-run on (namespace, contract topic name, decoded message, log time ns) in log order.

    Args:
        messages: the recorded messages, decoded, in log-time order.
        predictor: the soft sensor to re-run with.
        settings: decoding, extraction and controller settings.
        public_keys: the controller's public keys; only commands they verify count as the
            controller's (None: the first command for each wait).
        lab_keys: the lab's public keys; only measurements they verify are applied (None:
            every valid measurement).

    Returns:
        The per-press diff and audit (JSON-ready).
    """
    s = settings or RerunSettings()
    presses: dict[str, _Press] = {}

    def press(namespace: str) -> _Press:
        if namespace not in presses:
            fixed = s.mpc.spec.grain_size_limit_um - s.mpc.limit_um
            keeper = CorrectionKeeper(GrainCorrection(press_id_of(namespace)), None, s.mpc.spec,
                                      s.mpc.risk, fixed,
                                      MeasurementVerifier.of(lab_keys))
            presses[namespace] = _Press(
                Estimator(predictor, s.extraction),
                Decider(WaitTimeMPC(predictor, s.mpc, correction=keeper.correction),
                        predictor.model_id),
                CommandAudit(public_keys), keeper)
        return presses[namespace]

    def feed(p: _Press, contours: list[Contour], fields: list[Fields]) -> None:
        for contour in contours:
            p.contours[(contour.workpiece_id, contour.contour_index)] = contour
            for command in p.decider.on_contour(contour):
                p.commands[(command.workpiece_id, command.stroke_index)] = command
        for item in fields:
            p.fields[(item.workpiece_id, item.stroke_index)] = item
            p.learn(p.keeper.on_fields(item))

    for namespace, name, msg, log_ns in messages:
        p = press(namespace)
        now = log_ns / NS
        if name == topics.IR_IMAGE.name:
            try:
                image = decode_temperature_image(msg.encoding, msg.height, msg.width, msg.step,
                                                 bool(msg.is_bigendian), msg.data, s.raw_scale,
                                                 s.raw_offset)
            except ImageDecodeError:
                p.frames_rejected += 1
                continue
            feed(p, p.estimator.on_frame(Frame(decode.stamp_ns(msg.header.stamp), image),
                                         now), [])
        elif name == topics.PRESS_EVENTS.name:
            event = decode.event_from_msg(msg)
            p.audit.on_event(event)
            contours, fields = p.estimator.on_event(event, now)
            feed(p, contours, fields)
            for command in p.decider.on_event(event):
                p.commands[(command.workpiece_id, command.stroke_index)] = command
            p.learn(p.keeper.on_event(event))
        elif name == topics.GRAIN_CORRECTION.name:  # the risk the controller planned at
            status = decode.correction_from_msg(msg)
            risk = None if status.risk == 0.0 else float(status.risk)
            if risk != p.decider.mpc.settings.risk:
                p.decider.mpc.settings = replace(p.decider.mpc.settings, risk=risk)
                p.keeper.risk = risk
        elif name == topics.PART_MEASUREMENTS.name:
            try:
                p.learn(p.keeper.on_measurement(decode.measurement_from_msg(msg), log_ns))
            except MeasurementError as error:  # refused by the controller too
                p.measurements_refused.append(f"measurement refused: {error}")
        elif name == topics.WAIT_TIME_CMD.name:
            command = decode.command_from_msg(msg)
            if p.audit.on_command(command):
                p.recorded_commands.setdefault((command.workpiece_id, command.stroke_index),
                                               command)
        elif name == topics.SURFACE_TEMPERATURE.name:
            contour = decode.contour_from_msg(msg)
            p.recorded_contours.setdefault((contour.workpiece_id, contour.contour_index), contour)
        elif name == topics.FIELDS.name:
            recorded = decode.fields_from_msg(msg)
            if recorded.source == Source.SOFT_SENSOR:
                p.recorded_fields.setdefault((recorded.workpiece_id, recorded.stroke_index),
                                             recorded)
        feed(p, p.estimator.poll(now), [])
    for p in presses.values():
        feed(p, p.estimator.poll(float("inf")), [])
    diffs = {ns or "/": _diff(p) | {"commands_audit": p.audit.result()}
             for ns, p in presses.items()}
    return {"model_id": predictor.model_id, "presses": diffs,
            "identical": bool(diffs) and all(d["identical"] for d in diffs.values()),
            "applied_as_commanded": bool(diffs) and all(d["commands_audit"]["ok"]
                                                        for d in diffs.values())}


def _diff(p: _Press) -> dict[str, Any]:
    decisions = []
    for key in sorted(set(p.recorded_commands) | set(p.commands)):
        old, new = p.recorded_commands.get(key), p.commands.get(key)
        decisions.append({
            "workpiece_id": key[0], "stroke_index": key[1],
            "recorded": list(old.planned_wait_times_s) if old else None,
            "rerun": list(new.planned_wait_times_s) if new else None,
            "recorded_fallback": old.fallback if old else None,
            "rerun_fallback": new.fallback if new else None,
            "recorded_model_id": old.model_id if old else None,
            "same": bool(old and new and old.planned_wait_times_s == new.planned_wait_times_s
                         and old.fallback == new.fallback),
        })
    contour_diff = [float(np.abs(p.contours[k].temperature_c - c.temperature_c).max())
                    for k, c in p.recorded_contours.items() if k in p.contours]
    field_diff = [float(np.abs(p.fields[k].data - f.data).max())
                  for k, f in p.recorded_fields.items() if k in p.fields]
    missing = (len(p.recorded_contours) - len(contour_diff),
               len(p.recorded_fields) - len(field_diff))
    return {
        "decisions": decisions,
        "contours": {"compared": len(contour_diff), "missing": missing[0],
                     "max_abs_diff_c": max(contour_diff, default=0.0)},
        "fields": {"compared": len(field_diff), "missing": missing[1],
                   "max_abs_diff": max(field_diff, default=0.0)},
        "frames_rejected": p.frames_rejected,
        "measurements": {"applied": p.keeper.correction.measurements,
                         "refused": p.measurements_refused},
        "identical": bool(decisions) and all(d["same"] for d in decisions)
        and not any(missing),
    }
