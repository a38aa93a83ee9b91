"""``targets``: the point-of-view image sequences the VNM follows, one per episode, ending with the goal image.

How they are made is the method's (``method``, :mod:`pipeline.methods`: gsplatvnm, itg, no-itg, oracle,
splat-oracle, gsplatvnm-replan, or a plugin's): the stage reads the episodes, runs the method's builder and
records the method and its run-time map bytes in the artefact (:mod:`pipeline.artefacts.targets`), so that
rollout and evaluate read them from here. Its cache key covers the chosen method's builder only.

Every method also writes ``/targets/localization`` (where it believes start and goal are, scored against the
truth for PE-SR): the pose search for gsplatvnm, the chosen DB nodes' poses for the ITG baselines; and
``/targets/plan_world``, the target poses in the simulator's world frame (for gsplatvnm mapped from the splat's
frame by the SfM alignment to the truth, an evaluation-only input), whose last pose is the final target node that
VF-SR measures.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pipeline.artefacts import episodes as episodes_art
from pipeline.artefacts.targets import TOPICS, TargetsInfo, write_info
from pipeline.config import FIXED, check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.methods import get_method
from pipeline.stages.common import GRID_RESOLUTION, ROBOT_RADIUS, CameraFields

if TYPE_CHECKING:
    from pipeline.baselines.itg import ItgConfig


def _itg() -> ItgConfig:
    from pipeline.baselines.itg import ItgConfig

    return ItgConfig()


@dataclass(frozen=True)
class TargetsConfig(CameraFields):
    """Args:
    method: a registered method (:mod:`pipeline.methods`): gsplatvnm (splat renders along the plan) | itg |
        no-itg (DB images) | oracle (simulator renders along the true shortest path) | splat-oracle (splat renders
        along the true shortest path) | gsplatvnm-replan (the gsplatvnm targets; the rollout re-plans when stuck).
    spacing: distance between consecutive target views (m) for gsplatvnm/oracle.
    turn_step_deg: rendering methods (gsplatvnm, oracle, splat-oracle) start the sequence with views at the start
        position that turn from the start heading towards the path, at most this many degrees apart, when the path
        starts more than that far off the heading (:func:`pipeline.nav.astar.turn_poses`); 0: none (the paper).
    corner_step_deg: rendering methods (gsplatvnm, gsplatvnm-replan, oracle, splat-oracle) insert views where two
        consecutive targets turn by more than this many degrees, their position and heading interpolated, so that
        consecutive views differ by at most this much in heading (:func:`pipeline.nav.astar.corner_poses`); 0:
        none (the paper: views ``spacing`` apart only).
    path_margin: oracle / splat-oracle: the ground-truth path keeps this much clearance (m) beyond the robot radius
        where there is room (:meth:`pipeline.sim.occupancy.OccupancyGrid.shortest_path`); 0: the shortest path,
        which grazes the inflated obstacles at corners. 0.2 was chosen on val (datasets/results/path-margin-2026-12-18).
    robot_radius: robot radius (m) of the oracle's traversability grid.
    grid_resolution: cell size (m) of that grid.
    itg: the ITG baseline's graph (:class:`pipeline.baselines.itg.ItgConfig`): ``threshold_units`` (edge
        threshold in the distance head's units, steps of 0.5 s; the paper's 5 m is 40 steps of 0.125 m, beyond
        our head's 20-step label range, so the default is 10 = 1.25 m), ``knn`` (candidate neighbours per node
        above 150 DB images; all pairs below)... Set by the stage: ``metres_per_unit`` (the vnm input's).
    success_radius, yaw_threshold_deg: PE success of the baselines' start/goal nodes (None: 1.0 m on large,
        else 0.5 m).
    """

    method: str = "gsplatvnm"
    spacing: float = 0.5
    turn_step_deg: float = 0.0
    corner_step_deg: float = 0.0
    path_margin: float = 0.2
    robot_radius: float = ROBOT_RADIUS
    grid_resolution: float = GRID_RESOLUTION
    itg: ItgConfig = field(default_factory=_itg, metadata={FIXED: ("metres_per_unit",)})
    success_radius: float | None = None
    yaw_threshold_deg: float = 30.0

    def __post_init__(self) -> None:
        check_range("targets", "spacing", self.spacing, 0.05, 5.0)
        check_range("targets", "turn_step_deg", self.turn_step_deg, 0.0, 180.0)
        check_range("targets", "corner_step_deg", self.corner_step_deg, 0.0, 180.0)
        check_range("targets", "path_margin", self.path_margin, 0.0, 2.0)
        get_method(self.method)  # raises, naming the known methods


def _deps(cfg: TargetsConfig) -> dict[str, Dep]:
    return dict(get_method(cfg.method).builder().deps(cfg))


@stage("targets", config=TargetsConfig, deps=_deps, topics=TOPICS,
       code_for=lambda cfg: (get_method(cfg.method).module,), libs=("numpy", "open3d", "torch", "pillow"),
       description="target view sequences per episode (splat renders along the plan, or the oracle's)")
def targets_stage(ctx: StageContext, cfg: TargetsConfig) -> None:
    builder = get_method(cfg.method).builder()
    with ctx.open_input("episodes") as r:
        episodes = episodes_art.read_episodes(r)
        goal_images = episodes_art.image_messages(r, "goal")
    with ctx.writer() as w, ctx.progress(len(episodes), f"targets ({cfg.method})") as advance:
        storage = builder.build(ctx, cfg, w, episodes, goal_images, advance)
        write_info(w, TargetsInfo(method=cfg.method, storage_bytes=int(storage)))
