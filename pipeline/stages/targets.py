"""``targets``: the point-of-view image sequences the VNM follows, one per episode, ending with the goal image.

Methods:

* ``gsplatvnm``: images rendered in the splat along the ``plan`` stage's path (the paper's method);
* ``itg``: NoMaD w/ ITG: DB images along a Dijkstra path in an image topological graph whose edges are the
  VNM's predicted distances below a threshold; start/goal nodes are the DB images with the smallest distance;
* ``no-itg``: NoMaD w/o ITG: the exploration sequence between those start and goal nodes (forward or reverse);
* ``oracle``: images rendered by the simulator along the ground-truth shortest path (an upper bound that
  separates VNM tracking from localisation and planning);
* ``splat-oracle``: images rendered by the splat at those same ground-truth poses (mapped into the splat's
  frame by the SfM alignment): rendering is measured apart from localisation and planning;
* ``gsplatvnm-replan``: the gsplatvnm targets; its rollouts re-localise, re-plan and re-render them when the
  robot is stuck (:mod:`pipeline.nav.replan`, the paper's future work), so ``gsplatvnm`` stays the paper's.

Every method also writes ``/targets/localization`` (where it believes start and goal are, scored against the
truth for PE-SR): the pose search for gsplatvnm, the chosen DB nodes' poses for the ITG baselines; and
``/targets/plan_world``, the target poses in the simulator's world frame (for gsplatvnm mapped from the splat's
frame by the SfM alignment to the truth, an evaluation-only input), whose last pose is the final target node that
VF-SR measures.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from pipeline.config import FIXED, check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, timestamp
from pipeline.io.schemas import pb
from pipeline.stages.common import GRID_RESOLUTION, ROBOT_RADIUS, CameraFields, load_scene, scene_grid

if TYPE_CHECKING:
    from pipeline.baselines.itg import ItgConfig

TARGET_TOPICS = {"/targets/plan": "gsplatvnm.Plan", "/targets/plan_world": "gsplatvnm.Plan",
                 "/targets/images": "foxglove.CompressedImage", "/targets/localization": "gsplatvnm.PoseEstimate",
                 "/targets/path": "foxglove.PosesInFrame", "/targets/scene": "foxglove.SceneUpdate"}
METHOD = Literal["gsplatvnm", "itg", "no-itg", "oracle", "splat-oracle", "gsplatvnm-replan"]
METHODS: tuple[str, ...] = get_args(METHOD)
PAPER_METHODS = METHODS[:4]  # the sweep's and demo's default: the paper's method, its baselines and the oracle


def _itg() -> ItgConfig:
    from pipeline.baselines.itg import ItgConfig

    return ItgConfig()


@dataclass(frozen=True)
class TargetsConfig(CameraFields):
    """Args:
    method: gsplatvnm (splat renders along the plan) | itg | no-itg (DB images) | oracle (simulator renders
        along the true shortest path) | splat-oracle (splat renders along the true shortest path) |
        gsplatvnm-replan (the gsplatvnm targets; the rollout re-plans from them when stuck).
    spacing: distance between consecutive target views (m) for gsplatvnm/oracle.
    robot_radius: robot radius (m) of the oracle's traversability grid.
    grid_resolution: cell size (m) of that grid.
    itg: the ITG baseline's graph (:class:`pipeline.baselines.itg.ItgConfig`): ``threshold_units`` (edge
        threshold in the distance head's units, steps of 0.5 s; the paper's 5 m is 40 steps of 0.125 m, beyond
        our head's 20-step label range, so the default is 10 = 1.25 m), ``knn`` (candidate neighbours per node
        above 150 DB images; all pairs below)... Set by the stage: ``metres_per_unit`` (the vnm input's).
    success_radius, yaw_threshold_deg: PE success of the baselines' start/goal nodes (None: 1.0 m on large,
        else 0.5 m).
    """

    method: METHOD = "gsplatvnm"
    spacing: float = 0.5
    robot_radius: float = ROBOT_RADIUS
    grid_resolution: float = GRID_RESOLUTION
    itg: ItgConfig = field(default_factory=_itg, metadata={FIXED: ("metres_per_unit",)})
    success_radius: float | None = None
    yaw_threshold_deg: float = 30.0

    def __post_init__(self) -> None:
        check_range("targets", "spacing", self.spacing, 0.05, 5.0)


@dataclass(frozen=True)
class TargetSequence:
    """The targets of one episode: images (M, H, W, 3) uint8 and their poses (M, 3); ok=False if none."""

    images: NDArray[np.uint8]
    poses: NDArray[np.float64]
    ok: bool
    reason: str


def _deps(cfg: TargetsConfig) -> dict[str, Dep]:
    if cfg.method == "oracle":
        return {"scene": Dep("scene"), "episodes": Dep("episodes")}
    if cfg.method == "splat-oracle":
        return {"scene": Dep("scene"), "episodes": Dep("episodes"), "splat": Dep("splat"), "sfm": Dep("sfm")}
    if cfg.method in ("itg", "no-itg"):
        return {"explore": Dep("explore"), "episodes": Dep("episodes"), "vnm": Dep("vnm"), "scene": Dep("scene")}
    return {"plan": Dep("plan"), "splat": Dep("splat"), "episodes": Dep("episodes"), "localize": Dep("localize"),
            "sfm": Dep("sfm")}  # sfm: the world-frame target poses, for evaluation only


def _t(episode: int, k: int) -> int:
    return (episode * 100_000 + k) * 1_000_000


@stage("targets", config=TargetsConfig, deps=_deps, topics=TARGET_TOPICS, code=("pipeline.nav", "pipeline.sim"),
       libs=("numpy", "open3d", "torch", "pillow"),
       description="target view sequences per episode (splat renders along the plan, or the oracle's)")
def targets_stage(ctx: StageContext, cfg: TargetsConfig) -> None:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    from pipeline.nav.astar import resample_path

    with ctx.open_input("episodes") as r:
        episodes = r.read_all("/episodes", pb.Episode)
        goal_images = {int(m.frame_id.split("/")[1]): m for m in r.read_all("/episodes/goal_image",
                                                                             CompressedImage)}
    with ctx.writer() as w, ctx.progress(len(episodes), f"targets ({cfg.method})") as advance:
        if cfg.method in ("oracle", "splat-oracle"):
            scene = load_scene(ctx.input("scene"))
            grid = scene_grid(scene, cfg.robot_radius, cfg.grid_resolution)
            render_poses = _oracle_renderer(ctx, cfg, scene)
            for ep in episodes:
                path = grid.shortest_path((ep.start.x, ep.start.y), (ep.goal.x, ep.goal.y), smooth=True)
                if len(path) == 0:
                    _write_plan(w, ep.index, np.zeros((0, 3)), False, "goal unreachable", cfg.method)
                    advance()
                    continue
                poses = resample_path(path, cfg.spacing)[1:]  # the start view is the robot's own observation
                _write_plan(w, ep.index, poses, True, "", cfg.method)
                for k, rgb in enumerate(render_poses(poses)):
                    w.write("/targets/images", fx.compressed_image(fx.encode_png(rgb), "png", _t(ep.index, k),
                                                                   f"episode/{ep.index}/{k}"), _t(ep.index, k))
                _write_goal(w, ep.index, len(poses), goal_images[ep.index])
                advance()
        elif cfg.method in ("itg", "no-itg"):
            _itg_targets(ctx, cfg, w, episodes, goal_images, advance)
        else:
            from pipeline.geometry import matrix_to_pose2d
            from pipeline.stages.localize import splat_camera, world_from_splat
            from pipeline.stages.plan import read_plans
            from pipeline.stages.splat import load_splat, to_metric

            with ctx.open_input("plan") as r:
                plans = read_plans(r)
            with ctx.open_input("localize") as r:
                for t, m in r.messages("/localize/estimates"):
                    w.write("/targets/localization", m, t)
            with ctx.open_input("splat") as r:
                model = load_splat(r)
                cam = splat_camera(r, cfg, width=cfg.width)  # the robot camera's resolution
            with ctx.open_input("sfm") as r:
                world_from_s = world_from_splat(r)
            for ep in episodes:
                plan = plans.get(ep.index)
                if plan is None or not plan.ok:
                    _write_plan(w, ep.index, np.zeros((0, 3)), False, plan.reason if plan else "no plan",
                                cfg.method)
                    advance()
                    continue
                poses = plan.poses[1:]
                world = np.array([matrix_to_pose2d(to_metric(world_from_s, cam.rig.T_world_cam(p[None])[0]))
                                  for p in poses]).reshape(-1, 3)
                _write_plan(w, ep.index, poses, True, "", cfg.method, world=world)
                images = cam.render(model, poses)
                for k, rgb in enumerate(images):
                    w.write("/targets/images", fx.compressed_image(fx.encode_png(rgb), "png", _t(ep.index, k),
                                                                   f"episode/{ep.index}/{k}"), _t(ep.index, k))
                _write_goal(w, ep.index, len(poses), goal_images[ep.index])
                advance()


def _oracle_renderer(ctx: StageContext, cfg: TargetsConfig, scene: Any) -> Callable[[NDArray[np.float64]], Any]:
    """World poses (M, 3) -> (M, H, W, 3) renders: the simulator's (oracle) or the splat's (splat-oracle)."""
    if cfg.method == "oracle":
        from pipeline.sim.render import Renderer

        renderer = Renderer(scene, cfg.camera())
        return lambda poses: [renderer.render_pose(float(x), float(y), float(a)).rgb for x, y, a in poses]
    from pipeline.geometry import camera_pose, matrix_to_pose2d
    from pipeline.stages.localize import splat_camera, world_from_splat
    from pipeline.stages.splat import load_splat, to_metric

    with ctx.open_input("splat") as r:
        model = load_splat(r)
        cam = splat_camera(r, cfg, width=cfg.width)  # the robot camera's resolution
    with ctx.open_input("sfm") as r:
        splat_from_world = np.linalg.inv(world_from_splat(r))  # the SfM alignment to the truth (evaluation)

    def render(poses: NDArray[np.float64]) -> Any:
        q = np.array([matrix_to_pose2d(to_metric(splat_from_world, camera_pose(x, y, a, cfg.cam_height)))
                      for x, y, a in poses]).reshape(-1, 3)
        return cam.render(model, q)

    return render


def _itg_targets(ctx: StageContext, cfg: TargetsConfig, w, episodes, goal_images, advance) -> None:  # type: ignore
    """The NoMaD w/ ITG and w/o ITG baselines: DB images between the VNM-located start and goal nodes."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    from pipeline.baselines import Itg, build_itg, encode_graph, itg_targets, locate, no_itg_targets
    from pipeline.nav.posesearch import pose_error
    from pipeline.stages.explore import read_explore
    from pipeline.stages.localize import success_radius
    from pipeline.stages.vnm import load_vnm

    vnm = load_vnm(ctx.input("vnm"))
    with ctx.open_input("explore") as r:
        ex = read_explore(r)
        db_msgs = [m for _, m in r.messages("/camera/image")]
    with ctx.open_input("episodes") as r:
        starts = {int(m.frame_id.split("/")[1]): fx.decode_image(m, f"{r.path}: topic '/episodes/start_image'")
                  for m in r.read_all("/episodes/start_image", CompressedImage)}
    icfg = replace(cfg.itg, metres_per_unit=vnm.metres_per_unit)
    if cfg.method == "itg":
        itg = build_itg(vnm.model, ex["rgb"], icfg)
        graph = ctx.path("itg.bin")
        graph.write_bytes(encode_graph(itg))
        w.add_sidecar("itg.bin", graph, "application/x-gsplatvnm-itg")
    else:  # w/o ITG only locates the start and goal nodes: a graph without edges
        empty = np.zeros(0, dtype=np.int64)
        itg = Itg(images=ex["rgb"], src=empty, dst=empty, weight=np.zeros(0), cfg=icfg)
    radius = success_radius(ctx, cfg.success_radius)
    for ep in episodes:
        s_node, _ = locate(vnm.model, itg, starts[ep.index], direction="to_node")
        goal = fx.decode_image(goal_images[ep.index], f"{ctx.input('episodes').mcap}: topic '/episodes/goal_image'")
        g_node, _ = locate(vnm.model, itg, goal, direction="from_node")
        for role, node, truth in (("start", s_node, ep.start), ("goal", g_node, ep.goal)):
            x, y, yaw = (float(v) for v in ex["pose_gt"][node])
            pos, yaw_err = pose_error((x, y, yaw), (truth.x, truth.y, truth.yaw))
            t = _t(ep.index, 0 if role == "start" else 1)
            w.write("/targets/localization", pb.PoseEstimate(
                timestamp=timestamp(t), episode=ep.index, role=role, estimate=pb.Pose2D(x=x, y=y, yaw=yaw),
                truth=truth, position_error_m=pos, yaw_error_deg=yaw_err,
                pe_success=bool(pos <= radius and yaw_err <= cfg.yaw_threshold_deg)), t)
        nodes = (itg_targets(itg, s_node, g_node) if cfg.method == "itg"
                 else no_itg_targets(len(db_msgs), s_node, g_node))
        if nodes is None:
            reason = f"goal node {g_node} unreachable from {s_node} in the ITG"
            _write_plan(w, ep.index, np.zeros((0, 3)), False, reason, cfg.method)
            advance()
            continue
        nodes = nodes[1:] if len(nodes) > 1 else nodes  # the start node's view is what the robot already sees
        _write_plan(w, ep.index, ex["pose_gt"][nodes], True, "", cfg.method)
        for k, n in enumerate(nodes):
            m = db_msgs[n]
            t = _t(ep.index, k)
            w.write("/targets/images", fx.compressed_image(m.data, m.format, t, f"episode/{ep.index}/{k}"), t)
        _write_goal(w, ep.index, len(nodes), goal_images[ep.index])
        advance()


def _write_plan(w, episode: int, poses: np.ndarray, ok: bool, reason: str, method: str,  # type: ignore
                world: np.ndarray | None = None) -> None:
    """``/targets/plan`` (the method's own frame) and ``/targets/plan_world`` (``world``, default the same)."""
    for topic, p in (("/targets/plan", poses), ("/targets/plan_world", poses if world is None else world)):
        length = float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))) if len(p) > 1 else 0.0
        msg = pb.Plan(timestamp=timestamp(_t(episode, 0)), episode=episode, ok=ok, reason=reason, method=method,
                      length_m=length, poses=[pb.Pose2D(x=float(x), y=float(y), yaw=float(a)) for x, y, a in p])
        w.write(topic, msg, _t(episode, 0))
    # Foxglove-native copies of the world-frame plan: its 3D panel draws PosesInFrame and SceneUpdate.
    wp = poses if world is None else world
    t = _t(episode, 0)
    w.write("/targets/path", fx.poses_in_frame(wp, t, "world"), t)
    w.write("/targets/scene", fx.episode_scene(f"episode/{episode}", t, None, None, [(wp[:, :2], fx.PLAN_COLOR)]), t)


def _write_goal(w, episode: int, k: int, goal_msg) -> None:  # type: ignore[no-untyped-def]
    """The episode's goal image is the last target (as in the paper: I_0 ... I_{M-1}, then the goal)."""
    t = _t(episode, k)
    w.write("/targets/images", fx.compressed_image(goal_msg.data, goal_msg.format, t, f"episode/{episode}/{k}"), t)


def read_targets(reader: McapReader) -> dict[int, TargetSequence]:
    """Target sequences by episode index (images in order, ending with the goal image)."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    plans = {p.episode: p for p in reader.read_all("/targets/plan", pb.Plan)}
    images: dict[int, list[NDArray[np.uint8]]] = {e: [] for e in plans}
    for m in reader.read_all("/targets/images", CompressedImage):
        e = int(m.frame_id.split("/")[1])
        images.setdefault(e, []).append(fx.decode_image(m, f"{reader.path}: topic '/targets/images'"))
    out = {}
    for e, p in plans.items():
        poses = np.array([[q.x, q.y, q.yaw] for q in p.poses], dtype=np.float64).reshape(-1, 3)
        ims = np.stack(images[e]) if images.get(e) else np.zeros((0, 1, 1, 3), np.uint8)
        out[e] = TargetSequence(images=ims, poses=poses, ok=p.ok and len(ims) > 0, reason=p.reason)
    return out
