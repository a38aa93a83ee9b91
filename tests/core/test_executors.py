"""The process-pool and Ray executors produce the same cached artefacts as the local one."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from pipeline.core.cache import Cache
from pipeline.core.executors import LocalExecutor, ProcessExecutor, RayExecutor
from pipeline.core.graph import resolve
from pipeline.core.runner import Runner
from pipeline.core.stage import load_stages
from tests.conftest import PLUGIN, ROOT

PARAMS = {"fx_source.n": "4", "fx_sum.scale": "3"}


@pytest.fixture(autouse=True)
def _plugins(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GSPLATVNM_PLUGINS", PLUGIN)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    load_stages((PLUGIN,))


def _run(cache: Path, executor: object, target: str = "fx_sum") -> tuple[Runner, object]:
    root = resolve(target, PARAMS)
    runner = Runner(Cache(cache), executor, plugins=(PLUGIN,), verbose=False)
    return runner, runner.run(root)


def test_process_executor_matches_local(tmp_path: Path) -> None:
    _, local = _run(tmp_path / "a", LocalExecutor())
    ex = ProcessExecutor(2)
    try:
        _, proc = _run(tmp_path / "b", ex)
    finally:
        ex.shutdown()
    assert sorted(proc.executed) == ["fx_source", "fx_sum"]  # type: ignore[attr-defined]
    da = {a.stage: a.digest for a in Cache(tmp_path / "a").iter_artefacts()}
    db = {a.stage: a.digest for a in Cache(tmp_path / "b").iter_artefacts()}
    assert da == db, "the process executor produced different artefacts"


def test_ray_executor_on_local_ray(tmp_path: Path) -> None:
    import ray

    ex = RayExecutor(num_cpus=2)
    try:
        assert ray.is_initialized()
        _, rep = _run(tmp_path / "r", ex)
        assert sorted(rep.executed) == ["fx_source", "fx_sum"]  # type: ignore[attr-defined]
        _, rep2 = _run(tmp_path / "r", ex)
        # fx_sum is found by its recipe key: its input is not even looked up
        assert rep2.executed == [] and rep2.hits == ["fx_sum"]  # type: ignore[attr-defined]
        _, rep3 = _run(tmp_path / "r", ex, target="fx_pair")
        assert rep3.failures and rep3.failures[0][0] == "fx_fail"  # type: ignore[attr-defined]
        assert rep3.exit_code == 1  # type: ignore[attr-defined]
    finally:
        ex.shutdown()
    _, local = _run(tmp_path / "l", LocalExecutor())
    dr = {a.stage: a.digest for a in Cache(tmp_path / "r").iter_artefacts()}
    dl = {a.stage: a.digest for a in Cache(tmp_path / "l").iter_artefacts()}
    assert dr == dl


def test_jobs_alone_select_the_process_executor() -> None:
    """As make -j: -j N > 1 alone runs stages in N worker processes; nothing runs them one at a time here;
    an explicit --executor wins; -j below 1 is refused."""
    from pipeline.cli import executor_choice
    from pipeline.errors import UsageError

    assert executor_choice(None, None) == ("local", 2)
    assert executor_choice(None, 1) == ("local", 1)
    assert executor_choice(None, 3) == ("process", 3)
    assert executor_choice("process", None) == ("process", 2)
    assert executor_choice("local", 4) == ("local", 4)
    assert executor_choice("ray", None) == ("ray", 2)
    with pytest.raises(UsageError, match="-j"):
        executor_choice(None, 0)
