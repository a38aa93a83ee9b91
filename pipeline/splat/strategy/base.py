"""What every densification strategy shares: the error type, the state layout and the validation helper.

A strategy (gsplat ``Strategy`` style) is a frozen dataclass of hyper-parameters; everything that changes during
training lives in the ``state`` dict it creates with :meth:`Strategy.initialize_state` and the training loop
passes back on every call. The loop calls, each step:

* ``step_pre_backward(info)`` before ``loss.backward()`` (``info`` = the rasterizer meta of the step);
* ``step_post_backward(params, optimizers, state, step, ...)`` after the optimizer step. Its last argument is the
  rasterizer meta for :class:`~pipeline.splat.strategy.DefaultStrategy` and the current means learning rate for
  :class:`~pipeline.splat.strategy.MCMCStrategy` (as in gsplat), so it is not part of this base class.

``params`` is a ``dict[str, nn.Parameter]`` with the :data:`pipeline.splat.model.PARAM_NAMES` keys (each of
shape (N, ...)), ``optimizers`` one ``torch.optim.Adam`` per parameter; the tensor edits on both are in
:mod:`pipeline.splat.strategy.ops`.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from pipeline.errors import ConfigError

Params = dict[str, nn.Parameter]
"""Gaussian parameters by :data:`pipeline.splat.model.PARAM_NAMES` name, each (N, ...)."""
Optimizers = dict[str, torch.optim.Optimizer]
"""One optimizer (Adam) per parameter name."""
State = dict[str, Any]
"""Strategy state: per-Gaussian tensors (N, ...), ``scene_scale``, ``generator`` and strategy entries."""


class StrategyError(ConfigError):
    """Invalid strategy configuration or inputs (the message names the field)."""


class Strategy:
    """Base of the strategies: shared state entries, a no-op ``step_pre_backward`` and field validation.

    Subclasses are frozen dataclasses; they add their own state entries through :meth:`_own_state`.
    """

    def initialize_state(self, n: int, scene_scale: float, seed: int) -> dict[str, Any]:
        """Fresh state.

        Args:
            n: current number of Gaussians.
            scene_scale: scene extent (world units) multiplying the 3D scale thresholds (kept for reporting
                where a strategy has none).
            seed: seed of the strategy's RNG (splits, sampling, noise).

        Returns:
            The strategy's own entries (:meth:`_own_state`), then ``scene_scale`` (float) and ``generator``
            (a seeded ``torch.Generator``, the only source of randomness of the strategy).
        """
        return {
            **self._own_state(n),
            "scene_scale": float(scene_scale),
            "generator": torch.Generator().manual_seed(int(seed)),
        }

    def _own_state(self, n: int) -> dict[str, torch.Tensor]:
        """State entries specific to the strategy (none here).

        Args:
            n: current number of Gaussians.

        Returns:
            Name -> tensor; tensors whose first dimension is N follow the Gaussians through every edit.
        """
        del n
        return {}

    def step_pre_backward(self, info: dict[str, Any]) -> None:
        """Hook before ``loss.backward()``; nothing to do unless a strategy needs screen-space gradients.

        Args:
            info: rasterizer meta of the step (unused here).
        """
        del info

    def _require_positive(self, *names: str) -> None:
        """Check that the named fields are > 0.

        Args:
            names: field names.

        Raises:
            StrategyError: naming the first field that is not, as ``<Class>.<field> must be > 0, got <v>``.
        """
        for name in names:
            if getattr(self, name) <= 0:
                raise StrategyError(f"{type(self).__name__}.{name} must be > 0, got {getattr(self, name)}")
