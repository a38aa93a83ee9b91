"""``localize``: find each episode's start and goal image in the splat (GSplatVNM eq. 2, Optuna TPE).

The search runs in the splat's metric frame. Errors against ground truth (for PE-SR) go through the SfM
alignment to the true camera centres, which the pipeline itself never uses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from pipeline.config import check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.geometry import matrix_to_pose2d
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, timestamp, timestamp_ns
from pipeline.io.schemas import pb
from pipeline.stages.common import resize_rgb
from pipeline.stages.splat import load_splat, to_metric

LOCALIZE_TOPICS = {"/localize/estimates": "gsplatvnm.PoseEstimate"}


@dataclass(frozen=True)
class SplatCamera:
    """Renders planar poses from a splat with the DB cameras' mean height and attitude."""

    rig: Any  # pipeline.nav.camera.CameraRig
    K: NDArray[np.float64]
    width: int
    height: int
    backend: str = "auto"

    def render(self, model: Any, poses: NDArray[np.float64], batch: int = 8) -> NDArray[np.uint8]:
        """(B, H, W, 3) uint8 renders of planar poses (B, 3) in the splat frame."""
        from pipeline.splat.model import render

        act = model.activated() if hasattr(model, "activated") else model
        q = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        out = []
        for i in range(0, len(q), batch):
            vm = self.rig.viewmats(q[i:i + batch]).astype(np.float32)
            rgb, _ = render(act, vm, self.K.astype(np.float32), self.width, self.height, backend=self.backend)
            rgb = rgb.reshape(-1, self.height, self.width, 3)
            out.append((rgb.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8))
        return np.concatenate(out) if out else np.zeros((0, self.height, self.width, 3), np.uint8)


def splat_cameras(reader: McapReader) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Timestamps (N,) and poses (N, 4, 4) ``T_splat_cam`` of the splat's training (DB) cameras."""
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    msgs = reader.read_all("/splat/cameras", PoseInFrame)
    t = np.array([timestamp_ns(m.timestamp) for m in msgs], dtype=np.int64)
    return t, np.stack([fx.pose_to_matrix(m.pose) for m in msgs])


def splat_camera(reader: McapReader, cfg: Any = None, scale: float = 1.0, width: int | None = None) -> SplatCamera:
    """The :class:`SplatCamera` of a splat artefact: its training intrinsics, rescaled by ``scale`` or to an
    image ``width`` (same aspect ratio)."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    from pipeline.nav.camera import CameraRig

    _, T = splat_cameras(reader)
    cal = reader.first("/camera/calibration", CameraCalibration)
    K = fx.calibration_to_K(cal)
    if width is not None:
        scale = width / cal.width
    W, H = max(8, round(cal.width * scale)), max(8, round(cal.height * scale))
    K[0] *= W / cal.width
    K[1] *= H / cal.height
    backend = getattr(cfg, "backend", "auto") if cfg is not None else "auto"
    return SplatCamera(rig=CameraRig.from_training_cameras(T), K=K, width=W, height=H, backend=backend)


def world_from_splat(sfm_reader: McapReader) -> NDArray[np.float64]:
    """Similarity (4, 4) from the splat's metric frame to the simulator's world, fitted to ground truth.

    For evaluation only (PE-SR, pose errors): the navigation itself never sees it.
    """
    from pipeline.stages.sfm import read_sfm

    sf = read_sfm(sfm_reader)
    return sf["gt_sim3"] @ np.linalg.inv(sf["sim3"])


def ellipsoids(model: Any, confidence_scale: float, opacity_min: float) -> Any:
    from pipeline.nav.ellipsoid import EllipsoidConfig, EllipsoidSet

    return EllipsoidSet.from_gaussians(
        model.means.detach().numpy().astype(np.float64), model.quats.detach().numpy().astype(np.float64),
        np.exp(model.log_scales.detach().numpy().astype(np.float64)),
        1.0 / (1.0 + np.exp(-model.opacity_logits.detach().numpy().astype(np.float64))),
        EllipsoidConfig(confidence_scale=confidence_scale, opacity_min=opacity_min))


@dataclass(frozen=True)
class LocalizeConfig:
    """Args:
    n_trials: renders per query (TPE trials incl. retrieval seeds and local refinement).
    batch_size: trials rendered together.
    n_seeds: DB images enqueued by retrieval (0 = the paper's pure TPE).
    refine_fraction: share of the trials spent on local refinement (0 = pure TPE).
    grid_spacing: lattice step (m) of the coarse-to-fine sweep run before TPE (0 = off, the paper's search).
    grid_yaws: headings per lattice cell.
    grid_keep: coarse basins refined and handed to the fine search.
    coarse_scale: render scale of the coarse sweep (fraction of the splat's training resolution).
    coarse_height, coarse_width: working resolution of the coarse sweep's EfficientNet distance (a low one
        widens the loss basin).
    metric: efficientnet (offline ImageNet EfficientNet-Lite0, LPIPS-style) | lpips (user weights) | ssim.
    lpips_trunk, lpips_lin: AlexNet trunk and LPIPS linear-head weight files for metric=lpips.
    render_scale: render (and compare) at this fraction of the splat's training resolution.
    robot_radius: collision sphere radius (m) at the camera height.
    confidence_scale: ellipsoid semi-axes = confidence_scale x Gaussian scales.
    opacity_min: Gaussians below this opacity are ignored by the collision term (as in ``plan``).
    success_radius: PE-SR position radius (m); None = 1.0 on large, else 0.5.
    seed: sampler seed.
    """

    n_trials: int = 200
    batch_size: int = 8
    n_seeds: int = 5
    refine_fraction: float = 0.5
    grid_spacing: float = 0.5
    grid_yaws: int = 12
    grid_keep: int = 8
    coarse_scale: float = 0.5
    coarse_height: int = 32
    coarse_width: int = 64
    metric: Literal["efficientnet", "lpips", "ssim"] = "efficientnet"
    lpips_trunk: str = ""
    lpips_lin: str = ""
    render_scale: float = 1.0
    robot_radius: float = 0.18
    confidence_scale: float = 1.0
    opacity_min: float = 0.5
    success_radius: float | None = None
    yaw_threshold_deg: float = 30.0
    backend: Literal["auto", "cpu", "torch", "gsplat"] = "auto"
    seed: int = 0

    def __post_init__(self) -> None:
        check_range("localize", "n_trials", self.n_trials, 1, 100_000)
        check_range("localize", "render_scale", self.render_scale, 0.1, 2.0)
        check_range("localize", "coarse_scale", self.coarse_scale, 0.05, 2.0)
        check_range("localize", "grid_spacing", self.grid_spacing, 0.0, 100.0)
        check_range("localize", "grid_yaws", self.grid_yaws, 1, 360)
        check_range("localize", "grid_keep", self.grid_keep, 1, 1000)
        check_range("localize", "coarse_height", self.coarse_height, 32, 4096)
        check_range("localize", "coarse_width", self.coarse_width, 32, 4096)
        if self.metric == "lpips" and not (self.lpips_trunk and self.lpips_lin):
            raise ConfigError("localize.metric=lpips needs localize.lpips_trunk and localize.lpips_lin files")


def _metric(cfg: LocalizeConfig) -> Any:
    from pipeline.nav.perceptual import EfficientNetPerceptual, LpipsAlex, SsimDistance

    if cfg.metric == "lpips":
        return LpipsAlex.from_files(cfg.lpips_trunk, cfg.lpips_lin)
    if cfg.metric == "ssim":
        return SsimDistance()
    return EfficientNetPerceptual()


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
                         "sfm": Dep("sfm"), "scene": Dep("scene")},
       topics=LOCALIZE_TOPICS, code=("pipeline.nav", "pipeline.splat"), libs=("numpy", "torch", "optuna", "numba"),
       external=_external, description="start/goal pose search in the splat (perceptual loss + collision, TPE)")
def localize_stage(ctx: StageContext, cfg: LocalizeConfig) -> None:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    from pipeline.nav.posesearch import (
        PoseSearchConfig,
        build_coarse_bank,
        make_collision_fn,
        pose_error,
        search_pose,
    )
    from pipeline.stages.explore import read_explore

    with ctx.open_input("splat") as r:
        model = load_splat(r)
        cam = splat_camera(r, cfg, cfg.render_scale)
        t_db, T_db = splat_cameras(r)
    with ctx.open_input("sfm") as r:
        W_from_S = world_from_splat(r)
    with ctx.open_input("explore") as r:
        ex = read_explore(r)
    with ctx.open_input("episodes") as r:
        episodes = r.read_all("/episodes", pb.Episode)
        images = {role: {int(m.frame_id.split("/")[1]): fx.decode_image(m)
                         for m in r.read_all(f"/episodes/{role}_image", CompressedImage)}
                  for role in ("start", "goal")}
    radius = success_radius(ctx, cfg.success_radius)
    metric = _metric(cfg)
    idx = {int(t): i for i, t in enumerate(ex["t_ns"])}
    db_rgb = np.stack([resize_rgb(ex["rgb"][idx[int(t)]], cam.width, cam.height) for t in t_db])
    db_poses = np.array([matrix_to_pose2d(T) for T in T_db])
    from pipeline.nav.perceptual import EfficientNetPerceptual

    desc_model = metric if isinstance(metric, EfficientNetPerceptual) else EfficientNetPerceptual()
    db_desc = np.concatenate([desc_model.descriptor(db_rgb[i:i + 16]) for i in range(0, len(db_rgb), 16)])
    ells = ellipsoids(model, cfg.confidence_scale, cfg.opacity_min)
    collide = make_collision_fn(ells.in_band(0.1, 1.2), cam.rig.height, cfg.robot_radius)
    scfg = PoseSearchConfig(n_trials=cfg.n_trials, batch_size=cfg.batch_size, seed=cfg.seed, n_seeds=cfg.n_seeds,
                            refine_fraction=cfg.refine_fraction, grid_spacing=cfg.grid_spacing,
                            grid_yaws=cfg.grid_yaws, grid_keep=cfg.grid_keep)
    from pipeline.nav.perceptual import PerceptualConfig

    coarse_metric = EfficientNetPerceptual(PerceptualConfig(size=(cfg.coarse_height, cfg.coarse_width)))
    with ctx.open_input("splat") as r:
        coarse_cam = splat_camera(r, cfg, cfg.coarse_scale)
    act = model.activated()
    queries = [(ep, role) for ep in episodes for role in ("start", "goal")]

    def coarse_render(q: np.ndarray) -> np.ndarray:
        return coarse_cam.render(act, q, 2 * cfg.batch_size)

    bank = None
    if cfg.grid_spacing > 0 and queries:
        # The coarse lattice is the same for every query: render and encode it once.
        t0 = time.perf_counter()
        bank = build_coarse_bank(coarse_render, coarse_metric, collide, db_poses, scfg)
        took = time.perf_counter() - t0
        ctx.record_timing("coarse_bank_s", took)
        ctx.log(f"coarse lattice: {len(bank.poses)} poses, {bank.nbytes / 2**20:.0f} MiB of features, {took:.1f} s")
    t_total = 0.0
    with ctx.writer() as w, ctx.progress(len(queries), "localize") as advance:
        for k, (ep, role) in enumerate(queries):
            target = resize_rgb(images[role][ep.index], cam.width, cam.height)
            t0 = time.perf_counter()
            est = search_pose(target, lambda q: cam.render(act, q, cfg.batch_size), collide, db_poses, db_desc,
                              scfg, metric=metric, descriptor_model=desc_model,
                              coarse_render_fn=coarse_render, coarse_metric=coarse_metric, coarse_bank=bank)
            t_total += time.perf_counter() - t0
            T_world = to_metric(W_from_S, cam.rig.T_world_cam(np.array([[est.x, est.y, est.yaw]]))[0])
            world = matrix_to_pose2d(T_world)
            truth = ep.start if role == "start" else ep.goal
            pos_err, yaw_err = pose_error(world, (truth.x, truth.y, truth.yaw))
            t = k * 1_000_000_000
            w.write("/localize/estimates", pb.PoseEstimate(
                timestamp=timestamp(t), episode=ep.index, role=role,
                estimate=pb.Pose2D(x=est.x, y=est.y, yaw=est.yaw), truth=truth, loss=est.loss,
                confidence=est.confidence, position_error_m=pos_err, yaw_error_deg=yaw_err, trials=est.trials,
                pe_success=bool(pos_err <= radius and yaw_err <= cfg.yaw_threshold_deg)), t)
            best = cam.render(act, np.array([[est.x, est.y, est.yaw]]))[0]
            w.write("/localize/render", fx.compressed_image(fx.encode_png(best), "png", t,
                                                            f"episode/{ep.index}/{role}"), t)
            advance()
    ctx.record_timing("search_s_per_query", t_total / max(1, len(queries)))


def scene_name(ctx: StageContext) -> str:
    """The name of the stage's ``scene`` input (``large`` gets the 1 m success radius)."""
    with ctx.open_input("scene") as r:
        return str(r.first("/scene/info", pb.SceneInfo).name)


def success_radius(ctx: StageContext, configured: float | None) -> float:
    """The configured success radius, or the paper's: 1.0 m on ``large``, else 0.5 m."""
    return configured if configured is not None else (1.0 if scene_name(ctx) == "large" else 0.5)


def read_estimates(reader: McapReader) -> dict[tuple[int, str], Any]:
    """``{(episode, role): PoseEstimate message}``."""
    return {(m.episode, m.role): m for m in reader.read_all("/localize/estimates", pb.PoseEstimate)}

