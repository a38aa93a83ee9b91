"""Scenes: determinism, metadata, definitions, save/load round trip, user meshes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from pipeline.sim.errors import SceneDefinitionError, SceneFileError
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.scenes import Scene, build_scene, load_definition
from tests.sim.conftest import EMPTY_ROOM, write_toml


def _arrays(s: Scene) -> list[np.ndarray]:
    return [s.vertices, s.triangles, s.tri_uv, s.tri_chart, s.charts, s.atlas]


def test_build_is_deterministic_and_seed_changes_it(tiny: Scene) -> None:
    again = build_scene("tiny")
    for a, b in zip(_arrays(tiny), _arrays(again), strict=True):
        assert np.array_equal(a, b)
    other = build_scene("tiny", seed=99)
    assert not np.array_equal(tiny.atlas, other.atlas) or not np.array_equal(tiny.vertices, other.vertices)


def test_metadata_is_jsonable_and_describes_the_room(tiny: Scene) -> None:
    meta = tiny.metadata()
    json.dumps(meta)
    assert meta["name"] == "tiny" and meta["seed"] == 1101
    assert meta["area_m2"] == pytest.approx(16.0)
    assert len(meta["rooms"]) == 1 and meta["rooms"][0]["polygon"][2] == [4.0, 4.0]
    (x0, y0, z0), (x1, y1, z1) = meta["bounds"]
    assert z0 == pytest.approx(0.0) and z1 == pytest.approx(2.5)
    assert x1 - x0 == pytest.approx(4.0 + 0.12, abs=0.02)
    assert len(meta["furniture"]) >= 1


def test_eval_env_definitions_have_the_paper_sizes() -> None:
    areas = {e: sum(r.area for r in load_definition(e).rooms) for e in ("small", "medium", "large")}
    assert areas["small"] == pytest.approx(44, rel=0.05)
    assert areas["medium"] == pytest.approx(51, rel=0.05)
    assert areas["large"] == pytest.approx(190, rel=0.05)
    assert 2 <= len(load_definition("small").rooms) <= 3
    assert [r.name for r in load_definition("medium").rooms if r.no_explore] == ["store"]


def test_training_family_is_seeded_and_disjoint() -> None:
    d0, d1 = load_definition("train-0"), load_definition("train-1")
    assert d0.seed != d1.seed and d0.rooms != d1.rooms
    assert load_definition("train-0") == d0
    eval_seeds = {load_definition(e).seed for e in ("tiny", "small", "medium", "large")}
    assert {d0.seed, d1.seed}.isdisjoint(eval_seeds)
    assert build_scene("train-0").metadata()["family"] == "train"


def test_wide_variant_is_its_own_seeded_family_at_the_eval_scale() -> None:
    base = [load_definition(f"{f}-{k}") for f in ("train", "val") for k in range(3)]
    wide = [load_definition(f"{f}-wide-{k}") for f in ("train", "val") for k in range(3)]
    assert [d.name for d in wide[:2]] == ["train-wide-0", "train-wide-1"]
    assert {d.seed for d in wide}.isdisjoint({d.seed for d in base})
    assert load_definition("val-wide-0").seed != load_definition("train-wide-0").seed
    assert load_definition("val-wide-1") == wide[4]
    areas = [sum(r.area for r in d.rooms) for d in wide]
    assert min(areas) >= 70 and max(areas) <= 240  # [10, 20] x [7, 12] m
    assert all(4 <= len(d.rooms) <= 8 for d in wide)
    assert build_scene("val-wide-0").metadata()["family"] == "val"


def test_corridor_variant_puts_every_room_on_one_corridor() -> None:
    defs = [load_definition(f"{f}-corridor-{k}") for f in ("train", "val") for k in range(4)]
    others = [load_definition(f"{f}-{k}") for f in ("train", "val", "train-wide", "val-wide") for k in range(4)]
    assert {d.seed for d in defs}.isdisjoint({d.seed for d in others})
    assert load_definition("val-corridor-2") == defs[6]  # the same member twice: deterministic
    for d in defs:
        corridor, *rooms = d.rooms
        x0, y0, x1, y1 = corridor.rect
        assert corridor.name == "corridor" and 1.4 <= y1 - y0 <= 2.0 and x0 == 0.0
        assert 8.0 <= x1 <= 16.0 and corridor.furniture <= 1
        assert all(min(r.rect[2] - r.rect[0], r.rect[3] - r.rect[1]) >= 2.5 - 1e-6 for r in rooms)
        assert all(r.rect[3] <= y0 + 1e-6 or r.rect[1] >= y1 - 1e-6 for r in rooms)  # none crosses the corridor
        # both sides tile the floor's length, and each room opens onto the corridor
        for side in ([r for r in rooms if r.rect[3] <= y0 + 1e-6], [r for r in rooms if r.rect[1] >= y1 - 1e-6]):
            assert side and abs(sum(r.rect[2] - r.rect[0] for r in side) - x1) < 1e-6
        assert {b for a, b, *_ in d.doors if a == "corridor"} == {r.name for r in rooms}
    assert build_scene("val-corridor-0").metadata()["family"] == "val"


def test_unknown_layout_names_the_field(tmp_path: Path) -> None:
    gen = 'seed_base = 100\nval_seed_base = 200\nfamily_span = 50\nwidth_range = [5.0, 6.0]\n' \
          'depth_range = [5.0, 6.0]\nrooms_range = [2, 2]\n'
    write_toml(tmp_path, "train", gen + '[variants.hall]\nlayout = "hall"\nseed_base = 300\nval_seed_base = 400\n')
    with pytest.raises(SceneDefinitionError, match=r"variants\.hall: field 'layout' must be 'bsp' or 'corridor'"):
        load_definition("train-hall-0", definitions_dir=tmp_path)
    write_toml(tmp_path, "train", gen + '[variants.hall]\nlayout = "corridor"\nseed_base = 300\nval_seed_base = 400\n')
    with pytest.raises(SceneDefinitionError, match="corridor_range"):
        load_definition("val-hall-0", definitions_dir=tmp_path)


def test_bad_variants_name_the_variant_or_the_overlapping_seeds(tmp_path: Path) -> None:
    gen = 'seed_base = 100\nval_seed_base = 200\nfamily_span = 50\nwidth_range = [5.0, 6.0]\n' \
          'depth_range = [5.0, 6.0]\nrooms_range = [2, 2]\n'
    write_toml(tmp_path, "train", gen + '[variants.big]\nseed_base = 220\nval_seed_base = 300\n')
    with pytest.raises(SceneDefinitionError, match="no variant 'huge'.*known: big"):
        load_definition("train-huge-0", definitions_dir=tmp_path)
    with pytest.raises(SceneDefinitionError, match=r"val-<k> \(200\.\.249\) and train-big-<k> \(220"):
        load_definition("train-big-0", definitions_dir=tmp_path)
    write_toml(tmp_path, "train", gen + '[variants.big]\nseed_base = 250\nval_seed_base = 300\n')
    assert load_definition("train-big-3", definitions_dir=tmp_path).seed == 253
    assert load_definition("val-3", definitions_dir=tmp_path).seed == 203


def test_bad_definitions_raise_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(SceneDefinitionError, match="unknown env"):
        build_scene("nowhere", definitions_dir=tmp_path)
    write_toml(tmp_path, "bad", 'seed = 1\n[[rooms]]\nname = "a"\nrect = [0, 0, -1, 2]\n')
    with pytest.raises(SceneDefinitionError, match=r"bad\.toml: rooms\[0\].*rect"):
        build_scene("bad", definitions_dir=tmp_path)
    write_toml(tmp_path, "nodoor", EMPTY_ROOM + '[[doors]]\nrooms = ["room", "ghost"]\n')
    with pytest.raises(SceneDefinitionError, match="ghost"):
        build_scene("nodoor", definitions_dir=tmp_path)
    with pytest.raises(SceneDefinitionError, match="train-<k>"):
        build_scene("train-x")


def test_save_load_round_trip(tiny: Scene, tmp_path: Path) -> None:
    files_a = tiny.save(tmp_path / "a")
    files_b = build_scene("tiny").save(tmp_path / "b")
    assert [p.name for p in files_a] == ["scene.json", "mesh.ply", "texture.png"]
    for pa, pb in zip(files_a, files_b, strict=True):
        assert pa.read_bytes() == pb.read_bytes()
    loaded = Scene.load(tmp_path / "a")
    for a, b in zip(_arrays(tiny), _arrays(loaded), strict=True):
        assert np.array_equal(a, b)
    assert loaded.metadata() == tiny.metadata()
    cam = CameraConfig(width=64, height=36)
    for pose in [(1.0, 1.0, 0.3), (3.0, 2.5, 2.0)]:
        ra, rb = Renderer(tiny, cam).render_pose(*pose), Renderer(loaded, cam).render_pose(*pose)
        assert np.array_equal(ra.rgb, rb.rgb) and np.array_equal(ra.depth, rb.depth)
    # Re-saving the loaded scene reproduces the bytes.
    for pa, pc in zip(files_a, loaded.save(tmp_path / "c"), strict=True):
        assert pa.read_bytes() == pc.read_bytes()


def test_load_rejects_corrupt_files(tiny: Scene, tmp_path: Path) -> None:
    tiny.save(tmp_path)
    data = bytearray((tmp_path / "mesh.ply").read_bytes())
    data[-1] ^= 0xFF
    (tmp_path / "mesh.ply").write_bytes(bytes(data))
    with pytest.raises(SceneFileError, match="mesh.ply"):
        Scene.load(tmp_path)
    with pytest.raises(SceneFileError, match="scene.json"):
        Scene.load(tmp_path / "missing")


def test_user_mesh_with_vertex_colours(tmp_path: Path) -> None:
    box = o3d.geometry.TriangleMesh.create_box(6.0, 6.0, 3.0)
    box.translate((-3.0, -3.0, -1.0))  # floor at z = -1: the loader moves it to 0
    box.triangles = o3d.utility.Vector3iVector(np.asarray(box.triangles)[:, ::-1])  # normals inwards
    box.vertex_colors = o3d.utility.Vector3dVector(np.tile([[0.2, 0.6, 0.4]], (len(box.vertices), 1)))
    path = tmp_path / "room.ply"
    assert o3d.io.write_triangle_mesh(str(path), box)
    scene = build_scene(str(path))
    assert scene.metadata()["source"] == "mesh:room.ply"
    assert scene.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-5)
    assert scene.metadata()["area_m2"] == pytest.approx(36.0, rel=1e-3)
    r = Renderer(scene, CameraConfig(width=32, height=18))
    out = r.render_pose(0.0, 0.0, 0.0)
    assert np.isfinite(out.depth).all()
    centre = out.rgb[9, 16].astype(float)
    colour = np.array([0.2, 0.6, 0.4]) * 255
    ratio = centre / colour
    assert np.allclose(ratio, ratio[0], atol=0.02) and 0.5 < ratio[0] <= 1.0  # shaded vertex colour
    assert out.depth[9, 16] == pytest.approx(3.0, abs=1e-4)
    # Vertex-coloured scenes round-trip through save/load too.
    loaded = Scene.load(tmp_path / "saved") if scene.save(tmp_path / "saved") else None
    assert loaded is not None and loaded.vertex_colors is not None and loaded.wrap
    again = Renderer(loaded, CameraConfig(width=32, height=18)).render_pose(0.0, 0.0, 0.0)
    assert np.array_equal(again.rgb, out.rgb) and np.array_equal(again.depth, out.depth)


def test_user_mesh_textured_obj_orientation(tmp_path: Path) -> None:
    from PIL import Image

    tex = np.zeros((64, 64, 3), np.uint8)
    tex[:32] = (255, 0, 0)  # top half red
    tex[32:] = (0, 0, 255)  # bottom half blue
    Image.fromarray(tex).save(tmp_path / "tex.png")
    (tmp_path / "q.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd tex.png\n")
    (tmp_path / "q.obj").write_text(
        "mtllib q.mtl\nv 2 -1 0\nv 2 1 0\nv 2 1 2\nv 2 -1 2\nv -5 -5 0\nv 5 -5 0\nv 5 5 0\nv -5 5 0\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\nf 5 6 7\nf 5 7 8\n"
    )
    scene = build_scene(str(tmp_path / "q.obj"))
    out = Renderer(scene, CameraConfig(width=64, height=36, hfov_deg=90.0)).render_pose(0.0, 0.0, 0.0)
    top, bottom = out.rgb[2, 32].astype(int), out.rgb[16, 32].astype(int)  # above / below the camera height
    assert top[0] > 100 and top[2] < 30  # red on the upper half of the quad
    assert bottom[2] > 100 and bottom[0] < 30


def test_missing_mesh_file_raises(tmp_path: Path) -> None:
    with pytest.raises(SceneFileError, match="not found"):
        build_scene(str(tmp_path / "nope.glb"))


def _closed_box_flat() -> o3d.geometry.TriangleMesh:
    """An L-shaped flat built of closed boxes, as CAD/BIM exports come: floor slab (top at z = 0), a ceiling slab
    (2.5 .. 2.7 m) between walls that rise to its top; every box's normals point outwards. The ceiling's top plus
    the walls' tops (2.7 m) is more upward-facing area than the floor's top."""
    def box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float) -> o3d.geometry.TriangleMesh:
        b = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
        return b.translate((x0, y0, z0))

    flat = o3d.geometry.TriangleMesh()
    for z0, z1 in ((-0.2, 0.0), (2.5, 2.7)):  # floor and ceiling slabs over the L
        flat += box(0, 0, z0, 6, 3, z1)
        flat += box(0, 3, z0, 3, 6, z1)
    t = 0.1
    for w in ((0, 0, 6, t), (6 - t, 0, 6, 3), (3, 3 - t, 6, 3), (3 - t, 3, 3, 6), (0, 6 - t, 3, 6), (0, 0, t, 6)):
        flat += box(w[0], w[1], 0.0, w[2], w[3], 2.7)
    return flat


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".gltf"])  # open3d cannot read back its own .glb
def test_closed_box_flat_stands_on_its_floor_not_on_the_ceiling(tmp_path: Path, suffix: str) -> None:
    flat = _closed_box_flat()
    if suffix == ".gltf":  # glTF is y-up: write (x, z, -y) so that the loader's y-up turn gives the flat back
        v = np.asarray(flat.vertices)
        flat.vertices = o3d.utility.Vector3dVector(np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1))
    path = tmp_path / f"flat{suffix}"
    assert o3d.io.write_triangle_mesh(str(path), flat)
    scene = build_scene(str(path))
    z = scene.vertices[:, 2]
    assert z.min() == pytest.approx(-0.2, abs=1e-4) and z.max() == pytest.approx(2.7, abs=1e-4), (
        f"floor put at the wrong slab: z range {z.min():.2f} .. {z.max():.2f}")
    assert scene.metadata()["warnings"] == []
    # The camera at 0.4 m sees a wall straight ahead, inside the flat (not the ceiling slab from above).
    out = Renderer(scene, CameraConfig(width=32, height=18)).render_pose(1.5, 1.5, 0.0)
    assert out.depth[9, 16] == pytest.approx(6 - 0.1 - 1.5, abs=1e-3)
    # An explicit floor override and a wrong up axis are honoured, the latter with a warning.
    moved = build_scene(str(path), floor_z=2.7)
    assert moved.vertices[:, 2].max() == pytest.approx(0.0, abs=1e-4)
    assert any("rises" in w for w in moved.metadata()["warnings"])


def test_scene_overrides_are_checked() -> None:
    from pipeline.errors import ConfigError
    from pipeline.stages.scene import SceneConfig

    with pytest.raises(ConfigError, match="scene.up_axis"):
        SceneConfig(env="room.glb", up_axis="x")
    with pytest.raises(ConfigError, match="mesh files only"):
        SceneConfig(env="small", floor_z=0.3)
