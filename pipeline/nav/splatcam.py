"""Rendering planar robot poses from a splat with the DB cameras' mean height and attitude."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.nav.camera import CameraRig


@dataclass(frozen=True)
class SplatCamera:
    """Renders planar poses from a splat with a :class:`~pipeline.nav.camera.CameraRig` (the DB cameras' mean
    height and attitude) and pinhole intrinsics ``K`` (3, 3) at ``width`` x ``height``."""

    rig: CameraRig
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
