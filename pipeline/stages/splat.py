"""``splat``: train a 3D Gaussian Splatting map from the SfM poses and points, in metres (odometry scale)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.artefacts.explore import read_explore
from pipeline.artefacts.sfm import read_sfm
from pipeline.artefacts.splat import COMPACT, PLY, TOPICS, write_splat
from pipeline.config import FIXED, check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError, InputError
from pipeline.geometry import to_metric
from pipeline.io.images import resize_rgb
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb

if TYPE_CHECKING:
    from pipeline.splat.train import TrainConfig
_WALL_CLOCK = ("elapsed_s",)  # curve keys that are wall-clock timings (kept out of the deterministic MCAP)


def _train() -> TrainConfig:
    # The library's defaults are gsplat's GPU schedule (3000 steps, SH degree 3); the stage's are the CPU budget:
    # 4000 steps, SH degree 1, a faster MCMC growth to reach the budget within them, held-out views every 500.
    # 4000, not 3000: by a rule fixed before the runs, on val-0/300 and val-1/300 it found 63 of 80 start/goal
    # queries against 60 (5 gained, 2 lost; McNemar p = 0.45, within noise), PE-SR 25 against 24 of 40 episodes,
    # +0.6 dB held out on both, at about 1.4 times the training time. datasets/results/iterations-2026-12-25.
    # cap_max is the ceiling of the capacity rule (CapacityConfig), not the budget itself.
    # opacity_reg 0.003, not gsplat's 0.01: chosen on val-wide-0/300, where 0.01 gave 28.67 dB held out and 0.003
    # 28.98 dB with a fifth fewer blends per pixel in the pose search's renders; the L1 pull on opacity leaves a
    # haze of large faint Gaussians (0.05: 27.23 dB, a fifth more blends). datasets/results/opacity-reg-2026-12-25.
    from pipeline.splat.train import TrainConfig

    return TrainConfig(iterations=4000, sh_degree=1, cap_max=200_000, mcmc_grow_factor=1.3, eval_every=500,
                       opacity_reg=0.003)


BACKENDS = ("auto", "cpu", "torch", "gsplat")


@dataclass(frozen=True)
class CapacityConfig:
    """The Gaussian budget from the mapped area (the rule: :mod:`pipeline.splat.capacity`).

    Args:
    per_m2: Gaussians per m² of mapped area (floor cells holding SfM points); 0 switches the rule off and
        the budget is ``train.cap_max``.
    min_cap: the smallest budget the rule gives (a tiny floor still gets a usable map).
    cell_m: side of the floor grid's cells (m).
    min_points: SfM points a cell needs to count as mapped (one stray point does not map a cell).

    ``train.cap_max`` stays the ceiling: the budget is ``min(max(per_m2 * area, min_cap), train.cap_max)``.
    1000 per m² (at 3000 iterations, the default then) was chosen on val-wide-0/300 (108 m² mapped of a 211 m²
    floor): 107,750 Gaussians, 28.67 dB held out, where 750 per m² gave 28.20 dB and at 2000 iterations 27.57 dB,
    and the old fixed 20,000 gave 26.43 dB (datasets/results/capacity-2026-12-24).
    """

    per_m2: float = 1000.0
    min_cap: int = 5_000
    cell_m: float = 0.5
    min_points: int = 3

    def __post_init__(self) -> None:
        check_range("splat", "capacity.per_m2", self.per_m2, 0.0, 1e6)
        check_range("splat", "capacity.min_cap", self.min_cap, 100, 10_000_000)
        check_range("splat", "capacity.cell_m", self.cell_m, 0.05, 10.0)
        check_range("splat", "capacity.min_points", self.min_points, 1, 1_000_000)


@dataclass(frozen=True)
class SplatStageConfig:
    """Args:
    train_scale: images are resized by this factor for training (and the intrinsics with them).
    train: the optimisation (:class:`pipeline.splat.train.TrainConfig`): ``iterations``, ``cap_max`` (the
        Gaussian budget), ``sh_degree``, ``strategy`` (mcmc: fixed budget, predictable CPU cost; default: 3DGS
        densification), ``backend`` (auto: gsplat on CUDA, else our CPU kernels | cpu | torch | gsplat),
        ``holdout_every``... Set by the stage: ``seed`` (from ``seed``) and, from ``iterations``, the SH
        schedule and the refinement window (``sh_degree_interval``, ``refine_start_iter``,
        ``refine_stop_iter``).
    capacity: the Gaussian budget from the mapped area (:class:`CapacityConfig`, the rule in
        :mod:`pipeline.splat.capacity`):
        ``per_m2`` Gaussians per m² of floor the SfM points cover, at least ``min_cap``, at most
        ``train.cap_max``; ``per_m2 = 0`` trains ``train.cap_max`` Gaussians whatever the floor.
    seed: RNG seed.
    """

    train_scale: float = 0.5
    train: TrainConfig = field(
        default_factory=_train,
        metadata={FIXED: ("seed", "sh_degree_interval", "refine_start_iter", "refine_stop_iter")})
    capacity: CapacityConfig = field(default_factory=CapacityConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        t = self.train
        check_range("splat", "train.iterations", t.iterations, 1, 1_000_000)
        check_range("splat", "train.cap_max", t.cap_max, 100, 10_000_000)
        check_range("splat", "train.sh_degree", t.sh_degree, 0, 3)
        check_range("splat", "train.opacity_reg", t.opacity_reg, 0.0, 10.0)
        check_range("splat", "train_scale", self.train_scale, 0.05, 1.0)
        if t.backend not in BACKENDS:
            raise ConfigError(f"splat.train.backend: {t.backend!r} is not one of {', '.join(BACKENDS)}")

    def train_config(self, cap_max: int | None = None) -> TrainConfig:
        """The training config the stage runs: ``train`` with the seed, the schedule set from ``iterations`` and
        the budget ``cap_max`` (default ``train.cap_max``; the stage passes the capacity rule's)."""
        t = self.train
        return dataclasses.replace(t, seed=self.seed, cap_max=t.cap_max if cap_max is None else int(cap_max),
                                   sh_degree_interval=max(1, t.iterations // (t.sh_degree + 2)),
                                   refine_start_iter=min(500, t.iterations // 4),
                                   refine_stop_iter=int(t.iterations * 0.8))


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
       resources=lambda cfg: {"num_cpus": 1, "num_gpus": 1} if cfg.train.backend == "gsplat" else {"num_cpus": 1},
       description="3D Gaussian Splatting from SfM (metric frame), standard 3DGS PLY sidecar, held-out metrics")
def splat_stage(ctx: StageContext, cfg: SplatStageConfig) -> None:
    import torch

    from pipeline.splat.capacity import budget, mapped_area_m2
    from pipeline.splat.model import drop_invisible
    from pipeline.splat.ply import storage_report, write_compact, write_ply
    from pipeline.splat.train import train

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
    c = cfg.capacity
    area = mapped_area_m2(xyz, c.cell_m, c.min_points)
    tcfg = cfg.train_config(budget(area, c.per_m2, c.min_cap, cfg.train.cap_max))
    with ctx.progress(tcfg.iterations, "splat training") as advance:
        res = train(images, viewmats, Ks, xyz.astype(np.float32), sf.rgb, tcfg,
                    on_step=lambda *a, **k: advance(), perceptual=_perceptual_fn())
    ply = ctx.path(PLY)
    model, invisible = drop_invisible(res.model)  # opacity < 1/255: in no render, so not in the PLY either
    write_ply(model, ply)
    gsc = ctx.path(COMPACT)
    write_compact(model, gsc)
    rep = storage_report(model)
    info = pb.SplatInfo(
        timestamp=timestamp(0), num_gaussians=model.num_gaussians, sh_degree=model.sh_degree,
        ply_bytes=rep.ply_bytes, compact_bytes=rep.compact_bytes,
        iterations=tcfg.iterations, heldout_psnr=float(res.eval.get("psnr", float("nan"))),
        heldout_ssim=float(res.eval.get("ssim", float("nan"))), backend=tcfg.backend,
    )
    ctx.record_timing("train_s", res.elapsed_s)
    curve = [{"step": row["step"], **{k: float(v) for k, v in row.items() if k not in ("step", *_WALL_CLOCK)
                                       and not k.startswith("t_") and isinstance(v, (int, float))}}
             for row in res.curve]
    eval_curve = [{"step": row["step"], **{k: float(v) for k, v in row.items() if k not in ("step", *_WALL_CLOCK)}}
                  for row in res.eval_curve]
    heldout = [(int(times[i]), res.renders[j], images[i]) for j, i in enumerate(res.test_indices)]
    with ctx.writer() as w:
        write_splat(w, ply, gsc, info, K, W, H, list(zip(times, T_metric, strict=True)), curve, eval_curve, heldout,
                    {"train_config": dataclasses.asdict(tcfg),
                     "capacity": {"mapped_area_m2": area, "cap_max": tcfg.cap_max, "invisible_dropped": invisible,
                                  "rule": dataclasses.asdict(cfg.capacity)},
                     "heldout": {k: v for k, v in res.eval.items() if isinstance(v, (int, float, str))}})
    ctx.log(f"{model.num_gaussians} Gaussians (budget {tcfg.cap_max}, {area:.0f} m2 mapped, {invisible} invisible "
            f"dropped), held-out PSNR "
            f"{info.heldout_psnr:.2f} dB SSIM {info.heldout_ssim:.3f} "
            f"perceptual {res.eval.get('perceptual', float('nan')):.3f}, "
            f"{res.elapsed_s:.0f} s, PLY {rep.ply_bytes / 1e6:.1f} MB")

