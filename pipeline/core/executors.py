"""Executors: where :func:`pipeline.core.runner.execute_job` runs. All share ``submit(fn, job) -> Future``.

* ``local``: in this process, one stage at a time.
* ``process``: a pool of worker processes (``spawn``), for independent stages on one machine.
* ``ray``: Ray tasks, for fanning work out over a cluster (``--address``), or a local Ray (``num_cpus``).
  The cache folder must be on a filesystem every worker sees; it stays the single source of truth.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

from pipeline.errors import UsageError

Job = dict[str, Any]
JobFn = Callable[[Job], dict[str, Any]]


class LocalExecutor:
    """Runs each job immediately in the calling process."""

    def submit(self, fn: JobFn, job: Job) -> Future[dict[str, Any]]:
        fut: Future[dict[str, Any]] = Future()
        fut.set_result(fn(job))
        return fut

    def shutdown(self) -> None:
        pass


class ProcessExecutor:
    """A pool of ``jobs`` spawned worker processes."""

    def __init__(self, jobs: int = 2) -> None:
        self._pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, fn: JobFn, job: Job) -> Future[dict[str, Any]]:
        return self._pool.submit(fn, job)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True)


class RayExecutor:
    """Ray tasks (``pip install 'gsplatvnm[ray]'``).

    Args:
        address: a Ray cluster address (``ray://host:10001`` or ``auto``); None starts a local Ray.
        num_cpus: CPUs of a local Ray.
        cpus_per_stage: Ray resources each stage task asks for.
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None, cpus_per_stage: float = 1) -> None:
        try:
            import ray
        except ImportError:
            raise UsageError("--executor ray needs Ray: pip install 'gsplatvnm[ray]'") from None
        self._ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            root = str(Path(__file__).resolve().parents[2])
            env = {"PYTHONPATH": os.pathsep.join([root, *[p for p in sys.path if p]])}
            for var in ("GSPLATVNM_PLUGINS", "GSPLATVNM_CACHE", "OMP_WAIT_POLICY"):
                if var in os.environ:
                    env[var] = os.environ[var]
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True,
                                      "runtime_env": {"env_vars": env}}
            if address:
                kwargs["address"] = address
            else:
                # No dashboard. Ray's own gRPC ports cannot be bound to loopback (Ray resolves 127.0.0.1 to the
                # node's address); Ray 2.61 protects them with token authentication, which stays on.
                kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
            ray.init(**kwargs)
        self._cpus = cpus_per_stage
        self._remote: dict[int, Any] = {}

    def submit(self, fn: JobFn, job: Job) -> Future[dict[str, Any]]:
        remote = self._remote.get(id(fn))
        if remote is None:
            remote = self._ray.remote(num_cpus=self._cpus)(fn)
            self._remote[id(fn)] = remote
        return remote.remote(job).future()  # type: ignore[no-any-return]

    def shutdown(self) -> None:
        if self._owns:
            self._ray.shutdown()


def make_executor(
    kind: str, jobs: int = 2, address: str | None = None
) -> LocalExecutor | ProcessExecutor | RayExecutor:
    """Executor by name (``local`` | ``process`` | ``ray``).

    Raises:
        UsageError: unknown name.
    """
    if kind == "local":
        return LocalExecutor()
    if kind == "process":
        return ProcessExecutor(jobs)
    if kind == "ray":
        return RayExecutor(address=address, num_cpus=jobs if address is None else None)
    raise UsageError(f"unknown executor {kind!r}: use local, process or ray")
