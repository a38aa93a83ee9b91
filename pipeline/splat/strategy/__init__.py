"""Densification strategies (gsplat style): explicit configs, explicit state, in-place edits of params + Adam.

Laid out as gsplat's ``strategy/`` package:

* :mod:`~pipeline.splat.strategy.base`: :class:`Strategy` (state layout, hooks) and :class:`StrategyError`;
* :mod:`~pipeline.splat.strategy.default`: :class:`DefaultStrategy` (3DGS adaptive density control);
* :mod:`~pipeline.splat.strategy.mcmc`: :class:`MCMCStrategy` (3DGS as MCMC, fixed budget);
* :mod:`~pipeline.splat.strategy.ops`: the tensor edits (duplicate, split, remove, reset opacity, relocate,
  sample-add, position noise) on ``params`` and their Adam moments.

Randomness comes only from the ``torch.Generator`` in the state (seeded), so a run is deterministic.
"""

from pipeline.splat._project import quat_to_rotmat
from pipeline.splat.strategy.base import Strategy, StrategyError
from pipeline.splat.strategy.default import DefaultStrategy
from pipeline.splat.strategy.mcmc import MCMCStrategy
from pipeline.splat.strategy.ops import (
    binomial_table,
    compute_relocation,
    duplicate,
    inject_noise_to_position,
    relocate,
    remove,
    reset_opacity,
    sample_add,
    split,
    update_params_and_optimizers,
)

__all__ = [
    "DefaultStrategy",
    "MCMCStrategy",
    "Strategy",
    "StrategyError",
    "binomial_table",
    "compute_relocation",
    "duplicate",
    "inject_noise_to_position",
    "quat_to_rotmat",
    "relocate",
    "remove",
    "reset_opacity",
    "sample_add",
    "split",
    "update_params_and_optimizers",
]
