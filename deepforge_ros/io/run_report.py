"""What happened in a recorded run, read back from its bag.

Per press (namespace) and cycle: the waits commanded and applied, the soft sensor's fields
against the plant's ground truth, the part's verdict on the true final field, the die
thermocouple at s0..s3 (``press/die_temperature``: its drift over a production run), and the
latencies seen by the recorder.

A thermocouple reading carries no workpiece id: it belongs to the cycle whose
``TRANSPORT_START`` is the last one stamped at or before it (the press lets the handling time
pass on the sim clock between two parts, so a part's last reading comes before the next
part's start).

Latency here is the recorder's receive time of the command for wait k minus that of the
STROKE_START k event: event delivery, contour extraction, the MPC's solve and the command's
delivery, all timed by one clock in one process.

Learning from measured parts: the controller's correction (``deepforge/grain_correction``)
in force at a part's first decision is the last one the controller stamped before that
decision's command (both stamped by the controller's clock, so a recorder that matched the
controller late does not change it); a part is measured when a
``quality/part_measurements`` message names it, and its residual is that of the correction
that applied it.

The waits the press applied are checked against the controller's commands
(``deepforge_ros.graph.audit``): with the controller's public key only the commands whose
signature verifies count as the controller's; every difference, every command the press
rejected and every foreign command is listed per press.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout
from deepforge_ros.control.correction import MeasurementError
from deepforge_ros.graph import decode, topics
from deepforge_ros.graph.audit import CommandAudit, format_audit
from deepforge_ros.graph.auth import MeasurementVerifier, PublicKeys
from deepforge_ros.graph.data import Command, CorrectionStatus, Event, Fields, Phase, Source
from deepforge_ros.io.bag.decoding import MessageDecoder
from deepforge_ros.spec import PartSpec, load_spec

NS = 1_000_000_000


@dataclass
class CycleReport:
    """What a run's messages tell about one cycle, per stroke k (1..3).

    The applied waits, whether each was the press's default and its source (the WAIT_END
    detail), the controller's commands and their latencies, the soft sensor's fields and the
    plant's true ones, and how the cycle ended.
    """

    workpiece_id: str
    scenario: str = ""
    applied_waits_s: dict[int, float] = field(default_factory=dict)
    default_waits: dict[int, bool] = field(default_factory=dict)
    wait_sources: dict[int, str] = field(default_factory=dict)  # WAIT_END detail
    commands: dict[int, Command] = field(default_factory=dict)
    latency_ms: dict[int, float] = field(default_factory=dict)
    predicted: dict[int, Fields] = field(default_factory=dict)
    truth: dict[int, Fields] = field(default_factory=dict)
    stroke_start_log_ns: dict[int, int] = field(default_factory=dict)
    transport_start_ns: int | None = None  # the TRANSPORT_START stamp (sim time)
    die_thermocouple_c: list[float] = field(default_factory=list)  # s0..s3, in stamp order
    quenched: bool = False
    aborted: bool = False
    command_log_ns: dict[int, int] = field(default_factory=dict)  # the decisions' log times
    correction: CorrectionStatus | None = None  # in force at the first decision
    measured_max_grain_a_um: float | None = None  # the lab's largest grain size in field A
    measurement_residual_um: float | None = None  # measured - predicted, when applied

    def summary(self, spec: PartSpec) -> dict[str, Any]:
        """JSON-ready row of the report: waits, commands, latencies, verdict and sensor errors.

        The verdict (``spec_met``, ``violating_nodes``) is on the true final field, and the
        soft sensor's mean absolute error per channel on each stroke with ground truth.
        """
        final_true = self.truth.get(layout.N_STROKES)
        final_pred = self.predicted.get(layout.N_STROKES)
        n = layout.N_STROKES
        out: dict[str, Any] = {
            "workpiece_id": self.workpiece_id, "scenario": self.scenario,
            "waits_applied_s": [self.applied_waits_s.get(k) for k in range(1, n + 1)],
            "waits_default": [self.default_waits.get(k) for k in range(1, n + 1)],
            "wait_sources": [self.wait_sources.get(k) for k in range(1, n + 1)],
            "waits_commanded_s": [c.wait_time_s if (c := self.commands.get(k)) else None
                                  for k in range(1, n + 1)],
            "fallbacks": sum(c.fallback for c in self.commands.values()),
            "solve_ms": [c.solve_time_ms if (c := self.commands.get(k)) else None
                         for k in range(1, n + 1)],
            "latency_ms": [self.latency_ms.get(k) for k in range(1, n + 1)],
            "mpc_predicted_max_grain_a_um": [
                c.predicted_max_grain_size_um if (c := self.commands.get(k)) else None
                for k in range(1, n + 1)],
            "die_thermocouple_c": list(self.die_thermocouple_c),
            "quenched": self.quenched, "aborted": self.aborted,
        }
        corr = self.correction
        out["correction"] = None if corr is None else {
            "bias_um": corr.bias_um, "slope_um": corr.slope_um, "spread_um": corr.spread_um,
            "risk": corr.risk, "margin_um": corr.margin_um, "measurements": corr.measurements}
        out["measured"] = self.measured_max_grain_a_um is not None
        out["measured_max_grain_a_um"] = self.measured_max_grain_a_um
        out["measurement_residual_um"] = self.measurement_residual_um
        if final_true is not None:
            grain = final_true.data[layout.GRAIN_SIZE]
            out["true_max_grain_a_um"] = float(grain[spec.mask].max())
            out["spec_met"] = spec.met(grain)
            out["violating_nodes"] = spec.violations(grain)
        if final_pred is not None:
            out["predicted_max_grain_a_um"] = float(final_pred.data[layout.GRAIN_SIZE][
                spec.mask].max())
            u = final_pred.uncertainty
            if u is not None:  # a soft sensor that knows its uncertainty
                out["predicted_grain_a_upper_um"] = float(u.grain_a_upper_um)
                out["bound_coverage"] = float(u.coverage)
        checks = [f.uncertainty for f in self.predicted.values() if f.uncertainty is not None]
        out["mismatch_alarm"] = any(u.mismatch_alarm for u in checks) if checks else None
        errors = {}
        for k, pred in sorted(self.predicted.items()):
            truth = self.truth.get(k)
            if truth is not None:
                mae = np.abs(pred.data - truth.data).mean(axis=(1, 2))
                errors[k] = {name: float(v) for name, v in zip(layout.CHANNELS, mae,
                                                                strict=True)}
        out["soft_sensor_mae"] = errors
        return out


@dataclass
class PressReport:
    """One press's part of a run: its cycles, message counts per topic and command audit."""

    namespace: str
    cycles: dict[str, CycleReport] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    audit: CommandAudit = field(default_factory=CommandAudit)
    die_readings: list[tuple[int, float]] = field(default_factory=list)  # (stamp ns, C)
    corrections: list[CorrectionStatus] = field(default_factory=list)  # as recorded
    measurements_refused: int = 0  # recorded measurements that do not decode (malformed)
    measurements_unknown: int = 0  # recorded measurements of parts not in the run
    measurements_unverified: int = 0  # not signed by a lab key the report was given


def read_run(messages: Iterable[tuple[str, str, bytes, int]],
             public_keys: PublicKeys | None = None,
             decoder: MessageDecoder | None = None,
             lab_keys: PublicKeys | None = None) -> dict[str, PressReport]:
    """Group a run's messages (topic, type, cdr, log time ns) by press and cycle.

    Args:
        messages: the bag's messages in log-time order.
        public_keys: the controller's public keys (``auth.load_public_keys``): only commands
            they verify count as the controller's. None: the first command for a wait does.
        decoder: decodes the recorded bytes; pass ``bag_decoder(bag)`` to read a bag by the
            definitions it recorded (bags of older message versions). Default: the installed
            definitions.
        lab_keys: the lab's public keys: only measurements they verify give a part its
            measured value (None: every valid one). The first such measurement of a part
            counts, as the controller applies only the first.
    """
    decode_message = decoder or MessageDecoder()
    verifier = MeasurementVerifier.of(lab_keys)
    presses: dict[str, PressReport] = {}
    spec = load_spec()
    for topic_name, type_name, cdr, log_ns in messages:
        split = topics.split_name(topic_name)
        if split is None or split[1].startswith("/"):
            continue  # /clock, /diagnostics (shared by every press of the domain), others
        namespace, name = split
        if namespace not in presses:
            presses[namespace] = PressReport(namespace, audit=CommandAudit(public_keys))
        press = presses[namespace]
        press.counts[name] = press.counts.get(name, 0) + 1
        if name not in (topics.PRESS_EVENTS.name, topics.WAIT_TIME_CMD.name,
                        topics.FIELDS.name, topics.GROUND_TRUTH.name,
                        topics.DIE_TEMPERATURE.name, topics.GRAIN_CORRECTION.name,
                        topics.PART_MEASUREMENTS.name):
            continue
        msg = decode_message(type_name, cdr)
        if name == topics.GRAIN_CORRECTION.name:
            status = decode.correction_from_msg(msg)
            press.corrections.append(status)
            applied = press.cycles.get(status.last_workpiece_id)  # a part of this run only
            if applied is not None and math.isfinite(status.last_residual_um):
                applied.measurement_residual_um = status.last_residual_um
        elif name == topics.PART_MEASUREMENTS.name:
            try:
                measurement = decode.measurement_from_msg(msg)
            except MeasurementError:
                press.measurements_refused += 1
                continue
            if verifier is not None and verifier.verify(measurement) is not None:
                press.measurements_unverified += 1
                continue
            measured = press.cycles.get(measurement.workpiece_id)  # a part of this run only
            if measured is None:
                press.measurements_unknown += 1
                continue
            if measured.measured_max_grain_a_um is not None:
                continue  # a second measurement of the part: the controller refused it
            inside = [v for r, c, v in zip(measurement.rows, measurement.cols,
                                           measurement.grain_size_um, strict=True)
                      if spec.mask[r, c]]
            measured.measured_max_grain_a_um = max(inside) if inside else math.nan
        elif name == topics.DIE_TEMPERATURE.name:
            press.die_readings.append((decode.stamp_ns(msg.header.stamp),
                                       float(msg.temperature)))
        elif name == topics.PRESS_EVENTS.name:
            event = decode.event_from_msg(msg)
            press.audit.on_event(event)
            _apply_event(press, event, log_ns)
        elif name == topics.WAIT_TIME_CMD.name:
            command = decode.command_from_msg(msg)
            if not press.audit.on_command(command):
                continue  # not the controller's decision (listed by the audit)
            cycle = press.cycles.setdefault(command.workpiece_id,
                                            CycleReport(command.workpiece_id))
            k = command.stroke_index
            cycle.commands.setdefault(k, command)  # the first command for a wait is the decision
            cycle.command_log_ns.setdefault(k, log_ns)
            if k in cycle.stroke_start_log_ns and k not in cycle.latency_ms:
                cycle.latency_ms[k] = (log_ns - cycle.stroke_start_log_ns[k]) / 1e6
        else:
            fields = decode.fields_from_msg(msg)
            cycle = press.cycles.setdefault(fields.workpiece_id, CycleReport(fields.workpiece_id))
            target = cycle.truth if fields.source == Source.GROUND_TRUTH else cycle.predicted
            target[fields.stroke_index] = fields
    for press in presses.values():
        _assign_die_readings(press)
        _assign_corrections(press)
    return presses


def _assign_corrections(press: PressReport) -> None:
    """Give every cycle the correction last published before its first decision.

    By the controller's own stamps (a correction's, a command's: the same clock), not by when
    the recorder received them: a recorder that matches the controller late receives the
    retained correction and the first commands together, in any order. A correction stamped 0
    (published before the sim clock started) precedes everything; equal stamps keep the
    recorded order.
    """
    ordered = sorted(press.corrections, key=lambda status: status.stamp_ns)  # stable
    stamps = [status.stamp_ns for status in ordered]
    for cycle in press.cycles.values():
        if not cycle.commands:
            continue
        first = min(command.stamp_ns for command in cycle.commands.values())
        i = bisect.bisect_right(stamps, first) - 1
        if i >= 0:
            cycle.correction = ordered[i]


def _assign_die_readings(press: PressReport) -> None:
    """Give every thermocouple reading to the cycle whose transport started last before it."""
    starts = sorted((c.transport_start_ns, c.workpiece_id) for c in press.cycles.values()
                    if c.transport_start_ns is not None)
    if not starts:
        return
    stamps = [stamp for stamp, _ in starts]
    for stamp, value in sorted(press.die_readings):
        i = bisect.bisect_right(stamps, stamp) - 1
        if i >= 0:
            press.cycles[starts[i][1]].die_thermocouple_c.append(value)


def _apply_event(press: PressReport, event: Event, log_ns: int) -> None:
    cycle = press.cycles.setdefault(event.workpiece_id, CycleReport(event.workpiece_id))
    if event.phase == Phase.TRANSPORT_START:
        cycle.scenario = event.detail
        cycle.transport_start_ns = event.stamp_ns
    elif event.phase == Phase.STROKE_START:
        cycle.stroke_start_log_ns.setdefault(event.stroke_index, log_ns)
    elif event.phase == Phase.WAIT_END:
        cycle.applied_waits_s[event.stroke_index] = event.wait_time_s
        cycle.default_waits[event.stroke_index] = event.wait_time_is_default
        cycle.wait_sources[event.stroke_index] = event.detail
    elif event.phase == Phase.QUENCH:
        cycle.quenched = True
    elif event.phase == Phase.CYCLE_ABORTED:
        cycle.aborted = True


def summarize(presses: dict[str, PressReport], spec: PartSpec | None = None) -> dict[str, Any]:
    """JSON-ready summary: per press, per cycle, and latency statistics."""
    spec = spec or load_spec()
    out: dict[str, Any] = {"presses": {}}
    for namespace, press in presses.items():
        cycles = [c.summary(spec) for c in press.cycles.values()]
        latencies = [v for c in press.cycles.values() for v in c.latency_ms.values()]
        audit = press.audit.result()
        for cycle in cycles:
            cycle["waits_check"] = [next((w["status"] for w in audit["waits"]
                                          if w["workpiece_id"] == cycle["workpiece_id"]
                                          and w["stroke_index"] == k), None)
                                    for k in range(1, layout.N_STROKES + 1)]
        out["presses"][namespace or "/"] = {
            "cycles": cycles, "message_counts": press.counts,
            "spec_met": sum(bool(c.get("spec_met")) for c in cycles),
            "latency_ms": _stats(latencies),
            "commands_audit": audit,
            "measurements": {"parts": sum(c["measured"] for c in cycles),
                             "malformed": press.measurements_refused,
                             "unknown_parts": press.measurements_unknown,
                             "unverified": press.measurements_unverified},
        }
    return out


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    a = np.asarray(values)
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def format_summary(summary: dict[str, Any]) -> str:
    """The per-cycle table ``deepforge run`` prints."""
    lines = []
    for namespace, press in summary["presses"].items():
        lines.append(f"press {namespace}: {press['spec_met']}/{len(press['cycles'])} parts "
                     f"in spec; command latency {_fmt_stats(press['latency_ms'])}")
        width = max([9, *(len(c["workpiece_id"]) for c in press["cycles"])])
        lines.append(f"  {'workpiece':<{width}} waits applied (s)   commanded (s)      "
                     "grain A: MPC pred / soft sensor (bound) / true (um)  spec  alarm  "
                     "latency (ms)    die TC s0..s3 (C)      correction bias/margin (um)  "
                     "measured (residual um)")
        for c in press["cycles"]:
            applied = "/".join(_fmt(w) for w in c["waits_applied_s"])
            commanded = "/".join(_fmt(w) for w in c["waits_commanded_s"])
            mpc = next((v for v in reversed(c["mpc_predicted_max_grain_a_um"]) if v is not None),
                       None)  # the last decision's prediction of the final field
            lines.append(
                f"  {c['workpiece_id']:<{width}} {applied:<19} {commanded:<18} "
                f"{_fmt(mpc, 1):>6} / {_fmt(c.get('predicted_max_grain_a_um'), 1):>6} "
                f"({_fmt(c.get('predicted_grain_a_upper_um'), 1):>5}) / "
                f"{_fmt(c.get('true_max_grain_a_um'), 1):>6}              "
                f"{'met ' if c.get('spec_met') else 'MISS'}  "
                f"{ {True: 'YES', False: 'no', None: '-'}[c.get('mismatch_alarm')]:<5}  "
                f"{'/'.join(_fmt(v, 0) for v in c['latency_ms']):<15} "
                f"{'/'.join(_fmt(v, 0) for v in c.get('die_thermocouple_c', [])) or '-':<22} "
                f"{_fmt_correction(c.get('correction')):<28} {_fmt_measured(c)}")
            if c["fallbacks"]:
                lines.append(f"    {c['fallbacks']} fallback plan(s)")
        if "commands_audit" in press:
            lines += format_audit(press["commands_audit"])
    return "\n".join(lines)


def _fmt_correction(correction: dict[str, Any] | None) -> str:
    """``+0.42 / 2.31`` (bias / margin, um), "-" without a recorded correction."""
    if not correction:
        return "-"
    return f"{correction['bias_um']:+.2f} / {correction['margin_um']:.2f}"


def _fmt_measured(cycle: dict[str, Any]) -> str:
    """``yes (+1.20)`` (the residual once applied), ``yes (not applied)``, or ``-``."""
    if not cycle.get("measured"):
        return "-"
    residual = cycle.get("measurement_residual_um")
    return f"yes ({residual:+.2f})" if residual is not None else "yes (not applied)"


def _fmt(value: float | None, digits: int = -1) -> str:
    """A number with ``digits`` decimals (-1: as short as exact), "-" for none."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}" if digits >= 0 else f"{value:g}"


def _fmt_stats(stats: dict[str, float]) -> str:
    if not stats.get("n"):
        return "n/a"
    return f"median {stats['median']:.1f} ms, p99 {stats['p99']:.1f} ms (n={stats['n']})"


WAIT_COLORS = {"mpc": "tab:blue", "forced": "tab:orange", "default": "grey"}
WAIT_LABELS = {"mpc": "applied: commanded by the MPC",
               "forced": "applied: forced (disturbance / press)",
               "default": "applied: press default (no valid command)"}


def wait_source(cycle: CycleReport, k: int) -> str:
    """Where wait k's applied time came from: ``forced``, ``default`` or ``mpc``."""
    if "forced" in cycle.wait_sources.get(k, ""):
        return "forced"
    return "default" if cycle.default_waits.get(k) else "mpc"


def _learning_note(cycle: CycleReport) -> str:
    """The correction at the part's first decision and whether the part was measured."""
    c = cycle.correction
    text = ("correction -" if c is None else
            f"correction: bias {c.bias_um:+.2f}, margin {c.margin_um:.2f} um")
    if cycle.measured_max_grain_a_um is not None:
        residual = cycle.measurement_residual_um
        text += ("; measured" if residual is None else f"; measured ({residual:+.2f} um)")
    return text


def plot_run(path: Any, presses: dict[str, PressReport], spec: PartSpec | None = None) -> Any:
    """Plot a run, one row per cycle: the true final grain size, the estimate, their difference.

    Each row also gives the waits applied with their source and the MPC's command.

    Every grain image is on the one fixed scale of ``deepforge_ros.grain_map`` (shared by all
    rows), with field A dashed, an ``x`` on nodes of A above the limit and the limit on the
    colour bar; the differences share one symmetric scale. Saved to ``path`` when given.

    Returns:
        The ``matplotlib.figure.Figure``.

    Raises:
        ValueError: no completed cycle with ground truth in ``presses``.
    """
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from deepforge_ros import plots

    spec = spec or load_spec()
    cycles = [c for p in presses.values() for c in p.cycles.values()
              if layout.N_STROKES in c.truth]
    if not cycles:
        raise ValueError("no completed cycle with ground truth in the bag")
    n = len(cycles)
    fig = Figure(figsize=(15, 3.3 * n + 1.3), layout="constrained")
    grid = fig.add_gridspec(n, 8, width_ratios=(1, 1, 0.06, 0.12, 1, 0.06, 0.12, 1.05))
    fields = []
    for cycle in cycles:
        true = cycle.truth[layout.N_STROKES].data[layout.GRAIN_SIZE]
        pred = cycle.predicted.get(layout.N_STROKES)
        predicted: npt.NDArray[np.float32] = (pred.data[layout.GRAIN_SIZE] if pred is not None
                                              else np.full_like(true, np.nan))
        fields.append((true, predicted))
    diffs = np.array([p - t for t, p in fields])
    lim = float(np.nanmax(np.abs(diffs))) if np.isfinite(diffs).any() else 1.0
    lim = max(0.5, float(np.ceil(lim * 2.0) / 2.0))  # one symmetric scale for every row
    wait_max = layout.WAIT_TIME_S.high
    for i, (cycle, (true, predicted)) in enumerate(zip(cycles, fields, strict=True)):
        last = i == n - 1
        ax_true, ax_pred, ax_diff, ax_wait = (fig.add_subplot(grid[i, j]) for j in (0, 1, 4, 7))
        met = spec.met(true)
        n_over = spec.violations(true)
        final = cycle.predicted.get(layout.N_STROKES)
        u = final.uncertainty if final is not None else None
        bound = (f" ({u.coverage:g} bound {u.grain_a_upper_um:.1f}"
                 f"{', ALARM' if u.mismatch_alarm else ''})" if u is not None else "")
        verdict = "in spec" if met else f"OUT OF SPEC ({n_over} node{'s' * (n_over != 1)})"
        for ax, data, title in (
                (ax_true, true, f"true final grain size (FE plant)\nmax in A "
                                f"{true[spec.mask].max():.1f} um: {verdict}"),
                (ax_pred, predicted, "soft sensor's estimate after the quench\nmax in A "
                                     f"{np.nanmax(predicted[spec.mask]):.1f} um{bound}")):
            image = plots.draw_grain(ax, data, spec)
            ax.set_title(title, fontsize=8)
            plots.node_axes(ax, xlabel=last, ylabel=ax is ax_true)
        diff_image = ax_diff.imshow(predicted - true, origin="lower", aspect="auto",
                                    cmap="RdBu_r", vmin=-lim, vmax=lim)
        plots.outline_field_a(ax_diff, spec)
        ax_diff.set_title("soft sensor - true (um)", fontsize=8)
        plots.node_axes(ax_diff, xlabel=last, ylabel=False)
        if i == 0:
            plots.grain_colorbar(fig, image, spec, cax=fig.add_subplot(grid[:, 2]))
            bar = fig.colorbar(diff_image, cax=fig.add_subplot(grid[:, 5]))
            bar.set_label("soft sensor - true (um), all rows", fontsize=8)
            bar.ax.tick_params(labelsize=7)
        steps = range(1, layout.N_STROKES + 1)
        waits = [cycle.applied_waits_s.get(k, 0.0) for k in steps]
        sources = [wait_source(cycle, k) for k in steps]
        x = np.arange(layout.N_STROKES)
        ax_wait.bar(x, waits, color=[WAIT_COLORS[s] for s in sources], width=0.6)
        for xi, wait in zip(x, waits, strict=True):
            ax_wait.text(float(xi), wait + 1.0, f"{wait:g}", ha="center", fontsize=7)
        commanded = [(xi, c.wait_time_s) for xi, k in zip(x, steps, strict=True)
                     if (c := cycle.commands.get(k)) is not None]
        if commanded:
            ax_wait.plot(*zip(*commanded, strict=True), linestyle="none", marker="_",
                         markersize=26, markeredgewidth=2.2, color="black")
        ax_wait.set_xticks(x, [f"wait {k}" for k in steps], fontsize=7)
        ax_wait.set_ylim(0.0, wait_max + 6.0)
        ax_wait.set_yticks(range(0, int(wait_max) + 1, 10))
        ax_wait.tick_params(labelsize=7)
        ax_wait.set_ylabel("wait time (s)", fontsize=8)
        ax_wait.grid(axis="y", alpha=0.3)
        ax_wait.set_title("waits: applied (bar), MPC's command (black line)", fontsize=8)
        scenario = cycle.scenario if len(cycle.scenario) <= 44 else cycle.scenario[:43] + "~"
        ax_true.annotate(f"{cycle.workpiece_id}\n{scenario}\n{_learning_note(cycle)}",
                         (-0.34, 0.5), xycoords="axes fraction", rotation=90, ha="center",
                         va="center", fontsize=7)
    handles = [*plots.legend_handles(spec),
               *(Patch(color=WAIT_COLORS[s], label=WAIT_LABELS[s]) for s in WAIT_COLORS),
               Line2D([], [], linestyle="none", marker="_", markersize=14,
                            markeredgewidth=2.2, color="black", label="MPC's command")]
    fig.legend(handles=handles, loc="outside lower center", ncols=3, fontsize=8)
    fig.suptitle("deepforge run: final grain size per part (node grid: axis at the left, "
                 "lower die at the bottom) and the waits applied", fontsize=10)
    if path is not None:
        fig.savefig(path, dpi=100)
    return fig
