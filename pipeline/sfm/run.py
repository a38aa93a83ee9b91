"""SfM entry point: images (+ intrinsics, + odometry) -> poses, sparse points, metric Sim(3), gates."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.sfm.align import OdomAlignment, align_to_odometry, local_odometry_outliers
from pipeline.sfm.config import SfmConfig
from pipeline.sfm.errors import (
    SfmGateError,
    SfmGateWarning,
    SfmInputError,
    SfmNoModelError,
    SfmOdometryError,
    SfmWorkerError,
)
from pipeline.sfm.pairs import odometry_pairs

F64 = NDArray[np.float64]
ProgressFn = Callable[[str, int, int], None]
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_REPO_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class SfmCamera:
    """The single camera of the reconstruction.

    Attributes:
        model: COLMAP model name (``"PINHOLE"``, ``"SIMPLE_RADIAL"``, ``"OPENCV"``).
        width: image width (px).
        height: image height (px).
        params: COLMAP parameter vector (model order, e.g. ``fx, fy, cx, cy`` for PINHOLE).
        K: (3, 3) pinhole part of the calibration (distortion parameters not included).
    """

    model: str
    width: int
    height: int
    params: tuple[float, ...]
    K: F64


@dataclass(frozen=True)
class SfmModel:
    """Contents of a COLMAP model directory, in the SfM frame (arbitrary scale and orientation).

    Attributes:
        poses: image name -> (4, 4) ``T_sfm_cam`` (OpenCV camera axes), registered images only.
        points_xyz: (P, 3) float64 sparse points.
        points_rgb: (P, 3) uint8 colours.
        track_lengths: (P,) int64 observations per point.
        point_errors: (P,) float64 mean reprojection error per point (px).
        camera: the intrinsics used (PINHOLE) or estimated (self-calibration).
    """

    poses: dict[str, F64]
    points_xyz: F64
    points_rgb: NDArray[np.uint8]
    track_lengths: NDArray[np.int64]
    point_errors: F64
    camera: SfmCamera


@dataclass(frozen=True)
class SfmStats:
    """Registration statistics and timings.

    Attributes:
        num_images: input images.
        num_registered: images registered in the kept (largest) model.
        registered_fraction: ``num_registered / num_images``.
        num_points: sparse points.
        mean_reprojection_error_px: over all observations.
        mean_track_length: observations per point.
        num_rejected: registered images dropped as odometry outliers (not in ``num_registered``).
        num_models: models COLMAP produced (1 unless the scene split).
        pairing: concrete pairing scheme used.
        num_candidate_pairs: pairs handed to matching (exhaustive: N(N-1)/2).
        num_verified_pairs: pairs with a verified two-view geometry.
        t_extract_s: SIFT extraction time (s).
        t_match_s: matching + verification time (s).
        t_map_s: mapping time (s).
        t_total_s: wall time of :func:`run_sfm` (s).
    """

    num_images: int
    num_registered: int
    registered_fraction: float
    num_points: int
    num_rejected: int
    mean_reprojection_error_px: float
    mean_track_length: float
    num_models: int
    pairing: str
    num_candidate_pairs: int
    num_verified_pairs: int
    t_extract_s: float
    t_match_s: float
    t_map_s: float
    t_total_s: float


@dataclass(frozen=True)
class SfmResult:
    """Output of :func:`run_sfm`.

    Attributes:
        model: poses, points and camera in the SfM frame.
        stats: statistics and timings.
        alignment: SfM -> odometry Sim(3) (metric, z up), or None without odometry or when it failed in
            ``gate_mode="warn"``.
        model_dir: COLMAP binary model directory (``pycolmap.Reconstruction(model_dir)`` loads it).
        gate_failures: failed gates (non-empty only with ``gate_mode="warn"``).
        rejected_names: images COLMAP registered but that were dropped as odometry outliers.
    """

    model: SfmModel
    stats: SfmStats
    alignment: OdomAlignment | None
    model_dir: Path
    gate_failures: tuple[str, ...]
    rejected_names: tuple[str, ...] = ()

    def metric_poses(self) -> dict[str, F64]:
        """Registered poses in the odometry frame (metres, z up).

        Returns:
            name -> (4, 4) rigid ``T_odom_cam``.

        Raises:
            SfmOdometryError: when there is no alignment.
        """
        if self.alignment is None:
            raise SfmOdometryError("SfmResult.alignment is None: no odometry Sim(3) to apply")
        return {n: self.alignment.sim.apply_pose(T) for n, T in self.model.poses.items()}

    def metric_points(self) -> F64:
        """(P, 3) sparse points in the odometry frame (metres, z up).

        Raises:
            SfmOdometryError: when there is no alignment.
        """
        if self.alignment is None:
            raise SfmOdometryError("SfmResult.alignment is None: no odometry Sim(3) to apply")
        return self.alignment.sim.apply_points(self.model.points_xyz)


def read_model(model_dir: Path, file_to_name: dict[str, str] | None = None) -> SfmModel:
    """Read a COLMAP model directory into numpy.

    Args:
        model_dir: directory with ``cameras/images/points3D`` (``.bin`` or ``.txt``).
        file_to_name: optional map from COLMAP image file names to caller names.

    Returns:
        The :class:`SfmModel`.

    Raises:
        SfmNoModelError: the directory holds no readable model or no registered image.
    """
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError
        raise SfmNoModelError(f"cannot read COLMAP model {model_dir}: {e}") from e
    if rec.num_reg_images() == 0 or rec.num_cameras() == 0:
        raise SfmNoModelError(f"COLMAP model {model_dir} has no registered image")
    file_to_name = file_to_name or {}
    poses: dict[str, F64] = {}
    for image_id in rec.reg_image_ids():
        img = rec.image(image_id)
        M = img.cam_from_world().matrix()  # (3, 4)
        R = np.asarray(M[:, :3], dtype=np.float64)
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ np.asarray(M[:, 3], dtype=np.float64)
        poses[file_to_name.get(img.name, img.name)] = T
    pts = rec.points3D
    ids = sorted(pts.keys())
    xyz = np.array([pts[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([pts[i].color for i in ids], dtype=np.uint8).reshape(-1, 3)
    tl = np.array([pts[i].track.length() for i in ids], dtype=np.int64)
    err = np.array([pts[i].error for i in ids], dtype=np.float64)
    cam = rec.cameras[min(rec.cameras.keys())]
    camera = SfmCamera(
        model=str(cam.model_name),
        width=int(cam.width),
        height=int(cam.height),
        params=tuple(float(p) for p in cam.params),
        K=np.asarray(cam.calibration_matrix(), dtype=np.float64),
    )
    return SfmModel(poses=poses, points_xyz=xyz, points_rgb=rgb, track_lengths=tl, point_errors=err,
                    camera=camera)


def find_odometry_outliers(model: SfmModel, names: Sequence[str], odom: F64, cfg: SfmConfig) -> list[str]:
    """Registered images whose pose disagrees locally with odometry (after a robust global Sim(3)).

    Args:
        model: the reconstruction.
        names: the N input names in odometry (time) order.
        odom: (N, 3) odometry.
        cfg: outlier and alignment settings.

    Returns:
        Names of the outlier images, in input order (empty when the alignment itself fails: the gates
        report that).
    """
    reg = [i for i, nm in enumerate(names) if nm in model.poses]
    if len(reg) < 3:
        return []
    T = np.stack([model.poses[names[i]] for i in reg])
    o = np.asarray(odom, dtype=np.float64)[reg]
    try:
        al = align_to_odometry(T, o, cfg.cam_height_m, cfg.cam_forward_m, cfg.cam_pitch_deg,
                               cfg.align_inlier_m, cfg.align_iterations, cfg.seed)
    except SfmOdometryError:
        return []
    mask = local_odometry_outliers(T, o, al.sim, cfg.cam_height_m, cfg.cam_forward_m, cfg.outlier_window,
                                   cfg.outlier_offset_m, cfg.outlier_heading_deg)
    return [names[i] for i, bad in zip(reg, mask, strict=True) if bad]


def _deregister(model_dir: Path, files: set[str]) -> None:
    """Remove the images named ``files`` (COLMAP file names) from the binary model in ``model_dir``."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    for image_id in list(rec.reg_image_ids()):
        img = rec.image(image_id)
        if img.name in files:
            rec.deregister_frame(img.frame_id)
    rec.write_binary(str(model_dir))


def check_gates(
    model: SfmModel, names: Sequence[str], odom: F64 | None, cfg: SfmConfig
) -> tuple[OdomAlignment | None, list[str]]:
    """Estimate the odometry Sim(3) and evaluate every quality gate (raises nothing; see :func:`run_sfm`).

    Args:
        model: the reconstruction.
        names: the N input image names (registered or not), in odometry order.
        odom: (N, 3) odometry ``(x, y, yaw)`` or None (only the registration gate applies).
        cfg: gate thresholds and alignment settings.

    Returns:
        ``(alignment, failures)``: the alignment (None without odometry or when it cannot be estimated) and
        one line per failed gate.
    """
    n = len(names)
    n_reg = sum(1 for nm in names if nm in model.poses)
    failures: list[str] = []
    frac = n_reg / n if n else 0.0
    if frac < cfg.min_registered_fraction:
        failures.append(
            f"registered {n_reg}/{n} images "
            f"({frac:.2f} < min_registered_fraction {cfg.min_registered_fraction})"
        )
    if odom is None:
        return None, failures
    reg = [i for i, nm in enumerate(names) if nm in model.poses]
    try:
        alignment = align_to_odometry(
            np.stack([model.poses[names[i]] for i in reg]) if reg else np.zeros((0, 4, 4)),
            np.asarray(odom, dtype=np.float64)[reg], cfg.cam_height_m, cfg.cam_forward_m, cfg.cam_pitch_deg,
            cfg.align_inlier_m, cfg.align_iterations, cfg.seed,
        )
    except SfmOdometryError as e:
        failures.append(str(e))
        return None, failures
    if alignment.rmse_frac > cfg.max_odom_rmse_frac:
        failures.append(
            f"odometry inconsistency: camera-centre RMSE {alignment.rmse_m:.3f} m is "
            f"{alignment.rmse_frac:.3f} of the trajectory extent {alignment.extent_m:.2f} m "
            f"(> max_odom_rmse_frac {cfg.max_odom_rmse_frac})"
        )
    if alignment.inlier_fraction < cfg.min_odom_inlier_fraction:
        # Wheel odometry drifts: over a long run (3000 frames on `large`) a correct reconstruction leaves most
        # images farther than align_inlier_m from the globally aligned odometry. Then the gate asks for local
        # agreement instead (offsets consistent with the temporal neighbours', see local_odometry_outliers).
        T = np.stack([model.poses[names[i]] for i in reg])
        bad = local_odometry_outliers(T, np.asarray(odom, dtype=np.float64)[reg], alignment.sim,
                                      cfg.cam_height_m, cfg.cam_forward_m, cfg.outlier_window,
                                      cfg.outlier_offset_m, cfg.outlier_heading_deg)
        local = 1.0 - float(np.mean(bad))
        if local < cfg.min_odom_inlier_fraction:
            failures.append(
                f"odometry inconsistency: only {alignment.inlier_fraction:.2f} of registered images within "
                f"{cfg.align_inlier_m} m of odometry and {local:.2f} consistent with it locally "
                f"(< min_odom_inlier_fraction {cfg.min_odom_inlier_fraction})"
            )
    if alignment.heading_residual_deg > cfg.max_heading_residual_deg:
        failures.append(
            f"odometry inconsistency: median heading residual {alignment.heading_residual_deg:.1f} deg "
            f"(> max_heading_residual_deg {cfg.max_heading_residual_deg})"
        )
    return alignment, failures


def _camera_params(model: str, K: F64 | None) -> str:
    if K is None:
        return ""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if model == "PINHOLE":
        vals = [fx, fy, cx, cy]
    elif model == "SIMPLE_RADIAL":
        vals = [0.5 * (fx + fy), cx, cy, 0.0]
    else:  # OPENCV
        vals = [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0]
    return ",".join(repr(float(v)) for v in vals)


def _validate_names(names: Sequence[str], n: int) -> list[str]:
    names = list(names)
    if len(names) != n:
        raise SfmInputError(f"names has {len(names)} entries but images has {n}")
    if len(set(names)) != len(names):
        raise SfmInputError("names must be unique")
    for nm in names:
        if not isinstance(nm, str) or not nm or any(c.isspace() for c in nm) or "/" in nm or "\\" in nm:
            raise SfmInputError(f"names: {nm!r} must be a non-empty string without whitespace or slashes")
    return names


def _stage_images(
    images: Sequence[NDArray[np.uint8]] | Sequence[str | Path], names: list[str], image_dir: Path
) -> tuple[list[str], tuple[int, int]]:
    """Write arrays as PNG (or link paths) into ``image_dir``; returns file names and (W, H)."""
    from PIL import Image

    image_dir.mkdir(parents=True)
    files: list[str] = []
    size: tuple[int, int] | None = None
    for i, (img, nm) in enumerate(zip(images, names, strict=True)):
        fname = nm if nm.lower().endswith(_IMAGE_SUFFIXES) else nm + ".png"
        dst = image_dir / fname
        if isinstance(img, (str, Path)):
            src = Path(img).resolve()
            if not src.is_file():
                raise SfmInputError(f"images[{i}]: file {src} does not exist")
            if src.suffix.lower() != Path(fname).suffix.lower():
                dst = image_dir / (nm + src.suffix.lower())
                fname = dst.name
            with Image.open(src) as im:
                wh = (int(im.width), int(im.height))
            try:
                os.symlink(src, dst)
            except OSError:
                shutil.copyfile(src, dst)
        else:
            arr = np.asarray(img)
            if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
                raise SfmInputError(f"images[{i}]: expected (H, W, 3) uint8, got {arr.shape} {arr.dtype}")
            wh = (int(arr.shape[1]), int(arr.shape[0]))
            Image.fromarray(arr).save(dst, compress_level=1)
        if size is None:
            size = wh
        elif wh != size:
            raise SfmInputError(f"images[{i}]: size {wh} differs from images[0] size {size} (one camera)")
        files.append(fname)
    assert size is not None
    return files, size


def _run_worker(job_path: Path, log_path: Path, timeout_s: float, on_progress: ProgressFn | None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(_REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    final: dict | None = None
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.sfm._worker", str(job_path)],
            stdout=subprocess.PIPE, stderr=log, text=True, env=env, cwd=str(_REPO_ROOT),
        )
        timer = threading.Timer(timeout_s, proc.kill)
        timer.start()
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                try:
                    msg = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if msg.get("event") == "progress":
                    if on_progress is not None:
                        on_progress(str(msg["stage"]), int(msg["done"]), int(msg["total"]))
                elif msg.get("event") in ("done", "error"):
                    final = msg
            rc = proc.wait()
        finally:
            timer.cancel()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if final is not None and final["event"] == "error":
        raise SfmWorkerError(f"pycolmap worker failed: {final['message']} (log: {log_path})")
    if rc != 0 or final is None:
        tail = ""
        try:
            lines = [ln for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
            tail = lines[-1][:200] if lines else ""
        except OSError:
            pass
        why = f"killed after the {timeout_s:g} s timeout" if rc in (-9, 137) else f"exit code {rc}"
        raise SfmWorkerError(f"pycolmap worker died ({why}); last log line: {tail!r} (log: {log_path})")
    return final


def run_sfm(
    images: Sequence[NDArray[np.uint8]] | Sequence[str | Path],
    names: Sequence[str],
    K: F64 | None,
    odom: F64 | None,
    cfg: SfmConfig,
    workdir: Path,
    on_progress: ProgressFn | None = None,
) -> SfmResult:
    """Structure from motion with pycolmap, metric Sim(3) from odometry, and quality gates.

    pycolmap runs in a subprocess, so a native abort becomes :class:`SfmWorkerError`. The workdir's own
    files (``images/``, ``database.db``, ``pairs.txt``, ``mapper/``, ``model/``, ``job.json``,
    ``colmap.log``) are replaced on every call.

    Args:
        images: N images, all the same size: (H, W, 3) uint8 RGB arrays, or image file paths.
        names: N unique names (no whitespace or slashes); keys of the result's poses.
        K: (3, 3) intrinsics (OpenCV/open3d convention, which COLMAP shares: pixel centres at +0.5);
            required for ``camera_model="PINHOLE"``, an initial guess otherwise.
        odom: (N, 3) odometry ``(x, y, yaw)`` per image, or None (no metric alignment, no odometry gates,
            no ``sequential+odometry`` pairing).
        cfg: the configuration.
        workdir: scratch / output directory (created).
        on_progress: optional callback ``(stage, done, total)``, stage in extract / match / map / align.

    Returns:
        The :class:`SfmResult`.

    Raises:
        SfmInputError: bad images, names, K or odometry.
        SfmWorkerError: the pycolmap subprocess crashed or timed out.
        SfmNoModelError: no reconstruction.
        SfmGateError: a gate failed and ``cfg.gate_mode == "fail"``.
    """
    t_start = time.perf_counter()
    n = len(images)
    if n < 2:
        raise SfmInputError(f"images: need >= 2 images, got {n}")
    names = _validate_names(names, n)
    if K is not None:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise SfmInputError(f"K must be a finite (3, 3) matrix with fx, fy > 0, got {K.tolist()}")
    elif cfg.camera_model == "PINHOLE":
        raise SfmInputError("K is None but SfmConfig.camera_model='PINHOLE' needs known intrinsics")
    if odom is not None:
        odom = np.asarray(odom, dtype=np.float64)
        if odom.shape != (n, 3) or not np.isfinite(odom).all():
            raise SfmInputError(f"odom must be finite ({n}, 3) (x, y, yaw), got shape {odom.shape}")
    pairing = cfg.resolved_pairing(n, odom is not None)
    if pairing == "sequential+odometry" and odom is None:
        raise SfmInputError("SfmConfig.pairing='sequential+odometry' needs odom")

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    for sub in ("images", "mapper", "model"):
        if (workdir / sub).exists():
            shutil.rmtree(workdir / sub)
    for f in ("database.db", "database.db-wal", "database.db-shm", "pairs.txt", "job.json", "colmap.log"):
        (workdir / f).unlink(missing_ok=True)
    files, _ = _stage_images(images, names, workdir / "images")
    file_to_name = dict(zip(files, names, strict=True))

    pairs_file = ""
    if pairing == "exhaustive":
        num_candidates = n * (n - 1) // 2
    elif pairing == "sequential":
        num_candidates = -1  # COLMAP's quadratic overlap decides; see num_verified_pairs
    else:
        assert odom is not None
        pairs = odometry_pairs(odom, cfg.seq_overlap, cfg.pair_radius_m, cfg.pair_max_heading_deg,
                               cfg.pair_max_neighbors, cfg.pair_lookahead_m)
        num_candidates = int(pairs.shape[0])
        pairs_file = str(workdir / "pairs.txt")
        Path(pairs_file).write_text("".join(f"{files[i]} {files[j]}\n" for i, j in pairs))

    job = {
        "database": str(workdir / "database.db"),
        "image_dir": str(workdir / "images"),
        "image_names": files,
        "camera_model": cfg.camera_model,
        "camera_params": _camera_params(cfg.camera_model, K),
        "max_features": cfg.max_features,
        "pairing": "pairs" if pairing == "sequential+odometry" else pairing,
        "pairs_file": pairs_file,
        "seq_overlap": cfg.seq_overlap,
        "mapper": cfg.mapper,
        "num_threads": cfg.num_threads,
        "mapper_num_threads": cfg.mapper_num_threads,
        "seed": cfg.seed,
        "refine_intrinsics": cfg.camera_model != "PINHOLE",
        "output_dir": str(workdir / "mapper"),
        "model_dir": str(workdir / "model"),
    }
    job_path = workdir / "job.json"
    job_path.write_text(json.dumps(job, indent=1))
    summary = _run_worker(job_path, workdir / "colmap.log", cfg.worker_timeout_s, on_progress)
    if summary["num_models"] == 0 or summary["num_registered"] == 0:
        raise SfmNoModelError(
            f"COLMAP produced no model from {n} images ({summary['num_verified_pairs']} verified pairs)"
        )
    model_dir = workdir / "model"
    model = read_model(model_dir, file_to_name)
    rejected: list[str] = []
    if odom is not None and cfg.reject_outliers:
        rejected = find_odometry_outliers(model, names, odom, cfg)
        if rejected:
            _deregister(model_dir, {f for f, nm in file_to_name.items() if nm in set(rejected)})
            model = read_model(model_dir, file_to_name)
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    mean_err = float(rec.compute_mean_reprojection_error())
    mean_tl = float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0
    n_reg = len(model.poses)

    if on_progress is not None and odom is not None:
        on_progress("align", 0, 1)
    alignment, failures = check_gates(model, names, odom, cfg)
    if on_progress is not None and odom is not None:
        on_progress("align", 1, 1)
    frac = n_reg / n
    if failures and cfg.gate_mode == "fail":
        raise SfmGateError(failures)
    for f in failures:
        warnings.warn(f"SfM gate: {f}", SfmGateWarning, stacklevel=2)

    stats = SfmStats(
        num_images=n,
        num_registered=n_reg,
        registered_fraction=frac,
        num_points=int(model.points_xyz.shape[0]),
        num_rejected=len(rejected),
        mean_reprojection_error_px=mean_err if math.isfinite(mean_err) else math.nan,
        mean_track_length=mean_tl,
        num_models=int(summary["num_models"]),
        pairing=pairing,
        num_candidate_pairs=num_candidates,
        num_verified_pairs=int(summary["num_verified_pairs"]),
        t_extract_s=float(summary["t_extract_s"]),
        t_match_s=float(summary["t_match_s"]),
        t_map_s=float(summary["t_map_s"]),
        t_total_s=time.perf_counter() - t_start,
    )
    return SfmResult(model=model, stats=stats, alignment=alignment, model_dir=model_dir,
                     gate_failures=tuple(failures), rejected_names=tuple(rejected))
