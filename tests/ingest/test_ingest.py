"""Real-log ingestion: ROS 1 / ROS 2 (MCAP, sqlite3) bags and Foxglove MCAPs become explore artefacts that sfm
maps; bad logs fail in one line naming the file and topic."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.artefacts.explore import TOPICS as EXPLORE_TOPICS
from pipeline.artefacts.explore import read_explore
from pipeline.cli import main
from pipeline.core.cache import Cache
from pipeline.geometry import camera_pose
from pipeline.ingest import LogConfig, LogError, read_log
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb
from tests.conftest import show_manifest
from tests.ingest.robot_logs import write_log

SIM = ["-p", "env=tiny", "-p", "db_size=40", "-p", "explore.frontier.initial_spin=false"]


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    cache = tmp_path_factory.mktemp("sim")
    assert main(["run", "explore", *SIM, "--cache", str(cache)]) == 0
    art = next(a for a in Cache(cache).iter_artefacts() if a.stage == "explore")
    with McapReader(art.mcap) as r:
        return art.mcap, read_explore(r)


def _ingest(log: Path, cache: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> dict[str, Any]:
    args = ["-p", f"log={log}", "-p", "db_size=40", *extra]
    assert main(["run", "explore", *args, "--cache", str(cache)]) == 0
    with McapReader(Path(show_manifest("explore", cache, args, capsys)["artefact"]), EXPLORE_TOPICS) as r:
        assert r.metadata()["gsplatvnm.log"]["ground_truth"].startswith("none")
        return read_explore(r)


@pytest.mark.parametrize(("fmt", "kw"), [
    ("ros2-mcap", {}),                                     # CompressedImage, Odometry, camera mount on /tf_static
    ("ros2-sqlite3", {"image": "raw", "odom": "tf"}),      # raw bgr8 Image, odometry from TF odom -> base_link
    ("ros1", {"image": "raw", "encoding": "rgb8", "mount": False}),  # no mount: level camera at cam_height
])
def test_a_robot_bag_becomes_the_explore_artefact_it_was_recorded_from(
        sim: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str], fmt: str,
        kw: dict[str, Any]) -> None:
    _, ex = sim
    log = write_log(tmp_path / ("log.bag" if fmt == "ros1" else "bag"), ex, fmt, **kw)
    got = _ingest(log, tmp_path / "c", capsys)
    assert got.rgb.shape == ex.rgb.shape, "4 Hz camera sampled at 0.5 s: the 40 DB frames"
    assert np.array_equal(got.t_ns, ex.t_ns), "the DB clock starts at the first frame"
    assert np.allclose(got.odom, ex.odom, atol=1e-9) and np.allclose(got.K, ex.K)
    # A log's world is its odometry frame: the camera poses are the odometry's, through the mount.
    expect = np.stack([camera_pose(x, y, yaw, 0.4) for x, y, yaw in ex.odom])
    assert np.allclose(got.T_world_cam, expect, atol=1e-9), "camera poses from odometry + mount"
    assert np.allclose(got.pose_gt, ex.odom, atol=1e-9), "no ground truth in a log: pose_gt is odometry"
    assert np.abs(got.rgb.astype(int) - ex.rgb).mean() < 1.0, "the same frames (up to a JPEG re-encoding)"


def test_a_foxglove_mcap_and_the_ros2_bag_file_itself_are_read(sim: tuple[Path, dict[str, Any]],
                                                               tmp_path: Path) -> None:
    path, ex = sim
    fox = read_log(path, LogConfig(max_frames=40))
    assert fox.kind == "foxglove" and fox.odom_topic == "/odom" and len(fox.rgb) == 40
    assert np.allclose(fox.odom, ex.odom, atol=1e-9)
    bag = write_log(tmp_path / "bag", ex, "ros2-mcap")
    inner = read_log(bag / "bag.mcap", LogConfig(max_frames=10, start_s=2.0))
    assert inner.kind == "ros2" and len(inner.rgb) == 10
    assert inner.t_ns[0] - int(ex.t_ns[0]) - 1_700_000_000_000_000_000 == 2_000_000_000, "start_s skips 2 s"


def test_from_a_ros2_bag_and_two_of_its_images_to_a_topomap(sim: tuple[Path, dict[str, Any]], tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """sfm maps the log in metres; the start and goal images (two frames of the log) are localised in its splat,
    the path planned and the views rendered; export writes the topomap folder and the poses."""
    import csv

    from PIL import Image

    _, ex = sim
    log = write_log(tmp_path / "bag", ex, "ros2-mcap")
    for role, k in (("start", 3), ("goal", 30)):
        Image.fromarray(ex.rgb[k]).save(tmp_path / f"{role}.png")
    cache = tmp_path / "c"
    args = ["-p", f"log={log}", "-p", "db_size=40", "-p", f"episodes.start_image={tmp_path / 'start.png'}",
            "-p", f"episodes.goal_image={tmp_path / 'goal.png'}", "-p", "method=gsplatvnm",
            "-p", "splat.train.iterations=200", "-p", "splat.train.cap_max=3000", "-p", "localize.search.n_trials=40",
            "-p", "sfm.colmap.num_threads=1"]  # repeatable SfM (see tests/stages/test_nav_stages.py)
    capsys.readouterr()
    assert main(["run", "targets", *args, "--cache", str(cache)]) == 0
    assert "vs odometry: ATE" in capsys.readouterr().err, "a log's sfm is compared with its odometry, not a truth"
    assert "scene" not in {a.stage for a in Cache(cache).iter_artefacts()}, "no scene for a log"
    with McapReader(Path(show_manifest("sfm", cache, args, capsys)["artefact"])) as r:
        st = r.first("/sfm/stats", pb.SfmStats)
    assert st.num_registered / st.num_images >= 0.9 and st.scale_error_rel < 0.05
    assert main(["export", "targets", *args, "--cache", str(cache), str(tmp_path / "out")]) == 0
    with open(tmp_path / "out" / "poses.csv") as f:
        rows = list(csv.DictReader(f))
    views = sorted((tmp_path / "out" / "episode-0").glob("*.png"), key=lambda p: int(p.stem))
    assert len(views) == len(rows) >= 2 and [p.stem for p in views] == [r["index"] for r in rows]
    assert rows[-1]["kind"] == "goal" and rows[-1]["x_m"] == "" and all(r["kind"] == "view" for r in rows[:-1])
    # The last rendered view is where the plan ends: near the goal frame's odometry pose (the truth here).
    end = np.array([float(rows[-2]["x_m"]), float(rows[-2]["y_m"])])
    assert np.linalg.norm(end - ex.odom[30, :2]) < 0.6


def test_the_log_file_is_in_the_key(sim: tuple[Path, dict[str, Any]], tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    _, ex = sim
    log = write_log(tmp_path / "log.bag", ex, "ros1", mount=False)
    cache = tmp_path / "c"
    _ingest(log, cache, capsys)
    log.unlink()
    flipped = dataclasses.replace(ex, rgb=ex.rgb[:, ::-1].copy())
    write_log(log, flipped, "ros1", mount=False)  # another recording, same name
    again = _ingest(log, cache, capsys)
    assert np.abs(again.rgb.astype(int) - ex.rgb[:, ::-1]).mean() < 3.0
    assert len([a for a in Cache(cache).iter_artefacts() if a.stage == "explore"]) == 2


@pytest.mark.parametrize(("kw", "extra", "message"), [
    ({"image": "raw", "encoding": "yuv422"}, [], "unknown image encoding 'yuv422'"),
    ({}, ["-p", "log.image_topic=/front/image"], "log.image_topic: topic '/front/image' is not in"),
    ({}, ["-p", "log.odom_topic=/camera/camera_info"], "is sensor_msgs/msg/CameraInfo, not odometry"),
    ({}, ["-p", "width=320", "-p", "height=240"], "has not the aspect of the log's"),
])
def test_bad_logs_fail_in_one_line(sim: tuple[Path, dict[str, Any]], tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str], kw: dict[str, Any], extra: list[str],
                                   message: str) -> None:
    _, ex = sim
    log = write_log(tmp_path / "bag", ex, "ros2-sqlite3", **kw)
    cache = tmp_path / "c"
    rc = main(["run", "explore", "-p", f"log={log}", *extra, "--cache", str(cache)])
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.startswith("error")]
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert not any(Cache(cache).iter_artefacts()), "nothing published"


def test_a_log_without_odometry_or_camera_names_what_is_missing(sim: tuple[Path, dict[str, Any]],
                                                                tmp_path: Path) -> None:
    _, ex = sim
    log = write_log(tmp_path / "bag", ex, "ros2-sqlite3", odom="tf", mount=False)
    with pytest.raises(LogError, match=r"bag: no odometry: no Odometry topic and no TF map -> base_link "
                                        r"\(dynamic transforms: odom->base_link"):
        read_log(log, LogConfig(base_frame="base_link", odom_frame="map"))
    bare = write_log(tmp_path / "bare", ex, "ros2-mcap", odom="none", mount=False)
    with pytest.raises(LogError, match="bare: no odometry: neither an Odometry topic nor TF"):
        read_log(bare)
    with pytest.raises(LogError, match="log not found"):
        read_log(tmp_path / "missing.bag")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(LogError, match="unknown log format '.txt'"):
        read_log(tmp_path / "x.txt")
    (tmp_path / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 50)
    with pytest.raises(LogError, match="broken.mcap: truncated or corrupt MCAP"):
        read_log(tmp_path / "broken.mcap")


@pytest.mark.parametrize(("files", "message"), [
    ({"start_image": "a.png"}, "start_image and goal_image go together"),
    ({"start_image": "a.png", "goal_image": "missing.png"}, "episodes.goal_image: "),
    ({"start_image": "a.png", "goal_image": "notes.txt"}, "does not decode as an image"),
    ({"start_image": "a.png", "goal_image": "square.png"}, "not of the aspect of width x height"),
])
def test_bad_start_or_goal_images_fail_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                    files: dict[str, str], message: str) -> None:
    from PIL import Image

    Image.fromarray(np.zeros((180, 320, 3), np.uint8)).save(tmp_path / "a.png")
    Image.fromarray(np.zeros((100, 100, 3), np.uint8)).save(tmp_path / "square.png")
    (tmp_path / "notes.txt").write_text("not an image")
    params = [a for k, v in files.items() for a in ("-p", f"episodes.{k}={tmp_path / v}")]
    rc = main(["run", "episodes", *params, "--cache", str(tmp_path / "c")])
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.startswith("error")]
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert not any(Cache(tmp_path / "c").iter_artefacts())


def test_a_ros1_bag_goes_to_a_splat(sim: tuple[Path, dict[str, Any]], tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    _, ex = sim
    log = write_log(tmp_path / "robot.bag", ex, "ros1", mount=False)
    args = ["-p", f"log={log}", "-p", "db_size=40", "-p", "splat.train.iterations=150",
            "-p", "splat.train.cap_max=2000"]
    assert main(["run", "splat", *args, "--cache", str(tmp_path / "c")]) == 0
    with McapReader(Path(show_manifest("splat", tmp_path / "c", args, capsys)["artefact"])) as r:
        info = r.first("/splat/info", pb.SplatInfo)
        assert r.sidecar("splat.ply").stat().st_size > 10_000
    assert info.num_gaussians > 100 and info.heldout_psnr > 15.0
