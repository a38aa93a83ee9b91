"""Procedural indoor scenes (and user meshes) as textured triangle meshes with metadata.

Public entry point: :func:`build_scene`. Scene definitions live in ``datasets/scenes/<env>.toml``; the
families ``train-<k>`` (training) and ``val-<k>`` (validation: the same generator, disjoint seeds) are generated
from ``datasets/scenes/train.toml``. A path to a
``.glb/.gltf/.obj/.ply`` file loads a user mesh instead (glTF files are converted from y-up to z-up;
the floor is moved to z = 0).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from pipeline.sim.errors import SceneDefinitionError, SceneFileError
from pipeline.sim.layout import (
    Door,
    Furniture,
    Room,
    place_furniture,
    random_layout,
    resolve_door,
    wall_boxes,
)
from pipeline.sim.meshbuild import MeshBuilder

F32 = NDArray[np.float32]
I32 = NDArray[np.int32]
U8 = NDArray[np.uint8]

SCENE_FORMAT = "gsplatvnm-scene/1"
DEFAULT_DEFINITIONS_DIR = Path(__file__).resolve().parents[2] / "datasets" / "scenes"
MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply")
# Generated scene families (``<family>-<k>``): train for training, val for choosing defaults and recipes.
GENERATED_FAMILIES = ("train", "val")
_FACE_DTYPE = np.dtype([("n", "u1"), ("vi", "<i4", (3,)), ("m", "u1"), ("uv", "<f4", (6,)), ("chart", "<i4")])


@dataclass(frozen=True, eq=False)
class Scene:
    """A renderable scene: one triangle mesh, a texture atlas and json-able metadata.

    Attributes:
        name: env name (``tiny``, ``small``, ..., ``train-3`` or the mesh file stem).
        vertices: (V, 3) float32 world positions (m, z up, floor at z = 0).
        triangles: (T, 3) int32 vertex indices.
        tri_uv: (T, 3, 2) float32 atlas-normalised texture coordinates (v up).
        tri_chart: (T,) int32 texture chart per triangle, -1 when untextured (vertex colour or grey).
        charts: (C, 4) int32 chart rectangles (x0, y0, w, h) in atlas pixels.
        atlas: (Ha, Wa, 3) uint8 texture atlas.
        vertex_colors: (V, 3) uint8 or None.
        wrap: texture coordinates wrap inside their chart (user meshes) instead of clamping.
        info: json-able metadata (see :meth:`metadata`).
    """

    name: str
    vertices: F32
    triangles: I32
    tri_uv: F32
    tri_chart: I32
    charts: I32
    atlas: U8
    vertex_colors: U8 | None = None
    wrap: bool = False
    info: dict[str, Any] = field(default_factory=dict)

    def metadata(self) -> dict[str, Any]:
        """Json-able description: name, seed, source, area_m2, rooms (polygons), doors, furniture boxes,
        no_explore polygons, bounds [[xmin, ymin, zmin], [xmax, ymax, zmax]], wall_height, triangle count."""
        lo = self.vertices.min(axis=0) if len(self.vertices) else np.zeros(3)
        hi = self.vertices.max(axis=0) if len(self.vertices) else np.zeros(3)
        meta = json.loads(json.dumps(self.info))
        meta.update(
            {
                "name": self.name,
                "bounds": [[round(float(v), 6) for v in lo], [round(float(v), 6) for v in hi]],
                "num_triangles": int(len(self.triangles)),
                "num_vertices": int(len(self.vertices)),
                "atlas_size": [int(self.atlas.shape[1]), int(self.atlas.shape[0])],
            }
        )
        meta.setdefault("rooms", [])
        meta.setdefault("no_explore", [])
        return meta

    def raycasting_scene(self) -> Any:
        """A fresh ``open3d.t.geometry.RaycastingScene`` holding this mesh (geometry id 0)."""
        import open3d as o3d

        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor.from_numpy(
            np.ascontiguousarray(self.vertices, dtype=np.float32)
        )
        mesh.triangle.indices = o3d.core.Tensor.from_numpy(
            np.ascontiguousarray(self.triangles, dtype=np.int32)
        )
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(mesh)
        return rs

    # ------------------------------------------------------------------ persistence
    def save(self, directory: str | Path) -> list[Path]:
        """Write ``mesh.ply`` (binary, texcoords + chart per face), ``texture.png`` and ``scene.json``.

        The bytes depend only on the scene's content (no timestamps), so saving the same scene twice gives
        byte-identical files. The PLY opens in MeshLab/Blender with the atlas as its texture.

        Args:
            directory: output folder (created if missing).

        Returns:
            The written paths: [scene.json, mesh.ply, texture.png].
        """
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        ply = _ply_bytes(self)
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(self.atlas), "RGB").save(buf, format="PNG", compress_level=3)
        png = buf.getvalue()
        doc = {
            "format": SCENE_FORMAT,
            "name": self.name,
            "wrap": self.wrap,
            "charts": self.charts.astype(int).tolist(),
            "files": {
                "mesh.ply": hashlib.sha256(ply).hexdigest(),
                "texture.png": hashlib.sha256(png).hexdigest(),
            },
            "metadata": self.metadata(),
        }
        paths = [d / "scene.json", d / "mesh.ply", d / "texture.png"]
        paths[1].write_bytes(ply)
        paths[2].write_bytes(png)
        paths[0].write_text(json.dumps(doc, sort_keys=True, indent=1) + "\n", encoding="utf-8")
        return paths

    @classmethod
    def load(cls, directory: str | Path) -> Scene:
        """Read a folder written by :meth:`save`.

        Args:
            directory: folder with scene.json, mesh.ply and texture.png.

        Returns:
            The scene (renders identically to the saved one).

        Raises:
            SceneFileError: a file is missing, corrupt (sha256 mismatch) or of an unknown format.
        """
        d = Path(directory)
        jp = d / "scene.json"
        try:
            doc = json.loads(jp.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise SceneFileError(f"{jp}: cannot read scene description ({e})") from e
        if doc.get("format") != SCENE_FORMAT:
            raise SceneFileError(f"{jp}: field 'format' is {doc.get('format')!r}, expected {SCENE_FORMAT!r}")
        blobs: dict[str, bytes] = {}
        for fname, digest in doc.get("files", {}).items():
            p = d / fname
            try:
                blobs[fname] = p.read_bytes()
            except OSError as e:
                raise SceneFileError(f"{p}: cannot read ({e})") from e
            if hashlib.sha256(blobs[fname]).hexdigest() != digest:
                raise SceneFileError(f"{p}: sha256 does not match scene.json")
        if set(blobs) != {"mesh.ply", "texture.png"}:
            raise SceneFileError(f"{jp}: field 'files' must list mesh.ply and texture.png")
        verts, tris, tri_uv, tri_chart, vcol = _parse_ply(blobs["mesh.ply"], d / "mesh.ply")
        atlas = np.asarray(Image.open(io.BytesIO(blobs["texture.png"])).convert("RGB"), dtype=np.uint8).copy()
        meta = doc["metadata"]
        info = {
            k: v
            for k, v in meta.items()
            if k not in ("name", "bounds", "num_triangles", "num_vertices", "atlas_size")
        }
        charts = np.asarray(doc["charts"], dtype=np.int32).reshape(-1, 4)
        return cls(doc["name"], verts, tris, tri_uv, tri_chart, charts, atlas, vcol, bool(doc["wrap"]), info)


def _ply_bytes(s: Scene) -> bytes:
    has_col = s.vertex_colors is not None
    head = [
        "ply",
        "format binary_little_endian 1.0",
        "comment gsplatvnm scene mesh: texcoord atlas-normalised (v up); chart -1 = untextured",
        "comment TextureFile texture.png",
        f"element vertex {len(s.vertices)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if has_col:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
    head += [
        f"element face {len(s.triangles)}",
        "property list uchar int vertex_indices",
        "property list uchar float texcoord",
        "property int chart",
        "end_header",
    ]
    vdt = np.dtype([("p", "<f4", (3,))] + ([("c", "u1", (3,))] if has_col else []))
    va = np.zeros(len(s.vertices), dtype=vdt)
    va["p"] = s.vertices
    if has_col:
        va["c"] = s.vertex_colors
    fa = np.zeros(len(s.triangles), dtype=_FACE_DTYPE)
    fa["n"], fa["m"] = 3, 6
    fa["vi"] = s.triangles
    fa["uv"] = s.tri_uv.reshape(-1, 6)
    fa["chart"] = s.tri_chart
    return ("\n".join(head) + "\n").encode("ascii") + va.tobytes() + fa.tobytes()


def _parse_ply(data: bytes, path: Path) -> tuple[F32, I32, F32, I32, U8 | None]:
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise SceneFileError(f"{path}: not a PLY file")
    lines = data[:end].decode("ascii", "replace").splitlines()
    try:
        nv = int(next(ln for ln in lines if ln.startswith("element vertex")).split()[2])
        nf = int(next(ln for ln in lines if ln.startswith("element face")).split()[2])
    except (StopIteration, ValueError, IndexError) as e:
        raise SceneFileError(f"{path}: malformed PLY header") from e
    has_col = "property uchar red" in lines
    vdt = np.dtype([("p", "<f4", (3,))] + ([("c", "u1", (3,))] if has_col else []))
    body = data[end + len(b"end_header\n") :]
    if len(body) != nv * vdt.itemsize + nf * _FACE_DTYPE.itemsize:
        raise SceneFileError(f"{path}: body size does not match header (truncated or foreign PLY)")
    va = np.frombuffer(body, dtype=vdt, count=nv)
    fa = np.frombuffer(body, dtype=_FACE_DTYPE, count=nf, offset=nv * vdt.itemsize)
    vcol = np.ascontiguousarray(va["c"]) if has_col else None
    return (
        np.ascontiguousarray(va["p"]),
        np.ascontiguousarray(fa["vi"]),
        np.ascontiguousarray(fa["uv"]).reshape(-1, 3, 2),
        np.ascontiguousarray(fa["chart"]),
        vcol,
    )


# ---------------------------------------------------------------------- definitions
@dataclass(frozen=True)
class SceneDefinition:
    """A parsed scene definition (one TOML file or one member of the training family)."""

    name: str
    seed: int
    rooms: tuple[Room, ...]
    doors: tuple[tuple[str, str, float, float], ...]  # (room a, room b, at, width)
    wall_height: float = 2.5
    wall_thickness: float = 0.12
    door_height: float = 2.05
    texel_m: float = 0.02
    source: str = ""


def _req(d: dict[str, Any], key: str, typ: type | tuple[type, ...], where: str) -> Any:
    if key not in d:
        raise SceneDefinitionError(f"{where}: missing field {key!r}")
    v = d[key]
    if not isinstance(v, typ) or isinstance(v, bool) and typ is not bool:
        raise SceneDefinitionError(f"{where}: field {key!r} has type {type(v).__name__}")
    return v


def load_definition(env: str, definitions_dir: Path | None = None) -> SceneDefinition:
    """Parse the definition of a procedural env.

    Args:
        env: ``tiny``, ``small``, ``medium``, ``large`` (any ``<env>.toml``) or ``train-<k>``.
        definitions_dir: folder of the TOML files (default ``datasets/scenes``).

    Returns:
        The definition.

    Raises:
        SceneDefinitionError: unknown env, unreadable TOML or an invalid field (named in the message).
    """
    ddir = definitions_dir or DEFAULT_DEFINITIONS_DIR
    family = next((f for f in GENERATED_FAMILIES if env.startswith(f + "-")), None)
    if family is not None:
        k_str = env[len(family) + 1 :]
        if not k_str.isdigit():
            raise SceneDefinitionError(f"env {env!r}: {family} scenes are named {family}-<k> with k = 0, 1, ...")
        return _train_definition(int(k_str), ddir / "train.toml", family)
    path = ddir / f"{env}.toml"
    if not path.is_file():
        avail = sorted(p.stem for p in ddir.glob("*.toml") if p.stem != "train")
        raise SceneDefinitionError(
            f"unknown env {env!r} (no {path}); known: {avail} or train-<k>, val-<k> or a mesh path"
        )
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SceneDefinitionError(f"{path}: {e}") from e
    rooms = []
    for i, r in enumerate(_req(doc, "rooms", list, str(path))):
        where = f"{path}: rooms[{i}]"
        rect = _req(r, "rect", list, where)
        if (
            len(rect) != 4
            or not all(isinstance(v, (int, float)) for v in rect)
            or rect[2] <= rect[0]
            or rect[3] <= rect[1]
        ):
            raise SceneDefinitionError(
                f"{where}: field 'rect' must be [x0, y0, x1, y1] with x1 > x0, y1 > y0"
            )
        rooms.append(
            Room(
                _req(r, "name", str, where),
                tuple(float(v) for v in rect),  # type: ignore[arg-type]
                int(r.get("furniture", 3)),
                bool(r.get("no_explore", False)),
            )
        )
    if len({r.name for r in rooms}) != len(rooms):
        raise SceneDefinitionError(f"{path}: field 'rooms' has duplicate names")
    doors = []
    for i, dd in enumerate(doc.get("doors", [])):
        where = f"{path}: doors[{i}]"
        pair = _req(dd, "rooms", list, where)
        if len(pair) != 2:
            raise SceneDefinitionError(f"{where}: field 'rooms' must name two rooms")
        doors.append((str(pair[0]), str(pair[1]), float(dd.get("at", 0.5)), float(dd.get("width", 0.9))))
    return SceneDefinition(
        name=str(doc.get("name", env)),
        seed=int(_req(doc, "seed", int, str(path))),
        rooms=tuple(rooms),
        doors=tuple(doors),
        wall_height=float(doc.get("wall_height", 2.5)),
        wall_thickness=float(doc.get("wall_thickness", 0.12)),
        door_height=float(doc.get("door_height", 2.05)),
        texel_m=float(doc.get("texel_m", 0.02)),
        source=str(path.name),
    )


def _train_definition(k: int, path: Path, family: str = "train") -> SceneDefinition:
    """Member ``k`` of a generated family: ``train`` (seed ``seed_base + k``) or ``val`` (``val_seed_base + k``)."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SceneDefinitionError(f"{path}: {e}") from e
    base_key = "seed_base" if family == "train" else f"{family}_seed_base"
    base = int(_req(doc, base_key, int, str(path)))
    span = int(doc.get("family_span", 10_000))
    if k >= span:
        raise SceneDefinitionError(f"env {family}-{k}: k must be < {span} ({path}: family_span), "
                                   "so that the families' seeds stay disjoint")
    seed = base + k
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x1A40]))
    rooms, doors = random_layout(
        rng,
        tuple(_req(doc, "width_range", list, str(path))),
        tuple(_req(doc, "depth_range", list, str(path))),
        tuple(_req(doc, "rooms_range", list, str(path))),
        furniture_range=tuple(doc.get("furniture_range", [1, 4])),
    )  # type: ignore[arg-type]
    return SceneDefinition(
        name=f"{family}-{k}",
        seed=seed,
        rooms=tuple(rooms),
        doors=tuple((a, b, at, 0.9) for a, b, at in doors),
        wall_height=float(doc.get("wall_height", 2.5)),
        texel_m=float(doc.get("texel_m", 0.02)),
        source=f"{path.name}#{family}-{k}" if family != "train" else f"{path.name}#{k}",
    )


def _rect_poly(r: tuple[float, float, float, float]) -> list[list[float]]:
    x0, y0, x1, y1 = r
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def build_scene(env: str, seed: int | None = None, definitions_dir: Path | None = None,
                floor_z: float | None = None, up_axis: str = "auto") -> Scene:
    """Build a scene from an env name or a mesh path.

    Args:
        env: ``tiny|small|medium|large|train-<k>`` or a path to a ``.glb/.gltf/.obj/.ply`` mesh.
        seed: overrides the definition's seed (furniture and textures change, the room layout does not,
            except for ``train-<k>`` whose layout also derives from its seed base). Ignored for meshes.
        definitions_dir: folder of the TOML definitions (default ``datasets/scenes``).
        floor_z, up_axis: meshes only (:func:`load_mesh_scene`).

    Returns:
        The scene; the same (env, seed) always gives identical arrays.

    Raises:
        SceneDefinitionError: unknown env or invalid definition.
        SceneFileError: unreadable mesh file.
    """
    if env.lower().endswith(MESH_SUFFIXES):
        return load_mesh_scene(Path(env), floor_z=floor_z, up_axis=up_axis)
    d = load_definition(env, definitions_dir)
    s = d.seed if seed is None else int(seed)
    rooms = {r.name: r for r in d.rooms}
    try:
        doors = [resolve_door(rooms, a, b, at, w) for a, b, at, w in d.doors]
    except ValueError as e:
        raise SceneDefinitionError(f"{d.source}: doors: {e}") from e
    rng = np.random.default_rng(np.random.SeedSequence([s, 0xF0]))
    furniture: list[Furniture] = []
    for r in d.rooms:
        furniture += place_furniture(r, doors, rng, d.wall_thickness)
    furniture = _ensure_connected(d, doors, furniture)

    mb = _geometry_builder(d, doors, furniture)
    tm = mb.build(s)
    info: dict[str, Any] = {
        "seed": s,
        "source": f"procedural:{d.source}",
        "family": next((f for f in GENERATED_FAMILIES if env.startswith(f + "-")), "eval"),
        "area_m2": round(sum(r.area for r in d.rooms), 4),
        "wall_height": d.wall_height,
        "wall_thickness": d.wall_thickness,
        "door_height": d.door_height,
        "texel_m": d.texel_m,
        "rooms": [
            {
                "name": r.name,
                "polygon": _rect_poly(r.rect),
                "area_m2": round(r.area, 4),
                "no_explore": r.no_explore,
            }
            for r in d.rooms
        ],
        "doors": [
            {
                "rooms": list(dr.rooms),
                "axis": dr.axis,
                "coord": dr.coord,
                "span": [round(dr.s0, 6), round(dr.s1, 6)],
            }
            for dr in doors
        ],
        "furniture": [
            {"name": f.name, "room": f.room, "kind": f.kind, "boxes": [list(b) for b in f.boxes]}
            for f in furniture
        ],
        "no_explore": [{"name": r.name, "polygon": _rect_poly(r.rect)} for r in d.rooms if r.no_explore],
    }
    return Scene(
        d.name, tm.vertices, tm.triangles, tm.tri_uv, tm.tri_chart, tm.charts, tm.atlas, None, False, info
    )


def _geometry_builder(d: SceneDefinition, doors: list[Door], furniture: list[Furniture]) -> MeshBuilder:
    mb = MeshBuilder(d.texel_m)
    h = d.wall_thickness / 2.0
    # Floors and ceilings cover the room interiors only (so the inside of a wall has no floor: never free);
    # door openings get a threshold floor strip.
    for r in d.rooms:
        x0, y0, x1, y1 = r.rect[0] + h, r.rect[1] + h, r.rect[2] - h, r.rect[3] - h
        mb.add_quad((x0, y0, 0.0), (x1 - x0, 0, 0), (0, y1 - y0, 0), "floor")
        mb.add_quad((x0, y1, d.wall_height), (x1 - x0, 0, 0), (0, y0 - y1, 0), "ceiling")
    for dr in doors:
        if dr.axis == "h":
            mb.add_quad((dr.s0, dr.coord - h, 0.0), (dr.s1 - dr.s0, 0, 0), (0, 2 * h, 0), "floor")
        else:
            mb.add_quad((dr.coord - h, dr.s0, 0.0), (2 * h, 0, 0), (0, dr.s1 - dr.s0, 0), "floor")
    for box, _role in wall_boxes(list(d.rooms), doors, d.wall_height, d.wall_thickness, d.door_height):
        mb.add_box(box, "wall", bottom=box[2] > 0.0, top=True)
    for f in furniture:
        for b in f.boxes:
            mb.add_box(b, "furniture", bottom=b[2] > 0.0)
    return mb


def _ensure_connected(
    d: SceneDefinition, doors: list[Door], furniture: list[Furniture], robot_radius: float = 0.2
) -> list[Furniture]:
    """Drop furniture (last placed first) until the free space of every room is one connected region."""
    from pipeline.sim.occupancy import OccupancyGrid

    items = list(furniture)
    for _ in range(len(furniture) + 1):
        verts, tris = _geometry_builder(d, doors, items).geometry()
        grid = OccupancyGrid.from_mesh(
            verts, tris, robot_radius=robot_radius, resolution=0.05, solid_backfaces=True
        )
        labels = grid.labels
        seen: set[int] = set()
        bad_room = None
        for r in d.rooms:
            x0, y0, x1, y1 = r.rect
            ii, jj = grid.cells_in_rect(x0, y0, x1, y1)
            lab = labels[ii, jj]
            lab = lab[lab > 0]
            if lab.size == 0:
                bad_room = r.name
                break
            seen |= set(np.unique(lab).tolist())
        if bad_room is None and len(seen) == 1:
            return items
        victims = [i for i, f in enumerate(items) if bad_room is None or f.room == bad_room]
        if not victims:
            if bad_room is not None:
                raise SceneDefinitionError(f"{d.source}: room {bad_room!r} has no free space for the robot")
            raise SceneDefinitionError(
                f"{d.source}: rooms are not connected by doors wide enough for the robot"
            )
        items.pop(victims[-1])
    return items


# ---------------------------------------------------------------------- user meshes
UP_AXES = ("auto", "z", "y")
FLOOR_BIN_M = 0.05


def find_floor(V: NDArray[np.float64], T: NDArray[np.int32], min_headroom: float = 0.5
               ) -> tuple[float, float, list[str]]:
    """The height of the surface a robot stands on, in a z-up mesh.

    Candidates are upward-facing triangles, grouped in 5 cm height bins by area. Only area with free space of at
    least ``min_headroom`` above it counts (a ray cast straight up from the triangle), so the top of a wall or
    the top of a slab under another slab is never a floor; the floor is the **lowest** bin whose free area is at
    least a quarter of the largest one. A closed-box flat (floor slab, walls, ceiling slab, as CAD and BIM exports
    come) thus stands on its floor slab's top, not on the ceiling's top, although the ceiling's top plus the
    walls' tops is the larger area.

    Args:
        V: (N, 3) vertices, z up.
        T: (M, 3) triangles.
        min_headroom: free height (m) above a floor.

    Returns:
        (floor z, floor area m2, warnings) - the warnings say when no surface qualified.
    """
    import open3d as o3d

    p = V[T]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    up = n[:, 2] > 0.9 * 2 * np.maximum(area, 1e-12)
    if not up.any():
        return float(V[:, 2].min()), 0.0, ["no upward-facing surface: the floor is put at the lowest vertex"]
    zc = p[:, :, 2].mean(axis=1)
    idx = np.flatnonzero(up)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor.from_numpy(np.ascontiguousarray(V, np.float32)),
                     o3d.core.Tensor.from_numpy(np.ascontiguousarray(T, np.uint32)))
    origin = p[idx].mean(axis=1) + np.array([0.0, 0.0, 1e-3])
    rays = np.concatenate([origin, np.tile([0.0, 0.0, 1.0], (len(idx), 1))], axis=1).astype(np.float32)
    t_hit = rs.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
    free = t_hit >= min_headroom  # inf where nothing is above
    warnings: list[str] = []
    z0 = float(zc[idx].min())
    bins = np.floor((zc[idx] - z0) / FLOOR_BIN_M).astype(np.int64)
    if not (area[idx] * free).any():
        warnings.append(f"no upward-facing surface has {min_headroom} m of free space above it; the floor is "
                        "the largest upward-facing area")
        free = np.ones_like(free)
    w_free = np.bincount(bins, weights=area[idx] * free)
    b = int(np.flatnonzero(w_free >= 0.25 * w_free.max())[0])
    sel = idx[(bins == b) & free]
    floor_z = float(np.average(zc[sel], weights=area[sel] + 1e-12))
    return floor_z, float(area[sel].sum()), warnings


def load_mesh_scene(path: Path, floor_z: float | None = None, up_axis: str = "auto") -> Scene:
    """Load a user mesh (``.glb/.gltf/.obj/.ply``, vertex colours and/or textures) as a scene.

    The mesh is turned z-up (``up_axis``: ``auto`` is y-up for glTF, z-up otherwise) and its floor
    (:func:`find_floor`, or ``floor_z`` in the turned mesh's frame) moved to z = 0. Textures of several materials
    are stacked into one atlas; texture coordinates wrap. ``info['warnings']`` lists what looks wrong (no floor
    found, nothing above the camera).

    Args:
        path: the mesh file.
        floor_z: the floor's height (m, after turning z-up) instead of finding it.
        up_axis: ``auto`` | ``z`` | ``y``.

    Returns:
        The scene (``info['source'] = 'mesh:<file name>'``).

    Raises:
        SceneFileError: missing/unreadable file or a mesh without triangles.
        ValueError: an unknown ``up_axis``.
    """
    import open3d as o3d

    if up_axis not in UP_AXES:
        raise ValueError(f"up_axis must be one of {', '.join(UP_AXES)}, got {up_axis!r}")
    if not path.is_file():
        raise SceneFileError(f"{path}: mesh file not found")
    mesh = o3d.io.read_triangle_mesh(path, enable_post_processing=False)
    if len(mesh.triangles) == 0:
        raise SceneFileError(f"{path}: no triangles (unsupported or corrupt mesh)")
    V = np.asarray(mesh.vertices, dtype=np.float64)
    T = np.asarray(mesh.triangles, dtype=np.int32)
    y_up = up_axis == "y" or (up_axis == "auto" and path.suffix.lower() in (".glb", ".gltf"))
    if y_up:
        V = np.stack([V[:, 0], -V[:, 2], V[:, 1]], axis=1)
    if floor_z is None:
        floor_z, floor_area, warnings = find_floor(V, T)
    else:
        near = np.abs(V[T][:, :, 2].mean(axis=1) - floor_z) < FLOOR_BIN_M
        pt = V[T[near]]
        floor_area = float(0.5 * np.linalg.norm(np.cross(pt[:, 1] - pt[:, 0], pt[:, 2] - pt[:, 0]), axis=1).sum())
        warnings = []
    V[:, 2] -= floor_z
    if V[:, 2].max() < 0.5:
        warnings.append(f"nothing rises more than {V[:, 2].max():.2f} m above the floor: the camera would see "
                        "no walls (wrong up axis or floor? set scene.up_axis / scene.floor_z)")
    nT = len(T)
    vcol = (
        np.clip(np.asarray(mesh.vertex_colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        if mesh.has_vertex_colors()
        else None
    )
    # open3d keeps one texture slot per material (slot 0 is often an empty default material).
    raw = [np.asarray(t) for t in mesh.textures]
    tri_chart = np.full(nT, -1, dtype=np.int32)
    tri_uv = np.zeros((nT, 3, 2), dtype=np.float32)
    imgs: list[U8 | None] = []
    for t in raw:
        if t.ndim < 2 or t.size == 0:
            imgs.append(None)
            continue
        t = t if t.ndim == 3 else np.repeat(t[..., None], 3, axis=2)
        t = t[::-1, :, :3]  # open3d flips images vertically on load (uv stays OBJ v-up): undo it
        if t.dtype != np.uint8:
            t = np.clip(t.astype(np.float64) * (255.0 if t.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        imgs.append(t)
    valid = [t for t in imgs if t is not None]
    if valid and mesh.has_triangle_uvs():
        Wa = max(t.shape[1] for t in valid)
        Ha = sum(t.shape[0] for t in valid)
        atlas = np.full((Ha, Wa, 3), 128, dtype=np.uint8)
        charts = np.zeros((len(imgs), 4), dtype=np.int32)
        y = 0
        for i, img in enumerate(imgs):
            if img is None:
                charts[i] = (0, 0, 1, 1)
                continue
            atlas[y : y + img.shape[0], : img.shape[1]] = img
            charts[i] = (0, y, img.shape[1], img.shape[0])
            y += img.shape[0]
        mids = (
            np.asarray(mesh.triangle_material_ids, dtype=np.int64)
            if mesh.has_triangle_material_ids()
            else np.zeros(nT, dtype=np.int64)
        )
        uv = np.asarray(mesh.triangle_uvs, dtype=np.float64).reshape(nT, 3, 2)
        has = np.array([t is not None for t in imgs])
        ok = (mids >= 0) & (mids < len(imgs))
        ok[ok] = has[mids[ok]]
        m = np.where(ok, mids, 0)
        cx, cy, cw, ch = (charts[m, k].astype(np.float64)[:, None] for k in range(4))
        # triangle_uvs follow the OBJ convention (v up from the image's bottom row), like ours (checked: OBJ).
        tri_uv[..., 0] = (cx + uv[..., 0] * cw) / Wa
        tri_uv[..., 1] = 1.0 - (cy + (1.0 - uv[..., 1]) * ch) / Ha
        tri_chart = np.where(ok, m, -1).astype(np.int32)
    else:
        atlas = np.full((1, 1, 3), 160, dtype=np.uint8)
        charts = np.zeros((0, 4), dtype=np.int32)
    info: dict[str, Any] = {
        "seed": None,
        "source": f"mesh:{path.name}",
        "family": "user",
        "area_m2": round(floor_area, 4),
        "floor_offset_m": -floor_z,
        "rooms": [],
        "doors": [],
        "furniture": [],
        "no_explore": [],
        "wall_height": round(float(V[:, 2].max()), 6),
        "warnings": warnings,
    }
    return Scene(path.stem, V.astype(np.float32), T, tri_uv, tri_chart, charts, atlas, vcol, True, info)


def scene_extent(scene: Scene) -> float:
    """Diagonal of the scene's xy bounding box (m)."""
    lo, hi = scene.vertices[:, :2].min(axis=0), scene.vertices[:, :2].max(axis=0)
    return float(math.hypot(*(hi - lo)))
