"""scene / explore / episodes stages end to end on the tiny env, through the CLI and the cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.artefacts.explore import TOPICS as EXPLORE_TOPICS
from pipeline.artefacts.explore import read_explore
from pipeline.cli import main
from pipeline.core.cache import Cache
from pipeline.diff import diff_files
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb
from tests.conftest import show_manifest

TINY = ["-p", "env=tiny", "-p", "db_size=12", "-p", "width=64", "-p", "height=36"]


def _show(target: str, cache: Path, *args: str, capsys: pytest.CaptureFixture[str]) -> dict:  # type: ignore[type-arg]
    return show_manifest(target, cache, list(args), capsys)


def test_explore_tiny_records_requested_frames_every_half_second(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    assert main(["run", "explore", *TINY, "-p", "explore.depth=true", "--cache", str(cache)]) == 0
    man = _show("explore", cache, *TINY, "-p", "explore.depth=true", capsys=capsys)
    with McapReader(Path(man["artefact"]), EXPLORE_TOPICS) as r:
        assert r.counts["/camera/image"] == 12 and r.counts["/camera/depth"] == 12
        ex = read_explore(r)
        assert ex.rgb.shape == (12, 36, 64, 3)
        assert np.all(np.diff(ex.t_ns) == 500_000_000) and ex.t_ns[0] == 0
        assert ex.rgb.std() > 10, "images are blank"
        assert np.allclose(ex.T_world_cam[:, 2, 3], 0.4), "camera not at 0.4 m"
        assert np.allclose(ex.odom[0], 0.0), "odometry starts at its own origin"
    # The scene artefact carries the mesh and textures as verified sidecars.
    scene = _show("scene", cache, "-p", "env=tiny", capsys=capsys)
    with McapReader(Path(scene["artefact"])) as r:
        assert set(r.sidecars()) == {"scene.json", "mesh.ply", "texture.png"}
        info = r.first("/scene/info", pb.SceneInfo)
        assert info.name == "tiny" and info.area_m2 > 5
        # Foxglove-native mesh, cut below the ceiling: floor and lower walls, nothing above 1.2 m.
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        (ent,) = r.first("/scene/mesh", SceneUpdate).entities
        (tri,) = ent.triangles
        z = np.array([p.z for p in tri.points])
        assert 0 < len(tri.indices) // 3 < info.num_triangles, "the ceiling's triangles are dropped"
        assert z.max() <= 1.2 + 1e-9 and z.min() <= 0.01 and len(tri.colors) == len(tri.points)


def test_same_config_and_seed_give_identical_artefacts(tmp_path: Path) -> None:
    args = ["run", "episodes", "-p", "env=tiny", "-p", "trials=2", "-p", "width=48", "-p", "height=27"]
    assert main([*args, "--cache", str(tmp_path / "a")]) == 0
    assert main([*args, "--cache", str(tmp_path / "b")]) == 0
    da = {a.stage: a.digest for a in Cache(tmp_path / "a").iter_artefacts()}
    db = {a.stage: a.digest for a in Cache(tmp_path / "b").iter_artefacts()}
    assert da == db and set(da) == {"scene", "episodes"}
    ea = next(a for a in Cache(tmp_path / "a").iter_artefacts() if a.stage == "episodes")
    eb = next(a for a in Cache(tmp_path / "b").iter_artefacts() if a.stage == "episodes")
    assert diff_files(ea.mcap, eb.mcap).ok
    assert main([*args, "-p", "seed=5", "--cache", str(tmp_path / "a")]) == 0
    ec = [a for a in Cache(tmp_path / "a").iter_artefacts() if a.stage == "episodes"]
    assert len(ec) == 2 and not diff_files(ec[0].mcap, ec[1].mcap).ok, "another seed gave the same episodes"


def test_episodes_respect_min_geodesic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    p = ["-p", "env=tiny", "-p", "trials=3", "-p", "episodes.min_geodesic=1.5", "-p", "width=48", "-p", "height=27"]
    assert main(["run", "episodes", *p, "--cache", str(cache)]) == 0
    man = _show("episodes", cache, *p, capsys=capsys)
    with McapReader(Path(man["artefact"])) as r:
        eps = r.read_all("/episodes", pb.Episode)
        assert len(eps) == 3 and all(e.geodesic_m >= 1.5 and e.geodesic_m >= e.euclidean_m - 1e-6 for e in eps)
        assert r.counts["/episodes/goal_image"] == 3


def test_episodes_near_the_db(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """episodes.near_db_m: every start and goal lies that close to a camera of the DB of the same db_size."""
    from pipeline.artefacts.explore import read_explore

    cache = tmp_path / "c"
    p = ["-p", "env=tiny", "-p", "trials=4", "-p", "db_size=12", "-p", "explore.frontier.initial_spin=false",
         "-p", "episodes.min_geodesic=0.5", "-p", "episodes.near_db_m=0.6", "-p", "width=48", "-p", "height=27"]
    assert main(["run", "episodes", *p, "--cache", str(cache)]) == 0
    with McapReader(Path(_show("explore", cache, *p, capsys=capsys)["artefact"])) as r:
        db = np.asarray(read_explore(r, with_images=False).pose_gt)[:, :2]
    with McapReader(Path(_show("episodes", cache, *p, capsys=capsys)["artefact"])) as r:
        eps = r.read_all("/episodes", pb.Episode)
    assert len(eps) == 4
    for e in eps:
        for q in (e.start, e.goal):
            assert np.min(np.hypot(*(db - np.array([q.x, q.y])).T)) <= 0.6 + 0.05
    assert main(["run", "episodes", "-p", "env=tiny", "-p", "episodes.near_db_m=-1", "--cache", str(cache)]) == 2
    assert "episodes.near_db_m" in capsys.readouterr().err


@pytest.mark.parametrize("args, expect", [
    (["-p", "env=nowhere"], "unknown env 'nowhere'"),
    (["-p", "env=/no/such/mesh.glb"], "mesh file /no/such/mesh.glb not found"),
    (["-p", "env=tiny", "-p", "db_size=0"], "explore.db_size: 0 is outside"),
])
def test_bad_scene_config_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str],
                                    expect: str) -> None:
    assert main(["run", "explore", *args, "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err
    assert list(Cache(tmp_path / "c").iter_artefacts()) == []


def _box_room(path: Path, seed: int) -> None:
    import open3d as o3d

    room = o3d.geometry.TriangleMesh.create_box(4.0, 3.0, 2.5)
    room.triangles = o3d.utility.Vector3iVector(np.asarray(room.triangles)[:, ::-1])  # normals inwards
    pillar = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 2.5)
    pillar.translate((2.5, 1.5, 0.0))
    mesh = (room + pillar).subdivide_midpoint(3)
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.random.default_rng(seed).random((len(mesh.vertices), 3)))
    o3d.io.write_triangle_mesh(str(path), mesh)


def test_user_mesh_as_env_and_its_content_in_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mesh = tmp_path / "room.ply"
    _box_room(mesh, 0)
    args = ["-p", f"env={mesh}", "-p", "db_size=6", "-p", "width=64", "-p", "height=36"]
    cache = tmp_path / "c"
    assert main(["run", "explore", *args, "--cache", str(cache)]) == 0
    man = _show("explore", cache, *args, capsys=capsys)
    with McapReader(Path(man["artefact"]), EXPLORE_TOPICS) as r:
        ex = read_explore(r)
        assert ex.rgb.shape == (6, 36, 64, 3) and ex.rgb.std() > 5
    _box_room(mesh, 1)  # same path, new content: the scene must be rebuilt
    capsys.readouterr()
    assert main(["run", "explore", *args, "-n", "--cache", str(cache)]) == 0
    plan = capsys.readouterr().out
    assert "an external input file changed" in plan and plan.count("run ") == 2


def test_a_mesh_standing_on_its_ceiling_warns_in_one_line_each(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    import open3d as o3d

    from tests.sim.test_sim_scenes import _closed_box_flat

    mesh = tmp_path / "flat.ply"
    assert o3d.io.write_triangle_mesh(str(mesh), _closed_box_flat())
    common = ["-p", f"env={mesh}", "-p", "db_size=2", "-p", "width=32", "-p", "height=18"]
    assert main(["run", "explore", *common, "--cache", str(tmp_path / "a")]) == 0
    assert "warning" not in capsys.readouterr().err, "the right way up, nothing to warn about"
    # Forced onto the ceiling slab's top (as the old floor rule put it): both checks speak up.
    assert main(["run", "explore", *common, "-p", "scene.floor_z=2.7", "--cache", str(tmp_path / "b")]) == 0
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "warning:" in ln]
    assert any("rises" in w for w in warnings) and any("no wall in the first frame" in w for w in warnings)
