"""The soft sensor's logic in the graph (the node ``soft_sensor_node`` adapts it to ROS).

At STROKE_START k the press is about to forge; the IR frame taken just before shows s_(k-1).
The estimator picks the newest frame stamped at or before the event (within ``max_frame_age_s``),
extracts the 32-point contour and publishes it; a frame that is missing, too old, or that the
extractor refuses gives an *invalid* contour with the reason (the controller then plans on what
it has, or falls back). At WAIT_END k every input of y_k is known (contours s_(k-3)..s_(k-1),
the strokes' upsetting, wait and transport times), so the network predicts the six fields y_k.

Frames and events travel on different topics, so an event may overtake its frame: a contour
request waits until a frame at or after the event's stamp has arrived, or ``frame_grace_s``
(wall time) has passed, and then uses the best frame it has.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout
from deepforge_ros.graph.cycle import CycleTracker, EventRejectedError
from deepforge_ros.graph.data import Contour, Event, Fields, Frame, Phase, Source
from deepforge_ros.ir import ContourExtractionError, ContourExtractionSettings, extract_contour
from deepforge_ros.model.inference import decision_inputs

NS = 1_000_000_000


class Predictor(Protocol):
    @property
    def model_id(self) -> str: ...

    def predict(self, contours_c: npt.ArrayLike, strategy_rows: npt.ArrayLike
                ) -> npt.NDArray[np.float32]: ...


@dataclass(frozen=True)
class EstimatorSettings:
    """Timing rules of the soft sensor (node parameters of the same names)."""

    max_frame_age_s: float = 1.0  # sim time between the frame and the stroke-start event
    frame_grace_s: float = 0.5  # wall time a stroke start waits for its frame to arrive
    frame_buffer: int = 16  # frames kept (a streaming camera sends many per stroke)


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
        self.frames: deque[Frame] = deque(maxlen=self.settings.frame_buffer)
        self.contours: dict[str, dict[int, Contour]] = {}
        self.pending: list[_Request] = []
        self.warnings: list[str] = []  # what the node logs and reports (drained by it)

    # ------------------------------------------------------------------ inputs
    def on_frame(self, frame: Frame, now: float | None = None) -> list[Contour]:
        """Keep a frame (out-of-order frames are refused); resolve waiting requests."""
        if self.frames and frame.stamp_ns < self.frames[-1].stamp_ns:
            self.warnings.append(f"frame stamped {frame.stamp_ns} is older than the previous "
                                 "one: dropped")
            return []
        self.frames.append(frame)
        return self.poll(now)

    def on_event(self, event: Event, now: float | None = None
                 ) -> tuple[list[Contour], list[Fields]]:
        """Apply a press event; returns what became computable."""
        try:
            cycle = self.tracker.on_event(event)
        except EventRejectedError as error:
            self.warnings.append(f"event ignored: {error}")
            return [], []
        now = time.monotonic() if now is None else now
        fields: list[Fields] = []
        if event.phase == Phase.TRANSPORT_START:
            self.contours[event.workpiece_id] = {}
            while len(self.contours) > self.tracker.keep:
                del self.contours[next(iter(self.contours))]
        elif event.phase == Phase.STROKE_START:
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
            newest = self.frames[-1].stamp_ns if self.frames else None
            arrived = newest is not None and newest >= request.event.stamp_ns
            if arrived or now >= request.deadline:
                self.pending.remove(request)
                done.append(self._contour(request.event))
        return done

    # ------------------------------------------------------------------ work
    def _superseded(self, event: Event) -> bool:
        """A stroke start whose contour can no longer serve a decision: its cycle has ended
        or its wait is over (events replayed from a publisher's history after a restart)."""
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
            newest = self.frames[-1] if self.frames else None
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
                contour = Contour(frame.stamp_ns, event.workpiece_id, index,
                                  values.astype(np.float32), True,
                                  quality.message if not quality.ok else "", age)
        self.contours.setdefault(event.workpiece_id, {})[index] = contour
        if not contour.valid:
            self.warnings.append(f"{event.workpiece_id} s{index}: {contour.detail}")
        return contour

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
        try:
            c, r = decision_inputs(k, contours, rows)
            state = np.asarray(self.predictor.predict(c[None], r[None]))[0]
        except ValueError as error:
            self.warnings.append(f"{event.workpiece_id} y{k}: not predicted: {error}")
            return None
        elapsed_ms = (time.perf_counter() - clock) * 1000.0
        return Fields(event.stamp_ns, event.workpiece_id, k, Source.SOFT_SENSOR,
                      self.predictor.model_id, state.astype(np.float32), elapsed_ms)

    def drain_warnings(self) -> list[str]:
        out, self.warnings = self.warnings, []
        return out
