"""``plan``: A* from the estimated start to the estimated goal on the splat's clearance map."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pipeline.artefacts.localize import read_estimates
from pipeline.artefacts.plan import TOPICS, clearance_map, write_occupancy, write_path
from pipeline.artefacts.splat import FRAME as SPLAT_FRAME
from pipeline.artefacts.splat import load_splat, splat_cameras
from pipeline.config import check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.stages.common import ROBOT_RADIUS

if TYPE_CHECKING:
    from pipeline.nav.astar import PlannerConfig
    from pipeline.nav.clearance import ClearanceConfig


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


@stage("plan", config=PlanConfig, deps=lambda cfg: {"localize": Dep("localize"), "splat": Dep("splat")},
       topics=TOPICS, code=("pipeline.nav",), libs=("numpy", "scipy"),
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
        write_occupancy(w, cmap, SPLAT_FRAME)
        for e in episodes:
            s, g = est[(e, "start")].estimate, est[(e, "goal")].estimate
            try:
                p = plan_path(cmap, (s.x, s.y, s.yaw), (g.x, g.y, g.yaw), pcfg)
            except ValueError as err:  # NoPathError / BlockedEndpointError: recorded, not fatal
                write_path(w, e, None, reason=str(err))
                continue
            n_ok += 1
            write_path(w, e, p.poses, p.length)
    ctx.log(f"{n_ok}/{len(episodes)} episodes planned on a {grid.nx}x{grid.ny} grid")
