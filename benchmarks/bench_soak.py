"""Soak of the node graph: many cycles in real time at a high real-time factor, every node its
own process, recorded. Checks and records that nothing is lost (bag counts = what each node
says it published), that no process grows in memory (resident set after a warm-up vs at the
end) and that the latencies stay stable (first half vs second half of the run). Writes
benchmarks/results/soak.json.

Run: `source env.sh && python -m benchmarks.bench_soak [--cycles 200] [--rtf 20]`
(about 3 s per cycle at x20 on 2 cores). `tests/test_soak.py` runs a short one in CI and the
full one as a slow test.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

RESULTS = Path(__file__).with_name("results") / "soak.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=200)
    parser.add_argument("--rtf", type=float, default=20.0)
    args = parser.parse_args()
    from benchmarks.machine import describe
    from deepforge_ros.isolation import claim_domain, clean_shared_memory, isolated_env
    from deepforge_ros.soak import MAX_RSS_GROWTH, soak

    domain, lock = claim_domain()
    machine = describe()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            result = soak(Path(tmp), args.cycles, args.rtf, isolated_env(domain, dict(os.environ)))
    finally:
        clean_shared_memory()
        lock.close()
    result = {"machine": machine, "max_rss_growth_allowed": MAX_RSS_GROWTH, **result}
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "counts"}, indent=2))


if __name__ == "__main__":
    main()
