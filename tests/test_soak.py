"""Soak of the graph in real time (deepforge_ros/soak.py): nothing lost, no memory growth,
stable latencies. CI runs a short soak; the 200-cycle one is slow (`make test-slow`);
benchmarks/bench_soak.py records one in benchmarks/results/soak.json."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from deepforge_ros.soak import MAX_RSS_GROWTH, soak


def check(result: dict, cycles: int, memory: bool) -> None:
    assert result["plant_exit_code"] == 0
    assert result["cycles_quenched"] == cycles == result["cycles_recorded"]
    assert not result["lost"], result["lost"]  # every published message is in the bag
    assert result["counts"]["press/events"]["recorded"] == 11 * cycles
    assert result["counts"]["press/wait_time_cmd"]["recorded"] == 3 * cycles
    assert result["fallbacks"] == 0
    if memory:
        assert result["max_rss_growth"] <= MAX_RSS_GROWTH, result["memory"]


def test_short_soak_loses_nothing(tmp_path: Path) -> None:
    result = soak(tmp_path, cycles=6, rtf=20.0, env=dict(os.environ), namespace="soak_short")
    check(result, 6, memory=False)  # too short for a memory trend


@pytest.mark.slow
@pytest.mark.timeout(1800)  # 200 cycles at x20 real time: 730 s recorded
def test_200_cycle_soak(tmp_path: Path) -> None:
    result = soak(tmp_path, cycles=200, rtf=20.0, env=dict(os.environ), namespace="soak_long")
    check(result, 200, memory=True)
    first, second = result["latency_first_half"], result["latency_second_half"]
    assert second["median_ms"] <= 1.5 * first["median_ms"] + 20.0
