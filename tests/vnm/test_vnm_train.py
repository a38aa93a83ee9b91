"""Training: loss goes down on a tiny synthetic set, runs are deterministic, EMA schedule, reload."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pipeline.vnm.errors import VnmConfigError
from pipeline.vnm.model import build_model_seeded, load_checkpoint, save_checkpoint
from pipeline.vnm.train import EMA, ResumeConfig, TrainConfig, TrainingPaused, TrainStep, evaluate_loss, train


@pytest.fixture(scope="module")
def cfg(tiny_config) -> TrainConfig:  # type: ignore[no-untyped-def]
    return TrainConfig(model=tiny_config, steps=12, batch_size=8, lr=1e-3, warmup_steps=2, seed=0)


def test_training_lowers_the_loss(tiny_trajectories, cfg: TrainConfig, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    before = evaluate_loss(build_model_seeded(cfg.model, cfg.seed), tiny_trajectories, cfg)
    rows: list[TrainStep] = []
    model, curve = train(tiny_trajectories, cfg, on_step=rows.append)
    after = evaluate_loss(model, tiny_trajectories, cfg)
    assert len(curve) == cfg.steps and rows == curve
    assert after["diffusion_loss"] < before["diffusion_loss"]
    assert after["loss"] < before["loss"]
    assert torch.equal(torch.random.get_rng_state(), state)  # the caller's global RNG is untouched
    assert curve[0].lr < curve[1].lr <= cfg.lr  # warm-up
    # our checkpoint layout reloads strictly and reproduces the outputs
    path = tmp_path / "vnm.pth"
    save_checkpoint(model, path)
    again = load_checkpoint(path)
    w, h = cfg.model.image_size
    obs, goal = torch.randn(1, 12, h, w), torch.randn(1, 3, h, w)
    mask = torch.zeros(1, dtype=torch.long)
    with torch.inference_mode():
        a = model("vision_encoder", obs_img=obs, goal_img=goal, input_goal_mask=mask)
        b = again("vision_encoder", obs_img=obs, goal_img=goal, input_goal_mask=mask)
    assert torch.equal(a, b)


def test_training_is_deterministic(tiny_trajectories, cfg: TrainConfig) -> None:  # type: ignore[no-untyped-def]
    from dataclasses import replace

    short = replace(cfg, steps=3)
    m1, c1 = train(tiny_trajectories, short)
    m2, c2 = train(tiny_trajectories, short)
    assert c1 == c2
    s1, s2 = m1.state_dict(), m2.state_dict()
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    _, c3 = train(tiny_trajectories, replace(short, seed=1))
    assert c3 != c1


def test_training_resumes_to_the_same_weights(tiny_trajectories, cfg: TrainConfig,  # type: ignore[no-untyped-def]
                                              tmp_path: Path) -> None:
    """A run stopped (state saved) and resumed ends exactly where an uninterrupted run ends."""
    whole, whole_curve = train(tiny_trajectories, cfg)
    res = ResumeConfig(path=tmp_path / "state.pt", fingerprint="run-a", every=4, stop_at_step=7)
    with pytest.raises(TrainingPaused) as paused:
        train(tiny_trajectories, cfg, resume=res)
    assert paused.value.step == 7 and res.path.is_file() and not res.path.with_suffix(".tmp").exists()
    rows: list[TrainStep] = []
    resumed, curve = train(tiny_trajectories, cfg, on_step=rows.append,
                           resume=ResumeConfig(path=res.path, fingerprint="run-a", every=4))
    assert curve == whole_curve and rows == whole_curve, "the curve goes on where it stopped"
    a, b = whole.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(VnmConfigError, match="another training run"):
        train(tiny_trajectories, cfg, resume=ResumeConfig(path=res.path, fingerprint="run-b"))
    with pytest.raises(TrainingPaused):  # a wall-clock budget pauses too
        train(tiny_trajectories, cfg, resume=ResumeConfig(path=tmp_path / "b.pt", fingerprint="x", stop_after_s=0.0))


def test_ema_decay_schedule(tiny_config) -> None:  # type: ignore[no-untyped-def]
    model = build_model_seeded(tiny_config, 0)
    ema = EMA(model, power=0.75)
    decays = []
    for _ in range(4):
        ema.optimization_step += 1
        decays.append(ema.decay())
    assert decays[0] == 0.0 and decays[1] == pytest.approx(1 - 2**-0.75)
    assert decays[3] == pytest.approx(1 - 4**-0.75)
    ema.optimization_step = 10**9
    assert ema.decay() == pytest.approx(0.9999)
    with torch.no_grad():
        p = next(model.parameters())
        p.add_(1.0)
    ema2 = EMA(build_model_seeded(tiny_config, 0))
    ema2.step(model)  # first update copies the weights (decay 0)
    assert torch.allclose(next(ema2.averaged.parameters()), p)


def test_train_config_validation() -> None:
    with pytest.raises(VnmConfigError, match="alpha"):
        TrainConfig(alpha=2.0)
    with pytest.raises(VnmConfigError, match="steps"):
        TrainConfig(steps=0)
