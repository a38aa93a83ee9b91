"""The action head in closed loop: the model's waypoints against the expert's labels at the states its own
rollouts visited, by how far those states are from the target path.

Usage::

    python tools/action_error.py CACHE/objects/<k>/<key>/tracking.mcap [--stride 3]
    # the tracking artefact's path: `pipeline show tracking ... --json` ("artefact")

For every rollout of the benchmark (its inputs ``rollout:<env>`` / ``targets:<env>`` / ``scene:<env>``, found
in the same cache by key) and every ``stride``-th step before arrival, the expert of the tracking drives
(:func:`pipeline.sim.tracks.expert_labels`: the noise-free shortest-path driver towards the episode's targets)
labels the visited true pose; the step's recorded waypoints (the selected diffusion sample, metres) are compared
with it: endpoint error of the last waypoint, heading error of the fourth, per episode outcome and per distance
from the target path. On training-drive states (``tools/probe_vnm.py --mode track``) the same endpoint error is
the open-loop fit; the gap between the two is the covariate shift of the closed loop.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np


def _artefact(cache: Path, key: str) -> Path:
    found = sorted((cache / "objects" / key[:2] / key).glob("*.mcap"))
    if not found:
        raise FileNotFoundError(f"{cache}: no cached artefact {key[:12]}")
    return found[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tracking", type=Path, help="a tracking artefact (tracking.mcap in a cache entry)")
    ap.add_argument("--stride", type=int, default=3, help="every k-th step of each episode")
    args = ap.parse_args(argv)

    from pipeline.artefacts.scene import load_scene
    from pipeline.artefacts.targets import read_targets
    from pipeline.core.cache import Cache
    from pipeline.errors import PipelineError
    from pipeline.io.mcap_io import McapReader
    from pipeline.io.schemas import pb
    from pipeline.sim.occupancy import OccupancyGrid
    from pipeline.sim.robot import RobotConfig
    from pipeline.sim.tracks import TrackConfig, expert_labels, reference_path

    entry = args.tracking.resolve().parent
    try:
        keys = {name: v["key"] for name, v in json.loads((entry / "manifest.json").read_text())["inputs"].items()}
    except (OSError, KeyError, TypeError, ValueError) as e:
        print(f"error: {args.tracking}: not a cached tracking artefact ({e})", file=sys.stderr)
        return 2
    cache_root = entry.parents[2]
    cache = Cache(cache_root)
    tcfg, robot = TrackConfig(), RobotConfig()
    rows = []
    try:
        for name in sorted(n for n in keys if n.startswith("rollout:")):
            rollout = _artefact(cache_root, keys[name])
            rin = {n: v["key"] for n, v in json.loads((rollout.parent / "manifest.json").read_text())["inputs"].items()}
            scene = cache.lookup(rin["scene"])
            if scene is None:
                raise FileNotFoundError(f"{cache_root}: the scene of {name} is not cached")
            grid = OccupancyGrid.from_scene(load_scene(scene), robot_radius=robot.radius, resolution=0.05)
            with McapReader(_artefact(cache_root, rin["targets"])) as r:
                targets = read_targets(r)
            with McapReader(rollout) as r:
                outcome = {o.episode: o.success for o in r.read_all("/rollout/outcome", pb.RolloutOutcome)}
                by_episode: dict[int, list[pb.RolloutStep]] = {}
                for s in r.read_all("/rollout/steps", pb.RolloutStep):
                    by_episode.setdefault(s.episode, []).append(s)
            for e, steps in by_episode.items():
                s0 = steps[0].pose_gt
                path, tposes = reference_path(grid, (s0.x, s0.y, s0.yaw), tuple(targets[e].poses[-1]),
                                              tcfg.spacing)
                if len(path) < 2:
                    continue
                for s in steps[:: args.stride]:
                    if s.reached or not s.waypoints:  # arrived, or the in-place turn before the loop
                        continue
                    pose = (s.pose_gt.x, s.pose_gt.y, s.pose_gt.yaw)
                    label, _, _ = expert_labels(grid, robot, path, tposes, pose, tcfg)
                    model = np.array(s.waypoints).reshape(-1, 2)
                    if np.linalg.norm(label[-1]) < 0.2:  # the expert is turning on the spot: no direction
                        continue
                    head = np.arctan2(model[3, 1], model[3, 0]) - np.arctan2(label[3, 1], label[3, 0])
                    rows.append((bool(outcome.get(e)), float(np.linalg.norm(model[-1] - label[-1])),
                                 float(np.degrees(abs((head + np.pi) % (2 * np.pi) - np.pi))),
                                 float(np.min(np.hypot(path[:, 0] - pose[0], path[:, 1] - pose[1]))),
                                 float(np.linalg.norm(label[-1])), float(np.linalg.norm(model[-1]))))
    except (PipelineError, FileNotFoundError, KeyError) as e:
        print(f"error: {args.tracking}: {e}", file=sys.stderr)
        return 2
    if not rows:
        print(f"error: {args.tracking}: no rollout steps to label", file=sys.stderr)
        return 2
    a = np.array([r[1:] for r in rows])
    ok = np.array([r[0] for r in rows])
    print("| states | n | endpoint error (m), median | label length (m) | model length (m) | heading error (deg), "
          "median | > 45 deg |")
    print("|---|---|---|---|---|---|---|")
    for tag, sel in (("all", np.ones(len(a), bool)), ("episodes reached", ok), ("episodes failed", ~ok),
                     ("on the path (< 0.3 m)", a[:, 2] < 0.3), ("off it (0.3-1 m)", (a[:, 2] >= 0.3) & (a[:, 2] < 1)),
                     ("far (> 1 m)", a[:, 2] >= 1)):
        x = a[sel]
        if len(x):
            med = np.median(x, axis=0)
            print(f"| {tag} | {len(x)} | {med[0]:.2f} | {med[3]:.2f} | {med[4]:.2f} | {med[1]:.0f} | "
                  f"{np.mean(x[:, 1] > 45):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
