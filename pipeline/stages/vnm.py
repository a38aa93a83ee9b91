"""``vnm``: train NoMaD on exploration trajectories of the training scenes, or load a checkpoint.

With ``checkpoint`` set to a file (default: the checkpoint shipped in ``datasets/checkpoints/``) the stage
loads it (strict key check) instead of training, and the file's sha256 is part of the cache key. With
``checkpoint=`` (empty) or ``checkpoint=none`` it trains on ``num_scenes`` exploration runs of the training
family ``train-<k>`` (never the evaluation envs). Output ``vnm.mcap``: the checkpoint as the sidecar
``nomad.pt``, ``/vnm/info`` (a summary), ``/vnm/train`` (the training curve, when trained) and the metadata
record ``gsplatvnm.vnm`` (model config, metres per waypoint unit, provenance).
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from pipeline.artefacts.vnm import CHECKPOINT_SIDECAR, TOPICS, load_vnm, write_vnm
from pipeline.config import FIXED, check_range
from pipeline.core.hashing import sha256_file
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError, InputError, PipelineError

if TYPE_CHECKING:
    from pipeline.vnm.model import NoMaD
    from pipeline.vnm.train import TrainConfig

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CHECKPOINT = "datasets/checkpoints/nomad.pt"
TRAIN_WORDS = ("", "none", "train")
# How a training run is paused and resumed, not what it trains: left out of the resume state's identity.
RESUME_FIELDS = ("resume_dir", "time_budget_s", "checkpoint_every")
# Our simulator at full speed: v_max x dt = 0.25 m/s x 0.5 s per frame (label scale of the training data).
SIM_METRIC_WAYPOINT_SPACING = 0.125
# The VNT deployment scale of the official nomad.pth (MAX_V / RATE), used when a file carries no scale.
OFFICIAL_METRES_PER_UNIT = 0.05
# A step of the simulated robot moves at most full speed x 0.5 s = 1 unit (SIM_METRIC_WAYPOINT_SPACING) each way.
KINEMATIC_RANGE: tuple[tuple[float, float], tuple[float, float]] = ((-1.0, -1.0), (1.0, 1.0))


def _train() -> TrainConfig:
    # The stage's schedule for CPU runs (the library's defaults are published NoMaD's where they exist): 2000
    # steps at a peak learning rate of 3e-4 (published 1e-4), the lite model (the default preset).
    from pipeline.vnm.model import NomadConfig
    from pipeline.vnm.train import TrainConfig

    return TrainConfig(model=NomadConfig.lite(), steps=2000, lr=3e-4)


@dataclass(frozen=True)
class VnmStageConfig:
    """Args:
    model: lite (frozen ImageNet Lite0 trunk + trainable heads, 112x64; the CPU default), lite-fine (the
        same trunk cut after block 4: 40x8x14 features, twice the spatial resolution), lite-corr (lite whose goal
        token also reads the current frame's and the goal's feature correlation volume), small (all trainable,
        64x64) or full (published nomad.yaml, 96x96).
    action_range: the waypoint deltas' range that the diffusion maps to [-1, 1] when training: ``nomad``
        (NoMaD's real-robot range, [-2.5, 5] x [-4, 4] units: the simulator's deltas, at most 1 unit a step,
        fill a tenth of it, so the actions sit far below the unit noise at every diffusion step) or
        ``kinematic`` (the simulated robot's own bound, [-1, 1] units on both axes). Stored in the checkpoint's
        model config, which deployment decodes with.
    data: goals (goal drives: shortest-path drives from random poses to random goals, where the goal decides
        the motion), explore (frontier exploration runs, as the image DBs) or track (tracking drives, the
        ``trackdata`` stage: target sequences 0.5 m apart along shortest paths, the expert driving them with
        DART noise, every state labelled by the expert).
    num_scenes: training scenes train-0 .. train-(num_scenes-1), one recording each.
    wide_scenes: with data=track, also train-wide-0 .. train-wide-(wide_scenes-1), one expert drive of traj_len
        frames each (floors at the evaluation envs' scale, ``[variants.wide]`` of ``datasets/scenes/train.toml``;
        DAgger rounds drive there only with ``dagger_wide_scenes``).
    corridor_scenes: the same with train-corridor-0 .. train-corridor-(corridor_scenes-1) (rooms along a corridor,
        ``[variants.corridor]``).
    traj_len: images per recording (0.5 s apart).
    data_width, data_height: resolution of the training images (same 120 deg FOV as the robot's camera).
    train: the training hyper-parameters (:class:`pipeline.vnm.train.TrainConfig`): ``steps`` (optimiser steps),
        ``batch_size`` (samples per step), ``lr`` (peak learning rate, AdamW, warm-up then cosine; 3e-4 here,
        published 1e-4), ``warmup_steps`` (at most steps - 1), ``alpha`` (distance-loss weight: published
        1e-4; larger helps short CPU runs train the distance head), ``mask_distance_loss`` (train the distance
        head only on goal-conditioned samples; published: all samples, so half of them carry labels the masked
        goal cannot explain), ``goal_mask_prob``, ``negative_prob`` (negative goals with data=track),
        ``degraded_prob`` (goals shown as a splat-like degraded copy with data=track: robustness to
        GSplatVNM's rendered targets), ``flip_prob`` (samples shown mirrored with data=track: left-right
        flipped images, lateral waypoints negated)... Set by the stage: ``model`` (from ``model``), ``seed`` (``seed`` +
        the DAgger round) and the model's sizes in ``data``.
    track_start_offset_m, track_noise_w, track_burst_prob: the expert drives' disturbances with data=track
        (``trackdata.tracks.start_offset_m``, ``noise_w``, ``burst_prob``): larger values put more training states
        off the path, where the expert's labels teach the way back (DART's recovery states).
    track_off_path: how the expert labels a state far off the path (``trackdata.tracks.off_path``, also for DAgger
        states): ``goal`` (a fresh path to the goal, the shipped checkpoint's data) or ``rejoin`` (back to the
        path just ahead, towards the target views the goal images show).
    dagger_off_path: the same for the DAgger states only (empty: ``track_off_path``), so that the learner's states
        can be labelled back to the path while the expert drives keep the base recipe's labels.
    track_label_min_speed: least forward speed of the expert's labelling rollout (``trackdata.tracks.label_min_speed``,
        also for DAgger states, m/s): 0 labels an in-place turn of the robot's whole horizon as all-zero waypoints,
        NoMaD's "arrived"; > 0 labels it as a tight arc that says which way to turn.
    rounds: DAgger rounds after the first model (data=track): round r rolls the round r-1 model out in
        dagger_scenes training scenes (``trackdata driver=policy``, dagger_frames frames each), the expert
        labels every visited state, and training goes on from the round r-1 weights on all data so far for
        dagger_steps steps (instead of ``train.steps``). With ``init`` set, round 0 is that checkpoint itself
        (DAgger on top of a shipped model), not a model trained from it.
    dagger_scenes: DAgger: training scenes (train-<k>) the previous round's model drives in.
    dagger_wide_scenes, dagger_corridor_scenes: DAgger: also train-wide-<k> / train-corridor-<k> scenes the
        previous round's model drives in (0: none), so its states come from the floors where it fails (the
        corridor family: overshooting doors). A round needs at least one DAgger scene of any family.
    dagger_frames: DAgger: frames recorded per scene.
    dagger_steps: DAgger: training steps of a round.
    resume_dir: keep the training state in this folder (``vnm-<key>.pt``, every checkpoint_every steps) and
        resume from it: a run longer than a session goes on where the last one stopped, to the same weights.
    time_budget_s: with resume_dir, stop after this many seconds of training (state saved, the stage fails
        with a message saying so; run the same command again to go on); 0: no budget.
    checkpoint_every: steps between saves of the training state.
    seed: seed of the initialisation, sampling and noise (exploration run k uses seed k).
    checkpoint: a NoMaD checkpoint to load instead of training (ours or an official nomad.pth; relative
        paths are looked up in the working directory, then the repository root); empty or "none": train.
    init: when training, start from this checkpoint (fine-tuning; its model config must be ``model``'s);
        empty: from a seeded random initialisation.
    metres_per_unit: metres per waypoint unit; None: from the checkpoint file (ours), 0.05 for an official
        bare state dict, 0.125 (sim full speed x 0.5 s) when trained here.
    """

    model: Literal["lite", "lite-fine", "lite-corr", "small", "full"] = "lite"
    action_range: Literal["nomad", "kinematic"] = "nomad"
    data: Literal["goals", "explore", "track"] = "goals"
    num_scenes: int = 6
    wide_scenes: int = 0
    corridor_scenes: int = 0
    traj_len: int = 300
    data_width: int = 128
    data_height: int = 72
    train: TrainConfig = field(
        default_factory=_train,
        metadata={FIXED: ("model", "seed", "data.context_size", "data.len_traj_pred", "data.image_size")})
    track_start_offset_m: float = 0.15
    track_noise_w: float = 0.35
    track_burst_prob: float = 0.05
    track_off_path: Literal["goal", "rejoin"] = "goal"
    track_label_min_speed: float = 0.0
    dagger_off_path: Literal["", "goal", "rejoin"] = ""
    rounds: int = 0
    dagger_scenes: int = 32
    dagger_wide_scenes: int = 0
    dagger_corridor_scenes: int = 0
    dagger_frames: int = 300
    dagger_steps: int = 2000
    resume_dir: str = ""
    time_budget_s: float = 0.0
    checkpoint_every: int = 500
    seed: int = 0
    checkpoint: str = DEFAULT_CHECKPOINT
    init: str = ""
    metres_per_unit: float | None = None

    def __post_init__(self) -> None:
        check_range("vnm", "num_scenes", self.num_scenes, 1, 10_000)
        for variant, n in self.variant_scenes():
            check_range("vnm", f"{variant}_scenes", n, 0, 10_000)
            if n and self.data != "track":
                raise ConfigError(f"vnm.{variant}_scenes: train-{variant} drives need vnm.data=track")
        check_range("vnm", "traj_len", self.traj_len, 16, 100_000)
        check_range("vnm", "data_width", self.data_width, 16, 4096)
        check_range("vnm", "data_height", self.data_height, 9, 4096)
        t = self.train
        check_range("vnm", "train.steps", t.steps, 1, 10_000_000)
        check_range("vnm", "train.batch_size", t.batch_size, 1, 4096)
        check_range("vnm", "train.warmup_steps", t.warmup_steps, 0, 10_000_000)
        check_range("vnm", "train.alpha", t.alpha, 0.0, 1.0)
        check_range("vnm", "train.goal_mask_prob", t.goal_mask_prob, 0.0, 1.0)
        check_range("vnm", "train.negative_prob", t.negative_prob, 0.0, 1.0)
        check_range("vnm", "train.degraded_prob", t.degraded_prob, 0.0, 1.0)
        check_range("vnm", "train.flip_prob", t.flip_prob, 0.0, 1.0)
        check_range("vnm", "track_start_offset_m", self.track_start_offset_m, 0.0, 10.0)
        check_range("vnm", "track_noise_w", self.track_noise_w, 0.0, 10.0)
        check_range("vnm", "track_burst_prob", self.track_burst_prob, 0.0, 1.0)
        check_range("vnm", "track_label_min_speed", self.track_label_min_speed, 0.0, 10.0)
        check_range("vnm", "rounds", self.rounds, 0, 100)
        check_range("vnm", "time_budget_s", self.time_budget_s, 0.0, 1e9)
        check_range("vnm", "checkpoint_every", self.checkpoint_every, 1, 10_000_000)
        if self.time_budget_s and not self.resume_dir.strip():
            raise ConfigError("vnm.time_budget_s: needs vnm.resume_dir (where the paused state is kept)")
        check_range("vnm", "dagger_scenes", self.dagger_scenes, 0, 10_000)
        for variant, n in self.dagger_variant_scenes():
            check_range("vnm", f"dagger_{variant}_scenes", n, 0, 10_000)
        if self.rounds and not self.dagger_scenes + sum(n for _, n in self.dagger_variant_scenes()):
            raise ConfigError("vnm.dagger_scenes: a DAgger round needs at least one scene to drive in "
                              "(dagger_scenes, dagger_wide_scenes or dagger_corridor_scenes)")
        check_range("vnm", "dagger_frames", self.dagger_frames, 16, 100_000)
        check_range("vnm", "dagger_steps", self.dagger_steps, 1, 10_000_000)
        if self.rounds and self.data != "track":
            raise ConfigError("vnm.rounds: DAgger rounds need vnm.data=track")
        if not t.lr > 0:
            raise ConfigError(f"vnm.train.lr: {t.lr!r} must be > 0")
        model = _model_config(self.model)
        if self.action_range == "kinematic":
            if not self.trains:
                raise ConfigError("vnm.action_range: 'kinematic' applies to training; a loaded checkpoint "
                                  "brings its own range")
            model = replace(model, action_min=KINEMATIC_RANGE[0], action_max=KINEMATIC_RANGE[1])
        if t.model != model:  # the model preset decides the network (train.model is not a parameter)
            object.__setattr__(self, "train", replace(t, model=model))
        if self.metres_per_unit is not None and not self.metres_per_unit > 0:
            raise ConfigError(f"vnm.metres_per_unit: {self.metres_per_unit!r} must be > 0")

    def variant_scenes(self) -> tuple[tuple[str, int], ...]:
        """(variant, scene count) of the scene-family variants whose expert drives join the training data."""
        return (("wide", self.wide_scenes), ("corridor", self.corridor_scenes))

    def dagger_variant_scenes(self) -> tuple[tuple[str, int], ...]:
        """(variant, scene count) of the scene-family variants the DAgger rounds also drive in."""
        return (("wide", self.dagger_wide_scenes), ("corridor", self.dagger_corridor_scenes))

    @property
    def trains(self) -> bool:
        """True when the stage trains (no checkpoint file given)."""
        return self.checkpoint.strip().lower() in TRAIN_WORDS


def resolve_checkpoint(checkpoint: str, field: str = "vnm.checkpoint") -> Path:
    """The checkpoint file a config names: absolute, else relative to the working directory, else to the repo.

    Args:
        checkpoint: the configured path.
        field: the config field, for the error message.

    Raises:
        ConfigError: no such file.
    """
    p = Path(checkpoint).expanduser()
    for cand in ((p,) if p.is_absolute() else (Path.cwd() / p, REPO_ROOT / p)):
        if cand.is_file():
            return cand.resolve()
    hint = " (train one with -p vnm.checkpoint=none)" if checkpoint == DEFAULT_CHECKPOINT else ""
    raise ConfigError(f"{field}: file {checkpoint!r} not found{hint}")


def _external(cfg: VnmStageConfig) -> dict[str, str]:
    if not cfg.trains:
        return {"checkpoint": sha256_file(resolve_checkpoint(cfg.checkpoint))}
    return {"init": sha256_file(resolve_checkpoint(cfg.init, "vnm.init"))} if cfg.init.strip() else {}


def _track_dep(cfg: VnmStageConfig, k: int, seed: int, frames: int, driver: str, family: str = "train",
               **extra: str) -> Dep:
    return Dep("trackdata", {"env": f"{family}-{k}", "trackdata.seed": str(seed),
                             "trackdata.tracks.num_frames": str(frames), "trackdata.width": str(cfg.data_width),
                             "trackdata.height": str(cfg.data_height), "trackdata.driver": driver, **extra})


def _families(n: int, variants: tuple[tuple[str, int], ...]) -> tuple[tuple[str, str, int], ...]:
    """(dep-name tag, scene family, scene count) of ``n`` train-<k> scenes (tag "") and of each variant's."""
    return (("", "train", n), *((v, f"train-{v}", m) for v, m in variants))


def _previous(cfg: VnmStageConfig, r: int) -> dict[str, str]:
    """The parameters of DAgger round r's previous model: round r - 1; round 0 is ``init`` itself when set."""
    p = {"vnm.rounds": str(r - 1)}
    if r == 1 and cfg.init.strip():
        # A loaded checkpoint brings its own action range: the training-only field goes back to its default.
        p.update({"vnm.checkpoint": cfg.init, "vnm.action_range": VnmStageConfig.action_range})
    return p


def _labels(cfg: VnmStageConfig) -> dict[str, str]:
    """The parameters of the expert's labelling rollout (expert and DAgger drives alike)."""
    return {"trackdata.tracks.label_min_speed": str(cfg.track_label_min_speed)}


def _deps(cfg: VnmStageConfig) -> dict[str, Dep]:
    if not cfg.trains:
        return {}
    if cfg.data == "track":
        noise = {"trackdata.tracks.start_offset_m": str(cfg.track_start_offset_m),
                 "trackdata.tracks.noise_w": str(cfg.track_noise_w),
                 "trackdata.tracks.burst_prob": str(cfg.track_burst_prob),
                 "trackdata.tracks.off_path": cfg.track_off_path, **_labels(cfg)}
        deps = {f"track{tag}{k}": _track_dep(cfg, k, k, cfg.traj_len, "expert", family, **noise)
                for tag, family, n in _families(cfg.num_scenes, cfg.variant_scenes()) for k in range(n)}
        for r in range(1, cfg.rounds + 1):  # DAgger: the states of the round r-1 policy
            prev = {**_previous(cfg, r), "trackdata.tracks.off_path": cfg.dagger_off_path or cfg.track_off_path,
                    **_labels(cfg)}
            deps.update({f"dagger{r}-{tag}{k}": _track_dep(cfg, k, 1000 * r + k, cfg.dagger_frames, "policy", family,
                                                            **prev)
                         for tag, family, n in _families(cfg.dagger_scenes, cfg.dagger_variant_scenes())
                         for k in range(n)})
        if cfg.rounds:
            deps["previous"] = Dep("vnm", _previous(cfg, cfg.rounds))
        return deps
    return {
        f"traj{k}": Dep("explore", {"env": f"train-{k}", "seed": str(k), "db_size": str(cfg.traj_len),
                                    "width": str(cfg.data_width), "height": str(cfg.data_height),
                                    "explore.mode": "goals" if cfg.data == "goals" else "frontier"})
        for k in range(cfg.num_scenes)
    }


def _model_config(name: str) -> Any:
    from pipeline.vnm.model import NomadConfig

    return {"lite": NomadConfig.lite, "lite-fine": NomadConfig.lite_fine, "lite-corr": NomadConfig.lite_corr,
            "small": NomadConfig.small}.get(name, NomadConfig)()


def _load_given(cfg: VnmStageConfig) -> tuple[NoMaD, float, dict[str, Any]]:
    """Load ``cfg.checkpoint``; returns (model, metres per unit, provenance)."""
    import torch

    from pipeline.vnm.errors import CheckpointError
    from pipeline.vnm.model import load_checkpoint

    path = resolve_checkpoint(cfg.checkpoint)
    try:
        model = load_checkpoint(path)
    except CheckpointError as e:
        raise InputError(f"vnm.checkpoint: {e}") from None
    mpu = cfg.metres_per_unit
    meta: dict[str, Any] = {}
    if mpu is None:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
        meta = dict(obj.get("gsplatvnm", {})) if isinstance(obj, dict) else {}
        mpu = float(meta.get("metres_per_unit", OFFICIAL_METRES_PER_UNIT))
    return model, float(mpu), {"source": path.name, "source_sha256": sha256_file(path), "file_meta": meta}


def _tracks(ctx: StageContext, cfg: VnmStageConfig) -> list[Any]:
    """The tracking drives of every ``track*`` / ``dagger*`` input, one TrackSequence per episode."""
    from pipeline.artefacts.trackdata import read_tracks
    from pipeline.vnm.dataset import TrackSequence

    out = []
    for name in sorted((n for n in ctx.inputs if n.startswith(("track", "dagger"))),
                       key=lambda n: (n.startswith("dagger"), n)):
        with ctx.open_input(name) as r:
            a = read_tracks(r)
        for e in np.unique(a.episode):
            fr, tg = a.episode == e, a.target_episode == e
            m = int(tg.sum())
            out.append(TrackSequence(frames=a.frames[fr], actions=a.actions[fr].astype(np.float64),
                                     target_steps=a.target_steps[fr][:, :m].astype(np.float64),
                                     target_passed=a.target_passed[fr][:, :m],
                                     target_images=a.target_images[tg],
                                     metric_waypoint_spacing=SIM_METRIC_WAYPOINT_SPACING, name=f"{name}/{e}"))
    return out


def _trajectories(ctx: StageContext, cfg: VnmStageConfig) -> list[Any]:
    if cfg.data == "track":
        return _tracks(ctx, cfg)
    from pipeline.artefacts.explore import read_explore
    from pipeline.vnm.dataset import Trajectory

    mc = _model_config(cfg.model)
    min_len = mc.context_size + mc.len_traj_pred + 1  # shorter segments yield no sample
    out = []
    for k in range(cfg.num_scenes):
        with ctx.open_input(f"traj{k}") as r:
            ex = read_explore(r)
        seg = ex.segment
        cuts = [0, *(np.flatnonzero(np.diff(seg)) + 1).tolist(), len(seg)]
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):  # one trajectory per continuous segment
            if b - a > min_len:
                out.append(Trajectory(images=ex.images[a:b], poses=ex.pose_gt[a:b],
                                      metric_waypoint_spacing=SIM_METRIC_WAYPOINT_SPACING,
                                      name=f"train-{k}" + (f"/{int(seg[a])}" if len(cuts) > 2 else "")))
    return out


@stage("vnm", config=VnmStageConfig, deps=_deps, topics=TOPICS, external=_external,
       code=("pipeline.vnm",), libs=("numpy", "torch"), operational=RESUME_FIELDS,
       resources=lambda cfg: {"num_cpus": 1, "memory": 4 * 2**30} if cfg.trains else {"num_cpus": 1},
       description="NoMaD trained on training-scene exploration runs (or a given checkpoint), nomad.pt")
def vnm_stage(ctx: StageContext, cfg: VnmStageConfig) -> None:
    import torch

    from pipeline.vnm.model import count_parameters
    from pipeline.vnm.threads import single_thread
    from pipeline.vnm.train import ResumeConfig, TrainingPaused, TrainStep, evaluate_loss, train

    t0 = time.time()
    ckpt = ctx.path(CHECKPOINT_SIDECAR)
    curve: list[TrainStep] = []
    final: dict[str, float] = {}
    if cfg.trains:
        trajs = _trajectories(ctx, cfg)
        steps = cfg.dagger_steps if cfg.rounds else cfg.train.steps
        tcfg = replace(cfg.train, steps=steps, warmup_steps=min(cfg.train.warmup_steps, steps - 1),
                       seed=cfg.seed + cfg.rounds)
        every = max(1, steps // 20)
        recent: list[TrainStep] = []

        def on_step(row: TrainStep) -> None:
            advance()
            recent.append(row)
            if len(recent) == every:
                ctx.log(f"step {row.step + 1}: loss {sum(r.loss for r in recent) / every:.4f}, distance "
                        f"{sum(r.dist_loss for r in recent) / every:.2f}, diffusion "
                        f"{sum(r.diffusion_loss for r in recent) / every:.4f}")
                recent.clear()

        init = None
        if cfg.rounds:  # DAgger: go on from the previous round's weights
            init = load_vnm(ctx.input("previous")).model
        elif cfg.init.strip():
            from pipeline.vnm.errors import CheckpointError
            from pipeline.vnm.model import load_checkpoint

            try:
                init = load_checkpoint(resolve_checkpoint(cfg.init, "vnm.init"))
            except CheckpointError as e:
                raise InputError(f"vnm.init: {e}") from None
            if init.config != tcfg.model:
                raise ConfigError(f"vnm.init: {cfg.init} is not a '{cfg.model}' model (set vnm.model to match)")
        # One torch thread: the batches are small and a second thread makes a step ~3x slower on 2 cores
        # (tools/bench_vnm.py, train samples/s).
        what = f"vnm training ({cfg.model}, {cfg.data}" + (f", DAgger round {cfg.rounds})" if cfg.rounds else ")")
        resume = None
        if cfg.resume_dir.strip():
            run = ctx.run_identity(ignore=RESUME_FIELDS)
            resume = ResumeConfig(path=Path(cfg.resume_dir).expanduser().resolve() / f"vnm-{run[:16]}.pt",
                                  fingerprint=run, every=cfg.checkpoint_every,
                                  stop_after_s=cfg.time_budget_s or None)
            if resume.path.is_file():
                ctx.log(f"resuming from {resume.path}")
        try:
            with single_thread(), ctx.progress(steps, what) as advance:
                model, curve = train(trajs, tcfg, on_step=on_step, init=init, resume=resume)
        except TrainingPaused as p:
            raise PipelineError(f"vnm: {p} (vnm.time_budget_s={cfg.time_budget_s:g}); run the same command again "
                                "to resume") from None
        final = evaluate_loss(model, trajs, tcfg)
        ws = tcfg.data.waypoint_spacing
        mpu = cfg.metres_per_unit or SIM_METRIC_WAYPOINT_SPACING * ws
        if cfg.data == "track":
            names = [f"train-{k}" for k in range(max(cfg.num_scenes, cfg.dagger_scenes if cfg.rounds else 0))]
            dagger = dict(cfg.dagger_variant_scenes()) if cfg.rounds else {}
            names += [f"train-{variant}-{k}" for variant, n in cfg.variant_scenes()
                      for k in range(max(n, dagger.get(variant, 0)))]
        else:
            names = sorted({t.name.split("/")[0] for t in trajs}, key=lambda n: int(n.split("-")[1]))
        prov: dict[str, Any] = {"source": "trained", "train_scenes": names, "data": cfg.data,
                                "init": Path(cfg.init).name if cfg.init.strip() else "",
                                "dagger_rounds": cfg.rounds,
                                "train_trajectories": len(trajs),
                                "train_frames": sum(len(t) for t in trajs)}
        sd = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        torch.save({"model": sd, "config": model.config.to_dict(),
                    "gsplatvnm": {"metres_per_unit": mpu, "train_steps": steps, "data": cfg.data,
                                  "dagger_rounds": cfg.rounds,
                                  "train_scenes": ",".join(prov["train_scenes"])}}, str(ckpt))
    else:
        model, mpu, prov = _load_given(cfg)
        shutil.copyfile(resolve_checkpoint(cfg.checkpoint), ckpt)
    info = {"num_parameters": float(count_parameters(model)), "metres_per_unit": mpu,
            "train_steps": float(len(curve)),
            **{f"final_{k}": v for k, v in final.items()}}
    with ctx.writer() as w:
        write_vnm(w, ckpt, info, curve, {"model_config": model.config.to_dict(), "metres_per_unit": mpu,
                                         "provenance": prov, "final_loss": final})
    ctx.log(f"{'trained' if cfg.trains else 'loaded'} NoMaD in {time.time() - t0:.0f} s "
            f"({int(info['num_parameters'])} parameters), {mpu} m/unit"
            + (f", final loss {final['loss']:.4f}" if final else ""))
