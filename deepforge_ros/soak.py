"""A soak run of the node graph: many cycles in real time, every node its own process, recorded.

Counts what every node says it published against what the bag holds, samples each process's
resident memory, and splits the command latencies into the first and second half of the run.
``benchmarks/bench_soak.py`` records a long run (benchmarks/results/soak.json) and
``tests/test_soak.py`` checks a short one; both call ``soak``. Launches processes: an adapter
like ``deepforge_ros.launching``, not a library module.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

NODES = ("recorder", "mpc", "soft_sensor", "plant")
MAX_RSS_GROWTH = 0.10


def rss_mb(pid: int) -> float:
    """Resident set size of a process, MB (from /proc)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return float("nan")
    match = re.search(r"VmRSS:\s+(\d+) kB", text)
    return int(match.group(1)) / 1024.0 if match else float("nan")


def published_counts(log: str) -> Counter[str]:
    """The node's own count of what it published (its last 'published {...}' line)."""
    lines = [line for line in log.splitlines() if line.startswith("published {")]
    return Counter(json.loads(lines[-1][len("published "):])) if lines else Counter()


def soak(root: Path, cycles: int, rtf: float, env: dict[str, str],
         namespace: str = "soak", scenario: str = "disturbed-50") -> dict[str, Any]:
    """Run the graph for ``cycles`` cycles; return counts, memory and latency figures."""
    from deepforge_ros.commands.run import bag_messages
    from deepforge_ros.graph import topics
    from deepforge_ros.io import run_report
    from deepforge_ros.launching import NodeGraph

    bag = root / "bag"
    graph = NodeGraph(root / "logs", env, namespace, {
        "plant": {"mode": "realtime", "real_time_factor": rtf, "scenario": scenario,
                  "cycles": cycles, "exit_when_done": True,
                  "expected_nodes": ["soft_sensor", "mpc", "recorder"]},
        "soft_sensor": {"use_sim_time": True}, "mpc": {"use_sim_time": True},
        "recorder": {"output_dir": str(bag)}})
    samples: list[tuple[float, dict[str, float]]] = []
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(1.0):
            samples.append((time.monotonic(), {n: rss_mb(p.pid)
                                               for n, p in graph.processes.items()}))

    clock = time.monotonic()
    sampler = threading.Thread(target=sample, daemon=True)
    try:
        graph.start(NODES)
        sampler.start()
        code = graph.wait("plant", 60.0 + cycles * 30.0)
        time.sleep(1.0)
        stop.set()
        sampler.join()
        codes = graph.stop_all(order=("soft_sensor", "mpc", "recorder"))
    finally:
        stop.set()
        graph.stop_all()
    wall = time.monotonic() - clock
    published: Counter[str] = Counter()
    for node in NODES:
        published.update(published_counts(graph.processes[node].output()))
    messages = list(bag_messages(bag))
    # bag names are absolute, the nodes count contract names
    recorded = Counter((topics.split_name(m[0]) or ("", m[0]))[1] for m in messages)
    presses = run_report.read_run(iter(messages))
    cycle_reports = list(presses[f"/{namespace}"].cycles.values()) if presses else []
    latencies = [[c.latency_ms.get(k) for k in (1, 2, 3)] for c in cycle_reports]
    flat = np.array([[np.nan if v is None else v for v in row] for row in latencies])
    half = len(flat) // 2
    warm = max(3, len(samples) // 10)
    memory = {}
    for node in NODES:
        series = [s[1][node] for s in samples if np.isfinite(s[1].get(node, np.nan))]
        if len(series) > warm:
            start, end = float(np.median(series[warm:warm + 3])), float(np.median(series[-3:]))
            memory[node] = {"after_warmup_mb": start, "end_mb": end,
                            "growth": (end - start) / start}
    counts = {}
    for name in sorted(set(published) | set(recorded)):
        counts[name] = {"published": published.get(name, 0), "recorded": recorded.get(name, 0)}
    lost = {n: c for n, c in counts.items()
            if n != topics.DIAGNOSTICS.name and c["published"] != c["recorded"]}

    def stats(block: np.ndarray) -> dict[str, float]:
        values = block[np.isfinite(block)]
        return ({"n": int(values.size), "median_ms": float(np.median(values)),
                 "p99_ms": float(np.percentile(values, 99))} if values.size else {"n": 0})

    return {
        "cycles": cycles, "real_time_factor": rtf, "scenario": scenario, "wall_s": wall,
        "plant_exit_code": code, "exit_codes": codes,
        "cycles_recorded": len(cycle_reports),
        "cycles_quenched": sum(c.quenched for c in cycle_reports),
        "spec_met": sum(bool(c.summary(run_report.load_spec()).get("spec_met"))
                        for c in cycle_reports),
        "fallbacks": sum(c.fallback for r in cycle_reports for c in r.commands.values()),
        "default_waits": sum(bool(v) for r in cycle_reports for v in r.default_waits.values()),
        "counts": counts, "lost": lost, "memory": memory,
        "max_rss_growth": max((m["growth"] for m in memory.values()), default=float("nan")),
        "latency_first_half": stats(flat[:half]), "latency_second_half": stats(flat[half:]),
        "rss_samples": len(samples),
    }
