"""The soft sensor's logic in the graph (the node ``soft_sensor_node`` adapts it to ROS).

At STROKE_START k the press is about to forge; the IR frame taken just before shows s_(k-1).
The estimator picks the newest frame stamped at or before the event (within ``max_frame_age_s``),
extracts the 32-point contour and publishes it; a frame that is missing, too old, or that the
extractor refuses gives an *invalid* contour with the reason (the controller then plans on what
it has, or falls back). At WAIT_END k every input of y_k is known (contours s_(k-3)..s_(k-1),
the strokes' upsetting, wait and transport times), so the network predicts the six fields y_k.

A soft sensor with uncertainty heads (``SoftSensor.estimate``) also gives calibrated bounds
with y_k and predicts the contour s_k the camera will see when wait k ends. When s_k is
extracted (at the next stroke start), its mismatch statistic against that prediction is
computed and compared with the model's threshold; the newest statistic and whether any check
of the part was above its threshold travel with the next fields (``data.Uncertainty``).

Frames and events travel on different topics, so an event may overtake its frame: a contour
request waits until a frame at or just after the event's stamp (within ``max_frame_age_s``)
has arrived, or ``frame_grace_s`` (wall time) has passed, and then uses the best frame it has.

Hostile or broken inputs (``deepforge_ros.graph.guards``): a frame or event stamped
implausibly far from the press clock (the node's clock when the caller passes it, else the
newest press event's stamp) is rejected with the reason and never enters the frame buffer;
frames already buffered that a newer reference shows to be implausible are dropped; the buffer
is kept in stamp order, so no frame can make later ones look "older than the previous one".
An extracted contour that no billet of this process can have (``contour_problem``,
``background_problem``) becomes an invalid contour with the reason, so the controller falls
back instead of planning on it.
"""

from __future__ import annotations

import bisect
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout
from deepforge_ros.graph.cycle import CycleTracker, EventRejectedError
from deepforge_ros.graph.data import Contour, Event, Fields, Frame, Phase, Source, Uncertainty
from deepforge_ros.graph.guards import (
    ContourLimits,
    StampLimits,
    background_problem,
    contour_problem,
    stamp_problem,
)
from deepforge_ros.ir import ContourExtractionError, ContourExtractionSettings, extract_contour
from deepforge_ros.model.inference import decision_inputs
from deepforge_ros.model.uncertainty import consistency

NS = 1_000_000_000


class Predictor(Protocol):
    """What the estimator needs of a soft sensor (``deepforge_ros.model.SoftSensor``)."""

    @property
    def model_id(self) -> str:
        """The model's id, recorded with every state estimate."""
        ...

    def predict(self, contours_c: npt.ArrayLike, strategy_rows: npt.ArrayLike
                ) -> npt.NDArray[np.float32]:
        """Predict (B, 6, 21, 11) states from (B, 3, 32) contours (C) and (B, 3, 3) rows (s)."""
        ...


@dataclass(frozen=True)
class EstimatorSettings:
    """Timing rules of the soft sensor (node parameters of the same names)."""

    max_frame_age_s: float = 1.0  # sim time between the frame and the stroke-start event
    frame_grace_s: float = 0.5  # wall time a stroke start waits for its frame to arrive
    frame_buffer: int = 16  # frames kept (a streaming camera sends many per stroke)
    stamps: StampLimits = field(default_factory=StampLimits)
    plausibility: ContourLimits = field(default_factory=ContourLimits)


def trained_contour_range(predictor: object) -> tuple[float, float] | None:
    """(lowest, highest) contour value (C) the predictor's model was trained on.

    It is read from the checkpoint's normalization; None when the predictor has none.
    """
    norm = getattr(predictor, "normalization", None)
    lo, hi = getattr(norm, "contour_lo", None), getattr(norm, "contour_hi", None)
    if lo is None or hi is None:
        return None
    return float(np.min(lo)), float(np.max(hi))


@dataclass(frozen=True)
class ContourCheck:
    """One mismatch check: contour s_k measured against the sensor's prediction of it."""

    contour_index: int
    statistic: float
    threshold: float

    @property
    def alarm(self) -> bool:
        """Whether the statistic is above the threshold (NaN thresholds never alarm)."""
        return bool(self.statistic > self.threshold)


@dataclass
class _Request:
    event: Event
    deadline: float  # wall clock (time.monotonic)


class Estimator:
    """Frames + press events in, contours and predicted fields out."""

    def __init__(self, predictor: Predictor, extraction: ContourExtractionSettings | None = None,
                 settings: EstimatorSettings | None = None) -> None:
        self.predictor = predictor
        self.extraction = extraction or ContourExtractionSettings()
        self.settings = settings or EstimatorSettings()
        self.tracker = CycleTracker()
        self.frames: list[Frame] = []  # in stamp order, at most settings.frame_buffer
        self.contours: dict[str, dict[int, Contour]] = {}
        self.pending: list[_Request] = []
        self.warnings: list[str] = []  # what the node logs and reports (drained by it)
        self.counts: Counter[str] = Counter()  # inputs refused, by reason
        self.last_event_ns: int | None = None  # stamp of the newest accepted press event
        self._trained = trained_contour_range(predictor)
        self.uncertain = bool(getattr(predictor, "has_uncertainty", False))
        # The predicted next contour (C, its scale in K) per workpiece and contour index, and
        # the checks of the measured ones against them.
        self.expected: dict[str, dict[int, tuple[npt.NDArray[np.float32],
                                                 npt.NDArray[np.float32]]]] = {}
        self.checks: dict[str, dict[int, ContourCheck]] = {}
        self.last_check: ContourCheck | None = None

    @property
    def plausibility(self) -> ContourLimits:
        """The contour limits in force (the model's training range filled in)."""
        limits = self.settings.plausibility
        if limits.trained_range_c is None and self._trained is not None:
            limits = replace(limits, trained_range_c=self._trained)
        return limits

    # ------------------------------------------------------------------ inputs
    def _reference(self, clock_ns: int | None) -> tuple[int | None, str]:
        if clock_ns:  # 0: a sim clock that has not ticked yet
            return clock_ns, "this node's clock"
        return self.last_event_ns, "the press's newest event"

    def _purge(self, clock_ns: int | None) -> None:
        """Drop buffered frames that the current reference shows to be implausible.

        Such a frame came before there was any reference.
        """
        reference, name = self._reference(clock_ns)
        if reference is None:
            return
        keep = []
        for frame in self.frames:
            problem = stamp_problem(frame.stamp_ns, reference, self.settings.stamps, name)
            if problem is None:
                keep.append(frame)
            else:
                self.counts["frames_rejected_stamp"] += 1
                self.warnings.append(f"buffered frame dropped: {problem}")
        self.frames = keep

    def on_frame(self, frame: Frame, now: float | None = None, clock_ns: int | None = None
                 ) -> list[Contour]:
        """Keep a frame in stamp order; resolve waiting requests.

        Args:
            frame: the decoded frame.
            now: wall time (``time.monotonic``) for the grace periods; None = now.
            clock_ns: the node's clock (the press clock: sim time in simulation) when the
                frame arrived; None or 0 = unknown (the newest event's stamp is used).

        Returns:
            The contours that became computable.
        """
        reference, name = self._reference(clock_ns)
        problem = stamp_problem(frame.stamp_ns, reference, self.settings.stamps, name)
        if problem is not None:
            self.counts["frames_rejected_stamp"] += 1
            self.warnings.append(f"frame rejected: {problem}")
            return self.poll(now)
        self._purge(clock_ns)
        stamps = [f.stamp_ns for f in self.frames]
        self.frames.insert(bisect.bisect_right(stamps, frame.stamp_ns), frame)
        del self.frames[: max(0, len(self.frames) - self.settings.frame_buffer)]
        return self.poll(now)

    def on_event(self, event: Event, now: float | None = None, clock_ns: int | None = None
                 ) -> tuple[list[Contour], list[Fields]]:
        """Apply a press event; returns what became computable.

        Args:
            event: the press event.
            now: wall time (``time.monotonic``) for the grace periods; None = now.
            clock_ns: the node's clock when the event arrived; None or 0 = unknown (then the
                event's stamp is not checked).
        """
        if clock_ns:
            problem = stamp_problem(event.stamp_ns, clock_ns, self.settings.stamps,
                                    "this node's clock")
            if problem is not None:
                self.counts["events_rejected_stamp"] += 1
                self.warnings.append(f"event ignored: {event.workpiece_id} "
                                     f"{event.phase.name} {event.stroke_index} {problem}")
                return [], []
        try:
            cycle = self.tracker.on_event(event)
        except EventRejectedError as error:
            self.warnings.append(f"event ignored: {error}")
            return [], []
        self.last_event_ns = event.stamp_ns
        self._purge(clock_ns)
        for store in (self.contours, self.expected, self.checks):
            for workpiece in [w for w in store if w not in self.tracker.cycles]:
                del store[workpiece]  # the tracker let it go (bounded memory)
        now = time.monotonic() if now is None else now
        fields: list[Fields] = []
        if event.phase == Phase.STROKE_START:
            self.pending.append(_Request(event, now + self.settings.frame_grace_s))
        elif event.phase == Phase.WAIT_END:
            predicted = self._predict(event, cycle.strategy_rows())
            if predicted is not None:
                fields.append(predicted)
        return self.poll(now), fields

    def poll(self, now: float | None = None) -> list[Contour]:
        """Contours whose frame has arrived or whose grace period is over."""
        now = time.monotonic() if now is None else now
        done: list[Contour] = []
        for request in list(self.pending):
            if self._superseded(request.event):
                self.pending.remove(request)  # history (a restart): the press has moved on
                continue
            # the camera has delivered past the stroke start (a frame far after it is no
            # evidence: it may be an outlier)
            start = request.event.stamp_ns
            window = start + int(max(self.settings.max_frame_age_s, 0.0) * NS)
            arrived = any(start <= f.stamp_ns <= window for f in self.frames)
            if arrived or now >= request.deadline:
                self.pending.remove(request)
                done.append(self._contour(request.event))
        return done

    # ------------------------------------------------------------------ work
    def _superseded(self, event: Event) -> bool:
        """Whether a stroke start's contour can no longer serve a decision.

        Its cycle has ended or its wait is over (events replayed from a publisher's history
        after a restart).
        """
        cycle = self.tracker.get(event.workpiece_id)
        if cycle is None or cycle.finished or cycle.aborted:
            return True
        k, phase = cycle.last
        return (k, int(phase)) >= (event.stroke_index, int(Phase.WAIT_END))

    def _contour(self, event: Event) -> Contour:
        index = event.stroke_index - 1
        max_age_ns = int(self.settings.max_frame_age_s * NS)
        usable = [f for f in self.frames if event.stamp_ns - max_age_ns <= f.stamp_ns
                  <= event.stamp_ns]
        if not usable:
            before = [f for f in self.frames if f.stamp_ns <= event.stamp_ns]
            newest = before[-1] if before else (self.frames[-1] if self.frames else None)
            reason = ("no IR frame received" if newest is None else
                      f"newest frame is {(event.stamp_ns - newest.stamp_ns) / NS:.2f} s old "
                      f"(max {self.settings.max_frame_age_s} s)"
                      if newest.stamp_ns < event.stamp_ns else
                      "only frames taken after the stroke started")
            contour = self._invalid(event, index, reason, 0.0 if newest is None else
                                    (event.stamp_ns - newest.stamp_ns) / NS)
        else:
            frame = usable[-1]
            age = (event.stamp_ns - frame.stamp_ns) / NS
            try:
                values, quality = extract_contour(frame.temperature_c, self.extraction)
            except ContourExtractionError as error:
                contour = self._invalid(event, index, f"extraction failed: {error}", age,
                                        frame.stamp_ns)
            else:
                cycle = self.tracker.get(event.workpiece_id)
                limits = self.plausibility
                problem = contour_problem(
                    values, limits, cycle.nominal_oven_temperature_c if cycle else None
                ) or background_problem(frame.temperature_c, limits)
                if problem is not None:
                    self.counts["contours_implausible"] += 1
                    contour = self._invalid(event, index, f"implausible contour: {problem}",
                                            age, frame.stamp_ns)
                else:
                    contour = Contour(frame.stamp_ns, event.workpiece_id, index,
                                      values.astype(np.float32), True,
                                      quality.message if not quality.ok else "", age)
        self.contours.setdefault(event.workpiece_id, {})[index] = contour
        if not contour.valid:
            self.warnings.append(f"{event.workpiece_id} s{index}: {contour.detail}")
        else:
            self._check(contour)
        return contour

    def _check(self, contour: Contour) -> None:
        """Check a measured contour against the sensor's prediction of it, if there is one."""
        expected = self.expected.get(contour.workpiece_id, {}).get(contour.contour_index)
        if expected is None:
            return
        predicted, scale = expected
        statistic = float(consistency(contour.temperature_c, predicted, scale))
        threshold = float(self.predictor.alarm_threshold(contour.contour_index))  # type: ignore[attr-defined]
        check = ContourCheck(contour.contour_index, statistic, threshold)
        self.checks.setdefault(contour.workpiece_id, {})[contour.contour_index] = check
        self.last_check = check
        if check.alarm:
            self.counts["mismatch_alarms"] += 1
            self.warnings.append(
                f"{contour.workpiece_id} s{contour.contour_index}: mismatch alarm, contour "
                f"consistency {statistic:.2f} above {threshold:.2f}: this press does not behave "
                "as the presses the soft sensor was trained on")

    def _invalid(self, event: Event, index: int, reason: str, age: float,
                 stamp_ns: int | None = None) -> Contour:
        return Contour(event.stamp_ns if stamp_ns is None else stamp_ns, event.workpiece_id,
                       index, np.zeros(layout.N_CONTOUR, dtype=np.float32), False, reason, age)

    def _predict(self, event: Event, rows: npt.NDArray[np.float32]) -> Fields | None:
        k = event.stroke_index
        known = self.contours.get(event.workpiece_id, {})
        contours = [known[i].temperature_c if i in known and known[i].valid else None
                    for i in range(k)]
        if contours[k - 1] is None:
            self.warnings.append(f"{event.workpiece_id} y{k}: not predicted, the latest "
                                 f"contour s{k - 1} is missing")
            return None
        clock = time.perf_counter()
        uncertainty = None
        try:
            c, r = decision_inputs(k, contours, rows)
            if self.uncertain:
                estimate = self.predictor.estimate(c[None], r[None])  # type: ignore[attr-defined]
                state = estimate.states[0]
                uncertainty = self._uncertainty(event.workpiece_id, k, estimate)
            else:
                state = np.asarray(self.predictor.predict(c[None], r[None]))[0]
        except ValueError as error:
            self.warnings.append(f"{event.workpiece_id} y{k}: not predicted: {error}")
            return None
        elapsed_ms = (time.perf_counter() - clock) * 1000.0
        return Fields(event.stamp_ns, event.workpiece_id, k, Source.SOFT_SENSOR,
                      self.predictor.model_id, state.astype(np.float32), elapsed_ms,
                      uncertainty)

    def _uncertainty(self, workpiece: str, k: int, estimate: Any) -> Uncertainty | None:
        """Keep the predicted s_k for its check; the bounds and the part's checks so far."""
        self.expected.setdefault(workpiece, {})[k] = (estimate.next_contour_c[0],
                                                      estimate.contour_scale_k[0])
        if estimate.bounds is None:
            return None
        checks = self.checks.get(workpiece, {})
        newest = checks[max(checks)] if checks else None
        return Uncertainty(
            float(estimate.bounds.level), estimate.bounds.half_width[0],
            float(estimate.bounds.grain_a_upper_um[0]),
            newest.statistic if newest else float("nan"),
            newest.threshold if newest else float("nan"),
            any(c.alarm for c in checks.values()))

    def drain_warnings(self) -> list[str]:
        """Return the warnings collected since the last call and forget them."""
        out, self.warnings = self.warnings, []
        return out
