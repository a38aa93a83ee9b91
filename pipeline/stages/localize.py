"""``localize``: find each episode's start and goal image in the splat (GSplatVNM eq. 2, Optuna TPE).

The search runs in the splat's metric frame. Errors against ground truth (for PE-SR) go through the SfM
alignment to the true camera centres, which the pipeline itself never uses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from pipeline.config import FIXED, check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.geometry import matrix_to_pose2d
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, timestamp, timestamp_ns
from pipeline.io.schemas import pb
from pipeline.stages.common import ROBOT_RADIUS, resize_rgb
from pipeline.stages.splat import load_splat, to_metric

if TYPE_CHECKING:
    from pipeline.nav.posesearch import PoseSearchConfig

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


def _search() -> PoseSearchConfig:
    # The stage runs the coarse-to-fine lattice sweep before TPE (grid_spacing 0.5 m); the library's default
    # (0: off) is the paper's pure TPE search, which its tests and benchmarks measure.
    from pipeline.nav.posesearch import PoseSearchConfig

    return PoseSearchConfig(grid_spacing=0.5)


@dataclass(frozen=True)
class LocalizeConfig:
    """Args:
    search: the pose search (:class:`pipeline.nav.posesearch.PoseSearchConfig`): ``n_trials`` (renders per
        query: TPE trials incl. retrieval seeds and local refinement), ``batch_size`` (trials rendered
        together), ``n_seeds`` (DB images enqueued by retrieval; 0 = the paper's pure TPE), ``refine_fraction``
        (share of the trials spent on local refinement; 0 = pure TPE), ``grid_spacing`` (lattice step, m, of the
        coarse-to-fine sweep run before TPE: 0.5 here; 0 = off, the paper's search and the library's default),
        ``grid_yaws``, ``grid_keep``... Set by the stage: ``seed`` (from ``seed``).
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
                         "sfm": Dep("sfm"), **({} if cfg.log else {"scene": Dep("scene")})},
       topics=LOCALIZE_TOPICS, code=("pipeline.nav", "pipeline.splat"), libs=("numpy", "torch", "optuna", "numba"),
       external=_external, description="start/goal pose search in the splat (perceptual loss + collision, TPE)")
def localize_stage(ctx: StageContext, cfg: LocalizeConfig) -> None:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    from pipeline.nav.posesearch import pose_error
    from pipeline.stages.explore import read_explore

    with ctx.open_input("sfm") as r:
        W_from_S = world_from_splat(r)
    with ctx.open_input("explore") as r:
        ex = read_explore(r)
    with ctx.open_input("episodes") as r:
        episodes = r.read_all("/episodes", pb.Episode)
        images = {role: {int(m.frame_id.split("/")[1]): fx.decode_image(m, f"{r.path}: topic '/episodes/{role}_image'")
                         for m in r.read_all(f"/episodes/{role}_image", CompressedImage)}
                  for role in ("start", "goal")}
    radius = success_radius(ctx, cfg.success_radius)
    queries = [(ep, role) for ep in episodes for role in ("start", "goal")]
    with ctx.open_input("splat") as r:
        searcher = pose_searcher(r, ex, cfg, coarse=bool(queries))
    if searcher.bank is not None:
        ctx.record_timing("coarse_bank_s", searcher.bank_seconds)
        ctx.log(f"coarse lattice: {len(searcher.bank.poses)} poses, {searcher.bank.nbytes / 2**20:.0f} MiB of "
                f"features, {searcher.bank_seconds:.1f} s")
    cam, act = searcher.cam, searcher.act
    t_total = 0.0
    with ctx.writer() as w, ctx.progress(len(queries), "localize") as advance:
        for k, (ep, role) in enumerate(queries):
            t0 = time.perf_counter()
            est = searcher.search(images[role][ep.index])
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


@dataclass
class PoseSearcher:
    """The pose search over one splat, set up once for any number of query images: the fine and coarse
    renderers, the perceptual metrics, the DB descriptors (retrieval seeds), the collision test and the coarse
    lattice (:func:`pipeline.nav.posesearch.build_coarse_bank`). Used by ``localize`` for the episodes' start
    and goal images and by the ``gsplatvnm-replan`` rollouts to re-localise the robot's current view."""

    cam: SplatCamera
    coarse_cam: SplatCamera
    act: Any  # the activated splat
    metric: Any
    desc_model: Any
    coarse_metric: Any
    collide: Any
    db_poses: NDArray[np.float64]
    db_desc: NDArray[np.float64]
    scfg: Any  # PoseSearchConfig
    batch_size: int
    bank: Any = None  # CoarseBank | None
    bank_seconds: float = 0.0

    def search(self, rgb: NDArray[np.uint8], seed: int | None = None) -> Any:
        """The :class:`pipeline.nav.posesearch.PoseEstimate` (splat frame) of one (H, W, 3) image, searched
        with the localize settings (``seed`` replaces their sampler seed)."""
        from pipeline.nav.posesearch import search_pose

        target = resize_rgb(rgb, self.cam.width, self.cam.height)
        scfg = self.scfg if seed is None else replace(self.scfg, seed=int(seed))
        return search_pose(target, lambda q: self.cam.render(self.act, q, self.batch_size), self.collide,
                           self.db_poses, self.db_desc, scfg, metric=self.metric, descriptor_model=self.desc_model,
                           coarse_render_fn=self._coarse_render, coarse_metric=self.coarse_metric,
                           coarse_bank=self.bank)

    def _coarse_render(self, q: NDArray[np.float64]) -> NDArray[np.uint8]:
        return self.coarse_cam.render(self.act, q, 2 * self.batch_size)


def pose_searcher(splat: McapReader, explore: dict[str, Any], cfg: LocalizeConfig, coarse: bool = True) -> PoseSearcher:
    """Set up the pose search of ``cfg`` over a splat artefact and its exploration DB.

    Args:
        splat: the open splat artefact.
        explore: :func:`pipeline.stages.explore.read_explore` of the DB the splat was trained on.
        cfg: the localize settings.
        coarse: build the coarse lattice now (when ``cfg.search.grid_spacing`` > 0).
    """
    from pipeline.nav.perceptual import EfficientNetPerceptual, PerceptualConfig
    from pipeline.nav.posesearch import build_coarse_bank, make_collision_fn

    model = load_splat(splat)
    cam = splat_camera(splat, cfg, cfg.render_scale)
    coarse_cam = splat_camera(splat, cfg, cfg.coarse_scale)
    t_db, T_db = splat_cameras(splat)
    metric = _metric(cfg)
    idx = {int(t): i for i, t in enumerate(explore["t_ns"])}
    db_rgb = np.stack([resize_rgb(explore["rgb"][idx[int(t)]], cam.width, cam.height) for t in t_db])
    db_poses = np.array([matrix_to_pose2d(T) for T in T_db])
    desc_model = metric if isinstance(metric, EfficientNetPerceptual) else EfficientNetPerceptual()
    db_desc = np.concatenate([desc_model.descriptor(db_rgb[i:i + 16]) for i in range(0, len(db_rgb), 16)])
    ells = ellipsoids(model, cfg.confidence_scale, cfg.opacity_min)
    collide = make_collision_fn(ells.in_band(0.1, 1.2), cam.rig.height, cfg.robot_radius)
    scfg = replace(cfg.search, seed=cfg.seed)
    coarse_metric = EfficientNetPerceptual(PerceptualConfig(size=(cfg.coarse_height, cfg.coarse_width)))
    out = PoseSearcher(cam=cam, coarse_cam=coarse_cam, act=model.activated(), metric=metric, desc_model=desc_model,
                       coarse_metric=coarse_metric, collide=collide, db_poses=db_poses, db_desc=db_desc, scfg=scfg,
                       batch_size=scfg.batch_size)
    if coarse and scfg.grid_spacing > 0:  # the coarse lattice is the same for every query: render it once
        t0 = time.perf_counter()
        out.bank = build_coarse_bank(out._coarse_render, coarse_metric, collide, db_poses, scfg)
        out.bank_seconds = time.perf_counter() - t0
    return out


def scene_name(ctx: StageContext) -> str:
    """The name of the stage's ``scene`` input (``large`` gets the 1 m success radius)."""
    with ctx.open_input("scene") as r:
        return str(r.first("/scene/info", pb.SceneInfo).name)


def success_radius(ctx: StageContext, configured: float | None) -> float:
    """The configured success radius, or the paper's: 1.0 m on ``large``, else 0.5 m (0.5 m without a scene)."""
    if configured is not None:
        return configured
    return 1.0 if "scene" in ctx.inputs and scene_name(ctx) == "large" else 0.5


def read_estimates(reader: McapReader) -> dict[tuple[int, str], Any]:
    """``{(episode, role): PoseEstimate message}``."""
    return {(m.episode, m.role): m for m in reader.read_all("/localize/estimates", pb.PoseEstimate)}

