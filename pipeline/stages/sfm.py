"""``sfm``: camera poses and sparse points from the exploration images (pycolmap), in metres via odometry."""

from __future__ import annotations

import dataclasses
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.artefacts.explore import is_log, read_explore
from pipeline.artefacts.sfm import COLMAP_FILES, TOPICS, write_sfm
from pipeline.config import FIXED, check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb

if TYPE_CHECKING:
    from pipeline.sfm.config import SfmConfig


def _colmap() -> SfmConfig:
    from pipeline.sfm.config import SfmConfig

    return SfmConfig()


@dataclass(frozen=True)
class SfmStageConfig:
    """Args:
    colmap: the reconstruction (:class:`pipeline.sfm.config.SfmConfig`): ``camera_model`` (PINHOLE: known
        intrinsics; SIMPLE_RADIAL/OPENCV: self-calibrated), ``pairing`` (auto: exhaustive up to 300 images,
        else sequential + odometry proximity | exhaustive | sequential | sequential+odometry), ``mapper``
        (incremental: COLMAP; global: GLOMAP), ``max_features``, ``gate_mode`` (fail: raise, or warn when a
        quality gate fails), ``min_registered_fraction``, ``num_threads`` (extraction and matching, -1 = all
        cores)... Set by the stage: ``seed`` (from ``seed``) and ``worker_timeout_s`` (from ``worker_timeout_s``).
    seed: COLMAP / RANSAC seed.
    worker_timeout_s: wall-clock limit of the pycolmap worker; 0 = automatic (1 h, or 8 s per image when
        that is longer: a 3000-image global mapping on 2 cores runs well past an hour).
    """

    colmap: SfmConfig = field(default_factory=_colmap, metadata={FIXED: ("seed", "worker_timeout_s")})
    seed: int = 0
    worker_timeout_s: float = 0.0

    def __post_init__(self) -> None:
        check_range("sfm", "colmap.max_features", self.colmap.max_features, 64, 65536)
        check_range("sfm", "worker_timeout_s", self.worker_timeout_s, 0.0, 1e6)
        check_range("sfm", "colmap.min_registered_fraction", self.colmap.min_registered_fraction, 0.0, 1.0)


@stage("sfm", config=SfmStageConfig, deps=lambda cfg: {"explore": Dep("explore")}, topics=TOPICS,
       code=("pipeline.sfm",), libs=("numpy", "pycolmap"),
       resources=lambda cfg: {"num_cpus": cfg.colmap.num_threads if cfg.colmap.num_threads > 0 else 2,
                              "memory": 2 * 2**30},
       description="pycolmap SfM: poses, sparse points, Sim(3) to metres from odometry, quality gates")
def sfm_stage(ctx: StageContext, cfg: SfmStageConfig) -> None:
    from pipeline.sfm.evaluate import evaluate_poses, scale_error
    from pipeline.sfm.run import run_sfm

    with ctx.open_input("explore") as r:
        ex = read_explore(r)
        # a recorded log has no ground truth: its "truth" is the robot's odometry
        reference = "odometry" if is_log(r) else "truth"
    rgb, T_gt, odom, t_ns = ex.images, ex.T_world_cam, ex.odom, ex.t_ns
    names = [f"{i:05d}" for i in range(len(rgb))]
    scfg = dataclasses.replace(cfg.colmap, seed=cfg.seed,
                               worker_timeout_s=cfg.worker_timeout_s or max(3600.0, 8.0 * len(rgb)))
    with ctx.progress(3, "sfm (extract, match, map)") as advance, tempfile.TemporaryDirectory() as tmp:
        seen: set[str] = set()

        def on_progress(step: str, done: int, total: int) -> None:
            if done >= total and step not in seen and step in ("extract", "match", "map"):
                seen.add(step)
                advance()

        res = run_sfm(list(rgb), names, ex.K, odom, scfg, Path(tmp), on_progress=on_progress)
        for f in COLMAP_FILES:
            dst = ctx.path(f"colmap/{f}")
            dst.write_bytes((res.model_dir / f).read_bytes())
    model, st, al = res.model, res.stats, res.alignment
    idx = {n: i for i, n in enumerate(names)}
    ev = evaluate_poses(model.poses, {n: T_gt[i] for i, n in enumerate(names)})
    scale_err = scale_error(al.sim.scale, ev.sim.scale) if al is not None else float("nan")
    sim = al.sim.matrix()[:3, :4] if al is not None else np.eye(4)[:3]
    stats = pb.SfmStats(
        timestamp=timestamp(0), num_images=st.num_images, num_registered=st.num_registered,
        num_points=st.num_points, mean_reprojection_error_px=st.mean_reprojection_error_px,
        scale=al.sim.scale if al is not None else 0.0, sim3_rowmajor_3x4=[float(v) for v in sim.reshape(-1)],
        odometry_rmse_m=al.rmse_m if al is not None else 0.0, pairing=st.pairing, mapper=cfg.colmap.mapper,
        ate_m=ev.ate_rmse_m, rotation_error_deg=ev.rot_err_mean_deg, scale_error_rel=scale_err,
        gt_sim3_rowmajor_3x4=[float(v) for v in ev.sim.matrix()[:3, :4].reshape(-1)],
        registered_fraction=st.registered_fraction,
    )
    for name, sec in (("extract_s", st.t_extract_s), ("match_s", st.t_match_s), ("map_s", st.t_map_s)):
        ctx.record_timing(name, sec)
    cam = model.camera
    with ctx.writer() as w:
        write_sfm(w, ctx.out_dir / "colmap", stats, _camera_K(cam.model, cam.params), cam.width, cam.height,
                  [(int(t_ns[idx[n]]), model.poses[n]) for n in sorted(model.poses, key=lambda n: idx[n])],
                  model.points_xyz, model.points_rgb)
    ctx.log(f"registered {st.num_registered}/{st.num_images}, {st.num_points} points, "
            f"{st.mean_reprojection_error_px:.2f} px; vs {reference}: ATE {ev.ate_rmse_m * 100:.1f} cm, "
            f"rot {ev.rot_err_mean_deg:.2f} deg, odometry scale error {100 * scale_err:.1f} %")


def _camera_K(model: str, params: tuple[float, ...]) -> np.ndarray:
    if model == "PINHOLE":
        fx_, fy_, cx, cy = params[:4]
    else:  # SIMPLE_RADIAL: f, cx, cy, k / OPENCV: fx, fy, cx, cy, ...
        fx_, cx, cy = (params[0], params[1], params[2]) if model == "SIMPLE_RADIAL" else (params[0], params[2],
                                                                                           params[3])
        fy_ = params[0] if model == "SIMPLE_RADIAL" else params[1]
    return np.array([[fx_, 0.0, cx], [0.0, fy_, cy], [0.0, 0.0, 1.0]])

