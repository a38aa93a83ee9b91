"""``splat``: train a 3D Gaussian Splatting map from the SfM poses and points, in metres (odometry scale)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from pipeline.artefacts.explore import read_explore
from pipeline.artefacts.sfm import read_sfm
from pipeline.artefacts.splat import COMPACT, FRAME, METADATA, PLY, TOPICS
from pipeline.config import check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import InputError
from pipeline.geometry import to_metric
from pipeline.io import messages as fx
from pipeline.io.images import resize_rgb
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb

_WALL_CLOCK = ("elapsed_s",)  # curve keys that are wall-clock timings (kept out of the deterministic MCAP)


@dataclass(frozen=True)
class SplatStageConfig:
    """Args:
    iterations: optimisation steps.
    cap_max: Gaussian budget.
    sh_degree: final SH degree (0..3).
    strategy: mcmc (fixed budget, predictable CPU cost) or default (3DGS densification).
    train_scale: images are resized by this factor for training (and the intrinsics with them).
    backend: rasterizer: auto (gsplat on CUDA, else our CPU kernels) | cpu | torch | gsplat.
    holdout_every: every k-th image is held out for evaluation.
    seed: RNG seed.
    """

    iterations: int = 2000
    cap_max: int = 20_000
    sh_degree: int = 1
    strategy: Literal["mcmc", "default"] = "mcmc"
    train_scale: float = 0.5
    backend: Literal["auto", "cpu", "torch", "gsplat"] = "auto"
    holdout_every: int = 8
    mcmc_grow_factor: float = 1.3
    eval_every: int = 500
    seed: int = 0

    def __post_init__(self) -> None:
        check_range("splat", "iterations", self.iterations, 1, 1_000_000)
        check_range("splat", "cap_max", self.cap_max, 100, 10_000_000)
        check_range("splat", "sh_degree", self.sh_degree, 0, 3)
        check_range("splat", "train_scale", self.train_scale, 0.05, 1.0)


def _resize(rgb: np.ndarray, scale: float) -> tuple[np.ndarray, int, int]:
    n, h, w, _ = rgb.shape
    W, H = max(8, round(w * scale)), max(8, round(h * scale))
    if (W, H) == (w, h):
        return rgb, w, h
    return np.stack([resize_rgb(im, W, H) for im in rgb]), W, H


def _perceptual_fn() -> Any:
    """Held-out perceptual distance: EfficientNet-Lite0, LPIPS-style (the localisation loss), 0 = identical."""
    from pipeline.nav.perceptual import EfficientNetPerceptual

    metric = EfficientNetPerceptual()
    return lambda pred, gt: float(metric.distance(gt, pred[None])[0])


@stage("splat", config=SplatStageConfig, deps=lambda cfg: {"sfm": Dep("sfm"), "explore": Dep("explore")},
       topics=TOPICS, code=("pipeline.splat",), libs=("numpy", "torch", "numba"),
       resources=lambda cfg: {"num_cpus": 1, "num_gpus": 1} if cfg.backend == "gsplat" else {"num_cpus": 1},
       description="3D Gaussian Splatting from SfM (metric frame), standard 3DGS PLY sidecar, held-out metrics")
def splat_stage(ctx: StageContext, cfg: SplatStageConfig) -> None:
    import torch

    from pipeline.splat.ply import storage_report, write_compact, write_ply
    from pipeline.splat.train import TrainConfig, train

    torch.manual_seed(cfg.seed)
    with ctx.open_input("explore") as r:
        ex = read_explore(r)
    with ctx.open_input("sfm") as r:
        sf = read_sfm(r)
    idx = {int(t): i for i, t in enumerate(ex.t_ns)}
    times = sorted(sf.poses)
    if len(times) < 3:
        raise InputError(f"{ctx.input('sfm').mcap}: only {len(times)} registered images")
    if sf.rgb is None:
        raise InputError(f"{ctx.input('sfm').mcap}: topic '/sfm/points' has no colours")
    sel = [idx[t] for t in times]
    T_metric = np.stack([to_metric(sf.sim3, sf.poses[t]) for t in times])
    xyz = (sf.sim3[:3, :3] @ sf.xyz.astype(np.float64).T).T + sf.sim3[:3, 3]
    images, W, H = _resize(ex.images[sel], cfg.train_scale)
    K = sf.K.copy()
    K[0] *= W / sf.width
    K[1] *= H / sf.height
    viewmats = np.linalg.inv(T_metric).astype(np.float32)
    Ks = np.repeat(K[None].astype(np.float32), len(sel), axis=0)
    tcfg = TrainConfig(iterations=cfg.iterations, sh_degree=cfg.sh_degree, strategy=cfg.strategy,
                       cap_max=cfg.cap_max, seed=cfg.seed, backend=cfg.backend, holdout_every=cfg.holdout_every,
                       mcmc_grow_factor=cfg.mcmc_grow_factor, eval_every=cfg.eval_every,
                       sh_degree_interval=max(1, cfg.iterations // (cfg.sh_degree + 2)),
                       refine_start_iter=min(500, cfg.iterations // 4),
                       refine_stop_iter=int(cfg.iterations * 0.8))
    with ctx.progress(cfg.iterations, "splat training") as advance:
        res = train(images, viewmats, Ks, xyz.astype(np.float32), sf.rgb, tcfg,
                    on_step=lambda *a, **k: advance(), perceptual=_perceptual_fn())
    ply = ctx.path(PLY)
    write_ply(res.model, ply)
    gsc = ctx.path(COMPACT)
    write_compact(res.model, gsc)
    rep = storage_report(res.model)
    info = pb.SplatInfo(
        timestamp=timestamp(0), num_gaussians=res.model.num_gaussians, sh_degree=res.model.sh_degree,
        ply_bytes=rep.ply_bytes, compact_bytes=rep.compact_bytes,
        iterations=cfg.iterations, heldout_psnr=float(res.eval.get("psnr", float("nan"))),
        heldout_ssim=float(res.eval.get("ssim", float("nan"))), backend=cfg.backend,
    )
    ctx.record_timing("train_s", res.elapsed_s)
    with ctx.writer() as w:
        info.ply_sha256 = w.add_sidecar(PLY, ply, "application/x-ply")
        w.add_sidecar(COMPACT, gsc, "application/x-gsplatvnm-compact")
        w.write("/splat/info", info, 0)
        w.write("/camera/calibration", fx.camera_calibration(K, W, H, 0, "camera"), 0)
        for t, T in zip(times, T_metric, strict=True):
            w.write("/splat/cameras", fx.pose_in_frame(T, t, FRAME), t)
        for row in res.curve:
            step = int(row["step"])
            vals = {k: float(v) for k, v in row.items() if k not in ("step", *_WALL_CLOCK) and
                    not k.startswith("t_") and isinstance(v, (int, float))}
            w.write("/splat/train", pb.Scalars(timestamp=timestamp(step), step=step, values=vals), step)
        for row in res.eval_curve:
            step = int(row["step"])
            vals = {k: float(v) for k, v in row.items() if k not in ("step", *_WALL_CLOCK)}
            w.write("/splat/eval", pb.Scalars(timestamp=timestamp(step), step=step, values=vals), step)
        for j, i in enumerate(res.test_indices):
            t = int(times[i])
            w.write("/splat/heldout/render", fx.compressed_image(fx.encode_png(res.renders[j]), "png", t,
                                                                 f"heldout/{j}"), t)
            w.write("/splat/heldout/truth", fx.compressed_image(fx.encode_png(images[i]), "png", t,
                                                                f"heldout/{j}"), t)
        w.add_metadata(METADATA, {"frame": FRAME, "train_config": dataclasses.asdict(tcfg),
                                           "heldout": {k: v for k, v in res.eval.items()
                                                       if isinstance(v, (int, float, str))}})
    ctx.log(f"{res.model.num_gaussians} Gaussians, held-out PSNR {info.heldout_psnr:.2f} dB SSIM "
            f"{info.heldout_ssim:.3f} perceptual {res.eval.get('perceptual', float('nan')):.3f}, "
            f"{res.elapsed_s:.0f} s, PLY {rep.ply_bytes / 1e6:.1f} MB")

