"""What happened in a recorded run, read back from its bag: per press (namespace) and cycle,
the waits commanded and applied, the soft sensor's fields against the plant's ground truth, the
part's verdict on the true final field, and the latencies seen by the recorder.

Latency here is the recorder's receive time of the command for wait k minus that of the
STROKE_START k event: event delivery, contour extraction, the MPC's solve and the command's
delivery, all timed by one clock in one process.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from deepforge_ros import layout
from deepforge_ros.graph import topics
from deepforge_ros.graph.data import Command, Event, Fields, Phase, Source
from deepforge_ros.spec import PartSpec, load_spec

NS = 1_000_000_000


@dataclass
class CycleReport:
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
    quenched: bool = False
    aborted: bool = False

    def summary(self, spec: PartSpec) -> dict[str, Any]:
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
            "quenched": self.quenched, "aborted": self.aborted,
        }
        if final_true is not None:
            grain = final_true.data[layout.GRAIN_SIZE]
            out["true_max_grain_a_um"] = float(grain[spec.mask].max())
            out["spec_met"] = spec.met(grain)
            out["violating_nodes"] = spec.violations(grain)
        if final_pred is not None:
            out["predicted_max_grain_a_um"] = float(final_pred.data[layout.GRAIN_SIZE][
                spec.mask].max())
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
    namespace: str
    cycles: dict[str, CycleReport] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)


def read_run(messages: Iterable[tuple[str, str, bytes, int]]) -> dict[str, PressReport]:
    """Group a run's messages (topic, type, cdr, log time ns) by press and cycle."""
    from rclpy.serialization import deserialize_message

    from deepforge_ros.io.msg_types import message_class
    from deepforge_ros.nodes import convert

    presses: dict[str, PressReport] = {}
    classes: dict[str, Any] = {}
    for topic_name, type_name, cdr, log_ns in messages:
        split = topics.split_name(topic_name)
        if split is None or split[1].startswith("/"):
            continue  # /clock, /diagnostics (shared by every press of the domain), others
        namespace, name = split
        press = presses.setdefault(namespace, PressReport(namespace))
        press.counts[name] = press.counts.get(name, 0) + 1
        if name not in (topics.PRESS_EVENTS.name, topics.WAIT_TIME_CMD.name,
                        topics.FIELDS.name, topics.GROUND_TRUTH.name):
            continue
        cls = classes.setdefault(type_name, message_class(type_name))
        msg = deserialize_message(cdr, cls)
        if name == topics.PRESS_EVENTS.name:
            _apply_event(press, convert.event_from_msg(msg), log_ns)
        elif name == topics.WAIT_TIME_CMD.name:
            command = convert.command_from_msg(msg)
            cycle = press.cycles.setdefault(command.workpiece_id,
                                            CycleReport(command.workpiece_id))
            k = command.stroke_index
            cycle.commands.setdefault(k, command)  # the first command for a wait is the decision
            if k in cycle.stroke_start_log_ns and k not in cycle.latency_ms:
                cycle.latency_ms[k] = (log_ns - cycle.stroke_start_log_ns[k]) / 1e6
        else:
            fields = convert.fields_from_msg(msg)
            cycle = press.cycles.setdefault(fields.workpiece_id, CycleReport(fields.workpiece_id))
            target = cycle.truth if fields.source == Source.GROUND_TRUTH else cycle.predicted
            target[fields.stroke_index] = fields
    return presses


def _apply_event(press: PressReport, event: Event, log_ns: int) -> None:
    cycle = press.cycles.setdefault(event.workpiece_id, CycleReport(event.workpiece_id))
    if event.phase == Phase.TRANSPORT_START:
        cycle.scenario = event.detail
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
        out["presses"][namespace or "/"] = {
            "cycles": cycles, "message_counts": press.counts,
            "spec_met": sum(bool(c.get("spec_met")) for c in cycles),
            "latency_ms": _stats(latencies),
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
                     "grain A: MPC pred / soft sensor / true (um)  spec  latency (ms)")
        for c in press["cycles"]:
            applied = "/".join(_fmt(w) for w in c["waits_applied_s"])
            commanded = "/".join(_fmt(w) for w in c["waits_commanded_s"])
            mpc = next((v for v in reversed(c["mpc_predicted_max_grain_a_um"]) if v is not None),
                       None)  # the last decision's prediction of the final field
            lines.append(
                f"  {c['workpiece_id']:<{width}} {applied:<19} {commanded:<18} "
                f"{_fmt(mpc, 1):>6} / {_fmt(c.get('predicted_max_grain_a_um'), 1):>6} / "
                f"{_fmt(c.get('true_max_grain_a_um'), 1):>6}              "
                f"{'met ' if c.get('spec_met') else 'MISS'}  "
                f"{'/'.join(_fmt(v, 0) for v in c['latency_ms'])}")
            if c["fallbacks"]:
                lines.append(f"    {c['fallbacks']} fallback plan(s)")
    return "\n".join(lines)


def _fmt(value: float | None, digits: int = -1) -> str:
    """A number with ``digits`` decimals (-1: as short as exact), "-" for none."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}" if digits >= 0 else f"{value:g}"


def _fmt_stats(stats: dict[str, float]) -> str:
    if not stats.get("n"):
        return "n/a"
    return f"median {stats['median']:.1f} ms, p99 {stats['p99']:.1f} ms (n={stats['n']})"


def plot_run(path: Any, presses: dict[str, PressReport], spec: PartSpec | None = None) -> None:
    """Per cycle: true final grain size, the soft sensor's prediction, their difference
    (field A outlined), and the waits applied."""
    import matplotlib.pyplot as plt

    from deepforge_ros.plots import outline_field_a

    spec = spec or load_spec()
    cycles = [c for p in presses.values() for c in p.cycles.values()
              if layout.N_STROKES in c.truth]
    if not cycles:
        raise ValueError("no completed cycle with ground truth in the bag")
    fig, axes = plt.subplots(len(cycles), 4, figsize=(13, 3.6 * len(cycles)), squeeze=False)
    for row, cycle in zip(axes, cycles, strict=True):
        true = cycle.truth[layout.N_STROKES].data[layout.GRAIN_SIZE]
        pred = cycle.predicted.get(layout.N_STROKES)
        predicted: npt.NDArray[np.float32] = (pred.data[layout.GRAIN_SIZE] if pred is not None
                                              else np.full_like(true, np.nan))
        vmin, vmax = float(np.nanmin([true.min(), np.nanmin(predicted)])), float(
            np.nanmax([true.max(), np.nanmax(predicted)]))
        for ax, data, title in ((row[0], true, "true final grain size (um)"),
                                (row[1], predicted, "soft sensor (um)")):
            image = ax.imshow(data, origin="lower", aspect="auto", cmap="inferno", vmin=vmin,
                              vmax=vmax)
            fig.colorbar(image, ax=ax, fraction=0.08)
            outline_field_a(ax, spec)
            ax.set_title(title, fontsize=9)
        diff = predicted - true
        lim = float(np.nanmax(np.abs(diff))) if np.isfinite(diff).any() else 1.0
        image = row[2].imshow(diff, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-lim,
                              vmax=lim)
        fig.colorbar(image, ax=row[2], fraction=0.08)
        outline_field_a(row[2], spec, "black")
        row[2].set_title("soft sensor - true (um)", fontsize=9)
        waits = [cycle.applied_waits_s.get(k, 0.0) for k in range(1, layout.N_STROKES + 1)]
        colors = ["tab:orange" if "forced" in cycle.wait_sources.get(k, "")
                  else "grey" if cycle.default_waits.get(k) else "tab:blue"
                  for k in range(1, layout.N_STROKES + 1)]
        row[3].bar(["wt1", "wt2", "wt3"], waits, color=colors)
        met = spec.met(true)
        row[3].set_title(f"waits applied (s): {'in spec' if met else 'OUT OF SPEC'}, "
                         f"max A {true[spec.mask].max():.1f} um", fontsize=9)
        row[0].set_ylabel(f"{cycle.workpiece_id}\n{cycle.scenario[:40]}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
