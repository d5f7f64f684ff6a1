"""A launcher that starts one node with ``NodeGraph`` and then waits to be killed (for
tests/test_launching.py): prints the node's pid, then sleeps without ever stopping it."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from deepforge_ros.launching import NodeGraph


def main() -> int:
    log_dir = Path(sys.argv[1])
    graph = NodeGraph(log_dir, dict(os.environ), "orphan",
                      {"recorder": {"output_dir": str(log_dir / "bag")}})
    graph.start(["recorder"])
    if not graph.wait_for_output("recorder", "recording to ", timeout=60):
        print("recorder did not start", file=sys.stderr)
        return 1
    print(graph.processes["recorder"].pid, flush=True)
    time.sleep(600)
    return 0


if __name__ == "__main__":
    sys.exit(main())
