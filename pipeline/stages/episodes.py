"""``episodes``: navigation trials (start/goal poses with a minimum geodesic distance, and their images)."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.config import check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.io import messages as fx
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb
from pipeline.stages.common import CameraFields, load_scene, scene_grid

EPISODE_TOPICS = {
    "/episodes": "gsplatvnm.Episode",
    "/episodes/start_image": "foxglove.CompressedImage",
    "/episodes/goal_image": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
}


@dataclass(frozen=True)
class EpisodesConfig(CameraFields):
    """Args:
    trials: number of episodes.
    seed: sampling seed (shared with other stages unless set as episodes.seed).
    min_geodesic: minimum geodesic start-goal distance (m).
    max_geodesic: maximum geodesic distance (m).
    robot_radius: robot radius (m).
    """

    trials: int = 20
    seed: int = 0
    min_geodesic: float = 2.0
    max_geodesic: float = 1e9
    robot_radius: float = 0.18
    grid_resolution: float = 0.05

    def __post_init__(self) -> None:
        check_range("episodes", "trials", self.trials, 1, 10_000)
        check_range("episodes", "min_geodesic", self.min_geodesic, 0.0, self.max_geodesic)


@stage("episodes", config=EpisodesConfig, deps=lambda cfg: {"scene": Dep("scene")}, topics=EPISODE_TOPICS,
       code=("pipeline.sim",), libs=("numpy", "open3d", "pillow"),
       description="start/goal poses and images (goal images rendered at the goal pose)")
def episodes_stage(ctx: StageContext, cfg: EpisodesConfig) -> None:
    from pipeline.sim.episodes import sample_episodes
    from pipeline.sim.render import Renderer

    scene = load_scene(ctx.input("scene"))
    grid = scene_grid(scene, cfg.robot_radius, cfg.grid_resolution)
    eps = sample_episodes(grid, cfg.trials, cfg.min_geodesic, cfg.seed, max_geodesic=cfg.max_geodesic)
    cam = cfg.camera()
    renderer = Renderer(scene, cam)
    with ctx.writer() as w:
        w.write("/camera/calibration", fx.camera_calibration(renderer.K, cam.width, cam.height, 0, "camera"), 0)
        for e in eps:
            t = e.index * 1_000_000_000
            s, g = e.start, e.goal
            w.write("/episodes", pb.Episode(timestamp=timestamp(t), index=e.index,
                                            start=pb.Pose2D(x=s[0], y=s[1], yaw=s[2]),
                                            goal=pb.Pose2D(x=g[0], y=g[1], yaw=g[2]),
                                            geodesic_m=e.geodesic, euclidean_m=e.euclidean), t)
            for topic, pose in (("/episodes/start_image", s), ("/episodes/goal_image", g)):
                rgb = renderer.render_pose(*pose).rgb
                w.write(topic, fx.compressed_image(fx.encode_png(rgb), "png", t, f"episode/{e.index}"), t)
    ctx.log(f"{len(eps)} episodes, geodesic {min(e.geodesic for e in eps):.1f}-{max(e.geodesic for e in eps):.1f} m")
