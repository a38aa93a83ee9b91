"""sfm and splat stages on the tiny env: registered poses in metres, a COLMAP sidecar, a trained PLY."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.artefacts.sfm import read_sfm
from pipeline.cli import main
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb
from tests.conftest import show_manifest

P = ["-p", "env=tiny", "-p", "db_size=40", "-p", "explore.frontier.initial_spin=false"]


def _artefact(target: str, cache: Path, args: list[str], capsys: pytest.CaptureFixture[str]) -> Path:
    return Path(show_manifest(target, cache, args, capsys)["artefact"])


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    c = tmp_path_factory.mktemp("cache")
    assert main(["run", "splat", *P, "-p", "splat.train.iterations=200", "-p", "splat.train.cap_max=3000",
                 "--cache", str(c)]) == 0
    return c


def test_sfm_registers_tiny_in_metres(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import pycolmap

    path = _artefact("sfm", cache, P, capsys)
    with McapReader(path) as r:
        st = r.first("/sfm/stats", pb.SfmStats)
        assert st.num_registered / st.num_images >= 0.95
        assert st.ate_m < 0.02 * 5.0  # < 2 % of the room's extent
        assert st.scale_error_rel < 0.05, "metric scale from odometry alone is off by more than 5 %"
        sf = read_sfm(r)
        rec = pycolmap.Reconstruction(str(r.sidecar("colmap/images.bin").parent))
        assert rec.num_reg_images() == st.num_registered
    # The odometry Sim(3) puts the cameras at their true height above the floor.
    heights = [(sf.sim3 @ T)[2, 3] for T in sf.poses.values()]
    assert np.allclose(heights, 0.4, atol=0.03)


def test_splat_trains_and_writes_a_standard_ply(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.splat.ply import read_ply

    path = _artefact("splat", cache, [*P, "-p", "splat.train.iterations=200", "-p", "splat.train.cap_max=3000"], capsys)
    with McapReader(path) as r:
        info = r.first("/splat/info", pb.SplatInfo)
        model = read_ply(r.sidecar("splat.ply"))
        evals = r.read_all("/splat/eval", pb.Scalars)
        assert r.counts["/splat/heldout/render"] == r.counts["/splat/heldout/truth"] > 0
        head = r.sidecar("splat.ply").read_bytes()[:2000]
    assert model.num_gaussians == info.num_gaussians <= 3000
    assert evals[-1].values["psnr"] > evals[0].values["psnr"] + 3, "training did not improve held-out PSNR"
    assert info.heldout_psnr > 18
    assert b"f_dc_0" in head and b"rot_3" in head and b"scale_2" in head and b"opacity" in head


def test_splat_budget_follows_the_mapped_area(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.artefacts.splat import read_metadata
    from pipeline.splat.capacity import mapped_area_m2
    from pipeline.splat.ply import read_ply

    with McapReader(_artefact("sfm", cache, P, capsys)) as r:
        sf = read_sfm(r)
    area = mapped_area_m2((sf.sim3[:3, :3] @ sf.xyz.T).T + sf.sim3[:3, 3], 0.5, 3)
    assert 5 < area < 60, area  # the tiny env's room, walls included, in metres
    args = [*P, "-p", "splat.train.iterations=30", "-p", "splat.train.eval_every=1000",
            "-p", "splat.capacity.per_m2=20", "-p", "splat.capacity.min_cap=100"]
    assert main(["run", "splat", *args, "--cache", str(cache)]) == 0
    with McapReader(_artefact("splat", cache, args, capsys)) as r:
        meta = read_metadata(r)
        n = read_ply(r.sidecar("splat.ply")).num_gaussians
    assert meta["capacity"]["mapped_area_m2"] == pytest.approx(area)
    assert meta["capacity"]["cap_max"] == meta["train_config"]["cap_max"] == math.ceil(20 * area)
    assert n == min(math.ceil(20 * area), len(sf.xyz))  # 30 steps: no growth, the SfM points cut to the budget


def test_sweep_cost_prices_a_splat_by_its_budget(cache: Path) -> None:
    """tools/sweep_cost.py prices a splat per step and Gaussian, with the budget its capacity rule gives over the
    mapped area of the env's cached splat nearest in DB size (the ceiling when the env has none)."""
    from pipeline.core.cache import Cache
    from pipeline.core.graph import resolve
    from pipeline.core.stage import load_stages
    from tests.conftest import load_tool

    cost = load_tool("sweep_cost")
    args = [*P, "-p", "splat.train.iterations=30", "-p", "splat.train.eval_every=1000",
            "-p", "splat.capacity.per_m2=20", "-p", "splat.capacity.min_cap=100"]
    assert main(["run", "splat", *args, "--cache", str(cache)]) == 0
    manifests = cost._manifests(Cache(cache))
    maps = cost.splat_maps(Cache(cache), manifests)
    assert {(e, d) for e, d, _, _ in maps.values()} == {("tiny", 40)} and len(maps) >= 2
    area = next(a for _, _, _, a in maps.values())
    load_stages()
    node = resolve("splat", {"env": "tiny", "db_size": "80", "splat.capacity.per_m2": "1000",
                             "splat.train.cap_max": "100000"})
    assert cost.splat_budget(node, maps) == math.ceil(1000 * area)  # DB 40 is the nearest cached one
    assert cost.splat_budget(resolve("splat", {"env": "small", "splat.train.cap_max": "7000"}), maps) == 7000
    units = cost.unit_costs(manifests, {k: v[2] for k, v in maps.items()})
    assert units["splat Gaussian-step"] > 0 and units["splat step"] > units["splat Gaussian-step"] * 100
    # The cached nodes of a plan count with the time they took: here the splat just trained and its SfM.
    from pipeline.config import parse_assignments
    from pipeline.core.runner import Runner

    items = Runner(Cache(cache), None, verbose=False).plan(resolve("splat", parse_assignments(args[1::2])))
    splat_key = next(i.key for i in items if i.node.name == "splat")
    spent = cost.measured(items, manifests)
    assert spent["splat"] == float(manifests[splat_key]["timings"]["seconds"]) > 0
    assert set(spent) <= {"splat", "sfm (incremental)"}


def test_sfm_failure_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Five frames cannot make a COLMAP model (the mapper needs 10 registered images).
    rc = main(["run", "sfm", "-p", "env=tiny", "-p", "db_size=5", "-p", "width=96", "-p", "height=54",
               "--cache", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and err[-1].startswith("error: stage 'sfm' failed: ")
    from pipeline.core.cache import Cache

    assert {a.stage for a in Cache(tmp_path / "c").iter_artefacts()} == {"scene", "explore"}


def test_opacity_regulariser_is_checked_and_the_demo_keeps_its_own(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.core.cache import Cache
    from pipeline.stages.splat import SplatStageConfig
    from pipeline.stages.sweep import DemoConfig, _demo_params

    assert SplatStageConfig().train.opacity_reg == 0.003
    assert main(["run", "splat", *P, "-p", "splat.train.opacity_reg=-0.1", "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "splat.train.opacity_reg: -0.1 is outside" in err[0], err
    assert list(Cache(tmp_path / "c").iter_artefacts()) == []
    # The demo's map stays the one its results were measured with, whatever the stage's default.
    assert _demo_params(DemoConfig())["splat.train.opacity_reg"] == "0.01"
