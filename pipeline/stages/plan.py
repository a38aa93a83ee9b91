"""``plan``: A* from the estimated start to the estimated goal on the splat's clearance map."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from pipeline.config import check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.geometry import matrix_to_pose2d
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, timestamp
from pipeline.io.schemas import pb
from pipeline.stages.common import ROBOT_RADIUS
from pipeline.stages.localize import ellipsoids, read_estimates, splat_cameras
from pipeline.stages.splat import SPLAT_FRAME, load_splat

if TYPE_CHECKING:
    from pipeline.nav.astar import PlannerConfig
    from pipeline.nav.clearance import ClearanceConfig

PLAN_TOPICS = {"/plan/paths": "gsplatvnm.Plan", "/plan/occupancy": "foxglove.Grid"}


def _clearance() -> ClearanceConfig:
    # The library has no defaults (units are the caller's): the robot body's band in metres and its radius.
    from pipeline.nav.clearance import ClearanceConfig

    return ClearanceConfig(z_min=0.1, z_max=1.2, robot_radius=ROBOT_RADIUS)


def _planner() -> PlannerConfig:
    # Target views 0.5 m apart (the library's 0.25 m is the VNM's waypoint spacing), and an estimate inside an
    # obstacle snaps to free space within 0.5 m (the library's 0 raises: its callers decide).
    from pipeline.nav.astar import PlannerConfig

    return PlannerConfig(spacing=0.5, snap_radius=0.5)


@dataclass(frozen=True)
class PlanConfig:
    """Args:
    resolution: clearance grid cell (m).
    confidence_scale: ellipsoid semi-axes = confidence_scale x Gaussian scales (SAFER-Splat).
    opacity_min: Gaussians below this opacity are not obstacles (0.5: on small/DB 300 the translucent floaters
        of a CPU-trained splat closed every doorway at 0.1; at 0.5 all planned poses lay in true free space).
    clearance: the clearance map (:class:`pipeline.nav.clearance.ClearanceConfig`): ``z_min``, ``z_max`` (the
        robot body's height band, m; Gaussians outside it are ignored: floor, ceiling), ``robot_radius``
        (inflation radius, m).
    planner: the A* search (:class:`pipeline.nav.astar.PlannerConfig`): ``proximity_weight``,
        ``proximity_margin`` (extra cost near obstacles), ``spacing`` (distance between consecutive planned
        poses = target views, m), ``snap_radius`` (a start/goal estimate inside an obstacle moves to free space
        within this distance, m).
    margin: the grid covers the DB cameras' bounding box grown by this (m).
    """

    resolution: float = 0.05
    confidence_scale: float = 1.0
    opacity_min: float = 0.5
    clearance: ClearanceConfig = field(default_factory=_clearance)
    planner: PlannerConfig = field(default_factory=_planner)
    margin: float = 1.0

    def __post_init__(self) -> None:
        check_range("plan", "resolution", self.resolution, 0.01, 0.5)
        check_range("plan", "planner.spacing", self.planner.spacing, 0.05, 5.0)
        check_range("plan", "clearance.z_max", self.clearance.z_max, self.clearance.z_min, 10.0)


@dataclass(frozen=True)
class PlannedPath:
    poses: NDArray[np.float64]
    ok: bool
    reason: str


@stage("plan", config=PlanConfig, deps=lambda cfg: {"localize": Dep("localize"), "splat": Dep("splat")},
       topics=PLAN_TOPICS, code=("pipeline.nav",), libs=("numpy", "scipy"),
       description="collision-aware A* in the splat between the estimated start and goal")
def plan_stage(ctx: StageContext, cfg: PlanConfig) -> None:
    from pipeline.nav.astar import plan_path

    with ctx.open_input("splat") as r:
        model = load_splat(r)
        _, T_db = splat_cameras(r)
    with ctx.open_input("localize") as r:
        est = read_estimates(r)
    cmap = clearance_map(model, T_db, [(m.estimate.x, m.estimate.y) for m in est.values()], cfg)
    grid = cmap.grid
    pcfg = cfg.planner
    episodes = sorted({e for e, _ in est})
    n_ok = 0
    with ctx.writer() as w:
        occ = np.where(cmap.obstacle, 100, np.where(cmap.occupied, 50, 0)).astype(np.uint8)
        w.write("/plan/occupancy", fx.grid_u8(occ, (grid.x_min, grid.y_min), grid.resolution, 0, SPLAT_FRAME), 0)
        for e in episodes:
            s, g = est[(e, "start")].estimate, est[(e, "goal")].estimate
            t = e * 1_000_000_000
            try:
                p = plan_path(cmap, (s.x, s.y, s.yaw), (g.x, g.y, g.yaw), pcfg)
            except ValueError as err:  # NoPathError / BlockedEndpointError: recorded, not fatal
                w.write("/plan/paths", pb.Plan(timestamp=timestamp(t), episode=e, ok=False, reason=str(err),
                                               method="astar"), t)
                continue
            n_ok += 1
            w.write("/plan/paths", pb.Plan(
                timestamp=timestamp(t), episode=e, ok=True, method="astar", length_m=float(p.length),
                poses=[pb.Pose2D(x=float(x), y=float(y), yaw=float(a)) for x, y, a in p.poses]), t)
    ctx.log(f"{n_ok}/{len(episodes)} episodes planned on a {grid.nx}x{grid.ny} grid")


def clearance_map(model: Any, T_db: NDArray[np.float64], extra_xy: list[tuple[float, float]], cfg: PlanConfig) -> Any:
    """The splat's clearance map (SAFER-Splat ellipsoids in the robot's height band, inflated by its radius)
    over the DB cameras' bounding box and ``extra_xy`` (the pose estimates), grown by ``cfg.margin``.

    Args:
        model: the splat.
        T_db: (N, 4, 4) its training (DB) cameras ``T_splat_cam``.
        extra_xy: more points (splat frame) the grid must cover.
        cfg: the plan settings.

    Returns:
        A :class:`pipeline.nav.clearance.ClearanceMap`.
    """
    from pipeline.nav.clearance import GridSpec, build_clearance_map

    xy = np.array([matrix_to_pose2d(T)[:2] for T in T_db])
    pts = np.concatenate([xy, np.asarray(extra_xy, dtype=np.float64).reshape(-1, 2)])
    lo, hi = pts.min(axis=0) - cfg.margin, pts.max(axis=0) + cfg.margin
    grid = GridSpec.from_bounds(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), cfg.resolution)
    return build_clearance_map(ellipsoids(model, cfg.confidence_scale, cfg.opacity_min), grid, cfg.clearance)


def read_plans(reader: McapReader) -> dict[int, PlannedPath]:
    out = {}
    for m in reader.read_all("/plan/paths", pb.Plan):
        poses = np.array([[q.x, q.y, q.yaw] for q in m.poses], dtype=np.float64).reshape(-1, 3)
        out[m.episode] = PlannedPath(poses=poses, ok=m.ok, reason=m.reason)
    return out
