"""Probe whether a NoMaD checkpoint uses its goal image, on a held-out exploration run.

A navigation policy must act differently for different goals. For samples of a fresh exploration run in an
env the checkpoint never saw (goal = the frame ``4..12`` steps ahead), this prints the error of the sampled
waypoints against the true future positions when the model gets

* ``goal``: the true goal image;
* ``masked``: no goal (goal token masked, the undirected mode);
* ``wrong goal``: the goal image of another sample;

and the correlation of the distance head with the true temporal distance. A goal-using policy has a clearly
smaller error with the true goal than masked or with a wrong one (ratio < 1). Example::

    .venv/bin/python tools/probe_vnm.py                              # the shipped checkpoint on `small`
    .venv/bin/python tools/probe_vnm.py --checkpoint my.pt --env medium --samples 128
    .venv/bin/python tools/probe_vnm.py --mode goals          # held-out goal drives instead of exploration
    .venv/bin/python tools/probe_vnm.py --mode track --env val-0  # tracking drives (the training data's kind)

``--mode track`` samples states of tracking drives (``pipeline.sim.tracks``: the expert with DART noise, its
noise-free labels) with a goal drawn as in training (a target view within ``max_dist_cat`` steps); it adds a
reference row, ``constant`` (the mean label for every example: a model that ignores its inputs), and a column,
the heading error of waypoint 4. In a ``train-<k>`` env this measures how well the model fits its training data's
kind of states; in ``val-<k>`` how that carries to unseen scenes.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import torch

from pipeline.sim.drives import DriveConfig, goal_drives
from pipeline.sim.explore import ExploreConfig, explore
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.robot import RobotConfig
from pipeline.sim.scenes import build_scene
from pipeline.sim.tracks import TrackConfig, tracking_drives
from pipeline.stages.vnm import SIM_METRIC_WAYPOINT_SPACING as SIM_METRES_PER_UNIT
from pipeline.vnm.dataset import DatasetConfig, TrackSequence, Trajectory
from pipeline.vnm.model import NoMaD, load_checkpoint
from pipeline.vnm.navigate import sample_batch
from pipeline.vnm.train import TrainConfig, make_dataset


def _heading_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Absolute angle (deg) between the directions of waypoint vectors a and b (..., 2)."""
    d = torch.atan2(a[..., 1], a[..., 0]) - torch.atan2(b[..., 1], b[..., 0])
    return torch.rad2deg(torch.remainder(d + math.pi, 2 * math.pi) - math.pi).abs()


def _probe_tracks(model: NoMaD, renderer: Renderer, robot: RobotConfig, grid: OccupancyGrid,
                  args: argparse.Namespace) -> int:
    """The fit of the waypoints on states of tracking drives (goal drawn as in training)."""
    mc = model.config
    drives = tracking_drives(renderer, grid, robot, TrackConfig(num_frames=args.frames, seed=args.seed))
    # sampled as training samples tracking drives for this model, without negatives
    ds = make_dataset([TrackSequence.from_episode(e, SIM_METRES_PER_UNIT) for e in drives],
                      TrainConfig(model=mc, negative_prob=0.0))
    rng = np.random.default_rng(args.seed)
    batch = ds.batch(rng.choice(len(ds), min(args.samples * 2, len(ds)), replace=False), rng)
    keep = torch.nonzero(batch.action_mask > 0).squeeze(1)[: args.samples]
    obs, goal, actions = batch.obs[keep], batch.goal[keep], batch.actions[keep]
    n = len(keep)
    wrong = goal[torch.roll(torch.arange(n), max(1, n // 3))]
    mpu = args.metres_per_unit
    print(f"checkpoint={args.checkpoint} env={args.env} data=track examples={n} (goal: a target within "
          f"{ds.cfg.max_dist_cat} steps) draws={args.draws}; label endpoint median "
          f"{float(actions[:, -1].norm(dim=-1).median()) * mpu:.3f} m")
    head = ["condition", "endpoint err m", "mean wp err m", "heading err deg", "vs masked"]
    print(" | ".join(f"{h:>15}" for h in head))
    print("-+-".join("-" * 15 for _ in head))
    k = min(3, mc.len_traj_pred - 1)
    rows: dict[str, float] = {}

    def show(name: str, wp: torch.Tensor) -> None:
        err = (wp - actions[:, None]).norm(dim=-1) * mpu
        end = float(err[..., -1].median())
        rows[name] = end
        ref = rows.get("masked", end)
        print(" | ".join(f"{c:>15}" for c in (name, f"{end:.3f}", f"{float(err.median()):.3f}",
                                              f"{float(_heading_deg(wp[..., k, :], actions[:, None, k]).median()):.1f}",
                                              f"{end / ref:.3f}")))

    with torch.inference_mode():
        for name, g, m in (("masked", goal, 1), ("goal", goal, 0), ("wrong goal", wrong, 0)):
            cond = model("vision_encoder", obs_img=obs, goal_img=g, input_goal_mask=torch.full((n,), m))
            show(name, sample_batch(model, cond, args.draws, args.seed))
        show("constant", actions.mean(0, keepdim=True)[:, None].expand(n, 1, -1, -1))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the probe; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="datasets/checkpoints/nomad.pt")
    ap.add_argument("--env", default="small")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--samples", type=int, default=96)
    ap.add_argument("--draws", type=int, default=4, help="diffusion samples per example")
    ap.add_argument("--metres-per-unit", type=float, default=SIM_METRES_PER_UNIT)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mode", choices=("frontier", "goals", "track"), default="frontier",
                    help="data: a frontier-exploration run, goal drives (pipeline.sim.drives) or tracking drives "
                         "(pipeline.sim.tracks, the training data's kind)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        model = load_checkpoint(args.checkpoint).eval()
    except Exception as e:  # noqa: BLE001 - a CLI turns any load failure into one line
        print(f"probe_vnm: {args.checkpoint}: {e}", file=sys.stderr)
        return 2
    scene = build_scene(args.env)
    renderer = Renderer(scene, CameraConfig(width=args.width, height=args.height))
    robot = RobotConfig()
    grid = OccupancyGrid.from_scene(scene, robot.radius)
    if args.mode == "track":
        return _probe_tracks(model, renderer, robot, grid, args)
    if args.mode == "goals":
        frames = list(goal_drives(scene, renderer, robot, grid, DriveConfig(num_frames=args.frames, seed=args.seed)))
    else:
        frames = list(explore(scene, renderer, robot, grid, ExploreConfig(db_size=args.frames, seed=args.seed)))
    trajs = []
    for s in sorted({f.segment for f in frames}):
        fs = [f for f in frames if f.segment == s]
        if len(fs) > model.config.context_size + model.config.len_traj_pred + 1:
            poses = np.array([f.pose_gt for f in fs], dtype=np.float64)
            trajs.append(Trajectory(np.stack([f.rgb for f in fs]), poses, SIM_METRES_PER_UNIT))
    mc = model.config
    # sampled as training samples trajectories for this model, without negatives
    ds = make_dataset(trajs, TrainConfig(model=mc, data=DatasetConfig(negative_mining=False)))
    rng = np.random.default_rng(args.seed)
    batch = ds.batch(rng.choice(len(ds), min(args.samples * 3, len(ds)), replace=False), rng)
    keep = torch.nonzero((batch.distance >= 4) & (batch.distance <= 12)).squeeze(1)[: args.samples]
    obs, goal, actions, dist = batch.obs[keep], batch.goal[keep], batch.actions[keep], batch.distance[keep]
    n = len(keep)
    wrong = goal[torch.roll(torch.arange(n), max(1, n // 3))]
    print(f"checkpoint={args.checkpoint} env={args.env} data={args.mode} examples={n} (goal 4-12 steps ahead) "
          f"draws={args.draws}")
    head = ["condition", "endpoint err m", "mean wp err m", "vs masked", "dist corr", "dist RMSE"]
    print(" | ".join(f"{h:>14}" for h in head))
    print("-+-".join("-" * 14 for _ in head))
    rows = {}
    with torch.inference_mode():
        for name, g, m in (("masked", goal, 1), ("goal", goal, 0), ("wrong goal", wrong, 0)):
            cond = model("vision_encoder", obs_img=obs, goal_img=g, input_goal_mask=torch.full((n,), m))
            wp = sample_batch(model, cond, args.draws, args.seed)
            err = (wp - actions[:, None]).norm(dim=-1) * args.metres_per_unit
            end, mean = float(err[..., -1].mean()), float(err.mean())
            d = model("dist_pred_net", obsgoal_cond=cond).squeeze(-1).double().numpy()
            corr = float(np.corrcoef(d, dist.numpy())[0, 1]) if np.std(d) > 0 else 0.0
            rmse = float(np.sqrt(np.mean((d - dist.numpy()) ** 2)))
            rows[name] = end
            print(" | ".join(f"{c:>14}" for c in (name, f"{end:.3f}", f"{mean:.3f}",
                                                  f"{end / rows['masked']:.3f}", f"{corr:.2f}", f"{rmse:.2f}")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
