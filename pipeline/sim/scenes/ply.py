"""The scene mesh file ``mesh.ply``: binary little-endian PLY with per-face texture coordinates and chart.

Layout (this project's; its bytes are pinned by the sha256 in ``scene.json``)::

    ply
    format binary_little_endian 1.0
    comment gsplatvnm scene mesh: texcoord atlas-normalised (v up); chart -1 = untextured
    comment TextureFile texture.png
    element vertex V
    property float x, y, z
    property uchar red, green, blue              (only with vertex colours)
    element face T
    property list uchar int vertex_indices       (always 3)
    property list uchar float texcoord           (always 6: u0 v0 u1 v1 u2 v2)
    property int chart
    end_header

MeshLab and Blender open it with ``texture.png`` as its texture.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.sim.errors import SceneFileError

F32 = NDArray[np.float32]
I32 = NDArray[np.int32]
U8 = NDArray[np.uint8]

_FACE_DTYPE = np.dtype([("n", "u1"), ("vi", "<i4", (3,)), ("m", "u1"), ("uv", "<f4", (6,)), ("chart", "<i4")])


def _vertex_dtype(has_col: bool) -> np.dtype:
    """Record of one vertex: position, then the colour when there is one."""
    return np.dtype([("p", "<f4", (3,))] + ([("c", "u1", (3,))] if has_col else []))


def mesh_ply_bytes(vertices: F32, triangles: I32, tri_uv: F32, tri_chart: I32, vertex_colors: U8 | None) -> bytes:
    """Serialise a scene mesh (deterministic: same arrays, same bytes).

    Args:
        vertices: (V, 3) float32 positions.
        triangles: (T, 3) int32 vertex indices.
        tri_uv: (T, 3, 2) float32 texture coordinates.
        tri_chart: (T,) int32 chart per triangle.
        vertex_colors: (V, 3) uint8 or None.

    Returns:
        The complete file content.
    """
    has_col = vertex_colors is not None
    head = [
        "ply",
        "format binary_little_endian 1.0",
        "comment gsplatvnm scene mesh: texcoord atlas-normalised (v up); chart -1 = untextured",
        "comment TextureFile texture.png",
        f"element vertex {len(vertices)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if has_col:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
    head += [
        f"element face {len(triangles)}",
        "property list uchar int vertex_indices",
        "property list uchar float texcoord",
        "property int chart",
        "end_header",
    ]
    va = np.zeros(len(vertices), dtype=_vertex_dtype(has_col))
    va["p"] = vertices
    if has_col:
        va["c"] = vertex_colors
    fa = np.zeros(len(triangles), dtype=_FACE_DTYPE)
    fa["n"], fa["m"] = 3, 6
    fa["vi"] = triangles
    fa["uv"] = tri_uv.reshape(-1, 6)
    fa["chart"] = tri_chart
    return ("\n".join(head) + "\n").encode("ascii") + va.tobytes() + fa.tobytes()


def parse_mesh_ply(data: bytes, path: Path) -> tuple[F32, I32, F32, I32, U8 | None]:
    """Parse bytes written by :func:`mesh_ply_bytes`.

    Args:
        data: file content.
        path: the file (for error messages).

    Returns:
        ``(vertices (V, 3), triangles (T, 3), tri_uv (T, 3, 2), tri_chart (T,), vertex_colors (V, 3) or None)``.

    Raises:
        SceneFileError: not a PLY, a malformed header, or a body whose size does not match the header.
    """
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
    vdt = _vertex_dtype(has_col)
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
