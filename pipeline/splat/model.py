"""Gaussian splat model: explicit parameter tensors, initialisation from SfM points, activation, rendering.

Parameters are stored pre-activation exactly as in the graphdeco PLY / Splatfacto checkpoint:

* ``means`` (N, 3) world positions (z up, the SfM/world frame of the caller);
* ``log_scales`` (N, 3) natural-log standard deviations along the local axes;
* ``quats`` (N, 4) rotation quaternions **(w, x, y, z)**, not necessarily normalised;
* ``opacity_logits`` (N,) logit of the opacity;
* ``sh0`` (N, 1, 3) degree-0 spherical-harmonic coefficient per RGB channel;
* ``shN`` (N, (d + 1)^2 - 1, 3) higher-order SH coefficients (coefficient-major, channel-last, as gsplat).

The colour of a Gaussian seen from direction ``v`` is ``sum_k sh[k] Y_k(v) + 0.5`` (gsplat/graphdeco), so a
degree-0 model with ``sh0 = (rgb - 0.5) / C0`` renders ``rgb``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.errors import InputError
from pipeline.splat.rasterize import rasterization

SH_C0: float = 0.28209479177387814
"""Degree-0 real spherical harmonic constant ``1 / (2 sqrt(pi))``."""

PARAM_NAMES: tuple[str, ...] = ("means", "log_scales", "quats", "opacity_logits", "sh0", "shN")
"""Names of the tensors of a :class:`GaussianModel` (also the keys of the trainer's parameter dict)."""


class GaussianModelError(InputError):
    """Invalid Gaussian model tensors or initialisation input (the message names the field)."""


def num_sh_bases(sh_degree: int) -> int:
    """Number of SH coefficients per channel for a degree, ``(d + 1)^2``.

    Args:
        sh_degree: SH degree, 0..4.

    Returns:
        Number of basis functions.

    Raises:
        GaussianModelError: if ``sh_degree`` is outside 0..4.
    """
    if not 0 <= sh_degree <= 4:
        raise GaussianModelError(f"sh_degree must be in 0..4, got {sh_degree}")
    return (sh_degree + 1) ** 2


def sh_degree_from_bases(k: int) -> int:
    """Inverse of :func:`num_sh_bases`.

    Args:
        k: number of SH coefficients per channel.

    Returns:
        The SH degree ``d`` with ``(d + 1)^2 == k``.

    Raises:
        GaussianModelError: if ``k`` is not a square in 1..25.
    """
    d = math.isqrt(k) - 1
    if k < 1 or (d + 1) ** 2 != k or d > 4:
        raise GaussianModelError(f"number of SH coefficients per channel must be (d+1)^2 with d<=4, got {k}")
    return d


@dataclass
class GaussianModel:
    """A 3D Gaussian splat as explicit float32 tensors (pre-activation, see module docstring).

    Attributes:
        means: (N, 3) positions.
        log_scales: (N, 3) log standard deviations.
        quats: (N, 4) quaternions (w, x, y, z).
        opacity_logits: (N,) opacity logits.
        sh0: (N, 1, 3) DC SH coefficients.
        shN: (N, K - 1, 3) higher SH coefficients, K = (sh_degree + 1)^2 (K - 1 may be 0).
    """

    means: torch.Tensor
    log_scales: torch.Tensor
    quats: torch.Tensor
    opacity_logits: torch.Tensor
    sh0: torch.Tensor
    shN: torch.Tensor

    def __post_init__(self) -> None:
        n = self.means.shape[0] if self.means.ndim == 2 else -1
        expected = {
            "means": (n, 3),
            "log_scales": (n, 3),
            "quats": (n, 4),
            "opacity_logits": (n,),
            "sh0": (n, 1, 3),
        }
        for name, shape in expected.items():
            t = getattr(self, name)
            if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape:
                got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                raise GaussianModelError(f"GaussianModel.{name} must have shape {shape}, got {got}")
        if self.shN.ndim != 3 or self.shN.shape[0] != n or self.shN.shape[2] != 3:
            raise GaussianModelError(
                f"GaussianModel.shN must have shape ({n}, K-1, 3), got {tuple(self.shN.shape)}"
            )
        try:
            sh_degree_from_bases(self.shN.shape[1] + 1)
        except GaussianModelError as exc:
            raise GaussianModelError(f"GaussianModel.shN: {exc}") from exc
        for name in PARAM_NAMES:
            if getattr(self, name).dtype != torch.float32:
                raise GaussianModelError(
                    f"GaussianModel.{name} must be float32, got {getattr(self, name).dtype}"
                )

    @property
    def num_gaussians(self) -> int:
        """Number of Gaussians N."""
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        """SH degree stored in the model (from the shape of ``shN``)."""
        return sh_degree_from_bases(self.shN.shape[1] + 1)

    def tensors(self) -> dict[str, torch.Tensor]:
        """The six parameter tensors by name (:data:`PARAM_NAMES` order)."""
        return {name: getattr(self, name) for name in PARAM_NAMES}

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, torch.Tensor]) -> GaussianModel:
        """Build a detached float32 model from a dict with the :data:`PARAM_NAMES` keys.

        Args:
            tensors: parameter tensors (e.g. the trainer's ``nn.Parameter`` dict).

        Returns:
            A new model with detached, contiguous copies.

        Raises:
            GaussianModelError: if a key is missing or a shape is wrong.
        """
        missing = [k for k in PARAM_NAMES if k not in tensors]
        if missing:
            raise GaussianModelError(f"missing Gaussian parameter(s): {missing}")
        return cls(**{k: tensors[k].detach().to(torch.float32).contiguous().clone() for k in PARAM_NAMES})

    def clone(self) -> GaussianModel:
        """Deep copy."""
        return GaussianModel.from_tensors(self.tensors())

    def activated(self, sh_degree: int | None = None) -> dict[str, Any]:
        """Activated parameters, ready to be splatted into :func:`pipeline.splat.rasterize.rasterization`.

        Args:
            sh_degree: degree to render with (<= the stored degree); None = the stored degree.

        Returns:
            dict with ``means`` (N, 3), ``quats`` (N, 4) wxyz normalised, ``scales`` (N, 3) linear,
            ``opacities`` (N,) in (0, 1), ``colors`` (N, (sh_degree+1)^2, 3) SH coefficients and
            ``sh_degree`` (int).

        Raises:
            GaussianModelError: if ``sh_degree`` exceeds the stored degree.
        """
        return activate(self.tensors(), sh_degree=self.sh_degree if sh_degree is None else sh_degree)


def activate(params: Mapping[str, torch.Tensor], sh_degree: int) -> dict[str, Any]:
    """Map raw parameters (differentiably) to the rasterizer's activated inputs.

    Args:
        params: dict with the :data:`PARAM_NAMES` keys (tensors or ``nn.Parameter``).
        sh_degree: SH degree to render with; only the first ``(sh_degree+1)^2`` coefficients are passed.

    Returns:
        See :meth:`GaussianModel.activated`.

    Raises:
        GaussianModelError: if ``sh_degree`` exceeds what ``params['shN']`` holds.
    """
    k = num_sh_bases(sh_degree)
    if k - 1 > params["shN"].shape[1]:
        raise GaussianModelError(
            f"sh_degree {sh_degree} needs {k - 1} shN coefficients, the model has {params['shN'].shape[1]}"
        )
    colors = torch.cat([params["sh0"], params["shN"][:, : k - 1]], dim=1)
    quats = params["quats"]
    return {
        "means": params["means"],
        "quats": quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12),
        "scales": torch.exp(params["log_scales"]),
        "opacities": torch.sigmoid(params["opacity_logits"]),
        "colors": colors,
        "sh_degree": sh_degree,
    }


def drop_invisible(model: GaussianModel) -> tuple[GaussianModel, int]:
    """The model without the Gaussians no render can show, and how many were dropped.

    A Gaussian's alpha is ``opacity * exp(-sigma) <= opacity``, and every rasterizer here (our kernels, the torch
    reference, gsplat) skips contributions with alpha below ``ALPHA_THRESHOLD`` (1/255). A Gaussian whose
    opacity is below it (with a 0.1 % margin against rounding) never contributes to a pixel, so dropping it leaves
    every render as it was while the PLY and the projection work shrink. MCMC's opacity regulariser leaves many
    such Gaussians once relocation stops (9 % of a 154,500-Gaussian map of ``large``).
    """
    from pipeline.splat._project import ALPHA_THRESHOLD

    return prune_opacity(model, ALPHA_THRESHOLD * 0.999)


def prune_opacity(model: GaussianModel, opacity_min: float) -> tuple[GaussianModel, int]:
    """The model without its Gaussians of opacity below ``opacity_min``, and how many were dropped.

    Below the rasterizers' alpha threshold this changes no render (:func:`drop_invisible`); above it, it is
    lossy: the faint Gaussians no longer tint the pixels they cover, and rendering gets cheaper. The pose search
    uses it for its many renders (``localize.render_opacity_min``).
    """
    keep = torch.sigmoid(model.opacity_logits) >= opacity_min
    dropped = int((~keep).sum())
    if dropped == 0:
        return model, 0
    return GaussianModel.from_tensors({k: v[keep] for k, v in model.tensors().items()}), dropped


def rgb_to_sh0(rgb: torch.Tensor) -> torch.Tensor:
    """DC SH coefficient rendering colour ``rgb`` (in [0, 1]).

    Args:
        rgb: (..., 3) colours in [0, 1].

    Returns:
        (..., 3) coefficients ``(rgb - 0.5) / C0``.
    """
    return (rgb - 0.5) / SH_C0


def sh0_to_rgb(sh0: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rgb_to_sh0` (no clamping)."""
    return sh0 * SH_C0 + 0.5


def knn_mean_distance(xyz: NDArray[np.float64], k: int = 3) -> NDArray[np.float64]:
    """Mean distance of every point to its ``k`` nearest other points (Splatfacto's scale init).

    Args:
        xyz: (P, 3) points.
        k: neighbours (clamped to P - 1).

    Returns:
        (P,) mean distances; a single point gets 1.0.
    """
    p = xyz.shape[0]
    kk = min(k, p - 1)
    if kk <= 0:
        return np.ones(p)
    dist, _ = cKDTree(xyz).query(xyz, k=kk + 1)
    return np.asarray(dist[:, 1:], dtype=np.float64).mean(axis=1)


def init_from_points(
    xyz: NDArray[np.floating[Any]] | torch.Tensor,
    rgb: NDArray[Any] | torch.Tensor,
    sh_degree: int = 3,
    *,
    init_scale: float = 1.0,
    init_opacity: float = 0.1,
    max_points: int | None = None,
    seed: int = 0,
) -> GaussianModel:
    """Initialise a model from a coloured point cloud (SfM points), as Splatfacto does.

    Scales are ``log(init_scale * mean distance to the 3 nearest neighbours)`` (isotropic, floored at 1e-7),
    quaternions uniformly random (seeded), opacity ``init_opacity``, ``sh0 = (rgb - 0.5) / C0``, ``shN = 0``.

    Args:
        xyz: (P, 3) positions.
        rgb: (P, 3) colours, uint8 in 0..255 or float in [0, 1].
        sh_degree: SH degree of the model (0..4).
        init_scale: multiplier on the k-NN distance.
        init_opacity: initial opacity in (0, 1).
        max_points: if set and P is larger, keep a seeded random subset of this many points.
        seed: RNG seed for the quaternions and the subset.

    Returns:
        A :class:`GaussianModel` with N = min(P, max_points) Gaussians.

    Raises:
        GaussianModelError: on empty input, shape mismatch, non-finite points or out-of-range options.
    """
    xyz_np = np.asarray(
        xyz.detach().cpu().numpy() if isinstance(xyz, torch.Tensor) else xyz, dtype=np.float64
    )
    rgb_raw = rgb.detach().cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    if xyz_np.ndim != 2 or xyz_np.shape[1] != 3 or xyz_np.shape[0] == 0:
        raise GaussianModelError(f"init xyz must have shape (P>0, 3), got {xyz_np.shape}")
    if rgb_raw.shape != xyz_np.shape:
        raise GaussianModelError(f"init rgb must have shape {xyz_np.shape}, got {rgb_raw.shape}")
    if not np.isfinite(xyz_np).all():
        raise GaussianModelError("init xyz contains non-finite values")
    if not 0.0 < init_opacity < 1.0:
        raise GaussianModelError(f"init_opacity must be in (0, 1), got {init_opacity}")
    if init_scale <= 0:
        raise GaussianModelError(f"init_scale must be > 0, got {init_scale}")
    num_sh_bases(sh_degree)
    if rgb_raw.dtype == np.uint8:
        rgb_np = rgb_raw.astype(np.float64) / 255.0
    else:
        rgb_np = rgb_raw.astype(np.float64)
        if not np.isfinite(rgb_np).all() or rgb_np.min() < 0.0 or rgb_np.max() > 1.0:
            raise GaussianModelError("init rgb as float must lie in [0, 1] (or pass uint8 0..255)")
    gen = torch.Generator().manual_seed(int(seed))
    if max_points is not None and xyz_np.shape[0] > max_points:
        if max_points <= 0:
            raise GaussianModelError(f"max_points must be > 0, got {max_points}")
        keep = torch.randperm(xyz_np.shape[0], generator=gen)[:max_points].sort().values.numpy()
        xyz_np, rgb_np = xyz_np[keep], rgb_np[keep]
    n = xyz_np.shape[0]
    dist = np.maximum(knn_mean_distance(xyz_np, 3) * init_scale, 1e-7)
    log_scales = torch.from_numpy(np.log(dist)).to(torch.float32)[:, None].repeat(1, 3)
    quats = torch.randn(n, 4, generator=gen, dtype=torch.float32)
    quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    logit = math.log(init_opacity / (1.0 - init_opacity))
    k = num_sh_bases(sh_degree)
    return GaussianModel(
        means=torch.from_numpy(xyz_np).to(torch.float32),
        log_scales=log_scales,
        quats=quats,
        opacity_logits=torch.full((n,), logit, dtype=torch.float32),
        sh0=rgb_to_sh0(torch.from_numpy(rgb_np).to(torch.float32))[:, None, :],
        shN=torch.zeros(n, k - 1, 3, dtype=torch.float32),
    )


def render(
    model: GaussianModel | Mapping[str, Any],
    viewmat: NDArray[np.floating[Any]] | torch.Tensor,
    K: NDArray[np.floating[Any]] | torch.Tensor,
    width: int,
    height: int,
    *,
    backend: str = "auto",
    sh_degree: int | None = None,
    background: tuple[float, float, float] | None = None,
    render_mode: str = "RGB",
    near_plane: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render one or several views of a model without autograd (low overhead; for pose search and eval).

    Args:
        model: the splat, or its precomputed ``model.activated()`` dict (saves the activation, ~3 % of a
            20k-Gaussian 160x120 render, when rendering many views of one model).
        viewmat: (4, 4) or (C, 4, 4) world->camera (OpenCV) transforms, i.e. ``inv(T_world_cam)``.
        K: (3, 3) or (C, 3, 3) intrinsics (a single K is shared by all views).
        width: image width in pixels.
        height: image height in pixels.
        backend: rasterizer backend ("auto" | "torch" | "cpu" | "gsplat").
        sh_degree: SH degree to use (None = the model's; ignored for an activated dict).
        background: RGB background colour in [0, 1] (None = black).
        render_mode: rasterizer render mode ("RGB", "D", "ED", "RGB+D", "RGB+ED").
        near_plane: near clipping distance.

    Returns:
        ``(renders, alphas)``: (H, W, ch) and (H, W, 1) for a single view, (C, H, W, ch) and (C, H, W, 1) for
        a batch; float32, RGB clamped to [0, 1].

    Raises:
        GaussianModelError: on bad viewmat/K shapes.
    """
    vm = torch.as_tensor(viewmat, dtype=torch.float32)
    kk = torch.as_tensor(K, dtype=torch.float32)
    single = vm.ndim == 2
    if single:
        vm = vm[None]
    if vm.ndim != 3 or vm.shape[1:] != (4, 4):
        raise GaussianModelError(f"viewmat must have shape (4, 4) or (C, 4, 4), got {tuple(vm.shape)}")
    if kk.ndim == 2:
        kk = kk[None].expand(vm.shape[0], 3, 3)
    if kk.shape != (vm.shape[0], 3, 3):
        raise GaussianModelError(f"K must have shape (3, 3) or ({vm.shape[0]}, 3, 3), got {tuple(kk.shape)}")
    with torch.no_grad():
        act = model.activated(sh_degree) if isinstance(model, GaussianModel) else model
        bg = None
        if background is not None:
            bg = torch.tensor(background, dtype=torch.float32)[None].expand(vm.shape[0], 3)
        out, alphas, _ = rasterization(
            act["means"],
            act["quats"],
            act["scales"],
            act["opacities"],
            act["colors"],
            vm.contiguous(),
            kk.contiguous(),
            int(width),
            int(height),
            sh_degree=act["sh_degree"],
            near_plane=near_plane,
            backgrounds=bg,
            render_mode=render_mode,
            backend=backend,
        )
        if render_mode.startswith("RGB"):
            out = torch.cat([out[..., :3].clamp(0.0, 1.0), out[..., 3:]], dim=-1)
    if single:
        return out[0], alphas[0]
    return out, alphas
