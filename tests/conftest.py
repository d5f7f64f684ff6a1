"""Test-run wide setup: every run gets its own ROS domain on loopback (deepforge_ros.isolation)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from deepforge_ros.isolation import claim_domain, clean_shared_memory, isolate


@pytest.fixture(scope="session", autouse=True)
def ros_domain() -> Iterator[int]:
    domain, lock = claim_domain()
    isolate(domain)
    try:
        yield domain
    finally:
        clean_shared_memory()
        lock.close()
