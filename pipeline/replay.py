"""Replay MCAP artefacts as a Rerun recording a person can read, with a blueprint.

Logging is driven by the schema of each topic, so every stage's artefact replays without stage-specific code. Where
things go (entity paths):

* ``world/<stage>/mesh.ply``: a scene artefact's mesh, cut :data:`SCENE_CUT_Z` above the floor so that the paths stay
  visible from above, one colour per triangle taken from its texture (decimated past :data:`MAX_MESH_TRIANGLES`);
  other meshes (``.glb/.gltf/.obj/.stl`` as ``Asset3D``, ``.ply`` triangle meshes as ``Mesh3D``) and 3DGS PLY splats
  (``Ellipsoids3D``, cut at the same height) under ``world/<stage>/<sidecar>`` too;
* ``world/<stage>/floor_plan``: a ``foxglove.Grid`` in the ``world`` frame (the occupancy map) drawn on the floor
  where that artefact has no mesh (the sweep leaves the mesh out); every grid is also a 2D image under ``maps/``;
* ``world/episode/<i>/start`` and ``.../goal`` (``Episode``: arrows with labels), ``world/episode/<i>/<stage>/<plan
  topic>`` (``Plan``: line strips), ``.../trajectory`` (``RolloutStep``: the executed path), ``.../robot`` and
  ``.../waypoints`` (the robot and its predicted waypoints, step by step), ``.../<role>_estimate``
  (``PoseEstimate``): one subtree per episode, to toggle in the blueprint panel;
* ``world/<stage>/...``: the rest of 3D: ``FrameTransform`` (parent ``world``) -> ``Transform3D`` at
  ``world/<stage>/<child frame>`` plus a trajectory line, with that frame's ``CompressedImage``/``RawImage`` and
  ``CameraCalibration`` under it (``.../image``: images in their camera frustums); ``PointCloud`` -> ``Points3D``,
  ``PoseInFrame`` -> camera centres and viewing directions (data in the ``sfm`` frame mapped into metres by the
  artefact's ``SfmStats`` Sim(3)); ``RobotState`` -> paths per segment;
* ``images/<stage>/<topic>``: images without a camera frame: a rollout's observation and its subgoal (shown side by
  side), an episode's start and goal images, a splat's held-out renders and truths;
* ``metrics/<group>/<unit>/...``: time series, one view per unit (:func:`unit_of`: metres, ratios, counts and steps,
  speeds, dB, others) in one tab per group: ``per_episode`` (outcomes, on the ``episode`` timeline), ``per_step``
  (a rollout's steps, one series per episode, on ``step``) and ``<stage>`` (training curves);
* ``log/...``: text: per-episode outcomes, one-message summaries, and warnings (a sidecar that is missing or fails
  its check, no scene among the artefacts), which also go to stderr as one line each.

Timelines: ``episode`` (sequence: the episode index), ``step`` (the step within an episode; a training step or the
message index elsewhere) and ``sim_time`` (the artefact's log time). The blueprint opens on ``episode`` when there are
episodes, and its 3D view then shows the one episode under the cursor.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader

YAW_ARROW = 0.3
TRAIL_EVERY = 10  # a growing trail is re-logged every this many poses (and when it ends): O(n^2 / 10) points
SCENE_CUT_Z = 1.2  # m above the floor: scene meshes and splats are cut there, so that walls stay and ceilings go
MAX_MESH_TRIANGLES = 150_000  # a larger scene mesh is decimated (vertex clustering) before it is logged
LEGEND_MAX_SERIES = 8  # a plot with more series hides its legend (hover names them)
LEGEND_ROW_PX = 20.0  # a legend's row (pixels)
# One colour per artefact of a recording (paths of different methods side by side), or per episode when the
# recording holds one rollout; tab10-like.
PALETTE = [(255, 200, 0), (31, 119, 180), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
UNIT_LABELS = {"m": "distances (m)", "ratio": "ratios (SR, SPL, ...)", "count": "counts and steps",
               "mps": "speed (m/s)", "radps": "turn rate (rad/s)", "db": "PSNR (dB)", "other": "losses and others"}
GROUP_LABELS = {"per_episode": "per episode", "per_step": "per step"}
# Image topics (their last part) shown side by side in the blueprint, the first pair found wins.
IMAGE_PAIRS = (("observation", "subgoal"), ("heldout/render", "heldout/truth"), ("start_image", "goal_image"))
START, GOAL, PLAN, CAMERA_PATH = (0, 200, 0), (220, 0, 0), (255, 0, 255), (150, 150, 150)
_RATIO = {"sr", "spl", "success", "pe_sr", "vf_sr", "pe_success", "vf_success", "ssim", "confidence", "reached"}
_COUNT = {"step", "steps", "episodes", "trials", "predicted_distance", "closest_node", "subgoal", "sh_degree"}
# Per-episode fields left out of the plots (the outcome's line of text has the closest distance).
_NOT_PLOTTED = ("episode", "db_size", "storage_bytes", "sim_time_s", "min_distance_m")
_EPISODE_FRAME = re.compile(r"^episode/(\d+)(?:/(\d+))?")
_OCCUPANCY_RGB = {0: (236, 236, 230), 50: (205, 205, 198), 100: (85, 85, 92)}  # free, inflated, obstacle


def unit_of(key: str) -> str:
    """The unit class of a metric named ``key``: ``m``, ``ratio``, ``count``, ``mps``, ``radps``, ``db`` or
    ``other`` (:data:`UNIT_LABELS`).

    ``distance`` of a rollout step is NoMaD's predicted temporal distance (steps), logged as ``predicted_distance``.
    """
    k = key.lower().rsplit("/", 1)[-1]
    if k == "v" or k.endswith("_mps"):
        return "mps"
    if k == "w" or k.endswith("_radps"):
        return "radps"
    if k.endswith(("psnr", "_db")):
        return "db"
    if k in _RATIO or k.endswith(("_rate", "_ratio", "_fraction", "_sr", "ssim", "_success")):
        return "ratio"
    if k.endswith("_m"):
        return "m"
    if k in _COUNT or k.startswith(("num_", "n_")) or k.endswith(("_steps", "_count", "_episodes", "_trials")):
        return "count"
    return "other"


@dataclass
class _Series:
    """The series of one time-series view: their entities and points (where the legend can go)."""

    entities: set[str] = field(default_factory=set)
    xs: list[float] = field(default_factory=list)  # on the view's own timeline (episode or step)
    ys: list[float] = field(default_factory=list)


@dataclass
class _Recording:
    """What the whole recording has logged so far (shared by its artefacts)."""

    rec: Any
    episode_colors: bool = False
    entities: set[str] = field(default_factory=set)
    warnings: list[str] = field(default_factory=list)
    series: dict[str, _Series] = field(default_factory=dict)  # view origin -> its series
    images: list[str] = field(default_factory=list)  # 2D image entities, in logging order
    maps_2d: list[str] = field(default_factory=list)  # grids not drawn in 3D
    goals: dict[int, tuple[float, float]] = field(default_factory=dict)
    episodes: set[int] = field(default_factory=set)
    scene: bool = False  # a mesh, floor plan or splat is drawn
    frames: dict[str, NDArray[np.float64]] = field(default_factory=dict)  # frame -> 4x4 world_from_frame
    notes: list[tuple[str, str, str]] = field(default_factory=list)  # (entity, text, level) logged at the end
    stages: list[str] = field(default_factory=list)  # the artefacts' stage names, in order
    texts: int = 0
    lo: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.inf))
    hi: NDArray[np.float64] = field(default_factory=lambda: np.full(3, -np.inf))

    def extend(self, pts: Any) -> None:
        """Grow the bounds of what the 3D view shows by ``pts`` (N, 3)."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1)]
        if len(p):
            self.lo, self.hi = np.minimum(self.lo, p.min(axis=0)), np.maximum(self.hi, p.max(axis=0))


@dataclass
class _State:
    """One artefact being replayed."""

    r: _Recording
    stage: str
    color: tuple[int, int, int] = PALETTE[0]
    trails: dict[str, list[tuple[float, float, float]]] = field(default_factory=lambda: defaultdict(list))
    logged: dict[str, int] = field(default_factory=dict)  # trail entity -> points in its last logged strip
    camera_frames: set[str] = field(default_factory=set)  # frames with a FrameTransform (images in frustums)
    has_mesh: bool = False
    success_radius: float | None = None  # a rollout's (its metadata), drawn around the goals

    def episode_color(self, i: int) -> tuple[int, int, int]:
        return PALETTE[i % len(PALETTE)] if self.r.episode_colors else self.color


def _ent(*parts: str) -> str:
    return "/".join(p.strip("/").replace(" ", "_") for p in parts if p and p.strip("/"))


def _leaf(topic: str) -> str:
    """``/rollout/observation`` -> ``observation``, ``/splat/heldout/render`` -> ``heldout/render``."""
    parts = topic.strip("/").split("/")
    return "/".join(parts[1:]) if len(parts) > 1 else parts[0]


def _at(r: _Recording, t_ns: int | None = None, step: int | None = None, episode: int | None = None) -> None:
    """Set the timelines of the next rows: the given ones, and none of the others."""
    r.rec.reset_time()
    if t_ns is not None:
        r.rec.set_time("sim_time", duration=t_ns / 1e9)
    if step is not None:
        r.rec.set_time("step", sequence=step)
    if episode is not None:
        r.rec.set_time("episode", sequence=episode)
        r.episodes.add(episode)


def _log(r: _Recording, path: str, obj: Any, static: bool = False) -> None:
    r.entities.add(path)
    r.rec.log(path, obj, static=static)


def _text(r: _Recording, path: str, text: str, level: str = "INFO") -> None:
    """A line of text at ``path`` on the timelines set now."""
    import rerun as rr

    r.texts += 1
    _log(r, path, rr.TextLog(text, level=level))


def _note(r: _Recording, path: str, text: str, level: str = "INFO") -> None:
    """A line of text that belongs to no time: logged at the start of every timeline once the recording is complete
    (the text view shows no static rows)."""
    r.notes.append((path, text, level))


def _warn(r: _Recording, msg: str) -> None:
    """One warning line on stderr, and the same line in the recording's log."""
    from pipeline.core.progress import log

    log(f"replay: warning: {msg}")
    r.warnings.append(msg)
    _note(r, "log/warnings", msg, level="WARN")


def _scalar(r: _Recording, group: str, key: str, tail: str, x: float, value: float, name: str,
            color: tuple[int, int, int] | None = None) -> None:
    """Log ``value`` at ``metrics/<group>/<unit of key>/<tail>``, a series named ``name`` in its unit's view
    (``x``: where it is on the view's timeline, the episode or the step)."""
    import rerun as rr

    if not math.isfinite(value):
        return
    origin = _ent("metrics", group, unit_of(key))
    ent = _ent(origin, tail)
    s = r.series.setdefault(origin, _Series())
    if ent not in s.entities:
        s.entities.add(ent)
        _log(r, ent, rr.SeriesLines(names=[name], colors=[color] if color else None, widths=[1.5]), static=True)
    s.xs.append(x)
    s.ys.append(value)
    _log(r, ent, rr.Scalars(value))


def _trail(st: _State, ent: str, point: tuple[float, float, float], color: Any = None) -> None:
    """Append ``point`` to the trail at ``ent`` and re-log it every :data:`TRAIL_EVERY` points."""
    import rerun as rr

    trail = st.trails[ent]
    trail.append(point)
    st.r.extend([point])
    if len(trail) - st.logged.get(ent, 0) >= TRAIL_EVERY or len(trail) == 1:
        _log(st.r, ent, rr.LineStrips3D([trail], colors=color))
        st.logged[ent] = len(trail)


def _close_trail(st: _State, ent: str, color: Any = None, radius: float | None = None) -> None:
    """Log the complete trail at ``ent`` (on the timelines set now)."""
    import rerun as rr

    trail = st.trails.get(ent)
    if trail:
        _log(st.r, ent, rr.LineStrips3D([trail], colors=color, radii=radius))
        st.logged[ent] = len(trail)


def _close_trails(st: _State, prefix: str = "", color: Any = None) -> None:
    """Log the complete trails (under ``prefix``) whose last points were not logged yet."""
    for ent, trail in st.trails.items():
        if ent.startswith(prefix) and st.logged.get(ent) != len(trail):
            _close_trail(st, ent, color)


def _pose2d_arrow(x: float, y: float, yaw: float, z: float = 0.05) -> tuple[list[float], list[float]]:
    return [x, y, z], [YAW_ARROW * math.cos(yaw), YAW_ARROW * math.sin(yaw), 0.0]


def _circle(x: float, y: float, radius: float, z: float = 0.03, n: int = 48) -> list[list[float]]:
    a = np.linspace(0.0, 2 * math.pi, n + 1)
    return [[x + radius * math.cos(t), y + radius * math.sin(t), z] for t in a]


def _episode_of_frame(frame_id: str) -> tuple[int, int] | None:
    """``episode/<i>[/<k>]`` -> ``(i, k or 0)``; None for other frames."""
    m = _EPISODE_FRAME.match(frame_id)
    return (int(m.group(1)), int(m.group(2) or 0)) if m else None


def _summary(msg: Any, skip: tuple[str, ...] = ("timestamp",)) -> str:
    """The scalar fields of a message as ``name value`` pairs (numbers to 4 significant digits)."""
    parts = []
    for f, v in msg.ListFields():
        if f.name in skip or f.name.endswith(("json", "sha256")) or f.is_repeated or f.message_type:
            continue
        parts.append(f"{f.name} {v:.4g}" if isinstance(v, float) else f"{f.name} {v}")
    return ", ".join(parts)


# ------------------------------------------------------------------------------------------------- topics


def _replay_topic(st: _State, reader: McapReader, topic: str, schema: str) -> None:
    """Log every message of ``topic`` (a ``schema`` message) into the recording."""
    import rerun as rr

    r = st.r
    base = _ent("world", st.stage)
    pose_pts: list[list[float]] = []
    pose_dirs: list[list[float]] = []
    frame = ""
    per_episode: dict[int, int] = defaultdict(int)  # episode -> messages so far (the step of episode images)
    n = reader.counts.get(topic, 0)
    steps = _RolloutSteps(st) if schema == "gsplatvnm.RolloutStep" else None
    for index, (t, msg) in enumerate(reader.messages(topic)):
        _at(r, t, index)
        if schema == "foxglove.FrameTransform":
            T = fx.frame_transform_to_matrix(msg)
            _log(r, _ent(base, msg.child_frame_id), rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            _trail(st, _ent(base, "trajectory", msg.child_frame_id), tuple(T[:3, 3]), CAMERA_PATH)
        elif schema in ("foxglove.CompressedImage", "foxglove.RawImage"):
            _image(st, topic, schema, msg, t, index, per_episode)
        elif schema == "foxglove.CameraCalibration":
            frame = msg.frame_id or topic
            if frame in st.camera_frames:  # a frustum only where the camera has a pose
                _log(r, _ent(base, frame, "image"),
                     rr.Pinhole(image_from_camera=fx.calibration_to_K(msg), width=msg.width, height=msg.height,
                                camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.15), static=True)
        elif schema == "foxglove.PointCloud":
            xyz, rgb = fx.point_cloud_to_numpy(msg)
            ent = _ent(base, topic)
            _in_frame(st, ent, msg.frame_id, xyz)
            _log(r, ent, rr.Points3D(xyz, colors=rgb, radii=0.015))
        elif schema == "foxglove.PoseInFrame":
            T = fx.pose_to_matrix(msg.pose)
            pose_pts.append(list(T[:3, 3]))
            pose_dirs.append(list(0.2 * T[:3, 2]))
            frame = msg.frame_id
        elif schema == "foxglove.Grid":
            _grid(st, topic, msg)
        elif schema == "gsplatvnm.Scalars":
            if n == 1:  # a summary: one line of text, not a one-point plot
                values = ", ".join(f"{k} {v:.4g}" for k, v in sorted(msg.values.items()))
                _note(r, _ent("log", st.stage, _leaf(topic)), f"{st.stage} {topic}: {values}")
                continue
            x = int(msg.step) if msg.step or index == 0 else index
            _at(r, t, x)
            for k, v in sorted(msg.values.items()):
                _scalar(r, st.stage, k, _ent(_leaf(topic), k), x, float(v), k if _leaf(topic) in ("train", "curve")
                        else f"{_leaf(topic)} {k}")
        elif schema == "gsplatvnm.RobotState":
            p = msg.pose_gt
            ent = _ent(base, topic)
            path_ent = _ent(ent, "path", str(msg.segment))  # one path per continuous segment (goal drives)
            if path_ent not in st.trails:
                _close_trails(st, _ent(ent, "path") + "/", st.color)
            _trail(st, path_ent, (p.x, p.y, 0.05), st.color)
            o, v = _pose2d_arrow(p.x, p.y, p.yaw)
            _log(r, _ent(ent, "robot"), rr.Arrows3D(origins=[o], vectors=[v], colors=[255, 120, 0]))
            _scalar(r, st.stage, "v", _ent(_leaf(topic), "v"), index, msg.v, "v (m/s)")
            _scalar(r, st.stage, "w", _ent(_leaf(topic), "w"), index, msg.w, "w (rad/s)")
        elif schema == "gsplatvnm.RolloutStep" and steps is not None:
            steps.add(t, msg)
        elif schema == "gsplatvnm.Episode":
            _episode(st, t, msg)
        elif schema == "gsplatvnm.Plan":
            _plan(st, reader, topic, t, msg)
        elif schema == "gsplatvnm.PoseEstimate":
            _estimate(st, topic, t, msg)
        elif schema in ("gsplatvnm.RolloutOutcome", "gsplatvnm.EvaluationRow"):
            _outcome(st, t, msg)
        elif schema in ("gsplatvnm.SceneInfo", "gsplatvnm.SfmStats", "gsplatvnm.SplatInfo") and index == 0:
            _note(r, _ent("log", st.stage, _leaf(topic)), f"{st.stage} {topic}: {_summary(msg)}")
    if steps is not None:
        steps.close()
    if schema == "foxglove.FrameTransform":
        _close_trails(st, _ent(base, "trajectory") + "/", CAMERA_PATH)
    elif schema == "gsplatvnm.RobotState":
        _close_trails(st, _ent(base, topic, "path") + "/", st.color)
    if pose_pts:
        ent = _ent(base, topic)
        _in_frame(st, ent, frame, pose_pts)
        _log(r, ent, rr.Arrows3D(origins=pose_pts, vectors=pose_dirs, colors=[80, 160, 255]), static=True)


def _in_frame(st: _State, ent: str, frame: str, pts: Any) -> None:
    """Map ``ent`` from ``frame`` into the world (a static ``Transform3D``) where that frame's pose is known; grow the
    view's bounds by ``pts`` in world coordinates."""
    import rerun as rr

    T = st.r.frames.get(frame)
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    if T is not None:
        _log(st.r, ent, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        p = p @ T[:3, :3].T + T[:3, 3]
    st.r.extend(p)


def _to_world(r: _Recording, frame: str, x: float, y: float, yaw: float = 0.0) -> tuple[float, float, float]:
    """A planar pose in ``frame`` (``splat``: a plan or a pose estimate of the splat's methods) in the world."""
    T = r.frames.get(frame)
    if T is None:
        return x, y, yaw
    p = T[:3, :3] @ np.array([x, y, 0.0]) + T[:3, 3]
    d = T[:3, :3] @ np.array([math.cos(yaw), math.sin(yaw), 0.0])
    return float(p[0]), float(p[1]), math.atan2(d[1], d[0])


def _image(st: _State, topic: str, schema: str, msg: Any, t: int, index: int, per_episode: dict[int, int]) -> None:
    """An image in its camera frustum (a frame with a pose) or in ``images/`` on its episode's timelines."""
    import rerun as rr

    r = st.r
    frame = msg.frame_id or ""
    depth = schema == "foxglove.RawImage"
    if depth and msg.encoding != "32FC1":
        return
    if frame in st.camera_frames:
        ent = _ent("world", st.stage, frame, "depth" if depth else "image")
    else:
        ent = _ent("images", st.stage, _leaf(topic))
        ep = _episode_of_frame(frame)
        if ep is not None:
            i, k = ep
            _at(r, t, k or per_episode[i], i)
            per_episode[i] += 1
    if depth:
        d = fx.decode_depth(msg)
        _log(r, ent, rr.DepthImage(np.where(np.isfinite(d), d, 0.0).astype(np.float32), meter=1.0))
        return
    if ent not in r.images:
        r.images.append(ent)
    _log(r, ent, rr.EncodedImage(contents=msg.data, media_type=f"image/{msg.format or 'png'}"))


def _grid(st: _State, topic: str, msg: Any) -> None:
    """A grid as a 2D image under ``maps/``, and (``world`` frame, no mesh of this artefact) on the floor in 3D."""
    import rerun as rr

    cells, origin, res = fx.grid_to_numpy(msg)
    ent2d = _ent("maps", st.stage, topic)
    _log(st.r, ent2d, rr.Image(np.flipud(cells)), static=True)
    if msg.frame_id != "world" or st.has_mesh:
        st.r.maps_2d.append(ent2d)
        return
    rgb = np.full((*cells.shape, 3), 160, dtype=np.uint8)
    for value, colour in _OCCUPANCY_RGB.items():
        rgb[cells == value] = colour
    rows, cols = cells.shape
    x0, y0 = origin
    x1, y1 = x0 + cols * res, y0 + rows * res
    z = -0.01
    verts = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    _log(st.r, _ent("world", st.stage, "floor_plan"),
         rr.Mesh3D(vertex_positions=verts, triangle_indices=[[0, 1, 2], [0, 2, 3]],
                   vertex_normals=[[0, 0, 1]] * 4, vertex_texcoords=[[0, 0], [1, 0], [1, 1], [0, 1]],
                   albedo_texture=rgb), static=True)
    st.r.extend(verts)
    st.r.scene = True


def _episode(st: _State, t: int, msg: Any) -> None:
    """Start and goal arrows (labelled) of an episode, at its start on every timeline; unknown (NaN) poses are
    not drawn."""
    import rerun as rr

    r = st.r
    i = int(msg.index)
    _at(r, t, 0, i)
    if math.isfinite(msg.goal.x) and math.isfinite(msg.goal.y):
        r.goals[i] = (msg.goal.x, msg.goal.y)
    for role, pose, colour in (("start", msg.start, START), ("goal", msg.goal, GOAL)):
        if not (math.isfinite(pose.x) and math.isfinite(pose.y)):
            continue  # unknown (a real robot's log: the episode is its two images)
        o, v = _pose2d_arrow(pose.x, pose.y, pose.yaw, 0.08)
        _log(r, _ent("world", "episode", str(i), role),
             rr.Arrows3D(origins=[o], vectors=[v], colors=[colour], radii=0.025, labels=[f"{role} {i}"],
                         show_labels=True))
        r.extend([o])


def _plan(st: _State, reader: McapReader, topic: str, t: int, msg: Any) -> None:
    """A plan as a line strip under its episode (``/targets/plan`` is left out where ``/targets/plan_world`` is)."""
    import rerun as rr

    if topic.endswith("/plan") and f"{topic}_world" in reader.topics:
        return  # the same plan in the method's own frame
    frame = "splat" if topic == "/plan/paths" else "world"  # the plan stage plans in the splat
    driven = topic == "/evaluate/trajectory"  # an evaluated cell's driven path: the method's colour
    pts = [(*_to_world(st.r, frame, q.x, q.y)[:2], 0.05 if driven else 0.1) for q in msg.poses]
    if not pts:
        return
    i = int(msg.episode)
    _at(st.r, t, 0, i)
    root = _ent("world", "episode", str(i), st.stage)
    _log(st.r, _ent(root, _leaf(topic).replace("/", "_")),
         rr.LineStrips3D([pts], colors=[st.color if driven else PLAN], radii=0.025 if driven else 0.015))
    if driven and i in st.r.goals and st.success_radius:
        _log(st.r, _ent(root, "success_radius"),
             rr.LineStrips3D([_circle(*st.r.goals[i], st.success_radius)], colors=[GOAL], radii=0.01))
    st.r.extend(pts)


def _estimate(st: _State, topic: str, t: int, msg: Any) -> None:
    """Where a method believes an episode's start or goal is (a labelled arrow), and its error per episode."""
    import rerun as rr

    i = int(msg.episode)
    _at(st.r, t, 0, i)
    o, v = _pose2d_arrow(*_to_world(st.r, "splat", msg.estimate.x, msg.estimate.y, msg.estimate.yaw), 0.12)
    colour = START if msg.role == "start" else GOAL
    _log(st.r, _ent("world", "episode", str(i), st.stage, f"{msg.role}_estimate"),
         rr.Arrows3D(origins=[o], vectors=[v], colors=[tuple(c // 2 + 60 for c in colour)], radii=0.02,
                     labels=[f"{msg.role} {i} ({st.stage}: {msg.position_error_m:.2f} m)"], show_labels=False))
    _at(st.r, episode=i)
    _scalar(st.r, "per_episode", "position_error_m", _ent(st.stage, _leaf(topic), msg.role, "position_error_m"), i,
            msg.position_error_m, f"{st.stage} {msg.role} position error")


def _outcome(st: _State, t: int, msg: Any) -> None:
    """An episode's outcome (``RolloutOutcome``/``EvaluationRow``): a line of text and per-episode metrics."""
    r = st.r
    i = int(msg.episode)
    _at(r, t, int(msg.steps), i)
    verdict = "success" if msg.success else "failure"
    _text(r, _ent("log", st.stage, "outcome"),
          f"{st.stage} episode {i}: {verdict} after {msg.steps} steps, path {msg.path_length_m:.2f} m, "
          f"SPL {msg.spl:.2f}, final distance {msg.final_distance_m:.2f} m (closest "
          f"{getattr(msg, 'min_distance_m', math.nan):.2f} m): {msg.reason}",
          level="INFO" if msg.success else "WARN")
    _at(r, episode=i)
    for f in msg.DESCRIPTOR.fields:  # every field: a proto3 default (success false, SPL 0) is a value too
        v = getattr(msg, f.name)
        if isinstance(v, (bool, int, float)) and f.name not in _NOT_PLOTTED:
            label = f.name.removesuffix("_m").replace("_", " ")
            _scalar(r, "per_episode", f.name, _ent(st.stage, f.name), i, float(v),
                    label if r.episode_colors else f"{st.stage} {label}")


class _RolloutSteps:
    """A rollout's steps: per episode a growing trajectory (complete at its end, on the ``episode`` timeline too),
    the robot, its predicted waypoints, and per-step series (speeds, predicted distance, distance to the goal)."""

    def __init__(self, st: _State) -> None:
        self.st = st
        self.episode: int | None = None
        self.last: tuple[int, int] = (0, 0)

    def _root(self, i: int) -> str:
        return _ent("world", "episode", str(i), self.st.stage)

    def add(self, t: int, msg: Any) -> None:
        import rerun as rr

        st, r = self.st, self.st.r
        i = int(msg.episode)
        if self.episode is not None and i != self.episode:
            self.close()
        self.episode = i
        self.last = (t, int(msg.step))
        _at(r, t, int(msg.step))
        colour = st.episode_color(i)
        root = self._root(i)
        p = msg.pose_gt
        _trail(st, _ent(root, "trajectory"), (p.x, p.y, 0.05), colour)
        o, v = _pose2d_arrow(p.x, p.y, p.yaw)
        _log(r, _ent(root, "robot"), rr.Arrows3D(origins=[o], vectors=[v], colors=[255, 120, 0], radii=0.02))
        wp = np.asarray(msg.waypoints, dtype=np.float64).reshape(-1, 2)
        if len(wp):
            c, s = math.cos(p.yaw), math.sin(p.yaw)
            world = [(p.x + c * a - s * b, p.y + s * a + c * b, 0.06) for a, b in wp]
            _log(r, _ent(root, "waypoints"), rr.LineStrips3D([[(p.x, p.y, 0.06), *world]], colors=[0, 200, 255]))
        tail = _ent(st.stage, "{key}", str(i))
        name = f"{st.stage} ep {i}" if not r.episode_colors else f"ep {i}"
        k = int(msg.step)
        _scalar(r, "per_step", "v", tail.format(key="v"), k, msg.v, f"v {name}", colour)
        _scalar(r, "per_step", "w", tail.format(key="w"), k, msg.w, f"w {name}", colour)
        if len(msg.distances):
            _scalar(r, "per_step", "predicted_distance", tail.format(key="predicted_distance"), k,
                    float(min(msg.distances)), f"predicted distance {name}", colour)
        if i in r.goals:
            gx, gy = r.goals[i]
            _scalar(r, "per_step", "goal_distance_m", tail.format(key="goal_distance_m"), k,
                    math.hypot(p.x - gx, p.y - gy), f"distance to goal {name}", colour)

    def close(self) -> None:
        """The episode's complete trajectory, on all three timelines (the ``episode`` one included)."""
        if self.episode is None:
            return
        t, step = self.last
        _at(self.st.r, t, step, self.episode)
        st, i = self.st, self.episode
        _close_trail(st, _ent(self._root(i), "trajectory"), st.episode_color(i), radius=0.03)
        if i in st.r.goals and st.success_radius:
            import rerun as rr

            _log(st.r, _ent(self._root(i), "success_radius"),
                 rr.LineStrips3D([_circle(*st.r.goals[i], st.success_radius)], colors=[GOAL], radii=0.01))
        self.episode = None


# ------------------------------------------------------------------------------------------------ sidecars


def _replay_sidecars(st: _State, reader: McapReader, exclude: tuple[str, ...] = ()) -> None:
    """Log the meshes and splats among ``reader``'s sidecars; one warning for each that is missing or fails its
    check (its sha256, or a reader), and the recording goes on without it."""
    import rerun as rr

    from pipeline.errors import InputError

    sidecars = reader.sidecars()
    for name, rec in sorted(sidecars.items()):
        suffix = Path(rec["path"]).suffix.lower()
        if name in exclude or suffix not in (".glb", ".gltf", ".obj", ".stl", ".ply"):
            continue
        try:
            path = reader.sidecar(name)
        except InputError as e:
            _warn(st.r, f"{e}: the recording goes on without it")
            continue
        ent = _ent("world", st.stage, name)
        try:
            if suffix in (".glb", ".gltf", ".obj", ".stl"):
                _log(st.r, ent, rr.Asset3D(path=path), static=True)
                st.r.scene = True
                continue
            head = path.read_bytes()[:4096]
            if b"f_dc_0" in head:
                _log_splat(st, ent, path)
            elif b"element face" in head:
                _log_mesh(st, reader, ent, path, name)
        except (ValueError, OSError) as e:  # a reader's refusal (SceneFileError, InputError are ValueErrors)
            _warn(st.r, f"{reader.path}: sidecar '{name}' is unreadable ({e}): the recording goes on without it")


def _log_mesh(st: _State, reader: McapReader, ent: str, path: Path, name: str) -> None:
    """A triangle mesh: a scene artefact's (``scene.json`` beside it) through the scene reader, cut below the
    ceiling and coloured from its texture; any other PLY through open3d."""
    import rerun as rr

    from pipeline.errors import InputError

    if name == "mesh.ply" and "scene.json" in reader.sidecars():
        from pipeline.sim.scenes import Scene

        try:
            for other in ("scene.json", "texture.png"):
                reader.sidecar(other)
            scene = Scene.load(path.parent)
            tri, cols = _scene_triangles(scene)
        except (InputError, ValueError) as e:
            _warn(st.r, f"{e}: the scene mesh is drawn without its texture")
            tri, cols = _ply_triangles(path)
    else:
        tri, cols = _ply_triangles(path)
    tri, cols = _cut_below(tri, cols, SCENE_CUT_Z)
    if not len(tri):
        return
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    verts = tri.reshape(-1, 3).astype(np.float32)
    _log(st.r, ent, rr.Mesh3D(vertex_positions=verts, vertex_normals=np.repeat(nrm, 3, axis=0).astype(np.float32),
                              vertex_colors=np.repeat(cols, 3, axis=0),
                              triangle_indices=np.arange(len(verts), dtype=np.uint32).reshape(-1, 3)),
         static=True)
    st.r.extend(verts)
    st.r.scene = st.has_mesh = True


def _ply_triangles(path: Path) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """(T, 3, 3) triangles and (T, 3) colours of a PLY mesh (vertex colours, or grey)."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(path)
    V, T = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)
    vc = np.asarray(mesh.vertex_colors)
    cols = (vc[T].mean(axis=1) * 255) if len(vc) else np.full((len(T), 3), 170.0)
    return _decimate(V, T, cols)


def _scene_triangles(scene: Any) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """(T, 3, 3) triangles of a :class:`~pipeline.sim.scenes.Scene` and their (T, 3) colours: the mean of the texture
    over each triangle's texel box (its chart's mean where textures wrap), else its vertex colours, else grey."""
    V = np.asarray(scene.vertices, dtype=np.float64)
    T = np.asarray(scene.triangles, dtype=np.int64)
    cols = (np.asarray(scene.vertex_colors, dtype=np.float64)[T].mean(axis=1) if scene.vertex_colors is not None
            else np.full((len(T), 3), 170.0))
    tex = np.asarray(scene.tri_chart) >= 0
    if tex.any() and scene.atlas.size:
        s = max(1, math.ceil(max(scene.atlas.shape[:2]) / 1024))  # at most 1024 texels a side
        a = np.asarray(scene.atlas[::s, ::s], dtype=np.float64)
        H, W = a.shape[:2]
        sat = np.zeros((H + 1, W + 1, 3))
        sat[1:, 1:] = a.cumsum(axis=0).cumsum(axis=1)
        chart = np.asarray(scene.charts, dtype=np.float64)[np.asarray(scene.tri_chart)[tex]] / s
        cx0, cy0, cx1, cy1 = chart[:, 0], chart[:, 1], chart[:, 0] + chart[:, 2], chart[:, 1] + chart[:, 3]
        uv = np.asarray(scene.tri_uv, dtype=np.float64)[tex]
        if scene.wrap:
            x0, x1, y0, y1 = cx0, cx1, cy0, cy1
        else:
            x, y = uv[..., 0] * W, (1.0 - uv[..., 1]) * H  # v up
            x0, x1 = np.clip(x.min(axis=1), cx0, cx1), np.clip(x.max(axis=1), cx0, cx1)
            y0, y1 = np.clip(y.min(axis=1), cy0, cy1), np.clip(y.max(axis=1), cy0, cy1)
        ix0 = np.clip(np.floor(x0), 0, W - 1).astype(np.int64)
        iy0 = np.clip(np.floor(y0), 0, H - 1).astype(np.int64)
        ix1 = np.clip(np.maximum(np.ceil(x1), ix0 + 1), 1, W).astype(np.int64)
        iy1 = np.clip(np.maximum(np.ceil(y1), iy0 + 1), 1, H).astype(np.int64)
        box = sat[iy1, ix1] - sat[iy0, ix1] - sat[iy1, ix0] + sat[iy0, ix0]
        cols[tex] = box / ((ix1 - ix0) * (iy1 - iy0))[:, None]
    return _decimate(V, T, cols)


def _decimate(V: NDArray[np.float64], T: NDArray[np.int64],
              cols: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """Triangles (T, 3, 3) and colours (T, 3) uint8, decimated by vertex clustering past
    :data:`MAX_MESH_TRIANGLES`."""
    if len(T) > MAX_MESH_TRIANGLES:
        import open3d as o3d

        acc = np.zeros((len(V), 3))
        cnt = np.zeros(len(V))
        for k in range(3):
            np.add.at(acc, T[:, k], cols)
            np.add.at(cnt, T[:, k], 1.0)
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(T.astype(np.int32)))
        mesh.vertex_colors = o3d.utility.Vector3dVector(acc / np.maximum(cnt, 1)[:, None] / 255.0)
        extent = float(np.max(V.max(axis=0) - V.min(axis=0)))
        voxel = extent / 400.0
        while len(mesh.triangles) > MAX_MESH_TRIANGLES:
            mesh = mesh.simplify_vertex_clustering(voxel_size=voxel)
            voxel *= 1.5
        V, T = np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int64)
        cols = np.asarray(mesh.vertex_colors)[T].mean(axis=1) * 255.0
    return V[T], np.clip(cols, 0, 255).astype(np.uint8)


def _cut_below(tri: NDArray[np.float64], cols: NDArray[np.uint8],
               z: float) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """The parts of triangles ``tri`` (T, 3, 3) at or below height ``z`` (a triangle that crosses it is clipped into
    one or two, keeping its winding and colour)."""
    above = tri[..., 2] > z + 1e-6
    k = above.sum(axis=1)
    out, oc = [tri[k == 0]], [cols[k == 0]]

    def cross(p: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
        return p + ((z - p[:, 2]) / (q[:, 2] - p[:, 2]))[:, None] * (q - p)

    for kk in (1, 2):
        sel = k == kk
        if not sel.any():
            continue
        alone = np.argmax(above[sel], axis=1) if kk == 1 else np.argmin(above[sel], axis=1)
        idx = (alone[:, None] + np.arange(3)) % 3
        p0, p1, p2 = (np.take_along_axis(tri[sel], idx[..., None], axis=1)[:, j] for j in range(3))
        if kk == 2:  # p0 below, p1 and p2 above
            out.append(np.stack([p0, cross(p0, p1), cross(p0, p2)], axis=1))
            oc.append(cols[sel])
        else:  # p0 above: the quad q1 p1 p2 q2
            q1, q2 = cross(p0, p1), cross(p0, p2)
            out += [np.stack([q1, p1, p2], axis=1), np.stack([q1, p2, q2], axis=1)]
            oc += [cols[sel], cols[sel]]
    return np.concatenate(out), np.concatenate(oc)


def _log_splat(st: _State, ent: str, path: Path, max_gaussians: int = 50_000) -> None:
    """A 3DGS PLY as ellipsoids (1 sigma, colour from the DC SH term) in the world (the ``splat`` frame's pose);
    those above :data:`SCENE_CUT_Z`, faint (opacity < 0.2) or large (> 0.25 m) are left out."""
    import rerun as rr

    from pipeline.splat.ply import read_ply  # the 3DGS PLY reader

    g = read_ply(path)
    means = g.means.detach().numpy()
    T = st.r.frames.get("splat", np.eye(4))
    world = means @ T[:3, :3].T + T[:3, 3]
    scale = abs(np.linalg.det(T[:3, :3])) ** (1 / 3)
    sizes = np.exp(g.log_scales.detach().numpy())
    opacity = 1.0 / (1.0 + np.exp(-g.opacity_logits.detach().numpy()))
    keep = np.flatnonzero((world[:, 2] <= SCENE_CUT_Z) & (opacity >= 0.2) & (sizes.max(axis=1) * scale <= 0.25))
    idx = keep if len(keep) <= max_gaussians else keep[np.linspace(0, len(keep) - 1, max_gaussians).astype(np.int64)]
    scales = sizes[idx]
    q = g.quats.detach().numpy()[idx]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    rgb = np.clip(0.5 + 0.28209479177387814 * g.sh0.detach().numpy()[idx, 0, :], 0, 1)
    _log(st.r, ent, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
    _log(st.r, ent, rr.Ellipsoids3D(centers=means[idx], half_sizes=scales, quaternions=q[:, [1, 2, 3, 0]],
                                    colors=(rgb * 255).astype(np.uint8), fill_mode=rr.components.FillMode.Solid),
         static=True)
    st.r.extend(world[idx])
    st.r.scene = True


# ----------------------------------------------------------------------------------------------- blueprint


def _time_series(r: _Recording, origin: str, plot_px: float) -> Any:
    """A time-series view of one unit whose legend does not cover the data: of the four corners (the top ones for
    distances, counts and ratios), the legend goes where the y range needs the least room added above (top corners)
    or below (bottom corners) the data on that half of the plot; past :data:`LEGEND_MAX_SERIES` series it is
    hidden (hovering names a series). ``plot_px``: an estimate of the plot's height in pixels."""
    import rerun.blueprint as rrb

    s = r.series[origin]
    unit = origin.rsplit("/", 1)[-1]
    n = len(s.entities)
    xs, ys = np.asarray(s.xs, dtype=np.float64), np.asarray(s.ys, dtype=np.float64)
    lo, hi = float(ys.min()), float(ys.max())
    if unit == "ratio":
        lo, hi = min(lo, 0.0), max(hi, 1.0)
    elif unit in ("m", "count") and lo >= 0:
        lo = 0.0
    span = hi - lo if hi > lo else max(abs(hi), 1.0)
    y0, y1 = lo - 0.04 * span, hi + 0.06 * span
    if n > LEGEND_MAX_SERIES:
        return rrb.TimeSeriesView(origin=origin, name=UNIT_LABELS[unit], plot_legend=rrb.PlotLegend(visible=False),
                                  axis_y=rrb.ScalarAxis(range=(y0, y1)))
    f = min(0.75, (n * LEGEND_ROW_PX + 10) / max(60.0, plot_px))  # the legend's share of the plot's height
    x_lo, x_hi = float(xs.min()), float(xs.max())
    half = 0.5 * (x_hi - x_lo)
    right, left = xs >= x_hi - half, xs <= x_lo + half
    C = rrb.Corner2D
    options = []
    corners = [(C.RightTop, right, True), (C.LeftTop, left, True)]
    if unit not in ("m", "count", "ratio"):  # a distance, count or ratio axis does not go below zero
        corners += [(C.RightBottom, right, False), (C.LeftBottom, left, False)]
    for corner, side, top in corners:
        if top:  # the highest point under the legend stays below it
            under = float(ys[side].max()) if side.any() else lo
            rng = (y0, max(y1, y0 + (under - y0) / (1.0 - f) + 0.03 * span))
        else:  # the lowest point over the legend stays above it
            over = float(ys[side].min()) if side.any() else hi
            rng = (min(y0, y1 - (y1 - over) / (1.0 - f) - 0.03 * span), y1)
        options.append((rng[1] - rng[0], corner, rng))
    _, corner, rng = min(options, key=lambda o: o[0])
    return rrb.TimeSeriesView(origin=origin, name=UNIT_LABELS[unit], plot_legend=rrb.PlotLegend(corner=corner),
                              axis_y=rrb.ScalarAxis(range=rng))


def _blueprint(r: _Recording) -> Any:
    import rerun.blueprint as rrb

    views3d: dict[str, Any] = {"origin": "world", "name": "scene, plans and paths"}
    if r.episodes:  # on the `episode` timeline: the episode under the cursor only
        here = rrb.TimeRangeBoundary.cursor_relative(seq=0)
        views3d["time_ranges"] = [rrb.VisibleTimeRange("episode", start=here, end=here)]
    if r.scene:
        views3d["line_grid"] = rrb.LineGrid3D(visible=False)
    if np.isfinite(r.lo).all():
        c = (r.lo + r.hi) / 2
        d = float(max(r.hi[0] - r.lo[0], r.hi[1] - r.lo[1], 2.0))
        views3d["eye_controls"] = rrb.EyeControls3D(position=(c[0] - 0.05 * d, c[1] - 0.75 * d, 1.05 * d),
                                                     look_target=(c[0], c[1], 0.0), eye_up=(0.0, 0.0, 1.0))
    right: list[Any] = []
    shares: list[float] = []
    images = _image_views(r)
    if images:
        right.append(rrb.Horizontal(*images))
        shares.append(1.0)
    tabs: list[Any] = []
    # The tabs' share of a 1000 px window's ~800 px of views, less the tab bar; each plot less its title and axis.
    tabs_px = 800.0 * 2.6 / (2.6 + (1.0 if images else 0.0) + (0.6 if r.texts or r.notes else 0.0)) - 30.0
    # Episodes first, then each stage's own series, the target's (the last artefact) first.
    order = [*GROUP_LABELS, *reversed(r.stages)]
    groups = sorted({o.split("/")[1] for o in r.series}, key=lambda g: order.index(g) if g in order else len(order))
    for g in groups:
        origins = sorted((o for o in r.series if o.split("/")[1] == g),
                         key=lambda o: list(UNIT_LABELS).index(o.rsplit("/", 1)[-1]))
        plot_px = tabs_px / len(origins) - 35.0
        tabs.append(rrb.Vertical(*[_time_series(r, o, plot_px) for o in origins], name=GROUP_LABELS.get(g, g)))
    if r.maps_2d:
        tabs.append(rrb.Spatial2DView(origin="maps", contents=r.maps_2d, name="maps"))
    if tabs:
        right.append(rrb.Tabs(*tabs, active_tab=0))
        shares.append(2.6)
    if r.texts or r.notes:
        right.append(rrb.TextLogView(origin="log", name="outcomes and warnings"))
        shares.append(0.6)
    layout: Any = rrb.Spatial3DView(**views3d)
    if right:
        layout = rrb.Horizontal(layout, rrb.Vertical(*right, row_shares=shares), column_shares=[3, 2])
    timeline = "episode" if r.episodes else "step" if any(o.split("/")[1] != "per_step" for o in r.series) \
        else "sim_time"
    return rrb.Blueprint(layout, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline=timeline))


def _image_views(r: _Recording) -> list[Any]:
    """Two 2D views side by side: the first pair of :data:`IMAGE_PAIRS` logged (a rollout's observation and its
    subgoal), else the first two images."""
    import rerun.blueprint as rrb

    for a, b in IMAGE_PAIRS:
        left = [e for e in r.images if e.endswith("/" + a)]
        right = [e for e in r.images if e.endswith("/" + b)]
        if left and right:
            return [rrb.Spatial2DView(origin=left[-1], name=f"{a.replace('_', ' ')} ({left[-1].split('/')[1]})"),
                    rrb.Spatial2DView(origin=right[-1], name=f"{b.replace('_', ' ')} ({right[-1].split('/')[1]})")]
    return [rrb.Spatial2DView(origin=e, name="/".join(e.split("/")[1:3]) if e.startswith("world/") else
                              "/".join(e.split("/")[1:])) for e in r.images[:2]]


# ----------------------------------------------------------------------------------------------- recording


def _prepare(st: _State, reader: McapReader) -> None:
    """What a topic needs from the rest of its artefact: camera frames with a pose, a rollout's success radius, and
    where the ``sfm`` and ``splat`` frames are in the world: the SfM's Sim(3) fitted to the truth where it has one
    (evaluation data, used here only to draw them over the scene), else its metric Sim(3) from odometry."""
    from pipeline.io.schemas import pb

    try:
        st.success_radius = float(reader.metadata().get("gsplatvnm.rollout", {})["success_radius_m"])
    except (KeyError, ValueError):
        pass
    if "/evaluate/summary" in reader.topics:  # an evaluated cell
        radius = reader.first("/evaluate/summary", pb.Scalars).values.get("success_radius_m")
        if radius is not None and math.isfinite(radius):
            st.success_radius = float(radius)
    for topic, schema in reader.topics.items():
        if schema == "foxglove.FrameTransform":
            for _, msg in reader.messages(topic):
                if msg.parent_frame_id in ("world", ""):
                    st.camera_frames.add(msg.child_frame_id)
                break
        elif schema == "gsplatvnm.SfmStats":
            stats = reader.read_all(topic, pb.SfmStats)
            if stats and len(stats[0].sim3_rowmajor_3x4) == 12 and stats[0].scale > 0:
                metric = np.eye(4)  # metric_from_sfm (odometry)
                metric[:3, :4] = np.asarray(stats[0].sim3_rowmajor_3x4, dtype=np.float64).reshape(3, 4)
                gt = np.eye(4)  # world_from_sfm (fitted to the truth, where there is one)
                if len(stats[0].gt_sim3_rowmajor_3x4) == 12:
                    gt[:3, :4] = np.asarray(stats[0].gt_sim3_rowmajor_3x4, dtype=np.float64).reshape(3, 4)
                if abs(np.linalg.det(gt[:3, :3])) > 1e-12:
                    st.r.frames["sfm"] = gt
                    st.r.frames["splat"] = gt @ np.linalg.inv(metric)
                else:  # no truth: the metric (odometry) frame is the world
                    st.r.frames["sfm"] = metric


def build_recording(artefacts: list[tuple[str, Path]], save: Path, app_id: str = "gsplatvnm",
                    exclude_topics: tuple[str, ...] = (), exclude_sidecars: tuple[str, ...] = ()) -> list[str]:
    """Log MCAP artefacts into a ``.rrd`` file with a blueprint (the layout the viewer opens in).

    Args:
        artefacts: ``(stage name, mcap path)`` in dependency order.
        save: the ``.rrd`` to write.
        exclude_topics: topics to leave out (e.g. camera images, to keep a sweep's recording small).
        exclude_sidecars: sidecar names to leave out (e.g. a scene mesh: the occupancy grid is drawn instead).

    Returns:
        The entity paths logged (sorted).

    Raises:
        InputError: an artefact is unreadable. A sidecar that is missing or fails its check is one warning line
            (stderr and the recording's log) and the recording goes on without it.
    """
    import rerun as rr

    rec = rr.RecordingStream(app_id)
    rec.save(str(save))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    readers = [McapReader(path) for _, path in artefacts]
    try:
        rollouts = sum(any(s in ("gsplatvnm.RolloutStep", "gsplatvnm.EvaluationRow") for s in rd.topics.values())
                       for rd in readers)  # several: one colour per artefact (method), not per episode
        r = _Recording(rec=rec, episode_colors=rollouts <= 1)
        for i, ((stage, _path), reader) in enumerate(zip(artefacts, readers, strict=True)):
            st = _State(r=r, stage=stage, color=PALETTE[i % len(PALETTE)])
            r.stages.append(stage)
            _prepare(st, reader)
            _at(r)
            _replay_sidecars(st, reader, exclude_sidecars)
            for topic, schema in sorted(reader.topics.items()):
                if topic not in exclude_topics:
                    _replay_topic(st, reader, topic, schema)
    finally:
        for reader in readers:
            reader.close()
    if not r.scene:
        _warn(r, "no scene among the artefacts (a scene artefact, or a splat): the paths are drawn without a floor "
                 "plan or mesh under them")
    for path, text, level in r.notes:
        _at(r, 0, 0, 0 if r.episodes else None)
        _text(r, path, text, level)
    rec.send_blueprint(_blueprint(r))
    rec.flush()
    rec.disconnect()
    return sorted(r.entities)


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
