"""The ``plan`` artefact: A* paths from the estimated start to the estimated goal, in the splat frame.

Topics: ``/plan/paths`` (one Plan per episode: ok/reason, length, poses 0.5 m apart), ``/plan/occupancy`` (the
clearance grid: 100 obstacle, 50 inflated, 0 free).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.schemas import pb

TOPICS = {"/plan/paths": "gsplatvnm.Plan", "/plan/occupancy": "foxglove.Grid"}


@dataclass(frozen=True)
class PlannedPath:
    """One episode's path: poses (M, 3) in the splat frame; ``ok`` False (and ``reason``) when none was found."""

    poses: NDArray[np.float64]
    ok: bool
    reason: str


def write_occupancy(w: McapWriter, cmap: Any, frame: str) -> None:
    """The clearance map as a grid in ``frame`` (the splat's): 100 obstacle, 50 inflated, 0 free."""
    grid = cmap.grid
    occ = np.where(cmap.obstacle, 100, np.where(cmap.occupied, 50, 0)).astype(np.uint8)
    w.write("/plan/occupancy", fx.grid_u8(occ, (grid.x_min, grid.y_min), grid.resolution, 0, frame), 0)


def write_path(w: McapWriter, episode: int, poses: NDArray[np.float64] | None, length_m: float = 0.0,
               reason: str = "") -> None:
    """One episode's A* path (``poses`` (M, 3), splat frame), or its failure (``poses`` None and the reason)."""
    t = episode * 1_000_000_000
    if poses is None:
        w.write("/plan/paths", pb.Plan(timestamp=timestamp(t), episode=episode, ok=False, reason=reason,
                                       method="astar"), t)
        return
    w.write("/plan/paths", pb.Plan(
        timestamp=timestamp(t), episode=episode, ok=True, method="astar", length_m=float(length_m),
        poses=[pb.Pose2D(x=float(x), y=float(y), yaw=float(a)) for x, y, a in poses]), t)


def plan_poses(msg: pb.Plan) -> NDArray[np.float64]:
    """The (M, 3) planar poses of a Plan message."""
    return np.array([[q.x, q.y, q.yaw] for q in msg.poses], dtype=np.float64).reshape(-1, 3)


def read_plans(reader: McapReader) -> dict[int, PlannedPath]:
    """The planned paths by episode index."""
    return {m.episode: PlannedPath(poses=plan_poses(m), ok=m.ok, reason=m.reason)
            for m in reader.read_all("/plan/paths", pb.Plan)}


def clearance_map(model: Any, T_db: NDArray[np.float64], extra_xy: list[tuple[float, float]], cfg: Any) -> Any:
    """The splat's clearance map with the plan settings ``cfg`` (the plan stage's config, or its recorded copy:
    ``resolution``, ``margin``, ``confidence_scale``, ``opacity_min`` and the ``clearance``
    :class:`~pipeline.nav.clearance.ClearanceConfig`; :func:`pipeline.nav.clearance.splat_clearance_map`)."""
    from pipeline.nav.clearance import splat_clearance_map

    return splat_clearance_map(model, T_db, extra_xy, cfg.resolution, cfg.margin, cfg.confidence_scale,
                               cfg.opacity_min, cfg.clearance)
