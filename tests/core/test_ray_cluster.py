"""A real Ray cluster: ``ray start --head`` on this machine, a sweep run with ``--executor ray --address``.

The driver ships the ``pipeline`` package to the workers (runtime_env ``py_modules``), every stage task asks
for its declared resources, the cache is passed as an absolute path, and the artefacts are byte-for-byte those
of a local run (same digests)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from pipeline.core.cache import Cache
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb
from tests.stages.test_sweep import P

RAY = Path(sys.executable).with_name("ray")
ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture()
def cluster():  # type: ignore[no-untyped-def]
    if not RAY.is_file():
        pytest.skip("ray is not installed")
    tmp = Path(tempfile.mkdtemp(prefix="ray.", dir="/tmp"))  # short: Ray's socket paths have a length limit
    port = _free_port()
    # A throw-away cluster on the loopback address only, so without Ray's token authentication.
    env = dict(os.environ, RAY_AUTH_MODE="disabled", RAY_USAGE_STATS_ENABLED="0")
    subprocess.run([str(RAY), "start", "--head", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                    "--node-ip-address=127.0.0.1", f"--temp-dir={tmp}", "--disable-usage-stats"],
                   check=True, capture_output=True, env=env, timeout=180)
    try:
        yield f"127.0.0.1:{port}", env
    finally:
        subprocess.run([str(RAY), "stop", "--force"], capture_output=True, check=False, env=env, timeout=120)
        shutil.rmtree(tmp, ignore_errors=True)


def _pipeline(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pipeline", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=900)


def test_a_sweep_on_a_ray_cluster_makes_the_local_artefacts(cluster, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    address, env = cluster
    work = tmp_path / "work"  # a relative cache from another folder: the workers get it as an absolute path
    work.mkdir()
    ray_run = _pipeline(["run", "sweep", *P, "--executor", "ray", "--address", address, "--cache", "cache"],
                        dict(env, PYTHONPATH=str(ROOT)), work)
    assert ray_run.returncode == 0, ray_run.stderr[-3000:]
    local = _pipeline(["run", "sweep", *P, "--executor", "local", "--cache", str(tmp_path / "local")],
                      dict(env, PYTHONPATH=str(ROOT)), ROOT)
    assert local.returncode == 0, local.stderr[-3000:]
    on_ray = {(a.stage, a.key): a.digest for a in Cache(work / "cache").iter_artefacts()}
    here = {(a.stage, a.key): a.digest for a in Cache(tmp_path / "local").iter_artefacts()}
    assert {s for s, _ in on_ray} >= {"scene", "episodes", "vnm", "targets", "rollout", "evaluate", "sweep"}
    # Byte-identical artefacts, but for the sweep, whose Rerun recording sidecar is never byte-reproducible
    # (Rerun's chunk ids and log times): its rows must be the same.
    assert {k: v for k, v in on_ray.items() if k[0] != "sweep"} == {k: v for k, v in here.items() if k[0] != "sweep"}
    assert on_ray.keys() == here.keys()

    def rows(cache: Path) -> list[bytes]:
        art = next(a for a in Cache(cache).iter_artefacts() if a.stage == "sweep")
        with McapReader(art.mcap) as r:
            return [m.SerializeToString() for m in r.read_all("/sweep/rows", pb.EvaluationRow)]

    assert rows(work / "cache") == rows(tmp_path / "local") != []


def test_stage_tasks_ask_for_their_declared_resources() -> None:
    from pipeline.config import build_config
    from pipeline.core.executors import RayExecutor
    from pipeline.core.stage import REGISTRY
    from pipeline.stages.splat import SplatStageConfig
    from pipeline.stages.vnm import VnmStageConfig

    ex = RayExecutor.__new__(RayExecutor)  # options() only reads the job and the default CPUs
    ex._cpus = 1
    splat, vnm, sfm = REGISTRY["splat"], REGISTRY["vnm"], REGISTRY["sfm"]
    assert splat.resources is not None and vnm.resources is not None and sfm.resources is not None
    def splat_cfg(backend: str) -> SplatStageConfig:
        cfg, _ = build_config(SplatStageConfig, "splat", {"splat.train.backend": backend})
        return cfg  # type: ignore[no-any-return]

    gpu = ex.options({"resources": dict(splat.resources(splat_cfg("gsplat")))})
    assert gpu == {"num_cpus": 1.0, "num_gpus": 1.0}
    assert ex.options({"resources": dict(splat.resources(splat_cfg("cpu")))}) == {"num_cpus": 1.0}
    train = ex.options({"resources": dict(vnm.resources(VnmStageConfig(checkpoint="none")))})
    assert train["memory"] == 4 * 2**30
    assert ex.options({}) == {"num_cpus": 1.0}, "a stage that declares nothing: cpus_per_stage"
