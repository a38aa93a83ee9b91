"""Artefact contracts round-trip: what a writer puts in an MCAP, the kind's reader gives back typed, and a reader
refuses a file without the kind's topics or metadata with one clear error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.artefacts import camera, episodes, explore, targets, trackdata
from pipeline.errors import InputError
from pipeline.geometry import pose2d_to_matrix
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter
from pipeline.io.schemas import pb

RNG = np.random.default_rng(0)
K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 18.0], [0.0, 0.0, 1.0]])


def _images(n: int) -> np.ndarray:
    return RNG.integers(0, 255, size=(n, 36, 64, 3), dtype=np.uint8)


def test_explore_roundtrip(tmp_path: Path) -> None:
    rgb = _images(3)
    poses = [(0.1 * i, -0.2 * i, 0.3 * i) for i in range(3)]
    with McapWriter(tmp_path / "explore.mcap") as w:
        out = explore.ExploreWriter(w, "png")
        out.calibration(K, 64, 36)
        for i, (x, y, a) in enumerate(poses):
            T = pose2d_to_matrix(x, y, a)
            out.frame(i * 500_000_000, i, rgb[i], T, (x + 0.01, y, a), (x, y, a), 0.25, 0.1, segment=i // 2)
    with McapReader(tmp_path / "explore.mcap", explore.TOPICS) as r:
        db = explore.read_explore(r)
        bare = explore.read_explore(r, with_images=False)
        assert not explore.is_log(r)
    assert isinstance(db, explore.ExploreDB) and (db.images == rgb).all()  # PNG: lossless
    assert db.t_ns.tolist() == [0, 500_000_000, 1_000_000_000] and db.segment.tolist() == [0, 0, 1]
    np.testing.assert_allclose(db.pose_gt, poses)
    np.testing.assert_allclose(db.odom[:, 0], np.array(poses)[:, 0] + 0.01)
    np.testing.assert_allclose(db.T_world_cam[2], pose2d_to_matrix(*poses[2]), atol=1e-9)
    np.testing.assert_allclose(db.K, K)
    assert (db.width, db.height) == (64, 36)
    assert bare.rgb is None
    with pytest.raises(ValueError, match="without images"):
        _ = bare.images


def test_episodes_and_calibration_roundtrip(tmp_path: Path) -> None:
    starts, goals = _images(2), _images(2)
    with McapWriter(tmp_path / "episodes.mcap") as w:
        camera.write_calibration(w, K, 64, 36)
        for i in range(2):
            ep = pb.Episode(index=i, start=pb.Pose2D(x=i, y=0.0, yaw=0.1), goal=pb.Pose2D(x=i + 2.0, y=1.0, yaw=0.0),
                            geodesic_m=2.5, euclidean_m=2.2)
            episodes.write_episode(w, ep, starts[i], goals[i])
    with McapReader(tmp_path / "episodes.mcap", episodes.TOPICS) as r:
        eps = episodes.read_episodes(r)
        got = {role: episodes.read_images(r, role) for role in episodes.ROLES}
        k, width, height = camera.read_calibration(r)
    assert [(e.index, e.goal.x, e.timestamp.seconds) for e in eps] == [(0, 2.0, 0), (1, 3.0, 1)]
    assert (got["start"][1] == starts[1]).all() and (got["goal"][0] == goals[0]).all()
    np.testing.assert_allclose(k, K)
    assert (width, height) == (64, 36)


def test_targets_roundtrip_and_info(tmp_path: Path) -> None:
    views = _images(3)
    goal_msg = fx.compressed_image(fx.encode_png(views[2]), "png", 0, "episode/0")
    poses = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.1]])
    with McapWriter(tmp_path / "targets.mcap") as w:
        targets.write_plan(w, 0, poses, True, "", "oracle", world=poses + 1.0)
        targets.write_rendered(w, 0, views[:2])
        targets.write_goal(w, 0, 2, goal_msg)
        targets.write_plan(w, 1, np.zeros((0, 3)), False, "goal unreachable", "oracle")
        targets.write_info(w, targets.TargetsInfo(method="oracle", storage_bytes=123))
    with McapReader(tmp_path / "targets.mcap") as r:
        seqs = targets.read_targets(r)
        info = targets.read_info(r)
        final = targets.final_nodes(r)
    assert info == targets.TargetsInfo(method="oracle", storage_bytes=123)
    assert seqs[0].ok and (seqs[0].images == views).all() and np.allclose(seqs[0].poses, poses)
    assert not seqs[1].ok and seqs[1].reason == "goal unreachable" and len(seqs[1].images) == 0
    assert final == {0: (1.5, 1.0)}  # the world-frame last node; episode 1 has none


def test_targets_without_info_is_one_clear_error(tmp_path: Path) -> None:
    with McapWriter(tmp_path / "old.mcap") as w:
        targets.write_plan(w, 0, np.zeros((1, 3)), True, "", "oracle")
    with McapReader(tmp_path / "old.mcap") as r, pytest.raises(InputError, match="gsplatvnm.targets"):
        targets.read_info(r)


def test_trackdata_roundtrip(tmp_path: Path) -> None:
    n, t = 4, 3
    data = trackdata.TrackData(
        frames=_images(n), poses=RNG.normal(size=(n, 3)), episode=np.array([0, 0, 1, 1], np.int32),
        actions=RNG.normal(size=(n, 8, 2)).astype(np.float32), target_steps=RNG.normal(size=(n, 2)).astype(np.float32),
        target_passed=RNG.random((n, 2)) > 0.5, target_images=_images(t), target_poses=RNG.normal(size=(t, 3)),
        target_episode=np.array([0, 1, 1], np.int32))

    def path(rel: str) -> Path:
        return tmp_path / rel

    with McapWriter(tmp_path / "trackdata.mcap") as w:
        trackdata.write_tracks(path, w, data)
        w.write("/trackdata/summary", pb.Scalars(values={"frames": float(n)}), 0)
    with McapReader(tmp_path / "trackdata.mcap", trackdata.TOPICS) as r:
        back = trackdata.read_tracks(r)
    for name in trackdata.ARRAYS:
        a, b = getattr(data, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    (tmp_path / "actions.npy").write_bytes(b"not an array")
    with McapReader(tmp_path / "trackdata.mcap", trackdata.TOPICS) as r, pytest.raises(InputError, match="actions"):
        trackdata.read_tracks(r)


def test_a_reader_names_the_missing_topic(tmp_path: Path) -> None:
    with McapWriter(tmp_path / "x.mcap") as w:
        camera.write_calibration(w, K, 64, 36)
    with pytest.raises(InputError, match="required topic '/camera/image' is missing"):
        McapReader(tmp_path / "x.mcap", explore.TOPICS)
