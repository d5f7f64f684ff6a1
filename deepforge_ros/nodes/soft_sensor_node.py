"""``soft_sensor_node``: IR frames + press events in, contours and predicted fields out.

Subscribes ``ir_camera/image`` (remap it to a real camera: ``-r ir_camera/image:=/thermal/image``)
and ``press/events``; publishes ``deepforge/surface_temperature`` (s_(k-1) at every stroke start),
``deepforge/fields`` (y_k at every wait end), ``deepforge/grain_size_image`` and ``/diagnostics``.
The logic is ``deepforge_ros.graph.estimator.Estimator``; this file only adapts it to ROS.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np
from deepforge_msgs.msg import MicrostructureField, PressEvent, SurfaceTemperature
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import Image

from deepforge_ros import layout
from deepforge_ros.grain_map import GrainImageRenderer
from deepforge_ros.graph import topics
from deepforge_ros.graph.data import Contour, Fields, Frame
from deepforge_ros.graph.estimator import Estimator, EstimatorSettings
from deepforge_ros.graph.guards import ContourLimits, StampLimits
from deepforge_ros.ir import ContourExtractionSettings
from deepforge_ros.ir.image import ENCODINGS, ImageDecodeError, decode_temperature_image
from deepforge_ros.model.inference import SoftSensor
from deepforge_ros.nodes import convert
from deepforge_ros.nodes.common import (
    ERROR,
    OK,
    STALE,
    WARN,
    DeepForgeNode,
    Param,
    run_node,
    usage,
)
from deepforge_ros.nodes.event_sources import EventSourceMonitor

FRAME_TEMPERATURE_RANGE_C = (-60.0, 2000.0)  # beyond any thermal camera's calibrated span

PARAMS = (
    Param("checkpoint", "soft sensor checkpoint file; empty = the shipped default model",
          read_only=True),
    Param("num_threads", "BLAS threads for inference (1 = deterministic, leaves cores free)",
          1, 16, read_only=True),
    Param("raw_scale", "16UC1/mono16 frames: counts per kelvin, C = (raw - raw_offset) / "
          "raw_scale", 1e-6, 1e6),
    Param("raw_offset", "16UC1/mono16 frames: the count that reads 0 C", -1e6, 1e6),
    Param("max_frame_age_s", "oldest frame (sim time before the stroke start) still used",
          0.0, 60.0),
    Param("frame_grace_s", "wall time a stroke start waits for its frame", 0.0, 10.0),
    Param("elevation_deg", "camera elevation above horizontal (contour extraction)", 1.0, 89.0),
    Param("threshold_c", "pixels above this are workpiece", 0.0, 1500.0),
    Param("wavelength_um", "camera's effective wavelength; 0 = band-integrated", 0.0, 20.0),
    Param("edge_margin_px", "distance of samples from silhouette edges", 0.0, 50.0),
    Param("lateral_half_angle_deg", "azimuth half range averaged on the lateral surface",
          1.0, 89.0),
    Param("min_workpiece_px", "smaller segmented parts are rejected", 1, 10_000_000),
    Param("max_invalid_fraction", "largest tolerated fraction of NaN/inf pixels", 0.0, 0.99),
    Param("publish_grain_size_image", "publish the rgb8 grain-size map for Foxglove"),
    Param("diagnostics_period_s", "period of the /diagnostics status", 0.1, 60.0),
    Param("stale_after_s", "no frame for this long (wall) = stale input on /diagnostics",
          0.1, 3600.0),
    Param("frame_timeout_s", "no frame for this long (wall) = WARN on /diagnostics (a dead "
          "camera shows before a part is lost)", 0.1, 3600.0),
    Param("max_stamp_ahead_s", "frames and events stamped further ahead of the node's clock "
          "(sim time in simulation) are rejected", 1.0, 1e6),
    Param("max_stamp_behind_s", "frames and events stamped further behind the node's clock "
          "are rejected", 1.0, 1e6),
    Param("contour_above_oven_c", "a contour point hotter than the part's oven set point + "
          "this is implausible (invalid contour)", 0.0, 1000.0),
    Param("contour_range_margin_c", "a contour beyond the model's training range +- this is "
          "implausible", 0.0, 1000.0),
    Param("contour_max_step_c", "largest plausible difference between neighbouring contour "
          "points", 1.0, 2000.0),
    Param("contour_max_valley_c", "deepest plausible valley along the lateral surface or the "
          "top face", 1.0, 2000.0),
    Param("background_max_c", "the coldest 5 % of a frame reading hotter than this makes its "
          "contour implausible (a wrong raw_offset)", 0.0, 2000.0),
)

RATE_WINDOW_S = 10.0  # frame rate on /diagnostics: frames received in the last 10 s (wall)


class SoftSensorNode(DeepForgeNode):
    """The soft sensor node: ``Estimator`` adapted to ROS (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__(topics.SOFT_SENSOR_NODE, PARAMS)
        path = self.param("checkpoint") or None
        self.sensor = SoftSensor.load(path, num_threads=int(self.param("num_threads")))
        from deepforge_ros.spec import load_spec

        spec = load_spec()
        self.limit_um = spec.grain_size_limit_um
        # Built once here (the colour map's matplotlib import held a stroke start up by
        # ~100 ms when it was lazy); a frame then costs ~1 ms. Scale: deepforge_ros.grain_map.
        self.grain_image = GrainImageRenderer(self.limit_um, spec.mask)
        self.estimator = Estimator(self.sensor, self._extraction(self.values()),
                                   self._timing(self.values()))
        self.counts = {"frames": 0, "frames_rejected": 0, "contours": 0,
                       "contours_invalid": 0, "fields": 0, "events_ignored": 0}
        self.last_inference_ms = float("nan")
        self.last_extraction_ms = float("nan")
        self.started_wall = time.monotonic()
        self.last_frame_wall: float | None = None
        self.frame_walls: deque[float] = deque(maxlen=100_000)
        self.last_problem = ""
        self.last_implausible = ""  # reason of the latest contour, if it was implausible
        self.sources = EventSourceMonitor(self, self.estimator.tracker)
        self.contour_pub = self.publisher(topics.SURFACE_TEMPERATURE, SurfaceTemperature)
        self.fields_pub = self.publisher(topics.FIELDS, MicrostructureField)
        self.image_pub = self.publisher(topics.GRAIN_SIZE_IMAGE, Image)
        self.subscription(topics.IR_IMAGE, Image, self.on_image)
        self.subscription(topics.PRESS_EVENTS, PressEvent, self.on_event)
        # Wall-clock timers: grace periods and a dead camera are wall time, and a node on sim
        # time must report before /clock ticks (or while a lockstep press holds it).
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.05, self.on_poll, clock=steady)
        self.create_timer(float(self.param("diagnostics_period_s")), self.on_diagnostics,
                          clock=steady)
        self.add_post_set_parameters_callback(lambda _changed: self._reconfigure())
        # Warm-up: whatever loads lazily would otherwise delay the first cycle's decisions.
        warm = np.full((1, 3, layout.N_CONTOUR), 1100.0, dtype=np.float32)
        self.sensor.predict(warm, np.full((1, 3, 3), [0.1, 10.0, 0.0], dtype=np.float32))
        info = self.sensor.info()
        self.get_logger().info(
            f"soft sensor ready: model {self.sensor.model_id} ({self.sensor.checkpoint.path}), "
            f"{info['backend']} backend, "
            + ("calibrated bounds and mismatch alarm" if info["calibrated"] else
               "no uncertainty (a point prediction only)")
            + (f"; {self.sensor.backend_note}" if self.sensor.backend_note else ""))

    # ------------------------------------------------------------------ configuration
    @staticmethod
    def _extraction(v: dict[str, Any]) -> ContourExtractionSettings:
        return ContourExtractionSettings(
            elevation_deg=float(v["elevation_deg"]), threshold_c=float(v["threshold_c"]),
            wavelength_um=float(v["wavelength_um"]) or None,
            edge_margin_px=float(v["edge_margin_px"]),
            lateral_half_angle_deg=float(v["lateral_half_angle_deg"]),
            min_workpiece_px=int(v["min_workpiece_px"]),
            max_invalid_fraction=float(v["max_invalid_fraction"]))

    @staticmethod
    def _timing(v: dict[str, Any]) -> EstimatorSettings:
        return EstimatorSettings(
            max_frame_age_s=float(v["max_frame_age_s"]), frame_grace_s=float(v["frame_grace_s"]),
            stamps=StampLimits(max_stamp_ahead_s=float(v["max_stamp_ahead_s"]),
                               max_stamp_behind_s=float(v["max_stamp_behind_s"])),
            plausibility=ContourLimits(
                above_oven_c=float(v["contour_above_oven_c"]),
                range_margin_c=float(v["contour_range_margin_c"]),
                max_step_c=float(v["contour_max_step_c"]),
                max_valley_c=float(v["contour_max_valley_c"]),
                background_max_c=float(v["background_max_c"])))

    def check_config(self, values: dict[str, Any]) -> str | None:
        """Refuse parameter values that make no valid extraction or input-guard settings."""
        try:
            self._extraction(values)
        except ValueError as error:
            return f"contour extraction settings refused: {error}"
        try:
            self._timing(values)
        except ValueError as error:
            return f"input guard settings refused: {error}"
        return None

    def _clock_ns(self) -> int | None:
        """The node's clock (sim time from /clock when use_sim_time); None before it ticks."""
        return self.get_clock().now().nanoseconds or None

    def _reconfigure(self) -> None:
        self.estimator.extraction = self._extraction(self.values())
        self.estimator.settings = self._timing(self.values())

    # ------------------------------------------------------------------ callbacks
    def on_image(self, msg: Image) -> None:
        """An IR frame: decode it to C and hand it to the estimator; publish what that makes due.

        A frame that cannot be decoded, or reads outside the physical range, is rejected and
        counted.
        """
        self.counts["frames"] += 1
        self.last_frame_wall = time.monotonic()
        self.frame_walls.append(self.last_frame_wall)
        try:
            image = decode_temperature_image(
                msg.encoding, msg.height, msg.width, msg.step, bool(msg.is_bigendian), msg.data,
                float(self.param("raw_scale")), float(self.param("raw_offset")))
            finite = image[np.isfinite(image)]
            low, high = FRAME_TEMPERATURE_RANGE_C
            if finite.size and (finite.min() < low or finite.max() > high):
                raise ImageDecodeError(f"temperatures {finite.min():.0f}..{finite.max():.0f} C "
                                       f"outside the physical range {low:g}..{high:g} C "
                                       "(check raw_scale / raw_offset)")
        except ImageDecodeError as error:
            self.counts["frames_rejected"] += 1
            self._problem(f"frame rejected: {error} (accepted encodings: "
                          f"{', '.join(ENCODINGS)})")
            return
        self._publish(self.estimator.on_frame(Frame(convert.stamp_ns(msg.header.stamp), image),
                                              clock_ns=self._clock_ns()), [])

    def on_event(self, msg: PressEvent) -> None:
        """A press event: publish the contours and fields it makes due."""
        try:
            event = convert.event_from_msg(msg)
        except ValueError as error:
            self.counts["events_ignored"] += 1
            self._problem(f"event ignored: {error}")
            return
        contours, fields = self.estimator.on_event(event, clock_ns=self._clock_ns())
        self._publish(contours, fields)

    def on_poll(self) -> None:
        """Timer: publish the contours of stroke starts whose frame came or whose grace ended."""
        self._publish(self.estimator.poll(), [])

    def _publish(self, contours: list[Contour], fields: list[Fields]) -> None:
        for contour in contours:
            self.counts["contours"] += 1
            self.counts["contours_invalid"] += not contour.valid
            self.last_implausible = (contour.detail if contour.detail.startswith("implausible")
                                     else "")
            self.contour_pub.publish(convert.contour_to_msg(contour))
        for item in fields:
            self.counts["fields"] += 1
            self.last_inference_ms = item.inference_time_ms
            self.fields_pub.publish(convert.fields_to_msg(item))
            if self.param("publish_grain_size_image"):
                self.image_pub.publish(convert.rgb_image(
                    self.grain_image.render(item.data[layout.GRAIN_SIZE]), item.stamp_ns))
        for warning in self.estimator.drain_warnings():
            self.counts["events_ignored"] += warning.startswith("event ignored")
            self._problem(warning)

    def _problem(self, text: str) -> None:
        self.last_problem = self.report(WARN, text, self._values(), "input")

    def _frame_rate_hz(self, now: float) -> float:
        while self.frame_walls and self.frame_walls[0] < now - RATE_WINDOW_S:
            self.frame_walls.popleft()
        return len(self.frame_walls) / min(RATE_WINDOW_S, max(now - self.started_wall, 1e-3))

    def _values(self) -> dict[str, Any]:
        now = time.monotonic()
        age = "never" if self.last_frame_wall is None else f"{now - self.last_frame_wall:.1f}"
        check = self.estimator.last_check
        return {"model_id": self.sensor.model_id, "backend": self.sensor.backend,
                "inference_time_ms": f"{self.last_inference_ms:.3f}", **self.counts,
                "contour_consistency": "none" if check is None else f"{check.statistic:.3f}",
                "consistency_threshold": "none" if check is None else f"{check.threshold:.3f}",
                "frame_rate_hz": f"{self._frame_rate_hz(now):.2f}", "last_frame_age_s": age,
                **self.estimator.counts, **self.sources.values()}

    def on_diagnostics(self) -> None:
        """Publish the node's status (a silent camera, rejected frames, implausible contours)."""
        now = time.monotonic()
        silent = now - (self.last_frame_wall or self.started_wall)
        never = "no IR frame received since start" if self.last_frame_wall is None else ""
        if silent > float(self.param("stale_after_s")):
            self.diagnose(STALE, f"{never or 'no IR frame'} for {silent:.1f} s", self._values())
        elif silent > float(self.param("frame_timeout_s")):
            self.diagnose(WARN, f"{never or 'no IR frame'} for {silent:.1f} s (frame_timeout_s "
                          f"{self.param('frame_timeout_s'):g}): camera dead, not streaming or on "
                          "another topic?", self._values())
        elif self.counts["frames"] and (self.counts["frames_rejected"]
                                        + self.estimator.counts["frames_rejected_stamp"]
                                        >= self.counts["frames"]):
            self.diagnose(ERROR, f"every frame rejected: {self.last_problem}", self._values())
        elif self.last_implausible:
            self.diagnose(WARN, f"last contour refused, {self.last_implausible}", self._values())
        elif self.estimator.last_check is not None and self.estimator.last_check.alarm:
            check = self.estimator.last_check
            self.diagnose(WARN, f"mismatch alarm: contour s{check.contour_index} consistency "
                          f"{check.statistic:.2f} above {check.threshold:.2f} (the press does "
                          "not behave as the presses the soft sensor was trained on)",
                          self._values())
        else:
            self.diagnose(OK, "running", self._values())
        source = self.sources.status(now)
        if source is not None:
            self.diagnose(source[0], source[1], self._values(), "events")


def main(args: list[str] | None = None) -> int:
    """Run ``soft_sensor_node``; returns the exit status."""
    help_text = usage("soft_sensor_node", topics.SOFT_SENSOR_NODE, PARAMS, __doc__ or "")
    return run_node(SoftSensorNode, args, help_text)


if __name__ == "__main__":
    raise SystemExit(main())
