"""Training-sample construction (labels, negatives, masks) and the GNM layout importer."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from pipeline.vnm.dataset import (
    DatasetConfig,
    NomadDataset,
    TrackDataset,
    TrackSequence,
    Trajectory,
    load_gnm_dataset,
    to_local,
)
from pipeline.vnm.errors import DatasetError, InputShapeError
from pipeline.vnm.images import normalize_images, preprocess, resize_images


def straight(n: int, yaw: float, name: str, value: int) -> Trajectory:
    """Constant-heading drive, 0.1 m per frame; frame i is a flat image of brightness value + i."""
    d = np.array([np.cos(yaw), np.sin(yaw)])
    pos = np.arange(n)[:, None] * 0.1 * d + np.array([1.0, -2.0])
    poses = np.concatenate([pos, np.full((n, 1), yaw)], axis=1)
    imgs = np.stack([np.full((16, 16, 3), value + i, dtype=np.uint8) for i in range(n)])
    return Trajectory(imgs, poses, metric_waypoint_spacing=0.1, name=name)


def test_labels_context_and_masks() -> None:
    trajs = [straight(30, np.pi / 2, "a", 0), straight(30, 0.0, "b", 100)]
    cfg = DatasetConfig(image_size=(16, 16))
    ds = NomadDataset(trajs, cfg)
    # curr in [3, 30 - 8) per trajectory
    assert len(ds) == 2 * (30 - 8 - 3)
    rng = np.random.default_rng(0)
    seen_neg = seen_pos = 0
    for i in range(len(ds)):
        obs, goal, actions, dist, mask, neg = ds.get(i, rng)
        ti, curr, max_off = ds.index[i]
        assert max_off == min(20, 29 - curr)
        # waypoints: 1..8 units straight ahead in the robot frame, whatever the world heading
        assert np.allclose(actions, np.stack([np.arange(1, 9), np.zeros(8)], 1), atol=1e-9)
        # context: frames curr-3 .. curr, oldest first
        base = 100 * ti
        assert obs.shape == (12, 16, 16)
        assert [int(obs[3 * k, 0, 0]) for k in range(4)] == [base + curr - 3 + k for k in range(4)]
        g = int(goal[0, 0, 0])
        if neg:
            seen_neg += 1
            assert dist == 20.0 and mask == 0.0
            assert (g >= 100) != (ti == 1)  # negatives come from the other trajectory
        else:
            seen_pos += 1
            assert g - base == curr + int(dist) and 1 <= dist <= max_off
            assert mask == float(3 < dist < 20)
    assert seen_neg > 0 and seen_pos > 0
    batch = ds.batch(np.arange(5), np.random.default_rng(1))
    assert batch.obs.shape == (5, 12, 16, 16) and batch.goal.shape == (5, 3, 16, 16)
    assert (
        batch.actions.shape == (5, 8, 2) and batch.distance.shape == (5,) and batch.action_mask.shape == (5,)
    )
    assert torch.allclose(
        batch.obs[0, :3], normalize_images(resize_images(trajs[0].images[0:1], (16, 16)))[0]
    )


def test_labels_when_robot_stops_and_turns() -> None:
    # Robot stops and turns in place at the end: later labels stay at the stop position.
    n = 14
    poses = np.zeros((n, 3))
    poses[:, 0] = np.minimum(np.arange(n), 10) * 0.1
    poses[:, 2] = np.where(np.arange(n) > 10, 1.0, 0.0)
    t = Trajectory(np.zeros((n, 8, 8, 3), np.uint8), poses, 0.1)
    ds = NomadDataset([t], DatasetConfig(image_size=(8, 8), negative_mining=False))
    _, _, actions, _, _, _ = ds.get(len(ds) - 1, np.random.default_rng(0))  # curr = 5
    assert np.allclose(actions[:, 0], [1, 2, 3, 4, 5, 5, 5, 5])
    assert np.allclose(to_local(np.array([[0.0, 1.0]]), np.zeros(2), np.pi / 2), [[1.0, 0.0]])


def test_dataset_errors() -> None:
    with pytest.raises(DatasetError, match="poses"):
        Trajectory(np.zeros((5, 8, 8, 3), np.uint8), np.zeros((4, 3)), 0.1, name="x")
    with pytest.raises(DatasetError, match="no samples"):
        NomadDataset([straight(8, 0.0, "short", 0)], DatasetConfig(image_size=(16, 16)))


def write_gnm(root: Path, name: str, n: int, seed: int, yaw_2d: bool) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = root / name
    d.mkdir(parents=True)
    pos = np.cumsum(rng.normal(0, 0.1, (n, 2)), axis=0)
    yaw = rng.uniform(-np.pi, np.pi, (n, 1) if yaw_2d else (n,))
    with (d / "traj_data.pkl").open("wb") as f:
        pickle.dump({"position": pos, "yaw": yaw}, f)
    for i in range(n):
        img = np.full((12, 16, 3), (10 * i) % 250, np.uint8)
        img[:, :, 1] = seed * 40
        Image.fromarray(img).save(d / f"{i}.jpg", quality=95)
    return pos, yaw.reshape(-1)


def test_gnm_importer(tmp_path: Path) -> None:
    pa, ya = write_gnm(tmp_path, "traj_a", 12, 1, yaw_2d=True)
    pb, yb = write_gnm(tmp_path, "traj_b", 9, 2, yaw_2d=False)
    (tmp_path / "notes").mkdir()  # a folder without traj_data.pkl is ignored
    trajs = load_gnm_dataset(tmp_path, metric_waypoint_spacing=0.25)
    assert [t.name for t in trajs] == ["traj_a", "traj_b"]
    assert np.allclose(trajs[0].poses[:, :2], pa) and np.allclose(trajs[0].poses[:, 2], ya)
    assert np.allclose(trajs[1].poses[:, 2], yb)
    assert trajs[0].images.shape == (12, 12, 16, 3)
    assert abs(int(trajs[0].images[5, 0, 0, 0]) - 50) <= 3 and abs(int(trajs[1].images[0, 0, 0, 1]) - 80) <= 3
    split = tmp_path / "traj_names.txt"
    split.write_text("traj_b\n")
    assert [t.name for t in load_gnm_dataset(tmp_path, 0.25, split_file=split)] == ["traj_b"]
    (tmp_path / "traj_b" / "4.jpg").unlink()
    with pytest.raises(DatasetError, match="4.jpg"):
        load_gnm_dataset(tmp_path, 0.25)
    with pytest.raises(DatasetError, match="not found"):
        load_gnm_dataset(tmp_path / "missing", 0.25)


def test_preprocess_shapes_and_crop() -> None:
    img = np.zeros((90, 160, 3), np.uint8)
    img[:, :20] = 255  # left border only: removed by a 4:3 centre crop
    x = preprocess(img, (32, 24), crop_aspect=4 / 3)
    assert x.shape == (1, 3, 24, 32) and x.dtype == torch.float32
    assert torch.allclose(x, preprocess(np.zeros((90, 160, 3), np.uint8), (32, 24), 4 / 3))
    assert not torch.allclose(
        preprocess(img, (32, 24)), preprocess(np.zeros((90, 160, 3), np.uint8), (32, 24))
    )


def test_cached_features_give_the_same_samples_as_images() -> None:
    trajs = [straight(30, np.pi / 2, "a", 0), straight(30, 0.0, "b", 100)]
    cfg = DatasetConfig(image_size=(16, 16))
    plain, cached = NomadDataset(trajs, cfg), NomadDataset(trajs, cfg)

    def extract(x: torch.Tensor) -> torch.Tensor:  # a deterministic per-frame "trunk": 2 channels, 4x4
        return torch.nn.functional.avg_pool2d(x, 4)[:, :2]

    cached.use_features(extract)
    idx = np.arange(0, len(plain), 3)
    a, b = plain.batch(idx, np.random.default_rng(5)), cached.batch(idx, np.random.default_rng(5))
    n = cfg.context_size + 1
    assert b.obs.shape == (len(idx), 2 * n, 4, 4) and b.goal.shape == (len(idx), 2, 4, 4)
    frames = torch.cat(torch.split(a.obs, 3, dim=1), dim=0)
    expect = extract(frames).reshape(n, len(idx), 2, 4, 4).transpose(0, 1).flatten(1, 2)
    assert torch.allclose(b.obs, expect, atol=1e-2)  # float16 cache
    assert torch.allclose(b.goal, extract(a.goal), atol=1e-2)
    assert torch.equal(a.actions, b.actions) and torch.equal(a.distance, b.distance)


def _track(name: str, t: int = 6, m: int = 4, seed: int = 0) -> TrackSequence:
    rng = np.random.default_rng(seed)
    steps = np.array([[4.0 * (k + 1) - i for k in range(m)] for i in range(t)])
    steps[:, -1] = 30.0  # beyond max_dist_cat: never drawn while a nearer target exists
    passed = np.zeros((t, m), bool)
    passed[:, 0] = steps[:, 0] < 1.5  # pretend the first target is behind late in the drive
    return TrackSequence(frames=rng.integers(0, 255, (t, 20, 24, 3), dtype=np.uint8),
                         actions=np.tile(np.linspace(0.125, 1.0, 8)[:, None] * [1.0, 0.0], (t, 1, 1)),
                         target_steps=steps, target_passed=passed,
                         target_images=rng.integers(0, 255, (m, 20, 24, 3), dtype=np.uint8),
                         metric_waypoint_spacing=0.125, name=name)


def test_track_dataset_labels_from_the_expert() -> None:
    cfg = DatasetConfig(context_size=3, image_size=(24, 20))
    ds = TrackDataset([_track("a"), _track("b", seed=1)], cfg, negative_prob=0.25)
    assert len(ds) == 12
    rng = np.random.default_rng(0)
    seen_neg = seen_pos = 0
    for _ in range(200):
        i = int(rng.integers(0, len(ds)))
        obs, goal, act, dist, mask, neg = ds.get(i, rng)
        ti, t = ds.index[i]
        assert obs.shape == (12, 20, 24) and goal.shape == (3, 20, 24)
        assert act[:, 0] == pytest.approx(np.arange(1, 9)), "actions in spacing units (0.125 m)"
        if neg:
            seen_neg += 1
            assert dist == cfg.max_dist_cat and mask == 0.0
            assert not any(torch.equal(goal, g) for g in ds._targets[ti]), "a negative comes from another drive"
            continue
        seen_pos += 1
        k = next(k for k, g in enumerate(ds._targets[ti]) if torch.equal(goal, g))
        assert k != 3, "a target beyond max_dist_cat is not drawn while nearer ones exist"
        assert dist == pytest.approx(min(ds.tracks[ti].target_steps[t, k], cfg.max_dist_cat))
        assert mask == (0.0 if ds.tracks[ti].target_passed[t, k] else 1.0)
    assert 20 < seen_neg < 90 and seen_pos > 100
    # The first frames' context repeats the first frame (as the navigator fills its queue).
    obs0, *_ = ds.get(0, rng)
    assert torch.equal(obs0[:3], obs0[9:]) and torch.equal(obs0[:3], ds._frames[0][0])
    with pytest.raises(DatasetError, match="inconsistent"):
        TrackSequence(frames=np.zeros((3, 4, 4, 3), np.uint8), actions=np.zeros((2, 8, 2)),
                      target_steps=np.zeros((3, 1)), target_passed=np.zeros((3, 1), bool),
                      target_images=np.zeros((1, 4, 4, 3), np.uint8), metric_waypoint_spacing=0.125)



def test_stop_labels_away_from_the_goal_get_no_action_loss() -> None:
    tr = _track("a", t=6)
    actions = tr.actions.copy()
    actions[1:3] = 0.0  # blocked mid-path: the expert's waypoints are a stop
    actions[5] = 0.0  # at the goal: a real stop
    steps = tr.target_steps.copy()
    steps[:, -1] = [20.0, 19.0, 18.0, 10.0, 5.0, 0.5]
    stuck = TrackSequence(frames=tr.frames, actions=actions, target_steps=steps, target_passed=tr.target_passed,
                          target_images=tr.target_images, metric_waypoint_spacing=0.125, name="stuck")
    cfg = DatasetConfig(context_size=3, image_size=(24, 20))
    rng = np.random.default_rng(0)
    for stop_m, masked in ((0.0, set()), (0.05, {1, 2})):
        ds = TrackDataset([stuck], cfg, negative_prob=0.0, stuck_stop_m=stop_m)
        for t in range(6):
            for _ in range(10):
                *_, mask, _ = ds.get(t, rng)
                if t in masked:
                    assert mask == 0.0, f"state {t}: a stop label short of the goal is masked"
                elif mask == 0.0:
                    assert stuck.target_passed[t].any(), f"state {t}: masked only behind a passed target"
        # the goal's stop (state 5) keeps its action loss whenever its target is ahead
        assert any(ds.get(5, rng)[4] == 1.0 for _ in range(20))


def test_track_sequence_from_a_recorded_episode() -> None:
    from pipeline.sim.tracks import TrackEpisode

    t = _track("a")
    ep = TrackEpisode(frames=t.frames, poses=np.zeros((len(t), 3)), actions=t.actions, target_steps=t.target_steps,
                      target_passed=t.target_passed, target_images=t.target_images,
                      target_poses=np.zeros((len(t.target_images), 3)))
    seq = TrackSequence.from_episode(ep, 0.125, name="ep0")
    assert seq.name == "ep0" and seq.metric_waypoint_spacing == 0.125 and len(seq) == len(t)
    for k in ("frames", "actions", "target_steps", "target_passed", "target_images"):
        assert getattr(seq, k) is getattr(ep, k), f"{k} is shared, not copied"
    with pytest.raises(DatasetError, match="inconsistent"):
        TrackSequence.from_episode(TrackEpisode(**{**vars(ep), "actions": ep.actions[1:]}), 0.125)

def test_splat_like_degradation_and_degraded_goals() -> None:
    from pipeline.vnm.images import degrade_like_splat

    rng = np.random.default_rng(0)
    x = np.zeros((3, 36, 64, 3), np.uint8)
    x[:, :, ::4] = 255  # fine vertical stripes: detail a blurry render loses
    assert np.array_equal(degrade_like_splat(x, rng, strength=0.0), x)
    mild, strong = degrade_like_splat(x, np.random.default_rng(1), 0.3), degrade_like_splat(x, np.random.default_rng(1))
    assert mild.shape == strong.shape == x.shape and mild.dtype == np.uint8

    def err(a: np.ndarray) -> float:
        return float(np.mean((a.astype(float) - x) ** 2))

    assert 0 < err(mild) < err(strong)
    with pytest.raises(InputShapeError):
        degrade_like_splat(x[0], rng)
    cfg = DatasetConfig(context_size=3, image_size=(24, 20))
    ds = TrackDataset([_track("a"), _track("b", seed=1)], cfg, negative_prob=0.0, degraded_prob=0.5, seed=3)
    kinds = {"clean": 0, "degraded": 0}
    for _ in range(100):
        i = int(rng.integers(0, len(ds)))
        _, goal, *_ = ds.get(i, rng)
        ti = ds.index[i][0]
        clean = any(torch.equal(goal, g) for g in ds._targets[ti])
        kinds["clean" if clean else "degraded"] += 1
        assert clean or any(torch.equal(goal, g) for g in ds._degraded[ti])
    assert kinds["clean"] > 25 and kinds["degraded"] > 25


def test_mirrored_samples_flip_the_images_and_the_lateral_waypoints() -> None:
    cfg = DatasetConfig(context_size=3, image_size=(24, 20))
    tracks = [_track("a"), _track("b", seed=1)]
    for tr in tracks:
        tr.actions[..., 1] = 0.3 * tr.actions[..., 0]  # waypoints that veer left
    plain = TrackDataset(tracks, cfg, negative_prob=0.0, flip_prob=0.0)
    mixed = TrackDataset(tracks, cfg, negative_prob=0.0, flip_prob=0.5)
    # flip_prob = 0 draws nothing extra: the samples are those of the default dataset.
    a, b = plain.batch(np.arange(12), np.random.default_rng(4)), TrackDataset(tracks, cfg, negative_prob=0.0).batch(
        np.arange(12), np.random.default_rng(4))
    assert torch.equal(a.obs, b.obs) and torch.equal(a.goal, b.goal) and torch.equal(a.actions, b.actions)
    rng = np.random.default_rng(0)
    seen = {False: 0, True: 0}
    for _ in range(100):
        i = int(rng.integers(0, len(mixed)))
        obs, goal, act, dist, mask, _neg = mixed.get(i, rng)
        ti, t = mixed.index[i]
        flipped = bool(act[-1, 1] < 0)
        seen[flipped] += 1
        assert act[:, 1] == pytest.approx((-0.3 if flipped else 0.3) * act[:, 0])
        frames, targets = plain._frames[ti], plain._targets[ti]
        want = frames[t].flip(-1) if flipped else frames[t]
        assert torch.equal(obs[-3:], want), "the current frame, mirrored with its label"
        assert any(torch.equal(goal, g.flip(-1) if flipped else g) for g in targets), "the goal mirrored with it"
    assert seen[False] > 25 and seen[True] > 25
    # Cached features: the mirror images are encoded too (features of the flipped frames, not flipped features).
    def extract(x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.avg_pool2d(x, 4)[:, :2] + x[:, :2, ::4, ::4]  # not flip-equivariant in general

    mixed.use_features(extract)
    assert mixed._mirror is not None
    from pipeline.vnm.images import normalize_images

    expect = extract(normalize_images(plain._frames[1].flip(-1)))
    assert torch.allclose(mixed._mirror[0][1].float(), expect, atol=1e-2)
