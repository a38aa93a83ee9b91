"""Densification strategies (gsplat style): explicit configs, explicit state, in-place edits of params + Adam.

Both strategies operate on ``params: dict[str, nn.Parameter]`` with the
:data:`pipeline.splat.model.PARAM_NAMES` keys and ``optimizers: dict[str, torch.optim.Adam]`` (one optimizer
per parameter). When Gaussians are added or removed, the parameter tensor *and* the Adam moments are rebuilt
consistently (new rows get zero moments).

* :class:`DefaultStrategy` (3DGS / gsplat ``DefaultStrategy``, Splatfacto's schedule): accumulates the mean
  norm of the screen-space position gradient over visible views; every ``refine_every`` steps in
  ``(refine_start_iter, refine_stop_iter)`` Gaussians with mean gradient > ``grow_grad2d`` are duplicated (max
  scale <= ``grow_scale3d x scene_scale``) or split in two (larger; children sampled from the Gaussian, scales
  / 1.6); then Gaussians with opacity < ``prune_opa`` (and, after the first reset, world size >
  ``prune_scale3d x scene_scale``) are removed; every ``reset_every`` steps the opacities are clamped to ``2 x
  prune_opa``.
* :class:`MCMCStrategy` (3DGS as MCMC, Kheradmand et al. 2024; gsplat ``MCMCStrategy``): fixed budget
  ``cap_max``. Every ``refine_every`` steps dead Gaussians (opacity <= ``min_opacity``) are relocated onto
  live ones sampled by opacity (opacity and scale of source and copies rescaled so that the rendered density
  is preserved), then the count grows by 5 % up to ``cap_max``; every step, positions get noise shaped by the
  covariance and gated by low opacity. The count never exceeds ``max(cap_max, initial count)``.

Randomness comes only from the ``torch.Generator`` in the state (seeded), so a run is deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from pipeline.errors import ConfigError
from pipeline.splat._project import quat_to_rotmat


class StrategyError(ConfigError):
    """Invalid strategy configuration or inputs (the message names the field)."""


# ------------------------------------------------------------------------------------------------- helpers


def update_params_and_optimizers(
    param_fn: Callable[[str, torch.Tensor], torch.Tensor],
    optimizer_fn: Callable[[str, torch.Tensor], torch.Tensor],
    params: dict[str, nn.Parameter],
    optimizers: dict[str, torch.optim.Optimizer],
    names: list[str] | None = None,
) -> None:
    """Replace parameters by ``param_fn(name, p)`` and every Adam moment by ``optimizer_fn(key, v)``.

    Args:
        param_fn: maps (name, old tensor) to the new tensor.
        optimizer_fn: maps (state key, old moment) to the new moment (``step`` is left as is).
        params: parameters, modified in place.
        optimizers: one optimizer per parameter name, modified in place.
        names: subset of parameter names to update (default all).
    """
    for name in names if names is not None else list(params):
        old = params[name]
        new = nn.Parameter(param_fn(name, old.detach()).contiguous(), requires_grad=old.requires_grad)
        params[name] = new
        opt = optimizers.get(name)
        if opt is None:
            continue
        pstate = opt.state.pop(old, {})
        for key in list(pstate):
            if key != "step" and isinstance(pstate[key], torch.Tensor) and pstate[key].shape == old.shape:
                pstate[key] = optimizer_fn(key, pstate[key])
        for group in opt.param_groups:
            group["params"] = [new if p is old else p for p in group["params"]]
        if pstate:
            opt.state[new] = pstate


def _update_state_rows(state: dict[str, Any], n_old: int, fn: Callable[[torch.Tensor], torch.Tensor]) -> None:
    for key, v in state.items():
        if isinstance(v, torch.Tensor) and v.ndim >= 1 and v.shape[0] == n_old and key not in ("binoms",):
            state[key] = fn(v)


@torch.no_grad()
def duplicate(
    params: dict[str, nn.Parameter],
    optimizers: dict[str, torch.optim.Optimizer],
    state: dict[str, Any],
    mask: torch.Tensor,
) -> None:
    """Append copies of the masked Gaussians (zero Adam moments for the copies).

    Args:
        params: parameters (modified).
        optimizers: optimizers (modified).
        state: per-Gaussian state tensors (rows appended).
        mask: (N,) bool.
    """
    sel = torch.where(mask)[0]
    n = params["means"].shape[0]
    update_params_and_optimizers(
        lambda _, p: torch.cat([p, p[sel]]),
        lambda _, v: torch.cat([v, torch.zeros_like(v[sel])]),
        params,
        optimizers,
    )
    _update_state_rows(state, n, lambda v: torch.cat([v, v[sel]]))


@torch.no_grad()
def split(
    params: dict[str, nn.Parameter],
    optimizers: dict[str, torch.optim.Optimizer],
    state: dict[str, Any],
    mask: torch.Tensor,
    generator: torch.Generator,
) -> None:
    """Replace each masked Gaussian by two children sampled from it, with scales divided by 1.6 (3DGS).

    The children go to the end of the arrays; unmasked Gaussians keep their relative order.

    Args:
        params: parameters (modified).
        optimizers: optimizers (modified).
        state: per-Gaussian state (children copy the parent's rows).
        mask: (N,) bool.
        generator: RNG for the child positions.
    """
    sel = torch.where(mask)[0]
    rest = torch.where(~mask)[0]
    n = params["means"].shape[0]
    scales = torch.exp(params["log_scales"][sel])
    rot = quat_to_rotmat(params["quats"][sel])
    noise = torch.randn(2, sel.numel(), 3, generator=generator, dtype=scales.dtype)
    samples = torch.einsum("nij,nj,bnj->bni", rot, scales, noise)  # (2, S, 3)

    def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
        if name == "means":
            child = (p[sel][None] + samples).reshape(-1, 3)
        elif name == "log_scales":
            child = torch.log(scales / 1.6).repeat(2, 1)
        else:
            child = p[sel].repeat([2] + [1] * (p.ndim - 1))
        return torch.cat([p[rest], child])

    update_params_and_optimizers(
        param_fn,
        lambda _, v: torch.cat([v[rest], torch.zeros((2 * sel.numel(), *v.shape[1:]), dtype=v.dtype)]),
        params,
        optimizers,
    )
    _update_state_rows(state, n, lambda v: torch.cat([v[rest], v[sel].repeat([2] + [1] * (v.ndim - 1))]))


@torch.no_grad()
def remove(
    params: dict[str, nn.Parameter],
    optimizers: dict[str, torch.optim.Optimizer],
    state: dict[str, Any],
    mask: torch.Tensor,
) -> None:
    """Delete the masked Gaussians.

    Args:
        params: parameters (modified).
        optimizers: optimizers (modified).
        state: per-Gaussian state (rows deleted).
        mask: (N,) bool, True = remove.
    """
    keep = torch.where(~mask)[0]
    n = params["means"].shape[0]
    update_params_and_optimizers(lambda _, p: p[keep], lambda _, v: v[keep], params, optimizers)
    _update_state_rows(state, n, lambda v: v[keep])


@torch.no_grad()
def reset_opacity(
    params: dict[str, nn.Parameter], optimizers: dict[str, torch.optim.Optimizer], value: float
) -> None:
    """Clamp all opacities to at most ``value`` and zero their Adam moments (3DGS opacity reset).

    Args:
        params: parameters (modified).
        optimizers: optimizers (modified).
        value: maximum opacity after the reset, in (0, 1).
    """
    cap = math.log(value / (1.0 - value))
    update_params_and_optimizers(
        lambda _, p: p.clamp(max=cap),
        lambda _, v: torch.zeros_like(v),
        params,
        optimizers,
        ["opacity_logits"],
    )


def binomial_table(n_max: int = 51) -> torch.Tensor:
    """Binomial coefficients C(n, k) for 0 <= n, k < n_max, float64.

    Args:
        n_max: table size.

    Returns:
        (n_max, n_max) tensor.
    """
    t = torch.zeros(n_max, n_max, dtype=torch.float64)
    for n in range(n_max):
        for k in range(n + 1):
            t[n, k] = math.comb(n, k)
    return t


def compute_relocation(
    opacities: torch.Tensor, scales: torch.Tensor, ratios: torch.Tensor, binoms: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Opacity and scale of ``ratio`` copies of a Gaussian that render like the original (3DGS-MCMC eq. 9).

    ``o' = 1 - (1 - o)^(1/n)``;
    ``s' = s o / sum_{i=1..n} sum_{k=0..i-1} C(i-1, k) (-1)^k o'^(k+1) / sqrt(k+1)``,
    evaluated with the hockey-stick identity ``sum_{i=k+1..n} C(i-1, k) = C(n, k+1)`` in float64.

    Args:
        opacities: (M,) opacities of the source Gaussians.
        scales: (M, 3) linear scales.
        ratios: (M,) number of copies (including the source), clamped to [1, n_max - 1].
        binoms: (n_max, n_max) table from :func:`binomial_table`.

    Returns:
        ``(new_opacities (M,), new_scales (M, 3))`` in the input dtype.
    """
    n_max = binoms.shape[0]
    r = ratios.long().clamp(1, n_max - 1)
    o = opacities.to(torch.float64)
    new_o = 1.0 - torch.pow(1.0 - o, 1.0 / r.to(torch.float64))
    k = torch.arange(n_max - 1, dtype=torch.float64)  # k = 0..n_max-2
    sign = torch.where(k.long() % 2 == 0, 1.0, -1.0).to(torch.float64)
    terms = sign / torch.sqrt(k + 1.0) * new_o[:, None] ** (k[None] + 1.0)  # (M, n_max-1)
    coef = binoms[r][:, 1:]  # C(n, k+1) for k = 0..n_max-2 (zero past n)
    denom = (coef * terms).sum(dim=1)
    new_s = scales.to(torch.float64) * (o / denom)[:, None]
    return new_o.to(opacities.dtype), new_s.to(scales.dtype)


def _multinomial(weights: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    w = weights.to(torch.float64).clamp_min(0.0)
    if not torch.isfinite(w).all() or float(w.sum()) <= 0.0:
        w = torch.ones_like(w)
    return torch.multinomial(w, n, replacement=True, generator=generator)


# ------------------------------------------------------------------------------------------------ strategies


@dataclass(frozen=True)
class DefaultStrategy:
    """3DGS adaptive density control (gsplat ``DefaultStrategy`` defaults; see module docstring).

    Attributes:
        prune_opa: prune Gaussians with opacity below this.
        grow_grad2d: densify when the mean normalised screen-space gradient exceeds this.
        grow_scale3d: duplicate below / split above ``grow_scale3d x scene_scale`` (max axis scale).
        grow_scale2d: also split when the max 2D radius / max(W, H) exceeds this (before
            refine_scale2d_stop_iter).
        prune_scale3d: after the first reset, prune when the max scale exceeds
            ``prune_scale3d x scene_scale``.
        prune_scale2d: also prune on 2D radius / max(W, H) (before refine_scale2d_stop_iter).
        refine_scale2d_stop_iter: last step using the 2D-radius criteria (0 = never).
        refine_start_iter: first step (exclusive) of densification.
        refine_stop_iter: step at which densification and statistics stop.
        refine_every: densification period.
        reset_every: opacity reset period.
        pause_refine_after_reset: skip refinement for this many steps after a reset.
        cap_max: optional Gaussian budget: growth is limited to the highest-gradient candidates so that the
            count after growing never exceeds it (None = unbounded, as 3DGS).
    """

    prune_opa: float = 0.005
    grow_grad2d: float = 0.0002
    grow_scale3d: float = 0.01
    grow_scale2d: float = 0.05
    prune_scale3d: float = 0.1
    prune_scale2d: float = 0.15
    refine_scale2d_stop_iter: int = 0
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    refine_every: int = 100
    reset_every: int = 3000
    pause_refine_after_reset: int = 0
    cap_max: int | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.prune_opa < 0.5:
            raise StrategyError(f"DefaultStrategy.prune_opa must be in (0, 0.5), got {self.prune_opa}")
        for name in ("refine_every", "reset_every"):
            if getattr(self, name) <= 0:
                raise StrategyError(f"DefaultStrategy.{name} must be > 0, got {getattr(self, name)}")
        if self.cap_max is not None and self.cap_max <= 0:
            raise StrategyError(f"DefaultStrategy.cap_max must be > 0 or None, got {self.cap_max}")

    def initialize_state(self, n: int, scene_scale: float, seed: int) -> dict[str, Any]:
        """Fresh state.

        Args:
            n: current number of Gaussians.
            scene_scale: scene extent (world units) multiplying the 3D scale thresholds.
            seed: seed of the split RNG.

        Returns:
            dict with ``grad2d`` (N,), ``count`` (N,), ``radii`` (N,), ``scene_scale``, ``generator``.
        """
        return {
            "grad2d": torch.zeros(n),
            "count": torch.zeros(n),
            "radii": torch.zeros(n),
            "scene_scale": float(scene_scale),
            "generator": torch.Generator().manual_seed(int(seed)),
        }

    def step_pre_backward(self, info: dict[str, Any]) -> None:
        """Ask autograd to keep the screen-space means' gradient.

        Args:
            info: rasterizer meta with ``means2d`` (C, N, 2).
        """
        if info["means2d"].requires_grad:
            info["means2d"].retain_grad()

    @torch.no_grad()
    def update_state(self, state: dict[str, Any], info: dict[str, Any]) -> None:
        """Accumulate the normalised ``||dL/dmeans2d||`` of the visible Gaussians.

        Args:
            state: strategy state.
            info: meta with ``means2d`` (C, N, 2) holding ``.grad``, ``radii`` (C, N) or (C, N, 2), ``width``,
                ``height``.

        Raises:
            StrategyError: if ``means2d`` has no gradient.
        """
        m2d = info["means2d"]
        if m2d.grad is None:
            raise StrategyError("DefaultStrategy: meta['means2d'] has no gradient (call step_pre_backward)")
        grads = m2d.grad.detach().clone()
        if grads.ndim == 2:
            grads = grads[None]
        c = grads.shape[0]
        grads[..., 0] *= info["width"] / 2.0 * c
        grads[..., 1] *= info["height"] / 2.0 * c
        radii = info["radii"]
        if radii.ndim == 1:
            radii = radii[None]
        if radii.ndim == 3:
            visible = (radii > 0).all(dim=-1)
            rmax = radii.max(dim=-1).values
        else:
            visible = radii > 0
            rmax = radii
        gs_ids = torch.where(visible)[1]
        state["grad2d"].index_add_(0, gs_ids, grads[visible].norm(dim=-1).to(state["grad2d"].dtype))
        state["count"].index_add_(0, gs_ids, torch.ones(gs_ids.numel(), dtype=state["count"].dtype))
        if self.refine_scale2d_stop_iter > 0:
            r = rmax[visible].to(state["radii"].dtype) / float(max(info["width"], info["height"]))
            # amax over every camera that sees a Gaussian (an indexed assignment keeps an arbitrary one)
            state["radii"].scatter_reduce_(0, gs_ids, r, reduce="amax")

    @torch.no_grad()
    def step_post_backward(
        self,
        params: dict[str, nn.Parameter],
        optimizers: dict[str, torch.optim.Optimizer],
        state: dict[str, Any],
        step: int,
        info: dict[str, Any],
    ) -> dict[str, int]:
        """Update statistics, then grow / prune / reset on schedule.

        Args:
            params: parameters (modified).
            optimizers: optimizers (modified).
            state: strategy state (modified).
            step: current step (0-based).
            info: rasterizer meta of this step (see :meth:`update_state`).

        Returns:
            Counts of this step: ``{"duplicated", "split", "pruned", "reset"}``.
        """
        out = {"duplicated": 0, "split": 0, "pruned": 0, "reset": 0}
        if step >= self.refine_stop_iter:
            return out
        self.update_state(state, info)
        if (
            step > self.refine_start_iter
            and step % self.refine_every == 0
            and step % self.reset_every >= self.pause_refine_after_reset
        ):
            out["duplicated"], out["split"] = self.grow(params, optimizers, state, step)
            out["pruned"] = self.prune(params, optimizers, state, step)
            state["grad2d"].zero_()
            state["count"].zero_()
            state["radii"].zero_()
        if step % self.reset_every == 0 and step > 0:
            reset_opacity(params, optimizers, 2.0 * self.prune_opa)
            out["reset"] = 1
        return out

    @torch.no_grad()
    def grow(
        self,
        params: dict[str, nn.Parameter],
        optimizers: dict[str, torch.optim.Optimizer],
        state: dict[str, Any],
        step: int,
    ) -> tuple[int, int]:
        """Duplicate small and split large Gaussians whose mean screen gradient is above ``grow_grad2d``.

        Args:
            params: parameters (modified).
            optimizers: optimizers (modified).
            state: strategy state (modified).
            step: current step.

        Returns:
            ``(n_duplicated, n_split)``.
        """
        grads = state["grad2d"] / state["count"].clamp_min(1.0)
        high = grads > self.grow_grad2d
        small = torch.exp(params["log_scales"]).max(dim=-1).values <= self.grow_scale3d * state["scene_scale"]
        is_dup = high & small
        is_split = high & ~small
        if step < self.refine_scale2d_stop_iter:
            is_split |= state["radii"] > self.grow_scale2d
        if self.cap_max is not None:
            room = max(0, self.cap_max - params["means"].shape[0])
            cand = is_dup | is_split
            if int(cand.sum()) > room:
                score = torch.where(cand, grads, torch.full_like(grads, -1.0))
                keep = torch.zeros_like(cand)
                keep[torch.argsort(score, descending=True, stable=True)[:room]] = True
                is_dup &= keep
                is_split &= keep
        n_dup, n_split = int(is_dup.sum()), int(is_split.sum())
        if n_dup:
            duplicate(params, optimizers, state, is_dup)
        is_split = torch.cat([is_split, torch.zeros(n_dup, dtype=torch.bool)])
        if n_split:
            split(params, optimizers, state, is_split, state["generator"])
        return n_dup, n_split

    @torch.no_grad()
    def prune(
        self,
        params: dict[str, nn.Parameter],
        optimizers: dict[str, torch.optim.Optimizer],
        state: dict[str, Any],
        step: int,
    ) -> int:
        """Remove transparent (and, after the first reset, oversized) Gaussians.

        Args:
            params: parameters (modified).
            optimizers: optimizers (modified).
            state: strategy state (modified).
            step: current step.

        Returns:
            Number removed.
        """
        is_prune = torch.sigmoid(params["opacity_logits"]) < self.prune_opa
        if step > self.reset_every:
            too_big = (
                torch.exp(params["log_scales"]).max(dim=-1).values > self.prune_scale3d * state["scene_scale"]
            )
            if step < self.refine_scale2d_stop_iter:
                too_big |= state["radii"] > self.prune_scale2d
            is_prune |= too_big
        n = int(is_prune.sum())
        if n:
            remove(params, optimizers, state, is_prune)
        return n


@dataclass(frozen=True)
class MCMCStrategy:
    """Fixed-budget 3DGS-MCMC strategy (gsplat ``MCMCStrategy`` defaults; see module docstring).

    Attributes:
        cap_max: maximum number of Gaussians.
        noise_lr: position-noise multiplier (times the current means learning rate).
        refine_start_iter: first step (exclusive) of relocation/growth.
        refine_stop_iter: step at which relocation/growth stops (noise continues).
        refine_every: relocation/growth period.
        min_opacity: Gaussians at or below this opacity are "dead" and relocated.
        grow_factor: growth per refinement (1.05 = +5 %).
    """

    cap_max: int = 1_000_000
    noise_lr: float = 5e5
    refine_start_iter: int = 500
    refine_stop_iter: int = 25_000
    refine_every: int = 100
    min_opacity: float = 0.005
    grow_factor: float = 1.05

    def __post_init__(self) -> None:
        if self.cap_max <= 0:
            raise StrategyError(f"MCMCStrategy.cap_max must be > 0, got {self.cap_max}")
        if self.refine_every <= 0:
            raise StrategyError(f"MCMCStrategy.refine_every must be > 0, got {self.refine_every}")
        if not 0.0 < self.min_opacity < 1.0:
            raise StrategyError(f"MCMCStrategy.min_opacity must be in (0, 1), got {self.min_opacity}")
        if self.grow_factor < 1.0:
            raise StrategyError(f"MCMCStrategy.grow_factor must be >= 1, got {self.grow_factor}")

    def initialize_state(self, n: int, scene_scale: float, seed: int) -> dict[str, Any]:
        """Fresh state.

        Args:
            n: current number of Gaussians (unused; for interface symmetry).
            scene_scale: scene extent (unused by MCMC; kept in the state for reporting).
            seed: RNG seed for sampling and noise.

        Returns:
            dict with ``binoms``, ``scene_scale``, ``generator``.
        """
        del n
        return {
            "binoms": binomial_table(51),
            "scene_scale": float(scene_scale),
            "generator": torch.Generator().manual_seed(int(seed)),
        }

    def step_pre_backward(self, info: dict[str, Any]) -> None:
        """Nothing to do (MCMC does not use screen-space gradients).

        Args:
            info: rasterizer meta (unused).
        """
        del info

    @torch.no_grad()
    def step_post_backward(
        self,
        params: dict[str, nn.Parameter],
        optimizers: dict[str, torch.optim.Optimizer],
        state: dict[str, Any],
        step: int,
        lr: float,
    ) -> dict[str, int]:
        """Relocate and grow on schedule, then add position noise.

        Args:
            params: parameters (modified).
            optimizers: optimizers (modified).
            state: strategy state.
            step: current step (0-based).
            lr: current learning rate of the means.

        Returns:
            ``{"relocated": n, "added": m}`` of this step.
        """
        out = {"relocated": 0, "added": 0}
        if self.refine_start_iter < step < self.refine_stop_iter and step % self.refine_every == 0:
            out["relocated"] = self.relocate(params, optimizers, state)
            out["added"] = self.add_new(params, optimizers, state)
        self.inject_noise(params, state, lr * self.noise_lr)
        return out

    @torch.no_grad()
    def relocate(
        self,
        params: dict[str, nn.Parameter],
        optimizers: dict[str, torch.optim.Optimizer],
        state: dict[str, Any],
    ) -> int:
        """Move dead Gaussians onto live ones sampled by opacity.

        Args:
            params: parameters (modified).
            optimizers: optimizers (moments of the touched rows zeroed).
            state: strategy state.

        Returns:
            Number of relocated Gaussians.
        """
        opac = torch.sigmoid(params["opacity_logits"])
        dead = opac <= self.min_opacity
        n_dead = int(dead.sum())
        if n_dead == 0 or n_dead == opac.numel():
            return 0
        dead_idx = torch.where(dead)[0]
        alive_idx = torch.where(~dead)[0]
        src = alive_idx[_multinomial(opac[alive_idx], n_dead, state["generator"])]
        ratios = torch.bincount(src, minlength=opac.numel())[src] + 1
        new_o, new_s = compute_relocation(
            opac[src], torch.exp(params["log_scales"][src]), ratios, state["binoms"]
        )
        eps = torch.finfo(torch.float32).eps
        new_o = new_o.clamp(min=self.min_opacity, max=1.0 - eps)

        def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
            p = p.clone()
            if name == "opacity_logits":
                p[src] = torch.logit(new_o)
            elif name == "log_scales":
                p[src] = torch.log(new_s)
            p[dead_idx] = p[src]
            return p

        def opt_fn(_: str, v: torch.Tensor) -> torch.Tensor:
            v = v.clone()
            v[src] = 0
            v[dead_idx] = 0
            return v

        update_params_and_optimizers(param_fn, opt_fn, params, optimizers)
        return n_dead

    @torch.no_grad()
    def add_new(
        self,
        params: dict[str, nn.Parameter],
        optimizers: dict[str, torch.optim.Optimizer],
        state: dict[str, Any],
    ) -> int:
        """Grow by ``grow_factor`` up to ``cap_max`` by splitting Gaussians sampled by opacity.

        Args:
            params: parameters (modified).
            optimizers: optimizers (modified).
            state: strategy state.

        Returns:
            Number of Gaussians added.
        """
        n = params["means"].shape[0]
        n_new = max(0, min(self.cap_max, int(self.grow_factor * n)) - n)
        if n_new == 0:
            return 0
        opac = torch.sigmoid(params["opacity_logits"])
        src = _multinomial(opac, n_new, state["generator"])
        ratios = torch.bincount(src, minlength=n)[src] + 1
        new_o, new_s = compute_relocation(
            opac[src], torch.exp(params["log_scales"][src]), ratios, state["binoms"]
        )
        eps = torch.finfo(torch.float32).eps
        new_o = new_o.clamp(min=self.min_opacity, max=1.0 - eps)

        def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
            p = p.clone()
            if name == "opacity_logits":
                p[src] = torch.logit(new_o)
            elif name == "log_scales":
                p[src] = torch.log(new_s)
            return torch.cat([p, p[src]])

        def opt_fn(_: str, v: torch.Tensor) -> torch.Tensor:
            v = v.clone()
            v[src] = 0
            return torch.cat([v, torch.zeros((n_new, *v.shape[1:]), dtype=v.dtype)])

        update_params_and_optimizers(param_fn, opt_fn, params, optimizers)
        return n_new

    @torch.no_grad()
    def inject_noise(self, params: dict[str, nn.Parameter], state: dict[str, Any], scaler: float) -> None:
        """Add ``Sigma @ eps x sigmoid(100 (1 - o - 0.995)) x scaler`` to the means (eps ~ N(0, I), seeded).

        Args:
            params: parameters (``means`` modified in place).
            state: strategy state (generator).
            scaler: noise scale (means lr x noise_lr).
        """
        opac = torch.sigmoid(params["opacity_logits"])
        scales = torch.exp(params["log_scales"])
        rot = quat_to_rotmat(params["quats"])
        gate = 1.0 / (1.0 + torch.exp(-100.0 * ((1.0 - opac) - 0.995)))
        eps = torch.randn(params["means"].shape, generator=state["generator"], dtype=params["means"].dtype)
        # Sigma v = R (s^2 * (R^T v)) without forming the (N, 3, 3) covariances.
        v = eps * (gate * scaler)[:, None]
        local = torch.einsum("nji,nj->ni", rot, v) * scales**2
        params["means"].add_(torch.einsum("nij,nj->ni", rot, local))
