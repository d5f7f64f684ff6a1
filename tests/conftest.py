"""Test-run wide setup: every run gets its own ROS domain on loopback (deepforge_ros.isolation),
and its own ROS_HOME, so that no node of a test reads or leaves state (the MPC's correction
learned from measured parts, ROS logs) in the user's ~/.ros or another test run's."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from deepforge_ros.isolation import claim_domain, clean_shared_memory, isolate


@pytest.fixture(scope="session", autouse=True)
def ros_domain(tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    domain, lock = claim_domain()
    isolate(domain)
    os.environ["ROS_HOME"] = str(tmp_path_factory.mktemp("ros_home"))
    try:
        yield domain
    finally:
        clean_shared_memory()
        lock.close()
