"""Textured triangle-mesh assembly: quads and boxes -> triangles, per-face texture charts, atlas packing.

Texture coordinates are atlas-normalised with the OBJ/PLY convention (u right, v up, origin bottom-left).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.sim.layout import Box3
from pipeline.sim.textures import make_texture

F32 = NDArray[np.float32]
I32 = NDArray[np.int32]
U8 = NDArray[np.uint8]


@dataclass
class _Face:
    p0: NDArray[np.float64]
    U: NDArray[np.float64]
    V: NDArray[np.float64]
    kind: str
    w_px: int
    h_px: int


@dataclass(frozen=True)
class TexturedMesh:
    """Arrays of a textured mesh.

    Attributes:
        vertices: (V, 3) float32 positions (m).
        triangles: (T, 3) int32 vertex indices (counter-clockwise seen from the front).
        tri_uv: (T, 3, 2) float32 atlas-normalised texture coordinates (v up).
        tri_chart: (T,) int32 chart index per triangle (-1: untextured).
        charts: (C, 4) int32 chart rectangles (x0, y0, w, h) in atlas pixels (y down).
        atlas: (Ha, Wa, 3) uint8 texture atlas.
    """

    vertices: F32
    triangles: I32
    tri_uv: F32
    tri_chart: I32
    charts: I32
    atlas: U8


@dataclass
class MeshBuilder:
    """Collects textured quads and boxes and packs their textures into one atlas.

    Args:
        texel_m: texture resolution (m per texel).
    """

    texel_m: float
    faces: list[_Face] = field(default_factory=list)

    def add_quad(
        self,
        p0: tuple[float, float, float],
        U: tuple[float, float, float],
        V: tuple[float, float, float],
        kind: str,
    ) -> None:
        """Add a rectangle ``p0 + a U + b V`` (a, b in [0, 1]); its front side is ``U x V``."""
        Ua, Va = np.asarray(U, dtype=np.float64), np.asarray(V, dtype=np.float64)
        w = max(1, int(np.ceil(np.linalg.norm(Ua) / self.texel_m - 1e-9)))
        h = max(1, int(np.ceil(np.linalg.norm(Va) / self.texel_m - 1e-9)))
        self.faces.append(_Face(np.asarray(p0, dtype=np.float64), Ua, Va, kind, w, h))

    def add_box(self, box: Box3, kind: str, bottom: bool = False, top: bool = True) -> None:
        """Add an axis-aligned box with outward-facing textured sides (bottom/top optional)."""
        x0, y0, z0, x1, y1, z1 = box
        dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
        self.add_quad((x0, y0, z0), (dx, 0, 0), (0, 0, dz), kind)  # -y face
        self.add_quad((x1, y0, z0), (0, dy, 0), (0, 0, dz), kind)  # +x face
        self.add_quad((x1, y1, z0), (-dx, 0, 0), (0, 0, dz), kind)  # +y face
        self.add_quad((x0, y1, z0), (0, -dy, 0), (0, 0, dz), kind)  # -x face
        if top:
            self.add_quad((x0, y0, z1), (dx, 0, 0), (0, dy, 0), kind)
        if bottom:
            self.add_quad((x0, y1, z0), (dx, 0, 0), (0, -dy, 0), kind)

    def geometry(self) -> tuple[F32, I32]:
        """Positions and triangles only (no textures), for fast geometric checks.

        Returns:
            (vertices (4F, 3) float32, triangles (2F, 3) int32).
        """
        if not self.faces:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
        p0 = np.stack([f.p0 for f in self.faces])
        U = np.stack([f.U for f in self.faces])
        V = np.stack([f.V for f in self.faces])
        verts = np.stack([p0, p0 + U, p0 + U + V, p0 + V], axis=1).reshape(-1, 3).astype(np.float32)
        base = 4 * np.arange(len(self.faces), dtype=np.int32)[:, None]
        tris = np.concatenate(
            [base + np.array([0, 1, 2], np.int32), base + np.array([0, 2, 3], np.int32)], axis=1
        ).reshape(-1, 3)
        return verts, tris

    def build(self, seed: int) -> TexturedMesh:
        """Pack the charts, generate every face's texture (seeded per face) and return the mesh.

        Args:
            seed: scene seed; face ``i`` uses ``SeedSequence([seed, i])``.

        Returns:
            The assembled :class:`TexturedMesh`.
        """
        verts, tris = self.geometry()
        n = len(self.faces)
        sizes = np.array([(f.w_px, f.h_px) for f in self.faces], dtype=np.int64).reshape(-1, 2)
        total = int((sizes[:, 0] + 1).dot(sizes[:, 1] + 1)) if n else 1
        Wa = int(
            max(
                256,
                2 ** int(np.ceil(np.log2(max(np.sqrt(total) * 1.15, 1.0)))),
                int(sizes[:, 0].max() + 2) if n else 1,
            )
        )
        order = sorted(range(n), key=lambda i: (-int(sizes[i, 1]), i))
        charts = np.zeros((n, 4), dtype=np.int32)
        x = y = row_h = 0
        for i in order:
            w, h = int(sizes[i, 0]), int(sizes[i, 1])
            if x + w > Wa:
                x, y, row_h = 0, y + row_h + 1, 0
            charts[i] = (x, y, w, h)
            x += w + 1
            row_h = max(row_h, h)
        Ha = max(1, y + row_h)
        atlas = np.full((Ha, Wa, 3), 128, dtype=np.uint8)
        for i, f in enumerate(self.faces):
            rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, i]))
            x0, y0, w, h = (int(v) for v in charts[i])
            atlas[y0 : y0 + h, x0 : x0 + w] = make_texture(rng, h, w, self.texel_m, f.kind)
        # Chart-local (a, b) of quad corners: (0,0), (1,0), (1,1), (0,1) (b up) -> atlas-normalised (u, v up).
        local = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        cx, cy, cw, ch = (charts[:, k][:, None].astype(np.float64) for k in range(4))
        u = (cx + local[None, :, 0] * cw) / Wa
        v = 1.0 - (cy + (1.0 - local[None, :, 1]) * ch) / Ha
        corner_uv = np.stack([u, v], axis=-1)  # (F, 4, 2)
        tri_uv = np.concatenate([corner_uv[:, [0, 1, 2]], corner_uv[:, [0, 2, 3]]], axis=1).reshape(-1, 3, 2)
        tri_chart = np.repeat(np.arange(n, dtype=np.int32), 2)
        return TexturedMesh(verts, tris, tri_uv.astype(np.float32), tri_chart, charts, atlas)
