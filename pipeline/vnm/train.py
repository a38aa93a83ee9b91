"""NoMaD training loop (``train_nomad`` of visualnav-transformer) on in-memory trajectories.

Per step: goal_mask ~ Bernoulli(goal_mask_prob) per sample; context = vision_encoder(obs, goal, goal_mask);
distance loss = MSE(dist_pred, distance); diffusion loss = action-masked MSE between predicted and true
noise on noised normalised deltas (t ~ U{0..T-1}); loss = alpha dist_loss + (1 - alpha) diffusion_loss;
AdamW, linear warm-up then cosine; EMA of the weights (diffusers EMAModel, power 0.75) is the result.

Determinism: every random draw comes from a generator seeded by ``TrainConfig.seed`` (numpy for batch and
goal draws, a torch Generator for masks/noise/timesteps, and a forked, seeded global torch RNG for dropout),
so the same trajectories + config give identical weights and curves; the caller's global RNG state is
left unchanged.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.vnm.dataset import Batch, DatasetConfig, NomadDataset, TrackDataset, TrackSequence, Trajectory
from pipeline.vnm.diffusion import DDPMScheduler, waypoints_to_naction
from pipeline.vnm.errors import DatasetError, VnmConfigError
from pipeline.vnm.model import NoMaD, NomadConfig, build_model_seeded


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (published values where they exist; ``steps`` replaces epochs for CPU runs).

    Attributes:
        model: model configuration (its context_size, len_traj_pred and image_size override ``data``'s).
        data: sampling configuration.
        steps: optimiser steps.
        batch_size: samples per step (published 256).
        lr: peak learning rate (published 1e-4).
        weight_decay: AdamW weight decay (torch default, as published).
        warmup_steps: linear warm-up steps before the cosine decay.
        alpha: distance-loss weight (published 1e-4).
        goal_mask_prob: probability of masking the goal (published 0.5).
        mask_distance_loss: if True, the distance loss only counts goal-conditioned samples; False (published
            behaviour) trains the distance head on all samples.
        negative_prob: share of negative goals (another drive's target view) when training on tracking drives.
        degraded_prob: share of tracking-drive goals shown as a splat-like degraded copy.
        flip_prob: share of tracking-drive samples shown mirrored (images flipped, lateral waypoints negated).
        stuck_stop_m: tracking drives: a state labelled with a stop (every waypoint within this radius, m) more
            than a step from the goal gets no action loss (the expert was blocked or turned in place; 0: off).
        ema_power: EMA warm-up power (published 0.75).
        ema_max_decay: EMA decay cap.
        seed: seed of every RNG.
    """

    model: NomadConfig = field(default_factory=NomadConfig.small)
    data: DatasetConfig = field(default_factory=DatasetConfig)
    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 1e-2
    warmup_steps: int = 50
    alpha: float = 1e-4
    goal_mask_prob: float = 0.5
    mask_distance_loss: bool = False
    negative_prob: float = 0.1
    degraded_prob: float = 0.0
    flip_prob: float = 0.0
    stuck_stop_m: float = 0.0
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    seed: int = 0

    def __post_init__(self) -> None:
        """Raises:
        VnmConfigError: a field out of range (named).
        """
        if self.steps < 1 or self.batch_size < 1:
            raise VnmConfigError("TrainConfig.steps and batch_size must be >= 1")
        if not self.lr > 0:
            raise VnmConfigError("TrainConfig.lr must be > 0")
        if not 0.0 <= self.alpha <= 1.0:
            raise VnmConfigError("TrainConfig.alpha must be in [0, 1]")
        if not 0.0 <= self.goal_mask_prob <= 1.0:
            raise VnmConfigError("TrainConfig.goal_mask_prob must be in [0, 1]")
        if self.warmup_steps < 0:
            raise VnmConfigError("TrainConfig.warmup_steps must be >= 0")
        if not 0.0 <= self.stuck_stop_m:
            raise VnmConfigError("TrainConfig.stuck_stop_m must be >= 0")

    def dataset_config(self) -> DatasetConfig:
        """The sampling config with the model's context size, horizon and image size."""
        return replace(
            self.data,
            context_size=self.model.context_size,
            len_traj_pred=self.model.len_traj_pred,
            image_size=self.model.image_size,
        )


@dataclass(frozen=True)
class TrainStep:
    """One row of the training curve."""

    step: int
    loss: float
    dist_loss: float
    diffusion_loss: float
    lr: float


class EMA:
    """Exponential moving average of parameters with diffusers' warm-up decay 1 - (1 + step)^-power."""

    def __init__(self, model: torch.nn.Module, power: float = 0.75, max_decay: float = 0.9999) -> None:
        """Args:
        model: the model to track (a deep copy is kept).
        power: warm-up power.
        max_decay: decay cap.
        """
        self.averaged = copy.deepcopy(model).eval()
        for p in self.averaged.parameters():
            p.requires_grad_(False)
        self.power = power
        self.max_decay = max_decay
        self.optimization_step = 0

    def decay(self) -> float:
        """Decay for the current step (0 on the first update)."""
        step = max(0, self.optimization_step - 1)
        if step <= 0:
            return 0.0
        return min(1.0 - (1.0 + step) ** -self.power, self.max_decay)

    @torch.no_grad()
    def step(self, model: torch.nn.Module) -> None:
        """Update the average with ``model``'s current parameters."""
        self.optimization_step += 1
        d = self.decay()
        for s, p in zip(self.averaged.parameters(), model.parameters(), strict=True):
            if p.requires_grad:
                s.mul_(d).add_(p.detach(), alpha=1.0 - d)
            else:
                s.copy_(p)
        for sb, pb in zip(self.averaged.buffers(), model.buffers(), strict=True):
            sb.copy_(pb)


def nomad_losses(
    model: NoMaD,
    batch: Batch,
    scheduler: DDPMScheduler,
    gen: torch.Generator,
    goal_mask_prob: float,
    alpha: float,
    mask_distance_loss: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The NoMaD objective on one batch.

    Args:
        model: the model (train or eval mode).
        batch: the batch.
        scheduler: DDPM scheduler (its T bounds the sampled timesteps).
        gen: torch generator for goal masks, noise and timesteps.
        goal_mask_prob: goal-mask probability.
        alpha: distance-loss weight.
        mask_distance_loss: restrict the distance loss to goal-conditioned samples.

    Returns:
        (loss, dist_loss, diffusion_loss) scalars.
    """
    b = batch.obs.shape[0]
    goal_mask = (torch.rand(b, generator=gen) < goal_mask_prob).long()
    cond = model("vision_encoder", obs_img=batch.obs, goal_img=batch.goal, input_goal_mask=goal_mask)
    dist_pred = model("dist_pred_net", obsgoal_cond=cond).squeeze(-1)
    used = 1.0 - goal_mask.float()
    if mask_distance_loss:
        dist_loss = ((dist_pred - batch.distance) ** 2 * used).sum() / used.sum().clamp_min(1.0)
    else:
        # Published: a scalar MSE times mean(1 - m) / (1e-2 + mean(1 - m)) ~ 0.98: all samples count.
        dist_loss = F.mse_loss(dist_pred, batch.distance)
        dist_loss = dist_loss * used.mean() / (1e-2 + used.mean())
    naction = waypoints_to_naction(batch.actions, model.config.action_min, model.config.action_max)
    noise = torch.randn(naction.shape, generator=gen)
    t = torch.randint(0, scheduler.num_train_timesteps, (b,), generator=gen)
    noisy = scheduler.add_noise(naction, noise, t)
    noise_pred = model("noise_pred_net", sample=noisy, timestep=t, global_cond=cond)
    per_sample = F.mse_loss(noise_pred, noise, reduction="none").mean(dim=(1, 2))
    mask = batch.action_mask
    diffusion_loss = (per_sample * mask).mean() / (mask.mean() + 1e-2)
    loss = alpha * dist_loss + (1 - alpha) * diffusion_loss
    return loss, dist_loss, diffusion_loss


def _lr_factor(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    return 0.5 * (1.0 + math.cos(math.pi * (step - cfg.warmup_steps) / span))


def make_dataset(data: list[Trajectory] | list[TrackSequence], cfg: TrainConfig) -> NomadDataset | TrackDataset:
    """The sampler of ``data``: :class:`NomadDataset` for trajectories, :class:`TrackDataset` for tracking drives.

    Raises:
        DatasetError: empty or mixed data.
    """
    if data and all(isinstance(d, TrackSequence) for d in data):
        return TrackDataset(list(data), cfg.dataset_config(), cfg.negative_prob,  # type: ignore[arg-type]
                            cfg.degraded_prob, cfg.seed, cfg.flip_prob, cfg.stuck_stop_m)
    if any(isinstance(d, TrackSequence) for d in data):
        raise DatasetError("training data mixes trajectories and tracking drives")
    return NomadDataset(list(data), cfg.dataset_config())  # type: ignore[arg-type]


@dataclass(frozen=True)
class ResumeConfig:
    """Where and when a training run keeps its state so that it can stop and resume (across sessions).

    The state (weights, EMA, optimiser, scheduler, every RNG, the sample order and position, the curve so far)
    is written atomically every ``every`` steps and when the run stops early; a run given the same file
    continues from it and ends with the same weights as an uninterrupted run.

    Attributes:
        path: the state file.
        fingerprint: identity of the run (config, data, code); a file of another run is refused.
        every: steps between saves.
        stop_after_s: wall-clock budget (s): save and raise :class:`TrainingPaused` when it is spent.
        stop_at_step: stop (save, raise) after this many steps (tests, scripted pauses).
    """

    path: Path
    fingerprint: str
    every: int = 500
    stop_after_s: float | None = None
    stop_at_step: int | None = None


class TrainingPaused(Exception):  # noqa: N818 - a pause, not an error of the data or config
    """Training stopped early with its state saved; run again with the same :class:`ResumeConfig` to go on."""

    def __init__(self, step: int, steps: int, path: Path) -> None:
        super().__init__(f"training paused at step {step} of {steps}; state in {path}")
        self.step, self.steps, self.path = step, steps, path


def train(
    trajectories: list[Trajectory] | list[TrackSequence],
    cfg: TrainConfig,
    on_step: Callable[[TrainStep], None] | None = None,
    init: NoMaD | None = None,
    resume: ResumeConfig | None = None,
) -> tuple[NoMaD, list[TrainStep]]:
    """Train NoMaD on trajectories or tracking drives.

    Args:
        trajectories: training trajectories or tracking drives (training scenes only).
        cfg: training configuration.
        on_step: called after every step with its curve row (progress bars, MCAP logging).
        init: optional model to fine-tune (e.g. an official checkpoint); its config must equal ``cfg.model``.
        resume: keep a resumable state (and resume from it when the file exists).

    Returns:
        (EMA model in eval mode, training curve: one row per step).

    Raises:
        VnmConfigError: ``init`` has a different config, or the resume file is another run's.
        DatasetError: the trajectories yield no samples.
        TrainingPaused: the resume budget ran out (the state is saved).
    """
    if init is not None and init.config != cfg.model:
        raise VnmConfigError("init: model config differs from TrainConfig.model")
    dataset = make_dataset(trajectories, cfg)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    scheduler = DDPMScheduler(cfg.model.num_diffusion_iters)
    curve: list[TrainStep] = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = copy.deepcopy(init) if init is not None else build_model_seeded(cfg.model, cfg.seed)
        if cfg.model.frozen_features:
            dataset.use_features(model.vision_encoder.features)
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, cfg))
        ema = EMA(model, cfg.ema_power, cfg.ema_max_decay)
        order = rng.permutation(len(dataset))
        pos, first = 0, 0
        if resume is not None and resume.path.is_file():
            st = torch.load(str(resume.path), map_location="cpu", weights_only=True)
            if st.get("fingerprint") != resume.fingerprint:
                raise VnmConfigError(f"{resume.path}: resume state of another training run (fingerprint differs)")
            model.load_state_dict(st["model"])
            ema.averaged.load_state_dict(st["ema"])
            ema.optimization_step = int(st["ema_step"])
            opt.load_state_dict(st["opt"])
            sched.load_state_dict(st["sched"])
            rng.bit_generator.state = json.loads(st["np_rng"])
            gen.set_state(st["gen"])
            torch.set_rng_state(st["torch_rng"])
            order, pos, first = st["order"].numpy(), int(st["pos"]), int(st["step"])
            curve = [TrainStep(int(r[0]), *map(float, r[1:])) for r in st["curve"].tolist()]
            for row in curve:
                if on_step is not None:
                    on_step(row)
        t_start = time.monotonic()

        def save(step: int) -> None:
            assert resume is not None
            resume.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = resume.path.with_suffix(".tmp")
            torch.save({"fingerprint": resume.fingerprint, "step": step, "model": model.state_dict(),
                        "ema": ema.averaged.state_dict(), "ema_step": ema.optimization_step,
                        "opt": opt.state_dict(), "sched": sched.state_dict(),
                        "np_rng": json.dumps(rng.bit_generator.state), "gen": gen.get_state(),
                        "torch_rng": torch.get_rng_state(), "order": torch.from_numpy(np.asarray(order)),
                        "pos": pos, "curve": torch.tensor([[r.step, r.loss, r.dist_loss, r.diffusion_loss, r.lr]
                                                           for r in curve], dtype=torch.float64).reshape(-1, 5)},
                       str(tmp))
            os.replace(tmp, resume.path)  # atomic: a kill leaves the previous state or the new one

        for step in range(first, cfg.steps):
            if pos + cfg.batch_size > len(order):
                order = np.concatenate([order[pos:], rng.permutation(len(dataset))])
                pos = 0
            idx = order[pos : pos + cfg.batch_size]
            pos += cfg.batch_size
            batch = dataset.batch(idx, rng)
            loss, dl, fl = nomad_losses(
                model, batch, scheduler, gen, cfg.goal_mask_prob, cfg.alpha, cfg.mask_distance_loss
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            lr = float(opt.param_groups[0]["lr"])
            sched.step()
            ema.step(model)
            row = TrainStep(step, float(loss.detach()), float(dl.detach()), float(fl.detach()), lr)
            curve.append(row)
            if on_step is not None:
                on_step(row)
            if resume is not None and step + 1 < cfg.steps:
                out_of_time = (resume.stop_after_s is not None
                               and time.monotonic() - t_start >= resume.stop_after_s)
                if out_of_time or step + 1 == resume.stop_at_step:
                    save(step + 1)
                    raise TrainingPaused(step + 1, cfg.steps, resume.path)
                if (step + 1) % resume.every == 0:
                    save(step + 1)
    out: NoMaD = ema.averaged  # type: ignore[assignment]
    out.config = cfg.model
    return out.eval(), curve


@torch.no_grad()
def evaluate_loss(
    model: NoMaD, trajectories: list[Trajectory] | list[TrackSequence], cfg: TrainConfig, n_samples: int = 64,
    seed: int = 1234
) -> dict[str, float]:
    """Loss of ``model`` (eval mode) on a fixed, seeded batch: same samples, masks, noise and steps
    every call.

    Args:
        model: the model.
        trajectories: evaluation trajectories.
        cfg: training configuration (sampling, alpha, goal-mask probability).
        n_samples: batch size (clipped to the dataset size).
        seed: seed of the fixed batch.

    Returns:
        {"loss", "dist_loss", "diffusion_loss"}.
    """
    dataset = make_dataset(trajectories, cfg)
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(dataset))[: min(n_samples, len(dataset))]
    batch = dataset.batch(idx, rng)
    gen = torch.Generator().manual_seed(seed)
    was_training = model.training
    model.eval()
    loss, dl, fl = nomad_losses(
        model,
        batch,
        DDPMScheduler(cfg.model.num_diffusion_iters),
        gen,
        cfg.goal_mask_prob,
        cfg.alpha,
        cfg.mask_distance_loss,
    )
    model.train(was_training)
    return {"loss": float(loss), "dist_loss": float(dl), "diffusion_loss": float(fl)}
