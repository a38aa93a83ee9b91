"""Foundation: cache hits, invalidation, atomicity under SIGKILL, concurrency, failures, bad input."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.core.cache import Cache
from pipeline.io.mcap_io import McapReader as McapReaderForTest
from pipeline.io.mcap_io import McapWriter, timestamp
from pipeline.io.schemas import pb
from tests.conftest import ROOT, cli_env, run_cli


def _lines(log: Path) -> list[str]:
    return [ln.split()[0] + " " + ln.split()[1] for ln in log.read_text().splitlines()] if log.exists() else []


def _published(cache: Path, stage: str | None = None) -> list[str]:
    return [a.key for a in Cache(cache).iter_artefacts() if stage is None or a.stage == stage]


def test_second_run_is_a_hit_and_one_change_reruns_only_downstream(cache_dir: Path, tmp_path: Path) -> None:
    log = tmp_path / "log.txt"
    base = ("-p", f"log={log}")
    run_cli("run", "fx_sum", *base, cache=cache_dir, check=True)
    assert _lines(log) == ["start fx_source", "finish fx_source", "start fx_sum", "finish fx_sum"]

    log.unlink()
    proc = run_cli("run", "fx_sum", *base, cache=cache_dir, check=True)
    assert not log.exists(), "a fully cached run executed a stage"
    assert "0 ran, 1 cached" in proc.stderr and "(by recipe)" in proc.stderr  # fx_source not even looked up

    run_cli("run", "fx_sum", *base, "-p", "fx_sum.scale=2", cache=cache_dir, check=True)
    assert _lines(log) == ["start fx_sum", "finish fx_sum"], "changing fx_sum's config reran its input"

    log.unlink()
    run_cli("run", "fx_sum", *base, "-p", "fx_source.n=5", cache=cache_dir, check=True)
    assert _lines(log) == ["start fx_source", "finish fx_source", "start fx_sum", "finish fx_sum"]


def test_dry_run_says_what_changed(cache_dir: Path) -> None:
    run_cli("run", "fx_sum", cache=cache_dir, check=True)
    out = run_cli("run", "fx_sum", "-n", "-p", "fx_sum.scale=3", cache=cache_dir, check=True).stdout
    rows = {ln.split()[1]: ln for ln in out.splitlines()}
    assert rows["fx_source"].startswith("cached")
    assert rows["fx_sum"].startswith("run") and "config scale: 1.0 -> 3.0" in rows["fx_sum"]
    out = run_cli("run", "fx_sum", "-n", "-p", "fx_source.n=4", cache=cache_dir, check=True).stdout
    rows = {ln.split()[1]: ln for ln in out.splitlines()}
    assert "config n: 3 -> 4" in rows["fx_source"]
    assert "input 'src' will be recomputed" in rows["fx_sum"]
    assert _published(cache_dir, "fx_sum").__len__() == 1, "a dry run computed something"


def test_force_recomputes_only_the_named_stage(cache_dir: Path, tmp_path: Path) -> None:
    log = tmp_path / "log.txt"
    run_cli("run", "fx_sum", "-p", f"log={log}", cache=cache_dir, check=True)
    log.unlink()
    run_cli("run", "fx_sum", "-p", f"log={log}", "--force", "fx_sum", cache=cache_dir, check=True)
    assert _lines(log) == ["start fx_sum", "finish fx_sum"]
    assert len(_published(cache_dir)) == 2


def _wait_for(pred, timeout: float = 60.0) -> None:  # type: ignore[no-untyped-def]
    t0 = time.time()
    while not pred():
        if time.time() - t0 > timeout:
            raise TimeoutError
        time.sleep(0.05)


def _spawn(cache: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline", "run", *args, "--cache", str(cache)],
        cwd=ROOT, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def test_sigkill_mid_write_leaves_no_visible_artefact(cache_dir: Path, tmp_path: Path) -> None:
    log, hold = tmp_path / "log.txt", tmp_path / "hold"
    hold.touch()
    args = ("fx_source", "-p", "fx_source.n=6", "-p", f"log={log}", "-p", f"fx_source.hold={hold}")
    proc = _spawn(cache_dir, *args)
    _wait_for(lambda: "holding" in log.read_text() if log.exists() else False)
    staging = list((cache_dir / "staging").iterdir())
    assert staging and any(p.stat().st_size > 0 for p in staging[0].rglob("*.mcap")), "nothing half-written"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert _published(cache_dir) == []
    ls = run_cli("ls", cache=cache_dir, check=True)
    assert ls.stdout.strip() == ""
    assert "1 leftover staging" in run_cli("status", cache=cache_dir, check=True).stdout

    hold.unlink()
    run_cli("run", *args, cache=cache_dir, check=True)
    assert _lines(log)[-1] == "finish fx_source"
    assert len(_published(cache_dir)) == 1
    run_cli("gc", cache=cache_dir, check=True)
    assert list((cache_dir / "staging").iterdir()) == []


def test_two_processes_same_target_execute_once(cache_dir: Path, tmp_path: Path) -> None:
    log, hold = tmp_path / "log.txt", tmp_path / "hold"
    hold.touch()
    args = ("fx_source", "-p", f"log={log}", "-p", f"fx_source.hold={hold}")
    a = _spawn(cache_dir, *args)
    _wait_for(lambda: "holding" in log.read_text() if log.exists() else False)
    b = _spawn(cache_dir, *args)
    time.sleep(2.0)  # b is now waiting on the key's lock
    assert b.poll() is None
    hold.unlink()
    outs = [p.communicate(timeout=120) for p in (a, b)]
    assert a.returncode == 0 and b.returncode == 0, outs
    assert [ln for ln in _lines(log) if ln.startswith("start")] == ["start fx_source"]
    assert "[cached] fx_source" in outs[1][1]
    assert len(_published(cache_dir)) == 1


def test_failed_stage_caches_nothing_and_keep_going(cache_dir: Path) -> None:
    proc = run_cli("run", "fx_pair", cache=cache_dir)
    assert proc.returncode == 1
    err = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "fx_fail" in err[0] and "deliberate failure" in err[0]
    assert _published(cache_dir, "fx_fail") == [] and _published(cache_dir, "fx_pair") == []
    assert list((cache_dir / "staging").iterdir()) == [], "the failed stage left staging files"

    proc = run_cli("run", "fx_pair", "--keep-going", cache=cache_dir)
    assert proc.returncode == 1
    assert len(_published(cache_dir, "fx_source")) == 1, "--keep-going did not finish the independent branch"
    assert "skipped" in proc.stderr and "fx_pair" in proc.stderr
    run_cli("run", "fx_pair", "-p", "fx_fail.fail=false", cache=cache_dir, check=True)
    assert len(_published(cache_dir, "fx_pair")) == 1


def _write_values(path: Path, topic: str = "/fx/values", msg_cls: type = pb.Scalars) -> None:
    with McapWriter(path, {"stage": "test"}) as w:
        for i in range(20):
            m = msg_cls(timestamp=timestamp(i))
            w.write(topic, m, i)


@pytest.mark.parametrize(
    "case, expect",
    [
        ("truncated", "truncated or corrupt MCAP"),
        ("missing", "required topic '/fx/values' is missing"),
        ("schema", "topic '/fx/values' has schema 'gsplatvnm.Episode', expected 'gsplatvnm.Scalars'"),
        ("absent", "file not found"),
    ],
)
def test_bad_input_mcap_is_one_line_exit_2_nothing_cached(cache_dir: Path, tmp_path: Path, case: str,
                                                          expect: str) -> None:
    bad = tmp_path / f"{case}.mcap"
    if case == "truncated":
        _write_values(bad)
        data = bad.read_bytes()
        bad.write_bytes(data[: len(data) * 2 // 3])
    elif case == "missing":
        _write_values(bad, topic="/other")
    elif case == "schema":
        _write_values(bad, msg_cls=pb.Episode)
    proc = run_cli("run", "fx_ingest", "-p", f"fx_ingest.path={bad}", cache=cache_dir)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert str(bad) in lines[0] and expect in lines[0]
    assert _published(cache_dir) == []
    assert list((cache_dir / "staging").iterdir()) == []


def test_good_input_mcap_ingests(cache_dir: Path, tmp_path: Path) -> None:
    good = tmp_path / "good.mcap"
    _write_values(good)
    run_cli("run", "fx_ingest", "-p", f"fx_ingest.path={good}", cache=cache_dir, check=True)
    show = json.loads(run_cli("show", "fx_ingest", "-p", f"fx_ingest.path={good}", "--json", cache=cache_dir,
                              check=True).stdout)
    assert Path(show["artefact"]).is_file() and show["artefact"].endswith("fx_ingest.mcap")
    assert show["stage"] == "fx_ingest" and show["components"]["config"] == {"path": str(good)}


@pytest.mark.parametrize(
    "args, expect",
    [
        (("run", "nope"), "unknown target 'nope'"),
        (("run", "fx_sum", "-p", "bogus=1"), "unknown parameter 'bogus'"),
        (("run", "fx_sum", "-p", "nostage.n=1"), "no stage named 'nostage'"),
        (("run", "fx_sum", "-p", "fx_sum.n=1"), "stage 'fx_sum' has no field 'n'"),
        (("run", "fx_sum", "-p", "n=1"), "n is not a global parameter; use fx_source.n"),
        (("run", "fx_sum", "-p", "fx_source.n=zero"), "fx_source.n: 'zero' is not a valid int"),
        (("run", "fx_sum", "-p", "fx_source.n=0"), "fx_source.n: must be >= 1"),
        (("run", "fx_sum", "-p", "n"), "is not of the form key=value"),
        (("show", "fx_sum"), "is not cached"),
    ],
)
def test_usage_errors_are_one_line_exit_2(cache_dir: Path, args: tuple[str, ...], expect: str) -> None:
    proc = run_cli(*args, cache=cache_dir)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], proc.stderr


def test_config_file_and_qualified_overrides(cache_dir: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[fx_source]\nn = 4\n[fx_sum]\nscale = 0.5\n")
    run_cli("run", "fx_sum", "--config", str(cfg), "-p", "fx_source.value=2", cache=cache_dir, check=True)
    show = json.loads(run_cli("show", "fx_sum", "--config", str(cfg), "-p", "fx_source.value=2", "--json",
                              cache=cache_dir, check=True).stdout)
    from pipeline.io.mcap_io import McapReader

    with McapReader(Path(show["artefact"])) as r:
        (msg,) = r.read_all("/fx/sum", pb.Scalars)
    assert msg.values["sum"] == pytest.approx(0.5 * 2 * (0 + 1 + 2 + 3))


EDIT_STAGE = '''
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.stage import stage
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb
from edit_pkg import helper


@dataclass(frozen=True)
class EditConfig:
    marker: str = ""  # while this file exists, the stage "saves an edit" of its helper as it runs


@stage("fx_edit", config=EditConfig, topics={"/fx/values": "gsplatvnm.Scalars"}, description="fixture: edits")
def fx_edit(ctx, cfg):
    marker = Path(cfg.marker)
    if marker.exists():
        marker.unlink()
        path = Path(helper.__file__)
        path.write_text(path.read_text() + "# edited while running\\n")
    with ctx.writer() as w:
        w.write("/fx/values", pb.Scalars(timestamp=timestamp(0), values={"v": helper.value()}), 0)
'''


def test_a_source_edit_during_the_run_caches_nothing(cache_dir: Path, tmp_path: Path) -> None:
    pkg = tmp_path / "plug" / "edit_pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("def value():\n    return 1.0\n")
    (pkg / "stage.py").write_text(EDIT_STAGE)
    marker = tmp_path / "edit-now"
    marker.write_text("")
    env = cli_env(GSPLATVNM_PLUGINS="edit_pkg.stage", PYTHONPATH=f"{tmp_path / 'plug'}{os.pathsep}{ROOT}")
    cmd = [sys.executable, "-m", "pipeline", "run", "fx_edit", "-p", f"fx_edit.marker={marker}",
           "--cache", str(cache_dir)]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    err = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert proc.returncode == 1 and len(err) == 1, proc.stderr
    assert "source changed" in err[0] and "helper.py" in err[0]
    assert _published(cache_dir, "fx_edit") == [] and list((cache_dir / "staging").iterdir()) == []
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr  # the edit is on disk now and in the key
    assert len(_published(cache_dir, "fx_edit")) == 1


LOADED_STAGE = '''
import importlib
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.stage import Dep, stage
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb


@dataclass(frozen=True)
class LoadedConfig:
    marker: str = ""


@stage("fx_loader", config=LoadedConfig, topics={"/fx/values": "gsplatvnm.Scalars"}, description="fixture")
def fx_loader(ctx, cfg):
    # imports the helper out of sight of its code closure, then, while the marker exists, edits it on disk
    helper = importlib.import_module("loaded_pkg.helper")
    marker = Path(cfg.marker)
    if marker.exists():
        marker.unlink()
        path = Path(helper.__file__)
        path.write_text(path.read_text().replace("return 1.0", "return 2.0"))
    with ctx.writer() as w:
        w.write("/fx/values", pb.Scalars(timestamp=timestamp(0), values={"v": 0.0}), 0)
'''

USER_STAGE = '''
from dataclasses import dataclass

from pipeline.core.stage import Dep, stage
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb
from loaded_pkg.stage import LoadedConfig


@stage("fx_user", config=LoadedConfig, deps=lambda cfg: {"first": Dep("fx_loader")},
       topics={"/fx/values": "gsplatvnm.Scalars"}, description="fixture: uses the helper loaded before the edit")
def fx_user(ctx, cfg):
    from loaded_pkg import helper

    with ctx.writer() as w:
        w.write("/fx/values", pb.Scalars(timestamp=timestamp(0), values={"v": helper.value()}), 0)
'''


def test_a_module_loaded_before_an_edit_is_not_cached_under_the_edited_key(cache_dir: Path, tmp_path: Path) -> None:
    """fx_loader imports the helper and then edits it; fx_user (another module, so its key is computed after the
    edit), in the same process, runs the loaded (old) helper. Its key must not be the edited file's: it fails
    instead of caching 1.0 under the key of 2.0."""
    pkg = tmp_path / "plug" / "loaded_pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("def value():\n    return 1.0\n")
    (pkg / "stage.py").write_text(LOADED_STAGE)
    (pkg / "user.py").write_text(USER_STAGE)  # its own module: its code closure is hashed after the edit
    marker = tmp_path / "edit-now"
    marker.write_text("")
    env = cli_env(GSPLATVNM_PLUGINS="loaded_pkg.stage,loaded_pkg.user",
                  PYTHONPATH=f"{tmp_path / 'plug'}{os.pathsep}{ROOT}")
    cmd = [sys.executable, "-m", "pipeline", "run", "fx_user", "-p", f"fx_loader.marker={marker}",
           "-p", f"fx_user.marker={marker}", "--cache", str(cache_dir)]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    err = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert proc.returncode == 1 and len(err) == 1, proc.stderr
    assert "source changed" in err[0] and "helper.py" in err[0]
    assert _published(cache_dir, "fx_user") == []
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    show = json.loads(subprocess.run([*cmd[:3], "show", "fx_user", *cmd[5:7], "--json", *cmd[7:]], cwd=ROOT,
                                     env=env, capture_output=True, text=True, timeout=300, check=True).stdout)
    from pipeline.io.mcap_io import McapReader

    with McapReader(Path(show["artefact"])) as r:
        (msg,) = r.read_all("/fx/values", pb.Scalars)
    assert msg.values["v"] == 2.0  # the edited helper, under the edited key


def test_a_stage_may_depend_on_itself_with_another_config(tmp_path: Path) -> None:
    """DAgger's shape: round r's stage reads round r-1's output of the same stage; a true cycle is refused."""
    import tests.core.fixture_stages  # noqa: F401  (registers the fixture stages)
    from pipeline.core.executors import make_executor
    from pipeline.core.graph import resolve, topo_order
    from pipeline.core.runner import Runner
    from pipeline.errors import UsageError

    root = resolve("fx_chain", {"fx_chain.depth": "3"})
    assert sorted(n.config.depth for n in topo_order(root)) == [0, 1, 2, 3]
    report = Runner(Cache(tmp_path / "c"), make_executor("local")).run(root)
    with McapReaderForTest(report.artefacts[id(root)].mcap) as r:
        assert [m.values["v"] for _, m in r.messages("/fx/values")] == [6.0]  # 3 + 2 + 1 + 0
    with pytest.raises(UsageError, match="dependency cycle: fx_chain -> fx_chain"):
        resolve("fx_chain", {"fx_chain.loop": "true"})


def test_operational_fields_stay_out_of_the_key(tmp_path: Path) -> None:
    """A field that changes how a stage runs, not what it makes (vnm.resume_dir): setting it finds the
    artefact of a run without it; an unknown operational field is refused at registration."""
    import tests.core.fixture_stages  # noqa: F401  (registers the fixture stages)
    from pipeline.core.executors import make_executor
    from pipeline.core.graph import resolve
    from pipeline.core.runner import Runner
    from pipeline.core.stage import stage

    cache = Cache(tmp_path / "c")
    first = Runner(cache, make_executor("local")).run(resolve("fx_chain", {"fx_chain.depth": "1"}))
    again = Runner(cache, make_executor("local"), skip_upstream=False).run(
        resolve("fx_chain", {"fx_chain.depth": "1", "fx_chain.note": "elsewhere"}))
    assert first.executed and again.executed == [] and len(again.hits) == 2
    keys = [{a.key for a in r.artefacts.values()} for r in (first, again)]
    assert keys[0] == keys[1]
    assert all("note" not in a.manifest["components"]["config"] for a in again.artefacts.values())
    other = Runner(cache, make_executor("local")).run(resolve("fx_chain", {"fx_chain.depth": "2"}))
    assert len(other.executed) == 1, "a field that is not operational still changes the key"

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        x: int = 0

    with pytest.raises(TypeError, match="operational fields"):
        stage("fx_bad_operational", config=Cfg, operational=("y",))


def test_a_node_found_by_its_recipe_key_needs_nothing_upstream(tmp_path: Path) -> None:
    """Recipe keys: the second run takes fx_sum from the cache without looking at fx_source (even when that
    entry is gone); --force of the input turns this off; another config is another recipe; a damaged entry filed
    under a recipe key is quarantined and the chain computes it again."""
    import tests.core.fixture_stages  # noqa: F401
    from pipeline.core.executors import make_executor
    from pipeline.core.graph import resolve
    from pipeline.core.runner import Runner, recipe_key

    cache = Cache(tmp_path / "c")
    root = resolve("fx_sum", {"fx_source.n": "4"})
    first = Runner(cache, make_executor("local"), verbose=False).run(root)
    assert sorted(first.executed) == ["fx_source", "fx_sum"]
    src = first.artefacts[id(root.inputs["src"])]
    assert src.manifest["recipe"] == recipe_key(root.inputs["src"]) and "commit" in src.manifest["git"]
    cache.remove(src.key)  # upstream gone: not needed
    assert cache.prune_recipes(dry_run=True) == 1  # its recipe record dangles (`pipeline gc` removes it)
    again = Runner(cache, make_executor("local"), verbose=False).run(resolve("fx_sum", {"fx_source.n": "4"}))
    assert again.executed == [] and again.hits == ["fx_sum"]
    plan = Runner(cache, None).plan(resolve("fx_sum", {"fx_source.n": "4"}))
    assert [(i.node.name, i.action) for i in plan] == [("fx_source", "skip"), ("fx_sum", "cached")]
    forced = Runner(cache, make_executor("local"), force={"fx_source"}, verbose=False).run(
        resolve("fx_sum", {"fx_source.n": "4"}))
    assert forced.executed == ["fx_source"] and forced.hits == ["fx_sum"]  # same bytes again: fx_sum is a key hit
    other = Runner(cache, make_executor("local"), verbose=False).run(resolve("fx_sum", {"fx_source.n": "5"}))
    assert sorted(other.executed) == ["fx_source", "fx_sum"]
    top = next(iter(again.artefacts.values()))
    (top.dir / "fx_sum.mcap").write_bytes(b"damaged")
    healed = Runner(cache, make_executor("local"), verbose=False).run(resolve("fx_sum", {"fx_source.n": "4"}))
    assert healed.executed == ["fx_sum"] and healed.hits == ["fx_source"]
    assert cache.quarantined(), "the damaged entry was moved aside"


def test_cells_run_depth_first_so_an_interrupted_sweep_leaves_whole_cells(tmp_path: Path) -> None:
    """With one job in flight, each cell's chain (fx_source, then fx_sum) finishes before the next cell starts."""
    import tests.core.fixture_stages  # noqa: F401
    from pipeline.core.executors import LocalExecutor
    from pipeline.core.graph import resolve
    from pipeline.core.runner import Runner

    log = tmp_path / "log.txt"
    root = resolve("fx_cells", {"fx_cells.cells": "3", "log": str(log)})
    rep = Runner(Cache(tmp_path / "c"), LocalExecutor(), verbose=False).run(root)
    assert not rep.failures
    starts = [line.split()[1] for line in log.read_text().splitlines() if line.startswith("start")]
    assert starts == ["fx_source", "fx_sum"] * 3, starts
    assert rep.executed == ["fx_source", "fx_sum"] * 3 + ["fx_cells"]
