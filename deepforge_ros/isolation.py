"""Isolation of ROS traffic for a test run: a ROS_DOMAIN_ID no other concurrent run holds, and
discovery limited to this host, so tests never see (or send to) another graph."""

from __future__ import annotations

import fcntl
import os
import random
import shutil
import subprocess
from pathlib import Path
from typing import IO

DOMAIN_IDS = range(1, 102)  # 0 is the default everyone else uses
LOCK_DIR = Path("/tmp/deepforge-test-domains")


def claim_domain() -> tuple[int, IO[str]]:
    """Take an exclusive lock on a free domain id; the lock lasts as long as the file object."""
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    candidates = list(DOMAIN_IDS)
    random.Random(os.getpid()).shuffle(candidates)
    for domain in candidates:
        handle = open(LOCK_DIR / f"{domain}.lock", "w")  # noqa: SIM115 - held for the run
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        handle.write(str(os.getpid()))
        handle.flush()
        return domain, handle
    raise RuntimeError("every ROS_DOMAIN_ID 1-101 is taken by another test run")


def isolate(domain: int) -> None:
    """Point this process (and every child) at an isolated, loopback-only domain."""
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    os.environ.pop("ROS_STATIC_PEERS", None)


def clean_shared_memory() -> None:
    """Remove Fast DDS shared-memory segments left by killed participants (none if all clean).
    Without the fastdds tool (a plain-Python test run outside env.sh) there is nothing to do."""
    tool = shutil.which("fastdds")
    if tool:
        subprocess.run([tool, "shm", "clean"], capture_output=True, timeout=30, check=False)
