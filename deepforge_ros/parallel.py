"""The heavy work (dataset cycles, the oracle's branches, suites of scenarios) on Dask distributed.

Every piece of work is a deterministic task: a pure function of its arguments (a chunk of
cycles, an oracle branch, a scenario under one controller), so results do not depend on how
many workers run them or in which order. The default is a ``LocalCluster`` of worker processes
on this machine (one thread each, no dashboard, quiet logs); ``scheduler="tcp://HOST:8786"``
uses a running cluster (``dask scheduler`` and ``dask worker tcp://HOST:8786``) instead.

Workers start clean: the nanny *spawns* each worker process (a fresh interpreter, nothing
inherited from the caller: no signal handlers, threads, locks or ROS state), unlike the forked
``multiprocessing`` pool this replaced. A task lost with its worker is run again elsewhere
(``retries``), and the caller's ``on_result`` sees each task once, in completion order.

This module imports no rclpy.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_RETRIES = 3
"""How many times a task is run again after its worker died (a lost worker costs its tasks)."""
CONNECT_TIMEOUT_S = 20.0
SCHEDULER_PATTERN = re.compile(r"^(tcp|tls)://[^\s:/]+:\d{1,5}$")
DASK_CONFIG_FILE = Path(__file__).with_name("config") / "dask.yaml"
"""The project's Dask settings (workers elsewhere: ``DASK_CONFIG=<this file> dask worker``)."""


class ClusterError(RuntimeError):
    """The cluster cannot be started or reached (one line, for the user)."""


@dataclass(frozen=True)
class Task:
    """One deterministic unit of work.

    Attributes:
        key: a unique name (also the Dask key, so resubmitting it reuses a finished result).
        function: a module-level function (it is pickled by reference).
        args: its arguments (picklable; Dask futures among them, also inside lists, are
            replaced by their results on the worker).
        weight: what it adds to the progress bar (cycles for a dataset chunk, else 1).
    """

    key: str
    function: Callable[..., Any]
    args: tuple[Any, ...]
    weight: int = 1


def add_cluster_arguments(parser: argparse.ArgumentParser, default_workers: int) -> None:
    """The ``--workers`` / ``--scheduler`` options of every command that runs on the cluster."""
    parser.add_argument("--workers", type=int, default=default_workers,
                        help="worker processes of the local Dask cluster "
                             f"(default: {default_workers})")
    parser.add_argument("--scheduler", metavar="tcp://HOST:8786",
                        help="run on this Dask scheduler's workers instead of a local cluster "
                             "(workers: `dask worker tcp://HOST:8786` in the project's env)")


def check_scheduler_address(address: str) -> str:
    """A scheduler address as ``tcp://HOST:PORT``.

    Raises:
        ClusterError: the address has another form.
    """
    if not SCHEDULER_PATTERN.match(address):
        raise ClusterError(f"--scheduler must look like tcp://HOST:8786, got {address!r}")
    return address


@contextmanager
def cluster(workers: int = 2, scheduler: str | None = None,
            connect_timeout_s: float = CONNECT_TIMEOUT_S) -> Iterator[Any]:
    """A ``dask.distributed.Client`` on a new local cluster or on a running scheduler.

    The LocalCluster has ``workers`` processes and is closed at the end; with ``scheduler``
    the client connects to the scheduler running there.

    Args:
        workers: worker processes of the local cluster (ignored with ``scheduler``).
        scheduler: address of a running scheduler, ``tcp://HOST:8786``.
        connect_timeout_s: how long to try to reach ``scheduler``.

    Raises:
        ClusterError: ``workers`` < 1, a malformed address, or no scheduler answers in time.
    """
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        check_scheduler_address(scheduler)
        try:
            client = Client(scheduler, timeout=connect_timeout_s)
        except (OSError, TimeoutError) as error:
            raise ClusterError(f"no Dask scheduler at {scheduler} ({error})") from None
        try:
            yield client
        finally:
            client.close()
        return
    if workers < 1:
        raise ClusterError(f"--workers must be >= 1, got {workers}")
    import dask

    # No dashboard; the scheduler's health endpoint on a free port (not 8787: another cluster
    # on this machine may hold it). The nannies read the worker environment when built.
    with dask.config.set(dask_settings()):
        local = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                             host="127.0.0.1", dashboard_address="127.0.0.1:0",
                             scheduler_kwargs={"dashboard": False}, silence_logs=logging.ERROR)
    client = Client(local)
    try:
        yield client
    finally:
        client.close()
        local.close()


def dask_settings(path: Path = DASK_CONFIG_FILE) -> dict[str, Any]:
    """The settings of ``path`` as dotted Dask keys.

    ``dask.config.set`` replaces a nested value whole; dotted keys change only the leaves
    named.
    """
    import yaml

    def flatten(prefix: str, value: Any) -> Iterator[tuple[str, Any]]:
        if isinstance(value, dict):
            for key, inner in value.items():
                yield from flatten(f"{prefix}.{key}" if prefix else str(key), inner)
        else:
            yield prefix, value

    return dict(flatten("", yaml.safe_load(path.read_text())))


def worker_pids(client: Any) -> dict[str, int]:
    """The process id of every worker, by worker address."""
    return dict(client.run(os.getpid))


def run_tasks(client: Any, tasks: Sequence[Task], on_result: Callable[[Task, Any], None],
              retries: int = DEFAULT_RETRIES, progress: bool = False, desc: str = "tasks",
              unit: str = "task", total: int | None = None, initial: int = 0) -> None:
    """Run every task on the cluster; call ``on_result(task, result)`` as each finishes.

    Args:
        client: a ``dask.distributed.Client``.
        tasks: the tasks (their keys unique).
        on_result: called in the caller's thread, once per task, in completion order.
        retries: re-runs of a task whose worker was lost or which raised.
        progress: a tqdm bar over the completions (weighted by ``Task.weight``).
        desc: the bar's label.
        unit: the bar's unit.
        total: the bar's total (default: the sum of the tasks' weights), for resumed runs
            whose finished part was done earlier.
        initial: the bar's starting count (default 0), likewise.

    Raises:
        ValueError: task keys that are not unique.
        Exception: the first task that still fails after its retries (the others are
            cancelled).
    """
    from dask.distributed import as_completed

    by_key = {t.key: t for t in tasks}
    if len(by_key) != len(tasks):
        raise ValueError("task keys must be unique")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total if total is not None else sum(t.weight for t in tasks),
                   initial=initial, unit=unit, desc=desc)
    futures = [client.submit(t.function, *t.args, key=t.key, pure=False, retries=retries)
               for t in tasks]
    try:
        for future in as_completed(futures):
            task = by_key[future.key]
            on_result(task, future.result())
            future.release()
            if bar is not None:
                bar.update(task.weight)
    except BaseException:
        client.cancel(futures)
        raise
    finally:
        if bar is not None:
            bar.close()


_cache: dict[Any, Any] = {}


def worker_cached(key: Any, factory: Callable[[], Any]) -> Any:
    """An object built once per process (a plant, a soft sensor) and reused by its tasks."""
    if key not in _cache:
        _cache[key] = factory()
    return _cache[key]
