"""Similarity transforms (Sim(3)): closed-form Umeyama fit, RANSAC fit, application to poses.

A Sim(3) ``(s, R, t)`` maps a point ``p`` of the source frame to ``s R p + t`` in the target frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Sim3:
    """``tgt_from_src`` similarity.

    Attributes:
        scale: s > 0.
        R: (3, 3) rotation.
        t: (3,) translation.
    """

    scale: float
    R: F64
    t: F64

    def matrix(self) -> F64:
        """(4, 4) homogeneous matrix ``[[s R, t], [0, 1]]``."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M

    def apply_points(self, p: F64) -> F64:
        """Map points.

        Args:
            p: (N, 3) source-frame points.

        Returns:
            (N, 3) target-frame points.
        """
        return self.scale * (np.asarray(p, dtype=np.float64) @ self.R.T) + self.t

    def apply_pose(self, T_src_cam: F64) -> F64:
        """Map a camera pose; the result is a rigid ``T_tgt_cam`` (rotation composed, centre mapped).

        Args:
            T_src_cam: (4, 4) camera-to-source transform.

        Returns:
            (4, 4) camera-to-target transform.
        """
        T = np.eye(4)
        T[:3, :3] = self.R @ T_src_cam[:3, :3]
        T[:3, 3] = self.scale * self.R @ T_src_cam[:3, 3] + self.t
        return T


def umeyama(src: F64, tgt: F64, with_scale: bool = True) -> Sim3:
    """Least-squares similarity ``tgt ~ s R src + t`` (Umeyama 1991), proper rotation enforced.

    Args:
        src: (N, 3) source points, N >= 3 and not all collinear.
        tgt: (N, 3) target points.
        with_scale: estimate the scale (else s = 1).

    Returns:
        The fitted :class:`Sim3`.

    Raises:
        ValueError: on mismatched shapes, fewer than 3 points, or degenerate (coincident) source points.
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    if src.shape != tgt.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama: src {src.shape} and tgt {tgt.shape} must both be (N, 3)")
    if src.shape[0] < 3:
        raise ValueError(f"umeyama: need >= 3 correspondences, got {src.shape[0]}")
    mu_s, mu_t = src.mean(0), tgt.mean(0)
    xs, xt = src - mu_s, tgt - mu_t
    var_s = float((xs**2).sum() / src.shape[0])
    if var_s < 1e-18:
        raise ValueError("umeyama: source points coincide")
    cov = xt.T @ xs / src.shape[0]
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_t - s * R @ mu_s
    return Sim3(scale=s, R=R, t=t)


def ransac_sim3(
    src: F64,
    tgt: F64,
    inlier_threshold: float,
    iterations: int,
    rng: np.random.Generator,
    refine_rounds: int = 3,
) -> tuple[Sim3, NDArray[np.bool_]]:
    """Robust similarity: RANSAC over minimal 3-point samples, then Umeyama refits on the inliers.

    Args:
        src: (N, 3) source points.
        tgt: (N, 3) target points.
        inlier_threshold: largest target-frame residual of an inlier.
        iterations: RANSAC samples.
        rng: seeded generator (the only randomness).
        refine_rounds: inlier re-selection + refit rounds after RANSAC.

    Returns:
        ``(sim, inliers)``: the refined transform and the (N,) inlier mask.

    Raises:
        ValueError: fewer than 3 points or no sample yields a transform with >= 3 inliers.
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"ransac_sim3: need >= 3 correspondences, got {n}")
    best_count, best_err, best_mask = -1, math.inf, np.zeros(n, dtype=bool)
    for _ in range(iterations):
        idx = rng.choice(n, size=3, replace=False)
        a, b, c = src[idx]
        if np.linalg.norm(np.cross(b - a, c - a)) < 1e-12 * max(1.0, float(np.abs(src).max()) ** 2):
            continue
        try:
            sim = umeyama(src[idx], tgt[idx])
        except ValueError:
            continue
        res = np.linalg.norm(sim.apply_points(src) - tgt, axis=1)
        mask = res < inlier_threshold
        count = int(mask.sum())
        err = float(np.minimum(res, inlier_threshold).sum())
        if count > best_count or (count == best_count and err < best_err):
            best_count, best_err, best_mask = count, err, mask
    if best_count < 3:
        raise ValueError(f"ransac_sim3: no transform with >= 3 inliers within {inlier_threshold}")
    mask = best_mask
    sim = umeyama(src[mask], tgt[mask])
    for _ in range(refine_rounds):
        res = np.linalg.norm(sim.apply_points(src) - tgt, axis=1)
        new_mask = res < inlier_threshold
        if new_mask.sum() < 3 or np.array_equal(new_mask, mask):
            break
        mask = new_mask
        sim = umeyama(src[mask], tgt[mask])
    return sim, mask


def rotation_angle_deg(R: F64) -> float:
    """Rotation angle of a 3x3 rotation matrix in degrees (0..180)."""
    c = (float(np.trace(R)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))
