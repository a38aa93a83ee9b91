"""The scene model: :class:`Scene` (a textured triangle mesh with metadata), its folder format and extent.

``Scene.save`` writes ``scene.json`` (format, charts, sha256 of the other files, metadata), ``mesh.ply``
(:mod:`pipeline.sim.scenes.ply`) and ``texture.png``; ``Scene.load`` reads them back, verifying the digests.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from pipeline.sim.errors import SceneFileError
from pipeline.sim.scenes.ply import mesh_ply_bytes, parse_mesh_ply

F32 = NDArray[np.float32]
I32 = NDArray[np.int32]
U8 = NDArray[np.uint8]

SCENE_FORMAT = "gsplatvnm-scene/1"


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
        ply = mesh_ply_bytes(self.vertices, self.triangles, self.tri_uv, self.tri_chart, self.vertex_colors)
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
        verts, tris, tri_uv, tri_chart, vcol = parse_mesh_ply(blobs["mesh.ply"], d / "mesh.ply")
        atlas = np.asarray(Image.open(io.BytesIO(blobs["texture.png"])).convert("RGB"), dtype=np.uint8).copy()
        meta = doc["metadata"]
        info = {
            k: v
            for k, v in meta.items()
            if k not in ("name", "bounds", "num_triangles", "num_vertices", "atlas_size")
        }
        charts = np.asarray(doc["charts"], dtype=np.int32).reshape(-1, 4)
        return cls(doc["name"], verts, tris, tri_uv, tri_chart, charts, atlas, vcol, bool(doc["wrap"]), info)



def scene_extent(scene: Scene) -> float:
    """Diagonal of the scene's xy bounding box (m)."""
    lo, hi = scene.vertices[:, :2].min(axis=0), scene.vertices[:, :2].max(axis=0)
    return float(math.hypot(*(hi - lo)))
