"""Recorded robot logs in: ROS 1 bags, ROS 2 bags (sqlite3 or MCAP) and Foxglove-protobuf MCAPs.

One entry point, :func:`read_log`: it detects the format, picks (or takes the named) camera, camera-info and
odometry topics, samples the frames at ``period_s`` and interpolates the odometry at their stamps. The
``explore`` stage turns the result into an explore artefact (``-p log=robot.mcap``), so that sfm, splat and
the rest run on a real robot's images.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.ingest.errors import LogConfigError, LogError
from pipeline.ingest.model import Intrinsics, LogConfig, RecordedLog


def log_kind(path: Path) -> str:
    """``ros1``, ``ros2`` or ``foxglove`` by the path and, for an MCAP, its schema encodings.

    Raises:
        LogError: no such file, or not a format read here.
    """
    if not path.exists():
        raise LogError(f"{path}: log not found")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "ros2"
        raise LogError(f"{path}: a folder without metadata.yaml is not a ROS 2 bag")
    suffix = path.suffix.lower()
    if suffix == ".bag":
        return "ros1"
    if suffix == ".db3":
        return "ros2"
    if suffix == ".mcap":
        from mcap.reader import make_reader

        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception as e:  # noqa: BLE001 - the mcap library raises many kinds: one line
            raise LogError(f"{path}: truncated or corrupt MCAP ({type(e).__name__}: {str(e)[:120]})") from None
        encodings = {s.encoding for s in summary.schemas.values()} if summary is not None else set()
        if encodings & {"ros2msg", "ros2idl"}:
            return "ros2"
        if "protobuf" in encodings:
            return "foxglove"
        raise LogError(f"{path}: MCAP schema encodings {sorted(encodings) or 'none'}: neither ROS 2 (ros2msg) nor "
                       "Foxglove protobuf")
    raise LogError(f"{path}: unknown log format '{suffix}' (a ROS 1 .bag, a ROS 2 bag folder / .db3 / .mcap, or a "
                   "Foxglove-protobuf .mcap)")


def read_log(path: str | Path, cfg: LogConfig | None = None) -> RecordedLog:
    """Read and sample a recorded log (see :class:`LogConfig`).

    Raises:
        LogError: unreadable log, no image / camera info / odometry topic, unknown encoding (one line naming
            the file and topic).
        LogConfigError: a named topic that the log does not have.
    """
    p = Path(path)
    cfg = cfg or LogConfig()
    kind = log_kind(p)
    if kind == "foxglove":
        from pipeline.ingest.foxglove import read_foxglove

        return read_foxglove(p, cfg)
    from pipeline.ingest.ros import read_ros

    return read_ros(p, cfg)


__all__ = ["Intrinsics", "LogConfig", "LogConfigError", "LogError", "RecordedLog", "log_kind", "read_log"]
