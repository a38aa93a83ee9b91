"""3DGS as MCMC (Kheradmand et al. 2024; gsplat ``MCMCStrategy``): a fixed Gaussian budget ``cap_max``.

Every ``refine_every`` steps dead Gaussians (opacity <= ``min_opacity``) are relocated onto live ones sampled by
opacity (opacity and scale of source and copies rescaled so that the rendered density is preserved), then the
count grows by 5 % up to ``cap_max``; every step, positions get noise shaped by the covariance and gated by low
opacity. The count never exceeds ``max(cap_max, initial count)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pipeline.splat.strategy.base import Optimizers, Params, State, Strategy, StrategyError
from pipeline.splat.strategy.ops import binomial_table, inject_noise_to_position, relocate, sample_add


@dataclass(frozen=True)
class MCMCStrategy(Strategy):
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
        self._require_positive("cap_max", "refine_every")
        if not 0.0 < self.min_opacity < 1.0:
            raise StrategyError(f"MCMCStrategy.min_opacity must be in (0, 1), got {self.min_opacity}")
        if self.grow_factor < 1.0:
            raise StrategyError(f"MCMCStrategy.grow_factor must be >= 1, got {self.grow_factor}")

    def _own_state(self, n: int) -> dict[str, torch.Tensor]:
        """The binomial table of the relocation formula (MCMC keeps no per-Gaussian statistics).

        Args:
            n: current number of Gaussians (unused).

        Returns:
            ``binoms``: (51, 51) float64 table from :func:`~pipeline.splat.strategy.ops.binomial_table`.
        """
        del n
        return {"binoms": binomial_table(51)}

    @torch.no_grad()
    def step_post_backward(
        self, params: Params, optimizers: Optimizers, state: State, step: int, lr: float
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
    def relocate(self, params: Params, optimizers: Optimizers, state: State) -> int:
        """Move dead Gaussians onto live ones sampled by opacity (none when all or none are dead).

        Args:
            params: parameters (modified).
            optimizers: optimizers (moments of the touched rows zeroed).
            state: strategy state.

        Returns:
            Number of relocated Gaussians.
        """
        dead = torch.sigmoid(params["opacity_logits"]) <= self.min_opacity
        n_dead = int(dead.sum())
        if n_dead == 0 or n_dead == dead.numel():
            return 0
        relocate(params, optimizers, dead, state["binoms"], self.min_opacity, state["generator"])
        return n_dead

    @torch.no_grad()
    def add_new(self, params: Params, optimizers: Optimizers, state: State) -> int:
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
        if n_new:
            sample_add(params, optimizers, n_new, state["binoms"], self.min_opacity, state["generator"])
        return n_new

    @torch.no_grad()
    def inject_noise(self, params: Params, state: State, scaler: float) -> None:
        """Add covariance-shaped, low-opacity-gated noise to the means (see
        :func:`~pipeline.splat.strategy.ops.inject_noise_to_position`).

        Args:
            params: parameters (``means`` modified in place).
            state: strategy state (generator).
            scaler: noise scale (means lr x noise_lr).
        """
        inject_noise_to_position(params, scaler, state["generator"])
