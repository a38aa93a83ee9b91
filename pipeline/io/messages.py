"""Builders for the Foxglove well-known messages the stages write (images, calibration, frames, poses, points,
grids), and decoders back to numpy.

Foxglove quaternions are ``(x, y, z, w)``; timestamps are integer nanoseconds.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.Vector2_pb2 import Vector2
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.geometry import matrix_from_quat_xyzw, quat_xyzw_from_matrix
from pipeline.io.mcap_io import timestamp


def encode_png(rgb: NDArray[np.uint8]) -> bytes:
    """Lossless PNG bytes of an (H, W, 3) or (H, W) uint8 image (deterministic)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def encode_jpeg(rgb: NDArray[np.uint8], quality: int = 95) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decode_image(msg: CompressedImage, source: str = "") -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB of a CompressedImage (png or jpeg).

    Args:
        msg: the message.
        source: where it came from, for the error (e.g. ``"<file>: topic '/camera/image'"``).

    Raises:
        InputError: the bytes do not decode as an image (names the source, frame and format).
    """
    from PIL import Image

    try:
        with Image.open(io.BytesIO(msg.data)) as im:
            return np.array(im.convert("RGB"))
    except Exception as e:  # noqa: BLE001 - PIL raises many kinds on damaged data: one line
        where = f"{source}: " if source else ""
        raise InputError(f"{where}image {msg.frame_id!r} ({msg.format or 'no format'}, {len(msg.data)} B) does not "
                         f"decode: {type(e).__name__}: {str(e).strip()[:120]}") from None


def compressed_image(data: bytes, fmt: str, t_ns: int, frame_id: str) -> CompressedImage:
    return CompressedImage(timestamp=timestamp(t_ns), frame_id=frame_id, data=data, format=fmt)


def raw_depth(depth: NDArray[np.float32], t_ns: int, frame_id: str) -> RawImage:
    """A 32FC1 RawImage of metric depth (inf where nothing was hit)."""
    d = np.ascontiguousarray(depth, dtype="<f4")
    h, w = d.shape
    return RawImage(timestamp=timestamp(t_ns), frame_id=frame_id, width=w, height=h, encoding="32FC1",
                    step=4 * w, data=d.tobytes())


def decode_depth(msg: RawImage) -> NDArray[np.float32]:
    if msg.encoding != "32FC1":
        raise InputError(f"depth image {msg.frame_id!r}: encoding {msg.encoding!r}, expected 32FC1")
    if len(msg.data) != 4 * msg.width * msg.height:
        raise InputError(f"depth image {msg.frame_id!r}: {len(msg.data)} B for {msg.width}x{msg.height} 32FC1")
    return np.frombuffer(msg.data, dtype="<f4").reshape(msg.height, msg.width).copy()


def camera_calibration(K: NDArray[np.float64], width: int, height: int, t_ns: int, frame_id: str) -> CameraCalibration:
    P = np.zeros((3, 4))
    P[:, :3] = K
    return CameraCalibration(
        timestamp=timestamp(t_ns), frame_id=frame_id, width=width, height=height, distortion_model="plumb_bob",
        D=[0.0] * 5, K=[float(v) for v in K.reshape(-1)], R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
        P=[float(v) for v in P.reshape(-1)],
    )


def calibration_to_K(msg: CameraCalibration) -> NDArray[np.float64]:
    return np.array(msg.K, dtype=np.float64).reshape(3, 3)


def _pose(T: NDArray[np.float64]) -> Pose:
    q = quat_xyzw_from_matrix(T[:3, :3])
    return Pose(position=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def pose_to_matrix(p: Pose) -> NDArray[np.float64]:
    T = np.eye(4)
    o = p.orientation
    T[:3, :3] = matrix_from_quat_xyzw(np.array([o.x, o.y, o.z, o.w]))
    T[:3, 3] = (p.position.x, p.position.y, p.position.z)
    return T


def frame_transform(T_parent_child: NDArray[np.float64], t_ns: int, parent: str, child: str) -> FrameTransform:
    p = _pose(T_parent_child)
    return FrameTransform(timestamp=timestamp(t_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=p.position, rotation=p.orientation)


def frame_transform_to_matrix(msg: FrameTransform) -> NDArray[np.float64]:
    return pose_to_matrix(Pose(position=msg.translation, orientation=msg.rotation))


def pose_in_frame(T: NDArray[np.float64], t_ns: int, frame_id: str) -> PoseInFrame:
    return PoseInFrame(timestamp=timestamp(t_ns), frame_id=frame_id, pose=_pose(T))


def point_cloud(xyz: NDArray[np.floating], rgb: NDArray[np.uint8] | None, t_ns: int, frame_id: str) -> PointCloud:
    """A PointCloud with float32 x, y, z and (optionally) uint8 red, green, blue, alpha fields."""
    n = len(xyz)
    fields = [PackedElementField(name=c, offset=4 * i, type=PackedElementField.FLOAT32) for i, c in enumerate("xyz")]
    if rgb is None:
        rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    else:
        rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                 ("blue", "u1"), ("alpha", "u1")])
        for i, c in enumerate(("red", "green", "blue", "alpha")):
            fields.append(PackedElementField(name=c, offset=12 + i, type=PackedElementField.UINT8))
            rec[c] = rgb[:, i] if i < 3 else 255
    for i, c in enumerate("xyz"):
        rec[c] = xyz[:, i]
    return PointCloud(timestamp=timestamp(t_ns), frame_id=frame_id, pose=_pose(np.eye(4)),
                      point_stride=rec.dtype.itemsize, fields=fields, data=rec.tobytes())


def point_cloud_to_numpy(msg: PointCloud) -> tuple[NDArray[np.float32], NDArray[np.uint8] | None]:
    names = [f.name for f in msg.fields]
    if msg.point_stride == 16 and names[:3] == ["x", "y", "z"] and "red" in names:
        dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                       ("alpha", "u1")])
        rec = np.frombuffer(msg.data, dtype=dt)
        return np.stack([rec["x"], rec["y"], rec["z"]], 1), np.stack([rec["red"], rec["green"], rec["blue"]], 1)
    rec = np.frombuffer(msg.data, dtype=np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")]))
    return np.stack([rec["x"], rec["y"], rec["z"]], 1), None


def grid_u8(cells: NDArray[np.uint8], origin_xy: tuple[float, float], resolution: float, t_ns: int,
            frame_id: str, name: str = "occupancy") -> Grid:
    """A Foxglove Grid of one uint8 field; ``cells[row, col]`` with row = y index, col = x index."""
    rows, cols = cells.shape
    T = np.eye(4)
    T[0, 3], T[1, 3] = origin_xy
    return Grid(timestamp=timestamp(t_ns), frame_id=frame_id, pose=_pose(T), column_count=cols,
                cell_size=Vector2(x=resolution, y=resolution),
                row_stride=cols, cell_stride=1,
                fields=[PackedElementField(name=name, offset=0, type=PackedElementField.UINT8)],
                data=np.ascontiguousarray(cells, dtype=np.uint8).tobytes())


def grid_to_numpy(msg: Grid) -> tuple[NDArray[np.uint8], tuple[float, float], float]:
    """Inverse of :func:`grid_u8`: ``(cells (rows, cols), origin_xy, resolution)``."""
    cols = msg.column_count
    cells = np.frombuffer(msg.data, dtype=np.uint8).reshape(-1, cols).copy()
    return cells, (msg.pose.position.x, msg.pose.position.y), msg.cell_size.x


# ------------------------------------------------------------------ Foxglove-native scenes (plans, paths, episodes)

RGBA = tuple[float, float, float, float]
START_COLOR: RGBA = (0.1, 0.8, 0.2, 1.0)
GOAL_COLOR: RGBA = (0.9, 0.15, 0.1, 1.0)
PLAN_COLOR: RGBA = (0.2, 0.5, 1.0, 1.0)
PATH_COLOR: RGBA = (1.0, 0.6, 0.0, 1.0)


def poses_in_frame(poses: NDArray[np.float64], t_ns: int, frame_id: str = "world", z: float = 0.0) -> Any:
    """``foxglove.PosesInFrame`` of planar poses (N, 3) ``(x, y, yaw)`` at height ``z`` (Foxglove's 3D panel draws
    it as a path of arrows; Rerun shows it too)."""
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

    from pipeline.geometry import pose2d_to_matrix

    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    return PosesInFrame(timestamp=timestamp(t_ns), frame_id=frame_id,
                        poses=[_pose(pose2d_to_matrix(float(x), float(y), float(a), z)) for x, y, a in p])


def _color(c: RGBA) -> Any:
    from foxglove_schemas_protobuf.Color_pb2 import Color

    return Color(r=c[0], g=c[1], b=c[2], a=c[3])


def episode_scene(entity_id: str, t_ns: int, start: tuple[float, float, float] | None,
                  goal: tuple[float, float, float] | None, lines: list[tuple[NDArray[np.float64], RGBA]],
                  frame_id: str = "world", z: float = 0.05) -> Any:
    """``foxglove.SceneUpdate`` of one episode: start (green) and goal (red) arrows, and line strips (plan, path).

    Args:
        entity_id: the scene entity (``episode/<i>``; a later update with the same id replaces it).
        t_ns: its timestamp.
        start, goal: planar poses ``(x, y, yaw)``, or None (unknown).
        lines: ``(points (N, 2 or 3), colour)`` line strips.
        frame_id: the frame.
        z: height of arrows and 2D lines (above the floor, so they are not hidden in it).
    """
    from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from pipeline.geometry import pose2d_to_matrix

    arrows = []
    for pose, color in ((start, START_COLOR), (goal, GOAL_COLOR)):
        if pose is not None and all(np.isfinite(pose)):
            x, y, yaw = (float(v) for v in pose)
            arrows.append(ArrowPrimitive(pose=_pose(pose2d_to_matrix(x, y, yaw, z)),
                                         shaft_length=0.35, shaft_diameter=0.05, head_length=0.15,
                                         head_diameter=0.12, color=_color(color)))
    prims = []
    for pts, color in lines:
        q = np.asarray(pts, dtype=np.float64)
        if len(q) < 2:
            continue
        q3 = q if q.shape[1] == 3 else np.concatenate([q[:, :2], np.full((len(q), 1), z)], axis=1)
        prims.append(LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=_pose(np.eye(4)), thickness=0.04,
                                   scale_invariant=False, points=[Point3(x=a, y=b, z=c) for a, b, c in q3],
                                   color=_color(color)))
    ent = SceneEntity(timestamp=timestamp(t_ns), frame_id=frame_id, id=entity_id, arrows=arrows, lines=prims)
    return SceneUpdate(entities=[ent])


def mesh_scene(vertices: NDArray[np.floating], triangles: NDArray[np.integer], t_ns: int, cut_z: float = 1.2,
               colors: NDArray[np.uint8] | None = None, entity_id: str = "scene/mesh",
               frame_id: str = "world") -> Any:
    """``foxglove.SceneUpdate`` of a mesh cut at ``cut_z`` (so that a 3D view from above sees the floor, the walls'
    lower part and what stands on the floor, not the ceiling): vertices above the cut are lowered onto it and the
    triangles entirely above it dropped.

    Args:
        vertices: (V, 3) positions (m, z up, floor at 0).
        triangles: (T, 3) vertex indices.
        t_ns: timestamp.
        cut_z: cut height (m).
        colors: (V, 3) uint8 vertex colours, or None (shaded grey by height).
    """
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3).copy()
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    tri = tri[~np.all(v[tri, 2] > cut_z + 1e-6, axis=1)]
    v[:, 2] = np.minimum(v[:, 2], cut_z)
    used = np.unique(tri)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    pts = v[used]
    if colors is not None:
        rgb = np.asarray(colors, dtype=np.float64).reshape(-1, 3)[used] / 255.0
    else:
        shade = 0.45 + 0.4 * np.clip(1.0 - pts[:, 2] / max(cut_z, 1e-6), 0.0, 1.0)
        rgb = np.stack([shade, shade, shade * 0.95], axis=1)
    prim = TriangleListPrimitive(
        pose=_pose(np.eye(4)), points=[Point3(x=a, y=b, z=c) for a, b, c in pts],
        colors=[_color((float(r), float(g), float(b), 1.0)) for r, g, b in rgb],
        indices=[int(i) for i in remap[tri].reshape(-1)])
    ent = SceneEntity(timestamp=timestamp(t_ns), frame_id=frame_id, id=entity_id, triangles=[prim])
    return SceneUpdate(entities=[ent])
