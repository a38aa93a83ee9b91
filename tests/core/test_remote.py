"""A sweep resumed on a fresh cache from pushed cells: ``pipeline push`` / ``pipeline pull`` and recipe keys.

The finished cells of a sweep (its ``evaluate`` artefacts) are pushed to a folder, as a session commits them
under ``datasets/results/``; a fresh cache pulls them and the sweep runs nothing upstream of them.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.core.cache import Cache
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb
from tests.stages.test_sweep import P


def _rows(capsys: pytest.CaptureFixture[str], cache: Path) -> list[bytes]:
    capsys.readouterr()
    assert main(["show", "sweep", *P, "--json", "--cache", str(cache)]) == 0
    art = Path(json.loads(capsys.readouterr().out)["artefact"])
    with McapReader(art) as r:
        return [m.SerializeToString() for m in r.read_all("/sweep/rows", pb.EvaluationRow)]


def test_pushed_cells_resume_a_sweep_on_a_fresh_cache(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    first, remote = tmp_path / "first", tmp_path / "cells"
    assert main(["run", "sweep", *P, "--cache", str(first)]) == 0
    rows = _rows(capsys, first)
    assert main(["push", "sweep", str(remote), "--stage", "evaluate", *P, "--cache", str(first)]) == 0
    assert "pushed 1 artefacts" in capsys.readouterr().out
    index = list(csv.DictReader(open(remote / "index.csv")))
    assert [r["stage"] for r in index] == ["evaluate"] and len(index[0]["commit"]) >= 7
    assert json.loads(index[0]["config"]) == {}  # evaluate has no parameters: its targets input carries the method

    fresh = tmp_path / "fresh"
    assert main(["pull", str(remote), "--cache", str(fresh)]) == 0
    assert "(1 new to the cache)" in capsys.readouterr().out
    assert main(["run", "sweep", *P, "-n", "--cache", str(fresh)]) == 0
    plan = capsys.readouterr().out
    ran = {line.split()[1] for line in plan.splitlines() if line.startswith("run")}
    assert ran == {"scene", "sweep"}, plan  # the floor plan under the figures, and the report
    assert "cached evaluate" in plan and "by recipe" in plan
    assert main(["run", "sweep", *P, "--cache", str(fresh)]) == 0
    assert sorted(a.stage for a in Cache(fresh).iter_artefacts()) == ["evaluate", "scene", "sweep"]
    assert _rows(capsys, fresh) == rows, "the resumed sweep reports the pushed cell's rows"

    # Another config is another recipe: nothing of the pushed cell stands in for it.
    assert main(["run", "sweep", *P, "-p", "trials=3", "-n", "--cache", str(fresh)]) == 0
    assert "run    rollout" in capsys.readouterr().out


def test_a_damaged_remote_is_refused_whole(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    remote = tmp_path / "cells"
    (remote / "objects").mkdir(parents=True)
    assert main(["pull", str(remote), "--cache", str(tmp_path / "c")]) == 0  # empty: nothing to do
    capsys.readouterr()
    obj = remote / "objects" / "ab" / ("ab" * 32)
    obj.mkdir(parents=True)
    (obj / "evaluate.mcap").write_bytes(b"not the file the manifest describes")
    (obj / "manifest.json").write_text(json.dumps({
        "key": "ab" * 32, "stage": "evaluate", "artefact_name": "evaluate.mcap",
        "files": {"evaluate.mcap": {"sha256": "0" * 64, "bytes": 35}}}))
    assert main(["pull", str(remote), "--cache", str(tmp_path / "c2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "evaluate.mcap does not match its manifest" in err[0] and str(obj) in err[0]
    assert not list(Cache(tmp_path / "c2").iter_artefacts()), "nothing imported"
    assert main(["pull", str(tmp_path / "nowhere"), "--cache", str(tmp_path / "c3")]) == 2
