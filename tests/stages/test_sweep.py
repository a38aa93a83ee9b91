"""evaluate and sweep on the tiny env: per-episode rows, a summary that matches them, and the report."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb

P = ["-p", "sweep.envs=tiny", "-p", "sweep.db_sizes=tiny:40", "-p", "sweep.methods=oracle", "-p", "trials=2",
     "-p", "sweep.max_steps=6", "-p", "explore.frontier.initial_spin=false", "-p", "episodes.min_geodesic=1.5",
     "-p", "width=96", "-p", "height=54",
     "-p", "vnm.checkpoint=none", "-p", "vnm.train.steps=3", "-p", "vnm.num_scenes=1", "-p", "vnm.traj_len=24",
     "-p", "vnm.train.batch_size=4"]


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
        rrd = r.sidecar("report/trajectories.rrd")
        assert r.sidecar("report/traj-tiny-40-oracle.png").stat().st_size > 5000, "a trajectory figure per cell"
        assert "## Trajectories" in report and "![traj-tiny-40-oracle](traj-tiny-40-oracle.png)" in report
    from pipeline.replay import rerun_exe

    printed = subprocess.run([rerun_exe(), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120)
    assert printed.returncode == 0, printed.stderr
    assert " - /world/tiny/mesh.ply - " not in printed.stdout, "the mesh's ceiling would hide the paths"
    assert " - /maps/tiny/" in printed.stdout, "the scene's occupancy map is in the recording"
    for entity in ("/world/episode/0/tiny-40-oracle/trajectory",
                   "/world/episode/1/tiny-40-oracle/trajectory", "/world/tiny/floor_plan"):
        assert f" - {entity} - " in printed.stdout, f"{entity} missing from the sweep's recording"
    assert [(x.env, x.db_size, x.method, x.episode) for x in rows] == [("tiny", 40, "oracle", 0),
                                                                        ("tiny", 40, "oracle", 1)]
    assert all(x.steps <= 6 and x.pe_success and 0.0 <= x.spl <= 1.0 for x in rows)
    assert len(csv) == 3 and csv[0].startswith("env,db_size,method")
    sr = sum(x.success for x in rows) / 2
    assert f"| tiny | 40 | oracle | 2 | {sr:.2f} |" in report
    # A second run is a cache hit for every cell.
    assert main(["run", "sweep", *P, "-n", "--cache", str(cache)]) == 0
    out = capsys.readouterr().out
    assert all(line.startswith(("cached", "(")) for line in out.splitlines() if line.strip()), out
    assert "commit" in csv[0].split(","), "the code commit of every row"


def test_wilson_interval_matches_known_values() -> None:
    from pipeline.report import wilson_interval

    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-3
    lo, hi = wilson_interval(10, 10)
    assert abs(lo - 0.7225) < 1e-3 and hi == 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)


def _row(env: str, db: int, method: str, episode: int, success: bool) -> pb.EvaluationRow:
    won = "reached: within 0.5 m of the goal" if episode == 0 else "navigator: goal reached"
    reason = won if success else ("max_steps (10) without reaching" if episode % 2 else
                                  "navigator stopped 2.00 m from the goal (radius 0.5 m)")
    return pb.EvaluationRow(env=env, db_size=db, method=method, episode=episode, success=success,
                            spl=0.5 * success, pe_success=True, vf_success=success, path_length_m=3.0, steps=10,
                            final_distance_m=0.2 if success else 2.0, reason=reason,
                            min_distance_m=0.2 if success else 0.5 * episode)


def test_report_pairs_methods_episode_by_episode_and_lists_missing_cells(tmp_path: Path) -> None:
    import polars as pl

    from pipeline.report import missing_cells, outcome_table, paired_table, rows_frame, write_report

    outcomes = {"gsplatvnm": [True, True, False, False], "itg": [True, False, True, False]}
    rows = [_row("small", 300, m, i, s) for m, ss in outcomes.items() for i, s in enumerate(ss)]
    df = rows_frame(rows)
    paired = paired_table(df).row(0, named=True)
    assert (paired["method"], paired["n"], paired["only gsplatvnm"], paired["only method"], paired["both"],
            paired["neither"]) == ("itg", 4, 1, 1, 1, 1)
    assert paired["McNemar p"] == 1.0  # one discordant pair each way
    from pipeline.report import PAPER, mcnemar_p

    assert mcnemar_p(8, 3) == pytest.approx(0.2266, abs=1e-4) and mcnemar_p(13, 2) == pytest.approx(0.0074, abs=1e-4)
    assert PAPER[("itg", "medium")] == (0.27, 0.34, 0.51) and PAPER[("no-itg", "large")] == (0.34, 0.20, 0.18)
    missing = missing_cells(df)
    assert "small/300" not in missing and "small/500" in missing and "large/3000" in missing and len(missing) == 9
    paths = write_report(rows, tmp_path, "t")
    md = (tmp_path / "report.md").read_text()
    assert {p.name for p in paths} == {"rows.csv", "spl.png", "sr.png", "report.md"}
    assert "| small | 300 | gsplatvnm | 4 | 0.50 | 0.15-0.85 |" in md
    assert "not in this report: small/500" in md
    assert "| no-itg | medium | 0.3 | 0.34 | 0.05 |" in md, "the paper's whole Table I is in the report"
    assert "| 2000 | 2300 | 442 |" in md, "and its Table II"
    ends = outcome_table(df).filter(pl.col("method") == "gsplatvnm").row(0, named=True)
    assert (ends["reached"], ends["reached, stopped"], ends["stopped early"], ends["max_steps"]) == (1, 1, 1, 1)
    assert (ends["median final m"], ends["median closest m"]) == (pytest.approx(1.1), pytest.approx(0.6))


def test_sweep_maps_large_dbs_with_the_global_mapper() -> None:
    from pipeline.stages.sweep import SweepConfig, cells

    deps = cells(SweepConfig(methods=("oracle",)))
    assert deps["large-3000-oracle"].params["sfm.colmap.mapper"] == "global"
    assert deps["large-2000-oracle"].params["sfm.colmap.mapper"] == "global"
    assert "sfm.colmap.mapper" not in deps["large-1000-oracle"].params
    assert all("sfm.colmap.mapper" not in d.params for d in cells(SweepConfig(global_mapper_above=0)).values())
