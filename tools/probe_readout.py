"""Where does a NoMaD checkpoint's waypoint error sit: in its conditioning vector or in its diffusion decoder?

The model maps (observation context, goal image) to a conditioning vector, and the diffusion head decodes
waypoints from it. This fits two readouts of the waypoints from the vector on states of tracking drives in
training scenes (``train-0 .. train-<n-1>``, drawn as the ``trackdata`` stage draws them) and scores them, with
the model's own diffusion samples and a constant (the mean label), on fresh drives in validation scenes:

* ``ridge``: a linear map (closed form, ridge ``--ridge``);
* ``mlp``: two hidden layers of 256 (Adam, ``--mlp-steps``).

If the readouts are no better than the diffusion samples, the information is missing in the vector (the
encoder), not in the decoder. Endpoint error = distance of the last waypoint to the expert's (median, m)::

    .venv/bin/python tools/probe_readout.py                          # shipped checkpoint, train-0..23, val-0..2
    .venv/bin/python tools/probe_readout.py --checkpoint my.pt --train-scenes 8 --val-envs val-3,val-4
"""

from __future__ import annotations

import argparse
import os
import sys

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import torch

from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.robot import RobotConfig
from pipeline.sim.scenes import build_scene
from pipeline.sim.tracks import TrackConfig, tracking_drives
from pipeline.stages.vnm import SIM_METRIC_WAYPOINT_SPACING as SIM_METRES_PER_UNIT
from pipeline.vnm.dataset import TrackSequence
from pipeline.vnm.model import NoMaD, load_checkpoint
from pipeline.vnm.navigate import sample_batch
from pipeline.vnm.train import TrainConfig, make_dataset


def _drives(env: str, frames: int, seed: int) -> list[TrackSequence]:
    """Tracking drives (expert, DART noise) in one scene at the training resolution (128x72)."""
    scene = build_scene(env)
    robot = RobotConfig()
    renderer = Renderer(scene, CameraConfig(width=128, height=72))
    grid = OccupancyGrid.from_scene(scene, robot.radius)
    return [TrackSequence.from_episode(e, SIM_METRES_PER_UNIT)
            for e in tracking_drives(renderer, grid, robot, TrackConfig(num_frames=frames, seed=seed))]


def _conditioned(model: NoMaD, seqs: list[TrackSequence], n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(conditioning vectors (N, D), labels (N, T * 2) in units) of n states with an action label."""
    ds = make_dataset(seqs, TrainConfig(model=model.config, negative_prob=0.0))  # as training samples, no negatives
    ds.use_features(model.vision_encoder.features)
    rng = np.random.default_rng(seed)
    b = ds.batch(rng.choice(len(ds), min(n, len(ds)), replace=False), rng)
    keep = torch.nonzero(b.action_mask > 0).squeeze(1)
    with torch.inference_mode():
        cond = model("vision_encoder", obs_img=b.obs[keep], goal_img=b.goal[keep],
                     input_goal_mask=torch.zeros(len(keep), dtype=torch.long))
    return cond.clone(), b.actions[keep].flatten(1)


def _endpoint(pred: torch.Tensor, label: torch.Tensor) -> float:
    """Median endpoint error (m) of (N, T * 2) predictions against labels."""
    p, y = pred.reshape(len(pred), -1, 2), label.reshape(len(label), -1, 2)
    return float((p[:, -1] - y[:, -1]).norm(dim=-1).median()) * SIM_METRES_PER_UNIT


def main(argv: list[str] | None = None) -> int:
    """Run the probe; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="datasets/checkpoints/nomad.pt")
    ap.add_argument("--train-scenes", type=int, default=24, help="fit on train-0 .. train-<n-1>")
    ap.add_argument("--val-envs", default="val-0,val-1,val-2", help="score on fresh drives in these envs")
    ap.add_argument("--frames", type=int, default=600, help="frames of drives per scene (trackdata's 600)")
    ap.add_argument("--train-samples", type=int, default=12000)
    ap.add_argument("--val-samples", type=int, default=600)
    ap.add_argument("--ridge", type=float, default=1.0)
    ap.add_argument("--mlp-steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    torch.set_num_threads(1)
    try:
        model = load_checkpoint(args.checkpoint).eval()
    except Exception as e:  # noqa: BLE001 - a CLI turns any load failure into one line
        print(f"probe_readout: {args.checkpoint}: {e}", file=sys.stderr)
        return 2
    train = [s for k in range(args.train_scenes) for s in _drives(f"train-{k}", args.frames, k)]
    val = [s for env in args.val_envs.split(",") for s in _drives(env.strip(), args.frames, args.seed)]
    x_tr, y_tr = _conditioned(model, train, args.train_samples, args.seed)
    x_va, y_va = _conditioned(model, val, args.val_samples, args.seed + 1)
    print(f"checkpoint={args.checkpoint} fit on {len(x_tr)} states of train-0..{args.train_scenes - 1}, scored on "
          f"{len(x_va)} states of {args.val_envs}; label endpoint median "
          f"{float(y_va.reshape(len(y_va), -1, 2)[:, -1].norm(dim=-1).median()) * SIM_METRES_PER_UNIT:.3f} m")
    print(f"{'readout':>22} | {'train endpoint m':>16} | {'val endpoint m':>14}")

    def show(name: str, f_tr: torch.Tensor | None, f_va: torch.Tensor) -> None:
        tr = f"{_endpoint(f_tr, y_tr):.3f}" if f_tr is not None else "-"
        print(f"{name:>22} | {tr:>16} | {_endpoint(f_va, y_va):>14.3f}")

    def ones(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, torch.ones(len(x), 1)], 1).double()

    a = ones(x_tr)
    w = torch.linalg.solve(a.T @ a + args.ridge * torch.eye(a.shape[1], dtype=torch.float64), a.T @ y_tr.double())
    show("ridge", (a @ w).float(), (ones(x_va) @ w).float())
    gen = torch.Generator().manual_seed(args.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(args.seed)
        mlp = torch.nn.Sequential(torch.nn.Linear(x_tr.shape[1], 256), torch.nn.GELU(), torch.nn.Linear(256, 256),
                                  torch.nn.GELU(), torch.nn.Linear(256, y_tr.shape[1]))
    opt = torch.optim.Adam(mlp.parameters(), 1e-3)
    for _ in range(args.mlp_steps):
        i = torch.randint(0, len(x_tr), (256,), generator=gen)
        loss = ((mlp(x_tr[i]) - y_tr[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        show("mlp", mlp(x_tr), mlp(x_va))
    with torch.inference_mode():
        draws = sample_batch(model, x_va, 4, args.seed)  # (N, 4, T, 2)
    show("diffusion (one draw)", None, draws[:, 0].flatten(1))
    show("constant (mean label)", y_tr.mean(0, keepdim=True).expand(len(y_tr), -1),
         y_tr.mean(0, keepdim=True).expand(len(y_va), -1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
