"""A slice of tools/fault_campaign.py: seeded corruptions of real cached artefacts, every one handled cleanly."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from tests.conftest import load_tool


def _campaign() -> ModuleType:
    return load_tool("fault_campaign")


def test_every_mutation_kind_is_rejected_or_recomputed(tmp_path: Path) -> None:
    fc = _campaign()
    pristine = fc.build_pristine(tmp_path)
    # 11 cases cycle once through every mutation (record/chunk surgery, flips, truncation, sidecar damage).
    rows = fc.run_mutations(tmp_path, pristine, cases=11, stage_cases=11, seed=3, kinds=("scene", "episodes"))
    assert len(rows) == 6  # diff in the cache, diff outside it, the consuming stage; for both kinds
    for r in rows:
        assert r["tried"] == 11 and r["clean"] == 11, f"not handled cleanly: {r}"
    assert not fc.cache_problems(pristine), "the campaign damaged its pristine copy"
