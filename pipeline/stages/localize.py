"""``localize``: find each episode's start and goal image in the splat (GSplatVNM eq. 2, Optuna TPE).

The search runs in the splat's metric frame. Errors against ground truth (for PE-SR) go through the SfM
alignment to the true camera centres, which the pipeline itself never uses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from pipeline.artefacts import episodes as episodes_art
from pipeline.artefacts.explore import read_explore
from pipeline.artefacts.localize import TOPICS, write_estimate
from pipeline.artefacts.scene import scene_name, success_radius
from pipeline.artefacts.sfm import world_from_splat
from pipeline.artefacts.splat import pose_searcher
from pipeline.config import FIXED, check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.geometry import matrix_to_pose2d, to_metric
from pipeline.io.schemas import pb
from pipeline.stages.common import ROBOT_RADIUS

if TYPE_CHECKING:
    from pipeline.nav.posesearch import PoseSearchConfig


def _search() -> PoseSearchConfig:
    # The stage runs the coarse-to-fine lattice sweep before TPE (grid_spacing 0.5 m); the library's default
    # (0: off) is the paper's pure TPE search, which its tests and benchmarks measure. The box is the DB cameras'
    # bounding box grown by 1.5 m (the library's 0.5 m clipped out queries the DB sees from inside: on val-0/300
    # and val-1/300, 15 of 17 search failures lay outside it; datasets/results/search-bounds-2026-12-25).
    from pipeline.nav.posesearch import PoseSearchConfig

    return PoseSearchConfig(grid_spacing=0.5, bounds_margin=1.5)


@dataclass(frozen=True)
class LocalizeConfig:
    """Args:
    search: the pose search (:class:`pipeline.nav.posesearch.PoseSearchConfig`): ``n_trials`` (renders per
        query: TPE trials incl. retrieval seeds and local refinement), ``batch_size`` (trials rendered
        together), ``n_seeds`` (DB images enqueued by retrieval; 0 = the paper's pure TPE), ``refine_fraction``
        (share of the trials spent on local refinement; 0 = pure TPE), ``grid_spacing`` (lattice step, m, of the
        coarse-to-fine sweep run before TPE: 0.5 here; 0 = off, the paper's search and the library's default),
        ``grid_yaws``, ``grid_keep``, ``bounds_margin`` (growth, m, of the DB cameras' bounding box that bounds the
        search: 1.5 here, the library's 0.5 clips out queries past the outermost DB camera)... Set by the stage:
        ``seed`` (from ``seed``).
    coarse_scale: render scale of the coarse sweep (fraction of the splat's training resolution).
    coarse_height, coarse_width: working resolution of the coarse sweep's EfficientNet distance (a low one
        widens the loss basin).
    metric: efficientnet (offline ImageNet EfficientNet-Lite0, LPIPS-style) | lpips (user weights) | ssim.
    lpips_trunk, lpips_lin: AlexNet trunk and LPIPS linear-head weight files for metric=lpips.
    render_scale: render (and compare) at this fraction of the splat's training resolution.
    robot_radius: collision sphere radius (m) at the camera height.
    confidence_scale: ellipsoid semi-axes = confidence_scale x Gaussian scales.
    opacity_min: Gaussians below this opacity are ignored by the collision term (as in ``plan``).
    render_opacity_min: Gaussians below this opacity are left out of the search's renders (lossy: faint
        Gaussians no longer tint their pixels; the render cost falls with the Gaussians kept). 0 renders the
        splat as trained.
    min_confidence: an estimate whose confidence (the search's, :mod:`pipeline.nav.posesearch`) is below this is
        flagged ``ambiguous`` and counted in the stage's log; the estimate itself is still the best trial, and the
        methods use it as before. 0.65 was chosen on val-wide-0/300 (20 queries, three splats): all 13 estimates
        at or above it were right, 46 of the 47 below it wrong (datasets/results/sparse-db-2026-12-24).
    success_radius: PE-SR position radius (m); None = 1.0 on large, else 0.5.
    yaw_threshold_deg: PE-SR heading tolerance (deg).
    backend: rasterizer of the renders: auto (gsplat on CUDA, else our CPU kernels) | cpu | torch | gsplat.
    seed: sampler seed.
    log: the recorded robot log the DB came from (the explore stage's ``log``): there is no simulated scene.
    """

    search: PoseSearchConfig = field(default_factory=_search, metadata={FIXED: ("seed",)})
    coarse_scale: float = 0.5
    coarse_height: int = 32
    coarse_width: int = 64
    metric: Literal["efficientnet", "lpips", "ssim"] = "efficientnet"
    lpips_trunk: str = ""
    lpips_lin: str = ""
    render_scale: float = 1.0
    robot_radius: float = ROBOT_RADIUS
    confidence_scale: float = 1.0
    opacity_min: float = 0.5
    render_opacity_min: float = 0.0
    min_confidence: float = 0.65
    success_radius: float | None = None
    yaw_threshold_deg: float = 30.0
    backend: Literal["auto", "cpu", "torch", "gsplat"] = "auto"
    seed: int = 0
    log: str = ""

    def __post_init__(self) -> None:
        check_range("localize", "search.n_trials", self.search.n_trials, 1, 100_000)
        check_range("localize", "render_scale", self.render_scale, 0.1, 2.0)
        check_range("localize", "coarse_scale", self.coarse_scale, 0.05, 2.0)
        check_range("localize", "search.grid_spacing", self.search.grid_spacing, 0.0, 100.0)
        check_range("localize", "search.grid_yaws", self.search.grid_yaws, 1, 360)
        check_range("localize", "search.grid_keep", self.search.grid_keep, 1, 1000)
        check_range("localize", "min_confidence", self.min_confidence, 0.0, 1.0)
        check_range("localize", "render_opacity_min", self.render_opacity_min, 0.0, 1.0)
        check_range("localize", "coarse_height", self.coarse_height, 32, 4096)
        check_range("localize", "coarse_width", self.coarse_width, 32, 4096)
        if self.metric == "lpips" and not (self.lpips_trunk and self.lpips_lin):
            raise ConfigError("localize.metric=lpips needs localize.lpips_trunk and localize.lpips_lin files")


def _external(cfg: LocalizeConfig) -> dict[str, str]:
    from pipeline.core.hashing import sha256_file

    out = {}
    for name in ("lpips_trunk", "lpips_lin"):
        path = getattr(cfg, name)
        if path:
            from pathlib import Path

            if not Path(path).is_file():
                raise ConfigError(f"localize.{name}: {path} not found")
            out[name] = sha256_file(Path(path))
    return out


@stage("localize", config=LocalizeConfig,
       deps=lambda cfg: {"splat": Dep("splat"), "episodes": Dep("episodes"), "explore": Dep("explore"),
                         "sfm": Dep("sfm"), **({} if cfg.log else {"scene": Dep("scene")})},
       topics=TOPICS, code=("pipeline.nav", "pipeline.splat"), libs=("numpy", "torch", "optuna", "numba"),
       external=_external, description="start/goal pose search in the splat (perceptual loss + collision, TPE)")
def localize_stage(ctx: StageContext, cfg: LocalizeConfig) -> None:
    from pipeline.nav.posesearch import pose_error

    with ctx.open_input("sfm") as r:
        W_from_S = world_from_splat(r)
    with ctx.open_input("explore") as r:
        ex = read_explore(r)
    with ctx.open_input("episodes") as r:
        episodes = episodes_art.read_episodes(r)
        images = {role: episodes_art.read_images(r, role) for role in episodes_art.ROLES}
    env = None
    if "scene" in ctx.inputs:
        with ctx.open_input("scene") as r:
            env = scene_name(r)
    radius = success_radius(env, cfg.success_radius)
    queries = [(ep, role) for ep in episodes for role in episodes_art.ROLES]
    with ctx.open_input("splat") as r:
        searcher = pose_searcher(r, ex, cfg, coarse=bool(queries))
    if searcher.bank is not None:
        ctx.record_timing("coarse_bank_s", searcher.bank_seconds)
        ctx.log(f"coarse lattice: {len(searcher.bank.poses)} poses, {searcher.bank.nbytes / 2**20:.0f} MiB of "
                f"features, {searcher.bank_seconds:.1f} s")
    cam, act = searcher.cam, searcher.act
    t_total = 0.0
    ambiguous: list[str] = []
    with ctx.writer() as w, ctx.progress(len(queries), "localize") as advance:
        for k, (ep, role) in enumerate(queries):
            t0 = time.perf_counter()
            est = searcher.search(images[role][ep.index])
            t_total += time.perf_counter() - t0
            T_world = to_metric(W_from_S, cam.rig.T_world_cam(np.array([[est.x, est.y, est.yaw]]))[0])
            world = matrix_to_pose2d(T_world)
            truth = ep.start if role == "start" else ep.goal
            pos_err, yaw_err = pose_error(world, (truth.x, truth.y, truth.yaw))
            msg = pb.PoseEstimate(
                episode=ep.index, role=role, estimate=pb.Pose2D(x=est.x, y=est.y, yaw=est.yaw), truth=truth,
                loss=est.loss, confidence=est.confidence, position_error_m=pos_err, yaw_error_deg=yaw_err,
                trials=est.trials, pe_success=bool(pos_err <= radius and yaw_err <= cfg.yaw_threshold_deg),
                ambiguous=bool(est.confidence < cfg.min_confidence))
            if msg.ambiguous:
                ambiguous.append(f"{ep.index}/{role} {est.confidence:.2f}")
            write_estimate(w, k, msg, cam.render(act, np.array([[est.x, est.y, est.yaw]]))[0])
            advance()
    ctx.record_timing("search_s_per_query", t_total / max(1, len(queries)))
    if queries:
        ctx.log(f"{len(ambiguous)} of {len(queries)} queries ambiguous (confidence < {cfg.min_confidence:g})"
                + (f": {', '.join(ambiguous)}" if ambiguous else ""))
