"""Who publishes on the recorded topics: counts, the recorder's lines and its warnings.

Plain Python (no rclpy): ``recorder_node`` feeds it what its subscriptions see, from two
sources. Polling reads how many publishers each subscription is matched to now; the middleware's
matched events also say how many were matched since the last event, so a publisher that joins,
publishes and leaves between two polls (a forger's few milliseconds) still counts.

What comes out is bounded whatever another participant does: a line when a topic's count
changes (``graph.topics.recorder_matched_line``; the first at once, then at most one per topic
per ``line_period_s``, with the latest count), a warning when a topic had more distinct
publishers than the contract gives it (at most one per topic per ``warn_period_s``, with the
most seen since the last one), and the topics with such a surplus in the last ``hold_s`` for the
recorder's ``/diagnostics`` status.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from deepforge_ros.graph.topics import recorder_matched_line

LINE_PERIOD_S = 1.0
WARN_PERIOD_S = 10.0
HOLD_S = 30.0


@dataclass
class _Topic:
    expected: int  # publishers the contract gives the topic; 0: any number
    current: int = 0
    printed: int = 0  # the count the last line said (0 before any line)
    printed_at: float = -math.inf
    surplus: int = 0  # the most distinct publishers seen above ``expected`` since the warning
    surplus_at: float = -math.inf  # when a surplus was last seen
    warned_at: float = -math.inf


def surplus_text(topic: str, count: int, expected: int) -> str:
    """One line: a topic with more publishers than the contract has."""
    return (f"{topic} has {count} publishers, the contract {expected}: another participant "
            "publishes on it")


class PublisherWatch:
    """The publisher counts of the recorded topics (module docstring).

    Args:
        expected: per topic (absolute name), the publishers the contract gives it (0: any).
        line_period_s, warn_period_s, hold_s: the bounds on lines, warnings and the status.
    """

    def __init__(self, expected: Mapping[str, int], line_period_s: float = LINE_PERIOD_S,
                 warn_period_s: float = WARN_PERIOD_S, hold_s: float = HOLD_S) -> None:
        self.topics = {name: _Topic(int(n)) for name, n in expected.items()}
        self.line_period_s = line_period_s
        self.warn_period_s = warn_period_s
        self.hold_s = hold_s

    def observe(self, topic: str, current: int, distinct: int | None = None,
                now: float = 0.0) -> None:
        """``current`` publishers now; ``distinct`` (>= current) seen since the last report."""
        t = self.topics[topic]
        t.current = int(current)
        seen = max(t.current, int(distinct) if distinct is not None else 0)
        if t.expected and seen > t.expected:
            t.surplus = max(t.surplus, seen)
            t.surplus_at = now

    def drain(self, now: float) -> tuple[list[str], list[str]]:
        """The lines to print and the warnings to log now (each within its bound)."""
        lines, warnings = [], []
        for name, t in self.topics.items():
            if t.current != t.printed and now - t.printed_at >= self.line_period_s:
                lines.append(recorder_matched_line(name, t.current))
                t.printed, t.printed_at = t.current, now
            if t.surplus and now - t.warned_at >= self.warn_period_s:
                warnings.append(surplus_text(name, t.surplus, t.expected))
                t.warned_at, t.surplus = now, 0
        return lines, warnings

    def recent_surplus(self, now: float) -> list[str]:
        """The topics that had more publishers than the contract in the last ``hold_s``."""
        return [f"{name} had more publishers than the contract's {t.expected}"
                for name, t in self.topics.items() if now - t.surplus_at <= self.hold_s]

    def counts(self) -> dict[str, int]:
        """The publishers each topic is matched to now."""
        return {name: t.current for name, t in self.topics.items()}
