"""The code part of a cache key: the closure of the modules a stage can execute, one hash per module."""

from __future__ import annotations

import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipeline.core import hashing
from pipeline.core.hashing import CLOSURE_ALWAYS, code_closure


def _forget() -> None:
    """Drop the memoised closures, module lookups and parses (the fixture package changes between tests)."""
    for fn in (hashing.code_closure, hashing._module_file, hashing._parse, hashing._used_imports):
        fn.cache_clear()
    hashing._SEEN_SOURCES.clear()

FILES = {
    "__init__.py": "from cc_pkg.reexport import shout  # a re-export nobody here uses\n",
    "reexport.py": "def shout():\n    return 'x'\n",
    "stage.py": """
        from cc_pkg.helpers import used
        from . import rel


        def run():
            from cc_pkg import lazy
            return used() + rel.VALUE + lazy.VALUE
        """,
    "helpers.py": """
        import json  # outside the package: never followed


        def used():
            return _inner()


        def _inner():
            from cc_pkg import deep
            return deep.VALUE


        def unused():
            from cc_pkg import other
            return other.VALUE
        """,
    "rel.py": "VALUE = 1\n",
    "lazy.py": "VALUE = 2\n",
    "deep.py": "VALUE = 3\n",
    "other.py": "VALUE = 4\n",
}


@pytest.fixture
def pkg(tmp_path: Path) -> Iterator[Path]:
    root = tmp_path / "cc_pkg"
    root.mkdir()
    for name, text in FILES.items():
        (root / name).write_text(textwrap.dedent(text))
    sys.path.insert(0, str(tmp_path))
    _forget()
    yield root
    sys.path.remove(str(tmp_path))
    for name in [m for m in sys.modules if m.startswith("cc_pkg")]:
        del sys.modules[name]
    _forget()


def test_closure_follows_what_the_stage_can_execute(pkg: Path) -> None:
    mods = set(code_closure(("cc_pkg.stage",)))
    assert mods == {"cc_pkg", "cc_pkg.stage", "cc_pkg.helpers", "cc_pkg.rel", "cc_pkg.lazy", "cc_pkg.deep"}
    assert "cc_pkg.other" not in mods  # only reachable from a function the stage never imports
    assert "cc_pkg.reexport" not in mods  # the package __init__ runs, but its re-export is not used


def test_editing_a_helper_changes_the_hash_and_an_unused_module_does_not(pkg: Path) -> None:
    before = code_closure(("cc_pkg.stage",))
    (pkg / "other.py").write_text("VALUE = 40\n")
    _forget()
    assert code_closure(("cc_pkg.stage",)) == before
    (pkg / "deep.py").write_text("VALUE = 30\n")
    _forget()
    after = code_closure(("cc_pkg.stage",))
    assert after["cc_pkg.deep"] != before["cc_pkg.deep"]
    assert {k: v for k, v in after.items() if k != "cc_pkg.deep"} == {
        k: v for k, v in before.items() if k != "cc_pkg.deep"}


def test_a_package_root_counts_whole_and_a_missing_root_is_an_error(pkg: Path) -> None:
    assert "cc_pkg.other" in code_closure(("cc_pkg",))
    with pytest.raises(ModuleNotFoundError):
        code_closure(("cc_pkg.nope",))


def test_pipeline_stages_include_the_helpers_they_import() -> None:
    from pipeline.core.stage import get_stage, load_stages
    from pipeline.stages.targets import TargetsConfig

    load_stages()
    spec = get_stage("targets")
    itg = code_closure(spec.code_modules(TargetsConfig(method="itg")))
    assert "pipeline.baselines.itg" in itg  # the method's builder imports it; the stage module does not
    assert not any(m.startswith("pipeline.core") and m not in CLOSURE_ALWAYS for m in itg)
    sfm = code_closure(tuple(sorted(set(get_stage("sfm").code))))
    assert "pipeline.sim.drives" not in sfm  # sfm reads explore's artefact, it never drives the robot


def test_a_methods_key_covers_its_own_builder_only() -> None:
    """Oracle targets never run the pose search, the splat or the ITG: editing those does not recompute them."""
    from pipeline.core.stage import get_stage, load_stages
    from pipeline.stages.targets import TargetsConfig

    load_stages()
    spec = get_stage("targets")
    oracle = code_closure(spec.code_modules(TargetsConfig(method="oracle")))
    gsplat = code_closure(spec.code_modules(TargetsConfig(method="gsplatvnm")))
    assert "pipeline.methods.oracle" in oracle and "pipeline.methods.gsplatvnm" not in oracle
    # (pipeline.baselines.itg is in: TargetsConfig holds the ITG's ItgConfig, whatever the method)
    for absent in ("pipeline.nav.searcher", "pipeline.nav.posesearch", "pipeline.methods.itg", "pipeline.splat.ply",
                   "pipeline.stages.localize", "pipeline.vnm.model"):
        assert absent not in oracle, absent
    assert "pipeline.sim.render" in oracle and "pipeline.splat.ply" in gsplat


def test_every_key_covers_the_thread_state_the_runner_settles() -> None:
    from pipeline.core.stage import iter_specs, load_stages

    load_stages()
    for spec in iter_specs():
        closure = code_closure(spec.code_modules(spec.config()))
        assert set(CLOSURE_ALWAYS) <= set(closure), spec.name


def test_type_checking_imports_do_not_count(pkg: Path) -> None:
    """An import only a type checker runs (``if TYPE_CHECKING:``) is not code the stage can execute; its
    ``else`` branch is."""
    (pkg / "typed.py").write_text(textwrap.dedent("""
        from typing import TYPE_CHECKING

        if TYPE_CHECKING:
            from cc_pkg import other
        else:
            from cc_pkg import lazy


        def f(x: "other.T") -> int:
            return lazy.VALUE
        """))
    (pkg / "user.py").write_text("from cc_pkg.typed import f\n\n\ndef g():\n    return f(1)\n")
    _forget()
    for root in ("cc_pkg.typed", "cc_pkg.user"):
        mods = set(code_closure((root,)))
        assert "cc_pkg.lazy" in mods and "cc_pkg.other" not in mods, root
