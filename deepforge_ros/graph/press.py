"""The press's side of the timing rule: which wait-time commands it applies.

The press starts wait k with the plan it has (the latest accepted plan's entry for k, else its
safe default) and ends it at start + the latest accepted ``wt_k``. A command is applied only if
it is for the workpiece on the press and for the wait now running (or about to run), finite,
consistent with its own plan, within the press's bounds, and not too late (its wait must still
lie ahead). Anything else is rejected with a reason and changes nothing: the press never
receives an unsafe command.

With a ``CommandVerifier`` (the public keys of the controllers the press trusts) a command must
first prove where it comes from: unsigned, unknown key, bad signature (a changed field) and a
replayed sequence number are all refused before any other check (``UNAUTHENTICATED`` starts
the reason). Without one, the press applies unsigned commands, and says so
(``NOT_AUTHENTICATED_WARNING``).

``wait_end_detail`` / ``parse_wait_end_detail`` write and read the ``WAIT_END`` event's detail:
where the applied wait came from and the commands rejected meanwhile, so the part's record
holds both.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

from deepforge_ros import layout
from deepforge_ros.graph.auth import CommandVerifier
from deepforge_ros.graph.data import Command

UNAUTHENTICATED = "not authenticated: "
NOT_AUTHENTICATED_WARNING = "commands are not authenticated"
REJECTED_MARK = "; rejected commands: "
MAX_REJECTIONS_RECORDED = 20


@dataclass(frozen=True)
class PressLimits:
    """What the press accepts (node parameters of the same names)."""

    min_wait_s: float = layout.WAIT_TIME_S.low
    max_wait_s: float = layout.WAIT_TIME_S.high
    default_wait_s: float = 10.0  # the nominal recipe: applied when no valid command arrived

    def __post_init__(self) -> None:
        if not (0.0 < self.min_wait_s <= self.default_wait_s <= self.max_wait_s):
            raise ValueError(f"need 0 < min_wait_s <= default_wait_s <= max_wait_s, got "
                             f"{self.min_wait_s}, {self.default_wait_s}, {self.max_wait_s}")


@dataclass
class WaitPlan:
    """The wait the press is running."""

    workpiece_id: str
    stroke_index: int
    wait_time_s: float
    is_default: bool
    source: str  # "default", "plan of command k", "command k", "forced: ..."
    forced: bool = False  # fixed by the cell (e.g. a stalled handler): commands cannot move it


class CommandGate:
    """Validates commands against the workpiece and wait in progress."""

    def __init__(self, limits: PressLimits | None = None,
                 verifier: CommandVerifier | None = None) -> None:
        self.limits = limits or PressLimits()
        self.verifier = verifier
        self.workpiece_id = ""
        self.stroke_index = 0
        self.wait: WaitPlan | None = None
        self._plan: dict[int, float] = {}  # provisional waits from the latest accepted command

    def new_workpiece(self, workpiece_id: str) -> None:
        """A new part is on the press: forget the previous part's wait and plan."""
        self.workpiece_id = workpiece_id
        self.stroke_index = 0
        self.wait = None
        self._plan = {}

    def begin_stroke(self, k: int) -> None:
        """Stroke k starts: commands for wait k are now expected."""
        self.stroke_index = k
        self.wait = None

    def begin_wait(self, k: int) -> WaitPlan:
        """Wait k starts with the plan the press has."""
        planned = self._plan.get(k)
        if planned is not None:
            self.wait = WaitPlan(self.workpiece_id, k, planned, False,
                                 f"plan of an earlier command for wait {k}")
        else:
            self.wait = WaitPlan(self.workpiece_id, k, self.limits.default_wait_s, True,
                                 "default")
        return self.wait

    def force_wait(self, wait_time_s: float, reason: str) -> WaitPlan:
        """Fix the running wait from the cell itself: a disturbance the controller must live with.

        Commands for it are still checked and their plan kept for later waits.

        Raises:
            RuntimeError: no wait is running.
        """
        if self.wait is None:
            raise RuntimeError("force_wait() outside a wait")
        self.wait = WaitPlan(self.workpiece_id, self.wait.stroke_index, float(wait_time_s),
                             False, f"forced: {reason}", forced=True)
        return self.wait

    def check(self, command: Command, elapsed_s: float | None) -> str | None:
        """Why ``command`` must be rejected (None = acceptable).

        Args:
            command: the received command.
            elapsed_s: time since the current wait began, None before it began.
        """
        lim = self.limits
        if command.workpiece_id != self.workpiece_id:
            return (f"command for workpiece {command.workpiece_id!r}, the press holds "
                    f"{self.workpiece_id!r}")
        if command.stroke_index != self.stroke_index:
            return (f"command for wait {command.stroke_index}, the press is at stroke "
                    f"{self.stroke_index}")
        values = (command.wait_time_s, *command.planned_wait_times_s)
        if not all(isinstance(v, float | int) and math.isfinite(v) for v in values):
            return f"non-finite wait time in {values}"
        if command.planned_wait_times_s and command.planned_wait_times_s[0] != command.wait_time_s:
            return (f"wait_time_s {command.wait_time_s} differs from its plan's first entry "
                    f"{command.planned_wait_times_s[0]}")
        expected = layout.N_STROKES - command.stroke_index + 1
        if command.planned_wait_times_s and len(command.planned_wait_times_s) != expected:
            return (f"plan has {len(command.planned_wait_times_s)} waits, wait "
                    f"{command.stroke_index} needs {expected}")
        for value in values:
            if not lim.min_wait_s <= value <= lim.max_wait_s:
                return (f"wait {value} s outside the press's bounds [{lim.min_wait_s}, "
                        f"{lim.max_wait_s}] s")
        forced = self.wait is not None and self.wait.forced
        if elapsed_s is not None and command.wait_time_s <= elapsed_s and not forced:
            return (f"too late: wait {command.wait_time_s} s commanded after {elapsed_s:.2f} s "
                    "of it had passed")
        return None

    @property
    def authenticated(self) -> bool:
        """Whether commands must prove their origin (public keys configured)."""
        return self.verifier is not None

    def authenticate(self, command: Command, now_ns: int | None = None) -> str | None:
        """Why ``command`` is not the trusted controller's (None: it is, or no keys are set).

        Accepting it uses up its sequence number.
        """
        if self.verifier is None:
            return None
        reason = self.verifier.verify(command, now_ns)
        return None if reason is None else UNAUTHENTICATED + reason

    def offer(self, command: Command, elapsed_s: float | None, now_ns: int | None = None
              ) -> str | None:
        """Apply ``command`` if it is authentic and acceptable.

        Args:
            command: the received command.
            elapsed_s: time since the current wait began, None before it began.
            now_ns: the press's clock, for the stamp window of signed commands.

        Returns:
            The rejection reason, or None when the command was applied.
        """
        reason = self.authenticate(command, now_ns) or self.check(command, elapsed_s)
        if reason is not None:
            return reason
        k = command.stroke_index
        self._plan = {k + i: float(w) for i, w in
                      enumerate(command.planned_wait_times_s or (command.wait_time_s,))}
        if self.wait is not None and self.wait.stroke_index == k and not self.wait.forced:
            origin = (f" (key {command.key_id}, sequence {command.sequence})"
                      if self.verifier is not None else "")
            self.wait = WaitPlan(self.workpiece_id, k, float(command.wait_time_s), False,
                                 f"command for wait {k}{origin}")
        return None


def is_authentication_failure(reason: str | None) -> bool:
    """Whether a rejection reason of ``CommandGate.offer`` is a failed authentication."""
    return bool(reason) and str(reason).startswith(UNAUTHENTICATED)


def wait_end_detail(source: str, rejections: Sequence[str]) -> str:
    """The detail of a ``WAIT_END`` event: where the wait came from, and rejected commands.

    ``source`` is the press's own words; the reasons of the commands rejected since the last
    such event follow as a JSON list after ``REJECTED_MARK`` (at most
    ``MAX_REJECTIONS_RECORDED``, then a count of the rest).
    """
    if not rejections:
        return source
    kept = [r[:300] for r in rejections[:MAX_REJECTIONS_RECORDED]]
    if len(rejections) > len(kept):
        kept.append(f"... and {len(rejections) - len(kept)} more")
    return f"{source}{REJECTED_MARK}{json.dumps(kept)}"


def parse_wait_end_detail(detail: str) -> tuple[str, list[str]]:
    """Split a detail written by ``wait_end_detail`` into (source, rejection reasons).

    The source part comes first and is the press's own text, so the first mark is the press's.
    """
    head, mark, tail = detail.partition(REJECTED_MARK)
    if not mark:
        return detail, []
    try:
        reasons = json.loads(tail)
    except ValueError:
        return head, [f"unreadable rejection record: {tail[:200]}"]
    if not isinstance(reasons, list):
        return head, [f"unreadable rejection record: {tail[:200]}"]
    return head, [str(r) for r in reasons]
