"""NodeGraph's processes do not outlive their launcher: a launcher killed with SIGKILL (a CI
timeout, a killed `deepforge run`) never runs its stop(), and its nodes, each in a session of
its own, would otherwise go on on a domain whose lock died with it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as handle:  # a zombie is gone for our purpose
        return handle.read().split()[2] != "Z"


@pytest.mark.ros
def test_a_killed_launcher_takes_its_nodes_with_it(tmp_path: Path) -> None:
    launcher = subprocess.Popen([sys.executable, "-m", "tests.procs.orphan_launcher",
                                 str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    node_pid = 0
    try:
        assert launcher.stdout is not None
        line = launcher.stdout.readline().strip()
        assert line.isdigit(), launcher.stderr.read() if launcher.stderr else line
        node_pid = int(line)
        assert alive(node_pid)
        launcher.send_signal(signal.SIGKILL)
        launcher.wait(timeout=10)
        deadline = time.monotonic() + 20
        while alive(node_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not alive(node_pid), "the node outlived its killed launcher"
    finally:
        if launcher.poll() is None:
            launcher.kill()
        if node_pid and alive(node_pid):
            os.kill(node_pid, signal.SIGKILL)
    # it got SIGTERM, so it finalized its bag on the way out
    assert any((tmp_path / "bag").glob("*.mcap"))
    assert (tmp_path / "bag" / "metadata.yaml").exists()
