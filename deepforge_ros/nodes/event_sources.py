"""Where a node's press events come from, for its ``/diagnostics``.

Only the press publishes ``press/events``. rclpy's message info in Jazzy carries no publisher
GID, so single events cannot be attributed; what can be seen is (1) the graph: every
publisher on the node's events topic, by node name, and (2) the event stream itself: the
``CycleTracker`` counts what a real press never produces (announced workpieces that never
started forging, events for workpieces it does not track). Either is reported: a second
publisher as ERROR, anomalies in the stream as WARN for ``hold_s`` after the last one.
"""

from __future__ import annotations

import time
from typing import Any

from deepforge_ros.graph import topics
from deepforge_ros.graph.cycle import CycleTracker
from deepforge_ros.nodes.common import ERROR, WARN, publisher_names

HOLD_S = 60.0  # a stream anomaly stays on /diagnostics this long (wall time)


class EventSourceMonitor:
    """Judges the sources of one node's press events (call ``status`` per diagnostics tick)."""

    def __init__(self, node: Any, tracker: CycleTracker, hold_s: float = HOLD_S) -> None:
        self.node = node
        self.tracker = tracker
        self.hold_s = hold_s
        self.topic = node.resolve_topic_name(topics.PRESS_EVENTS.name)
        self._seen = dict(tracker.anomalies)
        self._last_anomaly: float | None = None
        self._last_text = ""

    def publishers(self) -> list[str]:
        """The nodes publishing on the events topic (fully qualified names)."""
        return publisher_names(self.node, self.topic)

    def values(self) -> dict[str, Any]:
        """/diagnostics key-values: publisher count, the tracker's anomaly counts, idle cycles."""
        return {"event_publishers": len(self.publishers()), **self.tracker.anomalies,
                "announced_never_started": len(self.tracker.idle)}

    def status(self, now: float | None = None) -> tuple[int, str] | None:
        """(level, message) while something is wrong with the event sources, else None."""
        now = time.monotonic() if now is None else now
        publishers = self.publishers()
        counts = self.tracker.anomalies
        if counts != self._seen:
            news = {k: counts[k] - self._seen.get(k, 0) for k in counts
                    if counts[k] != self._seen.get(k, 0)}
            self._seen = dict(counts)
            self._last_anomaly = now
            self._last_text = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in news.items())
        if len(publishers) > 1:
            return ERROR, (f"{len(publishers)} publishers on {self.topic} "
                           f"({', '.join(publishers)}): only the press may publish its events")
        if self._last_anomaly is not None and now - self._last_anomaly <= self.hold_s:
            return WARN, (f"unexpected press events ({self._last_text}; "
                          f"{len(self.tracker.idle)} announced workpieces never started): "
                          "a second event source?")
        return None
