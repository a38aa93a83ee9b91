"""Image quality metrics for splat training and evaluation: PSNR, SSIM (3DGS style), perceptual hook.

Images are channel-last float tensors in [0, 1]: (H, W, 3) or a batch (B, H, W, 3), as the rasterizer outputs.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from pipeline.errors import InputError

PerceptualFn = Callable[[torch.Tensor, torch.Tensor], float | torch.Tensor]
"""A perceptual distance ``f(pred (H, W, 3), gt (H, W, 3)) -> scalar`` (lower = more similar), e.g. the
EfficientNet-Lite0 distance of ``pipeline.nav.perceptual``."""


class MetricInputError(InputError):
    """Images given to a metric have incompatible shapes (the message names the argument)."""


def _as_batch(img: torch.Tensor, name: str) -> torch.Tensor:
    if img.ndim == 3:
        img = img[None]
    if img.ndim != 4 or img.shape[-1] not in (1, 3):
        raise MetricInputError(
            f"{name} must have shape (H, W, C) or (B, H, W, C) with C in (1, 3), got {tuple(img.shape)}"
        )
    return img


def _check_pair(pred: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    p, g = _as_batch(pred, "pred"), _as_batch(gt, "gt")
    if p.shape != g.shape:
        raise MetricInputError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} shapes differ")
    return p, g.to(p.dtype)


def mse(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean squared error over all pixels and channels.

    Args:
        pred: (H, W, C) or (B, H, W, C).
        gt: same shape.

    Returns:
        Scalar tensor.
    """
    p, g = _check_pair(pred, gt)
    return ((p - g) ** 2).mean()


def psnr(pred: torch.Tensor, gt: torch.Tensor, max_val: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio ``10 log10(max^2 / MSE)`` in dB; for a batch, the mean of per-image PSNRs.

    Args:
        pred: (H, W, C) or (B, H, W, C) in [0, max_val].
        gt: same shape.
        max_val: signal peak.

    Returns:
        Scalar tensor (+inf where identical).
    """
    p, g = _check_pair(pred, gt)
    per = ((p - g) ** 2).flatten(1).mean(dim=1)
    return (10.0 * torch.log10(max_val**2 / per)).mean()


def _gaussian_1d(size: int, sigma: float, dtype: torch.dtype) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
    g = torch.exp(-(x**2) / (2.0 * sigma**2))
    return (g / g.sum()).to(dtype)


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Normalised 2D Gaussian window.

    Args:
        size: side length (odd).
        sigma: standard deviation in pixels.
        dtype: result dtype.

    Returns:
        (size, size) tensor summing to 1.
    """
    g = _gaussian_1d(size, sigma, torch.float64)
    return (g[:, None] * g[None, :]).to(dtype)


def ssim_map(pred: torch.Tensor, gt: torch.Tensor, window_size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Per-pixel SSIM as graphdeco 3DGS ``utils/loss_utils.ssim`` (zero padding, C1 = 0.01^2, C2 = 0.03^2).

    Differentiable with respect to both inputs.

    Args:
        pred: (H, W, C) or (B, H, W, C) in [0, 1].
        gt: same shape.
        window_size: Gaussian window side (11 in 3DGS).
        sigma: window standard deviation (1.5).

    Returns:
        (B, H, W, C) SSIM map.
    """
    p, g = _check_pair(pred, gt)
    c = p.shape[-1]
    x = p.permute(0, 3, 1, 2)
    y = g.permute(0, 3, 1, 2)
    # The 2D Gaussian window is separable: filter rows then columns (same result as the 11x11 conv with zero
    # padding), all five moments in one grouped conv per direction.
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # (B, 5C, H, W)
    g1 = _gaussian_1d(window_size, sigma, x.dtype)
    n_ch = stack.shape[1]
    pad = window_size // 2
    out = F.conv2d(
        stack, g1.reshape(1, 1, 1, -1).expand(n_ch, 1, 1, window_size), padding=(0, pad), groups=n_ch
    )
    out = F.conv2d(
        out, g1.reshape(1, 1, -1, 1).expand(n_ch, 1, window_size, 1), padding=(pad, 0), groups=n_ch
    )
    mu_x, mu_y, e_xx, e_yy, e_xy = out.split(c, dim=1)
    mu_x2, mu_y2, mu_xy = mu_x * mu_x, mu_y * mu_y, mu_x * mu_y
    s_x = e_xx - mu_x2
    s_y = e_yy - mu_y2
    s_xy = e_xy - mu_xy
    c1, c2 = 0.01**2, 0.03**2
    m = ((2 * mu_xy + c1) * (2 * s_xy + c2)) / ((mu_x2 + mu_y2 + c1) * (s_x + s_y + c2))
    return m.permute(0, 2, 3, 1)


def ssim(pred: torch.Tensor, gt: torch.Tensor, window_size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Mean SSIM (3DGS definition, see :func:`ssim_map`).

    Args:
        pred: (H, W, C) or (B, H, W, C) in [0, 1].
        gt: same shape.
        window_size: Gaussian window side.
        sigma: window standard deviation.

    Returns:
        Scalar tensor in [-1, 1] (1 = identical).
    """
    return ssim_map(pred, gt, window_size, sigma).mean()


def image_metrics(
    pred: torch.Tensor, gt: torch.Tensor, perceptual: PerceptualFn | None = None
) -> dict[str, float]:
    """PSNR, SSIM and optionally a perceptual distance of one image pair (no autograd).

    Args:
        pred: (H, W, 3) rendered image in [0, 1].
        gt: (H, W, 3) reference in [0, 1].
        perceptual: optional perceptual distance callable (see :data:`PerceptualFn`).

    Returns:
        ``{"psnr": dB, "ssim": ..., ["perceptual": ...]}``.
    """
    with torch.no_grad():
        out = {"psnr": float(psnr(pred, gt)), "ssim": float(ssim(pred, gt))}
        if perceptual is not None:
            val = perceptual(pred, gt)
            out["perceptual"] = float(val.item() if isinstance(val, torch.Tensor) else val)
    return out
