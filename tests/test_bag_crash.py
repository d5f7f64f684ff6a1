"""A writer process killed with SIGKILL: its bag stays readable (by our reader, the mcap library
and rosbags) up to the last complete chunk, and it loses at most about one flush period."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

from deepforge_msgs.msg import PressEvent
from mcap.reader import make_reader
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader

from deepforge_ros.io.bag import BagReader

ROOT = Path(__file__).resolve().parents[1]
FLUSH_PERIOD_S = 0.25
WRITE_PERIOD_S = 0.005  # the writer process's pace
RUN_S = 1.2


def test_sigkill_loses_at_most_one_flush_period(tmp_path: Path) -> None:
    directory = tmp_path / "bag"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.procs.bag_procs", "write", str(directory),
         str(FLUSH_PERIOD_S)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        started = proc.stdout.readline().strip()
        assert started == "started", proc.stderr.read() if proc.stderr else ""
        time.sleep(RUN_S)
        proc.send_signal(signal.SIGKILL)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    written = [tuple(int(x) for x in line.split()) for line in out.splitlines()
               if len(line.split()) == 2]
    assert len(written) > 100, err  # it really was writing when it was killed
    last_written_ns = written[-1][1]

    with BagReader(directory) as reader:
        summary = reader.summary
        kept = list(reader.messages())
    assert not summary.finalized and not summary.has_metadata_yaml
    assert summary.notes  # says that the file was not finalized
    # What survived is the written sequence from its start, without a gap, byte for byte.
    assert 0 < len(kept) <= len(written)
    assert [m.log_time_ns for m in kept] == [t for _, t in written[:len(kept)]]
    # (decoded, not compared as bytes: CDR alignment padding is not initialized by rclpy)
    decoded = [deserialize_message(m.data, PressEvent) for m in kept]
    assert [d.workpiece_id for d in decoded] == [f"press-{k:06d}" for k in range(len(kept))]
    assert [d.detail for d in decoded] == [f"event {k}" for k in range(len(kept))]
    lost_s = (last_written_ns - kept[-1].log_time_ns) / 1e9
    # A chunk is written once its oldest message is one flush period old; the next write
    # after that closes it, so the loss is at most a period plus one write interval (plus
    # the scheduling slack of a loaded machine).
    assert lost_s <= FLUSH_PERIOD_S + WRITE_PERIOD_S + 0.1, (lost_s, len(written), len(kept))

    mcap_file = next(directory.glob("*.mcap"))
    with open(mcap_file, "rb") as handle:
        assert len(list(make_reader(handle).iter_messages())) == len(kept)
    with AnyReader([mcap_file]) as any_reader:
        [connection] = any_reader.connections
        assert connection.msgcount == len(kept)
        assert [t for _, t, _ in any_reader.messages()] == [m.log_time_ns for m in kept]
