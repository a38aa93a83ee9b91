"""trackdata (tracking drives, DART / DAgger), vnm data=track with DAgger rounds, and the tracking benchmark."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.artefacts.trackdata import TOPICS as TRACKDATA_TOPICS
from pipeline.artefacts.trackdata import read_tracks
from pipeline.artefacts.tracking import TOPICS as TRACKING_TOPICS
from pipeline.artefacts.vnm import TOPICS as VNM_TOPICS
from pipeline.cli import main
from pipeline.core.graph import resolve, topo_order
from pipeline.core.stage import load_stages
from pipeline.errors import ConfigError
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb
from pipeline.stages.tracking import (
    TrackingConfig,
    blocked_steps,
    distance_to_polyline,
    end_class,
    start_turn_deg,
    stop_steps,
)
from tests.conftest import load_tool, show_manifest

TRACK = ["-p", "vnm.checkpoint=none", "-p", "vnm.data=track", "-p", "vnm.num_scenes=1", "-p", "vnm.traj_len=24",
         "-p", "vnm.data_width=48", "-p", "vnm.data_height=27", "-p", "vnm.train.steps=3",
         "-p", "vnm.train.batch_size=4"]
DAGGER = ["-p", "vnm.rounds=1", "-p", "vnm.dagger_scenes=1", "-p", "vnm.dagger_frames=16", "-p", "vnm.dagger_steps=2"]


def test_dagger_rounds_resolve_to_the_previous_rounds_models() -> None:
    load_stages()
    params = {"vnm.checkpoint": "none", "vnm.data": "track", "vnm.num_scenes": "2", "vnm.rounds": "2",
              "vnm.dagger_scenes": "1", "env": "small", "seed": "9"}
    root = resolve("vnm", params)
    nodes = topo_order(root)
    assert sorted(n.config.rounds for n in nodes if n.name == "vnm") == [0, 1, 2]
    data = [n for n in nodes if n.name == "trackdata"]
    assert {n.config.env for n in data} == {"train-0", "train-1"}, "only training scenes feed the VNM"
    policy = sorted((n.config.seed, n.inputs["vnm"].config.rounds) for n in data if n.config.driver == "policy")
    assert policy == [(1000, 0), (2000, 1)], "round r drives with the round r-1 model"
    assert root.config.seed == 9 and all(n.inputs["vnm"].config.seed == 9 for n in data
                                         if n.config.driver == "policy"), "a scene's seed leaked into the model"
    assert root.inputs["previous"].config.rounds == 1


def test_dagger_on_top_of_a_checkpoint_takes_it_as_round_zero() -> None:
    """With vnm.init, round 0 is the init checkpoint itself (loaded, not trained), both as the previous model and
    as the driver of the DAgger drives."""
    load_stages()
    params = {"vnm.checkpoint": "none", "vnm.init": "datasets/checkpoints/nomad.pt", "vnm.data": "track",
              "vnm.num_scenes": "2", "vnm.rounds": "1", "vnm.dagger_scenes": "1", "vnm.track_off_path": "rejoin",
              "vnm.track_label_min_speed": "0.08"}
    root = resolve("vnm", params)
    prev = root.inputs["previous"]
    assert prev.config.rounds == 0 and not prev.config.trains and prev.inputs == {}
    assert prev.config.checkpoint == "datasets/checkpoints/nomad.pt"
    drivers = [n.inputs["vnm"] for n in topo_order(root) if n.name == "trackdata" and n.config.driver == "policy"]
    assert drivers == [prev], "the DAgger drives are driven by the same round-0 model"
    assert all(n.config.tracks.off_path == "rejoin" and n.config.tracks.label_min_speed == 0.08
               for n in topo_order(root) if n.name == "trackdata"), "expert and DAgger drives share the labels"


def test_dagger_drives_in_the_corridor_family_when_asked() -> None:
    """vnm.dagger_corridor_scenes puts the previous model's drives in train-corridor-<k> (where it overshoots
    doors), beside or instead of train-<k>; a round with no DAgger scene at all is refused."""
    load_stages()
    params = {"vnm.checkpoint": "none", "vnm.init": "datasets/checkpoints/nomad.pt", "vnm.data": "track",
              "vnm.action_range": "kinematic", "vnm.num_scenes": "2", "vnm.rounds": "1", "vnm.dagger_scenes": "0",
              "vnm.dagger_corridor_scenes": "3"}
    root = resolve("vnm", params)
    policy = sorted((n.config.env, n.config.seed) for n in topo_order(root)
                    if n.name == "trackdata" and n.config.driver == "policy")
    assert policy == [("train-corridor-0", 1000), ("train-corridor-1", 1001), ("train-corridor-2", 1002)]
    expert = {n.config.env for n in topo_order(root) if n.name == "trackdata" and n.config.driver == "expert"}
    assert expert == {"train-0", "train-1"}, "DAgger scenes add no expert drives"
    assert {"dagger1-corridor0", "dagger1-corridor2"} <= set(root.inputs)
    with pytest.raises(ConfigError, match="vnm.dagger_scenes"):
        resolve("vnm", {**params, "vnm.dagger_corridor_scenes": "0"})


def test_dagger_states_can_be_labelled_back_to_the_path_apart_from_the_expert_drives() -> None:
    """vnm.dagger_off_path labels the DAgger states only; empty, they follow vnm.track_off_path."""
    load_stages()
    params = {"vnm.checkpoint": "none", "vnm.init": "datasets/checkpoints/nomad.pt", "vnm.data": "track",
              "vnm.num_scenes": "2", "vnm.rounds": "1", "vnm.dagger_scenes": "0", "vnm.dagger_corridor_scenes": "2"}

    def labels(extra: dict[str, str]) -> set[tuple[str, str]]:
        return {(n.config.driver, n.config.tracks.off_path) for n in topo_order(resolve("vnm", {**params, **extra}))
                if n.name == "trackdata"}

    assert labels({"vnm.dagger_off_path": "rejoin"}) == {("expert", "goal"), ("policy", "rejoin")}
    assert labels({"vnm.track_off_path": "rejoin"}) == {("expert", "rejoin"), ("policy", "rejoin")}
    assert labels({}) == {("expert", "goal"), ("policy", "goal")}
    with pytest.raises(ConfigError, match="dagger_off_path"):
        resolve("vnm", {**params, "vnm.dagger_off_path": "home"})


def test_the_expert_s_drives_are_keyed_without_the_model_s_code() -> None:
    """Changing NoMaD must not invalidate the expert's drives (every recipe's training data); DAgger's drives,
    which the model drives, cover its code."""
    from pipeline.core.hashing import code_closure
    from pipeline.stages.trackdata import TrackDataConfig

    spec = load_stages()["trackdata"]
    expert = code_closure(spec.code_modules(TrackDataConfig()))
    policy = code_closure(spec.code_modules(TrackDataConfig(driver="policy")))
    assert not [m for m in expert if m.startswith("pipeline.vnm")], expert
    assert {"pipeline.artefacts.vnm", "pipeline.vnm.driver", "pipeline.vnm.model",
            "pipeline.vnm.navigate"} <= set(policy)


def test_trackdata_refuses_non_training_scenes(cache_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "trackdata", "-p", "env=val-0", "--cache", str(cache_dir)]) == 2
    assert "trackdata.env" in capsys.readouterr().err
    assert main(["run", "vnm", *TRACK, "-p", "vnm.rounds=1", "-p", "vnm.data=goals",
                 "--cache", str(cache_dir)]) == 2
    assert "vnm.rounds" in capsys.readouterr().err


def test_vnm_trains_on_tracking_drives_with_a_dagger_round(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    assert main(["run", "vnm", *TRACK, *DAGGER, "--cache", str(cache)]) == 0
    man = show_manifest("vnm", cache, [*TRACK, *DAGGER], capsys)
    with McapReader(Path(man["artefact"]), VNM_TOPICS) as r:
        prov = json.loads(r.metadata()["gsplatvnm.vnm"]["provenance"])
        curve = r.read_all("/vnm/train", pb.Scalars)
    assert prov["data"] == "track" and prov["dagger_rounds"] == 1 and prov["train_scenes"] == ["train-0"]
    assert len(curve) == 2 and all(np.isfinite(c.values["loss"]) for c in curve)
    for driver, frames in (("expert", 24), ("policy", 16)):
        extra = [*TRACK, *DAGGER, "-p", "env=train-0", "-p", f"trackdata.driver={driver}",
                 "-p", f"trackdata.tracks.num_frames={frames}", "-p", "trackdata.width=48", "-p", "trackdata.height=27",
                 "-p", f"trackdata.seed={0 if driver == 'expert' else 1000}", "-p", "vnm.rounds=0"]
        man = show_manifest("trackdata", cache, extra, capsys)
        with McapReader(Path(man["artefact"]), TRACKDATA_TOPICS) as r:
            a = read_tracks(r)
            summary = r.first("/trackdata/summary", pb.Scalars).values
        n = len(a.frames)
        assert 1 <= n <= frames and summary["frames"] == n
        assert a.frames.shape[1:] == (27, 48, 3) and a.actions.shape == (n, 8, 2)
        assert a.target_steps.shape[0] == n == a.target_passed.shape[0]
        assert a.target_images.shape[0] == len(a.target_poses) == len(a.target_episode)
        assert set(np.unique(a.episode)) == set(np.unique(a.target_episode))


def test_tracking_benchmark_reports_sr_ends_and_node_accuracy(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    args = ["-p", "tracking.scenes=1", "-p", "trials=2", "-p", "tracking.max_steps=6", "-p", "width=64",
            "-p", "height=36"]
    assert main(["run", "tracking", *args, "--cache", str(cache)]) == 0
    man = show_manifest("tracking", cache, args, capsys)
    with McapReader(Path(man["artefact"]), TRACKING_TOPICS) as r:
        s = r.first("/tracking/summary", pb.Scalars).values
        eps = r.read_all("/tracking/episodes", pb.Scalars)
        report = r.sidecar("report.md").read_text()
        rows = list(csv.DictReader(r.sidecar("episodes.csv").open()))
        envs = json.loads(r.metadata()["gsplatvnm.tracking"]["envs"])
    assert s["episodes"] == 2 == len(eps) == len(rows) and envs == ["val-0", "val-0"]
    assert s["reached"] + s["stopped_early"] + s["max_steps"] + s["no_targets"] == 2
    assert 0.0 <= s["sr_low"] <= s["sr"] <= s["sr_high"] <= 1.0
    assert 0.0 <= s["node_within_one"] <= 1.0 and s["median_path_distance_m"] >= 0.0
    assert "| val-0 | 2 |" in report and "| all | 2 |" in report and "blocked steps" in report
    assert 0.0 <= s["blocked_share"] <= 1.0 and s["facing_away"] <= 2
    assert all(0.0 <= float(row["start_turn_deg"]) <= 180.0 and int(row["blocked_steps"]) <= 6 for row in rows)
    assert all(0 <= int(row["stop_steps"]) <= 6 for row in rows) and 0.0 <= s["stop_share"] <= 1.0
    assert "mid-path stops" in report
    assert {row["end"] for row in rows} <= {"reached", "stopped early", "max_steps", "no targets"}
    # tools/action_error.py labels the visited states of those rollouts with the expert
    capsys.readouterr()
    assert load_tool("action_error").main([man["artefact"], "--stride", "1"]) == 0
    table = capsys.readouterr().out
    n_all = int(next(line for line in table.splitlines() if line.startswith("| all |")).split("|")[2])
    assert 1 <= n_all <= 2 * 6


def test_tracking_diagnostics() -> None:
    poly = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    d = distance_to_polyline(np.array([[1.0, 0.5], [3.0, 1.0], [-1.0, 0.0], [2.0, 3.0]]), poly)
    assert d == pytest.approx([0.5, 1.0, 1.0, 1.0])
    assert end_class(True, "reached: within 0.5 m of the goal") == "reached"
    assert end_class(False, "navigator stopped 1.20 m from the goal (radius 0.5 m)") == "stopped early"
    assert end_class(False, "max_steps (500) without reaching") == "max_steps"
    assert end_class(False, "targets: goal unreachable") == "no targets"


def test_vnm_training_pauses_and_resumes_across_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A training longer than a session: a budget pauses it (nothing cached), the next run resumes it and
    ends with the weights of an uninterrupted run."""
    from pipeline.vnm.model import load_checkpoint

    steps = ["-p", "vnm.train.steps=4"]
    whole = tmp_path / "whole"
    assert main(["run", "vnm", *TRACK, *steps, "--cache", str(whole)]) == 0
    ref = show_manifest("vnm", whole, [*TRACK, *steps], capsys)
    state = tmp_path / "state"
    paused = [*TRACK, *steps, "-p", f"vnm.resume_dir={state}", "-p", "vnm.time_budget_s=1e-9"]
    cache = tmp_path / "c"
    assert main(["run", "vnm", *paused, "--cache", str(cache)]) == 1
    assert "paused at step 1 of 4" in capsys.readouterr().err
    assert len(list(state.glob("vnm-*.pt"))) == 1
    assert main(["run", "vnm", *TRACK, *steps, "-p", f"vnm.resume_dir={state}", "--cache", str(cache)]) == 0
    assert "resuming from" in capsys.readouterr().err
    man = show_manifest("vnm", cache, [*TRACK, *steps, "-p", f"vnm.resume_dir={state}"], capsys)
    with McapReader(Path(ref["artefact"]), VNM_TOPICS) as r, McapReader(Path(man["artefact"]), VNM_TOPICS) as q:
        a, b = load_checkpoint(r.sidecar("nomad.pt")).state_dict(), load_checkpoint(q.sidecar("nomad.pt")).state_dict()
        assert [m.values["loss"] for m in r.read_all("/vnm/train", pb.Scalars)] == \
            [m.values["loss"] for m in q.read_all("/vnm/train", pb.Scalars)]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_blocked_steps_and_start_turn() -> None:
    # three steps of 0.1 m/s for 0.5 s: the first moves 0.05 m, the second is blocked, the third is a turn in place
    pos = np.array([[0.0, 0.0], [0.05, 0.0], [0.052, 0.0], [0.052, 0.0]])
    assert blocked_steps(pos, np.array([0.1, 0.1, 0.0, 0.1]), 0.5) == 1
    assert blocked_steps(pos[:1], np.array([0.1]), 0.5) == 0
    path = np.array([[0.3, 0.0], [1.5, 0.0], [1.5, 2.0]])
    assert start_turn_deg((0.0, 0.0, 0.0), path) == pytest.approx(0.0)  # the first point 1 m away is (1.5, 0)
    assert start_turn_deg((0.0, 0.0, np.pi), path) == pytest.approx(180.0)
    assert start_turn_deg((1.5, -0.5, 0.0), path[1:]) == pytest.approx(90.0)  # (1.5, 2) is the first 1 m away
    assert start_turn_deg((1.5, -0.5, -np.pi / 2), path[1:]) == pytest.approx(180.0)


def test_stop_steps_count_stop_outputs_short_of_the_goal() -> None:
    """A step counts when every selected waypoint lies within 5 cm and its subgoal is not the goal; a stop at
    the goal, a moving output and a turn-in-place step (no waypoints) do not."""
    k = np.arange(1, 9, dtype=np.float64)[:, None]
    still = np.zeros((8, 2)) + 0.01
    moving = np.hstack([0.1 * k, 0.0 * k])

    def step(wp: np.ndarray | None, subgoal: int) -> pb.RolloutStep:
        return pb.RolloutStep(subgoal=subgoal, waypoints=[] if wp is None else wp.reshape(-1).tolist())

    steps = [step(None, 0), step(still, 1), step(moving, 2), step(still, 3), step(still, 4)]
    assert stop_steps(steps, last_node=4) == 2
    assert stop_steps(steps, last_node=4, radius=0.01) == 0
    assert stop_steps(steps, last_node=9) == 3


def test_every_shipped_recipe_resolves_and_the_shipped_one_names_its_label_fixes() -> None:
    """The recipes under datasets/checkpoints/ are configs users run with --config: each must resolve (a renamed
    field or a missing init file fails here), and the shipped checkpoint's recipe fine-tunes the kept 15,000-step
    checkpoint with arc labels and masked stop labels on every expert drive."""
    from pipeline.config import load_config_file
    from pipeline.stages.vnm import REPO_ROOT

    load_stages()
    recipes = sorted((REPO_ROOT / "datasets" / "checkpoints").glob("recipe-*.toml"))
    assert len(recipes) >= 2
    for path in recipes:
        params = {k: str(v) for k, v in load_config_file(path).items()}
        root = resolve("vnm", params)
        assert root.config.trains, f"{path.name}: a recipe trains"
    shipped = resolve("vnm", {k: str(v) for k, v in load_config_file(
        REPO_ROOT / "datasets" / "checkpoints" / "recipe-arc-mask-ft.toml").items()})
    assert shipped.config.init == "datasets/checkpoints/nomad-kinematic-15k.pt"
    assert shipped.config.train.stuck_stop_m == 0.05
    drives = [n for n in topo_order(shipped) if n.name == "trackdata"]
    assert len(drives) == 96 and all(n.config.tracks.label_min_speed == 0.08 for n in drives)


def test_tracking_family_names_the_validation_scenes() -> None:
    assert TrackingConfig(scenes=2).env_names() == ["val-0", "val-1"]
    assert TrackingConfig(scenes=2, first_scene=3, family="val-wide").env_names() == ["val-wide-3", "val-wide-4"]
    assert TrackingConfig(family="val-wide", envs=("small",)).env_names() == ["small"]
    for bad in ("train", "train-wide", "val-", "val-wide-2"):
        with pytest.raises(ConfigError, match="tracking.family"):
            TrackingConfig(family=bad)


def test_variant_scenes_add_expert_drives_in_their_train_family_only() -> None:
    load_stages()
    root = resolve("vnm", {"vnm.checkpoint": "none", "vnm.data": "track", "vnm.num_scenes": "2",
                           "vnm.wide_scenes": "3", "vnm.corridor_scenes": "1", "vnm.track_label_min_speed": "0.08"})
    envs = sorted(n.config.env for n in topo_order(root) if n.name == "trackdata")
    assert envs == ["train-0", "train-1", "train-corridor-0", "train-wide-0", "train-wide-1", "train-wide-2"]
    assert all(n.config.driver == "expert" and n.config.tracks.label_min_speed == 0.08
               for n in topo_order(root) if n.name == "trackdata")
    with pytest.raises(ConfigError, match="vnm.wide_scenes"):
        resolve("vnm", {"vnm.checkpoint": "none", "vnm.data": "goals", "vnm.wide_scenes": "1"})
    with pytest.raises(ConfigError, match="vnm.corridor_scenes"):
        resolve("vnm", {"vnm.checkpoint": "none", "vnm.data": "goals", "vnm.corridor_scenes": "1"})
