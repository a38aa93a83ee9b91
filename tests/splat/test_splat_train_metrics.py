"""Image metrics (PSNR, 3DGS SSIM, perceptual hook) and the model's render helper."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.splat.metrics import MetricInputError, gaussian_window, image_metrics, psnr, ssim, ssim_map
from pipeline.splat.model import GaussianModel, activate, render, rgb_to_sh0


def test_psnr_known_values() -> None:
    gt = torch.full((8, 9, 3), 0.5)
    assert math.isclose(float(psnr(gt + 0.1, gt)), 20.0, rel_tol=1e-5)
    assert math.isclose(float(psnr(gt + 0.01, gt)), 40.0, rel_tol=1e-4)
    batch = torch.stack([gt + 0.1, gt + 0.01])
    assert math.isclose(float(psnr(batch, torch.stack([gt, gt]))), 30.0, rel_tol=1e-4)  # mean of per-image
    assert math.isinf(float(psnr(gt, gt)))


def test_ssim_window_and_closed_form_on_constant_images() -> None:
    w = gaussian_window(11, 1.5)
    assert w.shape == (11, 11) and math.isclose(float(w.sum()), 1.0, rel_tol=1e-6)
    assert float(w[5, 5]) == float(w.max())
    # Constant images: in the interior (window fully inside) SSIM = (2 mx my + C1) / (mx^2 + my^2 + C1).
    x = torch.full((24, 30, 3), 0.2, dtype=torch.float64)
    y = torch.full((24, 30, 3), 0.6, dtype=torch.float64)
    m = ssim_map(x, y)
    c1 = 0.01**2
    expect = (2 * 0.2 * 0.6 + c1) / (0.2**2 + 0.6**2 + c1)
    assert torch.allclose(m[0, 5:-5, 5:-5], torch.full_like(m[0, 5:-5, 5:-5], expect), atol=1e-9)


def test_ssim_properties_and_gradient() -> None:
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(32, 40, 3, generator=g)
    assert math.isclose(float(ssim(gt, gt)), 1.0, abs_tol=1e-5)
    noisy = (gt + 0.05 * torch.randn(32, 40, 3, generator=g)).clamp(0, 1)
    noisier = (gt + 0.2 * torch.randn(32, 40, 3, generator=g)).clamp(0, 1)
    assert 1.0 > float(ssim(noisy, gt)) > float(ssim(noisier, gt))
    assert math.isclose(float(ssim(noisy, gt)), float(ssim(gt, noisy)), rel_tol=1e-5)
    pred = noisy.clone().requires_grad_(True)
    (1 - ssim(pred, gt)).backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all() and float(pred.grad.abs().sum()) > 0
    # Gradient descent on D-SSIM increases SSIM.
    with torch.no_grad():
        stepped = pred - 20.0 * pred.grad
    assert float(ssim(stepped, gt)) > float(ssim(noisy, gt))


def test_metrics_shape_errors_and_perceptual_hook() -> None:
    a = torch.rand(10, 12, 3)
    with pytest.raises(MetricInputError, match="shapes differ"):
        psnr(a, torch.rand(10, 11, 3))
    with pytest.raises(MetricInputError, match="pred"):
        ssim(torch.rand(10, 12), a)
    calls: list[tuple[int, ...]] = []

    def perceptual(p: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        calls.append(tuple(p.shape))
        return (p - g).abs().mean()

    m = image_metrics(a, a * 0.5, perceptual)
    assert calls == [(10, 12, 3)]
    assert set(m) == {"psnr", "ssim", "perceptual"}
    assert math.isclose(m["perceptual"], float((a * 0.5).abs().mean()), rel_tol=1e-5)
    assert "perceptual" not in image_metrics(a, a * 0.5)


def one_gaussian_model(rgb: tuple[float, float, float], z: float = 3.0) -> GaussianModel:
    return GaussianModel(
        means=torch.tensor([[0.0, 0.0, z]]),
        log_scales=torch.full((1, 3), math.log(0.5)),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        opacity_logits=torch.tensor([6.0]),
        sh0=rgb_to_sh0(torch.tensor([rgb]))[:, None],
        shN=torch.zeros(1, 3, 3),
    )


def test_render_single_and_batch() -> None:
    model = one_gaussian_model((0.9, 0.2, 0.4))
    K = np.array([[20.0, 0, 12], [0, 20.0, 9], [0, 0, 1]])
    img, alpha = render(model, np.eye(4), K, 24, 18, backend="cpu")
    assert img.shape == (18, 24, 3) and alpha.shape == (18, 24, 1)
    assert torch.allclose(img[9, 12], torch.tensor([0.9, 0.2, 0.4]) * alpha[9, 12, 0], atol=2e-3)
    assert float(alpha[9, 12, 0]) > 0.95 and float(alpha[0, 0, 0]) < float(alpha[9, 12, 0])
    # A camera 10 units further back sees it smaller; batched output matches single renders.
    vm2 = np.eye(4)
    vm2[2, 3] = 10.0
    both, alphas = render(model, np.stack([np.eye(4), vm2]), K, 24, 18, backend="cpu")
    assert both.shape == (2, 18, 24, 3)
    assert torch.allclose(both[0], img, atol=1e-6)
    assert float(alphas[1].sum()) < float(alphas[0].sum())
    bg, _ = render(model, np.eye(4), K, 24, 18, backend="cpu", background=(0.0, 1.0, 0.0))
    assert float(bg[0, 0, 1]) > 0.9 and bg.max() <= 1.0
    assert not img.requires_grad
    pre, _ = render(model.activated(), np.eye(4), K, 24, 18, backend="cpu")
    assert torch.equal(pre, img)


def test_activate_shapes_and_sh_slice() -> None:
    model = one_gaussian_model((0.5, 0.5, 0.5))
    act = activate(model.tensors(), 0)
    assert act["colors"].shape == (1, 1, 3) and act["sh_degree"] == 0
    act1 = model.activated()
    assert act1["colors"].shape == (1, 4, 3)
    assert torch.allclose(act1["opacities"], torch.sigmoid(torch.tensor([6.0])))
    assert torch.allclose(act1["scales"], torch.full((1, 3), 0.5))
    with pytest.raises(ValueError, match="sh_degree 2"):
        model.activated(2)


def test_separable_ssim_equals_direct_2d_window() -> None:
    """The separable implementation equals the 3DGS formula with a full 11x11 window (zero padding)."""
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 20, 26, 3, generator=g, dtype=torch.float64)
    y = torch.rand(2, 20, 26, 3, generator=g, dtype=torch.float64)
    w = gaussian_window(11, 1.5, torch.float64)[None, None].expand(3, 1, 11, 11)
    xc, yc = x.permute(0, 3, 1, 2), y.permute(0, 3, 1, 2)

    def filt(t: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.conv2d(t, w, padding=5, groups=3)

    mx, my = filt(xc), filt(yc)
    sx, sy, sxy = filt(xc * xc) - mx**2, filt(yc * yc) - my**2, filt(xc * yc) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ref = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sx + sy + c2))
    assert torch.allclose(ssim_map(x, y), ref.permute(0, 2, 3, 1), atol=1e-12)
