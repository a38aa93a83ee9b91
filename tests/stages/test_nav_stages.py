"""localize, plan and targets on the tiny env with a trained splat."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from pipeline.artefacts.targets import read_targets
from pipeline.cli import main
from pipeline.geometry import matrix_to_pose2d
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb
from pipeline.stages.plan import PlanConfig
from tests.conftest import clearance_excess_along, load_tool, show_manifest

P = ["-p", "env=tiny", "-p", "db_size=40", "-p", "explore.frontier.initial_spin=false", "-p", "explore.depth=true",
     "-p", "splat.train.iterations=600", "-p", "splat.train.cap_max=6000", "-p", "trials=2",
     "-p", "episodes.min_geodesic=1.5", "-p", "localize.search.n_trials=48",
     # one SfM thread: with more, feature extraction and matching are not always repeatable (sfm config), and a
     # different tiny map can move the pose estimates enough that A* finds no path in the splat
     "-p", "sfm.colmap.num_threads=1"]


def _artefact(target: str, cache: Path, args: list[str], capsys: pytest.CaptureFixture[str]) -> Path:
    return Path(show_manifest(target, cache, args, capsys)["artefact"])


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    c = tmp_path_factory.mktemp("cache")
    assert main(["run", "targets", *P, "--cache", str(c)]) == 0
    assert main(["run", "targets", *P, "-p", "method=oracle", "--cache", str(c)]) == 0
    return c


def test_localize_plan_targets_artefacts(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with McapReader(_artefact("localize", cache, P, capsys)) as r:
        est = r.read_all("/localize/estimates", pb.PoseEstimate)
        assert sorted((m.episode, m.role) for m in est) == [(0, "goal"), (0, "start"), (1, "goal"), (1, "start")]
        assert all(m.trials == 48 and 0.0 <= m.confidence <= 1.0 and m.position_error_m >= 0 for m in est)
        assert all(m.ambiguous == (m.confidence < 0.65) for m in est), "localize.min_confidence 0.65 flags them"
    with McapReader(_artefact("plan", cache, P, capsys)) as r:
        plans = r.read_all("/plan/paths", pb.Plan)
        assert [p.episode for p in plans] == [0, 1]
        for p in plans:
            assert p.ok == (len(p.poses) > 0) and (p.ok or p.reason)
    with McapReader(_artefact("episodes", cache, P, capsys)) as r:
        goals = {int(m.frame_id.split("/")[1]): m.data for m in r.read_all("/episodes/goal_image", CompressedImage)}
    for method in ("gsplatvnm", "oracle"):
        with McapReader(_artefact("targets", cache, [*P, "-p", f"method={method}"], capsys)) as r:
            seqs = read_targets(r)
            last = {}
            for m in r.read_all("/targets/images", CompressedImage):
                last[int(m.frame_id.split("/")[1])] = m.data
        assert sorted(seqs) == [0, 1]
        for e, s in seqs.items():
            if s.ok:
                assert len(s.images) == len(s.poses) + 1, "targets = plan views + the goal image"
                assert last[e] == goals[e], "the last target is the episode's goal image"
    # plan_world: the target poses in the world frame. The splat's plan ends at the goal estimate, so its world
    # end lies as far from the true goal as the pose search erred (A* snaps the end to a free cell: 0.1 m).
    with McapReader(_artefact("localize", cache, P, capsys)) as r:
        goal_err = {m.episode: m.position_error_m for m in r.read_all("/localize/estimates", pb.PoseEstimate)
                    if m.role == "goal"}
    with McapReader(_artefact("episodes", cache, P, capsys)) as r:
        truth = {e.index: e.goal for e in r.read_all("/episodes", pb.Episode)}
    with McapReader(_artefact("targets", cache, P, capsys)) as r:
        for pw in r.read_all("/targets/plan_world", pb.Plan):
            if pw.ok:
                end, g = pw.poses[-1], truth[pw.episode]
                assert abs(np.hypot(end.x - g.x, end.y - g.y) - goal_err[pw.episode]) < 0.1
    with McapReader(_artefact("targets", cache, [*P, "-p", "method=oracle"], capsys)) as r:
        assert [list(p.poses) for p in r.read_all("/targets/plan", pb.Plan)] == \
            [list(p.poses) for p in r.read_all("/targets/plan_world", pb.Plan)], "oracle poses are world poses"
    oracle = read_targets(McapReader(_artefact("targets", cache, [*P, "-p", "method=oracle"], capsys)))
    assert all(s.ok for s in oracle.values()), "the oracle reaches every sampled goal"
    for s in oracle.values():
        steps = np.linalg.norm(np.diff(s.poses[:, :2], axis=0), axis=1)
        assert np.all(steps <= 0.5 + 1e-6)


def test_splat_oracle_renders_the_oracle_poses_in_the_splat(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "targets", *P, "-p", "method=splat-oracle", "--cache", str(cache)]) == 0
    oracle = read_targets(McapReader(_artefact("targets", cache, [*P, "-p", "method=oracle"], capsys)))
    splat = read_targets(McapReader(_artefact("targets", cache, [*P, "-p", "method=splat-oracle"], capsys)))
    assert sorted(splat) == sorted(oracle)

    def psnr(a: np.ndarray, b: np.ndarray) -> float:
        return float(10 * np.log10(255.0**2 / np.mean((a.astype(float) - b.astype(float)) ** 2)))

    same, other = [], []
    for e in oracle:
        o, s = oracle[e], splat[e]
        assert np.array_equal(o.poses, s.poses), "the same ground-truth poses"
        assert s.images.shape == o.images.shape
        n = len(o.poses)  # the last image is the goal image, shared
        same += [psnr(o.images[k], s.images[k]) for k in range(n)]
        other += [psnr(o.images[k], s.images[(k + n // 2) % n]) for k in range(n) if n > 1]
    assert np.mean(same) > np.mean(other) + 1.0, "splat renders look like the simulator's at the same pose"


def test_turn_views_lead_the_sequence_from_the_start_heading(cache: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """targets.turn_step_deg: views at the start position turning to face the path come before the path's."""
    turn = ["-p", "targets.turn_step_deg=30"]
    with McapReader(_artefact("episodes", cache, P, capsys)) as r:
        eps = {e.index: e for e in r.read_all("/episodes", pb.Episode)}
    with McapReader(_artefact("localize", cache, P, capsys)) as r:
        start_yaw = {m.episode: m.estimate.yaw for m in r.read_all("/localize/estimates", pb.PoseEstimate)
                     if m.role == "start"}
    with McapReader(_artefact("plan", cache, P, capsys)) as r:
        plan_start = {p.episode: (p.poses[0].x, p.poses[0].y) for p in r.read_all("/plan/paths", pb.Plan) if p.ok}
    added = 0
    for method in ("oracle", "gsplatvnm"):
        base = read_targets(McapReader(_artefact("targets", cache, [*P, "-p", f"method={method}"], capsys)))
        assert main(["run", "targets", *P, *turn, "-p", f"method={method}", "--cache", str(cache)]) == 0
        seqs = read_targets(McapReader(_artefact("targets", cache, [*P, *turn, "-p", f"method={method}"], capsys)))
        for e, s in seqs.items():
            if not s.ok:
                continue
            b = base[e].poses
            k = len(s.poses) - len(b)
            assert k >= 0 and np.allclose(s.poses[k:], b), "the path's views follow, unchanged"
            assert len(s.images) == len(s.poses) + 1 and np.array_equal(s.images[k:], base[e].images)
            x, y, yaw = ((eps[e].start.x, eps[e].start.y, eps[e].start.yaw) if method == "oracle"
                         else (*plan_start[e], start_yaw[e]))
            need = abs(math.degrees(math.remainder(math.atan2(b[0, 1] - y, b[0, 0] - x) - yaw, 2 * math.pi)))
            assert k == (math.ceil(need / 30 - 1e-9) if need > 30 else 0)
            assert np.allclose(s.poses[:k, :2], [x, y])
            steps = np.abs(np.degrees(np.diff(np.unwrap(np.concatenate([[yaw], s.poses[:k, 2]])))))
            assert np.all(steps <= 30 + 1e-6)
            added += k
    assert added > 0, "some start faces away from its path"


def test_corner_views_bound_the_turn_between_consecutive_targets(cache: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """targets.corner_step_deg: the rendering methods insert views at corners; the others stay, with their images."""
    corner = ["-p", "targets.corner_step_deg=20"]
    inserted = 0
    for method in ("oracle", "gsplatvnm"):
        base = read_targets(McapReader(_artefact("targets", cache, [*P, "-p", f"method={method}"], capsys)))
        assert main(["run", "targets", *P, *corner, "-p", f"method={method}", "--cache", str(cache)]) == 0
        seqs = read_targets(McapReader(_artefact("targets", cache, [*P, *corner, "-p", f"method={method}"], capsys)))
        for e, s in seqs.items():
            if not s.ok:
                continue
            b = base[e]
            assert len(s.images) == len(s.poses) + 1
            # every original view is still there, in order, with the same image
            idx = [int(np.flatnonzero(np.all(np.isclose(s.poses, q), axis=1))[0]) for q in b.poses]
            assert idx == sorted(idx)
            assert np.array_equal(s.images[idx], b.images[:-1]) and np.array_equal(s.images[-1], b.images[-1])
            turns = np.degrees(np.abs(np.remainder(np.diff(s.poses[:, 2]) + math.pi, 2 * math.pi) - math.pi))
            assert np.all(turns <= 20 + 1e-6)
            inserted += len(s.poses) - len(b.poses)
    assert inserted > 0, "some path turns by more than 20 degrees between two targets"


def test_pose_search_recovers_a_heldout_view(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """DB views the splat was not trained on are found within 0.3 m and 15 degrees (splat frame).

    Views facing a wall at close range (median depth < 1 m) are left out: a single textured wall has no
    parallax to pin the pose down (the notes' "single-wall views" problem), so no image loss can.
    """
    from pipeline.artefacts.explore import read_explore
    from pipeline.artefacts.splat import load_splat, splat_camera, splat_cameras
    from pipeline.io.images import resize_rgb
    from pipeline.nav.ellipsoid import EllipsoidSet
    from pipeline.nav.perceptual import EfficientNetPerceptual
    from pipeline.nav.posesearch import PoseSearchConfig, make_collision_fn, pose_error, search_pose

    with McapReader(_artefact("splat", cache, P, capsys)) as r:
        model, cam = load_splat(r), splat_camera(r)
        t_db, T_db = splat_cameras(r)
    from pipeline.io.messages import decode_depth

    with McapReader(_artefact("explore", cache, P, capsys)) as r:
        ex = read_explore(r)
        depth = [decode_depth(m) for _, m in r.messages("/camera/depth")]
    idx = {int(t): i for i, t in enumerate(ex.t_ns)}
    poses = np.array([matrix_to_pose2d(T) for T in T_db])
    med = [float(np.median(np.where(np.isfinite(d), d, 10.0))) for d in depth]
    # The training's held-out views (holdout_every=8) that see more than one wall.
    held = [k for k in range(len(t_db)) if k % 8 == 0 and med[idx[int(t_db[k])]] >= 1.0][:2]
    assert len(held) == 2
    train = [k for k in range(len(t_db)) if k % 8 != 0]
    metric = EfficientNetPerceptual()
    db_rgb = np.stack([resize_rgb(ex.rgb[idx[int(t_db[k])]], cam.width, cam.height) for k in train])
    db_desc = metric.descriptor(db_rgb)
    collide = make_collision_fn(EllipsoidSet.from_splat(model, 1.0, 0.1).in_band(0.1, 1.2), cam.rig.height, 0.18)
    act = model.activated()
    for k in held:
        target = resize_rgb(ex.rgb[idx[int(t_db[k])]], cam.width, cam.height)
        est = search_pose(target, lambda q: cam.render(act, q), collide, poses[train], db_desc,
                          PoseSearchConfig(n_trials=300, seed=k), metric=metric)
        pos, yaw = pose_error(est, poses[k])
        assert pos <= 0.3 and yaw <= 15.0, f"held-out view {k}: {pos:.2f} m, {yaw:.1f} deg"


REPLAN = [*P, "-p", "method=gsplatvnm-replan", "-p", "rollout.max_steps=12", "-p", "rollout.replan.patience=2",
          "-p", "rollout.replan.max_replans=2"]


def test_gsplatvnm_replan_relocalises_replans_and_follows_the_new_targets(
        cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The recovery method on the tiny splat: a stalled navigator is re-localised in the splat (the localize
    stage's search), A* runs from that estimate to the goal estimate and the navigator follows the new renders."""
    from pipeline.artefacts.localize import read_estimates
    from pipeline.artefacts.rollout import TOPICS as ROLLOUT_TOPICS

    assert main(["run", "evaluate", *REPLAN, "--cache", str(cache)]) == 0
    with McapReader(_artefact("localize", cache, P, capsys)) as r:
        goals = {e: m.estimate for (e, role), m in read_estimates(r).items() if role == "goal"}
    with McapReader(_artefact("rollout", cache, REPLAN, capsys), ROLLOUT_TOPICS) as r:
        relocs = r.read_all("/rollout/relocalization", pb.PoseEstimate)
        replans = r.read_all("/rollout/replan", pb.Plan)
        steps = r.read_all("/rollout/steps", pb.RolloutStep)
        outs = r.read_all("/rollout/outcome", pb.RolloutOutcome)
        subgoals = [m.data for m in r.read_all("/rollout/subgoal", CompressedImage)]
    assert replans and len(relocs) == len(replans), "a stalled navigator (patience 2 ticks) re-plans"
    assert all(o.method == "gsplatvnm-replan" for o in outs)
    for e in {p.episode for p in replans}:
        mine = [p for p in replans if p.episode == e]
        assert len(mine) <= 2, "at most replan_max re-plans per episode"
        assert any(o.episode == e and f"after {len(mine)} re-plans" in o.reason for o in outs)
    for loc, plan in zip(relocs, replans, strict=True):
        assert loc.role == "replan" and loc.trials == 48 and np.isfinite(loc.position_error_m)
        step = next(s for s in steps if s.episode == loc.episode and s.timestamp == loc.timestamp)
        assert (loc.truth.x, loc.truth.y) == (step.pose_gt.x, step.pose_gt.y), "scored at the robot's true pose"
        if plan.ok:  # A* from the new estimate to the goal estimate, in the splat's frame
            # each end at its estimate, or at the free cell nearest to it when the estimate lies in an (inflated)
            # obstacle: the planner snaps such endpoints within plan.planner.snap_radius
            g = goals[plan.episode]
            snap = PlanConfig().planner.snap_radius + 0.05
            assert math.hypot(plan.poses[0].x - loc.estimate.x, plan.poses[0].y - loc.estimate.y) <= snap
            assert math.hypot(plan.poses[-1].x - g.x, plan.poses[-1].y - g.y) <= snap
        else:
            assert plan.reason
    assert len(set(subgoals)) > 1
    with McapReader(_artefact("evaluate", cache, REPLAN, capsys)) as r:
        rows = r.read_all("/evaluate/rows", pb.EvaluationRow)
        assert {m.method for m in rows} == {"gsplatvnm-replan"} and all(m.storage_bytes > 0 for m in rows)
    # VF-SR: the true trajectory came within the success radius of the last target view's world pose.
    with McapReader(_artefact("targets", cache, REPLAN, capsys)) as r:
        final = {p.episode: p.poses[-1] for p in r.read_all("/targets/plan_world", pb.Plan) if p.ok}
    ends = {o.episode: o.final_pose for o in outs}  # each tick's pose, then where the episode ended
    for row in rows:
        f = final.get(row.episode)
        near = f is not None and any(np.hypot(p.x - f.x, p.y - f.y) <= 0.5 for p in
                                     [*(s.pose_gt for s in steps if s.episode == row.episode), ends[row.episode]])
        assert row.vf_success == near


def test_plans_paths_and_episodes_are_foxglove_native(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Foxglove's 3D panel draws PosesInFrame and SceneUpdate: the targets' plan and the driven path are both,
    each episode an entity with its start and goal arrows (same poses as the gsplatvnm records)."""
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    assert main(["run", "rollout", *REPLAN, "--cache", str(cache)]) == 0
    with McapReader(_artefact("targets", cache, REPLAN, capsys), {"/targets/path": "foxglove.PosesInFrame",
                                                                  "/targets/scene": "foxglove.SceneUpdate"}) as r:
        worlds = r.read_all("/targets/plan_world", pb.Plan)
        paths = r.read_all("/targets/path", PosesInFrame)
        assert [len(p.poses) for p in paths] == [len(p.poses) for p in worlds]
        for pw, pf in zip(worlds, paths, strict=True):
            assert pf.frame_id == "world"
            assert np.allclose([(q.position.x, q.position.y) for q in pf.poses], [(q.x, q.y) for q in pw.poses])
    with McapReader(_artefact("rollout", cache, REPLAN, capsys)) as r:
        steps = r.read_all("/rollout/steps", pb.RolloutStep)
        drives = r.read_all("/rollout/path", PosesInFrame)
        scenes = r.read_all("/rollout/scene", SceneUpdate)
        outs = r.read_all("/rollout/outcome", pb.RolloutOutcome)
    assert len(drives) == len(scenes) == len(outs)
    for o, d, sc in zip(outs, drives, scenes, strict=True):
        mine = [(s.pose_gt.x, s.pose_gt.y) for s in steps if s.episode == o.episode]
        mine.append((o.final_pose.x, o.final_pose.y))  # the path ends where the episode ended
        assert np.allclose(np.reshape([(q.position.x, q.position.y) for q in d.poses], (-1, 2)),
                           np.reshape(mine, (-1, 2)))
        (ent,) = sc.entities
        assert ent.id == f"episode/{o.episode}" and len(ent.arrows) == 2, "start and goal arrows"
        assert len(ent.lines) == (1 if len(mine) >= 2 else 0)


def test_rollout_method_must_match_the_targets(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    code = main(["run", "rollout", *P, "-p", "targets.method=oracle", "-p", "rollout.max_steps=2",
                 "--cache", str(cache)])
    err = capsys.readouterr().err
    assert code == 2 and "rollout.method" in err and "-p method=oracle" in err
    # the truth-localisation diagnostic needs targets at world poses, not the splat frame's
    code = main(["run", "rollout", *P, "-p", "rollout.localization=truth", "-p", "rollout.max_steps=2",
                 "--cache", str(cache)])
    err = capsys.readouterr().err
    assert code == 2 and "rollout.localization=truth" in err and "gsplatvnm" in err


def test_gsplatvnm_turns_from_its_localised_start_towards_its_plan(cache: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """rollout.align_start_deg for gsplatvnm: the turn is the bearing, in the splat frame from the localised start
    estimate, of the first target at least align_ahead_m out, minus the estimate's heading (the truth is not
    used); the robot turns by that much."""
    from pipeline.artefacts.localize import read_estimates

    args = [*P, "-p", "rollout.max_steps=8", "-p", "rollout.align_start_deg=20", "-p", "rollout.align_ahead_m=1.0"]
    assert main(["run", "rollout", *args, "--cache", str(cache)]) == 0
    with McapReader(_artefact("rollout", cache, args, capsys)) as r:
        steps = r.read_all("/rollout/steps", pb.RolloutStep)
    with McapReader(_artefact("targets", cache, args, capsys)) as r:
        seqs = read_targets(r)
        est = read_estimates(r, "/targets/localization")
    turned = 0
    for e, s in seqs.items():
        if not s.ok:
            continue
        st = est[(e, "start")].estimate
        far = [q for q in s.poses if math.hypot(q[0] - st.x, q[1] - st.y) >= 1.0]
        q = far[0] if far else s.poses[-1]
        turn = math.remainder(math.atan2(q[1] - st.y, q[0] - st.x) - st.yaw, 2 * math.pi)
        n = math.ceil(abs(turn) / 0.25 - 1e-9) if abs(math.degrees(turn)) > 20 else 0
        mine = [m for m in steps if m.episode == e]
        lead = next((k for k, m in enumerate(mine) if m.distances), len(mine))
        assert lead == min(n, len(mine)), "the in-place turn takes ceil(turn / (w_max dt)) ticks"
        if 0 < n < len(mine):
            assert math.remainder(mine[n].pose_gt.yaw - mine[0].pose_gt.yaw - turn, 2 * math.pi) == \
                pytest.approx(0.0, abs=1e-6)
        turned += n > 0
    assert turned >= 1


def test_oracle_path_margin_keeps_the_targets_off_the_inflated_obstacles(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """targets.path_margin: no oracle target path of tiny's episodes comes within 5 cm of an inflated obstacle,
    while some shortest paths (margin 0) graze one."""
    from pipeline.sim.scenes import build_scene
    from pipeline.stages.common import GRID_RESOLUTION, ROBOT_RADIUS, scene_grid

    grid = scene_grid(build_scene("tiny"), ROBOT_RADIUS, GRID_RESOLUTION)
    grazing = {}
    for margin in ("0", "0.25"):
        args = ["-p", "env=tiny", "-p", "method=oracle", "-p", "trials=8", "-p", f"targets.path_margin={margin}"]
        assert main(["run", "targets", *args, "--cache", str(tmp_path)]) == 0
        seqs = read_targets(McapReader(_artefact("targets", tmp_path, args, capsys)))
        assert len(seqs) == 8 and all(s.ok for s in seqs.values())
        grazing[margin] = sum(clearance_excess_along(grid, s.poses[:, :2]).min() < 0.05 for s in seqs.values())
    assert grazing["0"] >= 1 and grazing["0.25"] == 0, grazing


def test_localize_diagnose_and_db_coverage_tools(cache: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """tools/localize_diagnose.py reads the cached chain below a target cached by recipe (its inputs are skipped
    by the plan) and writes one query | truth | estimate strip per query; tools/db_coverage.py counts the DB
    cameras near each query from the explore and episodes artefacts alone."""
    from PIL import Image

    from tests.conftest import load_tool

    params = [a for a in P if a != "-p"]
    diag = load_tool("localize_diagnose")
    args = ["--cache", str(cache), *[x for kv in params for x in ("-p", kv)]]
    assert diag.main([*args, "--images", str(tmp_path / "strips")]) == 0
    out = capsys.readouterr().out
    assert out.count("| start |") == 2 and out.count("| goal |") == 2
    strips = sorted((tmp_path / "strips").glob("*.png"))
    assert [p.name for p in strips] == ["0-goal.png", "0-start.png", "1-goal.png", "1-start.png"]
    with McapReader(_artefact("splat", cache, P, capsys)) as r:
        from pipeline.artefacts.splat import splat_camera

        w = splat_camera(r).width
    assert all(Image.open(p).size[0] == 3 * w for p in strips)

    # --sweep: the truth basin's rank among the coarse lattice's distinct basins, and whether a seed lies in it
    assert diag.main([*args, "--sweep"]) == 0
    out = capsys.readouterr().out
    rows = [ln.strip("|").split("|") for ln in out.splitlines() if ln.startswith("| 0 |") or ln.startswith("| 1 |")]
    assert len(rows) == 4 and all(len(r) == 9 for r in rows), rows
    assert all(r[6].strip().startswith("outside (") or r[6].strip() == "dropped" or int(r[6]) >= 1 for r in rows)
    assert all(r[7].strip() in ("yes", "no") and r[8].strip() in ("yes", "no") for r in rows)
    assert "search failures: truth basin within the sweep's" in out and "map failures: truth basin" in out

    # on the map itself: a lattice pose's own render puts its basin first; a pose off the lattice has none
    import numpy as np

    from pipeline.artefacts.explore import read_explore
    from pipeline.artefacts.splat import load_splat, pose_searcher
    from pipeline.stages.localize import LocalizeConfig

    with McapReader(_artefact("explore", cache, P, capsys)) as re, \
            McapReader(_artefact("splat", cache, P, capsys)) as r:
        searcher = pose_searcher(r, read_explore(re), LocalizeConfig(), coarse=True, model=load_splat(r))
    q = searcher.bank.poses[len(searcher.bank.poses) // 2]
    view = searcher.cam.render(searcher.act, q[None])[0]
    assert diag._sweep_standing(searcher, view, q)[0] == 1
    assert diag._sweep_standing(searcher, view, q + np.array([100.0, 100.0, 0.0]))[0] == -1, "outside the bounds"

    cov = load_tool("db_coverage")
    assert cov.main([*args, "--radius", "100", "--yaw", "180"]) == 0
    assert "4 of 4 queries covered" in capsys.readouterr().out, "every DB camera is near enough"
    assert cov.main([*args, "--radius", "0.0001", "--yaw", "0.01"]) == 0
    assert "0 of 4 queries covered" in capsys.readouterr().out


def test_map_cells_tool_tabulates_the_cached_maps(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """tools/map_cells.py: one row per localisation of each cached splat, read from the artefacts."""
    from tests.conftest import load_tool

    cells = load_tool("map_cells")
    assert cells.main(["--cache", str(cache)]) == 0
    table = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| tiny |")]
    assert len(table) == 1, table  # one splat, localised once (the oracle's targets need no localisation)
    cols = [c.strip() for c in table[0].strip("|").split("|")]
    with McapReader(_artefact("splat", cache, P, capsys)) as r:
        info = r.first("/splat/info", pb.SplatInfo)
    with McapReader(_artefact("localize", cache, P, capsys)) as r:
        est = r.read_all("/localize/estimates", pb.PoseEstimate)
    assert cols[1] == "40" and int(cols[4]) == info.num_gaussians
    assert int(cols[3]) == 6000  # the rule's 1000 per m² over the room, capped at the test's cap_max
    assert float(cols[2]) > 5  # the tiny room's mapped floor, m²
    assert (cols[12] == "-" or len(cols[12]) == 7) and cols[13] == "search.n_trials=48", cols  # commit; settings
    assert cols[14] == "4" and int(cols[15]) == sum(e.pe_success for e in est)
    assert cells.main(["--cache", str(cache), "--env", "nowhere"]) == 2


def test_search_renders_can_leave_faint_gaussians_out(cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """localize.render_opacity_min: the pose search renders only the Gaussians at or above it (a lossy speed-up),
    while its collision ellipsoids still come from the whole splat; 0 renders the splat as trained."""
    import torch

    from pipeline.artefacts.explore import read_explore
    from pipeline.artefacts.splat import load_splat, pose_searcher
    from pipeline.stages.localize import LocalizeConfig

    with McapReader(_artefact("explore", cache, P, capsys)) as r:
        ex = read_explore(r)
    with McapReader(_artefact("splat", cache, P, capsys)) as r:
        model = load_splat(r)
        opacity = torch.sigmoid(model.opacity_logits)
        cut = float(opacity.median())
        full = pose_searcher(r, ex, LocalizeConfig(), coarse=False, model=model)
        culled = pose_searcher(r, ex, LocalizeConfig(render_opacity_min=cut), coarse=False, model=model)
    assert len(full.act["means"]) == model.num_gaussians
    assert len(culled.act["means"]) == int((opacity >= cut).sum()) < model.num_gaussians
    assert float(culled.act["opacities"].min()) >= cut
    poses = full.db_poses[:4]
    a, b = full.cam.render(full.act, poses), culled.cam.render(culled.act, poses)
    assert a.shape == b.shape and not np.array_equal(a, b), "leaving Gaussians out changes the renders"
    assert np.array_equal(np.asarray(full.collide(poses)), np.asarray(culled.collide(poses)))

    bench = load_tool("bench_search_render")
    splat = _artefact("splat", cache, P, capsys)
    assert bench.main([str(splat), "--opacity-min", "0", str(cut), "--batches", "1", "--batch", "2"]) == 0
    out = capsys.readouterr().out
    rows = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith(f"| {cut:g} ")]
    assert len(rows) == 1 and int(rows[0][1]) == int((opacity >= cut).sum()), out
    assert "| 0 | " in out and "identical" in out
    assert bench.main([str(splat.with_name("missing.mcap"))]) == 2
    assert "missing.mcap" in capsys.readouterr().err
