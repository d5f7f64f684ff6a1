"""Did the press apply what the controller commanded? A recorded run's check.

The run report and ``deepforge replay --rerun`` run it.

Inputs are the recorded wait-time commands and press events of one press. The controller's
commands are, with the controller's public key(s), the ones whose signature verifies, each
sequence number once (``deepforge_ros.graph.auth``); every other recorded command is listed as
foreign, with the reason. Without keys nothing proves where a command came from: the first
command for a wait counts as the controller's, and a later, different one for the same wait is
listed as foreign (a controller decides each wait once).

Each ``WAIT_END`` says what the press applied and where it came from (``wait_end_detail``).
A wait the cell forced is not compared. Otherwise the wait the controller asked for is the entry
for it in the plan of its latest command for this or an earlier wait of the part; an applied
wait that differs from it, or one applied from a command when the controller sent none, is a
difference. The commands the press rejected (recorded in the same detail) are listed too. The
run is clean only with no difference, no rejection and no foreign command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from deepforge_ros.graph.auth import CommandVerifier, PublicKeys
from deepforge_ros.graph.data import Command, Event, Phase
from deepforge_ros.graph.press import parse_wait_end_detail


@dataclass
class CommandAudit:
    """Collects one press's commands and events (any order), then ``result()``."""

    keys: PublicKeys | None = None
    controller: dict[tuple[str, int], Command] = field(default_factory=dict)
    foreign: list[tuple[Command, str]] = field(default_factory=list)
    wait_ends: dict[tuple[str, int], Event] = field(default_factory=dict)
    rejected: list[tuple[str, int, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._verifier = CommandVerifier(self.keys, window=None) if self.keys else None

    @property
    def authenticated(self) -> bool:
        """Whether commands are verified with public keys (else the first one per wait counts)."""
        return self._verifier is not None

    def on_command(self, command: Command) -> bool:
        """Record a command, in recorded order.

        Returns:
            True if it counts as the controller's: the first one for its wait, for the report's
            latency and decision columns.
        """
        key = (command.workpiece_id, command.stroke_index)
        first = key not in self.controller
        if self._verifier is not None:
            reason = self._verifier.verify(command)
            if reason is not None:
                self.foreign.append((command, reason))
                return False
            self.controller[key] = command  # the press applies the latest authentic one
            return first
        if first:
            self.controller[key] = command
            return True
        known = self.controller[key]
        if (known.wait_time_s, known.planned_wait_times_s) != (command.wait_time_s,
                                                               command.planned_wait_times_s):
            self.foreign.append((command, "a second, different command for this wait "
                                 "(unauthenticated: which one is the controller's cannot be "
                                 "proven)"))
        return False

    def on_event(self, event: Event) -> None:
        """Record a press event: each WAIT_END, and the rejected commands its detail lists."""
        if event.phase not in (Phase.WAIT_END, Phase.QUENCH):
            return
        if event.phase == Phase.WAIT_END:
            self.wait_ends[(event.workpiece_id, event.stroke_index)] = event
        _, reasons = parse_wait_end_detail(event.detail)
        self.rejected += [(event.workpiece_id, event.stroke_index, r) for r in reasons]

    def expected_wait(self, workpiece_id: str, k: int) -> tuple[float | None, int | None]:
        """The controller's wait k for a part, from its latest command for wait k or earlier.

        Returns:
            (seconds, the stroke of the command it is from), or (None, None) if it sent none.
        """
        for j in range(k, 0, -1):
            command = self.controller.get((workpiece_id, j))
            if command is None:
                continue
            plan = command.planned_wait_times_s or (command.wait_time_s,)
            if k - j < len(plan):
                return float(plan[k - j]), j
        return None, None

    def check_wait(self, event: Event) -> dict[str, Any]:
        """Compare the wait a WAIT_END applied with the one the controller commanded.

        Returns:
            JSON-ready: the part, the stroke, the applied and expected seconds, the source the
            press named, a status ("ok", "differs", "default" or "forced") and a note.
        """
        wp, k = event.workpiece_id, event.stroke_index
        source, _ = parse_wait_end_detail(event.detail)
        expected, origin = self.expected_wait(wp, k)
        out: dict[str, Any] = {"workpiece_id": wp, "stroke_index": k,
                               "applied_s": event.wait_time_s, "expected_s": expected,
                               "source": source}
        if "forced:" in source:
            out.update(status="forced", note="fixed by the cell, not by a command")
        elif expected is None:
            if event.wait_time_is_default or source.startswith("from default"):
                out.update(status="default", note="no command from the controller")
            else:
                out.update(status="differs", note=f"the press applied {event.wait_time_s:g} s "
                           f"from a command the controller did not send ({source})")
        elif math.isclose(event.wait_time_s, expected, rel_tol=0.0, abs_tol=1e-9):
            out.update(status="ok", note=f"as commanded for wait {origin}")
        else:
            out.update(status="differs", note=f"the press applied {event.wait_time_s:g} s, the "
                       f"controller commanded {expected:g} s (its command for wait {origin})")
        return out

    def result(self) -> dict[str, Any]:
        """JSON-ready: every wait's check, the differences, rejections and foreign commands."""
        waits = [self.check_wait(e) for _, e in sorted(self.wait_ends.items())]
        differences = [f"{w['workpiece_id']} wait {w['stroke_index']}: {w['note']}"
                       for w in waits if w["status"] == "differs"]
        foreign = [{"workpiece_id": c.workpiece_id, "stroke_index": c.stroke_index,
                    "wait_time_s": c.wait_time_s, "key_id": c.key_id, "sequence": c.sequence,
                    "reason": reason} for c, reason in self.foreign]
        rejected = [{"workpiece_id": wp, "stroke_index": k, "reason": reason}
                    for wp, k, reason in self.rejected]
        return {"authenticated": self.authenticated,
                "trusted_keys": sorted(self.keys or {}), "waits": waits,
                "differences": differences, "rejected": rejected, "foreign_commands": foreign,
                "ok": not differences and not rejected and not foreign}


def format_audit(result: dict[str, Any], indent: str = "  ") -> list[str]:
    """Lines for a terminal: one headline, then each difference, rejection and foreign command."""
    how = (f"verified with key(s) {', '.join(result['trusted_keys'])}"
           if result["authenticated"] else "NOT verified (no public key given)")
    n = len(result["waits"])
    lines = [f"{indent}applied waits vs the controller's commands ({how}): "
             + ("no wait recorded" if result["ok"] and not n else
                "all as commanded" if result["ok"] else
                f"{len(result['differences'])} of {n} waits differ, "
                f"{len(result['rejected'])} command(s) rejected by the press, "
                f"{len(result['foreign_commands'])} foreign command(s) recorded")]
    lines += [f"{indent}  DIFFERS: {d}" for d in result["differences"]]
    lines += [f"{indent}  rejected ({r['workpiece_id']} wait {r['stroke_index']}): "
              f"{r['reason']}" for r in result["rejected"]]
    lines += [f"{indent}  foreign command ({c['workpiece_id'][:60]} wait {c['stroke_index']}, "
              f"{c['wait_time_s']:g} s): {c['reason']}" for c in result["foreign_commands"]]
    return lines
