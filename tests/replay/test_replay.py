"""pipeline replay: the .rrd verifies with Rerun and holds the expected entity paths."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np

from pipeline.cli import main
from pipeline.geometry import camera_pose, intrinsics_from_fov
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.schemas import pb
from pipeline.replay import rerun_exe


def _artefact(path: Path) -> Path:
    rng = np.random.default_rng(0)
    K = intrinsics_from_fov(32, 18, 120.0)
    with McapWriter(path, {"stage": "explore"}) as w:
        for i in range(4):
            t = i * 500_000_000
            w.write("/camera/image", fx.compressed_image(
                fx.encode_png(rng.integers(0, 255, (18, 32, 3)).astype(np.uint8)), "png", t, "camera"), t)
            w.write("/camera/calibration", fx.camera_calibration(K, 32, 18, t, "camera"), t)
            w.write("/tf", fx.frame_transform(camera_pose(0.2 * i, 0.0, 0.1 * i, 0.4), t, "world", "camera"), t)
            w.write("/robot", pb.RobotState(timestamp=timestamp(t), step=i, pose_gt=pb.Pose2D(x=0.2 * i), v=0.2), t)
            w.write("/train/curve", pb.Scalars(timestamp=timestamp(t), step=i, values={"loss": 1.0 / (i + 1)}), t)
        w.write("/episodes", pb.Episode(timestamp=timestamp(0), index=0, start=pb.Pose2D(x=0.0),
                                        goal=pb.Pose2D(x=1.0, y=1.0)), 0)
        w.write("/sfm/points", fx.point_cloud(rng.random((50, 3)), (rng.random((50, 3)) * 255).astype(np.uint8), 0,
                                              "world"), 0)
        w.write("/plan", pb.Plan(timestamp=timestamp(0), episode=0, poses=[pb.Pose2D(x=0.0), pb.Pose2D(x=1.0)]), 0)
    return path


def test_replay_rrd_verifies_and_has_entities(tmp_path: Path) -> None:
    src = _artefact(tmp_path / "explore.mcap")
    rrd = tmp_path / "out.rrd"
    assert main(["replay", str(src), "--save", str(rrd), "--cache", str(tmp_path / "c")]) == 0
    ver = subprocess.run([rerun_exe(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert ver.returncode == 0, ver.stdout + ver.stderr
    printed = subprocess.run([rerun_exe(), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120)
    assert printed.returncode == 0
    for entity in ("/world/explore/camera", "/world/explore/camera/image", "/world/explore/trajectory/camera",
                   "/world/explore/robot/path/0", "/metrics/explore/other/curve/loss", "/world/explore/sfm/points",
                   "/world/episode/0/start", "/world/episode/0/goal", "/world/episode/0/explore/plan"):
        assert f" - {entity} - " in printed.stdout, f"{entity} missing from the recording"


class _Recorder:
    """Collects what a replay logs (a RecordingStream with only the calls _replay_topic makes)."""

    def __init__(self) -> None:
        self.logged: list[tuple[str, object]] = []

    def set_time(self, *args: object, **kwargs: object) -> None:
        pass

    def reset_time(self) -> None:
        pass

    def log(self, path: str, obj: object, static: bool = False) -> None:
        self.logged.append((path, obj))


def test_rollout_paths_are_one_strip_per_episode_complete_and_decimated(tmp_path: Path) -> None:
    from pipeline.replay import TRAIL_EVERY, _Recording, _replay_topic, _State

    path = tmp_path / "rollout.mcap"
    steps = {0: 23, 1: 7}
    with McapWriter(path, {"stage": "rollout"}) as w:
        t = 0
        for ep, n in steps.items():
            for i in range(n):
                w.write("/rollout/steps", pb.RolloutStep(timestamp=timestamp(t), episode=ep, step=i,
                                                         pose_gt=pb.Pose2D(x=0.1 * i, y=float(ep))), t)
                t += 1
    rec = _Recorder()
    with McapReader(path) as r:
        _replay_topic(_State(r=_Recording(rec=rec), stage="m"), r, "/rollout/steps", "gsplatvnm.RolloutStep")
    for ep, n in steps.items():
        strips = [obj.strips.as_arrow_array().to_pylist()[0]  # type: ignore[attr-defined]
                  for p, obj in rec.logged if p == f"world/episode/{ep}/m/trajectory"]
        assert len(strips[-1]) == n, "the last strip logged is the whole episode"
        assert all(abs(y - ep) < 1e-9 for _, y, _ in strips[-1]), "episodes are not joined"
        assert len(strips) <= n // TRAIL_EVERY + 2


def _listening(ports: set[int]) -> dict[int, str]:
    """{port: local IPv4 address} of the TCP sockets listening on ``ports`` (from /proc/net/tcp)."""
    out = {}
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr_hex, port_hex = local.split(":")
        if state == "0A" and int(port_hex, 16) in ports:  # 0A: LISTEN
            out[int(port_hex, 16)] = ".".join(str(int(addr_hex[i:i + 2], 16)) for i in (6, 4, 2, 0))
    return out


def test_serve_listens_on_localhost_only_unless_told(tmp_path: Path) -> None:
    """`pipeline replay --serve`: the web viewer and its data port listen on 127.0.0.1 (Rerun's own default is
    0.0.0.0, every host on the network); --bind opts in, with a notice, and a bad address is refused."""
    import os
    import signal
    import socket
    import sys
    import time

    from pipeline.replay import viewer_command

    with socket.socket() as s:  # a free port pair
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    port = port if port < 65000 else 40000
    src = _artefact(tmp_path / "explore.mcap")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "replay", str(src), "--save", str(tmp_path / "x.rrd"),
                             "--serve", "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)  # its own process group: rerun and its viewer die with it
    try:
        seen: dict[int, str] = {}
        for _ in range(120):
            seen = _listening({port, port + 1})
            if len(seen) == 2 or proc.poll() is not None:
                break
            time.sleep(0.5)
        assert seen == {port: "127.0.0.1", port + 1: "127.0.0.1"}, seen
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    cmd = viewer_command(src, serve=True, port=port, bind="0.0.0.0")
    assert cmd[cmd.index("--bind") + 1] == "0.0.0.0" and cmd[cmd.index("--port") + 1] == str(port + 1)
    assert "--bind" not in viewer_command(src)  # the native viewer serves nothing
    assert main(["replay", str(src), "--save", str(tmp_path / "y.rrd"), "--serve", "--bind", "all"]) == 2
