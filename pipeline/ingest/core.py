"""Format-independent part of reading a log: pick the topics, sample the frames, interpolate odometry, find the
camera mount in the static transforms.

A format reader (:mod:`pipeline.ingest.ros`, :mod:`pipeline.ingest.foxglove`) describes its topics as
:class:`Topic` rows and streams :class:`Event` values in log-time order; :func:`assemble` does the rest.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.ingest.errors import LogConfigError, LogError
from pipeline.ingest.model import F64, Intrinsics, LogConfig, RecordedLog, interpolate_odometry

IMAGE, INFO, ODOM, TF = "image", "info", "odom", "tf"


@dataclass(frozen=True)
class Topic:
    """A topic of the log and what it carries (role: image / info / odom / tf, or '' for anything else)."""

    name: str
    msgtype: str
    role: str
    count: int


@dataclass
class Event:
    """One decoded message of a selected topic.

    Attributes:
        role: image / info / odom / tf.
        topic: the topic it came from.
        t_ns: header stamp, or the log time when the stamp is zero.
        frame_id: the header's frame (image, info, odom parent).
        image: image only: returns the (H, W, 3) uint8 RGB frame (decoded only if the frame is kept).
        intrinsics: info only.
        pose: odom only: (x, y, yaw) of ``child`` in ``frame_id``.
        child: odom / tf: the child frame.
        transforms: tf only: ``(parent, child, T_parent_child (4, 4), static)`` rows.
    """

    role: str
    topic: str
    t_ns: int
    frame_id: str = ""
    image: Callable[[], NDArray[np.uint8]] | None = None
    intrinsics: Intrinsics | None = None
    pose: tuple[float, float, float] | None = None
    child: str = ""
    transforms: Sequence[tuple[str, str, F64, bool]] = ()


def pick_topic(path: str, topics: Sequence[Topic], role: str, named: str, field: str, what: str,
               prefer: Sequence[str] = (), required: bool = True) -> str:
    """The topic for ``role``: the one named in ``field``, else the only candidate (or a preferred one).

    Raises:
        LogConfigError: the named topic is not in the log or carries something else.
        LogError: no candidate (when required), or several and none preferred.
    """
    cands = [t for t in topics if t.role == role]
    if named:
        hit = [t for t in topics if t.name == named]
        if not hit:
            raise LogConfigError(f"{field}: topic '{named}' is not in {path} (topics: "
                                 f"{', '.join(sorted(t.name for t in topics)) or 'none'})")
        if hit[0].role != role:
            raise LogConfigError(f"{field}: topic '{named}' in {path} is {hit[0].msgtype}, not {what}")
        return named
    if not cands:
        if required:
            raise LogError(f"{path}: no {what} topic (set {field} if it has another type)")
        return ""
    if len(cands) == 1:
        return cands[0].name
    for p in prefer:
        for t in cands:
            if t.name == p:
                return t.name
    raise LogError(f"{path}: several {what} topics ({', '.join(sorted(t.name for t in cands))}): name one with "
                   f"{field}")


def decode_compressed(data: bytes, where: str) -> NDArray[np.uint8]:
    """RGB of JPEG / PNG bytes (a ROS ``CompressedImage`` or a Foxglove one)."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(bytes(data))) as im:
            return np.array(im.convert("RGB"))
    except Exception as e:  # noqa: BLE001 - PIL raises many kinds on damaged data: one line
        raise LogError(f"{where}: image does not decode ({type(e).__name__}: {str(e).strip()[:100]})") from None


RAW_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8uc1", "8uc3", "mono16", "16uc1")


def decode_raw(data: bytes | NDArray[np.uint8], width: int, height: int, step: int, encoding: str,
               where: str) -> NDArray[np.uint8]:
    """RGB of a raw image (``sensor_msgs/Image`` or ``foxglove.RawImage``) in one of :data:`RAW_ENCODINGS`.

    Raises:
        LogError: an unknown encoding or a buffer too short for ``height`` x ``step``.
    """
    enc = encoding.lower()
    if enc not in RAW_ENCODINGS:
        raise LogError(f"{where}: unknown image encoding '{encoding}' (supported: {', '.join(RAW_ENCODINGS)})")
    channels = {"rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4}.get(enc, 1)
    size = 2 if enc in ("mono16", "16uc1") else 1
    buf = np.frombuffer(bytes(data), dtype=np.uint8)
    step = step or width * channels * size
    if width <= 0 or height <= 0 or buf.size < height * step or step < width * channels * size:
        raise LogError(f"{where}: raw image buffer of {buf.size} B does not hold {width}x{height} {encoding} "
                       f"(step {step})")
    rows = buf[: height * step].reshape(height, step)[:, : width * channels * size]
    if size == 2:
        v = rows.copy().view("<u2").reshape(height, width).astype(np.float64)
        gray = np.clip(v / max(1.0, float(v.max())) * 255.0, 0, 255).astype(np.uint8)
        return np.repeat(gray[:, :, None], 3, axis=2)
    img = rows.reshape(height, width, channels)
    if channels == 1:
        return np.repeat(img, 3, axis=2).copy()
    img = img[:, :, :3]
    if enc.startswith("bgr"):
        img = img[:, :, ::-1]
    return np.ascontiguousarray(img)


def _mount(transforms: Iterable[tuple[str, str, F64, bool]], base: str, camera: str,
           skip: tuple[str, str]) -> F64 | None:
    """``T_base_camera`` composed from the latest transform of each (parent, child) edge, or None."""
    parent_of: dict[str, tuple[str, F64]] = {}
    for parent, child, T, _static in transforms:
        if (parent, child) != skip:
            parent_of[child] = (parent, T)
    T = np.eye(4)
    frame, seen = camera, set()
    while frame != base:
        if frame in seen or frame not in parent_of:
            return None
        seen.add(frame)
        parent, T_pc = parent_of[frame]
        T = T_pc @ T
        frame = parent
    return T


BASE_NAMES = ("base_link", "base_footprint", "base")


def assemble(path: str, kind: str, topics: Sequence[Topic], events: Callable[[Sequence[str]], Iterator[Event]],
             cfg: LogConfig) -> RecordedLog:
    """Pick the topics, stream the log once and sample it (see :class:`pipeline.ingest.model.LogConfig`).

    Args:
        path: the log (for messages).
        kind: its format name.
        topics: every topic of the log with its role.
        events: streams the decoded messages of the given topics in log-time order.
        cfg: topics, sampling.

    Raises:
        LogError: a missing topic, no odometry, no frames.
        LogConfigError: a named topic that is not there.
    """
    if not cfg.period_s > 0 or cfg.start_s < 0 or cfg.max_frames < 0 or not cfg.max_gap_s > 0:
        raise LogConfigError("log: period_s and max_gap_s must be > 0, start_s and max_frames >= 0")
    image = pick_topic(path, topics, IMAGE, cfg.image_topic, "log.image_topic",
                       "image (CompressedImage / Image)")
    ns = image.rsplit("/", 1)[0]
    info = pick_topic(path, topics, INFO, cfg.camera_info_topic, "log.camera_info_topic",
                      "camera info (CameraInfo / CameraCalibration)", prefer=(f"{ns}/camera_info",
                                                                              f"{ns}/calibration"))
    odom = pick_topic(path, topics, ODOM, cfg.odom_topic, "log.odom_topic", "odometry (Odometry)",
                      prefer=("/odom", "/odometry"), required=False)
    tf_topics = [t.name for t in topics if t.role == TF]
    if not odom and not tf_topics:
        raise LogError(f"{path}: no odometry: neither an Odometry topic nor TF (/tf) to take it from "
                       "(set log.odom_topic)")
    notes: list[str] = []
    intr: Intrinsics | None = None
    kept_t: list[int] = []
    kept_rgb: list[NDArray[np.uint8]] = []
    odom_rows: list[tuple[int, float, float, float]] = []
    odom_frames: tuple[str, str] = ("", "")
    tf_rows: list[tuple[str, str, F64, bool]] = []
    tf_odom: dict[tuple[str, str], list[tuple[int, float, float, float]]] = {}
    image_frame = ""
    t_first: int | None = None
    due: int | None = None
    period = int(round(cfg.period_s * 1e9))
    done = False
    for ev in events([image, info, *([odom] if odom else []), *tf_topics]):
        if ev.role == INFO and intr is None and ev.topic == info:
            intr = ev.intrinsics
        elif ev.role == ODOM and ev.topic == odom and ev.pose is not None:
            odom_rows.append((ev.t_ns, *ev.pose))
            odom_frames = (ev.frame_id, ev.child)
        elif ev.role == TF:
            for parent, child, T, static in ev.transforms:
                tf_rows.append((parent, child, T, static))
                if not static:
                    yaw = float(np.arctan2(T[1, 0], T[0, 0]))
                    tf_odom.setdefault((parent, child), []).append((ev.t_ns, float(T[0, 3]), float(T[1, 3]), yaw))
        elif ev.role == IMAGE and ev.topic == image and not done and ev.image is not None:
            if t_first is None:
                t_first = ev.t_ns
                due = t_first + int(round(cfg.start_s * 1e9))
            assert due is not None
            if ev.t_ns >= due:
                image_frame = image_frame or ev.frame_id
                kept_t.append(ev.t_ns)
                kept_rgb.append(ev.image())
                due = due + period if ev.t_ns - due < period else ev.t_ns + period
                done = bool(cfg.max_frames) and len(kept_t) >= cfg.max_frames
    if intr is None:
        raise LogError(f"{path}: topic '{info}' has no message (no camera intrinsics)")
    if not kept_t:
        raise LogError(f"{path}: topic '{image}' has no frame after start_s={cfg.start_s}")
    h0, w0 = kept_rgb[0].shape[:2]
    if (w0, h0) != (intr.width, intr.height):
        if intr.width and intr.height:
            raise LogError(f"{path}: topic '{image}' frames are {w0}x{h0} but '{info}' says "
                           f"{intr.width}x{intr.height}")
        intr = Intrinsics(intr.K, w0, h0, intr.distortion_model, intr.distortion, intr.frame_id)
    if any(r.shape[:2] != (h0, w0) for r in kept_rgb):
        raise LogError(f"{path}: topic '{image}' changes its image size during the log")
    if any(abs(d) > 1e-9 for d in intr.distortion):
        notes.append(f"'{info}': {intr.distortion_model or 'distortion'} coefficients "
                     f"{[round(d, 4) for d in intr.distortion[:5]]} are ignored (images used as pinhole)")

    base = cfg.base_frame
    if odom:
        if not odom_rows:
            raise LogError(f"{path}: topic '{odom}' has no message (no odometry)")
        base = base or odom_frames[1]
        odom_pair = odom_frames
        src = np.array(odom_rows, dtype=np.float64)
    else:
        pairs = [p for p in tf_odom if (not cfg.odom_frame or p[0] == cfg.odom_frame)
                 and (p[1] == cfg.base_frame if cfg.base_frame else p[1] in BASE_NAMES)]
        if not pairs:
            have = ", ".join(f"{a}->{b}" for a, b in sorted(tf_odom)) or "none"
            raise LogError(f"{path}: no odometry: no Odometry topic and no TF "
                           f"{cfg.odom_frame or 'odom'} -> {cfg.base_frame or '/'.join(BASE_NAMES)} "
                           f"(dynamic transforms: {have}; set log.odom_frame / log.base_frame)")
        odom_pair = max(pairs, key=lambda p: len(tf_odom[p]))
        base = odom_pair[1]
        odom = f"{','.join(tf_topics)} ({odom_pair[0]} -> {odom_pair[1]})"
        src = np.array(tf_odom[odom_pair], dtype=np.float64)
    t_img = np.array(kept_t, dtype=np.int64)
    poses, valid = interpolate_odometry(src[:, 0].astype(np.int64), src[:, 1:], t_img,
                                        int(round(cfg.max_gap_s * 1e9)))
    if not valid.any():
        raise LogError(f"{path}: topic '{image}': no frame lies within {cfg.max_gap_s} s of an odometry sample "
                       f"on '{odom}' (are the clocks the same?)")
    if not valid.all():
        notes.append(f"{int((~valid).sum())} of {len(valid)} sampled frames dropped: no odometry within "
                     f"{cfg.max_gap_s} s")
    mount = _mount(tf_rows, base, intr.frame_id or image_frame, odom_pair) if base else None
    if mount is None:
        notes.append(f"no transform {base or 'base'} -> {intr.frame_id or image_frame or 'camera'} in TF: the "
                     "camera is taken to sit level, facing forward at cam_height")
    keep = np.flatnonzero(valid)
    return RecordedLog(path=path, kind=kind, image_topic=image, camera_info_topic=info, odom_topic=odom,
                       intrinsics=intr, t_ns=t_img[keep], rgb=[kept_rgb[i] for i in keep], odom=poses[keep],
                       T_base_cam=mount, notes=notes)
