"""Isolation of ROS traffic for a run (``deepforge run``, a test session).

A run gets a ROS_DOMAIN_ID no other concurrent run on this host holds, and discovery limited to
this host, so it never sees (or sends to) another graph and no packet leaves loopback.
"""

from __future__ import annotations

import fcntl
import os
import random
import shutil
import subprocess
from pathlib import Path
from typing import IO

DOMAIN_IDS = range(1, 102)  # 0 is the default everyone else uses
LOCK_DIR = Path("/tmp/deepforge-domains")  # shared by runs and test sessions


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


def isolated_env(domain: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """An environment for child processes on an isolated, loopback-only domain."""
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.pop("ROS_STATIC_PEERS", None)
    return env


def isolate(domain: int) -> None:
    """Point this process (and every child) at an isolated, loopback-only domain."""
    env = isolated_env(domain)
    for key in ("ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS"):
        os.environ.pop(key, None)
    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        os.environ[key] = env[key]


def clean_shared_memory() -> None:
    """Remove Fast DDS shared-memory segments left by killed participants (none if all clean).

    Without the fastdds tool (a plain-Python test run outside env.sh) there is nothing to do.
    """
    tool = shutil.which("fastdds")
    if tool:
        subprocess.run([tool, "shm", "clean"], capture_output=True, timeout=30, check=False)
