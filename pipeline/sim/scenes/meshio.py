"""Mesh import: a user mesh file (``.glb/.gltf/.obj/.ply``, read by open3d) as a :class:`Scene`.

glTF files are converted from y-up to z-up; the floor (:func:`find_floor`) is moved to z = 0; the textures of
all materials are stacked into one atlas.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.sim.errors import SceneFileError
from pipeline.sim.scenes.model import U8, Scene

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply")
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
