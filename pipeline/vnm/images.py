"""Image preprocessing shared by training and navigation (one place, so both see identical inputs).

uint8 RGB (H, W, 3) -> optional centre crop to an aspect ratio (NoMaD training crops to 4:3) -> bilinear,
antialiased resize to (w, h) -> ImageNet normalisation (mean 0.485/0.456/0.406, std 0.229/0.224/0.225).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from pipeline.vnm.errors import InputShapeError

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)


def _center_crop(x: torch.Tensor, aspect: float) -> torch.Tensor:
    h, w = x.shape[-2:]
    if w > h * aspect:
        nw = max(1, int(round(h * aspect)))
        x0 = (w - nw) // 2
        return x[..., :, x0 : x0 + nw]
    nh = max(1, int(round(w / aspect)))
    y0 = (h - nh) // 2
    return x[..., y0 : y0 + nh, :]


def resize_images(
    images: NDArray[np.uint8] | torch.Tensor, image_size: tuple[int, int], crop_aspect: float | None = None
) -> torch.Tensor:
    """Crop and resize RGB frames, keeping uint8.

    Args:
        images: (N, H, W, 3) or (H, W, 3) uint8 RGB.
        image_size: (width, height) of the output.
        crop_aspect: if set, centre-crop to this width/height ratio first (NoMaD training: 4/3).

    Returns:
        (N, 3, height, width) uint8 tensor.

    Raises:
        InputShapeError: not uint8 RGB.
    """
    t = torch.as_tensor(np.asarray(images)) if not isinstance(images, torch.Tensor) else images
    if t.ndim == 3:
        t = t[None]
    if t.ndim != 4 or t.shape[-1] != 3 or t.dtype != torch.uint8:
        raise InputShapeError(f"images: expected uint8 (N, H, W, 3), got {t.dtype} {tuple(t.shape)}")
    x = t.permute(0, 3, 1, 2)
    if crop_aspect is not None:
        x = _center_crop(x, crop_aspect)
    w, h = image_size
    if x.shape[-2:] != (h, w):
        x = F.interpolate(x.float(), size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        x = x.round().clamp(0, 255).to(torch.uint8)
    return x.contiguous()


def normalize_images(x: torch.Tensor) -> torch.Tensor:
    """uint8 (..., 3, h, w) -> float32 ImageNet-normalised tensor of the same shape."""
    mean = torch.tensor(IMAGENET_MEAN).reshape(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).reshape(3, 1, 1)
    return (x.float() / 255.0 - mean) / std


def preprocess(
    images: NDArray[np.uint8] | torch.Tensor, image_size: tuple[int, int], crop_aspect: float | None = None
) -> torch.Tensor:
    """Resize + normalise: (N, H, W, 3) uint8 -> (N, 3, h, w) float32 network input."""
    return normalize_images(resize_images(images, image_size, crop_aspect))


def degrade_like_splat(images: NDArray[np.uint8], rng: np.random.Generator, strength: float = 1.0) -> NDArray[np.uint8]:
    """A random degradation of rendered views towards what a CPU-trained splat renders: lost detail (down- and
    up-sampling, Gaussian blur), a colour and exposure shift, and sensor-like noise.

    GSplatVNM's targets are splat renders, trained at low resolution and blurrier than the simulator's frames;
    training on goal images degraded this way keeps the VNM from relying on detail the splat lacks.

    Args:
        images: (N, H, W, 3) uint8.
        rng: the draws (one set per image).
        strength: scales every effect (0: the images unchanged).

    Returns:
        (N, H, W, 3) uint8.
    """
    from PIL import Image, ImageFilter

    x = np.asarray(images)
    if x.ndim != 4 or x.shape[-1] != 3 or x.dtype != np.uint8:
        raise InputShapeError(f"images: expected uint8 (N, H, W, 3), got {x.dtype} {x.shape}")
    if strength <= 0:
        return x.copy()
    n, h, w, _ = x.shape
    out = np.empty_like(x)
    for i in range(n):
        f = 1.0 + strength * float(rng.uniform(0.5, 2.0))  # detail lost: 1.5x - 3x at strength 1
        im = Image.fromarray(x[i]).resize((max(4, round(w / f)), max(4, round(h / f))), Image.Resampling.BOX)
        im = im.resize((w, h), Image.Resampling.BILINEAR)
        im = im.filter(ImageFilter.GaussianBlur(radius=strength * float(rng.uniform(0.0, 1.0))))
        a = np.asarray(im, dtype=np.float64)
        gain = 1.0 + strength * rng.uniform(-0.07, 0.07, size=3)
        contrast = 1.0 + strength * float(rng.uniform(-0.15, 0.1))
        bias = strength * float(rng.uniform(-12.0, 12.0))
        a = (a - 128.0) * contrast + 128.0 + bias
        a = a * gain + strength * 3.0 * rng.standard_normal(a.shape)
        out[i] = np.clip(a + 0.5, 0, 255).astype(np.uint8)
    return out
