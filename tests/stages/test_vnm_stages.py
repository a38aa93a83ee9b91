"""vnm (training / checkpoint loading) and rollout (closed loop) stages, through the CLI and the cache."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from pipeline.artefacts.rollout import TOPICS as ROLLOUT_TOPICS
from pipeline.artefacts.rollout import read_outcomes
from pipeline.artefacts.scene import success_radius
from pipeline.artefacts.targets import TargetSequence
from pipeline.artefacts.vnm import CHECKPOINT_SIDECAR, load_vnm
from pipeline.artefacts.vnm import TOPICS as VNM_TOPICS
from pipeline.cli import main
from pipeline.core.graph import resolve, topo_order
from pipeline.core.stage import load_stages
from pipeline.io.mcap_io import McapReader, McapWriter
from pipeline.io.schemas import pb
from pipeline.stages.rollout import RolloutConfig, run_episodes, spl, start_turns
from pipeline.stages.vnm import DEFAULT_CHECKPOINT, REPO_ROOT
from pipeline.vnm.model import load_checkpoint
from tests.conftest import show_manifest

TRAIN = ["-p", "vnm.checkpoint=none", "-p", "vnm.num_scenes=2", "-p", "vnm.traj_len=24", "-p", "vnm.data_width=48",
         "-p", "vnm.data_height=27", "-p", "vnm.train.steps=3", "-p", "vnm.train.batch_size=4"]
SHIPPED = REPO_ROOT / DEFAULT_CHECKPOINT


def _show(target: str, cache: Path, args: list[str], capsys: pytest.CaptureFixture[str]) -> dict:  # type: ignore[type-arg]
    return show_manifest(target, cache, args, capsys)


def test_vnm_trains_only_on_training_scenes() -> None:
    load_stages()
    params = {"vnm.checkpoint": "none", "vnm.num_scenes": "3", "env": "small", "seed": "7", "db_size": "999"}
    root = resolve("vnm", params)
    envs = sorted(n.config.env for n in topo_order(root) if n.name == "scene")
    assert envs == ["train-0", "train-1", "train-2"], "a user's env leaked into the training data"
    explores = sorted((n.config.seed, n.config.db_size, n.config.mode) for n in topo_order(root)
                      if n.name == "explore")
    assert explores == [(0, 300, "goals"), (1, 300, "goals"), (2, 300, "goals")]
    loaded = resolve("vnm", {"vnm.checkpoint": str(SHIPPED), "vnm.num_scenes": "3"})
    assert loaded.inputs == {}, "loading a checkpoint must not depend on training data"


def test_vnm_action_range_sets_the_trained_models_range_and_refuses_a_loaded_one() -> None:
    from pipeline.errors import ConfigError
    from pipeline.stages.vnm import KINEMATIC_RANGE, VnmStageConfig

    cfg = VnmStageConfig(checkpoint="none", model="lite", action_range="kinematic")
    assert (cfg.train.model.action_min, cfg.train.model.action_max) == KINEMATIC_RANGE
    assert VnmStageConfig(checkpoint="none", model="lite").train.model.action_min == (-2.5, -4.0)
    with pytest.raises(ConfigError, match="vnm.action_range"):
        VnmStageConfig(action_range="kinematic")  # the shipped checkpoint brings its own


def test_vnm_stage_writes_a_checkpoint_that_reloads_strictly(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    assert main(["run", "vnm", *TRAIN, "--cache", str(cache)]) == 0
    man = _show("vnm", cache, TRAIN, capsys)
    with McapReader(Path(man["artefact"]), VNM_TOPICS) as r:
        ckpt = r.sidecar(CHECKPOINT_SIDECAR)
        curve = r.read_all("/vnm/train", pb.Scalars)
        info = r.first("/vnm/info", pb.Scalars)
        meta = r.metadata()["gsplatvnm.vnm"]
    assert [c.step for c in curve] == [0, 1, 2] and all(np.isfinite(c.values["loss"]) for c in curve)
    assert info.values["metres_per_unit"] == pytest.approx(0.125)
    assert json.loads(meta["provenance"])["train_scenes"] == ["train-0", "train-1"]
    model = load_checkpoint(ckpt)  # strict key and shape check
    assert model.config.image_size == (112, 64) and model.config.encoder == "lite0-frozen"
    assert json.loads(meta["model_config"])["encoding_size"] == 128
    prov = json.loads(meta["provenance"])
    assert prov["data"] == "goals" and prov["train_trajectories"] >= 2, "goal drives were not split per drive"
    art = next(a for a in _artefacts(cache) if a.stage == "vnm")
    loaded = load_vnm(art)
    ref = torch.load(ckpt, weights_only=True)["model"]
    assert all(torch.equal(v, ref[k]) for k, v in loaded.model.state_dict().items())

    # The trained file, given as `checkpoint`, loads without training data; editing it reruns the stage.
    given = tmp_path / "mine.pt"
    given.write_bytes(ckpt.read_bytes())
    # ... and as `init`, training continues from it (fine-tuning); a model of another config is refused.
    tune = [*TRAIN, "-p", f"vnm.init={given}"]
    assert main(["run", "vnm", *tune, "--cache", str(cache)]) == 0
    with McapReader(Path(_show("vnm", cache, tune, capsys)["artefact"]), VNM_TOPICS) as r:
        assert json.loads(r.metadata()["gsplatvnm.vnm"]["provenance"])["init"] == "mine.pt"
    assert main(["run", "vnm", *tune, "-p", "vnm.model=small", "--cache", str(cache)]) == 2
    assert "vnm.init" in capsys.readouterr().err
    args = ["-p", f"vnm.checkpoint={given}"]
    assert main(["run", "vnm", *args, "--cache", str(cache)]) == 0
    first = _show("vnm", cache, args, capsys)
    obj = torch.load(given, weights_only=True)
    obj["gsplatvnm"]["metres_per_unit"] = 0.05
    torch.save(obj, given)
    assert main(["run", "vnm", *args, "--cache", str(cache)]) == 0
    second = _show("vnm", cache, args, capsys)
    assert first["key"] != second["key"], "the checkpoint's sha256 is not part of the cache key"
    with McapReader(Path(second["artefact"]), VNM_TOPICS) as r:
        assert r.first("/vnm/info", pb.Scalars).values["metres_per_unit"] == pytest.approx(0.05)


def test_vnm_bad_checkpoint_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.pt"
    torch.save({"model": {"nonsense.weight": torch.zeros(3)}}, bad)
    capsys.readouterr()
    assert main(["run", "vnm", "-p", f"vnm.checkpoint={bad}", "--cache", str(tmp_path / "c")]) == 2
    assert "does not match the NoMaD layout" in capsys.readouterr().err
    assert main(["run", "vnm", "-p", "vnm.checkpoint=/no/such.pt", "--cache", str(tmp_path / "c")]) == 2
    assert "vnm.checkpoint: file '/no/such.pt' not found" in capsys.readouterr().err


def _artefacts(cache: Path) -> list:  # type: ignore[type-arg]
    from pipeline.core.cache import Cache

    return list(Cache(cache).iter_artefacts())


def test_success_radius_and_spl() -> None:
    assert success_radius("large", None) == 1.0 and success_radius("small", None) == 0.5
    assert success_radius("large", 0.3) == 0.3
    assert spl(True, 2.0, 4.0) == 0.5 and spl(True, 2.0, 1.9) == 1.0 and spl(False, 2.0, 2.0) == 0.0


def test_episode_without_targets_is_a_recorded_failure(tmp_path: Path) -> None:
    from pipeline.artefacts.vnm import LoadedVnm
    from pipeline.vnm.model import NomadConfig, build_model_seeded

    ep = pb.Episode(index=3, start=pb.Pose2D(x=0.0, y=0.0, yaw=0.0), goal=pb.Pose2D(x=3.0, y=4.0, yaw=0.0),
                    geodesic_m=5.0, euclidean_m=5.0)
    vnm = LoadedVnm(build_model_seeded(NomadConfig.small(), 0), 0.125, tmp_path / "unused.pt")
    none = TargetSequence(np.zeros((0, 1, 1, 3), np.uint8), np.zeros((0, 3)), ok=False,
                          reason="no path in splat")
    path = tmp_path / "rollout.mcap"
    ep4 = pb.Episode(index=4, start=ep.start, goal=ep.goal, geodesic_m=5.0)
    with McapWriter(path) as w:
        r1, r2 = run_episodes(w, [ep, ep4], {3: none, 4: None}, vnm, None, None,  # type: ignore[arg-type]
                              RolloutConfig(), 0.5, "gsplatvnm")
    assert not r1.success and r1.steps == 0 and r1.final_distance_m == pytest.approx(5.0)
    assert r1.reason == "targets: no path in splat" and r2.reason == "targets: no target sequence"
    with McapReader(path) as r:
        outs = r.read_all("/rollout/outcome", pb.RolloutOutcome)
        assert "/rollout/steps" not in r.topics
    assert [(o.episode, o.success, o.spl, o.reason) for o in outs] == [
        (3, False, 0.0, "targets: no path in splat"), (4, False, 0.0, "targets: no target sequence")]


TINY_ORACLE = ["-p", "env=tiny", "-p", "method=oracle", "-p", "trials=5", "-p", "width=160",
               "-p", "height=90", "-p", "rollout.max_steps=300"]


# The shipped checkpoint reaches the goal region in most of these 5 held-out episodes (datasets/checkpoints/
# README.md); the others wander or stop early. The test asks for at least one success, with every check that a
# success must pass, and for honest bookkeeping of the rest, under both success rules.
def test_rollout_on_tiny_follows_ground_truth_targets_to_the_goal(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    assert main(["run", "rollout", *TINY_ORACLE, "--cache", str(cache)]) == 0
    man = _show("rollout", cache, TINY_ORACLE, capsys)
    with McapReader(Path(man["artefact"]), ROLLOUT_TOPICS) as r:
        outs = r.read_all("/rollout/outcome", pb.RolloutOutcome)
        steps = r.read_all("/rollout/steps", pb.RolloutStep)
        assert r.counts["/rollout/observation"] == len(steps) == sum(o.steps for o in outs)
        summary = r.first("/rollout/summary", pb.Scalars).values
        assert r.metadata()["gsplatvnm.rollout"]["success_rule"] == "reach"
    assert len(outs) == 5 and all(o.method == "oracle" and o.geodesic_m >= 2.0 for o in outs)
    wins = [o for o in outs if o.success]
    assert wins, "no episode reached the goal: " + "; ".join(f"{o.reason}, {o.min_distance_m:.2f} m" for o in outs)
    with McapReader(Path(_show("episodes", cache, TINY_ORACLE, capsys)["artefact"])) as r:
        goals = {e.index: e.goal for e in r.read_all("/episodes", pb.Episode)}
    for o in outs:  # where it ended: the final distance is measured there, after the last step's command
        g, last = goals[o.episode], [s for s in steps if s.episode == o.episode][-1]
        assert o.HasField("final_pose")
        assert math.hypot(o.final_pose.x - g.x, o.final_pose.y - g.y) == pytest.approx(o.final_distance_m)
        if o.success:  # it moved into the radius after its last logged step
            assert math.hypot(last.pose_gt.x - g.x, last.pose_gt.y - g.y) > 0.5
    for o in wins:  # the simulator ended the episode on entering the radius
        assert o.reason == "reached: within 0.5 m of the goal" and o.final_distance_m <= 0.5
        assert o.min_distance_m == pytest.approx(o.final_distance_m) and 0.0 < o.spl <= 1.0
        assert o.spl == pytest.approx(o.geodesic_m / max(o.geodesic_m, o.path_length_m))
    for o in outs:
        if not o.success:  # never inside the radius
            assert o.spl == 0.0 and o.min_distance_m > 0.5 and o.final_distance_m >= o.min_distance_m
    assert summary["success_rate"] == pytest.approx(len(wins) / 5) and summary["success_radius_m"] == 0.5
    # VF-SR: the oracle's last target view is at the goal, so every episode that reached it followed the views to
    # the end, by the move into the radius that no step records.
    assert main(["run", "evaluate", *TINY_ORACLE, "--cache", str(cache)]) == 0
    with McapReader(Path(_show("evaluate", cache, TINY_ORACLE, capsys)["artefact"])) as r:
        rows = {m.episode: m for m in r.read_all("/evaluate/rows", pb.EvaluationRow)}
    assert all(rows[o.episode].vf_success for o in wins)

    # success_rule=stop: the robot must also stop inside the radius; passing through it is not enough.
    stop = [*TINY_ORACLE, "-p", "trials=2", "-p", "rollout.success_rule=stop"]
    assert main(["run", "rollout", *stop, "--cache", str(cache)]) == 0
    with McapReader(Path(_show("rollout", cache, stop, capsys)["artefact"]), ROLLOUT_TOPICS) as r:
        outs = r.read_all("/rollout/outcome", pb.RolloutOutcome)
        steps = r.read_all("/rollout/steps", pb.RolloutStep)
    assert len(outs) == 2
    for o in outs:
        last = [s for s in steps if s.episode == o.episode][-1]
        assert o.success == (o.final_distance_m <= 0.5) and o.min_distance_m <= o.final_distance_m + 1e-9
        assert o.reason.startswith("navigator") == last.reached and not o.reason.startswith("reached")
        assert o.steps == 300 or last.reached


def test_rollout_lanes_batch_episodes_without_coupling_them(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Three episodes sampled in one network batch (lanes=3) and episode 0 alone in the same 3-lane batch shape
    (padded): episode 0's trajectory must be the same, so the other lanes do not leak into it."""
    cache = tmp_path / "c"
    base = [*TINY_ORACLE, "-p", "rollout.max_steps=30", "-p", "rollout.lanes=3"]

    def run(trials: int) -> tuple[list[pb.RolloutStep], list[pb.RolloutOutcome]]:
        args = [*base, "-p", f"trials={trials}"]
        assert main(["run", "rollout", *args, "--cache", str(cache)]) == 0
        with McapReader(Path(_show("rollout", cache, args, capsys)["artefact"]), ROLLOUT_TOPICS) as r:
            return r.read_all("/rollout/steps", pb.RolloutStep), read_outcomes(r)

    steps3, outs3 = run(3)
    steps1, outs1 = run(1)
    assert [o.episode for o in outs3] == [0, 1, 2] and [o.episode for o in outs1] == [0]
    # written in episode order, each episode's steps contiguous, as a one-lane run writes them
    assert [s.episode for s in steps3] == sorted(s.episode for s in steps3)
    ep0 = [s for s in steps3 if s.episode == 0]
    assert len(ep0) == len(steps1) == outs1[0].steps > 0
    for a, b in zip(ep0, steps1, strict=True):
        assert (a.pose_gt.x, a.pose_gt.y, a.pose_gt.yaw) == (b.pose_gt.x, b.pose_gt.y, b.pose_gt.yaw)
        assert list(a.waypoints) == list(b.waypoints) and a.closest_node == b.closest_node
    assert outs3[0] == outs1[0]
    # the other episodes moved too (they were not idle padding)
    assert all(o.steps > 0 for o in outs3)


def test_rollout_truth_localization_puts_the_closest_node_at_the_true_nearest_target(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The diagnostic `localization=truth`: every step's closest node is the target nearest the robot's true
    position (plan poses, then the goal) and the subgoal the next one."""
    from pipeline.artefacts.targets import read_targets

    cache = tmp_path / "c"
    args = [*TINY_ORACLE, "-p", "trials=2", "-p", "rollout.max_steps=25", "-p", "rollout.localization=truth"]
    assert main(["run", "rollout", *args, "--cache", str(cache)]) == 0
    with McapReader(Path(_show("rollout", cache, args, capsys)["artefact"]), ROLLOUT_TOPICS) as r:
        steps = r.read_all("/rollout/steps", pb.RolloutStep)
        outs = read_outcomes(r)
    with McapReader(Path(_show("targets", cache, args, capsys)["artefact"])) as r:
        targets = read_targets(r)
    with McapReader(Path(_show("episodes", cache, args, capsys)["artefact"])) as r:
        goals = {e.index: (e.goal.x, e.goal.y) for e in r.read_all("/episodes", pb.Episode)}
    assert len(outs) == 2 and steps
    for s in steps:
        if not s.distances:  # the in-place turn towards the first target (rollout.align_start_deg)
            assert s.v == 0.0
            continue
        nodes = np.concatenate([targets[s.episode].poses[:, :2], [goals[s.episode]]])
        near = int(np.argmin(np.linalg.norm(nodes - [s.pose_gt.x, s.pose_gt.y], axis=1)))
        assert s.closest_node == near and s.subgoal == min(near + 1, len(nodes) - 1)


def test_rollout_turns_in_place_to_face_the_first_target_before_navigating(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """rollout.align_start_deg: a start facing more than that far away from the first target turns in place (no
    network tick, v = 0, at the top turn rate) until it faces it; the navigation loop then starts from there."""
    from pipeline.artefacts.targets import read_targets
    from pipeline.sim.robot import RobotConfig

    cache = tmp_path / "c"
    args = [*TINY_ORACLE, "-p", "rollout.max_steps=12", "-p", "rollout.align_start_deg=30"]
    assert main(["run", "rollout", *args, "--cache", str(cache)]) == 0
    with McapReader(Path(_show("rollout", cache, args, capsys)["artefact"]), ROLLOUT_TOPICS) as r:
        steps = r.read_all("/rollout/steps", pb.RolloutStep)
    with McapReader(Path(_show("targets", cache, args, capsys)["artefact"])) as r:
        targets = read_targets(r)
    with McapReader(Path(_show("episodes", cache, args, capsys)["artefact"])) as r:
        eps = {e.index: e for e in r.read_all("/episodes", pb.Episode)}
    per_tick = RobotConfig().w_max * 0.5
    turned = 0
    for i, ep in eps.items():
        ss = [s for s in steps if s.episode == i]
        first = targets[i].poses[0]
        bearing = math.atan2(first[1] - ep.start.y, first[0] - ep.start.x)
        turn = math.remainder(bearing - ep.start.yaw, 2 * math.pi)
        n = math.ceil(abs(turn) / per_tick - 1e-9) if abs(math.degrees(turn)) > 30 else 0
        for s in ss[:n]:  # the in-place turn: no waypoints, no distances, the robot stays where it started
            assert s.v == 0.0 and not s.distances and abs(s.w) <= per_tick / 0.5 + 1e-9
            assert (s.pose_gt.x, s.pose_gt.y) == pytest.approx((ep.start.x, ep.start.y))
        if 0 < n < len(ss):  # then it faces the first target and the navigator runs
            assert math.remainder(ss[n].pose_gt.yaw - bearing, 2 * math.pi) == pytest.approx(0, abs=1e-6)
            assert len(ss[n].distances) > 0
        turned += n > 0
    assert turned >= 1, "some start faces away from its first target"
    # the turn's ticks count towards max_steps: a turn that ends on the last allowed tick ends the episode
    short = [*TINY_ORACLE, "-p", "rollout.max_steps=3", "-p", "rollout.align_start_deg=30"]
    assert main(["run", "rollout", *short, "--cache", str(cache)]) == 0
    with McapReader(Path(_show("rollout", cache, short, capsys)["artefact"]), ROLLOUT_TOPICS) as r:
        outs = read_outcomes(r)
        steps = r.read_all("/rollout/steps", pb.RolloutStep)
    assert all(o.steps <= 3 for o in outs) and len(steps) == sum(o.steps for o in outs)


def test_start_turn_faces_the_first_target_far_enough_ahead() -> None:
    """rollout.align_ahead_m: the first target lies beside the start and the path bends away behind it; facing it
    turns 90 deg left, facing the first target 1 m out turns right. With none that far, the last target."""
    poses = np.array([[0.0, 0.5, 0.0], [0.5, 0.5, 0.0], [1.0, 0.0, 0.0], [1.5, -0.5, 0.0]])
    tg = {0: TargetSequence(images=np.zeros((4, 2, 2, 3), np.uint8), poses=poses, ok=True, reason="")}
    eps, start = [SimpleNamespace(index=0)], {0: (0.0, 0.0, 0.0)}
    assert start_turns(eps, tg, start, 30.0)[0] == pytest.approx(np.pi / 2)
    assert start_turns(eps, tg, start, 30.0, ahead_m=1.0) == {}  # (1, 0) lies straight ahead: no turn
    assert start_turns(eps, tg, start, 10.0, ahead_m=1.2)[0] == pytest.approx(np.arctan2(-0.5, 1.5))
    assert start_turns(eps, tg, start, 10.0, ahead_m=9.0)[0] == pytest.approx(np.arctan2(-0.5, 1.5))  # last one
