"""tools/bench_tracking.py --compare: tracking episodes.csv files paired by (env, episode), exact McNemar."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import pytest

from tests.conftest import load_tool


def _tool() -> ModuleType:
    return load_tool("bench_tracking")


def _csv(path: Path, rows: list[tuple[str, int, bool]]) -> Path:
    lines = ["env,episode,success,spl"] + [f"{e},{i},{ok},0.5" for e, i, ok in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_compare_pairs_episodes_and_tests_the_discordant_ones(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    tool = _tool()
    # base: 8 of 10 reached; other: the same but 6 base successes lost and one failure won (and an extra
    # episode the base never ran, which must not count).
    base = [("val-0", i, i < 8) for i in range(10)]
    other = [("val-0", i, (i >= 6) if i < 8 else i == 8) for i in range(10)] + [("val-1", 0, True)]
    a, b = _csv(tmp_path / "base.csv", base), _csv(tmp_path / "other.csv", other)
    assert tool.main(["--compare", str(a), str(b)]) == 0
    out = capsys.readouterr().out.splitlines()
    row = [line for line in out if line.strip().startswith("other.csv")][0].split("|")
    assert int(row[1]) == 10 and row[2].strip() == "0.30" and row[3].strip() == "0.11-0.60"  # Wilson, 3 of 10
    assert row[4].strip() == "6 / 1"
    assert float(row[5]) == pytest.approx(0.125)  # binomial two-sided, 1 of 7


def test_compare_pools_seeds_pairing_the_kth_file_of_each_run(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    tool = _tool()
    # two seeds of the same 4 episodes: the other run loses episode 0 on seed 0 and wins episode 3 on seeds 0 and 1
    b0 = _csv(tmp_path / "b0.csv", [("val-0", i, i < 3) for i in range(4)])
    b1 = _csv(tmp_path / "b1.csv", [("val-0", i, i < 3) for i in range(4)])
    o0 = _csv(tmp_path / "o0.csv", [("val-0", i, i != 0) for i in range(4)])
    o1 = _csv(tmp_path / "o1.csv", [("val-0", i, True) for i in range(4)])
    assert tool.main(["--compare", f"{b0},{b1}", f"{o0},{o1}"]) == 0
    out = capsys.readouterr().out.splitlines()
    row = [line for line in out if line.strip().startswith("o0.csv (+1 pooled)")][0].split("|")
    assert int(row[1]) == 8 and row[2].strip() == "0.88" and row[4].strip() == "1 / 2"
    assert float(row[5]) == pytest.approx(1.0)
    assert tool.main(["--compare", f"{b0},{b1}", str(o0)]) == 2
    assert "as many files" in capsys.readouterr().err


def test_compare_refuses_a_file_that_is_not_an_episodes_csv(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    tool = _tool()
    bad = tmp_path / "rows.csv"
    bad.write_text("env,method\nsmall,oracle\n")
    assert tool.main(["--compare", str(bad), str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rows.csv" in err[0] and "episodes.csv" in err[0]
