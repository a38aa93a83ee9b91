"""Navigation loop: shapes, windowed localisation, subgoal rule, goal-reached and tracking-lost rules."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from pipeline.vnm.diffusion import DDPMScheduler
from pipeline.vnm.errors import InputShapeError, VnmConfigError
from pipeline.vnm.model import NoMaD, build_model_seeded
from pipeline.vnm.mppi import MPPI
from pipeline.vnm.navigate import Navigator, NavigatorConfig, pd_control, sample_batch, sample_lanes


def constant_distance(model: NoMaD, value: float) -> NoMaD:
    """Set the distance head to predict ``value`` for every input (real weights, no patching)."""
    last = model.dist_pred_net.network[4]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(value)
    return model


@pytest.fixture()
def model(tiny_config) -> NoMaD:  # type: ignore[no-untyped-def]
    return build_model_seeded(tiny_config, 0).eval()


def test_step_shapes_and_window(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    targets = tiny_trajectories[0].images[::3]  # 10 nodes, 32x32
    nav = Navigator(model, targets, NavigatorConfig(radius=2, num_samples=4), start_node=5)
    out = nav.step(tiny_trajectories[0].images[14])
    assert out.window_start == 3 and out.distances.shape == (5,)
    assert out.waypoints.shape == (8, 2) and out.samples.shape == (4, 8, 2)
    assert np.array_equal(out.waypoints, out.samples[0])  # VNT selection: the first sample
    assert out.closest_node == 3 + int(np.argmin(out.distances))
    assert out.subgoal_idx in (out.closest_node, out.closest_node + 1)
    assert 0.0 <= out.v <= 0.25 and -0.5 <= out.w <= 0.5
    assert not out.relocalized and len(nav.queue) == 4
    nav.step(tiny_trajectories[0].images[15])
    assert len(nav.queue) == 4
    back = Navigator(model, targets, NavigatorConfig(radius=2, back_radius=0, num_samples=1), start_node=5)
    out = back.step(tiny_trajectories[0].images[14])
    assert out.window_start == 5 and out.distances.shape == (3,) and out.closest_node >= 5
    with pytest.raises(VnmConfigError, match="back_radius"):
        NavigatorConfig(back_radius=-1)


def test_distances_match_the_official_forward(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    """The navigator's shared-obs batching equals NoMaD.forward on repeated observations."""
    targets = tiny_trajectories[1].images[:6]
    nav = Navigator(model, targets, NavigatorConfig(radius=10, num_samples=1))
    for i in (2, 5, 9):  # distinct frames: the per-frame token cache must match a fresh encoding
        out = nav.step(tiny_trajectories[1].images[i])
    obs = torch.cat(list(nav.queue), dim=0)[None].expand(6, -1, -1, -1)
    with torch.inference_mode():
        cond = model(
            "vision_encoder", obs_img=obs, goal_img=nav.targets, input_goal_mask=torch.zeros(6).long()
        )
        ref = model("dist_pred_net", obsgoal_cond=cond).squeeze(-1).double().numpy()
    assert np.allclose(out.distances, ref, atol=1e-4)


def test_navigation_is_seeded(tiny_config, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    targets = tiny_trajectories[0].images[:8]
    runs = []
    for _ in range(2):
        nav = Navigator(build_model_seeded(tiny_config, 0), targets, NavigatorConfig(seed=7, num_samples=3))
        runs.append([nav.step(img) for img in tiny_trajectories[0].images[:3]])
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a.samples, b.samples) and (a.v, a.w) == (b.v, b.w)
    # different ticks use different noise
    assert not np.array_equal(runs[0][0].samples, runs[0][1].samples)


def test_goal_reached_rule(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    targets = tiny_trajectories[0].images[:5]
    constant_distance(model, 1.0)
    nav = Navigator(model, targets, NavigatorConfig(radius=0, reach_patience=2, num_samples=1), start_node=4)
    first = nav.step(targets[4])
    second = nav.step(targets[4])
    assert first.closest_node == 4 and not first.reached and second.reached
    # Not at the last node: never reached, and the subgoal advances to the next node (distance < 3).
    nav2 = Navigator(model, targets, NavigatorConfig(radius=0, num_samples=1), start_node=1)
    outs = [nav2.step(targets[1]) for _ in range(3)]
    assert not any(o.reached for o in outs) and outs[0].subgoal_idx == 1  # window of one node: stays
    nav3 = Navigator(model, targets, NavigatorConfig(radius=1, num_samples=1), start_node=1)
    o3 = nav3.step(targets[1])
    assert o3.closest_node == 0 and o3.subgoal_idx == 1  # ties -> first; close -> next node


def test_tracking_lost_triggers_global_relocalisation(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    targets = tiny_trajectories[0].images[:12]
    constant_distance(model, 19.0)
    nav = Navigator(
        model,
        targets,
        NavigatorConfig(radius=1, lost_threshold=15.0, lost_patience=3, num_samples=1),
        start_node=6,
    )
    outs = [nav.step(targets[6]) for _ in range(4)]
    assert [o.lost for o in outs] == [False, False, True, False]
    assert [o.relocalized for o in outs] == [False, False, False, True]
    assert outs[2].distances.shape == (3,) and outs[3].distances.shape == (12,)
    nav.reset()
    assert nav.tick == 0 and not nav.queue


def test_pd_control_and_input_checks(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    assert pd_control(np.array([0.1, 0.0]), 1.0, 0.25, 0.5) == pytest.approx((0.1, 0.0))
    v, w = pd_control(np.array([1.0, 1.0]), 1.0, 0.25, 0.5)
    assert v == 0.25 and w == 0.5
    v, w = pd_control(np.array([0.0, -1.0]), 1.5, 0.25, 0.5)
    assert v == 0.0 and w == -0.5
    targets = tiny_trajectories[0].images[:4]
    nav = Navigator(model, targets, NavigatorConfig(controller="pd", num_samples=2))
    out = nav.step(targets[0])
    assert 0.0 <= out.v <= 0.25 and -0.5 <= out.w <= 0.5
    with pytest.raises(InputShapeError, match="obs_rgb"):
        nav.step(targets[0].astype(np.float32))
    with pytest.raises(InputShapeError, match="targets"):
        Navigator(model, targets[0])
    with pytest.raises(VnmConfigError, match="start_node"):
        Navigator(model, targets, start_node=9)
    with pytest.raises(VnmConfigError, match="selection"):
        NavigatorConfig(selection="best")


def test_sample_lanes_batches_episodes_without_coupling_them(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    """One lane is ``sample_waypoints``; in a batch each lane draws its own seed's noise, and changing one lane's
    condition leaves the others' samples bit-identical (rows depend on their inputs and the batch shape only)."""
    nav = Navigator(model, tiny_trajectories[0].images[::3], NavigatorConfig(num_samples=4))
    conds = torch.randn(3, model.config.encoding_size, generator=torch.Generator().manual_seed(0))
    one = sample_lanes(model, nav.scheduler, conds[:1], [5], 4, nav.cfg.metres_per_unit)
    np.testing.assert_array_equal(one[0], nav.sample_waypoints(conds[0], 5))
    three = sample_lanes(model, nav.scheduler, conds, [5, 6, 7], 4, nav.cfg.metres_per_unit)
    assert three.shape == (3, 4, model.config.len_traj_pred, 2)
    np.testing.assert_allclose(three[0], one[0], atol=1e-4)  # same noise, batch-shape rounding only
    other = conds.clone()
    other[1:] = torch.randn(2, model.config.encoding_size)
    moved = sample_lanes(model, nav.scheduler, other, [5, 1, 2], 4, nav.cfg.metres_per_unit)
    np.testing.assert_array_equal(moved[0], three[0])
    assert not np.allclose(moved[1], three[1])
    same = sample_lanes(model, nav.scheduler, conds[[0, 0]], [5, 5], 4, nav.cfg.metres_per_unit)
    np.testing.assert_array_equal(same[0], same[1])
    with pytest.raises(VnmConfigError, match="2 seeds for 3"):
        sample_lanes(model, nav.scheduler, conds, [1, 2], 4, nav.cfg.metres_per_unit)



def test_sample_batch_draws_the_whole_batch_from_one_generator(model: NoMaD) -> None:
    """One context is one lane of :func:`sample_lanes` (same noise order), in units; a batch is seeded as a whole."""
    sched = DDPMScheduler(model.config.num_diffusion_iters)
    conds = torch.randn(3, model.config.encoding_size, generator=torch.Generator().manual_seed(0))
    one = sample_batch(model, conds[:1], 4, 5)
    assert one.shape == (1, 4, model.config.len_traj_pred, 2)
    lane = sample_lanes(model, sched, conds[:1], [5], 4, 0.25)
    np.testing.assert_allclose(one.double().numpy() * 0.25, lane, atol=1e-4)  # FiLM precomputed there: rounding
    three = sample_batch(model, conds, 4, 5)
    assert three.shape == (3, 4, model.config.len_traj_pred, 2)
    assert torch.equal(three, sample_batch(model, conds, 4, 5)), "seeded"
    assert not torch.allclose(three[0], one[0]), "a context's noise depends on the batch (unlike sample_lanes)"
    same = sample_batch(model, conds[[0, 0]], 4, 5)
    assert not torch.allclose(same[0], same[1]), "each context has its own rows of noise"


def test_sampling_decodes_with_the_models_action_range(tiny_config) -> None:  # type: ignore[no-untyped-def]
    """Same weights and noise, a range twice as wide: the waypoints scale about the range's centre (0 here)."""
    from dataclasses import replace

    narrow = build_model_seeded(replace(tiny_config, action_min=(-1.0, -1.0), action_max=(1.0, 1.0)), 0).eval()
    wide = build_model_seeded(replace(tiny_config, action_min=(-2.0, -2.0), action_max=(2.0, 2.0)), 0).eval()
    conds = torch.randn(2, tiny_config.encoding_size, generator=torch.Generator().manual_seed(1))
    a, b = sample_batch(narrow, conds, 3, 4), sample_batch(wide, conds, 3, 4)
    torch.testing.assert_close(b, 2 * a)
    sched = DDPMScheduler(tiny_config.num_diffusion_iters)
    np.testing.assert_allclose(sample_lanes(wide, sched, conds[:1], [4], 3, 1.0),
                               2 * sample_lanes(narrow, sched, conds[:1], [4], 3, 1.0), atol=1e-5)


def test_set_targets_follows_a_new_sequence_and_keeps_the_context(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    frames = tiny_trajectories[0].images
    nav = Navigator(model, frames[::3], NavigatorConfig(radius=1, num_samples=2), start_node=6)
    for k in range(3):
        nav.step(frames[k])
    queue = list(nav.queue)
    new = frames[1::4][:5]  # a different, shorter sequence (as a re-plan renders it)
    nav.set_targets(new)
    assert nav.num_nodes == 5 and nav.closest == 0
    assert all(a is b for a, b in zip(nav.queue, queue, strict=True)), "the robot's own frames stay as context"
    out = nav.step(frames[3])
    assert out.window_start == 0 and out.distances.shape == (2,)  # the window is now [0, 1] of the new sequence
    fresh = Navigator(model, new, NavigatorConfig(radius=1, num_samples=2))
    torch.testing.assert_close(nav.targets, fresh.targets)
    with pytest.raises(InputShapeError):
        nav.set_targets(new[0])
    with pytest.raises(VnmConfigError):
        nav.set_targets(new, start_node=5)


def test_odometry_gate_holds_the_closest_node_until_the_robot_has_driven(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    """advance_min_m: without odometry progress the closest node never moves forward; with enough of it the
    navigator localises exactly as the ungated one (NoMaD's rule)."""
    frames = tiny_trajectories[0].images
    targets = frames[::3]

    def closest_nodes(gate: float, moved: float) -> list[int]:
        nav = Navigator(model, targets, NavigatorConfig(radius=2, num_samples=2, advance_min_m=gate), start_node=2)
        out = []
        for k in range(12):
            nav.finish(tick := nav.begin(frames[2 * k], moved=moved), nav.sample_waypoints(tick.cond, tick.seed))
            out.append(nav.closest)
        return out

    free = closest_nodes(0.0, 0.0)
    assert max(free) > 2, "the frames run along the sequence: the ungated closest node moves forward"
    held = closest_nodes(0.3, 0.0)
    assert all(c <= 2 for c in held), "no odometry progress: never forward of the start node"
    assert closest_nodes(0.3, 1.0) == free, "driving more than the gate each tick: the ungated behaviour"
    with pytest.raises(VnmConfigError):
        NavigatorConfig(advance_min_m=-1.0)


def test_subgoal_offset_conditions_on_a_node_further_ahead(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    """subgoal_offset=k: the subgoal is k nodes beyond NoMaD's (capped at the goal); the closest node is
    localised as with k=0 (the window only grows to encode the subgoal)."""
    frames = tiny_trajectories[0].images
    targets = frames[::3]  # 10 nodes

    def run(offset: int) -> list[tuple[int, int]]:
        nav = Navigator(model, targets, NavigatorConfig(radius=1, num_samples=2, subgoal_offset=offset),
                        start_node=2)
        out = []
        for k in range(14):
            tick = nav.begin(frames[2 * k])
            step = nav.finish(tick, nav.sample_waypoints(tick.cond, tick.seed))
            out.append((step.closest_node, step.subgoal_idx))
        return out

    base, ahead = run(0), run(2)
    assert [c for c, _ in ahead] == [c for c, _ in base], "the localisation does not change"
    assert [s for _, s in ahead] == [min(s + 2, len(targets) - 1) for _, s in base]
    with pytest.raises(VnmConfigError, match="subgoal_offset"):
        NavigatorConfig(subgoal_offset=-1)


def test_consistent_selection_keeps_to_the_mode_of_the_last_tick(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    """The sample closest to the last tick's waypoints, carried into the new robot frame by the executed command,
    is tracked, whichever index it has; without a last tick it is the first (VNT)."""
    nav = Navigator(model, tiny_trajectories[0].images[::3], NavigatorConfig(num_samples=3, selection="consistent"))
    k = np.arange(1, 9, dtype=np.float64)[:, None]
    left = np.hstack([0.1 * k, 0.05 * k])
    right = np.hstack([0.1 * k, -0.05 * k])
    straight = np.hstack([0.125 * k, 0.0 * k])
    samples = np.stack([left, right, straight])
    assert np.array_equal(nav._select(samples), left)  # no last tick: the first
    nav.previous = (right + np.array([0.1, -0.05]), 0.0, 0.0)  # last tick: the right branch, one waypoint on
    assert np.array_equal(nav._select(samples), right)
    # Turned on the spot by 0.25 rad: the last waypoints are rotated into the new frame before comparing.
    th = 0.5 * 0.5
    c, s = np.cos(th), np.sin(th)
    ahead = np.vstack([[0.0, 0.0], straight])[:-1]  # straight, one waypoint back
    nav.previous = (ahead @ np.array([[c, s], [-s, c]]), 0.0, 0.5)  # drawn in the frame before the turn
    assert np.array_equal(nav._select(samples), straight)
    with pytest.raises(VnmConfigError, match="consistent"):
        NavigatorConfig(selection="best")


def test_a_stop_output_holds_the_robot_and_moves_the_subgoal_on(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    """stop_radius_m: waypoints that stay within the radius are a stop. The robot holds (v = w = 0) although
    MPPI's warm start turns, and later ticks aim at the node after the stopped subgoal, at most radius + 1 past
    the closest node; the closest node is localised as without the rule. A moving output drives as before."""
    frames = tiny_trajectories[0].images
    targets = frames[::3]  # 10 nodes
    stop = np.zeros((2, 8, 2))
    k = np.arange(1, 9, dtype=np.float64)[:, None]
    drive = np.broadcast_to(np.hstack([0.1 * k, 0.02 * k]), (2, 8, 2)).copy()

    def run(radius: float, outputs: list[np.ndarray]) -> list[tuple[int, int, float, float]]:
        nav = Navigator(model, targets, NavigatorConfig(radius=1, num_samples=2, stop_radius_m=radius, stop_hold=True),
                        start_node=2)
        nav.mppi.U[:, 1] = 0.5  # a warm start that turns
        out = []
        for samples in outputs:
            step = nav.finish(nav.begin(frames[6]), samples)
            out.append((step.closest_node, step.subgoal_idx, step.v, step.w))
        return out

    seq = [stop, stop, stop, drive]
    base, rule = run(0.0, seq), run(0.05, seq)
    assert [c for c, *_ in rule] == [c for c, *_ in base], "the localisation does not change"
    assert all(v == 0.0 and w == 0.0 for _, _, v, w in rule[:3]), "a stop holds the robot"
    assert any(abs(w) > 0.05 for *_, w in base[:3]), "without the rule MPPI turns against the origin"
    close, sg0 = rule[0][0], rule[0][1]
    assert rule[1][1] == min(max(sg0 + 1, base[1][1]), close + 2, len(targets) - 1)
    assert all(s <= c + 2 for c, s, *_ in rule), "never more than radius + 1 past the closest node"
    # A moving output after the holds: MPPI plans from rest, as a fresh controller does, not from the turn.
    assert rule[3][2:] == MPPI(NavigatorConfig().mppi).command(drive[0], 0.5) != base[3][2:]
    assert run(0.05, [drive, drive]) == run(0.0, [drive, drive])
    with pytest.raises(VnmConfigError, match="stop_radius_m"):
        NavigatorConfig(stop_radius_m=-0.1)


def test_look_around_turns_in_place_while_no_target_is_in_view(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    """search_threshold: after search_patience ticks with every target predicted far, the robot turns in place
    (v = 0, w = +-w_max in the direction of its last turn) for at most search_ticks ticks, then drives for the
    cooldown; a target back in view ends the turn at once. Off, the same ticks drive."""
    frames = tiny_trajectories[0].images
    targets = frames[::3]
    k = np.arange(1, 9, dtype=np.float64)[:, None]
    right = np.broadcast_to(np.hstack([0.1 * k, -0.03 * k]), (2, 8, 2)).copy()  # a drive that turns right

    def run(threshold: float, far: list[bool]) -> list[tuple[float, float]]:
        cfg = NavigatorConfig(radius=1, num_samples=2, search_threshold=threshold, search_patience=3,
                              search_ticks=4, search_cooldown=2)
        nav = Navigator(model, targets, cfg, start_node=2)
        out = []
        for f in far:
            constant_distance(model, 19.0 if f else 2.0)
            step = nav.finish(nav.begin(frames[6]), right)
            out.append((step.v, step.w))
        return out

    w_max = NavigatorConfig().mppi.w_max
    rule = run(12.0, [True] * 10)
    turning = [v == 0.0 and w == -w_max for v, w in rule]
    assert turning == [False, False, True, True, True, True, False, False, True, True], rule
    assert rule[1][1] < 0, "the last command before the look-around turned right"
    assert all(v > 0 for (v, _), t in zip(rule, turning, strict=True) if not t), "the other ticks drive"
    found = run(12.0, [True, True, True, True, False, True])
    assert [v == 0.0 for v, _ in found] == [False, False, True, True, False, False], "a target in view ends it"
    assert run(0.0, [True] * 6) == run(0.0, [False] * 6), "off: the rule changes nothing"
    with pytest.raises(VnmConfigError, match="search"):
        NavigatorConfig(search_patience=0)


def test_a_pinned_robot_turns_in_place_left_then_twice_as_far_right(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    """unstick_ticks: forward commands that the odometry says did not move the robot for unstick_ticks ticks start
    an in-place turn of unstick_turn_deg to the left (ceil(turn / (w_max dt)) ticks); pinned again, it turns twice
    as far to the right. Moving freely, it never turns; off, the same ticks drive."""
    frames = tiny_trajectories[0].images
    targets = frames[::3]
    k = np.arange(1, 9, dtype=np.float64)[:, None]
    ahead = np.broadcast_to(np.hstack([0.12 * k, 0.0 * k]), (2, 8, 2)).copy()
    w_max = NavigatorConfig().mppi.w_max

    def run(ticks: int, moved: float, n: int) -> list[tuple[float, float]]:
        nav = Navigator(model, targets, NavigatorConfig(radius=1, num_samples=2, unstick_ticks=ticks,
                                                        unstick_turn_deg=30.0), start_node=2)
        out = []
        for _ in range(n):
            step = nav.finish(nav.begin(frames[6], moved=moved), ahead)
            out.append((step.v, step.w))
        return out

    pinned = run(2, 0.0, 18)
    turns = "".join("L" if (v, w) == (0.0, w_max) else "R" if (v, w) == (0.0, -w_max) else "-" for v, w in pinned)
    runs = [m.group() for m in re.finditer(r"L+|R+|-+", turns)]
    # 30 deg = 3 ticks at 0.25 rad a tick, then 60 deg = 5 ticks; each after >= 2 ticks of blocked driving
    assert runs[1:4] == ["LLL", runs[2], "RRRRR"] and set(runs[2]) == {"-"}, turns
    assert len(runs[0]) >= 2 and len(runs[2]) >= 2
    assert all(v > 0 for (v, _), c in zip(pinned, turns, strict=True) if c == "-")
    free = run(2, 0.2, 12)
    assert all(v > 0 for v, _ in free), "moving freely it never turns"
    sliding = run(2, 0.02, 12)  # along a wall: slowed down, not pinned
    assert all(v > 0 for v, _ in sliding), "sliding it never turns"
    assert run(0, 0.0, 6) == run(0, 0.2, 6), "off: the rule changes nothing"


def test_odometry_localizer_carries_progress_while_no_target_is_in_view(model: NoMaD, tiny_trajectories) -> None:  # type: ignore[no-untyped-def]
    """localizer="odometry": with every predicted distance above the cap (no target in view) the closest node
    follows the odometry (0.25 m a tick at 0.5 m spacing: a node every 2 ticks), and stays put without it; the
    argmin localiser with the same flat distances never advances past one node a tick and keeps no memory."""
    frames = tiny_trajectories[0].images
    targets = frames[:10]
    flat = constant_distance(model, 15.0)

    def closest_nodes(localizer: str, moved: float) -> list[int]:
        cfg = NavigatorConfig(radius=1, num_samples=2, localizer=localizer, filter_spacing_m=0.5)
        nav = Navigator(flat, targets, cfg, start_node=1)
        out = []
        for k in range(8):
            nav.finish(tick := nav.begin(frames[k], moved=moved), nav.sample_waypoints(tick.cond, tick.seed))
            out.append(nav.closest)
        return out

    driven = closest_nodes("odometry", 0.25)
    assert driven == sorted(driven), "progress never runs backwards on flat readings"
    assert driven[-1] == 1 + 4, "8 ticks x 0.25 m = 2 m = 4 nodes"
    assert closest_nodes("odometry", 0.0) == [1] * 8
    assert closest_nodes("argmin", 0.25)[0] == 0, "argmin on equal distances: the window's first node"
    with pytest.raises(VnmConfigError, match="localizer"):
        NavigatorConfig(localizer="kalman")
    with pytest.raises(VnmConfigError, match="filter_"):
        NavigatorConfig(filter_tau=0.0)
