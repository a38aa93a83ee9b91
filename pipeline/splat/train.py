"""3DGS training loop (Splatfacto-like schedule) on posed images, CPU-first.

Entry point: :func:`train`. Loss ``(1 - ssim_lambda) L1 + ssim_lambda (1 - SSIM)`` (plus, for MCMC, the
opacity and scale L1 regularisers), one image per step drawn from a seeded per-epoch permutation of the
training views, one Adam per parameter (eps 1e-15), means learning rate decaying exponentially to
``means_lr_final`` and scaled by the scene extent, SH degree ramp
``min(step // sh_degree_interval, sh_degree)``. Every ``holdout_every``-th image (index 0, 8, 16, ...) is
held out for evaluation.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from pipeline.errors import ConfigError
from pipeline.splat.metrics import PerceptualFn, image_metrics, psnr, ssim
from pipeline.splat.model import PARAM_NAMES, GaussianModel, activate, init_from_points
from pipeline.splat.rasterize import rasterization
from pipeline.splat.strategy import DefaultStrategy, MCMCStrategy


class TrainConfigError(ConfigError):
    """Invalid training configuration or training inputs (the message names the field)."""


@dataclass(frozen=True)
class TrainConfig:
    """Training configuration (defaults: Splatfacto / gsplat ``simple_trainer`` learning rates).

    Attributes:
        iterations: optimisation steps.
        sh_degree: final SH degree (0..3).
        sh_degree_interval: raise the active SH degree every this many steps.
        strategy: ``"mcmc"`` (fixed budget, default for CPU) or ``"default"`` (3DGS densification).
        cap_max: Gaussian budget for both strategies (MCMC cap; "default" grows only the highest-gradient
            candidates beyond it; also the maximum number of initial points).
        init_opacity: initial opacity (None = 0.1 for "default", 0.5 for "mcmc").
        init_scale: multiplier of the k-NN initial scale.
        ssim_lambda: weight of the D-SSIM term.
        means_lr: initial means learning rate (times ``scene_scale``).
        means_lr_final: final means learning rate (times ``scene_scale``), exponential decay.
        scales_lr: log-scale learning rate.
        quats_lr: quaternion learning rate.
        opacities_lr: opacity-logit learning rate.
        sh0_lr: DC SH learning rate.
        shN_lr: higher-order SH learning rate.
        opacity_reg: MCMC opacity L1 regulariser weight (used with strategy "mcmc" only).
        scale_reg: MCMC scale L1 regulariser weight (used with strategy "mcmc" only).
        refine_start_iter: first step (exclusive) of densification / relocation.
        refine_stop_iter: last step of densification / relocation.
        refine_every: densification / relocation period.
        reset_every: opacity reset period ("default" only).
        prune_opa: opacity pruning threshold ("default" only).
        grow_grad2d: screen-gradient densification threshold ("default" only).
        grow_scale3d: duplicate/split scale threshold x scene_scale ("default" only).
        prune_scale3d: world-size pruning threshold x scene_scale ("default" only).
        noise_lr: MCMC position-noise multiplier.
        min_opacity: MCMC dead-Gaussian threshold.
        mcmc_grow_factor: MCMC growth per refinement (1.05 = +5 %, gsplat; larger reaches the cap sooner).
        eval_every: evaluate the held-out views every this many steps (0 = only before and after training).
        holdout_every: hold out image indices divisible by this (0 = no held-out set).
        background: RGB background in [0, 1].
        near_plane: near clipping distance.
        seed: seed of every RNG used (init, view order, strategies).
        backend: rasterizer backend ("auto" | "torch" | "cpu" | "gsplat").
    """

    iterations: int = 3000
    sh_degree: int = 3
    sh_degree_interval: int = 1000
    strategy: str = "mcmc"
    cap_max: int = 20_000
    init_opacity: float | None = None
    init_scale: float = 1.0
    ssim_lambda: float = 0.2
    means_lr: float = 1.6e-4
    means_lr_final: float = 1.6e-6
    scales_lr: float = 5e-3
    quats_lr: float = 1e-3
    opacities_lr: float = 5e-2
    sh0_lr: float = 2.5e-3
    shN_lr: float = 2.5e-3 / 20
    opacity_reg: float = 0.01
    scale_reg: float = 0.01
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    refine_every: int = 100
    reset_every: int = 3000
    prune_opa: float = 0.005
    grow_grad2d: float = 0.0002
    grow_scale3d: float = 0.01
    prune_scale3d: float = 0.1
    noise_lr: float = 5e5
    min_opacity: float = 0.005
    mcmc_grow_factor: float = 1.05
    eval_every: int = 0
    holdout_every: int = 8
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    near_plane: float = 0.01
    seed: int = 0
    backend: str = "auto"

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise TrainConfigError(f"TrainConfig.iterations must be >= 0, got {self.iterations}")
        if not 0 <= self.sh_degree <= 3:
            raise TrainConfigError(f"TrainConfig.sh_degree must be in 0..3, got {self.sh_degree}")
        if self.sh_degree_interval <= 0:
            raise TrainConfigError(
                f"TrainConfig.sh_degree_interval must be > 0, got {self.sh_degree_interval}"
            )
        if self.strategy not in ("mcmc", "default"):
            raise TrainConfigError(f"TrainConfig.strategy must be 'mcmc' or 'default', got {self.strategy!r}")
        if self.cap_max <= 0:
            raise TrainConfigError(f"TrainConfig.cap_max must be > 0, got {self.cap_max}")
        if self.init_opacity is not None and not 0.0 < self.init_opacity < 1.0:
            raise TrainConfigError(f"TrainConfig.init_opacity must be in (0, 1), got {self.init_opacity}")
        if not 0.0 <= self.ssim_lambda <= 1.0:
            raise TrainConfigError(f"TrainConfig.ssim_lambda must be in [0, 1], got {self.ssim_lambda}")
        for name in (
            "means_lr",
            "means_lr_final",
            "scales_lr",
            "quats_lr",
            "opacities_lr",
            "sh0_lr",
            "shN_lr",
        ):
            if getattr(self, name) < 0:
                raise TrainConfigError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.means_lr > 0 and self.means_lr_final <= 0:
            raise TrainConfigError("TrainConfig.means_lr_final must be > 0 when means_lr > 0")
        if self.eval_every < 0 or self.holdout_every < 0 or self.holdout_every == 1:
            raise TrainConfigError("TrainConfig.eval_every must be >= 0 and holdout_every 0 or >= 2")
        if len(self.background) != 3:
            raise TrainConfigError(f"TrainConfig.background must have 3 values, got {self.background}")
        if self.backend not in ("auto", "torch", "cpu", "gsplat"):
            raise TrainConfigError(f"TrainConfig.backend must be auto|torch|cpu|gsplat, got {self.backend!r}")
        self.make_strategy()  # validates the strategy fields

    def make_strategy(self) -> DefaultStrategy | MCMCStrategy:
        """Strategy object for this configuration.

        Returns:
            A :class:`DefaultStrategy` or :class:`MCMCStrategy`.
        """
        if self.strategy == "default":
            return DefaultStrategy(
                prune_opa=self.prune_opa,
                grow_grad2d=self.grow_grad2d,
                grow_scale3d=self.grow_scale3d,
                prune_scale3d=self.prune_scale3d,
                refine_start_iter=self.refine_start_iter,
                refine_stop_iter=self.refine_stop_iter,
                refine_every=self.refine_every,
                reset_every=self.reset_every,
                cap_max=self.cap_max,
            )
        return MCMCStrategy(
            cap_max=self.cap_max,
            noise_lr=self.noise_lr,
            refine_start_iter=self.refine_start_iter,
            refine_stop_iter=self.refine_stop_iter,
            refine_every=self.refine_every,
            min_opacity=self.min_opacity,
            grow_factor=self.mcmc_grow_factor,
        )


@dataclass(frozen=True)
class TrainResult:
    """Outcome of :func:`train`.

    Attributes:
        model: the trained splat.
        curve: one dict per step: step, loss, l1, ssim, psnr (training view), n_gaussians, sh_degree,
            lr_means, elapsed_s, and the step's phase times t_render_ms (rasterizer forward), t_loss_ms,
            t_backward_ms (autograd, rasterizer backward included), t_update_ms (Adam + strategy).
        eval: held-out metrics after training: ``psnr``, ``ssim`` (means), optional ``perceptual``,
            ``initial_psnr``, ``initial_ssim`` (before training), ``per_view`` list, ``n_views``; empty
            without a held-out set.
        eval_curve: held-out means at every evaluation: dicts with step, psnr, ssim[, perceptual].
        renders: (M, H, W, 3) uint8 final renders of the held-out views (M may be 0).
        test_indices: indices of the held-out images.
        train_indices: indices of the training images.
        elapsed_s: wall time of the optimisation loop (excluding evaluation).
        strategy_events: one dict per step where the strategy changed something (step + counts: duplicated,
            split, pruned, reset for "default"; relocated, added for "mcmc").
    """

    model: GaussianModel
    curve: list[dict[str, float]]
    eval: dict[str, Any]
    eval_curve: list[dict[str, float]]
    renders: NDArray[np.uint8]
    test_indices: list[int]
    train_indices: list[int]
    elapsed_s: float
    strategy_events: list[dict[str, int]] = field(default_factory=list)


def split_views(n_images: int, holdout_every: int) -> tuple[list[int], list[int]]:
    """Train / held-out split: every ``holdout_every``-th index (0, k, 2k, ...) is held out.

    Args:
        n_images: number of images.
        holdout_every: hold-out period (0 = none).

    Returns:
        ``(train_indices, test_indices)``.

    Raises:
        TrainConfigError: if no training image would remain.
    """
    test = list(range(0, n_images, holdout_every)) if holdout_every > 0 and n_images > 1 else []
    train = [i for i in range(n_images) if i not in set(test)]
    if not train:
        raise TrainConfigError(f"no training images left: {n_images} images, holdout_every={holdout_every}")
    return train, test


def scene_scale_from_cameras(viewmats: torch.Tensor) -> float:
    """gsplat's scene scale: 1.1 x the largest camera-centre distance from their mean (1.0 if degenerate).

    Args:
        viewmats: (N, 4, 4) world->camera.

    Returns:
        Scene scale in world units.
    """
    c2w = torch.linalg.inv(viewmats.to(torch.float64))
    centres = c2w[:, :3, 3]
    r = float((centres - centres.mean(dim=0)).norm(dim=1).max()) * 1.1 if centres.shape[0] > 1 else 0.0
    return r if r > 1e-9 else 1.0


def _check_inputs(images: NDArray[np.uint8], viewmats: Any, Ks: Any) -> tuple[torch.Tensor, torch.Tensor]:
    if (
        not isinstance(images, np.ndarray)
        or images.dtype != np.uint8
        or images.ndim != 4
        or images.shape[-1] != 3
    ):
        desc = f"{images.dtype} {images.shape}" if isinstance(images, np.ndarray) else type(images).__name__
        raise TrainConfigError(f"images must be a uint8 array of shape (N, H, W, 3), got {desc}")
    n = images.shape[0]
    vm = torch.as_tensor(np.asarray(viewmats), dtype=torch.float32)
    kk = torch.as_tensor(np.asarray(Ks), dtype=torch.float32)
    if vm.shape != (n, 4, 4):
        raise TrainConfigError(f"viewmats must have shape ({n}, 4, 4), got {tuple(vm.shape)}")
    if kk.shape != (n, 3, 3):
        raise TrainConfigError(f"Ks must have shape ({n}, 3, 3), got {tuple(kk.shape)}")
    if not (torch.isfinite(vm).all() and torch.isfinite(kk).all()):
        raise TrainConfigError("viewmats / Ks contain non-finite values")
    return vm, kk


def _rasterize(
    params: Mapping[str, torch.Tensor],
    sh_degree: int,
    vm: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    bg: torch.Tensor,
    cfg: TrainConfig,
) -> tuple[torch.Tensor, dict[str, Any]]:
    act = activate(params, sh_degree)
    renders, _alphas, meta = rasterization(
        act["means"],
        act["quats"],
        act["scales"],
        act["opacities"],
        act["colors"],
        vm[None],
        K[None],
        width,
        height,
        sh_degree=sh_degree,
        near_plane=cfg.near_plane,
        backgrounds=bg[None],
        render_mode="RGB",
        backend=cfg.backend,
    )
    meta = dict(meta)
    meta.setdefault("width", width)
    meta.setdefault("height", height)
    meta.setdefault("n_cameras", 1)
    return renders[0], meta


def _evaluate(
    params: Mapping[str, torch.Tensor],
    sh_degree: int,
    images: torch.Tensor,
    vms: torch.Tensor,
    Ks: torch.Tensor,
    idx: list[int],
    bg: torch.Tensor,
    cfg: TrainConfig,
    perceptual: PerceptualFn | None,
) -> tuple[dict[str, Any], NDArray[np.uint8]]:
    per_view: list[dict[str, float]] = []
    renders: list[NDArray[np.uint8]] = []
    h, w = images.shape[1:3]
    with torch.no_grad():
        for i in idx:
            img, _ = _rasterize(params, sh_degree, vms[i], Ks[i], w, h, bg, cfg)
            img = img.clamp(0.0, 1.0)
            m = image_metrics(img, images[i].to(torch.float32) / 255.0, perceptual)
            per_view.append({"index": float(i), **m})
            renders.append((img * 255.0 + 0.5).to(torch.uint8).numpy())
    out: dict[str, Any] = {"n_views": len(idx), "per_view": per_view}
    for key in ("psnr", "ssim", "perceptual"):
        vals = [v[key] for v in per_view if key in v]
        if vals:
            out[key] = float(np.mean(vals))
    arr = np.stack(renders) if renders else np.zeros((0, h, w, 3), np.uint8)
    return out, arr


def train(
    images: NDArray[np.uint8],
    viewmats: NDArray[np.floating[Any]] | torch.Tensor,
    Ks: NDArray[np.floating[Any]] | torch.Tensor,
    init_xyz: NDArray[np.floating[Any]],
    init_rgb: NDArray[Any],
    cfg: TrainConfig,
    on_step: Callable[[dict[str, float]], None] | None = None,
    perceptual: PerceptualFn | None = None,
) -> TrainResult:
    """Fit a Gaussian splat to posed images.

    Args:
        images: (N, H, W, 3) uint8 RGB images.
        viewmats: (N, 4, 4) world->camera (OpenCV) transforms, ``inv(T_world_cam)``.
        Ks: (N, 3, 3) intrinsics.
        init_xyz: (P, 3) initial points (e.g. SfM points), world frame.
        init_rgb: (P, 3) their colours (uint8 or float in [0, 1]).
        cfg: training configuration.
        on_step: called after every step with that step's curve dict (progress reporting).
        perceptual: optional perceptual distance used in the held-out evaluation.

    Returns:
        A :class:`TrainResult`.

    Raises:
        TrainConfigError: bad image/camera arrays or no training views.
        GaussianModelError: bad initial points.
    """
    vms, kks = _check_inputs(images, viewmats, Ks)
    n_img, height, width = images.shape[:3]
    train_idx, test_idx = split_views(n_img, cfg.holdout_every)
    imgs = torch.from_numpy(np.ascontiguousarray(images))  # uint8; converted per view (memory)
    bg = torch.tensor(cfg.background, dtype=torch.float32)
    scene_scale = scene_scale_from_cameras(vms[train_idx])

    init_opa = cfg.init_opacity if cfg.init_opacity is not None else (0.5 if cfg.strategy == "mcmc" else 0.1)
    model0 = init_from_points(
        init_xyz,
        init_rgb,
        cfg.sh_degree,
        init_scale=cfg.init_scale,
        init_opacity=init_opa,
        max_points=cfg.cap_max,
        seed=cfg.seed,
    )
    params: dict[str, nn.Parameter] = {k: nn.Parameter(v.clone()) for k, v in model0.tensors().items()}
    lrs = {
        "means": cfg.means_lr * scene_scale,
        "log_scales": cfg.scales_lr,
        "quats": cfg.quats_lr,
        "opacity_logits": cfg.opacities_lr,
        "sh0": cfg.sh0_lr,
        "shN": cfg.shN_lr,
    }
    optimizers: dict[str, torch.optim.Optimizer] = {
        k: torch.optim.Adam([params[k]], lr=lrs[k], eps=1e-15, fused=True) for k in PARAM_NAMES
    }
    gamma = (cfg.means_lr_final / cfg.means_lr) ** (1.0 / max(cfg.iterations, 1)) if cfg.means_lr > 0 else 1.0
    strategy = cfg.make_strategy()
    sstate = strategy.initialize_state(params["means"].shape[0], scene_scale, cfg.seed + 1)
    gen = torch.Generator().manual_seed(int(cfg.seed) + 2)

    def current_degree(step: int) -> int:
        return min(step // cfg.sh_degree_interval, cfg.sh_degree)

    eval_curve: list[dict[str, float]] = []

    def run_eval(step: int) -> tuple[dict[str, Any], NDArray[np.uint8]]:
        deg = current_degree(max(step - 1, 0))  # the degree the last optimisation step used
        ev, rend = _evaluate(params, deg, imgs, vms, kks, test_idx, bg, cfg, perceptual)
        eval_curve.append(
            {"step": float(step), **{k: ev[k] for k in ("psnr", "ssim", "perceptual") if k in ev}}
        )
        return ev, rend

    initial: dict[str, Any] = {}
    if test_idx:
        initial, _ = run_eval(0)

    curve: list[dict[str, float]] = []
    events: list[dict[str, int]] = []
    order: list[int] = []
    t0 = time.perf_counter()
    eval_time = 0.0
    for step in range(cfg.iterations):
        if not order:
            order = [train_idx[j] for j in torch.randperm(len(train_idx), generator=gen).tolist()]
        i = order.pop(0)
        deg = current_degree(step)
        ta = time.perf_counter()
        render, meta = _rasterize(params, deg, vms[i], kks[i], width, height, bg, cfg)
        tb = time.perf_counter()
        gt = imgs[i].to(torch.float32) / 255.0
        l1 = (render - gt).abs().mean()
        s = ssim(render, gt)
        loss = (1.0 - cfg.ssim_lambda) * l1 + cfg.ssim_lambda * (1.0 - s)
        if cfg.strategy == "mcmc":
            loss = loss + cfg.opacity_reg * torch.sigmoid(params["opacity_logits"]).abs().mean()
            loss = loss + cfg.scale_reg * torch.exp(params["log_scales"]).abs().mean()
        if not math.isfinite(float(loss.detach())):
            raise FloatingPointError(f"non-finite training loss at step {step}")
        strategy.step_pre_backward(meta)
        tc = time.perf_counter()
        loss.backward()
        td = time.perf_counter()
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        lr_means = optimizers["means"].param_groups[0]["lr"]
        if isinstance(strategy, DefaultStrategy):
            ev = strategy.step_post_backward(params, optimizers, sstate, step, meta)
        else:
            ev = strategy.step_post_backward(params, optimizers, sstate, step, lr_means)
        if any(ev.values()):
            events.append({"step": step, **ev})
        for g in optimizers["means"].param_groups:
            g["lr"] = g["lr"] * gamma
        te = time.perf_counter()
        with torch.no_grad():
            row = {
                "step": float(step),
                "loss": float(loss.detach()),
                "l1": float(l1),
                "ssim": float(s),
                "psnr": float(psnr(render.detach().clamp(0.0, 1.0), gt)),
                "n_gaussians": float(params["means"].shape[0]),
                "sh_degree": float(deg),
                "lr_means": float(lr_means),
                "elapsed_s": time.perf_counter() - t0 - eval_time,
                "t_render_ms": 1000.0 * (tb - ta),
                "t_loss_ms": 1000.0 * (tc - tb),
                "t_backward_ms": 1000.0 * (td - tc),
                "t_update_ms": 1000.0 * (te - td),
            }
        curve.append(row)
        if on_step is not None:
            on_step(row)
        if test_idx and cfg.eval_every > 0 and (step + 1) % cfg.eval_every == 0 and step + 1 < cfg.iterations:
            te = time.perf_counter()
            run_eval(step + 1)
            eval_time += time.perf_counter() - te
    elapsed = time.perf_counter() - t0 - eval_time

    final_eval: dict[str, Any] = {}
    renders = np.zeros((0, height, width, 3), np.uint8)
    if test_idx:
        final_eval, renders = run_eval(cfg.iterations)
        final_eval["initial_psnr"] = initial["psnr"]
        final_eval["initial_ssim"] = initial["ssim"]
    return TrainResult(
        model=GaussianModel.from_tensors(params),
        curve=curve,
        eval=final_eval,
        eval_curve=eval_curve,
        renders=renders,
        test_indices=test_idx,
        train_indices=train_idx,
        elapsed_s=elapsed,
        strategy_events=events,
    )
