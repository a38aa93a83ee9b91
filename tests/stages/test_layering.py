"""The stage layer's contract: stages talk only through artefacts.

A stage module imports artefact contracts (``pipeline.artefacts``), methods (``pipeline.methods``), the shared
config fields (``pipeline.stages.common``) and the libraries, never another stage; artefact contracts import no
stage or method; the libraries import none of the three layers above them. Imports inside functions and
``TYPE_CHECKING`` blocks count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[2] / "pipeline"
SHARED = "pipeline.stages.common"
LIBRARIES = ("sim", "sfm", "splat", "nav", "vnm", "baselines", "io", "ingest")


def _imports(path: Path, package: str | None = None) -> set[str]:
    """Every module a file imports (``from a.b import c`` gives ``a.b`` and ``a.b.c``), anywhere in the file;
    relative imports resolve against ``package`` (default: the file's own)."""
    if package is None:
        package = ".".join(path.relative_to(PKG.parent).with_suffix("").parts[:-1])
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, *([base] if base else [])])
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
    return out


def _stage_modules() -> list[Path]:
    return sorted(p for p in (PKG / "stages").glob("*.py") if p.name not in ("__init__.py", "common.py"))


def _offending(path: Path, forbidden: tuple[str, ...], allowed: tuple[str, ...] = (),
               package: str | None = None) -> list[str]:
    return sorted(m for m in _imports(path, package)
                  if any(m == f or m.startswith(f + ".") for f in forbidden) and m not in allowed)


@pytest.mark.parametrize("path", _stage_modules(), ids=lambda p: p.stem)
def test_a_stage_imports_no_other_stage(path: Path) -> None:
    stages = tuple(f"pipeline.stages.{p.stem}" for p in _stage_modules() if p != path)
    assert not _offending(path, stages), f"{path.name} imports another stage"


def test_artefacts_and_methods_import_no_stage() -> None:
    for path in sorted((PKG / "artefacts").glob("*.py")):
        assert not _offending(path, ("pipeline.stages", "pipeline.methods")), path.name
    for path in sorted((PKG / "methods").glob("*.py")):
        shared = ("pipeline.stages", SHARED, f"{SHARED}.scene_grid")
        assert not _offending(path, ("pipeline.stages",), allowed=shared), path.name


@pytest.mark.parametrize("lib", LIBRARIES)
def test_libraries_import_no_stage_layer(lib: str) -> None:
    for path in sorted((PKG / lib).rglob("*.py")):
        assert not _offending(path, ("pipeline.stages", "pipeline.artefacts", "pipeline.methods")), path


def test_the_checker_sees_a_stage_import(tmp_path: Path) -> None:
    """The rule catches a stage->stage import inside a function, and a relative one."""
    bad = tmp_path / "probe.py"
    bad.write_text("def f():\n    from pipeline.stages.targets import TargetsConfig\n"
                   "    from .plan import PlanConfig\n")
    found = _offending(bad, ("pipeline.stages.targets", "pipeline.stages.plan"), package="pipeline.stages")
    assert found == ["pipeline.stages.plan", "pipeline.stages.plan.PlanConfig", "pipeline.stages.targets",
                     "pipeline.stages.targets.TargetsConfig"]
