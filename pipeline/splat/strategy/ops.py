"""Tensor operations of the densification strategies (gsplat ``strategy/ops.py``): in-place edits of params + Adam.

Every operation works on ``params: Params`` (the :data:`pipeline.splat.model.PARAM_NAMES`
keys: ``means`` (N, 3), ``log_scales`` (N, 3), ``quats`` (N, 4), ``opacity_logits`` (N,), ``sh0`` (N, 1, 3),
``shN`` (N, K-1, 3)) and ``optimizers: Optimizers`` (one Adam per parameter). When rows
are added or removed, the parameter tensor *and* its Adam moments are rebuilt consistently (new rows get zero
moments), and so are the per-Gaussian tensors of the strategy state (first dimension N).

Randomness comes only from the ``torch.Generator`` passed in, so an edit is deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from pipeline.splat._project import quat_to_rotmat
from pipeline.splat.strategy.base import Optimizers, Params, State

ParamFn = Callable[[str, torch.Tensor], torch.Tensor]

# ------------------------------------------------------------------------------------------------- plumbing


def update_params_and_optimizers(
    param_fn: ParamFn,
    optimizer_fn: ParamFn,
    params: Params,
    optimizers: Optimizers,
    names: list[str] | None = None,
) -> None:
    """Replace parameters by ``param_fn(name, p)`` and every Adam moment by ``optimizer_fn(key, v)``.

    Args:
        param_fn: maps (name, old (N, ...) tensor) to the new (N', ...) tensor.
        optimizer_fn: maps (state key, old (N, ...) moment) to the new (N', ...) moment (``step`` is left as is).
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


def _update_state_rows(state: State, n_old: int, fn: Callable[[torch.Tensor], torch.Tensor]) -> None:
    """Apply ``fn`` to every per-Gaussian state tensor ((n_old, ...); the binomial table is not one)."""
    for key, v in state.items():
        if isinstance(v, torch.Tensor) and v.ndim >= 1 and v.shape[0] == n_old and key not in ("binoms",):
            state[key] = fn(v)


# ------------------------------------------------------------------------------------ default-strategy edits


@torch.no_grad()
def duplicate(
params: Params, optimizers: Optimizers, state: State, mask: torch.Tensor) -> None:
    """Append copies of the masked Gaussians (zero Adam moments for the copies): N -> N + S.

    Args:
        params: parameters (modified).
        optimizers: optimizers (modified).
        state: per-Gaussian state tensors (rows appended).
        mask: (N,) bool, S of them True.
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
    params: Params,
    optimizers: Optimizers,
    state: State,
    mask: torch.Tensor,
    generator: torch.Generator,
) -> None:
    """Replace each masked Gaussian by two children sampled from it, scales divided by 1.6 (3DGS): N -> N + S.

    The children go to the end of the arrays; unmasked Gaussians keep their relative order.

    Args:
        params: parameters (modified).
        optimizers: optimizers (modified).
        state: per-Gaussian state (children copy the parent's rows).
        mask: (N,) bool, S of them True.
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
params: Params, optimizers: Optimizers, state: State, mask: torch.Tensor) -> None:
    """Delete the masked Gaussians: N -> N - S.

    Args:
        params: parameters (modified).
        optimizers: optimizers (modified).
        state: per-Gaussian state (rows deleted).
        mask: (N,) bool, True = remove (S of them).
    """
    keep = torch.where(~mask)[0]
    n = params["means"].shape[0]
    update_params_and_optimizers(lambda _, p: p[keep], lambda _, v: v[keep], params, optimizers)
    _update_state_rows(state, n, lambda v: v[keep])


@torch.no_grad()
def reset_opacity(
    params: Params, optimizers: Optimizers, value: float
) -> None:
    """Clamp all (N,) opacities to at most ``value`` and zero their Adam moments (3DGS opacity reset).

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


# --------------------------------------------------------------------------------------- MCMC-strategy edits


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
    """(n,) int64 indices drawn with replacement by (M,) ``weights`` (uniform when they are unusable)."""
    w = weights.to(torch.float64).clamp_min(0.0)
    if not torch.isfinite(w).all() or float(w.sum()) <= 0.0:
        w = torch.ones_like(w)
    return torch.multinomial(w, n, replacement=True, generator=generator)


def _rescaled_sources(
    params: Params,
    opacities: torch.Tensor,
    src: torch.Tensor,
    binoms: torch.Tensor,
    min_opacity: float,
) -> ParamFn:
    """A ``param_fn`` that gives the sampled sources the opacity and scale of their copies (eq. 9).

    Each source appearing ``c`` times in ``src`` will have ``c`` copies besides itself, so its ratio is ``c + 1``.

    Args:
        params: parameters (read only).
        opacities: (N,) current opacities.
        src: (M,) int64 indices of the sources, with repeats.
        binoms: binomial table of :func:`compute_relocation`.
        min_opacity: lower clamp of the new opacities.

    Returns:
        ``fn(name, p)``: a copy of the (N, ...) tensor ``p`` with the ``src`` rows of ``opacity_logits`` and
        ``log_scales`` rewritten (other parameters copied unchanged).
    """
    ratios = torch.bincount(src, minlength=opacities.numel())[src] + 1
    new_o, new_s = compute_relocation(
        opacities[src], torch.exp(params["log_scales"][src]), ratios, binoms
    )
    eps = torch.finfo(torch.float32).eps
    new_o = new_o.clamp(min=min_opacity, max=1.0 - eps)
    new_rows = {"opacity_logits": torch.logit(new_o), "log_scales": torch.log(new_s)}

    def rescaled(name: str, p: torch.Tensor) -> torch.Tensor:
        p = p.clone()
        if name in new_rows:
            p[src] = new_rows[name]
        return p

    return rescaled


def _zero_rows(v: torch.Tensor, *rows: torch.Tensor) -> torch.Tensor:
    """A copy of the (N, ...) moment ``v`` with the given row indices zeroed."""
    v = v.clone()
    for idx in rows:
        v[idx] = 0
    return v


@torch.no_grad()
def relocate(
    params: Params,
    optimizers: Optimizers,
    mask: torch.Tensor,
    binoms: torch.Tensor,
    min_opacity: float,
    generator: torch.Generator,
) -> None:
    """Move the masked ("dead") Gaussians onto live ones sampled by opacity (3DGS-MCMC); N is unchanged.

    The sources and their copies share the rescaled opacity and scale (:func:`compute_relocation`); the Adam
    moments of every touched row are zeroed. At least one Gaussian must be alive.

    Args:
        params: parameters (modified).
        optimizers: optimizers (modified).
        mask: (N,) bool, True = dead (D of them).
        binoms: binomial table of :func:`compute_relocation`.
        min_opacity: lower clamp of the new opacities.
        generator: RNG for the sampling.
    """
    opac = torch.sigmoid(params["opacity_logits"])
    dead_idx = torch.where(mask)[0]
    alive_idx = torch.where(~mask)[0]
    src = alive_idx[_multinomial(opac[alive_idx], dead_idx.numel(), generator)]  # (D,)
    rescaled = _rescaled_sources(params, opac, src, binoms, min_opacity)

    def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
        p = rescaled(name, p)
        p[dead_idx] = p[src]
        return p

    update_params_and_optimizers(param_fn, lambda _, v: _zero_rows(v, src, dead_idx), params, optimizers)


@torch.no_grad()
def sample_add(
    params: Params,
    optimizers: Optimizers,
    n_new: int,
    binoms: torch.Tensor,
    min_opacity: float,
    generator: torch.Generator,
) -> None:
    """Append ``n_new`` copies of Gaussians sampled by opacity (3DGS-MCMC growth): N -> N + n_new.

    Sources and copies share the rescaled opacity and scale (:func:`compute_relocation`); the sources' Adam
    moments are zeroed and the copies start with zero moments.

    Args:
        params: parameters (modified).
        optimizers: optimizers (modified).
        n_new: number of Gaussians to add (> 0).
        binoms: binomial table of :func:`compute_relocation`.
        min_opacity: lower clamp of the new opacities.
        generator: RNG for the sampling.
    """
    opac = torch.sigmoid(params["opacity_logits"])
    src = _multinomial(opac, n_new, generator)  # (n_new,)
    rescaled = _rescaled_sources(params, opac, src, binoms, min_opacity)

    def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
        p = rescaled(name, p)
        return torch.cat([p, p[src]])

    def opt_fn(_: str, v: torch.Tensor) -> torch.Tensor:
        return torch.cat([_zero_rows(v, src), torch.zeros((n_new, *v.shape[1:]), dtype=v.dtype)])

    update_params_and_optimizers(param_fn, opt_fn, params, optimizers)


@torch.no_grad()
def inject_noise_to_position(
    params: Params, scaler: float, generator: torch.Generator
) -> None:
    """Add ``Sigma @ eps x sigmoid(100 (1 - o - 0.995)) x scaler`` to the (N, 3) means (eps ~ N(0, I)).

    Args:
        params: parameters (``means`` modified in place).
        scaler: noise scale (means lr x noise_lr).
        generator: RNG for ``eps``.
    """
    opac = torch.sigmoid(params["opacity_logits"])
    scales = torch.exp(params["log_scales"])
    rot = quat_to_rotmat(params["quats"])
    gate = 1.0 / (1.0 + torch.exp(-100.0 * ((1.0 - opac) - 0.995)))
    eps = torch.randn(params["means"].shape, generator=generator, dtype=params["means"].dtype)
    # Sigma v = R (s^2 * (R^T v)) without forming the (N, 3, 3) covariances.
    v = eps * (gate * scaler)[:, None]
    local = torch.einsum("nji,nj->ni", rot, v) * scales**2
    params["means"].add_(torch.einsum("nij,nj->ni", rot, local))
