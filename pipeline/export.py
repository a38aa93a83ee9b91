"""``pipeline export TARGET DIR``: copy a cached artefact out of the cache in formats other tools read.

One exporter per artefact kind, chosen by the target's stage name (:data:`EXPORTERS`):

* ``evaluate``, ``sweep``, ``demo``, ``tracking``: the report. ``sweep``/``demo`` copy their ``report/``
  sidecars (``report.md``, ``spl.png``, ``sr.png``, ``rows.csv``, ``trajectories.rrd``), ``tracking`` its
  ``report.md`` and ``episodes.csv``; ``evaluate`` stores rows but no report, so its rows are rendered with the
  sweep's report writer (:func:`pipeline.report.write_report`: ``report.md``, ``spl.png``, ``sr.png``,
  ``rows.csv``).
* ``splat``: ``splat.ply``, the standard 3DGS PLY, byte for byte (z up, metres). With ``y_up``:
  ``splat-y-up.ply``, the same splat turned into the y-up frame of common viewers by the rotation
  :data:`Y_UP` ``(x, y, z) -> (x, z, -y)`` (a proper rotation, -90 deg about x): positions, the Gaussians'
  rotations (quaternions) and their view-dependent colour (the SH coefficients of degree >= 1) are rotated
  together; scales, opacities and DC colours do not change.
* ``sfm``: ``sparse/0/{cameras,images,points3D}.bin`` (plus the ``rigs.bin``/``frames.bin`` that COLMAP 4
  writes), the COLMAP model with its poses and points mapped by the artefact's metric Sim(3)
  (``metric_from_sfm``, fitted to odometry) into the metric world frame, and ``images/``: the exploration images
  the model names, as stored in the explore artefact (JPEG bytes unchanged, ``<index>.jpg``; a PNG DB gives
  ``.png``). The SfM ran on PNG copies named ``<index>.png``; the exported model names the files written.
* ``rollout``: ``episode-<i>.mp4`` per episode that ran a step: the observation beside the subgoal image
  (``/rollout/observation`` | ``/rollout/subgoal``), one frame per 0.5 s control step, 2 fps (H.264 through
  imageio-ffmpeg's bundled ffmpeg).
* ``targets``: ``episode-<i>/0.png, 1.png, ...``, each episode's target views as the topological map that
  visualnav-transformer's ``navigate.py`` follows (the last is the goal), and ``poses.csv`` (their poses).
* any target: with an ``rrd`` list, ``<stage>.rrd``, the Rerun recording :func:`pipeline.replay.build_recording`
  builds (as ``pipeline replay`` does).

No stage runs: artefacts are read with :class:`~pipeline.io.mcap_io.McapReader` (sidecars checked against their
sha256). Files are written into a hidden ``DIR/.tmp-export-*`` folder first and renamed into place (one
``os.replace`` each, same file system) only once all of them are complete and none would overwrite an existing
file (unless ``force``), so a refused or failed export leaves no file in DIR; a killed one leaves only that
hidden folder, which may be deleted.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from pipeline.core.cache import Cache
from pipeline.core.stage import Artefact
from pipeline.errors import InputError, UsageError
from pipeline.io.mcap_io import McapReader

if TYPE_CHECKING:
    from pipeline.splat.model import GaussianModel

Y_UP: NDArray[np.float64] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""y-up (viewer) frame from z-up (metric world) frame: ``(x, y, z) -> (x, z, -y)``."""

VIDEO_FPS = 2.0  # one frame per 0.5 s control step
OBSERVATION_TOPIC, SUBGOAL_TOPIC = "/rollout/observation", "/rollout/subgoal"
REPORT_SUFFIXES = (".md", ".png", ".csv", ".rrd")
REPORT_PREFIX = {"sweep": "report/", "demo": "report/", "tracking": ""}  # where each stage keeps its report
_GAP_PX = 4  # grey gap between observation and subgoal in a video frame


@dataclass(frozen=True)
class ExportSource:
    """A cached target to export.

    Attributes:
        stage: its stage name (selects the exporter).
        artefact: its published cache entry.
        cache: the cache it lives in (for its inputs).
    """

    stage: str
    artefact: Artefact
    cache: Cache

    def open(self) -> McapReader:
        """The target's MCAP, validated (its file against the entry's manifest, CRCs)."""
        return McapReader(self.artefact.mcap)

    def input(self, name: str) -> Artefact:
        """The cached input ``name`` the artefact was computed from (by the key in its manifest).

        Raises:
            InputError: the manifest names no such input, or that entry is no longer cached.
        """
        inp = dict(self.artefact.manifest.get("inputs", {})).get(name)
        if not isinstance(inp, dict) or "key" not in inp:
            raise InputError(f"{self.artefact.mcap}: no input '{name}' in its manifest")
        art = self.cache.lookup(str(inp["key"]))
        if art is None:
            raise InputError(f"{self.artefact.mcap}: its input {name} ({str(inp['key'])[:12]}) is not cached any "
                             f"more; run `pipeline run {self.stage}` with the same parameters")
        return art


@dataclass(frozen=True)
class ExportOptions:
    """Args:
    y_up: splat: write the y-up PLY instead of the z-up one.
    """

    y_up: bool = False


@dataclass(frozen=True)
class Written:
    """One group of exported files (one printed line).

    Attributes:
        kind: what they are (``report``, ``splat``, ``colmap``, ``images``, ``videos``, ``rerun``).
        files: their paths relative to DIR.
        note: a short description.
    """

    kind: str
    files: tuple[str, ...]
    note: str = ""

    def line(self) -> str:
        """``kind  N files: a, b, ... (note)``, at most 4 names."""
        names = ", ".join(self.files[:4]) + (f", ... ({len(self.files) - 4} more)" if len(self.files) > 4 else "")
        head = f"{len(self.files)} files: {names}" if len(self.files) != 1 else names
        if not self.files:
            head = "no files"
        return f"{self.kind:8s} {head}" + (f" ({self.note})" if self.note else "")


Exporter = Callable[[ExportSource, Path, ExportOptions], list[Written]]


def _rel(paths: list[Path], root: Path) -> tuple[str, ...]:
    return tuple(sorted(p.relative_to(root).as_posix() for p in paths))


# ------------------------------------------------------------------------------------------------ report


def export_report(src: ExportSource, out: Path, opts: ExportOptions) -> list[Written]:
    """The report of an ``evaluate``, ``sweep``, ``demo`` or ``tracking`` artefact into ``out``.

    Args:
        src: the target.
        out: folder to write into (flat: the report's files keep their names).
        opts: unused.

    Returns:
        One group: the report's files.

    Raises:
        InputError: the artefact has no report sidecar (or no rows, for ``evaluate``), or one fails its sha256.
    """
    if src.stage == "evaluate":
        return [_evaluate_report(src, out)]
    prefix = REPORT_PREFIX.get(src.stage, "report/")
    paths: list[Path] = []
    with src.open() as r:
        names = sorted(n for n in r.sidecars() if n.startswith(prefix) and "/" not in n[len(prefix):]
                       and Path(n).suffix in REPORT_SUFFIXES)
        if not any(n.endswith(".md") for n in names):
            raise InputError(f"{src.artefact.mcap}: no report sidecar ({prefix}*.md)")
        for name in names:
            dst = out / Path(name).name
            shutil.copyfile(r.sidecar(name), dst)
            paths.append(dst)
    return [Written("report", _rel(paths, out), f"{src.stage} report")]


def _evaluate_report(src: ExportSource, out: Path) -> Written:
    from pipeline.artefacts.evaluate import read_rows
    from pipeline.report import write_report

    with src.open() as r:
        rows = read_rows(r)
    if not rows:
        raise InputError(f"{src.artefact.mcap}: no evaluation rows to report")
    cell = f"{rows[0].env}, DB {rows[0].db_size}, {rows[0].method}"
    paths = write_report(rows, out, f"GSplatVNM evaluation cell ({cell})", f"{len(rows)} episodes.")
    return Written("report", _rel(paths, out), f"evaluate report, rendered from its {len(rows)} rows")


def report_sidecar(stage: str, art: Artefact) -> Path | None:
    """The ``report.md`` in the cache of a ``sweep``/``demo``/``tracking`` artefact, or None (other stages).

    Args:
        stage: the artefact's stage name.
        art: the cache entry.

    Raises:
        InputError: the MCAP is unreadable, or the sidecar does not match its sha256.
    """
    if stage not in REPORT_PREFIX:
        return None
    with McapReader(art.mcap) as r:
        name = REPORT_PREFIX[stage] + "report.md"
        return r.sidecar(name) if name in r.sidecars() else None


# ------------------------------------------------------------------------------------------------- splat


def sh_basis(dirs: NDArray[np.float64], degree: int) -> NDArray[np.float64]:
    """Real SH basis values at directions, in the rasterizer's basis and order (its ``eval_sh``).

    ``eval_sh`` returns ``max(SH + 0.5, 0)``; with coefficients of 0.01 the sum stays within (0, 1), so the
    basis is ``(eval_sh - 0.5) / 0.01`` exactly up to float64 rounding.

    Args:
        dirs: (M, 3) directions (normalised by ``eval_sh``).
        degree: SH degree 0..3.

    Returns:
        (M, K) values, K = (degree + 1)^2.
    """
    import torch

    from pipeline.splat._project import eval_sh

    k = (degree + 1) ** 2
    m = dirs.shape[0]
    coeffs = (0.01 * torch.eye(k, dtype=torch.float64))[None, :, :, None].expand(m, k, k, 3)
    d = torch.from_numpy(np.ascontiguousarray(dirs, dtype=np.float64))[:, None, :].expand(m, k, 3)
    return ((eval_sh(degree, coeffs, d)[..., 0] - 0.5) / 0.01).numpy()


def sh_rotation(R: NDArray[np.float64], degree: int) -> NDArray[np.float64]:
    """The (K, K) matrix ``A`` that rotates SH coefficients with the frame: ``c' = A c``.

    ``c'`` seen from direction ``R d`` gives the colour ``c`` gives from ``d``: ``Y(R d) A = Y(d)``. Each band is
    closed under rotation, so ``A`` is block diagonal and exact (least squares on 64 directions spread over the
    sphere, residual at float64 rounding).

    Args:
        R: (3, 3) rotation.
        degree: SH degree 0..3.

    Returns:
        (K, K) float64, K = (degree + 1)^2.
    """
    n = 64
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5**0.5) * i
    dirs = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    y_new, y_old = sh_basis(dirs, degree), sh_basis(dirs @ R, degree)  # rows: Y(d'), Y(R^T d')
    A, *_ = np.linalg.lstsq(y_new, y_old, rcond=None)
    return np.asarray(A, dtype=np.float64)


def _quat_wxyz(R: NDArray[np.float64]) -> NDArray[np.float64]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat(canonical=True)  # w >= 0: R then R^T gives +1
    return np.array([w, x, y, z])


def _quat_mul(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Hamilton product ``a * b`` of (4,) and (N, 4) quaternions (w, x, y, z)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=1)


def rotate_splat(model: GaussianModel, R: NDArray[np.float64]) -> GaussianModel:
    """The splat in the frame ``x' = R x``: positions, rotations and view-dependent colour rotated together.

    Args:
        model: a :class:`~pipeline.splat.model.GaussianModel` (N Gaussians, SH degree 0..3).
        R: (3, 3) rotation (orthonormal, det +1).

    Returns:
        A new model: ``means' = means R^T``, ``quats' = q_R * quats`` (Hamilton, w x y z; norms kept),
        ``shN'`` rotated by :func:`sh_rotation`; log-scales, opacities and ``sh0`` copied.

    Raises:
        UsageError: ``R`` is not a rotation, or the SH degree is above 3.
    """
    import torch

    from pipeline.splat.model import GaussianModel

    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        raise UsageError("rotate_splat: R must be a 3x3 rotation")
    deg = model.sh_degree
    if deg > 3:
        raise UsageError(f"rotate_splat: SH degree {deg} is not supported (0..3)")
    means = model.means.detach().cpu().numpy().astype(np.float64) @ R.T
    quats = _quat_mul(_quat_wxyz(R), model.quats.detach().cpu().numpy().astype(np.float64))
    shN = model.shN.detach().cpu().numpy().astype(np.float64)  # (N, K-1, 3)
    if shN.shape[1]:
        shN = np.einsum("ij,njc->nic", sh_rotation(R, deg)[1:, 1:], shN)

    def f32(a: NDArray[np.float64]) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

    return GaussianModel(means=f32(means), log_scales=model.log_scales.detach().clone(), quats=f32(quats),
                         opacity_logits=model.opacity_logits.detach().clone(), sh0=model.sh0.detach().clone(),
                         shN=f32(shN))


def export_splat(src: ExportSource, out: Path, opts: ExportOptions) -> list[Written]:
    """The splat PLY of a ``splat`` artefact: ``splat.ply`` as stored, or ``splat-y-up.ply`` (see module doc).

    Args:
        src: the target.
        out: folder to write into.
        opts: ``y_up`` selects the y-up PLY.

    Returns:
        One group: the PLY.

    Raises:
        InputError: no ``splat.ply`` sidecar, or it fails its sha256 or does not parse.
    """
    from pipeline.splat.ply import ply_bytes, read_ply

    with src.open() as r:
        ply = r.sidecar("splat.ply")  # checked against its sha256
        if not opts.y_up:
            shutil.copyfile(ply, out / "splat.ply")
            return [Written("splat", ("splat.ply",), "3DGS PLY, z up, metres")]
        model = read_ply(ply)
    data = ply_bytes(rotate_splat(model, Y_UP))
    data = data.replace(b"comment Vertical Axis: z\n", b"comment Vertical Axis: y\n", 1)
    (out / "splat-y-up.ply").write_bytes(data)
    return [Written("splat", ("splat-y-up.ply",),
                    f"3DGS PLY, y up: (x, y, z) -> (x, z, -y), {model.num_gaussians} Gaussians")]


# -------------------------------------------------------------------------------------------------- sfm


def sim3d(sim3: NDArray[np.float64]) -> Any:
    """A ``pycolmap.Sim3d`` from a (4, 4) or (3, 4) similarity ``[[s R, t], [0, 1]]`` (R re-orthonormalised)."""
    import pycolmap

    A = np.asarray(sim3, dtype=np.float64)[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    if not s > 0:
        raise InputError(f"metric Sim(3) has scale {s}: not a similarity")
    U, _, Vt = np.linalg.svd(A / s)
    return pycolmap.Sim3d(s, pycolmap.Rotation3d(U @ Vt), np.asarray(sim3, dtype=np.float64)[:3, 3].copy())


def export_colmap(src: ExportSource, out: Path, opts: ExportOptions) -> list[Written]:
    """``sparse/0`` (the COLMAP model in the metric world frame) and ``images/`` of an ``sfm`` artefact.

    Args:
        src: the target; its ``explore`` input supplies the images.
        out: folder to write into.
        opts: unused.

    Returns:
        Two groups: the model's files and the image files (one per image the model names).

    Raises:
        InputError: a COLMAP sidecar is missing or fails its sha256, the model does not load, or an image name
            is not an index into the explore artefact's images.
    """
    import pycolmap

    from pipeline.artefacts.sfm import COLMAP_FILES, read_sfm

    with src.open() as r:
        sf = read_sfm(r)
        model_dir = {r.sidecar(f"colmap/{f}").parent for f in COLMAP_FILES}.pop()
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError/ValueError
        raise InputError(f"{model_dir}: the COLMAP model does not load: {e}") from None
    rec.transform(sim3d(sf.sim3))
    wanted: dict[int, list[tuple[int, str]]] = {}  # explore image index -> (COLMAP image id, name stem)
    for image_id, image in rec.images.items():
        stem = Path(str(image.name)).stem
        if not stem.isdigit():
            raise InputError(f"{model_dir}: image name {image.name!r} is not an explore image index")
        wanted.setdefault(int(stem), []).append((int(image_id), stem))
    explore = src.input("explore")
    img_dir = out / "images"
    img_dir.mkdir(parents=True)
    written: list[Path] = []
    formats: set[str] = set()
    with McapReader(explore.mcap) as r:
        for i, (_, msg) in enumerate(r.messages("/camera/image")):
            if i not in wanted:
                continue
            fmt = str(getattr(msg, "format", "")).lower()
            ext = {"jpeg": ".jpg", "jpg": ".jpg", "png": ".png"}.get(fmt)
            data = bytes(msg.data)
            if ext is None:  # some other encoding: decode, store as PNG
                from pipeline.io import messages as fx

                data, ext = fx.encode_png(fx.decode_image(msg, f"{explore.mcap}: topic '/camera/image'")), ".png"
            formats.add(ext[1:])
            for image_id, stem in wanted.pop(i):
                name = stem + ext  # the model's name, with the suffix of the bytes it now points at
                (img_dir / name).write_bytes(data)
                written.append(img_dir / name)
                rec.image(image_id).name = name
    if wanted:
        raise InputError(f"{explore.mcap}: the COLMAP model names image {min(wanted):05d}, beyond the "
                         f"explore artefact's {r.counts.get('/camera/image', 0)} images")
    sparse = out / "sparse" / "0"
    sparse.mkdir(parents=True)
    rec.write(str(sparse))
    model_files = sorted(p for p in sparse.iterdir() if p.is_file())
    return [
        Written("colmap", _rel(model_files, out),
                f"{rec.num_reg_images()} registered images, {rec.num_points3D()} points; metric world frame: "
                "z up, metres"),
        Written("images", _rel(written, out), f"{'/'.join(sorted(formats))} as stored in the explore artefact"),
    ]


# ---------------------------------------------------------------------------------------------- rollout


def _episode_of(frame_id: str, where: str) -> int:
    parts = frame_id.split("/")
    if len(parts) < 2 or parts[0] != "episode" or not parts[1].isdigit():
        raise InputError(f"{where}: frame id {frame_id!r} is not episode/<i>")
    return int(parts[1])


def side_by_side(obs: NDArray[np.uint8], sub: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """One video frame: the observation, a grey gap, the subgoal (resized to the observation's height).

    Args:
        obs: (H, W, 3) uint8.
        sub: (h, w, 3) uint8.

    Returns:
        (H', W', 3) uint8 with H' = H and W' = W + gap + w * H / h, both rounded up to even (H.264, yuv420p).
    """
    h, w = obs.shape[:2]
    if sub.shape[0] != h:
        from PIL import Image

        width = max(1, round(sub.shape[1] * h / sub.shape[0]))
        sub = np.asarray(Image.fromarray(sub).resize((width, h), Image.Resampling.BILINEAR))
    frame = np.concatenate([obs, np.full((h, _GAP_PX, 3), 128, np.uint8), sub], axis=1)
    pad_h, pad_w = frame.shape[0] % 2, frame.shape[1] % 2
    if pad_h or pad_w:
        frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)))
    return np.ascontiguousarray(frame)


class _Videos:
    """One MP4 writer at a time, a new file per episode (episodes must come one after another)."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.episode: int | None = None
        self.writer: Any = None
        self.frames: dict[int, int] = {}

    def append(self, episode: int, frame: NDArray[np.uint8], where: str) -> None:
        import imageio.v2 as imageio

        if episode != self.episode:
            self.close()
            if episode in self.frames:
                raise InputError(f"{where}: episode {episode}'s images are not contiguous in log time")
            self.writer = imageio.get_writer(self.path(episode), format="FFMPEG", mode="I", fps=VIDEO_FPS,
                                             codec="libx264", pixelformat="yuv420p", quality=8,
                                             macro_block_size=2, ffmpeg_log_level="error")
            self.episode, self.frames[episode] = episode, 0
        self.writer.append_data(frame)
        self.frames[episode] += 1

    def path(self, episode: int) -> Path:
        return self.out / f"episode-{episode:03d}.mp4"

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def export_videos(src: ExportSource, out: Path, opts: ExportOptions) -> list[Written]:
    """``episode-<i>.mp4`` per episode of a ``rollout`` artefact: observation beside subgoal, 2 fps.

    Args:
        src: the target.
        out: folder to write into.
        opts: unused.

    Returns:
        One group: the videos (none when no episode ran a control step).

    Raises:
        InputError: observations and subgoals do not pair up (count or log time), or an image does not decode.
    """
    from pipeline.io import messages as fx

    where = str(src.artefact.mcap)
    videos = _Videos(out)
    try:
        with src.open() as ro, src.open() as rs:  # two readers: the two topics are read side by side
            if OBSERVATION_TOPIC not in ro.topics:  # no episode ran a step (every one lacked targets)
                return [Written("videos", (), "no episode ran a control step")]
            obs_it: Iterator[tuple[int, Any]] = ro.messages(OBSERVATION_TOPIC)
            sub_it: Iterator[tuple[int, Any]] = rs.messages(SUBGOAL_TOPIC)
            if ro.counts.get(OBSERVATION_TOPIC) != rs.counts.get(SUBGOAL_TOPIC):
                raise InputError(f"{where}: {ro.counts.get(OBSERVATION_TOPIC)} observations but "
                                 f"{rs.counts.get(SUBGOAL_TOPIC)} subgoal images")
            for (t_obs, obs), (t_sub, sub) in zip(obs_it, sub_it, strict=True):
                if t_obs != t_sub:
                    raise InputError(f"{where}: observation at {t_obs} ns has no subgoal image (next: {t_sub} ns)")
                episode = _episode_of(obs.frame_id, f"{where}: topic '{OBSERVATION_TOPIC}'")
                frame = side_by_side(fx.decode_image(obs, f"{where}: topic '{OBSERVATION_TOPIC}'"),
                                     fx.decode_image(sub, f"{where}: topic '{SUBGOAL_TOPIC}'"))
                videos.append(episode, frame, where)
    finally:
        videos.close()
    files = [videos.path(e) for e in sorted(videos.frames)]
    n = sum(videos.frames.values())
    return [Written("videos", _rel(files, out),
                    f"observation | subgoal, {n} frames at {VIDEO_FPS:g} fps (0.5 s control steps)")]


def export_topomaps(src: ExportSource, out: Path, opts: ExportOptions) -> list[Written]:
    """The target views of a ``targets`` artefact as topological maps: ``episode-<i>/0.png, 1.png, ...`` (the
    folder layout visualnav-transformer's ``navigate.py`` reads from ``topomaps/images/<name>/``; the last image
    is the goal) and ``poses.csv``: per view its episode, index, kind (``view`` or ``goal``: the goal image,
    whose pose the CSV leaves empty), pose in the metric world frame (``x_m, y_m,
    yaw_rad``: the simulator's world, or a log's odometry frame; ``/targets/plan_world``) and in the splat frame
    (``/targets/plan``).

    Args:
        src: the target.
        out: folder to write into.
        opts: unused.

    Returns:
        Two groups: the images and the CSV.

    Raises:
        InputError: the views and the plan of an episode do not pair up, or an image does not decode.
    """
    import csv

    from PIL import Image

    from pipeline.artefacts.targets import read_targets
    from pipeline.io.schemas import pb

    with src.open() as r:
        seqs = read_targets(r)
        world = ({p.episode: p for p in r.read_all("/targets/plan_world", pb.Plan)}
                 if "/targets/plan_world" in r.topics else {})
    images: list[Path] = []
    rows: list[list[str]] = []
    for ep in sorted(seqs):
        seq = seqs[ep]
        if not seq.ok:
            continue
        folder = out / f"episode-{ep}"
        folder.mkdir(parents=True, exist_ok=True)
        wp = [(q.x, q.y, q.yaw) for q in world[ep].poses] if ep in world else []
        for k, rgb in enumerate(seq.images):
            path = folder / f"{k}.png"
            Image.fromarray(rgb).save(path)
            images.append(path)
            goal = k >= len(seq.poses)  # the goal image itself: its pose is the goal's (unknown for a user's image)
            splat = ["", "", ""] if goal else [f"{v:.6f}" for v in seq.poses[k]]
            w = ["", "", ""] if goal or k >= len(wp) else [f"{v:.6f}" for v in wp[k]]
            rows.append([str(ep), str(k), "goal" if goal else "view", *w, *splat])
    csv_path = out / "poses.csv"
    with open(csv_path, "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["episode", "index", "kind", "x_m", "y_m", "yaw_rad", "splat_x", "splat_y", "splat_yaw"])
        wr.writerows(rows)
    n_eps = len({r[0] for r in rows})
    return [Written("topomap", _rel(images, out), f"{n_eps} episodes; the last image of each is the goal"),
            Written("poses", (csv_path.name,), "metric world frame and splat frame per view")]


# --------------------------------------------------------------------------------------------- the rest


def export_rrd(artefacts: list[tuple[str, Path]], out: Path, name: str) -> Written:
    """``<name>.rrd``: the Rerun recording of ``artefacts`` (``(stage, mcap)`` in dependency order)."""
    from pipeline.replay import build_recording

    path = out / f"{name}.rrd"
    entities = build_recording(artefacts, path)
    return Written("rerun", (path.name,), f"{len(artefacts)} artefacts, {len(entities)} entities; `rerun {path.name}`")


EXPORTERS: dict[str, Exporter] = {
    "evaluate": export_report,
    "sweep": export_report,
    "demo": export_report,
    "tracking": export_report,
    "splat": export_splat,
    "sfm": export_colmap,
    "rollout": export_videos,
    "targets": export_topomaps,
}
"""Exporter by stage name (the target's kind)."""


def check_exportable(stage: str, rrd: bool, y_up: bool) -> None:
    """Raise :class:`UsageError` when the options export nothing for ``stage``, or ``y_up`` does not apply."""
    if y_up and stage != "splat":
        raise UsageError(f"export: --y-up applies to a splat, not to '{stage}'")
    if stage not in EXPORTERS and not rrd:
        raise UsageError(f"export: nothing to export for '{stage}' (exporters: {', '.join(EXPORTERS)}); "
                         "--rrd writes any target's Rerun recording")


def _check_destination(out: Path, files: list[Path], force: bool) -> None:
    clash = [f for f in files if (out / f).exists() or (out / f).is_symlink()]
    for f in files:
        for parent in list(f.parents)[:-1]:  # folders the file goes into must be folders
            if (out / parent).exists() and not (out / parent).is_dir():
                raise UsageError(f"export: {out / parent} exists and is not a folder")
        if (out / f).is_dir():
            raise UsageError(f"export: {out / f} is a folder; it would be replaced by a file")
    if clash and not force:
        more = f" (and {len(clash) - 1} more)" if len(clash) > 1 else ""
        raise UsageError(f"export: {out / clash[0]} exists{more}; nothing was written (--force overwrites)")


def export_target(src: ExportSource, out: Path, opts: ExportOptions, rrd: list[tuple[str, Path]] | None = None,
                  force: bool = False) -> list[Written]:
    """Export a cached target into the folder ``out`` (created if missing).

    Args:
        src: the target.
        out: destination folder.
        opts: exporter options.
        rrd: also write ``<stage>.rrd`` of these ``(stage, mcap)`` artefacts (None: no recording).
        force: overwrite existing files (other files in ``out`` are left alone).

    Returns:
        The groups of files written (paths relative to ``out``).

    Raises:
        UsageError: nothing to export, ``out`` is not a folder, or a file exists and ``force`` is off (then
            nothing is written).
        InputError: an artefact, sidecar or input is missing or corrupt (nothing is written).
    """
    check_exportable(src.stage, rrd is not None, opts.y_up)
    if out.exists() and not out.is_dir():
        raise UsageError(f"export: {out} exists and is not a folder")
    created, done = not out.exists(), False
    tmp: Path | None = None
    try:
        out.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".tmp-export-", dir=out))
        groups: list[Written] = []
        exporter = EXPORTERS.get(src.stage)
        if exporter is not None:
            groups += exporter(src, tmp, opts)
        if rrd is not None:
            groups.append(export_rrd(rrd, tmp, src.stage))
        files = sorted(p.relative_to(tmp) for p in tmp.rglob("*") if p.is_file())
        _check_destination(out, files, force)
        for f in files:  # every file is complete here; renames within one file system
            (out / f).parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp / f, out / f)
        done = True
        return groups
    except OSError as e:  # a full disk, no permission: one line, not a traceback
        raise InputError(f"export to {out}: {e}") from None
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        if created and not done and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # a failed export into a new folder leaves no empty folder either
