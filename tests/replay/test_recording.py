"""pipeline replay: what a person reads in the recording.

A real scene artefact (the scene stage on the tiny env) with episodes, targets and a rollout written as those stages
write them; each recording is built by ``pipeline replay`` and read back with ``rerun rrd print -vvv``: entity paths,
the timelines of each entity, and the blueprint's views.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapWriter, timestamp
from pipeline.io.schemas import pb
from pipeline.replay import rerun_exe

EPISODES = {0: 12, 1: 7}  # episode -> steps
GOALS = {0: (3.0, 3.0), 1: (1.0, 3.0)}


@dataclass
class Printed:
    """A recording as ``rerun rrd print -vvv`` shows it."""

    timelines: dict[str, set[str]] = field(default_factory=dict)  # recording entity -> its timelines
    views: list[str] = field(default_factory=list)  # the blueprint's bracketed cell values (view kinds, names, ...)


def _print(rrd: Path) -> Printed:
    out = subprocess.run([rerun_exe(), "rrd", "print", "-vvv", str(rrd)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = Printed()
    chunks: list[tuple[str, list[str]]] = []
    for line in out.stdout.splitlines():
        if line.startswith("Chunk("):
            m = re.search(r" - (/\S*) - ", line)
            chunks.append((m.group(1) if m else "", []))
        elif chunks:
            chunks[-1][1].append(line)
    for entity, lines in chunks:
        index = {name for line in lines for name in re.findall(r"index_name: (\w+)", line)}
        if "blueprint" in index:  # the blueprint's own timeline
            cells = [c.strip(" │") for line in lines if line.startswith("│ │ row_") for c in line.split("┆")]
            got.views += [c[1:-1] for c in cells if c.startswith("[") and c.endswith("]")]
        else:
            got.timelines.setdefault(entity, set()).update(index - {"log_time"})
    return got


def _jpeg(rng: np.random.Generator) -> bytes:
    return fx.encode_jpeg(rng.integers(0, 255, (18, 32, 3)).astype(np.uint8), 90)


def _write_inputs(d: Path) -> tuple[Path, Path, Path]:
    """episodes, targets and rollout MCAPs of two episodes in the tiny room (topics and frames as the stages'):
    the rollout's log time starts each episode at a new 1000 s block, as rollout writes it."""
    rng = np.random.default_rng(0)
    with McapWriter(d / "episodes.mcap", {"stage": "episodes"}) as w:
        for i, (gx, gy) in GOALS.items():
            t = i * 1_000_000_000
            w.write("/episodes", pb.Episode(timestamp=timestamp(t), index=i, start=pb.Pose2D(x=1.0, y=1.0 + i),
                                            goal=pb.Pose2D(x=gx, y=gy, yaw=1.0), geodesic_m=2.5), t)
            for role in ("start", "goal"):
                w.write(f"/episodes/{role}_image", fx.compressed_image(_jpeg(rng), "jpeg", t, f"episode/{i}"), t)
    with McapWriter(d / "targets.mcap", {"stage": "targets"}) as w:
        for i, (gx, gy) in GOALS.items():
            t = i * 1_000_000_000
            plan = pb.Plan(timestamp=timestamp(t), episode=i, ok=True, method="oracle",
                           poses=[pb.Pose2D(x=1.0 + k * (gx - 1.0) / 4, y=1.0 + i + k * (gy - 1.0 - i) / 4)
                                  for k in range(5)])
            w.write("/targets/plan", plan, t)
            w.write("/targets/plan_world", plan, t)
            for k in range(5):
                w.write("/targets/images", fx.compressed_image(_jpeg(rng), "jpeg", t + k, f"episode/{i}/{k}"), t + k)
    with McapWriter(d / "rollout.mcap", {"stage": "rollout"}) as w:
        for i, n in EPISODES.items():
            for k in range(n):
                t = int((i * 1000 + 0.5 * k) * 1e9)
                w.write("/rollout/steps", pb.RolloutStep(
                    timestamp=timestamp(t), episode=i, step=k, pose_gt=pb.Pose2D(x=1.0 + 0.15 * k, y=1.0 + i),
                    v=0.2, w=0.1 * i, waypoints=[0.1, 0.0, 0.2, 0.0], distances=[float(n - k), float(n)],
                    subgoal=min(k // 3, 4)), t)
                w.write("/rollout/observation", fx.compressed_image(_jpeg(rng), "jpeg", t, f"episode/{i}"), t)
                w.write("/rollout/subgoal", fx.compressed_image(_jpeg(rng), "jpeg", t, f"episode/{i}/subgoal"), t)
            t = int(i * 1000 * 1e9)
            w.write("/rollout/outcome", pb.RolloutOutcome(
                timestamp=timestamp(t), episode=i, method="oracle", success=i == 0, steps=n, path_length_m=0.15 * n,
                geodesic_m=2.5, final_distance_m=0.3 + i, spl=0.8 if i == 0 else 0.0, reason="test",
                sim_time_s=0.5 * n), t)
        w.write("/rollout/summary", pb.Scalars(timestamp=timestamp(0), values={"success_rate": 0.5, "spl": 0.4}), 0)
        w.add_metadata("gsplatvnm.rollout", {"success_radius_m": 0.5})
    return d / "episodes.mcap", d / "targets.mcap", d / "rollout.mcap"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The tiny env's scene artefact (made by the scene stage) and the other inputs, each in its own folder."""
    d = tmp_path_factory.mktemp("replay")
    cache = d / "cache"
    assert main(["run", "scene", "-p", "env=tiny", "--cache", str(cache)]) == 0
    episodes, targets, rollout = _write_inputs(d)
    scene = next(cache.glob("objects/*/*/scene.mcap"))
    return {"scene": scene, "episodes": episodes, "targets": targets, "rollout": rollout}


def _replay(rrd: Path, *mcaps: Path) -> int:
    return main(["replay", *map(str, mcaps), "--save", str(rrd)])


def test_rollout_recording_has_scene_episodes_timelines_and_blueprint(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rrd = tmp_path / "rollout.rrd"
    assert _replay(rrd, inputs["scene"], inputs["episodes"], inputs["targets"], inputs["rollout"]) == 0
    assert "warning" not in capsys.readouterr().err
    got = _print(rrd)
    # The scene under the paths: the scene's mesh (the ceiling cut off) and its occupancy map in 2D.
    assert "/world/scene/mesh.ply" in got.timelines and "/maps/scene/scene/occupancy" in got.timelines
    assert "/world/scene/floor_plan" not in got.timelines, "the mesh's floor is the floor plan"
    for i in EPISODES:
        root = f"/world/episode/{i}"
        for entity in (f"{root}/start", f"{root}/goal", f"{root}/targets/plan_world", f"{root}/rollout/trajectory",
                       f"{root}/rollout/robot", f"{root}/rollout/waypoints", f"{root}/rollout/success_radius"):
            assert entity in got.timelines, f"{entity} missing"
        assert f"{root}/targets/plan" not in got.timelines, "the plan in the method's frame duplicates plan_world"
        for entity in (f"{root}/start", f"{root}/goal", f"{root}/targets/plan_world", f"{root}/rollout/trajectory"):
            assert {"episode", "step", "sim_time"} <= got.timelines[entity], (entity, got.timelines[entity])
        assert "episode" not in got.timelines[f"{root}/rollout/robot"], "step by step: not one episode's summary"
        for unit, key in (("m", "goal_distance_m"), ("count", "predicted_distance"), ("mps", "v"), ("radps", "w")):
            entity = f"/metrics/per_step/{unit}/rollout/{key}/{i}"
            assert entity in got.timelines and "step" in got.timelines[entity], entity
    # Per-episode metrics split by unit, on the episode timeline.
    for unit, key in (("m", "path_length_m"), ("m", "final_distance_m"), ("ratio", "spl"), ("ratio", "success"),
                      ("count", "steps")):
        assert got.timelines.get(f"/metrics/per_episode/{unit}/rollout/{key}") == {"episode"}, key
    assert "/images/rollout/observation" in got.timelines and "/images/rollout/subgoal" in got.timelines
    assert "episode" in got.timelines["/images/rollout/observation"]
    assert "/log/rollout/outcome" in got.timelines and "/log/rollout/summary" in got.timelines
    # The blueprint: 3D, the observation beside its subgoal, one plot per unit, the text log; opens on `episode`.
    for view in ("3D", "TextLog", "scene, plans and paths", "observation (rollout)", "subgoal (rollout)",
                 "distances (m)", "ratios (SR, SPL, ...)", "counts and steps", "per episode", "per step", "episode"):
        assert view in got.views, f"{view} not in the blueprint"
    assert got.views.count("2D") >= 2 and got.views.count("TimeSeries") >= 6


def test_missing_or_damaged_sidecar_warns_and_the_recording_goes_on(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    art = tmp_path / "scene"  # the artefact out of the cache (no manifest: the cache's integrity check is not ours)
    shutil.copytree(inputs["scene"].parent, art, ignore=shutil.ignore_patterns("manifest.json"))
    (art / "scene" / "texture.png").write_bytes(b"not the texture")
    rrd = tmp_path / "damaged.rrd"
    assert _replay(rrd, art / "scene.mcap", inputs["rollout"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and "texture.png" in err[0] and "sha256" in err[0], err
    got = _print(rrd)
    assert "/world/scene/mesh.ply" in got.timelines, "the mesh is drawn without its texture"
    assert "/log/warnings" in got.timelines

    (art / "scene" / "mesh.ply").unlink()
    assert _replay(rrd, art / "scene.mcap", inputs["rollout"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and "mesh.ply" in err[0] and "missing" in err[0] and "goes on without it" in err[0], err
    got = _print(rrd)
    assert "/world/scene/mesh.ply" not in got.timelines
    assert "/world/scene/floor_plan" in got.timelines, "the occupancy grid is drawn on the floor instead"
    assert "/world/episode/1/rollout/trajectory" in got.timelines


def test_no_scene_among_the_files_is_one_warning(inputs: dict[str, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    rrd = tmp_path / "alone.rrd"
    assert _replay(rrd, inputs["rollout"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and "no scene" in err[0], err
    got = _print(rrd)
    assert "/world/episode/0/rollout/trajectory" in got.timelines
    assert not any(e.startswith("/world/scene") for e in got.timelines)


def test_sweep_recording_draws_the_floor_plan_and_one_subtree_per_episode(inputs: dict[str, Path],
                                                                          tmp_path: Path) -> None:
    """As the sweep builds its report's recording: the scene without its mesh (the floor plan instead), and the
    rollouts of two methods, each in its colour, under the same episodes."""
    from pipeline.replay import build_recording

    rrd = tmp_path / "sweep.rrd"
    build_recording([("tiny", inputs["scene"]), ("tiny-oracle", inputs["rollout"]), ("tiny-itg", inputs["rollout"])],
                    rrd, exclude_topics=("/rollout/observation", "/rollout/subgoal"), exclude_sidecars=("mesh.ply",))
    got = _print(rrd)
    assert "/world/tiny/mesh.ply" not in got.timelines and "/world/tiny/floor_plan" in got.timelines
    assert "/maps/tiny/scene/occupancy" in got.timelines
    for method in ("tiny-oracle", "tiny-itg"):
        for i in EPISODES:
            assert f"/world/episode/{i}/{method}/trajectory" in got.timelines
    assert not any(e.startswith("/images/") for e in got.timelines)
