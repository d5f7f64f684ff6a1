"""The recorded sample run that ships in bags/sample: an independent reader decodes it, and it
holds a complete paper-case cycle."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from deepforge_ros import layout
from deepforge_ros.commands.run import bag_messages
from deepforge_ros.io import run_report
from deepforge_ros.spec import load_spec

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample"


def test_rosbags_decodes_every_message_of_the_sample() -> None:
    from rosbags.highlevel import AnyReader

    with AnyReader([SAMPLE]) as reader:
        counts = Counter()
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            counts[connection.msgtype] += 1
    assert counts["deepforge_msgs/msg/WaitTimeCommand"] == 3
    assert counts["deepforge_msgs/msg/PressEvent"] == 11
    assert sum(counts.values()) == sum(1 for _ in bag_messages(SAMPLE))


def test_the_sample_holds_the_paper_case_restored_by_the_mpc() -> None:
    [press] = run_report.read_run(bag_messages(SAMPLE)).values()
    [cycle] = press.cycles.values()
    assert cycle.quenched and cycle.applied_waits_s[1] == 30.0  # the forced first wait
    assert [cycle.commands[k].wait_time_s for k in (2, 3)] == [cycle.applied_waits_s[k]
                                                             for k in (2, 3)]
    assert load_spec().met(cycle.truth[3].data[layout.GRAIN_SIZE])
