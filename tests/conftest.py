from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

import pipeline  # noqa: F401  (first: pins the CPU instruction set before numpy and torch load)

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = "tests.core.fixture_stages"

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def clearance_excess_along(grid: Any, path: Any) -> Any:
    """Clearance beyond what a free cell needs (m), at points a quarter cell apart along a polyline (N, 2) on an
    ``OccupancyGrid``; negative off free cells."""
    from pipeline.sim.drives import densify

    return grid.clearance_many(densify(path, 0.25 * grid.resolution)) - 0.5 * grid.resolution - grid.robot_radius


def load_tool(name: str) -> ModuleType:
    """Import ``tools/<name>.py`` (scripts, not a package) as a module."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def cli_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["GSPLATVNM_PLUGINS"] = PLUGIN
    env.update(extra)
    return env


def run_cli(*args: str, cache: Path, check: bool = False, **kw: object) -> subprocess.CompletedProcess[str]:
    """Run ``python -m pipeline`` in a subprocess with the fixture stages loaded."""
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", *args, "--cache", str(cache)],
        cwd=ROOT, env=cli_env(), capture_output=True, text=True, timeout=600, **kw,  # type: ignore[call-overload]
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"pipeline {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


def show_manifest(target: str, cache: Path, args: list[str], capsys: pytest.CaptureFixture[str]) -> dict:  # type: ignore[type-arg]
    """``pipeline show TARGET ARGS --json`` in-process: the cached target's manifest (must exist)."""
    import json

    from pipeline.cli import main

    capsys.readouterr()
    assert main(["show", target, *args, "--json", "--cache", str(cache)]) == 0
    return json.loads(capsys.readouterr().out)  # type: ignore[no-any-return]


@pytest.fixture
def cache_dir(tmp_path: Path) -> Path:
    return tmp_path / "cache"
