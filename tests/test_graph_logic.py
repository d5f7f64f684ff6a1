"""The graph's per-node logic without ROS: event order, the press's command gate, IR image
decoding, the soft sensor's frame/event matching and the controller's triggering."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepforge_ros import layout
from deepforge_ros.control.closed_loop import PAPER_CASE, ClosedLoop
from deepforge_ros.control.mpc import MPCSettings, WaitTimeMPC
from deepforge_ros.graph.cycle import CycleTracker, EventRejectedError
from deepforge_ros.graph.data import Command, Contour, Event, Frame, Phase, Source
from deepforge_ros.graph.decider import Decider
from deepforge_ros.graph.estimator import Estimator, EstimatorSettings
from deepforge_ros.graph.press import CommandGate, PressLimits
from deepforge_ros.ir import extract_contour
from deepforge_ros.ir.image import ImageDecodeError, decode_temperature_image, encode_raw_counts
from deepforge_ros.model.inference import SoftSensor, decision_inputs
from tests.frames import billet_frame_s0

S = 1_000_000_000
WP = "press1-000001"


def cycle_events(waits: tuple[float, ...] = (10.0, 10.0, 10.0), transport: float = 10.0,
                 t0: int = 100 * S) -> list[Event]:
    out = [Event(t0, WP, 0, Phase.TRANSPORT_START, transport_time_s=transport)]
    t = t0 + int(transport * S)
    for k, wait in enumerate(waits, start=1):
        out.append(Event(t, WP, k, Phase.STROKE_START, 0.1, 0.3, transport))
        t += S // 10
        out.append(Event(t, WP, k, Phase.STROKE_END, 0.1, 0.3, transport, wait))
        t += int(wait * S)
        out.append(Event(t, WP, k, Phase.WAIT_END, 0.1, 0.3, transport, wait))
    out.append(Event(t, WP, 3, Phase.QUENCH, transport_time_s=transport))
    return out


# ---------------------------------------------------------------------- messages
def test_phase_and_source_values_match_the_messages() -> None:
    from deepforge_msgs.msg import MicrostructureField, PressEvent

    for phase in Phase:
        assert getattr(PressEvent, f"PHASE_{phase.name}") == phase.value
    for source in Source:
        assert getattr(MicrostructureField, f"SOURCE_{source.name}") == source.value


# ---------------------------------------------------------------------- cycle tracker
def test_tracker_accepts_a_cycle_and_builds_the_strategy_rows() -> None:
    tracker = CycleTracker()
    for event in cycle_events((30.0, 5.0, 15.0), transport=12.0):
        cycle = tracker.on_event(event)
    assert cycle.finished and cycle.waits_done_s == [30.0, 5.0, 15.0]
    np.testing.assert_allclose(cycle.strategy_rows(), [[0.1, 30, 12], [0.1, 5, 0], [0.1, 15, 0]],
                               rtol=1e-6)


def test_tracker_ignores_duplicates_and_refuses_out_of_order_events() -> None:
    tracker = CycleTracker()
    events = cycle_events()
    for event in events[:3]:
        tracker.on_event(event)
    with pytest.raises(EventRejectedError) as dup:
        tracker.on_event(events[2])
    assert dup.value.duplicate
    with pytest.raises(EventRejectedError, match="out of order"):
        tracker.on_event(events[5])  # STROKE_START 2 before WAIT_END 1
    with pytest.raises(EventRejectedError, match="before its TRANSPORT_START"):
        tracker.on_event(Event(0, "other", 1, Phase.STROKE_START, 0.1))
    with pytest.raises(EventRejectedError, match="not a time"):
        tracker.on_event(Event(0, WP, 1, Phase.WAIT_END, wait_time_s=math.nan))
    assert tracker.on_event(events[3]).waits_done_s == [10.0]  # the state was not corrupted


# ---------------------------------------------------------------------- press gate
def command(k: int = 1, wait: float = 20.0, plan: tuple[float, ...] | None = None,
            workpiece: str = WP) -> Command:
    plan = plan if plan is not None else (wait,) * (layout.N_STROKES - k + 1)
    return Command(0, workpiece, k, wait, plan)


def test_gate_applies_a_valid_command_and_keeps_its_plan_for_later_waits() -> None:
    gate = CommandGate(PressLimits(1.0, 60.0, 10.0))
    gate.new_workpiece(WP)
    gate.begin_stroke(1)
    assert gate.begin_wait(1).is_default
    assert gate.offer(command(1, 20.0, (20.0, 5.0, 15.0)), elapsed_s=2.0) is None
    assert gate.wait is not None and gate.wait.wait_time_s == 20.0 and not gate.wait.is_default
    gate.begin_stroke(2)
    started = gate.begin_wait(2)
    assert started.wait_time_s == 5.0 and not started.is_default  # from command 1's plan


@pytest.mark.parametrize(("cmd", "elapsed", "reason"), [
    (command(1, math.nan), None, "non-finite"),
    (command(1, -5.0), None, "outside the press's bounds"),
    (command(1, 90.0), None, "outside the press's bounds"),
    (command(2, 20.0), None, "the press is at stroke 1"),
    (command(1, 20.0, workpiece="press1-000002"), None, "holds"),
    (command(1, 20.0, (25.0, 5.0, 5.0)), None, "differs from its plan"),
    (command(1, 20.0, (20.0, 5.0)), None, "needs 3"),
    (command(1, 5.0), 7.5, "too late"),
])
def test_gate_rejects_unsafe_commands_and_keeps_the_default(cmd: Command, elapsed: float | None,
                                                            reason: str) -> None:
    gate = CommandGate(PressLimits(1.0, 60.0, 10.0))
    gate.new_workpiece(WP)
    gate.begin_stroke(1)
    gate.begin_wait(1)
    rejection = gate.offer(cmd, elapsed)
    assert rejection is not None and reason in rejection
    assert gate.wait is not None and gate.wait.wait_time_s == 10.0 and gate.wait.is_default


def test_a_forced_wait_is_not_moved_by_commands() -> None:
    gate = CommandGate()
    gate.new_workpiece(WP)
    gate.begin_stroke(1)
    gate.begin_wait(1)
    gate.force_wait(30.0, "stalled handler")
    assert gate.offer(command(1, 5.0, (5.0, 5.0, 15.0)), elapsed_s=20.0) is None
    assert gate.wait is not None and gate.wait.wait_time_s == 30.0
    gate.begin_stroke(2)
    assert gate.begin_wait(2).wait_time_s == 5.0


# ---------------------------------------------------------------------- image decoding
def test_decode_32fc1_and_16uc1_give_the_same_temperatures() -> None:
    rng = np.random.default_rng(0)
    t = rng.uniform(20.0, 1200.0, (24, 32)).astype(np.float32)
    as_float = decode_temperature_image("32FC1", 24, 32, 32 * 4, False, t.tobytes())
    np.testing.assert_array_equal(as_float, t)
    big = decode_temperature_image("32FC1", 24, 32, 32 * 4, True, t.astype(">f4").tobytes())
    np.testing.assert_array_equal(big, t)
    raw = encode_raw_counts(t, 10.0, 1000.0)
    assert raw[0, 0] == round(t[0, 0] * 10 + 1000)
    for encoding in ("16UC1", "mono16"):
        decoded = decode_temperature_image(encoding, 24, 32, 64, False, raw.tobytes(), 10.0,
                                           1000.0)
        assert np.abs(decoded - t).max() <= 0.05 + 1e-4  # half a count of 0.1 K
    padded = np.zeros((24, 40), np.float32)
    padded[:, :32] = t
    np.testing.assert_array_equal(
        decode_temperature_image("32FC1", 24, 32, 160, False, padded.tobytes()), t)


@pytest.mark.parametrize(("args", "reason"), [
    (("rgb8", 2, 2, 6, False, bytes(12)), "unsupported encoding"),
    (("32FC1", 0, 0, 0, False, b""), "empty image"),
    (("32FC1", 2, 2, 4, False, bytes(16)), "shorter than a row"),
    (("32FC1", 2, 2, 8, False, bytes(12)), "payload has 12 B"),
    (("16UC1", 2, 2, 4, False, bytes(8), 0.0), "raw_scale must be positive"),
])
def test_decode_refuses_inconsistent_images(args: tuple, reason: str) -> None:
    with pytest.raises(ImageDecodeError, match=reason):
        decode_temperature_image(*args)


# ---------------------------------------------------------------------- estimator + decider
@pytest.fixture(scope="module")
def sensor() -> SoftSensor:
    return SoftSensor.load()


@pytest.fixture(scope="module")
def frame_s0() -> np.ndarray:
    return billet_frame_s0(seed=3)


def test_estimator_extracts_the_contour_of_the_frame_before_the_stroke(
        sensor: SoftSensor, frame_s0: np.ndarray) -> None:
    est = Estimator(sensor)
    events = cycle_events()
    est.on_event(events[0], now=0.0)
    contours, _ = est.on_event(events[1], now=0.0)  # the event overtook its frame
    assert contours == []
    later = Frame(events[1].stamp_ns + S, frame_s0)  # during the stroke: must not be used
    early = Frame(events[1].stamp_ns - S // 10, frame_s0)
    assert est.on_frame(early, now=0.1) == []  # older than the event: keep waiting
    [contour] = est.on_frame(later, now=0.2)
    expected, _ = extract_contour(frame_s0)
    assert contour.valid and contour.contour_index == 0
    np.testing.assert_allclose(contour.temperature_c, expected, rtol=1e-6)
    assert contour.stamp_ns == early.stamp_ns and contour.frame_age_s == pytest.approx(0.1)


def test_estimator_reports_missing_and_stale_frames(sensor: SoftSensor,
                                                    frame_s0: np.ndarray) -> None:
    est = Estimator(sensor, settings=EstimatorSettings(max_frame_age_s=1.0, frame_grace_s=0.5))
    events = cycle_events()
    est.on_event(events[0], now=0.0)
    assert est.on_event(events[1], now=0.0)[0] == []
    [missing] = est.poll(now=0.6)
    assert not missing.valid and "no IR frame" in missing.detail
    assert not missing.temperature_c.any()
    est2 = Estimator(sensor)
    est2.on_frame(Frame(events[1].stamp_ns - 5 * S, frame_s0), now=0.0)
    est2.on_event(events[0], now=0.0)
    est2.on_event(events[1], now=0.0)
    [stale] = est2.poll(now=1.0)
    assert not stale.valid and "old" in stale.detail


def test_estimator_predicts_each_wait_end_with_the_network(sensor: SoftSensor,
                                                           frame_s0: np.ndarray) -> None:
    est = Estimator(sensor)
    events = cycle_events((30.0, 5.0, 15.0))
    est.on_frame(Frame(events[1].stamp_ns, frame_s0), now=0.0)
    est.on_event(events[0], now=0.0)
    [contour], _ = est.on_event(events[1], now=0.0)
    est.on_event(events[2], now=0.0)
    _, [fields] = est.on_event(events[3], now=0.0)
    assert fields.stroke_index == 1 and fields.source == Source.SOFT_SENSOR
    c, r = decision_inputs(1, [contour.temperature_c], est.tracker.cycles[WP].strategy_rows())
    np.testing.assert_allclose(fields.data, sensor.predict(c, r)[0], rtol=1e-6)
    assert fields.model_id == sensor.model_id and fields.stamp_ns == events[3].stamp_ns
    # y2 needs s1, which never came: no prediction, a warning instead.
    est.on_event(events[4], now=10.0)
    [lost] = est.poll(now=20.0)  # the grace period is over
    assert not lost.valid and est.contours[WP][1] is lost
    for event in events[5:7]:
        est.on_event(event, now=20.0)
    assert any("not predicted" in w for w in est.drain_warnings())


def test_decider_decides_once_per_wait_whatever_the_arrival_order(sensor: SoftSensor) -> None:
    loop = ClosedLoop(sensor, MPCSettings())
    reference = loop.run(PAPER_CASE, "mpc")
    decider = Decider(WaitTimeMPC(sensor, MPCSettings()), sensor.model_id)
    events = cycle_events(tuple(reference.waits_s), transport=PAPER_CASE.transport_time_s)
    contours = [Contour(events[1 + 3 * i].stamp_ns, WP, i, np.asarray(c, np.float32), True)
                for i, c in enumerate(reference.contours_c)]
    commands = decider.on_event(events[0])
    commands += decider.on_contour(contours[0])  # decision 1 after s0
    commands += decider.on_event(events[1])
    for i in (1, 2):
        commands += decider.on_contour(contours[i])  # s_i before WAIT_END i: must wait
        assert len(commands) == i
        for event in events[3 * i - 1: 3 * i + 2]:
            commands += decider.on_event(event)
    commands += decider.on_contour(contours[2])  # a duplicate changes nothing
    assert [c.stroke_index for c in commands] == [1, 2, 3]
    assert [c.wait_time_s for c in commands[1:]] == reference.waits_s[1:]
    assert all(c.model_id == sensor.model_id and not c.fallback for c in commands)
    assert commands[1].planned_wait_times_s == tuple(reference.decisions[1].planned_waits_s)


def test_decider_falls_back_on_a_lost_first_contour(sensor: SoftSensor) -> None:
    decider = Decider(WaitTimeMPC(sensor, MPCSettings()), sensor.model_id)
    events = cycle_events()
    decider.on_event(events[0])
    [cmd] = decider.on_contour(Contour(events[1].stamp_ns, WP, 0,
                                       np.zeros(32, np.float32), False, "no IR frame"))
    assert cmd.fallback and cmd.wait_time_s == MPCSettings().fallback_wait_s
    assert "missing" in cmd.detail


def _run_estimator(sensor: SoftSensor, frames: list[np.ndarray]
                   ) -> tuple[Estimator, list[Contour], list]:
    """One 10/10/10 cycle through the estimator, each frame just before its stroke start."""
    est = Estimator(sensor)
    events = cycle_events((10.0, 10.0, 10.0))
    contours, fields = [], []
    for i, event in enumerate(events):
        if event.phase == Phase.STROKE_START:
            est.on_frame(Frame(event.stamp_ns - S // 20, frames[event.stroke_index - 1]),
                         now=float(i))
        got_contours, got_fields = est.on_event(event, now=float(i))
        contours += got_contours
        fields += got_fields
    return est, contours, fields


def test_estimator_bounds_and_mismatch_checks_are_the_library_ones(sensor: SoftSensor) -> None:
    """The fields carry SoftSensor.estimate's bound, and each measured contour s_k is checked
    against the prediction made with y_k exactly as the library computes it."""
    from tests.frames import cycle_frames

    est, contours, fields = _run_estimator(sensor, cycle_frames(seed=5))
    assert [c.contour_index for c in contours] == [0, 1, 2] and len(fields) == 3
    rows = est.tracker.cycles[WP].strategy_rows()
    measured = [c.temperature_c for c in contours]
    checks = []
    for k in (1, 2, 3):
        c, r = decision_inputs(k, measured[:k], rows)
        estimate = sensor.estimate(c[None], r[None])
        u = fields[k - 1].uncertainty
        assert u is not None and estimate.bounds is not None
        np.testing.assert_array_equal(fields[k - 1].data, estimate.states[0])
        np.testing.assert_array_equal(u.half_width, estimate.bounds.half_width[0])
        assert u.grain_a_upper_um == float(estimate.bounds.grain_a_upper_um[0])
        assert u.coverage == sensor.level
        if k < 3:
            checks.append(sensor.consistency(measured[k], estimate))
        # y_k carries the newest check, of s_(k-1) against the prediction made with y_(k-1)
        expected = checks[k - 2] if k >= 2 else math.nan
        assert u.consistency == expected or (math.isnan(expected) and math.isnan(u.consistency))
    assert not fields[-1].uncertainty.mismatch_alarm  # the nominal press


def test_a_camera_set_to_the_wrong_emissivity_raises_the_mismatch_alarm(
        sensor: SoftSensor) -> None:
    """A ground, scale-free part (emissivity 0.55) seen by a camera set to 0.85 reads 140-200 K
    cold: the check of s1 sees it, the fields say so and the estimator warns. (The variant
    suite's 0.62 surface, 100-150 K cold, is flagged in about a quarter of its parts only: the
    training presses span camera offsets of up to about 70 K.)"""
    from sim_plant.variation import PlantVariation
    from tests.frames import cycle_frames

    frames = cycle_frames(press=PlantVariation(surface_emissivity=0.55,
                                               camera_emissivity=0.85), seed=5)
    est, _, fields = _run_estimator(sensor, frames)
    assert fields[-1].uncertainty is not None and fields[-1].uncertainty.mismatch_alarm
    assert est.counts["mismatch_alarms"] >= 1
    assert any("mismatch alarm" in w for w in est.drain_warnings())
