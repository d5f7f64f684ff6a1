"""The heavy work on Dask distributed (deepforge_ros.parallel): workers start clean, a dataset is
bit-identical on 1 and 2 workers, a resumed run redoes only missing chunks, a worker killed
mid-run costs only its tasks, and a closed-loop suite (oracle included) on the cluster equals
the same suite run in this process. Real LocalClusters of spawned worker processes; coarse
mesh and one or two cycles per chunk for speed."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deepforge_ros.parallel import ClusterError, cluster, worker_pids
from sim_plant.dataset import generate as generate_dataset
from sim_plant.dataset import load
from sim_plant.process import PlantSettings

COARSE = PlantSettings(refine=1)
N_CYCLES = 6
CHUNK = 1  # one cycle per task: several tasks in flight on every worker
ARRAYS = ("cycle_index", "states", "contours_c", "observed_contours_c", "below_ar3",
          "oven_temperature_c", "transport_time_s", "upsetting_times_s", "wait_times_s")


@pytest.fixture(scope="module")
def client2() -> Iterator[Any]:
    with cluster(workers=2) as client:
        yield client


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The dataset made on one worker."""
    out = tmp_path_factory.mktemp("one") / "one.npz"
    generate_dataset(out, N_CYCLES, seed=11, workers=1, settings=COARSE, progress=False,
                     chunk_size=CHUNK)
    return load(out)


def _same(a: Any, b: Any) -> None:
    for key in ARRAYS:
        x, y = getattr(a, key), getattr(b, key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert x.tobytes() == y.tobytes(), f"{key} differs"  # bit for bit, NaN included


def _caught(signum: int) -> bool:
    """Whether this process catches the signal (the kernel's SigCgt mask: it also shows
    handlers installed from C, such as rclpy's, which signal.getsignal does not)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signum - 1) & 1)
    raise AssertionError("no SigCgt in /proc/self/status")


def _worker_view() -> dict[str, Any]:
    """Run inside a worker task: what the process inherited."""
    return {"pid": os.getpid(), "sigterm_caught": _caught(signal.SIGTERM),
            "sigterm": signal.getsignal(signal.SIGTERM) == signal.SIG_DFL,
            "sigint": repr(signal.getsignal(signal.SIGINT)),
            "threads": [t.name for t in threading.enumerate()],
            "active_count": threading.active_count(), "rclpy": "rclpy" in sys.modules,
            "malloc_trim": os.environ.get("MALLOC_TRIM_THRESHOLD_")}


def test_workers_start_clean_even_when_the_caller_is_a_ros_process() -> None:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    before = _caught(signal.SIGTERM)
    context = rclpy.context.Context()
    # As every node does: rclpy's C-level SIGINT/SIGTERM handlers in this process.
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.ALL)
    stop = threading.Event()
    caller_thread = threading.Thread(target=stop.wait, name="caller-only-thread", daemon=True)
    caller_thread.start()
    try:
        assert _caught(signal.SIGTERM)  # what a forked worker would inherit
        with cluster(workers=2) as client:
            views = client.gather([client.submit(_worker_view, key=f"view-{i}", pure=False)
                                   for i in range(4)])
    finally:
        stop.set()
        # Leave the session as it was: uninstall the handlers only if this test installed them
        # (an earlier in-process ROS test may have, and its later peers expect them).
        rclpy.shutdown(context=context, uninstall_handlers=not before)
    assert _caught(signal.SIGTERM) == before
    assert len({v["pid"] for v in views}) >= 1
    for view in views:
        assert view["pid"] != os.getpid()
        # SIGTERM ends a worker: no inherited handler (neither from C nor from Python).
        assert not view["sigterm_caught"] and view["sigterm"], view
        assert "rclpy" not in view["sigint"], view  # SIGINT: Dask's own asyncio handler
        assert not view["rclpy"], view  # no ROS state in the worker
        assert "caller-only-thread" not in view["threads"], view
        # Only the worker's own threads (event loop, the one task thread, Dask's helpers).
        assert view["active_count"] == len(view["threads"]) <= 8, view
        assert view["malloc_trim"] is None  # deepforge_ros/config/dask.yaml (FE speed)


def test_dataset_is_bit_identical_on_one_and_two_workers(
        tmp_path: Path, client2: Any, reference: Any) -> None:
    out = tmp_path / "two.npz"
    meta = generate_dataset(out, N_CYCLES, seed=11, settings=COARSE, progress=False,
                            chunk_size=CHUNK, client=client2)
    assert meta["n_valid"] == N_CYCLES and meta["cycles_computed_now"] == N_CYCLES
    two = load(out)
    _same(reference, two)
    drop = ("wall_time_s", "seconds_per_cycle_median")
    assert ({k: v for k, v in two.metadata.items() if k not in drop}
            == {k: v for k, v in reference.metadata.items() if k not in drop})


def test_resume_recomputes_only_the_missing_chunks(
        tmp_path: Path, client2: Any, reference: Any) -> None:
    out = tmp_path / "resume.npz"
    generate_dataset(out, N_CYCLES, seed=11, settings=COARSE, progress=False,
                     chunk_size=CHUNK, client=client2, keep_parts=True)
    parts = out.with_name(out.name + ".parts")
    (parts / "chunk_00002.npz").unlink()
    (parts / "chunk_00004.npz").unlink()
    out.unlink()
    kept = {p.name: p.stat().st_mtime_ns for p in parts.glob("chunk_*.npz")}
    assert len(kept) == N_CYCLES - 2
    meta = generate_dataset(out, N_CYCLES, seed=11, settings=COARSE, progress=False,
                            chunk_size=CHUNK, client=client2, keep_parts=True)
    assert meta["cycles_computed_now"] == 2
    assert {p: parts.joinpath(p).stat().st_mtime_ns for p in kept} == kept  # untouched
    _same(reference, load(out))
    with pytest.raises(ValueError, match="same chunk size"):
        generate_dataset(out, N_CYCLES, seed=11, settings=COARSE, progress=False,
                         chunk_size=2, client=client2)


def test_a_worker_killed_mid_run_costs_only_its_tasks(tmp_path: Path, reference: Any) -> None:
    out = tmp_path / "killed.npz"
    parts = out.with_name(out.name + ".parts")
    outcome: dict[str, Any] = {}
    with cluster(workers=2) as client:
        before = worker_pids(client)
        assert len(before) == 2

        def produce() -> None:
            try:
                outcome["meta"] = generate_dataset(
                    out, N_CYCLES, seed=11, settings=COARSE, progress=False,
                    chunk_size=CHUNK, client=client)
            except Exception as error:  # noqa: BLE001 (reported by the assertion below)
                outcome["error"] = error

        runner = threading.Thread(target=produce, name="dataset-run")
        runner.start()
        deadline = time.monotonic() + 120.0
        while not list(parts.glob("chunk_*.npz")) and time.monotonic() < deadline:
            time.sleep(0.05)
        done_at_kill = len(list(parts.glob("chunk_*.npz")))
        victim = next(iter(before.values()))
        os.kill(victim, signal.SIGKILL)
        runner.join(timeout=240.0)
        assert not runner.is_alive(), "the run did not finish after a worker was killed"
        after = worker_pids(client)
    assert "error" not in outcome, outcome.get("error")
    assert 1 <= done_at_kill < N_CYCLES, "the kill was not mid-run"
    assert victim not in after.values()  # the nanny started a fresh worker process
    assert outcome["meta"]["n_valid"] == N_CYCLES
    _same(reference, load(out))


def test_closed_loop_suite_on_the_cluster_equals_the_suite_in_this_process(
        client2: Any) -> None:
    from deepforge_ros.control.closed_loop import ClosedLoop, Scenario, run_suite
    from deepforge_ros.control.mpc import MPCSettings
    from deepforge_ros.model.inference import SoftSensor
    from sim_plant.process import Plant

    # A 3-value wait grid keeps the oracle's search small (3 branches of 3 continuations).
    settings = MPCSettings(wait_bounds_s=(5.0, 15.0))
    loop = ClosedLoop(SoftSensor.load(), settings, plant=Plant(COARSE))
    scenarios = [Scenario("late", 1180.0, 10.0, 30.0, 2.0, seed=1)]
    controllers = ["mpc", "open-loop", "oracle"]
    here = run_suite(loop, scenarios, controllers)["_results"]
    there = run_suite(loop, scenarios, controllers, client=client2)["_results"]
    for controller in controllers:
        for a, b in zip(here[controller], there[controller], strict=True):
            assert a.scenario == b.scenario and a.controller == b.controller == controller
            assert a.waits_s == b.waits_s
            assert a.final_grain_um.tobytes() == b.final_grain_um.tobytes()
            assert a.max_grain_a_um == b.max_grain_a_um and a.spec_met == b.spec_met
            assert [d.planned_waits_s for d in a.decisions] == \
                [d.planned_waits_s for d in b.decisions]
            assert np.array_equal(a.contour_errors_k, b.contour_errors_k, equal_nan=True)
    # One run with a client: its oracle's branches are tasks, the run stays in this process.
    single = ClosedLoop(None, settings, plant=Plant(COARSE), client=client2).run(
        scenarios[0], "oracle")
    assert single.waits_s == here["oracle"][0].waits_s
    assert single.final_grain_um.tobytes() == here["oracle"][0].final_grain_um.tobytes()


def test_a_malformed_or_unreachable_scheduler_is_one_clear_error() -> None:
    with pytest.raises(ClusterError, match=r"tcp://HOST:8786"), cluster(scheduler="host:8786"):
        pass
    with pytest.raises(ClusterError, match=r"no Dask scheduler at tcp://127.0.0.1:9"), \
            cluster(scheduler="tcp://127.0.0.1:9", connect_timeout_s=2.0):
        pass


@pytest.mark.parametrize("argv", [
    ["dataset", "--cycles", "2", "--seed", "1", "--scheduler", "localhost:8786"],
    ["dataset", "--cycles", "2", "--seed", "1", "--workers", "0"],
    ["closed-loop", "--controllers", "open-loop", "--scheduler", "8786"],
])
def test_commands_refuse_a_bad_cluster_option_in_one_line(
        argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from deepforge_ros.cli import main

    if argv[0] == "dataset":
        argv = [*argv, "--output", str(tmp_path / "x.npz"), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"deepforge {argv[0]}: "), err
    assert "--scheduler must look like" in err or "--workers must be >= 1" in err
