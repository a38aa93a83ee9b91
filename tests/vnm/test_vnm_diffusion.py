"""DDPM schedule and sampling, and the NoMaD action normalisation."""

from __future__ import annotations

import pytest
import torch

from pipeline.vnm.diffusion import (
    ACTION_MAX,
    ACTION_MIN,
    DDPMScheduler,
    get_delta,
    metres_to_units,
    naction_to_waypoints,
    normalize_deltas,
    waypoints_to_naction,
)
from pipeline.vnm.errors import InputShapeError, VnmConfigError

# visualnav-transformer nomad.yaml: DDPMScheduler(10, "squaredcos_cap_v2"), betas as tabulated in the notes.
PUBLISHED_BETAS = [0.0279, 0.0755, 0.1244, 0.1772, 0.2373, 0.3099, 0.404, 0.537, 0.7438, 0.999]


def test_betas_match_published_table() -> None:
    s = DDPMScheduler(10)
    assert s.betas.shape == (10,)
    assert torch.allclose(s.betas.double(), torch.tensor(PUBLISHED_BETAS, dtype=torch.float64), atol=6e-5)
    assert float(s.alphas_cumprod[-1]) < 1e-4
    assert s.timesteps.tolist() == list(range(9, -1, -1))


def test_reverse_process_recovers_x0_with_exact_noise_prediction() -> None:
    s = DDPMScheduler(10)
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(4, 8, 2, generator=g) * 1.6 - 0.8  # inside the clip range

    def oracle(x: torch.Tensor, t: int) -> torch.Tensor:
        ab = s.alphas_cumprod[t]
        return (x - ab.sqrt() * x0) / (1 - ab).sqrt()

    out = s.sample(oracle, (4, 8, 2), torch.Generator().manual_seed(1))
    assert torch.allclose(out, x0, atol=1e-5)


def test_add_noise_and_clip() -> None:
    s = DDPMScheduler(10)
    x0 = torch.ones(3, 8, 2)
    noise = torch.full((3, 8, 2), 2.0)
    t = torch.tensor([0, 4, 9])
    xt = s.add_noise(x0, noise, t)
    ab = s.alphas_cumprod[t].reshape(-1, 1, 1)
    assert torch.allclose(xt, ab.sqrt() * x0 + (1 - ab).sqrt() * noise)
    # A wild noise prediction still yields x0 clipped to [-1, 1] at the last step.
    out = s.step(torch.full((1, 8, 2), -100.0), 0, torch.zeros(1, 8, 2), None)
    assert torch.all(out <= 1.0 + 1e-6) and torch.all(out >= -1.0 - 1e-6)


def test_sampling_is_seeded() -> None:
    s = DDPMScheduler(10)

    def zero(x: torch.Tensor, t: int) -> torch.Tensor:
        return torch.zeros_like(x)

    a = s.sample(zero, (2, 8, 2), torch.Generator().manual_seed(5))
    b = s.sample(zero, (2, 8, 2), torch.Generator().manual_seed(5))
    c = s.sample(zero, (2, 8, 2), torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)
    with pytest.raises(VnmConfigError):
        DDPMScheduler(0)


def test_action_normalisation_round_trip() -> None:
    wp = torch.tensor(
        [[[1.0, 0.0], [2.0, 0.5], [3.0, 1.5], [3.5, 2.0], [4.0, 2.0], [4.0, 2.5], [5.0, 2.5], [6.0, 3.0]]]
    )
    d = get_delta(wp)
    assert torch.allclose(d[0, 0], wp[0, 0]) and torch.allclose(d[0, 3], torch.tensor([0.5, 0.5]))
    n = waypoints_to_naction(wp)
    assert torch.allclose(naction_to_waypoints(n), wp, atol=1e-5)
    lo, hi = torch.tensor(ACTION_MIN), torch.tensor(ACTION_MAX)
    assert torch.allclose(normalize_deltas(lo), torch.tensor([-1.0, -1.0]))
    assert torch.allclose(normalize_deltas(hi), torch.tensor([1.0, 1.0]))
    # recon: 0.25 m per frame -> 0.5 m forward is 2 units.
    assert torch.allclose(metres_to_units(torch.tensor([0.5, 0.0]), 0.25), torch.tensor([2.0, 0.0]))
    with pytest.raises(InputShapeError):
        waypoints_to_naction(torch.zeros(8, 2))


def test_a_custom_action_range_maps_its_bounds_to_the_unit_interval() -> None:
    lo, hi = (-1.0, -1.0), (1.0, 1.0)
    assert torch.allclose(normalize_deltas(torch.tensor([[-1.0, 1.0], [0.5, 0.0]]), lo, hi),
                          torch.tensor([[-1.0, 1.0], [0.5, 0.0]]))
    wp = torch.cumsum(torch.tensor([[[1.0, 0.0], [0.8, 0.3], [0.5, 0.7], [0.0, 1.0]] * 2]), dim=1)
    n = waypoints_to_naction(wp, lo, hi)
    assert torch.allclose(naction_to_waypoints(n, lo, hi), wp, atol=1e-5)
    # the same actions under NoMaD's range: about a quarter of the spread on each axis, and they decode wrongly
    # with the other range
    spread = n.reshape(-1, 2).std(0)
    assert bool((waypoints_to_naction(wp).reshape(-1, 2).std(0) < 0.3 * spread).all())
    assert not torch.allclose(naction_to_waypoints(n), wp, atol=0.1)
