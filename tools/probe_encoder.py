"""How much of the expert's waypoints can an encoder design tell from (context, goal view)? A fast, deterministic
probe of NoMaD encoder variants, before any of them is trained as a diffusion policy.

Each variant maps the frozen Lite0 features of the context (4 frames) and of the goal view to the 8 expert
waypoints, trained as a plain regressor (MSE, Adam) on states of tracking drives in ``train-<k>`` scenes with the
goal drawn as :class:`pipeline.vnm.dataset.TrackDataset` draws it (a target view within ``max_dist_cat`` expert
steps), and is scored on fresh drives in ``val-<k>`` scenes. Variants:

* ``tokens``: the ``lite`` encoder's heads (:class:`~pipeline.vnm.frozen.ObsTokenHead` per context frame,
  :class:`~pipeline.vnm.frozen.GoalTokenHead`), concatenated, 2-layer MLP readout;
* ``tokens+corr``: plus a correlation volume of the current frame's and the goal's features
  (:class:`~pipeline.vnm.frozen.CorrTokenHead`: where the goal's content sits in the current view);
* ``corr``: the correlation volume alone;
* ``privileged``: the goal view's true pose and the context's poses in the robot frame (no image): what a
  perfect relative-pose encoder would give, the ceiling of the label's predictability from the goal;
* ``constant``: the mean label.

Endpoint error = distance of the 8th waypoint to the expert's; heading = direction error of the 4th (median)::

    .venv/bin/python tools/probe_encoder.py --train-scenes 16 --val-envs val-0,val-1,val-2
    .venv/bin/python tools/probe_encoder.py --tracks CACHE/objects/*/*/trackdata.mcap   # train on cached drives
    .venv/bin/python tools/probe_encoder.py --tracks ... --flip --dropout 0.5           # + mirror images, dropout
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, replace

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.robot import RobotConfig
from pipeline.sim.scenes import build_scene
from pipeline.sim.tracks import TrackConfig, tracking_drives
from pipeline.vnm.dataset import DatasetConfig, draw_target, encode_features, to_local
from pipeline.vnm.frozen import CorrTokenHead, FrozenLite0Trunk, GoalTokenHead, ObsTokenHead
from pipeline.vnm.images import resize_images
from pipeline.vnm.model import NomadConfig

LITE = NomadConfig.lite()
IMAGE_SIZE = LITE.image_size  # the lite configuration's input (112x64)
CONTEXT = LITE.context_size
MAX_DIST = DatasetConfig().max_dist_cat  # TrackDataset's goal horizon (expert steps)


@dataclass
class Episode:
    """One drive: features (T, C, h, w), goal features (M, C, h, w), poses, labels (T, 8, 2) m."""

    feats: torch.Tensor
    goal_feats: torch.Tensor
    poses: NDArray[np.float64]
    target_poses: NDArray[np.float64]
    actions: NDArray[np.float64]
    target_steps: NDArray[np.float64]
    target_passed: NDArray[np.bool_]


def _encode(trunk: FrozenLite0Trunk, images: NDArray[np.uint8]) -> torch.Tensor:
    return encode_features(trunk, resize_images(images, IMAGE_SIZE), 256)


def _from_arrays(trunk: FrozenLite0Trunk, frames: NDArray[np.uint8], poses: NDArray[np.float64],
                 actions: NDArray[np.float64], steps: NDArray[np.float64], passed: NDArray[np.bool_],
                 timages: NDArray[np.uint8], tposes: NDArray[np.float64]) -> Episode:
    return Episode(_encode(trunk, frames), _encode(trunk, timages), poses, tposes, actions, steps, passed)


def mirrored(trunk: FrozenLite0Trunk, frames: NDArray[np.uint8], poses: NDArray[np.float64],
             actions: NDArray[np.float64], steps: NDArray[np.float64], passed: NDArray[np.bool_],
             timages: NDArray[np.uint8], tposes: NDArray[np.float64]) -> Episode:
    """The drive in the mirrored world (y -> -y): images flipped left-right, labels and poses reflected."""
    refl = np.array([1.0, -1.0, -1.0])
    act = actions * np.array([1.0, -1.0])
    return _from_arrays(trunk, np.ascontiguousarray(frames[:, :, ::-1]), poses * refl, act, steps, passed,
                        np.ascontiguousarray(timages[:, :, ::-1]), tposes * refl)


def cached_episodes(trunk: FrozenLite0Trunk, paths: list[str], flip: bool = False) -> list[Episode]:
    """The episodes of ``trackdata`` artefacts (and, with ``flip``, their mirror images)."""
    from pipeline.artefacts.trackdata import read_tracks
    from pipeline.io.mcap_io import McapReader

    out = []
    for p in paths:
        with McapReader(p) as r:
            a = read_tracks(r)
        for e in np.unique(a.episode):
            fr, tg = a.episode == e, a.target_episode == e
            m = int(tg.sum())
            arrays = (a.frames[fr], a.poses[fr], a.actions[fr].astype(np.float64),
                      a.target_steps[fr][:, :m].astype(np.float64), a.target_passed[fr][:, :m],
                      a.target_images[tg], a.target_poses[tg])
            out.append(_from_arrays(trunk, *arrays))
            if flip:
                out.append(mirrored(trunk, *arrays))
    return out


def fresh_episodes(trunk: FrozenLite0Trunk, env: str, frames: int, seed: int, cfg: TrackConfig) -> list[Episode]:
    """Tracking drives (the expert with DART noise) in one scene at the training resolution (128x72)."""
    scene = build_scene(env)
    robot = RobotConfig()
    renderer = Renderer(scene, CameraConfig(width=128, height=72))
    grid = OccupancyGrid.from_scene(scene, robot.radius)
    eps = tracking_drives(renderer, grid, robot, replace(cfg, num_frames=frames, seed=seed))
    return [_from_arrays(trunk, e.frames, e.poses, e.actions, e.target_steps, e.target_passed, e.target_images,
                         e.target_poses) for e in eps]


def _pose_feat(origin: NDArray[np.float64], poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, 3) world poses -> (K * 4) robot-frame (x, y, cos dyaw, sin dyaw) of the pose at ``origin``."""
    xy = to_local(poses[:, :2], origin[:2], float(origin[2]))
    d = poses[:, 2] - origin[2]
    return np.concatenate([xy, np.cos(d)[:, None], np.sin(d)[:, None]], 1).reshape(-1)


@dataclass
class Samples:
    obs: torch.Tensor  # (N, 4, C, h, w)
    goal: torch.Tensor  # (N, C, h, w)
    priv: torch.Tensor  # (N, 16)
    label: torch.Tensor  # (N, 16) m


def draw(eps: list[Episode], n: int, rng: np.random.Generator) -> Samples:
    """n states with an action label; goal drawn by TrackDataset's rule (:func:`~pipeline.vnm.dataset.draw_target`)."""
    index = [(i, t) for i, e in enumerate(eps) for t in range(len(e.poses))]
    obs, goal, priv, lab = [], [], [], []
    while len(lab) < n:
        i, t = index[int(rng.integers(0, len(index)))]
        e = eps[i]
        steps = e.target_steps[t]
        k = draw_target(steps, MAX_DIST, rng)
        if e.target_passed[t, k]:
            continue
        ctx = [max(t - j, 0) for j in range(CONTEXT, -1, -1)]
        obs.append(e.feats[ctx])
        goal.append(e.goal_feats[k])
        priv.append(np.concatenate([_pose_feat(e.poses[t], e.target_poses[k:k + 1]),
                                    _pose_feat(e.poses[t], e.poses[ctx[:-1]])]))
        lab.append(e.actions[t].reshape(-1))
    return Samples(torch.stack(obs), torch.stack(goal), torch.tensor(np.stack(priv), dtype=torch.float32),
                   torch.tensor(np.stack(lab), dtype=torch.float32))


class Probe(nn.Module):
    """A deterministic waypoint regressor on one encoder variant."""

    def __init__(self, variant: str, fshape: tuple[int, int, int], dim: int = 128, dropout: float = 0.0) -> None:
        super().__init__()
        self.variant = variant
        self.drop = nn.Dropout(dropout)
        width = 0
        if variant == "privileged":
            width = 16
        elif variant == "corr":
            self.corr_head = CorrTokenHead(fshape, dim)
            width = dim
        else:
            self.obs_head = ObsTokenHead(fshape, dim)
            self.goal_head = GoalTokenHead(fshape, dim)
            width = dim * (CONTEXT + 2)
            if variant == "tokens+corr":
                self.corr_head = CorrTokenHead(fshape, dim)
                width += dim
        self.mlp = nn.Sequential(nn.Linear(width, 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(),
                                 nn.Linear(256, 16))

    def forward(self, s: Samples, idx: torch.Tensor) -> torch.Tensor:
        if self.variant == "privileged":
            return self.mlp(s.priv[idx])  # type: ignore[no-any-return]
        obs, goal = s.obs[idx].float(), s.goal[idx].float()
        n = len(idx)
        if self.variant == "corr":
            return self.mlp(self.drop(self.corr_head(obs[:, -1], goal)))  # type: ignore[no-any-return]
        toks = [self.obs_head(obs.flatten(0, 1)).reshape(n, -1), self.goal_head(obs[:, -1], goal)]
        if self.variant == "tokens+corr":
            toks.append(self.corr_head(obs[:, -1], goal))
        return self.mlp(self.drop(torch.cat(toks, 1)))  # type: ignore[no-any-return]


def scores(pred: torch.Tensor, label: torch.Tensor) -> tuple[float, float]:
    """(median endpoint error m, median heading error of the 4th waypoint deg)."""
    p, y = pred.reshape(len(pred), -1, 2), label.reshape(len(label), -1, 2)
    end = float((p[:, -1] - y[:, -1]).norm(dim=-1).median())
    keep = y[:, 3].norm(dim=-1) > 0.1
    d = torch.atan2(p[keep, 3, 1], p[keep, 3, 0]) - torch.atan2(y[keep, 3, 1], y[keep, 3, 0])
    d = torch.remainder(d + np.pi, 2 * np.pi) - np.pi
    return end, float(d.abs().median()) * 180 / np.pi


def fit(variant: str, fshape: tuple[int, int, int], tr: Samples, steps: int, seed: int, dropout: float) -> Probe:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Probe(variant, fshape, dropout=dropout)
    opt = torch.optim.AdamW(model.parameters(), 1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, len(tr.label), (128,), generator=gen)
        loss = ((model(tr, idx) - tr.label[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return model.eval()


def main(argv: list[str] | None = None) -> int:
    """Run the probe; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tracks", nargs="*", default=[], help="trackdata.mcap artefacts to train on")
    ap.add_argument("--train-scenes", type=int, default=16, help="else fresh drives in train-0 .. train-<n-1>")
    ap.add_argument("--val-envs", default="val-0,val-1,val-2")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--block", type=int, action="append", default=[], help="trunk block(s) (default 10)")
    ap.add_argument("--variants", default="constant,privileged,tokens,tokens+corr")
    ap.add_argument("--train-samples", type=int, default=20000)
    ap.add_argument("--val-samples", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--flip", action="store_true", help="also train on the mirror images of the cached drives")
    ap.add_argument("--dropout", type=float, default=0.0, help="dropout on the tokens before the readout")
    ap.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE",
                    help="TrackConfig field of the fresh drives (e.g. off_path=rejoin)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    torch.set_num_threads(1)
    from pipeline.config import config_from_dict, parse_assignments

    try:
        tcfg = config_from_dict(TrackConfig, parse_assignments(args.param))
    except Exception as e:  # noqa: BLE001 - a CLI turns a bad parameter into one line
        print(f"probe_encoder: {e}", file=sys.stderr)
        return 2
    print(f"val drives: {replace(tcfg, num_frames=args.frames)}")
    for block in args.block or [10]:
        t0 = time.time()
        trunk = FrozenLite0Trunk(IMAGE_SIZE, block)
        if args.tracks:
            train_eps = cached_episodes(trunk, sorted(args.tracks), args.flip)
            where = f"{len(args.tracks)} trackdata artefacts{' and their mirror images' if args.flip else ''}"
        else:
            train_eps = [e for k in range(args.train_scenes)
                         for e in fresh_episodes(trunk, f"train-{k}", args.frames, k, tcfg)]
            where = f"train-0..{args.train_scenes - 1}"
        val_eps = [e for env in args.val_envs.split(",")
                   for e in fresh_episodes(trunk, env.strip(), args.frames, args.seed, tcfg)]
        tr = draw(train_eps, args.train_samples, np.random.default_rng(args.seed))
        va = draw(val_eps, args.val_samples, np.random.default_rng(args.seed + 1))
        print(f"block {block} features {trunk.feature_shape}: {len(tr.label)} states of {where}, {len(va.label)} of "
              f"{args.val_envs}; label endpoint median {float(va.label[:, -2:].norm(dim=-1).median()):.3f} m "
              f"({time.time() - t0:.0f} s)")
        print("| variant | train endpoint m | val endpoint m | val heading deg | s |\n|---|---|---|---|---|")
        for v in args.variants.split(","):
            t1 = time.time()
            if v == "constant":
                mean = tr.label.mean(0, keepdim=True)
                ptr, pva = mean.expand(len(tr.label), -1), mean.expand(len(va.label), -1)
            else:
                model = fit(v, trunk.feature_shape, tr, args.steps, args.seed, args.dropout)
                with torch.no_grad():
                    ptr = torch.cat([model(tr, torch.arange(i, min(i + 512, len(tr.label))))
                                     for i in range(0, len(tr.label), 512)])
                    pva = model(va, torch.arange(len(va.label)))
            e_tr, _ = scores(ptr, tr.label)
            e_va, h_va = scores(pva, va.label)
            print(f"| {v} | {e_tr:.3f} | {e_va:.3f} | {h_va:.1f} | {time.time() - t1:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
