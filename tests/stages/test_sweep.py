"""evaluate and sweep on the tiny env: per-episode rows, a summary that matches them, and the report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb

P = ["-p", "envs=tiny", "-p", "db_sizes=tiny:40", "-p", "methods=oracle", "-p", "trials=2", "-p", "max_steps=6",
     "-p", "initial_spin=false", "-p", "min_geodesic=1.5", "-p", "width=96", "-p", "height=54",
     "-p", "vnm.checkpoint=none", "-p", "vnm.steps=3", "-p", "vnm.num_scenes=1", "-p", "vnm.traj_len=24",
     "-p", "vnm.batch_size=4"]


def test_sweep_writes_rows_summary_and_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    assert main(["run", "sweep", *P, "--cache", str(cache)]) == 0
    capsys.readouterr()
    assert main(["show", "sweep", *P, "--json", "--cache", str(cache)]) == 0
    art = Path(json.loads(capsys.readouterr().out)["artefact"])
    with McapReader(art) as r:
        rows = r.read_all("/sweep/rows", pb.EvaluationRow)
        report = r.sidecar("report/report.md").read_text()
        assert r.sidecar("report/spl.png").stat().st_size > 1000
        csv = r.sidecar("report/rows.csv").read_text().splitlines()
    assert [(x.env, x.db_size, x.method, x.episode) for x in rows] == [("tiny", 40, "oracle", 0),
                                                                        ("tiny", 40, "oracle", 1)]
    assert all(x.steps <= 6 and x.pe_success and 0.0 <= x.spl <= 1.0 for x in rows)
    assert len(csv) == 3 and csv[0].startswith("env,db_size,method")
    sr = sum(x.success for x in rows) / 2
    assert f"| tiny | 40 | oracle | 2 | {sr:.2f} |" in report
    # A second run is a cache hit for every cell.
    assert main(["run", "sweep", *P, "-n", "--cache", str(cache)]) == 0
    out = capsys.readouterr().out
    assert all(line.startswith("cached") for line in out.splitlines() if line.strip())
