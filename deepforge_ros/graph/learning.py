"""Learning from measured parts in the graph: the controller's side and the simulated lab.

``CorrectionKeeper`` is what ``mpc_node`` does with the run-to-run correction
(``deepforge_ros.control.correction``): it keeps the soft sensor's final prediction y3 of every
part with the part's last wait wt_3 (its ``WAIT_END 3`` event: the wait the correction's
model is linear in), applies the measurements that arrive (``quality/part_measurements``),
saves the state file after every change and says what to publish
(``deepforge/grain_correction``), log and diagnose. A refused measurement changes nothing; a
failed save (a full disk) leaves the old file whole and the controller goes on with the state
in memory.

The y3 and the press's ``WAIT_END 3`` travel on different topics: the prediction is recorded
when both are there. Measurements travel on their own topic too, so one may overtake the
prediction of its part (a lab without delay): a measurement of a part whose y1 or y2 has
arrived but that is not recorded yet is held until it is. At most ``HELD_MAX`` are held; one
more refuses the oldest. Nothing else drops a held measurement: another part's fields (which
anyone on the domain can publish) do not, so forged fields cannot suppress a signed
measurement. A measurement the publisher's history delivers again (the controller
restarted) is recognized and ignored.

Conflicts: a part has one final prediction and one last wait. A second y3 or ``WAIT_END 3`` of a
part that differs from the first (another publisher on ``deepforge/fields`` or
``press/events``: neither topic is authenticated) makes the part a conflict: its prediction is
forgotten, its measurement will be refused, and the warning says so. A forged prediction can
then only keep a part from being learned from, loudly, never move the correction: published
after the genuine one it is a conflict, published before it the genuine one makes it one. If
the part was learned from in between (its measurement came before the genuine y3), its update
is taken back, exactly when nothing changed the correction since, and a warning says when it
cannot be. A verified measurement refused for a conflict is refused again when replayed.
Workpiece ids longer than ``ID_MAX_CHARS`` on fields and events are ignored.

Signed measurements (SECURITY.md): a keeper given a ``MeasurementVerifier`` applies only
measurements signed by one of its lab keys and unchanged since; any other is refused with the
reason and changes nothing. Without one, every valid measurement is applied (and the status
says so).

``SimulatedLab`` is the metallography of ``plant_node``: every N-th finished part is measured
on the plant's true final grain-size field, at every node of field A, and released when D more
parts have finished (the lab's delay), or at the end of the run; with a ``MeasurementSigner``
it signs what it releases.

Plain Python: no rclpy.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout
from deepforge_ros.control.correction import (
    ID_MAX_CHARS,
    MEASURED_KEPT,
    GrainCorrection,
    Measurement,
    MeasurementError,
    Update,
    all_nodes,
    measurement_of,
)
from deepforge_ros.graph.auth import MeasurementSigner, MeasurementVerifier
from deepforge_ros.graph.data import CorrectionStatus, Event, Fields, Phase, Source
from deepforge_ros.spec import PartSpec

HELD_MAX = 8  # measurements waiting for their part's y3 (a lab faster than the soft sensor)
CONFLICTS_KEPT = 200  # parts with conflicting predictions or last waits (their measurement
# is refused while they are remembered; after that, no prediction of them is kept either)
REFUSAL_MAX_CHARS = 300  # the last refusal as /diagnostics repeats it
IN_PROGRESS_KEPT = 8  # parts whose y1/y2 arrived, y3 not yet
LEARNED_KEPT = 64  # parts learned from: the y3 and last wait their measurement was compared with
STATE_DIR = "deepforge"  # below $ROS_HOME
# What a measurement's update changes in the correction (and an undo sets back).
_UNDONE = ("coef_um", "precision", "nu", "scale2_um2", "measurements", "measured", "log")
DEFAULT_LAB_METHOD = "simulated metallography (FE plant, all field-A nodes)"


def press_id_of(namespace: str) -> str:
    """The press a node's namespace stands for: ``/press1`` -> ``press1``; the root: ``press``.

    The plant names its workpieces and frames the same way.
    """
    return namespace.strip("/").replace("/", "-") or "press"


def default_correction_file(press_id: str, env: Mapping[str, str] | None = None) -> Path:
    """``$ROS_HOME/deepforge/grain_correction_<press_id>.json`` (ROS_HOME default ``~/.ros``)."""
    env = os.environ if env is None else env
    home = env.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return Path(home) / STATE_DIR / f"grain_correction_{press_id}.json"


@dataclass
class Outcome:
    """What one input did: whether the correction changed, and what to log.

    Attributes:
        changed: the correction changed (publish it).
        info: lines to log as information.
        warnings: lines to log as warnings and to diagnose as WARN.
    """

    changed: bool = False
    info: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def merge(self, other: Outcome) -> Outcome:
        """This outcome with ``other``'s lines appended (changed if either changed)."""
        self.changed = self.changed or other.changed
        self.info += other.info
        self.warnings += other.warnings
        return self


class CorrectionKeeper:
    """The correction of one press as the controller node keeps it (module docstring).

    Args:
        correction: the press's correction (the object the MPC plans with).
        path: its state file; None: kept in memory only (an offline re-run).
        spec: the part spec (field A).
        risk: the controller's risk (``MPCSettings.risk``); None: the fixed margin.
        fixed_margin_um: the margin planned with when ``risk`` is None.
        verifier: the lab keys a measurement must be signed with; None: unsigned measurements
            are applied.
    """

    def __init__(self, correction: GrainCorrection, path: Path | str | None, spec: PartSpec,
                 risk: float | None, fixed_margin_um: float,
                 verifier: MeasurementVerifier | None = None) -> None:
        self.correction = correction
        self.verifier = verifier
        self.path = None if path is None else Path(path)
        self.spec = spec
        self.risk = risk
        self.fixed_margin_um = fixed_margin_um
        self.in_progress: dict[str, None] = {}  # ordered set
        self.last_waits: dict[str, float] = {}  # applied wt_3 of recent parts
        self.final: dict[str, npt.NDArray[np.float64]] = {}  # y3 waiting for WAIT_END 3
        self.held: dict[str, tuple[Measurement, int | None]] = {}
        self.conflicts: dict[str, str] = {}  # part -> why it is not learned from
        # part -> (y3 grain field, last wait) its measurement was compared with
        self.learned_from: dict[str, tuple[npt.NDArray[np.float64], float]] = {}
        self.undo: tuple[str, dict[str, Any]] | None = None  # the latest update's part, before
        # parts whose verified measurement was refused for a conflict (only the lab fills it)
        self.refused_parts: dict[str, None] = {}
        self.last_update: Update | None = correction.log[-1] if correction.log else None
        self.start_problem = ""  # the state file was refused at start
        self.save_problem = ""  # the latest save failed
        self.last_refused = ""
        self.detail = ""

    @classmethod
    def open(cls, path: Path | str, press_id: str, spec: PartSpec, risk: float | None,
             fixed_margin_um: float, verifier: MeasurementVerifier | None = None
             ) -> tuple[CorrectionKeeper, str]:
        """Load the press's state file (``GrainCorrection.open``: never raises).

        Returns:
            The keeper and the note of ``GrainCorrection.open`` ("" when the file was read);
            ``start_problem`` holds it when the file existed and was refused.
        """
        path = Path(path)
        existed = path.exists()
        correction, note = GrainCorrection.open(path, press_id)
        keeper = cls(correction, path, spec, risk, fixed_margin_um, verifier)
        if existed and note:
            keeper.start_problem = note
        keeper.detail = note or f"loaded {path}: {correction.describe()}"
        return keeper, note

    # ------------------------------------------------------------------ inputs
    def on_event(self, event: Event) -> Outcome:
        """A press event: ``WAIT_END 3`` gives the part's last wait as applied."""
        if event.phase != Phase.WAIT_END or event.stroke_index != layout.N_STROKES:
            return Outcome()
        workpiece, wait = event.workpiece_id, float(event.wait_time_s)
        if workpiece in self.conflicts or len(workpiece) > ID_MAX_CHARS:
            return Outcome()
        kept = self.correction.predictions.get(workpiece)
        learned = self.learned_from.get(workpiece)
        first = self.last_waits.get(workpiece, kept[-1] if kept else (
            learned[1] if learned else None))
        if first is not None or workpiece in self.correction.measured:
            if first is not None and first != wait:
                return self._conflict(workpiece, f"a second WAIT_END 3 says {wait:g} s, the "
                                      f"first {first:g} s")
            return Outcome()  # delivered again, or a part learned from already
        self.last_waits[workpiece] = wait
        while len(self.last_waits) > IN_PROGRESS_KEPT:
            del self.last_waits[next(iter(self.last_waits))]
        return self._record(event.workpiece_id)

    def on_fields(self, fields: Fields) -> Outcome:
        """The soft sensor's fields: its y3 of a part is kept for the part's measurement.

        Fields of the ground truth are ignored; y1 and y2 mark the part as in progress (a
        measurement of it is held for its y3, not refused).
        """
        if fields.source != Source.SOFT_SENSOR:
            return Outcome()
        workpiece = fields.workpiece_id
        if len(workpiece) > ID_MAX_CHARS:
            return Outcome(warnings=[f"fields ignored: a workpiece id of {len(workpiece)} "
                                     f"characters (at most {ID_MAX_CHARS}): "
                                     f"{workpiece[:40]!r}..."])
        if fields.stroke_index < layout.N_STROKES:
            self._in_progress(workpiece)
            return Outcome()
        grain = np.asarray(fields.data[layout.GRAIN_SIZE], dtype=np.float64)
        if workpiece in self.conflicts:
            return Outcome()
        kept = self.correction.predictions.get(workpiece)
        learned = self.learned_from.get(workpiece)
        first = (np.asarray(kept[:-1]).reshape(layout.N_ROWS, layout.N_COLS) if kept else
                 self.final.get(workpiece, learned[0] if learned else None))
        if first is not None or workpiece in self.correction.measured:
            if first is not None and not np.array_equal(first, grain):
                change = float(np.abs(grain - first).max())
                return self._conflict(workpiece, f"a second final prediction differs from the "
                                      f"first by up to {change:.3g} um")
            return Outcome()  # delivered again, or a part learned from already
        self._in_progress(workpiece)
        self.final[workpiece] = grain
        while len(self.final) > IN_PROGRESS_KEPT:
            del self.final[next(iter(self.final))]
        return self._record(workpiece)

    def _in_progress(self, workpiece: str) -> None:
        """Mark a part as forged now: a measurement of it waits for its prediction."""
        self.in_progress.pop(workpiece, None)
        self.in_progress[workpiece] = None
        while len(self.in_progress) > IN_PROGRESS_KEPT:
            del self.in_progress[next(iter(self.in_progress))]

    def _conflict(self, workpiece: str, why: str) -> Outcome:
        """Two different predictions or last waits of one part: it is not learned from."""
        self.final.pop(workpiece, None)
        self.last_waits.pop(workpiece, None)
        self.in_progress.pop(workpiece, None)
        forgotten = self.correction.predictions.pop(workpiece, None) is not None
        self.conflicts[workpiece] = why
        while len(self.conflicts) > CONFLICTS_KEPT:
            del self.conflicts[next(iter(self.conflicts))]
        outcome = Outcome(warnings=[f"{workpiece}: {why}: the part is not learned from (another "
                                    "publisher on deepforge/fields or press/events?)"])
        held = self.held.pop(workpiece, None)
        if held is not None:
            outcome.merge(self._refused(f"{workpiece}: {why}"))
        if self.learned_from.pop(workpiece, None) is not None:
            outcome.merge(self._undo_update(workpiece))
            forgotten = True
        return outcome.merge(self.save()) if forgotten else outcome

    def _undo_update(self, workpiece: str) -> Outcome:
        """A part learned from turned out a conflict: take its update back if it is the latest.

        Exact while nothing changed the correction since (no other part recorded or measured);
        otherwise the update stays and the warning says so.
        """
        c = self.correction
        if self.undo is not None and self.undo[0] == workpiece and all(
                getattr(c, name) == value for name, value in self.undo[1]["after"].items()):
            for name, value in self.undo[1]["before"].items():
                setattr(c, name, value)
            self.undo = None
            self.last_update = c.log[-1] if c.log else None
            self.detail = f"{workpiece}: its measurement's update is undone (a conflict)"
            return Outcome(changed=True, warnings=[
                f"{workpiece}: the part was learned from already: its measurement's update "
                f"is undone; {c.describe()}"])
        return Outcome(warnings=[
            f"{workpiece}: the part was learned from already and later parts changed the "
            "correction since: its update cannot be undone; check the correction (its state "
            f"file, {self.path}) against the lab's results"])

    def _record(self, workpiece: str) -> Outcome:
        """Record a part's prediction once its y3 and its applied last wait are known."""
        if workpiece not in self.final or workpiece not in self.last_waits:
            return Outcome()
        grain = self.final.pop(workpiece)
        self.in_progress.pop(workpiece, None)
        last_wait = self.last_waits[workpiece]
        try:
            self.correction.record_prediction(workpiece, grain, last_wait)
        except ValueError as error:
            return Outcome(warnings=[f"prediction of {workpiece} not kept: {error}"])
        self.detail = (f"{workpiece}: final prediction kept for its measurement (last wait "
                       f"{last_wait:g} s)")
        outcome = Outcome(changed=True)
        held = self.held.pop(workpiece, None)
        if held is not None:
            outcome.merge(self._apply(*held))
        return outcome.merge(self.save())

    def on_measurement(self, measurement: Measurement,
                       received_at_ns: int | None = None) -> Outcome:
        """A measured part: applied to the correction, held for its prediction, or refused.

        A refused one (invalid, not signed by a trusted lab key when the keeper has a
        verifier, unknown part, no node in field A, another press's, a second measurement of
        a part) changes nothing and gives a one-line warning.
        """
        try:
            m = measurement.validated()
        except MeasurementError as error:
            return self._refused(str(error))
        workpiece = m.workpiece_id
        if self.verifier is not None:
            reason = self.verifier.verify(m)
            if reason is not None:
                return self._refused(f"{workpiece}: {reason}")
        if workpiece in self.conflicts or workpiece in self.refused_parts:
            if self.verifier is not None:  # a genuine one: its replays are refused for good
                self.refused_parts.pop(workpiece, None)
                self.refused_parts[workpiece] = None
                while len(self.refused_parts) > MEASURED_KEPT:
                    del self.refused_parts[next(iter(self.refused_parts))]
            why = self.conflicts.get(workpiece, "its measurement was refused before")
            return self._refused(f"{workpiece}: {why}; the part is not learned from")
        if self._redelivered(m):
            return Outcome(info=[f"{workpiece}: measurement applied already (delivered again), "
                                 "ignored"])
        if (workpiece not in self.correction.predictions and workpiece in self.in_progress
                and workpiece not in self.correction.measured):
            outcome = Outcome(info=[f"{workpiece}: measurement held until the soft sensor's "
                                    "final prediction of the part arrives"])
            self.held.pop(workpiece, None)
            self.held[workpiece] = (m, received_at_ns)
            while len(self.held) > HELD_MAX:
                oldest = next(iter(self.held))
                del self.held[oldest]
                outcome.merge(self._refused(f"{oldest}: no final prediction of this part "
                                            "arrived while its measurement was held"))
            return outcome
        return self._apply(m, received_at_ns)

    def _apply(self, m: Measurement, received_at_ns: int | None) -> Outcome:
        c = self.correction
        kept = c.predictions.get(m.workpiece_id)
        before = {name: copy.deepcopy(getattr(c, name)) for name in _UNDONE}
        try:
            update = c.apply(m, self.spec, received_at_ns)
        except MeasurementError as error:
            return self._refused(str(error))
        if kept is not None:  # what it was compared with, for a conflict that comes later
            self.learned_from[m.workpiece_id] = (
                np.asarray(kept[:-1]).reshape(layout.N_ROWS, layout.N_COLS), kept[-1])
            while len(self.learned_from) > LEARNED_KEPT:
                del self.learned_from[next(iter(self.learned_from))]
            self.undo = (m.workpiece_id, {"before": before, "after": {
                name: copy.deepcopy(getattr(c, name)) for name in _UNDONE}})
        self.last_update = update
        self.detail = (f"{update.workpiece_id}: measured max {update.measured_max_um:.2f} um vs "
                       f"predicted {update.predicted_max_um:.2f} um over {update.nodes} node(s) "
                       f"of A (residual {update.residual_um:+.2f} um)")
        outcome = Outcome(changed=True, info=[f"measurement applied: {self.detail}; "
                                              f"{self.correction.describe()}"])
        return outcome.merge(self.save())

    def _refused(self, reason: str) -> Outcome:
        self.last_refused = (reason if len(reason) <= REFUSAL_MAX_CHARS
                             else reason[:REFUSAL_MAX_CHARS] + "...")
        return Outcome(warnings=[f"measurement refused: {self.last_refused}"])

    def _redelivered(self, m: Measurement) -> bool:
        """An applied measurement delivered again (same part, method and largest value in A)."""
        if m.workpiece_id not in self.correction.measured:
            return False
        mask = self.spec.mask
        inside = [v for r, c, v in zip(m.rows, m.cols, m.grain_size_um, strict=True)
                  if mask[r, c]]
        if not inside:
            return False
        top = max(inside)
        return any(u.workpiece_id == m.workpiece_id and u.measured_max_um == top
                   and u.method == m.method for u in self.correction.log)

    # ------------------------------------------------------------------ state
    def save(self) -> Outcome:
        """Write the state file; a failure is a warning, and the state in memory goes on."""
        if self.path is None:
            return Outcome()
        try:
            self.correction.save(self.path)
        except OSError as error:
            self.save_problem = (f"correction not saved to {self.path}: "
                                 f"{error.strerror or error}; going on with the state in memory")
            return Outcome(warnings=[self.save_problem])
        outcome = Outcome()
        if self.save_problem:
            outcome.info.append(f"correction saved to {self.path} again")
        self.save_problem = ""
        self.start_problem = ""
        return outcome

    @property
    def problem(self) -> str:
        """What is wrong with the state file now ("" = nothing)."""
        return self.save_problem or self.start_problem

    def margin_um(self) -> float:
        """The margin below the limit the controller plans with (no mismatch alarm).

        With a risk, for a part with the correction's reference last wait
        (``control.correction.W_REF_S``; the margin of a plan depends on its last wait).
        """
        if self.risk is None:
            return self.fixed_margin_um
        return self.correction.margin_um(self.risk)

    def status(self, stamp_ns: int) -> CorrectionStatus:
        """The correction as ``deepforge/grain_correction`` carries it."""
        c = self.correction
        last = self.last_update
        held = (f"{len(self.held)} measurement(s) held for their part's final prediction: "
                + ", ".join(self.held) if self.held else "")
        detail = "; ".join(p for p in (self.detail, held, self.problem) if p)
        return CorrectionStatus(stamp_ns, c.press_id, float(c.mean_um), float(c.slope_um),
                                float(c.spread_um),
                                0.0 if self.risk is None else float(self.risk),
                                float(self.margin_um()), int(c.measurements),
                                last.workpiece_id if last else "",
                                float(last.residual_um) if last else math.nan, detail)

    def values(self) -> dict[str, Any]:
        """The correction as /diagnostics key-values."""
        c = self.correction
        return {"correction_bias_um": f"{c.mean_um:.3f}",
                "correction_slope_um": f"{c.slope_um:.3f}",
                "correction_spread_um": f"{c.spread_um:.3f}",
                "correction_measurements": c.measurements,
                "correction_margin_um": f"{self.margin_um():.3f}",
                "correction_parts_recorded": c.parts_recorded,
                "correction_file": "" if self.path is None else str(self.path),
                "correction_last_refused": self.last_refused,
                "correction_measurements_held": len(self.held),
                "measurement_keys": self.trusted_labs()}

    def trusted_labs(self) -> str:
        """The lab key ids a measurement must be signed with, or that none is required."""
        if self.verifier is None:
            return "none: unsigned measurements are applied"
        return ", ".join(sorted(self.verifier.keys)) or "none trusted: every measurement refused"


class SimulatedLab:
    """The simulated metallography of the press (module docstring).

    Args:
        every_n: measure parts N, 2N, ... (0: no lab).
        delay_parts: a part's measurement is released when this many more parts are done.
        method: the method the measurements name.
        spec: the part spec (field A: the nodes measured).
        press_id: the press the parts were forged on.
        signer: signs the measurements it releases (None: unsigned).
    """

    def __init__(self, every_n: int, delay_parts: int, method: str, spec: PartSpec,
                 press_id: str = "", signer: MeasurementSigner | None = None) -> None:
        if every_n < 0 or delay_parts < 0:
            raise ValueError(f"lab every_n {every_n} and delay_parts {delay_parts} must be >= 0")
        self.every_n = int(every_n)
        self.delay_parts = int(delay_parts)
        self.method = method
        self.nodes = all_nodes(spec)
        self.press_id = press_id
        self.signer = signer
        self.finished = 0
        self.pending: list[tuple[int, Measurement]] = []

    @property
    def enabled(self) -> bool:
        """Whether any part is measured."""
        return self.every_n > 0

    def part_finished(self, workpiece_id: str, true_grain_um: npt.ArrayLike,
                      now_ns: int = 0) -> list[Measurement]:
        """A part is done (its true final (21, 11) grain size); the measurements now due."""
        self.finished += 1
        if self.enabled and self.finished % self.every_n == 0:
            grain = np.asarray(true_grain_um, dtype=np.float64)
            self.pending.append((self.finished, measurement_of(
                workpiece_id, grain, self.nodes, self.method, 0, self.press_id)))
        due = [m for n, m in self.pending if n + self.delay_parts <= self.finished]
        self.pending = [(n, m) for n, m in self.pending if n + self.delay_parts > self.finished]
        return self._release(due, now_ns)

    def flush(self, now_ns: int = 0) -> list[Measurement]:
        """The end of the run: every measurement not released yet."""
        due, self.pending = [m for _, m in self.pending], []
        return self._release(due, now_ns)

    def _release(self, due: list[Measurement], now_ns: int) -> list[Measurement]:
        """Stamp ``due`` with the release time, signed when the lab has a key."""
        stamped = [replace(m, measured_at_ns=now_ns) for m in due]
        return stamped if self.signer is None else [self.signer.sign(m) for m in stamped]
