"""Image array helpers shared by the stages and tools: aspect checks and box-filter resizing."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def same_aspect(w: int, h: int, width: int, height: int, tol: float = 0.01) -> bool:
    """True when a ``w`` x ``h`` image has the aspect of ``width`` x ``height`` (within ``tol``, relative), so
    that :func:`resize_rgb` does not distort it."""
    return abs(w / h - width / height) <= tol * width / height


def resize_rgb(rgb: NDArray[np.uint8], width: int, height: int) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 image resized to (height, width, 3) by box filtering (returned as is if already that size)."""
    from PIL import Image

    if rgb.shape[1] == width and rgb.shape[0] == height:
        return rgb
    return np.array(Image.fromarray(rgb).resize((width, height), Image.Resampling.BOX))
