"""Configuration of the SfM library."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.sfm.errors import SfmConfigError

CAMERA_MODELS = ("PINHOLE", "SIMPLE_RADIAL", "OPENCV")
PAIRINGS = ("auto", "exhaustive", "sequential", "sequential+odometry")
MAPPERS = ("incremental", "global")
GATE_MODES = ("fail", "warn")


@dataclass(frozen=True)
class SfmConfig:
    """All knobs of :func:`pipeline.sfm.run.run_sfm`.

    Attributes:
        camera_model: ``"PINHOLE"`` uses the given ``K`` fixed (known intrinsics); ``"SIMPLE_RADIAL"`` or
            ``"OPENCV"`` self-calibrate (``K``, when given, only initialises focal length / principal point).
        max_features: SIFT keypoints per image.
        pairing: ``"exhaustive"`` (all pairs), ``"sequential"`` (COLMAP sequential overlap, loop detection
            off), ``"sequential+odometry"`` (sequential overlap plus pairs of images whose odometry poses are
            close in position and heading), or ``"auto"`` (exhaustive up to ``auto_exhaustive_max`` images,
            else sequential+odometry, else sequential when no odometry is given).
        auto_exhaustive_max: largest DB matched exhaustively by ``"auto"``.
        seq_overlap: sequential neighbours paired with each image (both sequential schemes).
        pair_radius_m: odometry position radius of a proximity pair (m, odometry frame).
        pair_max_heading_deg: largest odometry heading difference of a proximity pair (deg).
        pair_max_neighbors: most proximity pairs per image (nearest first).
        pair_lookahead_m: look-at distance of the proximity test (0 = positions only).
        mapper: ``"incremental"`` (COLMAP) or ``"global"`` (GLOMAP).
        num_threads: threads of feature extraction and matching (-1 = all cores). 1 (the default, with
            ``mapper_num_threads`` 1) repeats bit for bit: same config + seed -> the same map. More threads are
            not always repeatable: two cold demos with -1 gave maps of 12,515 and 12,508 points under one SfM key
            (and so different splats and gsplatvnm paths), a CI run's full suite gave a map whose plan failed,
            and one CI run triangulated one point more than the single-threaded golden copy. The single thread
            was not slower where measured (datasets/results/demo-2026-12-18): 144 s against 143 s inside the
            `-j 2` demo (300 images), 263 s / 304 s against 279 s / 355 s on `small`/300 and `medium`/500.
        mapper_num_threads: threads of the mapper (-1 = all cores). 1 guarantees repeatable poses
            (same config + seed -> identical output); 2 threads gave identical output on 60 images too
            (COLMAP multi-threads bundle adjustment only above 50k residuals), unverified on big DBs.
        min_registered_fraction: gate, registered images / input images.
        max_odom_rmse_frac: gate, RMSE of registered camera centres vs odometry after the Sim(3), as a
            fraction of the odometry trajectory's extent (bounding-box diagonal).
        min_odom_inlier_fraction: gate, fraction of registered images within ``align_inlier_m`` of odometry;
            when odometry drift makes that fraction low, the fraction consistent with odometry locally
            (:func:`pipeline.sfm.align.local_odometry_outliers`) is checked instead.
        max_heading_residual_deg: gate, median |SfM heading - odometry heading| after the Sim(3).
        gate_mode: ``"fail"`` raises :class:`~pipeline.sfm.errors.SfmGateError`; ``"warn"`` warns and
            records the failures in the result.
        cam_height_m: optical centre height above the floor (lifts planar odometry to 3D camera centres).
        cam_forward_m: optical centre offset ahead of the robot centre along its heading (m).
        cam_pitch_deg: downward tilt of the camera (used only for the tilt / heading residuals).
        reject_outliers: drop registered images whose pose disagrees locally with odometry (see
            :func:`pipeline.sfm.align.local_odometry_outliers`) from the result and the COLMAP model.
        outlier_window: temporal neighbours per side of that test.
        outlier_offset_m: its local position tolerance (m).
        outlier_heading_deg: its local heading tolerance (deg).
        align_inlier_m: RANSAC inlier threshold of the SfM -> odometry Sim(3) (m).
        align_iterations: RANSAC iterations of that Sim(3).
        worker_timeout_s: wall-clock limit of the pycolmap subprocess.
        seed: seeds COLMAP's RNG and the alignment RANSAC.
    """

    camera_model: str = "PINHOLE"
    max_features: int = 4096
    pairing: str = "auto"
    auto_exhaustive_max: int = 300
    seq_overlap: int = 10
    pair_radius_m: float = 1.5
    pair_max_heading_deg: float = 90.0
    pair_max_neighbors: int = 40
    pair_lookahead_m: float = 1.0
    mapper: str = "incremental"
    num_threads: int = 1
    mapper_num_threads: int = 1
    min_registered_fraction: float = 0.9
    max_odom_rmse_frac: float = 0.1
    min_odom_inlier_fraction: float = 0.5
    max_heading_residual_deg: float = 20.0
    gate_mode: str = "fail"
    cam_height_m: float = 0.4
    cam_forward_m: float = 0.0
    cam_pitch_deg: float = 0.0
    reject_outliers: bool = True
    outlier_window: int = 5
    outlier_offset_m: float = 0.3
    outlier_heading_deg: float = 10.0
    align_inlier_m: float = 0.25
    align_iterations: int = 500
    worker_timeout_s: float = 3600.0
    seed: int = 0

    def __post_init__(self) -> None:
        """Validate every field.

        Raises:
            SfmConfigError: naming the first invalid field.
        """
        choices = {
            "camera_model": CAMERA_MODELS,
            "pairing": PAIRINGS,
            "mapper": MAPPERS,
            "gate_mode": GATE_MODES,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise SfmConfigError(f"SfmConfig.{name}={getattr(self, name)!r} is not one of {allowed}")
        positive_ints = ("max_features", "auto_exhaustive_max", "seq_overlap", "pair_max_neighbors",
                         "align_iterations", "outlier_window")
        for name in positive_ints:
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise SfmConfigError(f"SfmConfig.{name}={v!r} must be an int >= 1")
        for name in ("num_threads", "mapper_num_threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or (v < 1 and v != -1):
                raise SfmConfigError(f"SfmConfig.{name}={v!r} must be -1 or >= 1")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise SfmConfigError(f"SfmConfig.seed={self.seed!r} must be an int >= 0")
        for name in ("min_registered_fraction", "min_odom_inlier_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise SfmConfigError(f"SfmConfig.{name}={v!r} must be in [0, 1]")
        for name in ("pair_radius_m", "max_odom_rmse_frac", "align_inlier_m", "worker_timeout_s",
                     "max_heading_residual_deg", "pair_max_heading_deg", "outlier_offset_m",
                     "outlier_heading_deg"):
            v = getattr(self, name)
            if not v > 0.0:
                raise SfmConfigError(f"SfmConfig.{name}={v!r} must be > 0")
        if not self.cam_height_m >= 0.0:
            raise SfmConfigError(f"SfmConfig.cam_height_m={self.cam_height_m!r} must be >= 0")

    def resolved_pairing(self, num_images: int, has_odometry: bool) -> str:
        """The concrete pairing scheme used for a DB (resolves ``"auto"``).

        Args:
            num_images: images in the DB.
            has_odometry: whether odometry is available.

        Returns:
            One of ``"exhaustive"``, ``"sequential"``, ``"sequential+odometry"``.
        """
        if self.pairing != "auto":
            return self.pairing
        if num_images <= self.auto_exhaustive_max:
            return "exhaustive"
        return "sequential+odometry" if has_odometry else "sequential"
