"""DDPM scheduler and NoMaD action normalisation.

The scheduler reproduces ``diffusers.DDPMScheduler(num_train_timesteps=10, beta_schedule="squaredcos_cap_v2",
clip_sample=True, prediction_type="epsilon")`` with variance_type "fixed_small" (diffusers 0.11.1 as pinned by
visualnav-transformer), with an explicit ``torch.Generator`` for every random draw.

Actions: NoMaD predicts 8 future positions in the current robot frame (x forward, y left) divided by
``metric_waypoint_spacing * waypoint_spacing`` ("spacing units"). The diffusion runs on normalised deltas:
deltas (zero prepended, differences), mapped from [ACTION_MIN, ACTION_MAX] to [-1, 1]; decoding
un-normalises and takes the cumulative sum. The range is NoMaD's (its real-robot data); a model trained here may
carry its own (``NomadConfig.action_min`` / ``action_max``): the simulator's deltas lie in [-1, 1] units, so under
NoMaD's range they span a tenth of the diffusion's [-1, 1] (std ~0.1 against the unit noise).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from pipeline.vnm.errors import InputShapeError, VnmConfigError

ACTION_MIN: tuple[float, float] = (-2.5, -4.0)
ACTION_MAX: tuple[float, float] = (5.0, 4.0)


def squaredcos_cap_v2_betas(num_train_timesteps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Cosine ("squaredcos_cap_v2") beta schedule of Nichol & Dhariwal.

    Args:
        num_train_timesteps: number of diffusion steps T.
        max_beta: cap on each beta.

    Returns:
        (T,) float64 betas.
    """

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(1 - alpha_bar((i + 1) / num_train_timesteps) / alpha_bar(i / num_train_timesteps), max_beta)
        for i in range(num_train_timesteps)
    ]
    return torch.tensor(betas, dtype=torch.float64)


class DDPMScheduler:
    """Minimal DDPM (epsilon prediction, clipped x0, fixed_small variance) for training noise and sampling."""

    def __init__(
        self, num_train_timesteps: int = 10, clip_sample: bool = True, clip_range: float = 1.0
    ) -> None:
        """Build the schedule.

        Args:
            num_train_timesteps: T (NoMaD: 10).
            clip_sample: clip the predicted x0 to [-clip_range, clip_range].
            clip_range: clipping bound.

        Raises:
            VnmConfigError: ``num_train_timesteps`` < 1.
        """
        if num_train_timesteps < 1:
            raise VnmConfigError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
        self.num_train_timesteps = num_train_timesteps
        self.clip_sample = clip_sample
        self.clip_range = clip_range
        self.betas = squaredcos_cap_v2_betas(num_train_timesteps).float()
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)
        self.timesteps = torch.arange(num_train_timesteps - 1, -1, -1)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Forward process q(x_t | x_0).

        Args:
            x0: (B, ...) clean samples.
            noise: same shape, N(0, I).
            t: (B,) long timesteps.

        Returns:
            (B, ...) noisy samples sqrt(ab_t) x0 + sqrt(1 - ab_t) noise.
        """
        ab = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)
        shape = (-1,) + (1,) * (x0.ndim - 1)
        return ab.sqrt().reshape(shape) * x0 + (1 - ab).sqrt().reshape(shape) * noise

    def step(
        self, eps: torch.Tensor, t: int, sample: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        """One reverse step x_t -> x_{t-1}.

        Args:
            eps: (B, ...) predicted noise.
            t: current timestep (num_train_timesteps - 1 .. 0).
            sample: (B, ...) x_t.
            generator: RNG for the variance noise (required for t > 0 to keep results seeded).

        Returns:
            (B, ...) x_{t-1}.
        """
        noise = None
        if t > 0:
            noise = torch.randn(sample.shape, generator=generator, dtype=sample.dtype, device=sample.device)
        return self._step(eps, t, sample, noise)

    def _step(self, eps: torch.Tensor, t: int, sample: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        """:meth:`step` with the variance noise given (elementwise: any batch gives each row the same values)."""
        ab_t = float(self.alphas_cumprod[t])
        ab_prev = float(self.alphas_cumprod[t - 1]) if t > 0 else 1.0
        beta_prod_t = 1.0 - ab_t
        beta_prod_prev = 1.0 - ab_prev
        cur_alpha = ab_t / ab_prev
        cur_beta = 1.0 - cur_alpha
        x0 = (sample - beta_prod_t**0.5 * eps) / ab_t**0.5
        if self.clip_sample:
            x0 = x0.clamp(-self.clip_range, self.clip_range)
        mean = (ab_prev**0.5 * cur_beta / beta_prod_t) * x0 + (
            cur_alpha**0.5 * beta_prod_prev / beta_prod_t
        ) * sample
        if t > 0 and noise is not None:
            var = max(beta_prod_prev / beta_prod_t * cur_beta, 1e-20)
            mean = mean + var**0.5 * noise
        return mean

    def sample(
        self,
        eps_fn: Callable[[torch.Tensor, int], torch.Tensor],
        shape: tuple[int, ...],
        generator: torch.Generator,
    ) -> torch.Tensor:
        """Full reverse process from pure noise.

        Args:
            eps_fn: (x_t, t) -> predicted noise, same shape as x_t.
            shape: sample shape, e.g. (K, 8, 2).
            generator: seeded RNG.

        Returns:
            x_0 of ``shape`` (normalised deltas for NoMaD).
        """
        return self.sample_lanes(eps_fn, shape, [generator])

    def sample_lanes(
        self,
        eps_fn: Callable[[torch.Tensor, int], torch.Tensor],
        lane_shape: tuple[int, ...],
        generators: Sequence[torch.Generator],
    ) -> torch.Tensor:
        """:meth:`sample` of several lanes in one batch, each drawing its noise from its own generator.

        Lane ``l`` draws its noise from ``generators[l]`` in the order one lane alone draws it.

        Args:
            eps_fn: (x_t, t) -> predicted noise for the stacked batch (L * lane_shape[0], ...).
            lane_shape: one lane's sample shape, e.g. (K, 8, 2).
            generators: one seeded RNG per lane.

        Returns:
            x_0 of shape (L * lane_shape[0], *lane_shape[1:]), lane-major.
        """
        x = torch.cat([torch.randn(lane_shape, generator=g) for g in generators])
        for t in self.timesteps.tolist():
            eps = eps_fn(x, int(t))
            noise = torch.cat([torch.randn(lane_shape, generator=g) for g in generators]) if t > 0 else None
            x = self._step(eps, int(t), x, noise)
        return x


def get_delta(actions: torch.Tensor) -> torch.Tensor:
    """Per-step differences with a zero prepended.

    Args:
        actions: (B, T, 2) positions.

    Returns:
        (B, T, 2) deltas (first = first position).
    """
    ex = torch.cat([torch.zeros_like(actions[:, :1]), actions], dim=1)
    return ex[:, 1:] - ex[:, :-1]


Range = tuple[float, float]


def normalize_deltas(deltas: torch.Tensor, lo: Range = ACTION_MIN, hi: Range = ACTION_MAX) -> torch.Tensor:
    """Map deltas from [lo, hi] to [-1, 1] (per axis).

    Args:
        deltas: (..., 2).
        lo: per-axis lower bound (x, y) in spacing units (NoMaD's by default).
        hi: per-axis upper bound.

    Returns:
        (..., 2) normalised deltas.
    """
    lo_t = torch.tensor(lo, dtype=deltas.dtype, device=deltas.device)
    hi_t = torch.tensor(hi, dtype=deltas.dtype, device=deltas.device)
    return (deltas - lo_t) / (hi_t - lo_t) * 2 - 1


def unnormalize_deltas(ndeltas: torch.Tensor, lo: Range = ACTION_MIN, hi: Range = ACTION_MAX) -> torch.Tensor:
    """Inverse of :func:`normalize_deltas`."""
    lo_t = torch.tensor(lo, dtype=ndeltas.dtype, device=ndeltas.device)
    hi_t = torch.tensor(hi, dtype=ndeltas.dtype, device=ndeltas.device)
    return (ndeltas + 1) / 2 * (hi_t - lo_t) + lo_t


def waypoints_to_naction(waypoints: torch.Tensor, lo: Range = ACTION_MIN, hi: Range = ACTION_MAX) -> torch.Tensor:
    """Training target: waypoints (spacing units) -> normalised deltas.

    Args:
        waypoints: (B, T, 2) future positions in the robot frame, in spacing units.
        lo: the deltas' range, lower bound (:func:`normalize_deltas`).
        hi: upper bound.

    Returns:
        (B, T, 2) normalised deltas.

    Raises:
        InputShapeError: not (B, T, 2).
    """
    if waypoints.ndim != 3 or waypoints.shape[-1] != 2:
        raise InputShapeError(f"waypoints: expected (B, T, 2), got {tuple(waypoints.shape)}")
    return normalize_deltas(get_delta(waypoints), lo, hi)


def naction_to_waypoints(naction: torch.Tensor, lo: Range = ACTION_MIN, hi: Range = ACTION_MAX) -> torch.Tensor:
    """Decode diffusion output: normalised deltas -> waypoints in spacing units (``get_action``).

    Args:
        naction: (B, T, 2) normalised deltas.
        lo: the deltas' range the model was trained with, lower bound.
        hi: upper bound.

    Returns:
        (B, T, 2) cumulative positions in spacing units.
    """
    return torch.cumsum(unnormalize_deltas(naction, lo, hi), dim=1)


def metres_to_units(
    xy: torch.Tensor, metric_waypoint_spacing: float, waypoint_spacing: int = 1
) -> torch.Tensor:
    """Metres -> spacing units (divide by metric_waypoint_spacing x waypoint_spacing)."""
    return xy / (metric_waypoint_spacing * waypoint_spacing)


def units_to_metres(xy: torch.Tensor, metres_per_unit: float) -> torch.Tensor:
    """Spacing units -> metres (VNT deployment uses MAX_V / RATE = 0.05 m per unit)."""
    return xy * metres_per_unit
