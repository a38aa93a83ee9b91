"""Replay MCAP artefacts as a Rerun recording with a blueprint.

Logging is driven by the schema of each topic, so every stage's artefact replays without stage-specific code:

* ``foxglove.FrameTransform`` (parent ``world``) -> ``Transform3D`` at ``world/<stage>/<child frame>`` plus a
  trajectory line; ``CompressedImage``/``RawImage`` and ``CameraCalibration`` of that frame go under it
  (``.../image``), so images sit in their camera frustums in 3D and show in the 2D views;
* ``PointCloud`` -> ``Points3D``; ``PoseInFrame`` -> camera centres and viewing directions;
* ``gsplatvnm.Scalars``/``RobotState``/``RolloutStep`` -> time series under ``metrics/<stage>/...`` and
  trajectories; ``Episode`` -> start/goal arrows; ``Plan`` -> line strips; ``Grid`` -> a map image;
* sidecars: meshes (``.glb/.gltf/.obj/.stl`` as ``Asset3D``, ``.ply`` triangle meshes as ``Mesh3D``) and 3DGS PLY
  splats (``Ellipsoids3D``).

Timelines: ``sim_time`` (the artefact's log time) and ``step`` (message index per topic).
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader

YAW_ARROW = 0.3
TRAIL_EVERY = 10  # a growing trail is re-logged every this many poses (and when it ends): O(n^2 / 10) points
# One colour per artefact of a recording (paths of different methods side by side), tab10-like.
PALETTE = [(255, 200, 0), (31, 119, 180), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


@dataclass
class _State:
    rec: Any
    stage: str
    images: list[str] = field(default_factory=list)
    trails: dict[str, list[tuple[float, float, float]]] = field(default_factory=lambda: defaultdict(list))
    entities: set[str] = field(default_factory=set)
    color: tuple[int, int, int] = PALETTE[0]
    logged: dict[str, int] = field(default_factory=dict)  # trail entity -> points in its last logged strip


def _trail(st: _State, ent: str, point: tuple[float, float, float], color: Any = None) -> None:
    """Append ``point`` to the trail at ``ent`` and re-log it every :data:`TRAIL_EVERY` points."""
    import rerun as rr

    trail = st.trails[ent]
    trail.append(point)
    if len(trail) - st.logged.get(ent, 0) >= TRAIL_EVERY or len(trail) == 1:
        _log(st, ent, rr.LineStrips3D([trail], colors=color))
        st.logged[ent] = len(trail)


def _close_trails(st: _State, prefix: str = "", color: Any = None) -> None:
    """Log the complete trails (under ``prefix``) whose last points were not logged yet."""
    import rerun as rr

    for ent, trail in st.trails.items():
        if ent.startswith(prefix) and st.logged.get(ent) != len(trail):
            _log(st, ent, rr.LineStrips3D([trail], colors=color))
            st.logged[ent] = len(trail)


def _ent(*parts: str) -> str:
    return "/".join(p.strip("/").replace(" ", "_") for p in parts if p and p.strip("/"))


def _time(st: _State, t_ns: int, step: int) -> None:
    st.rec.set_time("sim_time", duration=t_ns / 1e9)
    st.rec.set_time("step", sequence=step)


def _log(st: _State, path: str, obj: Any, static: bool = False) -> None:
    st.entities.add(path)
    st.rec.log(path, obj, static=static)


def _pose2d_arrow(x: float, y: float, yaw: float) -> tuple[list[float], list[float]]:
    return [x, y, 0.05], [YAW_ARROW * math.cos(yaw), YAW_ARROW * math.sin(yaw), 0.0]


def _replay_topic(st: _State, reader: McapReader, topic: str, schema: str) -> None:
    import rerun as rr

    base = _ent("world", st.stage)
    step = 0
    pose_pts: list[list[float]] = []
    pose_dirs: list[list[float]] = []
    for step, (t, msg) in enumerate(reader.messages(topic)):
        _time(st, t, step)
        if schema == "foxglove.FrameTransform":
            T = fx.frame_transform_to_matrix(msg)
            ent = _ent(base, msg.child_frame_id)
            _log(st, ent, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            _trail(st, _ent(base, "trajectory", msg.child_frame_id), tuple(T[:3, 3]))
        elif schema == "foxglove.CompressedImage":
            ent = _ent(base, msg.frame_id or topic, "image")
            if ent not in st.images:
                st.images.append(ent)
            _log(st, ent, rr.EncodedImage(contents=msg.data, media_type=f"image/{msg.format or 'png'}"))
        elif schema == "foxglove.RawImage":
            ent = _ent(base, msg.frame_id or topic, "depth" if msg.encoding == "32FC1" else "raw")
            if msg.encoding == "32FC1":
                d = fx.decode_depth(msg)
                _log(st, ent, rr.DepthImage(np.where(np.isfinite(d), d, 0.0).astype(np.float32), meter=1.0))
        elif schema == "foxglove.CameraCalibration":
            K = fx.calibration_to_K(msg)
            _log(st, _ent(base, msg.frame_id or topic, "image"),
                 rr.Pinhole(image_from_camera=K, width=msg.width, height=msg.height,
                            camera_xyz=rr.ViewCoordinates.RDF), static=True)
        elif schema == "foxglove.PointCloud":
            xyz, rgb = fx.point_cloud_to_numpy(msg)
            _log(st, _ent(base, topic), rr.Points3D(xyz, colors=rgb, radii=0.01))
        elif schema == "foxglove.PoseInFrame":
            T = fx.pose_to_matrix(msg.pose)
            pose_pts.append(list(T[:3, 3]))
            pose_dirs.append(list(0.2 * T[:3, 2]))
        elif schema == "foxglove.Grid":
            cells, _origin, _res = fx.grid_to_numpy(msg)
            _log(st, _ent("maps", st.stage, topic), rr.Image(np.flipud(cells)), static=True)
        elif schema == "gsplatvnm.Scalars":
            for k, v in sorted(msg.values.items()):
                _log(st, _ent("metrics", st.stage, topic, k), rr.Scalars(float(v)))
        elif schema in ("gsplatvnm.RobotState", "gsplatvnm.RolloutStep"):
            p = msg.pose_gt
            ent = _ent(base, topic)
            # One path per episode (rollouts) or continuous segment (goal drives): they are not connected.
            part = msg.episode if schema == "gsplatvnm.RolloutStep" else msg.segment
            path_ent = _ent(ent, "path", str(part))
            if path_ent not in st.trails:
                _close_trails(st, _ent(ent, "path") + "/", st.color)
            _trail(st, path_ent, (p.x, p.y, 0.05), st.color)
            o, v = _pose2d_arrow(p.x, p.y, p.yaw)
            _log(st, _ent(ent, "robot"), rr.Arrows3D(origins=[o], vectors=[v], colors=[255, 120, 0]))
            _log(st, _ent("metrics", st.stage, topic, "v"), rr.Scalars(msg.v))
            _log(st, _ent("metrics", st.stage, topic, "w"), rr.Scalars(msg.w))
            if schema == "gsplatvnm.RolloutStep":
                if len(msg.distances):
                    _log(st, _ent("metrics", st.stage, topic, "distance"), rr.Scalars(min(msg.distances)))
                wp = np.asarray(msg.waypoints, dtype=np.float64).reshape(-1, 2)
                if len(wp):
                    c, s = math.cos(p.yaw), math.sin(p.yaw)
                    world = [(p.x + c * a - s * b, p.y + s * a + c * b, 0.05) for a, b in wp]
                    _log(st, _ent(ent, "waypoints"), rr.LineStrips3D([[(p.x, p.y, 0.05), *world]],
                                                                     colors=[0, 200, 255]))
        elif schema == "gsplatvnm.Episode":
            ent = _ent(base, topic, str(msg.index))
            o1, v1 = _pose2d_arrow(msg.start.x, msg.start.y, msg.start.yaw)
            o2, v2 = _pose2d_arrow(msg.goal.x, msg.goal.y, msg.goal.yaw)
            _log(st, ent, rr.Arrows3D(origins=[o1, o2], vectors=[v1, v2], colors=[[0, 220, 0], [220, 0, 0]],
                                      labels=[f"start {msg.index}", f"goal {msg.index}"]), static=True)
        elif schema == "gsplatvnm.Plan":
            pts = [(q.x, q.y, 0.1) for q in msg.poses]
            if pts:
                _log(st, _ent(base, topic, str(msg.episode)), rr.LineStrips3D([pts], colors=[255, 0, 255]),
                     static=True)
    if schema == "foxglove.FrameTransform":
        _close_trails(st, _ent(base, "trajectory") + "/")
    elif schema in ("gsplatvnm.RobotState", "gsplatvnm.RolloutStep"):
        _close_trails(st, _ent(base, topic, "path") + "/", st.color)
    if pose_pts:
        _log(st, _ent(base, topic), rr.Arrows3D(origins=pose_pts, vectors=pose_dirs, colors=[80, 160, 255]),
             static=True)


def _replay_sidecars(st: _State, reader: McapReader, exclude: tuple[str, ...] = ()) -> None:
    import rerun as rr

    for name, rec in sorted(reader.sidecars().items()):
        if name in exclude:
            continue
        path = reader.path.parent / rec["path"]
        if not path.is_file():
            continue
        suffix = path.suffix.lower()
        ent = _ent("world", st.stage, name)
        if suffix in (".glb", ".gltf", ".obj", ".stl"):
            _log(st, ent, rr.Asset3D(path=path), static=True)
        elif suffix == ".ply":
            head = path.read_bytes()[:4096]
            if b"f_dc_0" in head:
                _log_splat(st, ent, path)
            elif b"element face" in head:
                import open3d as o3d

                mesh = o3d.io.read_triangle_mesh(path)
                cols = np.asarray(mesh.vertex_colors)
                _log(st, ent, rr.Mesh3D(vertex_positions=np.asarray(mesh.vertices),
                                        triangle_indices=np.asarray(mesh.triangles),
                                        vertex_colors=(cols * 255).astype(np.uint8) if len(cols) else None),
                     static=True)


def _log_splat(st: _State, ent: str, path: Path, max_gaussians: int = 50_000) -> None:
    """A 3DGS PLY as ellipsoids (1 sigma, colour from the DC SH term)."""
    import rerun as rr

    from pipeline.splat.ply import read_ply  # the 3DGS PLY reader

    g = read_ply(path)
    means = g.means.detach().numpy()
    n = len(means)
    idx = np.arange(n) if n <= max_gaussians else np.linspace(0, n - 1, max_gaussians).astype(np.int64)
    scales = np.exp(g.log_scales.detach().numpy())[idx]
    q = g.quats.detach().numpy()[idx]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    rgb = np.clip(0.5 + 0.28209479177387814 * g.sh0.detach().numpy()[idx, 0, :], 0, 1)
    _log(st, ent, rr.Ellipsoids3D(centers=means[idx], half_sizes=scales, quaternions=q[:, [1, 2, 3, 0]],
                                  colors=(rgb * 255).astype(np.uint8), fill_mode=rr.components.FillMode.Solid),
         static=True)


def build_recording(artefacts: list[tuple[str, Path]], save: Path, app_id: str = "gsplatvnm",
                    exclude_topics: tuple[str, ...] = (), exclude_sidecars: tuple[str, ...] = ()) -> list[str]:
    """Log MCAP artefacts into a ``.rrd`` file with a blueprint.

    Args:
        artefacts: ``(stage name, mcap path)`` in dependency order.
        save: the ``.rrd`` to write.
        exclude_topics: topics to leave out (e.g. camera images, to keep a sweep's recording small).
        exclude_sidecars: sidecar names to leave out (e.g. a scene mesh whose ceiling hides paths seen from above).

    Returns:
        The entity paths logged (sorted).

    Raises:
        InputError: an artefact is unreadable.
    """
    import rerun as rr
    import rerun.blueprint as rrb

    rec = rr.RecordingStream(app_id)
    rec.save(str(save))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    states: list[_State] = []
    for i, (stage, path) in enumerate(artefacts):
        st = _State(rec=rec, stage=stage, color=PALETTE[i % len(PALETTE)])
        with McapReader(path) as reader:
            _replay_sidecars(st, reader, exclude_sidecars)
            for topic, schema in sorted(reader.topics.items()):
                if topic not in exclude_topics:
                    _replay_topic(st, reader, topic, schema)
        states.append(st)
    images = [e for s in states for e in s.images]
    views2d = [rrb.Spatial2DView(origin=e, name=e.split("/")[-2] if "/" in e else e) for e in images[:3]]
    right: list[Any] = []
    if views2d:
        right.append(rrb.Horizontal(*views2d))
    right.append(rrb.TimeSeriesView(origin="metrics", name="metrics"))
    if any(e.startswith("maps") for s in states for e in s.entities):
        right.append(rrb.Spatial2DView(origin="maps", name="maps"))
    blueprint = rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="world", name="3D"), rrb.Vertical(*right), column_shares=[3, 2]),
        collapse_panels=True,
    )
    rec.send_blueprint(blueprint)
    rec.flush()
    rec.disconnect()
    return sorted({e for s in states for e in s.entities})


def rerun_exe() -> str:
    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def viewer_command(rrd: Path, serve: bool = False, port: int = 9090, bind: str = "127.0.0.1") -> list[str]:
    """The ``rerun`` command line for ``rrd``: the native viewer, or (``serve``) the web viewer on ``port`` and its
    gRPC data server on ``port + 1``, both listening on ``bind`` only (Rerun's own default is 0.0.0.0)."""
    args = [rerun_exe(), str(rrd)]
    if serve:
        args += ["--serve-web", "--web-viewer-port", str(port), "--port", str(port + 1), "--bind", bind]
    return args


def is_loopback(addr: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``."""
    import ipaddress

    if addr == "localhost":
        return True
    try:
        return ipaddress.ip_address(addr).is_loopback
    except ValueError:
        return False


def open_viewer(rrd: Path, serve: bool = False, port: int = 9090, bind: str = "127.0.0.1") -> int:
    """Open the native viewer on ``rrd`` or serve it to a browser (``--serve``); blocks until it exits.

    Raises:
        UsageError: ``bind`` is not an IP address (or ``localhost``).
    """
    import ipaddress

    from pipeline.core.progress import log
    from pipeline.errors import UsageError

    if serve:
        if bind != "localhost":
            try:
                ipaddress.ip_address(bind)
            except ValueError:
                raise UsageError(f"replay --bind: {bind!r} is not an IP address") from None
        if not is_loopback(bind):
            log(f"replay: serving on {bind}:{port} and :{port + 1}, reachable from other hosts "
                "(the default 127.0.0.1 is this machine only)")
    return subprocess.call(viewer_command(rrd, serve, port, bind))
