"""Densification strategies: grow / split / prune / reset, MCMC relocation and budget, Adam consistency."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from pipeline.splat.model import PARAM_NAMES, GaussianModel, activate
from pipeline.splat.rasterize import rasterization
from pipeline.splat.strategy import (
    DefaultStrategy,
    MCMCStrategy,
    StrategyError,
    binomial_table,
    compute_relocation,
    quat_to_rotmat,
)


def make_params(n: int, seed: int = 0) -> tuple[dict[str, nn.Parameter], dict[str, torch.optim.Optimizer]]:
    """Random parameters whose Adam optimizers have taken one real step (so moments are non-zero)."""
    g = torch.Generator().manual_seed(seed)
    t = {
        "means": torch.randn(n, 3, generator=g),
        "log_scales": torch.full((n, 3), math.log(0.005)),
        "quats": torch.randn(n, 4, generator=g),
        "opacity_logits": torch.randn(n, generator=g),
        "sh0": torch.randn(n, 1, 3, generator=g),
        "shN": torch.randn(n, 3, 3, generator=g),
    }
    params = {k: nn.Parameter(v) for k, v in t.items()}
    opts: dict[str, torch.optim.Optimizer] = {
        k: torch.optim.Adam([params[k]], lr=1e-3, eps=1e-15) for k in params
    }
    loss = torch.stack([(p**2).sum() for p in params.values()]).sum()
    loss.backward()
    for o in opts.values():
        o.step()
        o.zero_grad()
    return params, opts


def assert_optimizers_consistent(
    params: dict[str, nn.Parameter], opts: dict[str, torch.optim.Optimizer]
) -> None:
    for name in PARAM_NAMES:
        p = params[name]
        opt = opts[name]
        assert opt.param_groups[0]["params"][0] is p, name
        st = opt.state[p]
        assert st["exp_avg"].shape == p.shape and st["exp_avg_sq"].shape == p.shape, name


def test_default_grow_duplicates_small_splits_large_prunes_transparent() -> None:
    params, opts = make_params(6)
    with torch.no_grad():
        params["log_scales"][3:] = math.log(0.5)  # large (> grow_scale3d x scene_scale = 0.01)
        params["opacity_logits"][:] = 2.0
        params["opacity_logits"][5] = -8.0  # transparent, below prune_opa
    old = {k: v.detach().clone() for k, v in params.items()}
    old_avg = opts["means"].state[params["means"]]["exp_avg"].clone()
    strat = DefaultStrategy(refine_start_iter=0, refine_every=10, reset_every=1000)
    state = strat.initialize_state(6, scene_scale=1.0, seed=0)
    state["grad2d"][:] = torch.tensor([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    state["count"][:] = 1.0
    n_dup, n_split = strat.grow(params, opts, state, step=10)
    assert (n_dup, n_split) == (1, 1)
    # rows: kept [0,1,2,4,5] + duplicate of 0 (appended before the split) -> then split removes 3, appends 2.
    means = params["means"].detach()
    assert means.shape[0] == 6 - 1 + 1 + 2
    assert torch.equal(means[:5], old["means"][[0, 1, 2, 4, 5]])
    assert torch.equal(means[5], old["means"][0])  # the duplicate
    children = means[6:]
    assert not torch.equal(children[0], children[1])
    assert (children - old["means"][3]).norm(dim=1).max() < 0.5 * 5  # sampled within a few sigma
    assert torch.allclose(torch.exp(params["log_scales"][6:]), torch.full((2, 3), 0.5 / 1.6))
    # Adam moments: kept rows keep theirs, new rows start at zero.
    avg = opts["means"].state[params["means"]]["exp_avg"]
    assert torch.equal(avg[:5], old_avg[[0, 1, 2, 4, 5]])
    assert torch.count_nonzero(avg[5:]) == 0
    assert_optimizers_consistent(params, opts)
    assert state["grad2d"].shape == (8,)
    n_pruned = strat.prune(params, opts, state, step=10)
    assert n_pruned == 1 and params["means"].shape[0] == 7
    assert torch.sigmoid(params["opacity_logits"]).min() > strat.prune_opa
    assert_optimizers_consistent(params, opts)
    # An optimizer step still works after the surgery.
    torch.stack([(p**2).sum() for p in params.values()]).sum().backward()
    for o in opts.values():
        o.step()


def test_default_prunes_oversized_only_after_first_reset_and_resets_opacity() -> None:
    params, opts = make_params(4)
    with torch.no_grad():
        params["log_scales"][0] = math.log(0.5)  # > prune_scale3d x scene_scale = 0.1
        params["opacity_logits"][:] = 3.0
    strat = DefaultStrategy(refine_start_iter=0, refine_every=10, reset_every=20)
    state = strat.initialize_state(4, 1.0, 0)
    assert strat.prune(params, opts, state, step=10) == 0
    assert strat.prune(params, opts, state, step=30) == 1 and params["means"].shape[0] == 3
    # step_post_backward at a reset step clamps opacities to 2 x prune_opa and zeroes their moments.
    means2d = torch.zeros(1, 3, 2, requires_grad=True)
    means2d.grad = torch.zeros(1, 3, 2)
    info = {"means2d": means2d, "radii": torch.ones(1, 3, 2, dtype=torch.int32), "width": 10, "height": 10}
    out = strat.step_post_backward(params, opts, state, step=40, info=info)
    assert out["reset"] == 1
    assert torch.allclose(torch.sigmoid(params["opacity_logits"]).max(), torch.tensor(2 * strat.prune_opa))
    assert torch.count_nonzero(opts["opacity_logits"].state[params["opacity_logits"]]["exp_avg"]) == 0


def test_default_cap_limits_growth_to_highest_gradients() -> None:
    params, opts = make_params(5)
    strat = DefaultStrategy(refine_start_iter=0, cap_max=7)
    state = strat.initialize_state(5, 1.0, 0)
    state["grad2d"][:] = torch.tensor([0.1, 0.5, 0.3, 0.0, 0.2])
    state["count"][:] = 1.0
    before = params["means"].detach().clone()
    n_dup, n_split = strat.grow(params, opts, state, step=600)
    assert n_dup + n_split == 2 and params["means"].shape[0] == 7
    assert torch.equal(params["means"][5:], before[[1, 2]])  # the two highest gradients were duplicated


def test_default_statistics_from_a_real_render() -> None:
    params, opts = make_params(50, seed=1)
    with torch.no_grad():
        params["means"][:, 2] += 4.0  # in front of an identity camera
        params["means"][:5, 2] = -3.0  # behind it
        params["log_scales"][:] = math.log(0.1)
    act = activate(params, 1)
    K = torch.tensor([[[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]])
    img, _, meta = rasterization(
        act["means"],
        act["quats"],
        act["scales"],
        act["opacities"],
        act["colors"],
        torch.eye(4)[None],
        K,
        32,
        24,
        sh_degree=1,
        backend="cpu",
    )
    strat = DefaultStrategy()
    state = strat.initialize_state(50, 1.0, 0)
    strat.step_pre_backward(meta)
    img.mean().backward()
    strat.update_state(state, meta)
    assert torch.all(state["count"][:5] == 0) and torch.all(state["grad2d"][:5] == 0)
    visible = (meta["radii"][0] > 0).all(dim=-1)
    assert torch.equal(state["count"] > 0, visible)
    assert float(state["grad2d"][visible].max()) > 0


def test_compute_relocation_preserves_rendered_opacity() -> None:
    binoms = binomial_table()
    o = torch.tensor([0.3, 0.9, 0.05, 0.6])
    s = torch.rand(4, 3) + 0.1
    new_o, new_s = compute_relocation(o, s, torch.tensor([1, 2, 3, 5]), binoms)
    assert torch.allclose(new_o[0], o[0]) and torch.allclose(new_s[0], s[0])
    n = torch.tensor([1.0, 2.0, 3.0, 5.0])
    assert torch.allclose(1 - (1 - new_o) ** n, o, atol=1e-6)  # n stacked copies have the original opacity
    assert torch.all(new_o[1:] < o[1:]) and torch.all(new_s[1:] < s[1:] * 1.0001)


def test_mcmc_relocates_dead_and_respects_cap() -> None:
    params, opts = make_params(40, seed=2)
    with torch.no_grad():
        params["opacity_logits"][:] = 1.0
        params["opacity_logits"][:10] = -10.0  # dead
    strat = MCMCStrategy(cap_max=44, refine_start_iter=0, refine_every=10, noise_lr=0.0)
    state = strat.initialize_state(40, 1.0, seed=5)
    before = params["means"].detach().clone()
    out = strat.step_post_backward(params, opts, state, step=10, lr=1e-3)
    assert out == {"relocated": 10, "added": 2}  # int(1.05 * 40) = 42
    assert params["means"].shape[0] == 42
    assert torch.sigmoid(params["opacity_logits"]).min() >= strat.min_opacity - 1e-7
    # Every relocated Gaussian sits exactly on a live one.
    for i in range(10):
        assert (params["means"][i] - before[10:]).norm(dim=1).min() == 0
    assert_optimizers_consistent(params, opts)
    for step in (20, 30, 40):
        strat.step_post_backward(params, opts, state, step=step, lr=1e-3)
    assert params["means"].shape[0] == 44  # capped
    out = strat.step_post_backward(params, opts, state, step=50, lr=1e-3)
    assert out["added"] == 0 and params["means"].shape[0] == 44


def test_mcmc_noise_moves_transparent_gaussians_only() -> None:
    params, opts = make_params(20, seed=3)
    with torch.no_grad():
        params["opacity_logits"][:10] = 6.0  # opaque
        params["opacity_logits"][10:] = -8.0  # nearly transparent
        params["log_scales"][:] = math.log(0.1)
    strat = MCMCStrategy(refine_start_iter=1000)
    state = strat.initialize_state(20, 1.0, seed=0)
    before = params["means"].detach().clone()
    strat.step_post_backward(params, opts, state, step=1, lr=1.6e-4)
    moved = (params["means"].detach() - before).norm(dim=1)
    assert moved[:10].max() < 1e-6
    assert moved[10:].min() > 1e-4
    # Equals Sigma @ (eps * gate * scaler) with Sigma = R diag(s^2) R^T and the same seeded eps.
    eps = torch.randn(20, 3, generator=torch.Generator().manual_seed(0))
    opac = torch.sigmoid(params["opacity_logits"].detach())
    gate = 1.0 / (1.0 + torch.exp(-100.0 * ((1.0 - opac) - 0.995)))
    R = quat_to_rotmat(params["quats"].detach())
    cov = R @ torch.diag_embed(torch.exp(params["log_scales"].detach()) ** 2) @ R.transpose(1, 2)
    expect = torch.einsum("nij,nj->ni", cov, eps * gate[:, None] * 1.6e-4 * strat.noise_lr)
    assert torch.allclose(params["means"].detach() - before, expect, atol=1e-6)


def test_strategy_config_validation() -> None:
    with pytest.raises(StrategyError, match="cap_max"):
        MCMCStrategy(cap_max=0)
    with pytest.raises(StrategyError, match="prune_opa"):
        DefaultStrategy(prune_opa=0.7)


def test_quat_to_rotmat_is_orthonormal_wxyz() -> None:
    q = torch.tensor([[math.cos(0.25), 0.0, 0.0, math.sin(0.25)]])  # 0.5 rad about z
    R = quat_to_rotmat(q)[0]
    assert torch.allclose(
        R @ torch.tensor([1.0, 0, 0]), torch.tensor([math.cos(0.5), math.sin(0.5), 0.0]), atol=1e-6
    )
    Rs = quat_to_rotmat(torch.randn(10, 4))
    assert torch.allclose(Rs @ Rs.transpose(1, 2), torch.eye(3).expand(10, 3, 3), atol=1e-5)


def test_model_from_trainer_params_round_trip() -> None:
    params, _ = make_params(7)
    m = GaussianModel.from_tensors(params)
    assert m.sh_degree == 1 and not m.means.requires_grad
    assert torch.equal(m.means, params["means"].detach())
