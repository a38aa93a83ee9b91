"""The ``splat`` artefact: a 3D Gaussian Splatting map in the metric (odometry-scaled, z up) ``splat`` frame.

Sidecars: ``splat.ply`` (the standard graphdeco / Splatfacto layout, sha256 in ``SplatInfo.ply_sha256``) and
``splat.gsc`` (compact). Topics: ``/splat/info`` (SplatInfo: Gaussians, bytes, held-out metrics),
``/splat/cameras`` (PoseInFrame ``T_splat_cam`` of the training (DB) cameras), ``/camera/calibration`` (the
training intrinsics), ``/splat/train`` and ``/splat/eval`` (curves), ``/splat/heldout/*`` (renders and truth).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from numpy.typing import NDArray

from pipeline.artefacts import camera
from pipeline.artefacts.camera import read_calibration, write_calibration
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp, timestamp_ns
from pipeline.io.schemas import pb
from pipeline.nav.splatcam import SplatCamera

TOPICS = {
    "/splat/info": "gsplatvnm.SplatInfo",
    "/splat/cameras": "foxglove.PoseInFrame",
    "/splat/train": "gsplatvnm.Scalars",
    camera.TOPIC: camera.SCHEMA,
}
FRAME = "splat"  # metric (odometry-scaled, z up) frame the splat lives in
PLY = "splat.ply"
COMPACT = "splat.gsc"
METADATA = "gsplatvnm.splat"


def write_splat(w: McapWriter, ply: Path, compact: Path, info: pb.SplatInfo, K: NDArray[np.float64], width: int,
                height: int, cameras: Sequence[tuple[int, NDArray[np.float64]]],
                curve: Sequence[Mapping[str, float]], eval_curve: Sequence[Mapping[str, float]],
                heldout: Sequence[tuple[int, NDArray[np.uint8], NDArray[np.uint8]]],
                metadata: Mapping[str, Any]) -> None:
    """A splat artefact.

    Args:
        w: the writer.
        ply, compact: the PLY and compact files (sidecars; the PLY's sha256 goes into ``info.ply_sha256``).
        info: the summary.
        K, width, height: the training intrinsics and image size.
        cameras: ``(t_ns, T_splat_cam (4, 4))`` of the training (DB) cameras.
        curve, eval_curve: training and held-out curves, one mapping per logged step (``step`` and scalars).
        heldout: ``(t_ns, render, truth)`` (H, W, 3) uint8 per held-out view.
        metadata: ``gsplatvnm.splat``'s content besides the frame (train config, held-out metrics).
    """
    info.ply_sha256 = w.add_sidecar(PLY, ply, "application/x-ply")
    w.add_sidecar(COMPACT, compact, "application/x-gsplatvnm-compact")
    w.write("/splat/info", info, 0)
    write_calibration(w, K, width, height)
    for t, T in cameras:
        w.write("/splat/cameras", fx.pose_in_frame(T, t, FRAME), t)
    for topic, rows in (("/splat/train", curve), ("/splat/eval", eval_curve)):
        for row in rows:
            step = int(row["step"])
            vals = {k: float(v) for k, v in row.items() if k != "step"}
            w.write(topic, pb.Scalars(timestamp=timestamp(step), step=step, values=vals), step)
    for j, (t, render, truth) in enumerate(heldout):
        w.write("/splat/heldout/render", fx.compressed_image(fx.encode_png(render), "png", t, f"heldout/{j}"), t)
        w.write("/splat/heldout/truth", fx.compressed_image(fx.encode_png(truth), "png", t, f"heldout/{j}"), t)
    w.add_metadata(METADATA, {"frame": FRAME, **metadata})


def load_splat(reader: McapReader) -> Any:
    """The trained :class:`~pipeline.splat.model.GaussianModel` of an open splat artefact (sidecar verified)."""
    from pipeline.splat.ply import read_ply

    return read_ply(reader.sidecar(PLY))


def read_metadata(reader: McapReader) -> dict[str, Any]:
    """The decoded ``gsplatvnm.splat`` record: ``frame``, ``train_config``, ``capacity`` (mapped area, budget,
    invisible Gaussians dropped, the rule) and ``heldout`` metrics."""
    return reader.decoded_metadata(METADATA)


def read_info(reader: McapReader) -> pb.SplatInfo:
    """The SplatInfo summary (Gaussians, PLY bytes, held-out PSNR/SSIM)."""
    return reader.first("/splat/info", pb.SplatInfo)


def splat_cameras(reader: McapReader) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Timestamps (N,) and poses (N, 4, 4) ``T_splat_cam`` of the splat's training (DB) cameras."""
    msgs = reader.read_all("/splat/cameras", PoseInFrame)
    t = np.array([timestamp_ns(m.timestamp) for m in msgs], dtype=np.int64)
    return t, np.stack([fx.pose_to_matrix(m.pose) for m in msgs])


def splat_camera(reader: McapReader, backend: str = "auto", scale: float = 1.0,
                 width: int | None = None) -> SplatCamera:
    """The :class:`~pipeline.nav.splatcam.SplatCamera` of an open splat artefact: its training intrinsics,
    rescaled by ``scale`` or to an image ``width`` (same aspect ratio), rendering with ``backend``."""
    from pipeline.nav.camera import CameraRig

    _, T = splat_cameras(reader)
    K, cal_w, cal_h = read_calibration(reader)
    if width is not None:
        scale = width / cal_w
    W, H = max(8, round(cal_w * scale)), max(8, round(cal_h * scale))
    K[0] *= W / cal_w
    K[1] *= H / cal_h
    return SplatCamera(rig=CameraRig.from_training_cameras(T), K=K, width=W, height=H, backend=backend)


def pose_searcher(reader: McapReader, explore: Any, cfg: Any, coarse: bool = True, model: Any = None) -> Any:
    """The :class:`~pipeline.nav.searcher.PoseSearcher` of the localize settings ``cfg`` over an open splat
    artefact and the :class:`~pipeline.artefacts.explore.ExploreDB` it was trained on (the DB images of the
    splat's training cameras, matched by timestamp, seed the retrieval). ``model``: the artefact's splat when the
    caller has already loaded it (else it is read here)."""
    from pipeline.nav import searcher

    if model is None:
        model = load_splat(reader)
    cam = splat_camera(reader, cfg.backend, cfg.render_scale)
    coarse_cam = splat_camera(reader, cfg.backend, cfg.coarse_scale)
    t_db, T_db = splat_cameras(reader)
    idx = {int(t): i for i, t in enumerate(explore.t_ns)}
    db_rgb = np.stack([explore.images[idx[int(t)]] for t in t_db])
    return searcher.pose_searcher(model, cam, coarse_cam, T_db, db_rgb, cfg, coarse=coarse)
