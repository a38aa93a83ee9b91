"""``pipeline export``: report, splat PLY (z up and y up), COLMAP model + images in metres, rollout videos, .rrd.

One small cache (tiny env, 40 DB images, a 30-step splat, a 2-episode 6-step oracle sweep) is built once through
the production stages; every test exports from it through the CLI.
"""

from __future__ import annotations

import shlex
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from pipeline.cli import main
from pipeline.io.mcap_io import McapReader
from pipeline.io.messages import decode_image
from pipeline.io.schemas import pb
from tests.conftest import show_manifest

SFM = ["-p", "env=tiny", "-p", "db_size=40", "-p", "explore.frontier.initial_spin=false"]
SPLAT = [*SFM, "-p", "splat.train.iterations=30", "-p", "splat.train.cap_max=500", "-p", "splat.train.eval_every=1000"]
COMMON = ["-p", "trials=2", "-p", "rollout.max_steps=6", "-p", "sweep.max_steps=6",
          "-p", "explore.frontier.initial_spin=false", "-p", "episodes.min_geodesic=1.5",
          "-p", "vnm.checkpoint=none", "-p", "vnm.train.steps=3", "-p", "vnm.num_scenes=1", "-p", "vnm.traj_len=24",
          "-p", "vnm.train.batch_size=4"]
SWEEP = ["-p", "sweep.envs=tiny", "-p", "sweep.db_sizes=tiny:40", "-p", "sweep.methods=oracle", *COMMON]
CELL = ["-p", "env=tiny", "-p", "db_size=40", "-p", "method=oracle", *COMMON]


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    c = tmp_path_factory.mktemp("cache")
    assert main(["run", "splat", *SPLAT, "--cache", str(c)]) == 0
    assert main(["run", "sweep", *SWEEP, "--cache", str(c)]) == 0
    return c


def _export(cache: Path, *args: str) -> int:
    return main(["export", *args, "--cache", str(cache)])


def _artefact(target: str, cache: Path, args: list[str], capsys: pytest.CaptureFixture[str]) -> Path:
    return Path(show_manifest(target, cache, args, capsys)["artefact"])


def _legacy_images_bin(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """images.bin parsed as the pre-rig COLMAP readers (nerfstudio's, graphdeco's) parse it: name -> (qvec, tvec)."""
    data = path.read_bytes()
    (n,), off = struct.unpack_from("<Q", data, 0), 8
    out = {}
    for _ in range(n):
        props = struct.unpack_from("<idddddddi", data, off)
        off += 64
        end = data.index(b"\x00", off)
        name = data[off:end].decode()
        off = end + 1
        (n2d,) = struct.unpack_from("<Q", data, off)
        off += 8 + 24 * n2d
        out[name] = (np.array(props[1:5]), np.array(props[5:8]))
    assert off == len(data), "trailing bytes: not the legacy images.bin layout"
    return out


def test_colmap_export_is_in_the_metric_frame_and_names_its_images(
        cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import pycolmap

    from pipeline.artefacts.explore import read_explore
    from pipeline.artefacts.sfm import read_sfm

    out = tmp_path / "colmap"
    capsys.readouterr()
    assert _export(cache, "sfm", str(out), *SFM) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("colmap ") and lines[1].startswith("images ")
    assert lines[-1] == f"exported sfm to {out.resolve()}"
    with McapReader(_artefact("sfm", cache, SFM, capsys)) as r:
        sf = read_sfm(r)
    with McapReader(_artefact("explore", cache, SFM, capsys)) as r:
        t_ns = read_explore(r, with_images=False).t_ns
        jpegs = [bytes(m.data) for _, m in r.messages("/camera/image")]

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == len(sf.poses) == sf.stats.num_registered > 0
    S = sf.sim3
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        i = int(Path(image.name).stem)
        assert image.name == f"{i:05d}.jpg"
        T = sf.poses[int(t_ns[i])]  # T_sfm_cam
        expected = S[:3, :3] @ T[:3, 3] + S[:3, 3]
        np.testing.assert_allclose(image.projection_center(), expected, atol=1e-6)
        assert (out / "images" / image.name).read_bytes() == jpegs[i], "not the explore artefact's JPEG"
    names = {rec.image(i).name for i in rec.images}
    assert names == {p.name for p in (out / "images").iterdir()}
    ids = sorted(rec.points3D)
    xyz = np.array([rec.points3D[i].xyz for i in ids])
    np.testing.assert_allclose(xyz, sf.xyz.astype(np.float64) @ S[:3, :3].T + S[:3, 3], atol=1e-5)

    # Readers of the plain COLMAP binary layout (nerfstudio, graphdeco) see the same poses and names.
    legacy = _legacy_images_bin(out / "sparse" / "0" / "images.bin")
    assert set(legacy) == names
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        qvec, tvec = legacy[image.name]
        M = image.cam_from_world().matrix()
        np.testing.assert_allclose(tvec, M[:, 3], atol=1e-12)
        x, y, z, w = image.cam_from_world().rotation.quat
        np.testing.assert_allclose(qvec, [w, x, y, z], atol=1e-12)
    cam_id, model_id, width, height = struct.unpack_from("<iiQQ", (out / "sparse/0/cameras.bin").read_bytes(), 8)
    assert (model_id, width, height) == (1, sf.width, sf.height)  # PINHOLE


def test_splat_ply_z_up_as_stored_and_y_up_rotated_consistently(
        cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.export import Y_UP, rotate_splat
    from pipeline.splat._project import eval_sh, quat_to_rotmat
    from pipeline.splat.ply import read_ply

    out = tmp_path / "splat"
    assert _export(cache, "splat", str(out), *SPLAT) == 0
    assert _export(cache, "splat", str(out), *SPLAT, "--y-up") == 0
    with McapReader(_artefact("splat", cache, SPLAT, capsys)) as r:
        stored = r.sidecar("splat.ply")
        assert (out / "splat.ply").read_bytes() == stored.read_bytes()
    a, b = read_ply(stored), read_ply(out / "splat-y-up.ply")
    assert b"comment Vertical Axis: y\n" in (out / "splat-y-up.ply").read_bytes()[:200]
    assert a.sh_degree == b.sh_degree == 1 and a.num_gaussians == b.num_gaussians
    x, y, z = a.means.unbind(1)
    assert torch.equal(b.means, torch.stack([x, z, -y], 1)), "positions are not (x, y, z) -> (x, z, -y)"
    R = torch.from_numpy(Y_UP).float()
    torch.testing.assert_close(quat_to_rotmat(b.quats), R @ quat_to_rotmat(a.quats), atol=1e-5, rtol=0)
    assert torch.equal(b.log_scales, a.log_scales) and torch.equal(b.opacity_logits, a.opacity_logits)
    assert torch.equal(b.sh0, a.sh0)
    # A Gaussian seen along R d in the y-up splat has the colour it had along d.
    d = torch.randn(a.num_gaussians, 3, generator=torch.Generator().manual_seed(0))
    sh_a, sh_b = torch.cat([a.sh0, a.shN], 1), torch.cat([b.sh0, b.shN], 1)
    torch.testing.assert_close(eval_sh(1, sh_b, d @ R.T), eval_sh(1, sh_a, d), atol=1e-5, rtol=0)
    back = rotate_splat(b, Y_UP.T)
    for name in ("means", "quats", "shN"):
        torch.testing.assert_close(getattr(back, name), getattr(a, name), atol=1e-5, rtol=0)


def test_sh_rotation_keeps_every_colour_at_degree_3() -> None:
    from scipy.spatial.transform import Rotation

    from pipeline.export import sh_rotation
    from pipeline.splat._project import eval_sh

    R = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    A = sh_rotation(R, 3)
    rng = np.random.default_rng(0)
    c = rng.normal(0.0, 0.1, (16, 3))
    d = rng.normal(size=(50, 3))
    old = eval_sh(3, torch.from_numpy(c)[None].expand(50, 16, 3), torch.from_numpy(d))
    new = eval_sh(3, torch.from_numpy(A @ c)[None].expand(50, 16, 3), torch.from_numpy(d @ R.T))
    torch.testing.assert_close(new, old, atol=1e-10, rtol=0)
    np.testing.assert_allclose(sh_rotation(R.T, 3) @ A, np.eye(16), atol=1e-10)


def test_rollout_videos_have_one_frame_per_control_step(
        cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import imageio.v2 as imageio

    from pipeline.replay import rerun_exe

    out = tmp_path / "videos"
    capsys.readouterr()
    assert _export(cache, "rollout", str(out), *CELL, "--rrd", "--no-inputs") == 0
    printed = capsys.readouterr().out
    assert "videos " in printed and "rerun " in printed
    with McapReader(_artefact("rollout", cache, CELL, capsys)) as r:
        outcomes = r.read_all("/rollout/outcome", pb.RolloutOutcome)
        obs = r.first("/rollout/observation", CompressedImage)
    h, w = decode_image(obs).shape[:2]
    videos = sorted(p.name for p in out.glob("*.mp4"))
    assert videos == [f"episode-{o.episode:03d}.mp4" for o in outcomes if o.steps > 0] and videos
    for o in outcomes:
        reader = imageio.get_reader(out / f"episode-{o.episode:03d}.mp4", format="FFMPEG")
        try:
            frames = [frame for frame in reader]  # not list(reader): it asks len(), which is inf
            assert reader.get_meta_data()["fps"] == 2.0
        finally:
            reader.close()
        assert len(frames) == o.steps
        assert frames[0].shape[0] == h + h % 2 and frames[0].shape[1] >= 2 * w  # observation | subgoal
        np.testing.assert_allclose(frames[0][:, :w].mean(), decode_image(obs).mean(), atol=3.0)
    rrd = out / "rollout.rrd"
    listed = subprocess.run([rerun_exe(), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120)
    assert listed.returncode == 0 and "rollout" in listed.stdout


def test_reports_and_run_prints_where_the_report_is(
        cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["run", "sweep", *SWEEP, "--cache", str(cache)]) == 0  # cached: prints where the report is
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-2].startswith("report: ") and err[-2].endswith("report/report.md")
    md = Path(err[-2].removeprefix("report: "))
    assert err[-1].startswith("copy it out: pipeline export sweep DIR ")
    argv = shlex.split(err[-1].removeprefix("copy it out: "))
    out = tmp_path / "report"
    assert main([out.as_posix() if a == "DIR" else a for a in argv[1:]]) == 0
    assert (out / "report.md").read_text() == md.read_text()
    assert {p.name for p in out.iterdir()} == {"report.md", "rows.csv", "spl.png", "sr.png", "trajectories.rrd",
                                                "traj-tiny-40-oracle.png"}

    cell = tmp_path / "cell"
    assert _export(cache, "evaluate", str(cell), *CELL) == 0  # no report sidecar: rendered from its rows
    assert "| tiny | 40 | oracle | 2 |" in (cell / "report.md").read_text()
    assert len((cell / "rows.csv").read_text().splitlines()) == 3


def test_a_target_that_is_not_cached_is_one_line_and_exit_2(
        cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    out = tmp_path / "none"
    assert _export(cache, "sfm", str(out), "-p", "env=tiny", "-p", "db_size=41") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: target 'sfm' is not cached")
    assert not out.exists(), "nothing computed, nothing written"
    assert _export(cache, "scene", str(out), "-p", "env=tiny") == 2  # no exporter for it, no --rrd
    assert _export(cache, "sfm", str(out), *SFM, "--y-up") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "nothing to export for 'scene'" in err[0] and "--y-up" in err[1]


def test_existing_files_are_kept_unless_force(cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "rows.csv").write_text("mine")
    capsys.readouterr()
    assert _export(cache, "sweep", str(out), *SWEEP) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rows.csv exists" in err[0] and "--force" in err[0]
    assert sorted(p.name for p in out.iterdir()) == ["rows.csv"], "a refused export wrote files (or left tmp)"
    assert (out / "rows.csv").read_text() == "mine"
    assert _export(cache, "sweep", str(out), *SWEEP, "--force") == 0
    assert (out / "rows.csv").read_text().startswith("env,db_size,method")
    assert (out / "report.md").is_file() and not list(out.glob(".tmp-export-*"))
