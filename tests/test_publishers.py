"""graph.publishers.PublisherWatch: the recorder's publisher counts, lines and warnings, with
their bounds (plain Python; the recorder's side across processes is in test_recorder_node)."""

from __future__ import annotations

from deepforge_ros.graph.publishers import PublisherWatch
from deepforge_ros.graph.topics import parse_recorder_matched_line, recorder_matched_line

FIELDS = "/press1/deepforge/fields"
DIAG = "/diagnostics"


def watch() -> PublisherWatch:
    return PublisherWatch({FIELDS: 1, DIAG: 0}, line_period_s=1.0, warn_period_s=10.0,
                          hold_s=30.0)


def test_the_first_match_is_said_at_once_later_changes_at_most_once_a_second() -> None:
    w = watch()
    assert w.drain(0.0) == ([], [])  # nothing matched yet: no line
    w.observe(FIELDS, 1, now=0.0)
    assert w.drain(0.0) == ([recorder_matched_line(FIELDS, 1)], [])
    for i, count in enumerate((0, 1, 0, 1, 0)):  # a publisher toggled ten times a second
        w.observe(FIELDS, count, now=0.1 * (i + 1))
        assert w.drain(0.1 * (i + 1)) == ([], [])
    assert w.drain(1.0) == ([recorder_matched_line(FIELDS, 0)], [])  # the latest count
    assert w.drain(5.0) == ([], []) and w.counts() == {FIELDS: 0, DIAG: 0}


def test_a_publisher_seen_only_by_the_matched_events_is_a_warning_once_per_period() -> None:
    w = watch()
    w.observe(FIELDS, 1, now=0.0)
    w.drain(0.0)
    w.observe(FIELDS, 1, distinct=2, now=0.5)  # one came and went between two reports
    lines, warnings = w.drain(0.5)
    assert lines == [] and warnings == [
        f"{FIELDS} has 2 publishers, the contract 1: another participant publishes on it"]
    for t in range(1, 10):  # more of them: no more warnings within the period
        w.observe(FIELDS, 1, distinct=3, now=0.5 + t)
        assert w.drain(0.5 + t)[1] == []
    assert w.drain(10.5)[1] == [f"{FIELDS} has 3 publishers, the contract 1: another "
                                "participant publishes on it"]  # the most seen since
    assert w.drain(30.0)[1] == []  # nothing new
    assert w.recent_surplus(39.0) == [f"{FIELDS} had more publishers than the contract's 1"]
    assert w.recent_surplus(40.0) == []  # 30 s after the last one


def test_topics_any_number_may_publish_on_never_warn() -> None:
    w = watch()
    w.observe(DIAG, 7, distinct=12, now=0.0)
    lines, warnings = w.drain(0.0)
    assert lines == [recorder_matched_line(DIAG, 7)] and warnings == []
    assert w.recent_surplus(0.0) == []


def test_the_recorders_line_reads_back_as_its_topic_and_count() -> None:
    assert parse_recorder_matched_line(recorder_matched_line(FIELDS, 3)) == (FIELDS, 3)
    for other in ("recording to /tmp/bag", "[INFO] [recorder]: recording 12 topics to x.mcap",
                  f"recording {FIELDS} from two publisher(s)", ""):
        assert parse_recorder_matched_line(other) is None
