"""End-to-end 3DGS training on a tiny synthetic scene (cpu backend, 48x36, ~300 Gaussians, 10 cameras)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from pipeline.geometry import intrinsics_from_fov, look_at
from pipeline.splat.model import GaussianModel, render, rgb_to_sh0
from pipeline.splat.ply import read_ply, write_ply
from pipeline.splat.train import TrainConfig, TrainConfigError, train

W, H = 48, 36


def make_scene(n: int = 300, n_cams: int = 10, seed: int = 0):
    """Random ground-truth splat, its renders from a ring of cameras, and noisy init points."""
    g = torch.Generator().manual_seed(seed)
    gt = GaussianModel(
        means=torch.rand(n, 3, generator=g) * 2 - 1,
        log_scales=torch.log(0.06 + 0.08 * torch.rand(n, 3, generator=g)),
        quats=torch.randn(n, 4, generator=g),
        opacity_logits=torch.full((n,), 1.5),
        sh0=rgb_to_sh0(torch.rand(n, 3, generator=g))[:, None],
        shN=torch.zeros(n, 0, 3),
    )
    K = intrinsics_from_fov(W, H, 60.0).astype(np.float32)
    vms = []
    for i in range(n_cams):
        a = 2 * math.pi * i / n_cams
        T = look_at([3.5 * math.cos(a), 3.5 * math.sin(a), 1.0 + 0.3 * math.sin(3 * a)], [0, 0, 0])
        vms.append(np.linalg.inv(T))
    viewmats = np.stack(vms).astype(np.float32)
    Ks = np.repeat(K[None], n_cams, axis=0)
    imgs, _ = render(gt, viewmats, Ks, W, H, backend="cpu")
    images = (imgs.numpy() * 255 + 0.5).astype(np.uint8)
    rng = np.random.default_rng(seed)
    xyz = gt.means.numpy() + rng.normal(0, 0.15, (n, 3))
    rgb = np.clip(gt.sh0[:, 0].numpy() * 0.28209479 + 0.5 + rng.normal(0, 0.2, (n, 3)), 0, 1)
    return images, viewmats, Ks, xyz, rgb


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def small_cfg(**kw: Any) -> TrainConfig:
    base = TrainConfig(
        iterations=150,
        sh_degree=1,
        sh_degree_interval=50,
        refine_start_iter=30,
        refine_every=20,
        refine_stop_iter=120,
        reset_every=100,
        backend="cpu",
        means_lr=1.6e-3,
        means_lr_final=1.6e-5,
        seed=3,
    )
    return dataclasses.replace(base, **kw)


def test_mcmc_training_raises_heldout_psnr_and_keeps_budget(scene, tmp_path: Path) -> None:
    images, viewmats, Ks, xyz, rgb = scene
    steps: list[float] = []
    cfg = small_cfg(strategy="mcmc", cap_max=340)
    res = train(images, viewmats, Ks, xyz, rgb, cfg, on_step=lambda row: steps.append(row["step"]))
    assert res.test_indices == [0, 8] and len(res.train_indices) == 8
    assert steps == [float(i) for i in range(150)]
    assert [c["step"] for c in res.curve] == steps
    assert set(res.curve[0]) >= {"step", "loss", "l1", "ssim", "psnr", "n_gaussians", "elapsed_s"}
    counts = [c["n_gaussians"] for c in res.curve]
    assert max(counts) <= 340 and counts[0] == 300 and counts[-1] == 340  # grows by 5 % up to the cap
    assert [c["sh_degree"] for c in res.curve[::50]] == [0.0, 1.0, 1.0]
    ev = res.eval
    assert ev["n_views"] == 2 and res.renders.shape == (2, H, W, 3) and res.renders.dtype == np.uint8
    assert ev["psnr"] > ev["initial_psnr"] + 5.0, ev
    assert ev["psnr"] > 19.0 and ev["ssim"] > ev["initial_ssim"] + 0.3
    # The reported renders are the model's renders.
    again, _ = render(res.model, viewmats[0], Ks[0], W, H, backend="cpu")
    assert np.abs((again.numpy() * 255 + 0.5).astype(np.uint8).astype(int) - res.renders[0]).max() <= 1
    # The trained model survives a PLY round trip bit-exactly.
    write_ply(res.model, tmp_path / "m.ply")
    back = read_ply(tmp_path / "m.ply")
    assert all(
        torch.equal(a, b) for a, b in zip(res.model.tensors().values(), back.tensors().values(), strict=True)
    )


def test_default_strategy_training_densifies_prunes_and_resets(scene) -> None:
    images, viewmats, Ks, xyz, rgb = scene
    cfg = small_cfg(strategy="default", grow_grad2d=0.002, cap_max=600, prune_scale3d=0.3, eval_every=50)
    res = train(images, viewmats, Ks, xyz, rgb, cfg)
    counts = [c["n_gaussians"] for c in res.curve]
    assert counts[0] == 300 and max(counts) <= 600 and counts[-1] > 400
    assert sum(e.get("split", 0) for e in res.strategy_events) > 50
    assert any(e.get("reset") for e in res.strategy_events if e["step"] == 100)
    assert [e["step"] for e in res.eval_curve] == [0.0, 50.0, 100.0, 150.0]
    assert res.eval["psnr"] > res.eval["initial_psnr"] + 2.0, res.eval


def test_training_is_deterministic_for_a_seed(scene) -> None:
    images, viewmats, Ks, xyz, rgb = scene
    cfg = small_cfg(strategy="mcmc", iterations=25, refine_start_iter=5, refine_every=10, cap_max=320)
    a = train(images, viewmats, Ks, xyz, rgb, cfg)
    b = train(images, viewmats, Ks, xyz, rgb, cfg)
    for name, t in a.model.tensors().items():
        assert torch.equal(t, b.model.tensors()[name]), name

    def strip(curve: list[dict[str, float]]) -> list[dict[str, float]]:
        return [{k: v for k, v in c.items() if k != "elapsed_s" and not k.startswith("t_")} for c in curve]

    assert strip(a.curve) == strip(b.curve)
    assert np.array_equal(a.renders, b.renders)
    c = train(
        images,
        viewmats,
        Ks,
        xyz,
        rgb,
        small_cfg(strategy="mcmc", iterations=25, refine_start_iter=5, refine_every=10, cap_max=320, seed=4),
    )
    assert not torch.equal(a.model.means, c.model.means)


def test_bad_inputs_and_config(scene) -> None:
    images, viewmats, Ks, xyz, rgb = scene
    with pytest.raises(TrainConfigError, match="strategy"):
        TrainConfig(strategy="adc")
    with pytest.raises(TrainConfigError, match="sh_degree"):
        TrainConfig(sh_degree=4)
    with pytest.raises(TrainConfigError, match="images must be a uint8"):
        train(images.astype(np.float32), viewmats, Ks, xyz, rgb, small_cfg(iterations=1))
    with pytest.raises(TrainConfigError, match="viewmats"):
        train(images, viewmats[:3], Ks, xyz, rgb, small_cfg(iterations=1))
    with pytest.raises(TrainConfigError, match="holdout_every"):
        small_cfg(holdout_every=1)
    with pytest.raises(ValueError, match="grow_factor"):
        small_cfg(mcmc_grow_factor=0.9)
    res = train(images[:2], viewmats[:2], Ks[:2], xyz, rgb, small_cfg(iterations=2, holdout_every=0))
    assert res.eval == {} and res.renders.shape == (0, H, W, 3) and len(res.curve) == 2


@pytest.mark.parametrize("backend", ["cpu", "torch"])
def test_dropping_invisible_gaussians_leaves_every_render_as_it_was(backend: str) -> None:
    """Gaussians with opacity under the rasterizers' alpha threshold (1/255) are in no pixel: dropping them
    changes no render, bit for bit, and a model without such Gaussians is returned as it is."""
    from pipeline.splat.model import drop_invisible

    n = 400
    g = torch.Generator().manual_seed(3)
    opacity = 0.05 + 0.95 * torch.rand(n, generator=g)
    opacity[::3] = torch.rand(len(opacity[::3]), generator=g) / 255 * 0.99  # a third just under the threshold
    model = GaussianModel(
        means=torch.rand(n, 3, generator=g) * 2 - 1, log_scales=torch.log(0.05 + 0.1 * torch.rand(n, 3, generator=g)),
        quats=torch.randn(n, 4, generator=g), opacity_logits=torch.logit(opacity.clamp(1e-6, 1 - 1e-6)),
        sh0=rgb_to_sh0(torch.rand(n, 3, generator=g))[:, None], shN=torch.zeros(n, 3, 3))
    kept, dropped = drop_invisible(model)
    assert dropped == len(opacity[::3]) and kept.num_gaussians == n - dropped
    K = intrinsics_from_fov(W, H, 60.0).astype(np.float32)
    views = np.stack([np.linalg.inv(look_at([3.0 * math.cos(a), 3.0 * math.sin(a), 0.8], [0, 0, 0]))
                      for a in np.linspace(0, 2 * math.pi, 6, endpoint=False)]).astype(np.float32)
    before, _ = render(model, views, np.repeat(K[None], 6, axis=0), W, H, backend=backend)
    after, _ = render(kept, views, np.repeat(K[None], 6, axis=0), W, H, backend=backend)
    assert before.abs().sum() > 0 and torch.equal(before, after)
    again, none = drop_invisible(kept)
    assert none == 0 and again is kept
