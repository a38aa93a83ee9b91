"""``episodes``: navigation trials (start/goal poses with a minimum geodesic distance, and their images).

With ``start_image`` and ``goal_image`` set (``-p episodes.start_image=a.png -p episodes.goal_image=b.png``, e.g.
two frames of a real robot's camera), the one episode is those two images instead: no scene is built, and their poses
are unknown (NaN), so the localize stage estimates them in the splat and nothing is scored against a truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.artefacts.camera import write_calibration
from pipeline.artefacts.episodes import METADATA, TOPICS, write_episode
from pipeline.artefacts.scene import load_scene
from pipeline.config import check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError, InputError
from pipeline.io.schemas import pb
from pipeline.stages.common import GRID_RESOLUTION, ROBOT_RADIUS, CameraFields, scene_grid


@dataclass(frozen=True)
class EpisodesConfig(CameraFields):
    """Args:
    trials: number of episodes.
    seed: sampling seed (shared with other stages unless set as episodes.seed).
    min_geodesic: minimum geodesic start-goal distance (m).
    max_geodesic: maximum geodesic distance (m).
    robot_radius: robot radius (m).
    grid_resolution: cell size (m) of the traversability grid the episodes are sampled on.
    near_db_m: starts and goals only where a camera of the image DB (the ``explore`` stage of the same
        ``db_size``) stood within this many metres; 0: anywhere reachable (the default). The episodes then
        depend on the DB. Why: with a DB of 300 frames at 0.5 s on a floor like ``large`` the robot drove 27 m,
        most of the floor was never seen, and no map built from that DB can localise a start or goal there
        (datasets/results/sparse-db-2026-12-24). A protocol choice for PE-SR on sparse DBs, not the paper's
        (which does not say how it sampled its episodes).
    start_image, goal_image: image files of the start and goal views (one episode, no scene; see the module).
    """

    trials: int = 20
    seed: int = 0
    min_geodesic: float = 2.0
    max_geodesic: float = 1e9
    robot_radius: float = ROBOT_RADIUS
    grid_resolution: float = GRID_RESOLUTION
    near_db_m: float = 0.0
    start_image: str = ""
    goal_image: str = ""

    def __post_init__(self) -> None:
        check_range("episodes", "trials", self.trials, 1, 10_000)
        check_range("episodes", "min_geodesic", self.min_geodesic, 0.0, self.max_geodesic)
        check_range("episodes", "near_db_m", self.near_db_m, 0.0, 1000.0)
        if self.near_db_m > 0 and self.start_image:
            raise ConfigError("episodes: near_db_m samples simulated episodes; the user's images have no pose")
        if bool(self.start_image) != bool(self.goal_image):
            raise ConfigError("episodes: start_image and goal_image go together (set both, or neither)")

    @property
    def from_images(self) -> bool:
        """True when the episode is the user's two images (no scene)."""
        return bool(self.start_image)


def _image_digests(cfg: EpisodesConfig) -> dict[str, str]:
    from pipeline.core.hashing import sha256_file

    out = {}
    for name in ("start_image", "goal_image"):
        path = Path(getattr(cfg, name)).expanduser()
        if getattr(cfg, name):
            if not path.is_file():
                raise ConfigError(f"episodes.{name}: {path} not found")
            out[name] = sha256_file(path)
    return out


def _deps(cfg: EpisodesConfig) -> dict[str, Dep]:
    if cfg.from_images:
        return {}
    return {"scene": Dep("scene"), **({"explore": Dep("explore")} if cfg.near_db_m > 0 else {})}


@stage("episodes", config=EpisodesConfig, deps=_deps,
       topics=TOPICS, code=("pipeline.sim",), libs=("numpy", "open3d", "pillow"), external=_image_digests,
       description="start/goal poses and images (goal images rendered at the goal pose), or the user's two images")
def episodes_stage(ctx: StageContext, cfg: EpisodesConfig) -> None:
    if cfg.from_images:
        _user_episode(ctx, cfg)
        return
    from pipeline.sim.episodes import sample_episodes
    from pipeline.sim.render import Renderer

    scene = load_scene(ctx.input("scene"))
    grid = scene_grid(scene, cfg.robot_radius, cfg.grid_resolution)
    within = None
    if cfg.near_db_m > 0:
        from pipeline.artefacts.explore import read_explore

        with ctx.open_input("explore") as r:
            db = np.asarray(read_explore(r, with_images=False).pose_gt, dtype=np.float64).reshape(-1, 3)
        within = grid.near(db, cfg.near_db_m)
        ctx.log(f"starts and goals within {cfg.near_db_m:g} m of the DB's {len(db)} cameras: "
                f"{int((within & grid.free).sum()) * grid.resolution ** 2:.1f} m2 of free space")
    eps = sample_episodes(grid, cfg.trials, cfg.min_geodesic, cfg.seed, max_geodesic=cfg.max_geodesic,
                          within=within)
    cam = cfg.camera()
    renderer = Renderer(scene, cam)
    with ctx.writer() as w:
        write_calibration(w, renderer.K, cam.width, cam.height)
        for e in eps:
            s, g = e.start, e.goal
            ep = pb.Episode(index=e.index, start=pb.Pose2D(x=s[0], y=s[1], yaw=s[2]),
                            goal=pb.Pose2D(x=g[0], y=g[1], yaw=g[2]), geodesic_m=e.geodesic, euclidean_m=e.euclidean)
            write_episode(w, ep, renderer.render_pose(*s).rgb, renderer.render_pose(*g).rgb)
    ctx.log(f"{len(eps)} episodes, geodesic {min(e.geodesic for e in eps):.1f}-{max(e.geodesic for e in eps):.1f} m")


def load_view(path: str, width: int, height: int, field: str) -> NDArray[np.uint8]:
    """An image file as (height, width, 3) uint8 RGB (resized; it must have that aspect).

    Raises:
        InputError: the file does not decode as an image.
        ConfigError: its aspect is not width:height.
    """
    from PIL import Image

    from pipeline.io.images import resize_rgb, same_aspect

    try:
        with Image.open(Path(path).expanduser()) as im:
            rgb = np.array(im.convert("RGB"))
    except Exception as e:  # noqa: BLE001 - PIL raises many kinds: one line
        raise InputError(f"{field}: {path} does not decode as an image ({type(e).__name__})") from None
    h, w = rgb.shape[:2]
    if not same_aspect(w, h, width, height):
        raise ConfigError(f"{field}: {path} is {w}x{h}, not of the aspect of width x height = {width}x{height}")
    return resize_rgb(rgb, width, height)


def _user_episode(ctx: StageContext, cfg: EpisodesConfig) -> None:
    """One episode from the user's start and goal images; poses unknown (NaN)."""
    cam = cfg.camera()
    views = {role: load_view(getattr(cfg, f"{role}_image"), cam.width, cam.height, f"episodes.{role}_image")
             for role in ("start", "goal")}
    unknown = pb.Pose2D(x=math.nan, y=math.nan, yaw=math.nan)
    with ctx.writer() as w:
        w.add_metadata(METADATA, {"source": "images", "start_image": cfg.start_image,
                                  "goal_image": cfg.goal_image, "ground_truth": "none"})
        write_calibration(w, cam.K, cam.width, cam.height)
        write_episode(w, pb.Episode(index=0, start=unknown, goal=unknown, geodesic_m=math.nan, euclidean_m=math.nan),
                      views["start"], views["goal"])
    ctx.log(f"one episode from {cfg.start_image} -> {cfg.goal_image} (poses unknown: localize estimates them)")
