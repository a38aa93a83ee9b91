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

    slots = 1  # jobs the runner keeps in flight: it submits the next in depth-first order as one finishes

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
        self.slots = jobs

    def submit(self, fn: JobFn, job: Job) -> Future[dict[str, Any]]:
        return self._pool.submit(fn, job)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True)


SHIP_EXCLUDES = [".git", ".venv", ".pipeline", "__pycache__", "*.pyc", "tests", "datasets/results",
                 "datasets/golden", "datasets/screenshots", "*.rrd"]
"""What the Ray executor leaves out when it ships the checkout to a cluster (``runtime_env`` ``working_dir``)."""


class RayExecutor:
    """Ray tasks (``pip install 'gsplatvnm[ray]'``).

    On a cluster (``address``) the checkout is shipped to the workers with the job's runtime environment
    (``working_dir``, without :data:`SHIP_EXCLUDES`), so nodes without a checkout run the driver's code and read
    its scene definitions and checkpoint; their Python needs the dependencies installed. The cache must be a path
    every node sees (a shared file system), and the runner passes it as an absolute path. Each stage task asks
    for the resources its stage declares (:attr:`pipeline.core.stage.StageSpec.resources`: CPUs, memory, a GPU
    for gsplat), with ``cpus_per_stage`` CPUs when it declares none.

    Args:
        address: a Ray cluster address (``ray://host:10001``, ``host:port`` or ``auto``); None starts a local Ray.
        num_cpus: CPUs of a local Ray.
        cpus_per_stage: CPUs of a stage task that declares no resources.
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None, cpus_per_stage: float = 1) -> None:
        try:
            import ray
        except ImportError:
            raise UsageError("--executor ray needs Ray: pip install 'gsplatvnm[ray]'") from None
        self._ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            root = Path(__file__).resolve().parents[2]
            env = {var: os.environ[var] for var in ("GSPLATVNM_PLUGINS", "GSPLATVNM_CACHE", "OMP_WAIT_POLICY")
                   if var in os.environ}
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            if address:
                kwargs["address"] = address
                # The checkout travels to every node: the package and the data it reads beside it (scene
                # definitions, the shipped checkpoint), not the history, the venv, the caches or the results.
                kwargs["runtime_env"] = {"env_vars": env, "working_dir": str(root), "excludes": SHIP_EXCLUDES}
            else:
                env["PYTHONPATH"] = os.pathsep.join([str(root), *[p for p in sys.path if p]])
                kwargs["runtime_env"] = {"env_vars": env}
                # No dashboard. Ray's own gRPC ports cannot be bound to loopback (Ray resolves 127.0.0.1 to the
                # node's address); Ray 2.61 protects them with token authentication, which stays on.
                kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
            ray.init(**kwargs)
        self._cpus = cpus_per_stage
        self._remote: dict[int, Any] = {}
        # a local Ray of num_cpus: that many tasks in flight; a cluster's scheduler places what it is given
        self.slots = max(1, int(num_cpus / cpus_per_stage)) if address is None and num_cpus else None

    def options(self, job: Job) -> dict[str, float]:
        """The Ray task options of a job: its stage's declared resources, else ``cpus_per_stage`` CPUs."""
        res = dict(job.get("resources") or {})
        opts = {"num_cpus": float(res.get("num_cpus", self._cpus))}
        for name in ("num_gpus", "memory"):
            if res.get(name):
                opts[name] = float(res[name]) if name == "num_gpus" else int(res[name])
        return opts

    def submit(self, fn: JobFn, job: Job) -> Future[dict[str, Any]]:
        remote = self._remote.get(id(fn))
        if remote is None:
            remote = self._ray.remote(fn)
            self._remote[id(fn)] = remote
        return remote.options(**self.options(job)).remote(job).future()  # type: ignore[no-any-return]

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
