"""3DGS adaptive density control (gsplat ``DefaultStrategy``, Splatfacto's schedule).

Accumulates the mean norm of the screen-space position gradient over visible views; every ``refine_every`` steps
in ``(refine_start_iter, refine_stop_iter)`` Gaussians with mean gradient > ``grow_grad2d`` are duplicated (max
scale <= ``grow_scale3d x scene_scale``) or split in two (larger; children sampled from the Gaussian, scales /
1.6); then Gaussians with opacity < ``prune_opa`` (and, after the first reset, world size > ``prune_scale3d x
scene_scale``) are removed; every ``reset_every`` steps the opacities are clamped to ``2 x prune_opa``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from pipeline.splat.strategy.base import Optimizers, Params, State, Strategy, StrategyError
from pipeline.splat.strategy.ops import duplicate, remove, reset_opacity, split


@dataclass(frozen=True)
class DefaultStrategy(Strategy):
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
        self._require_positive("refine_every", "reset_every")
        if self.cap_max is not None and self.cap_max <= 0:
            raise StrategyError(f"DefaultStrategy.cap_max must be > 0 or None, got {self.cap_max}")

    def _own_state(self, n: int) -> dict[str, torch.Tensor]:
        """Gradient statistics.

        Args:
            n: current number of Gaussians.

        Returns:
            ``grad2d`` (N,) summed gradient norms, ``count`` (N,) views seen in, ``radii`` (N,) max normalised
            2D radius, all zero.
        """
        return {"grad2d": torch.zeros(n), "count": torch.zeros(n), "radii": torch.zeros(n)}

    def step_pre_backward(self, info: dict[str, Any]) -> None:
        """Ask autograd to keep the screen-space means' gradient.

        Args:
            info: rasterizer meta with ``means2d`` (C, N, 2).
        """
        if info["means2d"].requires_grad:
            info["means2d"].retain_grad()

    @torch.no_grad()
    def update_state(self, state: State, info: dict[str, Any]) -> None:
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
        self, params: Params, optimizers: Optimizers, state: State, step: int, info: dict[str, Any]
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
    def grow(self, params: Params, optimizers: Optimizers, state: State, step: int) -> tuple[int, int]:
        """Duplicate small and split large Gaussians whose mean screen gradient is above ``grow_grad2d``.

        Args:
            params: parameters (modified).
            optimizers: optimizers (modified).
            state: strategy state (the statistics rows follow the copies and children).
            step: current step (the 2D-radius split criterion applies before ``refine_scale2d_stop_iter``).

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
    def prune(self, params: Params, optimizers: Optimizers, state: State, step: int) -> int:
        """Remove transparent (and, after the first reset, oversized) Gaussians.

        Args:
            params: parameters (modified).
            optimizers: optimizers (modified).
            state: strategy state (the removed Gaussians' statistics rows dropped).
            step: current step (oversized Gaussians are pruned only after the first reset).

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
