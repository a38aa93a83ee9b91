"""NoMaD training samples from trajectories, and an importer for the GNM dataset layout.

A trajectory is a sequence of RGB frames with planar poses (x, y, yaw) sampled at a fixed period (0.5 s in
our simulator, 4 Hz in the GNM datasets). Sampling follows visualnav-transformer ``vint_dataset.py``:

* current index ``curr`` in [context_size ws, T - end_slack - len_traj_pred ws); context curr-3ws..curr;
* goal offset ~ U{0 .. min(max_dist_cat, (T - 1 - curr) // ws)}; offset 0 is a **negative** (a random frame
  of another trajectory, distance label max_dist_cat); otherwise goal = curr + offset ws, label = offset;
* action labels = the next ``len_traj_pred`` positions (every ws frames) in the current robot frame, tail
  padded with the last pose, divided by ``metric_waypoint_spacing * ws``;
* action_mask = min_action_distance < distance < max_action_distance and not negative.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from PIL import Image

from pipeline.geometry import waypoint_reach
from pipeline.vnm.errors import DatasetError, VnmConfigError
from pipeline.vnm.images import degrade_like_splat, normalize_images, resize_images


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One recorded trajectory.

    Attributes:
        images: (T, H, W, 3) uint8 RGB frames.
        poses: (T, 3) float64 planar poses (x, y, yaw) in the world frame (metres, radians).
        metric_waypoint_spacing: metres per frame step at typical speed (label scale; recon 0.25,
            our sim at full speed 0.125).
        name: identifier (folder name for GNM imports).
    """

    images: NDArray[np.uint8]
    poses: NDArray[np.float64]
    metric_waypoint_spacing: float
    name: str = ""

    def __post_init__(self) -> None:
        """Validate shapes.

        Raises:
            DatasetError: images/poses of the wrong shape or length.
        """
        if self.images.ndim != 4 or self.images.shape[-1] != 3 or self.images.dtype != np.uint8:
            raise DatasetError(
                f"trajectory {self.name!r}: images must be uint8 (T, H, W, 3), "
                f"got {self.images.dtype} {self.images.shape}"
            )
        if self.poses.shape != (self.images.shape[0], 3):
            raise DatasetError(
                f"trajectory {self.name!r}: poses must be ({self.images.shape[0]}, 3), got {self.poses.shape}"
            )
        if not self.metric_waypoint_spacing > 0:
            raise DatasetError(f"trajectory {self.name!r}: metric_waypoint_spacing must be > 0")

    def __len__(self) -> int:
        """Number of frames."""
        return int(self.images.shape[0])


@dataclass(frozen=True)
class DatasetConfig:
    """Sampling parameters (defaults: ``nomad.yaml`` / ``data_config.yaml``).

    Attributes:
        context_size: past frames in the context.
        len_traj_pred: predicted waypoints.
        waypoint_spacing: frames between waypoints/context frames.
        max_dist_cat: largest goal offset (frames / ws) and the negatives' distance label.
        min_action_distance: action loss only for distance > this.
        max_action_distance: action loss only for distance < this.
        end_slack: frames skipped at the end of each trajectory.
        negative_mining: offset 0 draws a negative goal (ViNG style).
        negatives_other_traj: draw negatives from a different trajectory when there is more than one.
        image_size: (w, h) network input.
        crop_aspect: centre-crop aspect before resizing (None = plain resize; NoMaD training uses 4/3).
    """

    context_size: int = 3
    len_traj_pred: int = 8
    waypoint_spacing: int = 1
    max_dist_cat: int = 20
    min_action_distance: int = 3
    max_action_distance: int = 20
    end_slack: int = 0
    negative_mining: bool = True
    negatives_other_traj: bool = True
    image_size: tuple[int, int] = (96, 96)
    crop_aspect: float | None = None

    def __post_init__(self) -> None:
        """Raises:
        VnmConfigError: a non-positive size or spacing.
        """
        for name in ("len_traj_pred", "waypoint_spacing", "max_dist_cat"):
            if getattr(self, name) < 1:
                raise VnmConfigError(f"DatasetConfig.{name} must be >= 1")
        if self.context_size < 0 or self.end_slack < 0:
            raise VnmConfigError("DatasetConfig.context_size and end_slack must be >= 0")


@dataclass(frozen=True)
class Batch:
    """A training batch.

    Attributes:
        obs: (B, 3 (context_size + 1), h, w) float normalised context frames, oldest first.
        goal: (B, 3, h, w) float normalised goal images.
        actions: (B, len_traj_pred, 2) future positions in spacing units (robot frame).
        distance: (B,) float temporal distance labels.
        action_mask: (B,) float 1 where the action loss applies.
        negative: (B,) bool negatives.
    """

    obs: torch.Tensor
    goal: torch.Tensor
    actions: torch.Tensor
    distance: torch.Tensor
    action_mask: torch.Tensor
    negative: torch.Tensor


def to_local(positions: NDArray[np.float64], origin: NDArray[np.float64], yaw: float) -> NDArray[np.float64]:
    """World positions -> robot frame (x forward, y left) of a pose at ``origin`` with heading ``yaw``.

    Args:
        positions: (N, 2) world xy.
        origin: (2,) robot xy.
        yaw: robot heading (rad).

    Returns:
        (N, 2) local xy.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    out: NDArray[np.float64] = (positions - origin) @ rot
    return out


def encode_features(extract: Callable[[torch.Tensor], torch.Tensor], images: torch.Tensor,
                    chunk: int = 256) -> torch.Tensor:
    """uint8 (N, 3, h, w) images -> float16 frozen-trunk features, ``chunk`` images per ``extract`` call."""
    with torch.no_grad():
        parts = [extract(normalize_images(images[i : i + chunk])) for i in range(0, len(images), chunk)]
    return torch.cat(parts).to(torch.float16)


@dataclass
class NomadDataset:
    """Sampling index + resized image cache over a list of trajectories.

    Args:
        trajectories: the source trajectories (at least one with enough frames).
        cfg: sampling parameters.
    """

    trajectories: list[Trajectory]
    cfg: DatasetConfig = field(default_factory=DatasetConfig)

    def __post_init__(self) -> None:
        """Build the index and the uint8 image cache.

        Raises:
            DatasetError: no trajectory yields a sample.
        """
        c = self.cfg
        ws = c.waypoint_spacing
        self._images = [resize_images(t.images, c.image_size, c.crop_aspect) for t in self.trajectories]
        index: list[tuple[int, int, int]] = []
        for ti, traj in enumerate(self.trajectories):
            n = len(traj)
            begin = c.context_size * ws
            end = n - c.end_slack - c.len_traj_pred * ws
            for curr in range(begin, end):
                max_off = min(c.max_dist_cat, (n - 1 - curr) // ws)
                index.append((ti, curr, max_off))
        if not index:
            raise DatasetError(
                "trajectories: no samples; each trajectory needs more than "
                f"{c.context_size * ws + c.len_traj_pred * ws + c.end_slack} frames"
            )
        self.index = index
        self._features: list[torch.Tensor] | None = None

    def use_features(self, extract: Callable[[torch.Tensor], torch.Tensor], chunk: int = 256) -> None:
        """Replace the image cache by per-frame features (frozen-encoder training: each frame is encoded once).

        Args:
            extract: (N, 3, h, w) normalised frames -> (N, C, fh, fw) features (no gradient).
            chunk: frames per ``extract`` call.
        """
        self._features = [encode_features(extract, imgs, chunk) for imgs in self._images]
        self._images = []  # replaced: the uint8 frames are not needed any more

    def _frames(self, ti: int) -> torch.Tensor:
        return self._features[ti] if self._features is not None else self._images[ti]

    def __len__(self) -> int:
        """Number of (trajectory, current frame) samples."""
        return len(self.index)

    def _actions(self, traj: Trajectory, curr: int) -> NDArray[np.float64]:
        c = self.cfg
        ws = c.waypoint_spacing
        idx = np.minimum(curr + ws * np.arange(c.len_traj_pred + 1), len(traj) - 1)
        pos = traj.poses[idx, :2]
        local = to_local(pos, traj.poses[curr, :2], float(traj.poses[curr, 2]))
        out: NDArray[np.float64] = local[1:] / (traj.metric_waypoint_spacing * ws)
        return out

    def _negative(self, ti: int, rng: np.random.Generator) -> tuple[int, int]:
        n_traj = len(self.trajectories)
        if self.cfg.negatives_other_traj and n_traj > 1:
            tj = int(rng.integers(0, n_traj - 1))
            tj = tj + 1 if tj >= ti else tj
        else:
            tj = int(rng.integers(0, n_traj))
        return tj, int(rng.integers(0, len(self.trajectories[tj])))

    def get(
        self, i: int, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, NDArray[np.float64], float, float, bool]:
        """One sample.

        Args:
            i: index into :attr:`index`.
            rng: RNG for the goal draw.

        Returns:
            (obs uint8 (3 (c + 1), h, w), goal uint8 (3, h, w), actions (T, 2), distance, action_mask,
            is_negative).
        """
        c = self.cfg
        ws = c.waypoint_spacing
        ti, curr, max_off = self.index[i]
        traj = self.trajectories[ti]
        ctx = [curr - k * ws for k in range(c.context_size, -1, -1)]
        frames = self._frames(ti)
        obs = frames[ctx].reshape(-1, *frames.shape[-2:])
        lo = 0 if c.negative_mining else 1
        off = int(rng.integers(lo, max(max_off, lo) + 1))
        negative = off == 0
        if negative:
            tj, gt = self._negative(ti, rng)
            goal = self._frames(tj)[gt]
            dist = float(c.max_dist_cat)
        else:
            goal = frames[curr + off * ws]
            dist = float(off)
        mask = float(c.min_action_distance < dist < c.max_action_distance and not negative)
        return obs, goal, self._actions(traj, curr), dist, mask, negative

    def batch(self, indices: NDArray[np.int64], rng: np.random.Generator) -> Batch:
        """Collate samples into a :class:`Batch` (images normalised here).

        Args:
            indices: (B,) sample indices.
            rng: RNG for the goal draws.

        Returns:
            The batch.
        """
        items = [self.get(int(i), rng) for i in indices]
        return collate(items, self._features is not None)


def load_gnm_trajectory(folder: str | Path, metric_waypoint_spacing: float) -> Trajectory:
    """Read one GNM-layout trajectory: ``traj_data.pkl`` ({"position", "yaw"}) + ``{0..T-1}.jpg``.

    Args:
        folder: the trajectory folder.
        metric_waypoint_spacing: metres per frame of that dataset (recon 0.25, go_stanford 0.12, ...).

    Returns:
        The trajectory (images in frame order, poses (T, 3)).

    Raises:
        DatasetError: missing/invalid ``traj_data.pkl``, missing frames or inconsistent image sizes.
    """
    d = Path(folder)
    pkl = d / "traj_data.pkl"
    if not pkl.is_file():
        raise DatasetError(f"{pkl}: missing traj_data.pkl")
    try:
        with pkl.open("rb") as f:
            data = pickle.load(f)  # noqa: S301 - the GNM layout is a pickle by definition
    except Exception as exc:  # noqa: BLE001
        raise DatasetError(f"{pkl}: unreadable ({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
        raise DatasetError(f"{pkl}: expected a dict with 'position' and 'yaw'")
    pos = np.asarray(data["position"], dtype=np.float64)
    yaw = np.asarray(data["yaw"], dtype=np.float64).reshape(-1)
    if pos.ndim != 2 or pos.shape[1] < 2 or yaw.shape[0] != pos.shape[0]:
        raise DatasetError(
            f"{pkl}: 'position' must be (T, 2) and 'yaw' (T,), got {pos.shape} and {yaw.shape}"
        )
    frames = []
    size: tuple[int, int] | None = None
    for i in range(pos.shape[0]):
        p = d / f"{i}.jpg"
        if not p.is_file():
            raise DatasetError(f"{p}: missing frame {i} of {pos.shape[0]}")
        with Image.open(p) as im:
            arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
        if size is None:
            size = arr.shape[:2]
        elif arr.shape[:2] != size:
            raise DatasetError(f"{p}: image size {arr.shape[:2]} differs from frame 0 {size}")
        frames.append(arr)
    poses = np.concatenate([pos[:, :2], yaw[:, None]], axis=1)
    return Trajectory(np.stack(frames), poses, metric_waypoint_spacing, name=d.name)


def load_gnm_dataset(
    root: str | Path, metric_waypoint_spacing: float, split_file: str | Path | None = None
) -> list[Trajectory]:
    """Import a GNM-layout dataset folder (``<root>/<traj>/traj_data.pkl`` + numbered JPEGs).

    Args:
        root: dataset folder.
        metric_waypoint_spacing: metres per frame of that dataset.
        split_file: optional ``traj_names.txt`` (one trajectory folder name per line); default all sub-folders
            holding a ``traj_data.pkl``, sorted by name.

    Returns:
        Trajectories in split/sorted order.

    Raises:
        DatasetError: missing root, empty dataset, or a bad trajectory.
    """
    r = Path(root)
    if not r.is_dir():
        raise DatasetError(f"{r}: dataset folder not found")
    if split_file is not None:
        sp = Path(split_file)
        if not sp.is_file():
            raise DatasetError(f"{sp}: split file not found")
        names = [ln.strip() for ln in sp.read_text().splitlines() if ln.strip()]
    else:
        names = sorted(p.name for p in r.iterdir() if (p / "traj_data.pkl").is_file())
    if not names:
        raise DatasetError(f"{r}: no trajectories (no */traj_data.pkl)")
    return [load_gnm_trajectory(r / n, metric_waypoint_spacing) for n in names]


class TrackArrays(Protocol):
    """The labelled states of one tracking drive, as :class:`pipeline.sim.tracks.TrackEpisode` holds them."""

    frames: NDArray[np.uint8]
    actions: NDArray[np.float64]
    target_steps: NDArray[np.float64]
    target_passed: NDArray[np.bool_]
    target_images: NDArray[np.uint8]


def draw_target(steps: NDArray[np.float64], max_dist_cat: int, rng: np.random.Generator) -> int:
    """The goal of a tracking-drive sample: a target drawn uniformly among those within ``max_dist_cat`` expert
    steps of the state (``steps``: (M,) steps to each target), the nearest one when none is."""
    near = np.flatnonzero(steps <= max_dist_cat)
    return int(near[rng.integers(0, len(near))]) if len(near) else int(np.argmin(steps))


_ImageSets = tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]


def _map_sets(fn: Callable[[torch.Tensor], torch.Tensor], sets: _ImageSets) -> _ImageSets:
    """``fn`` applied to every tensor of (frames, targets, degraded targets), per drive."""
    a, b, c = ([fn(x) for x in xs] for xs in sets)
    return a, b, c


@dataclass(frozen=True, eq=False)
class TrackSequence:
    """One tracking drive as training data (``pipeline.sim.tracks``): states labelled by an expert.

    Attributes:
        frames: (T, H, W, 3) uint8 observations, 0.5 s apart (the context of frame t is t-3 .. t, the first
            frame repeated before the start, as the navigator fills its queue).
        actions: (T, len_traj_pred, 2) expert waypoints in the robot frame (m).
        target_steps: (T, M) expert steps from each state to each target.
        target_passed: (T, M) bool: the target is behind the state (no action label towards it).
        target_images: (M, H, W, 3) uint8 target views (the last is the goal image).
        metric_waypoint_spacing: metres per step (action label scale).
        name: identifier.
    """

    frames: NDArray[np.uint8]
    actions: NDArray[np.float64]
    target_steps: NDArray[np.float64]
    target_passed: NDArray[np.bool_]
    target_images: NDArray[np.uint8]
    metric_waypoint_spacing: float
    name: str = ""

    def __post_init__(self) -> None:
        """Raises:
        DatasetError: inconsistent shapes.
        """
        t, m = self.frames.shape[0], self.target_images.shape[0]
        if (self.frames.ndim != 4 or self.frames.dtype != np.uint8 or self.target_images.ndim != 4
                or self.actions.shape[0] != t or self.target_steps.shape != (t, m)
                or self.target_passed.shape != (t, m) or t < 1 or m < 1):
            raise DatasetError(f"track {self.name!r}: inconsistent shapes (frames {self.frames.shape}, "
                               f"actions {self.actions.shape}, target_steps {self.target_steps.shape}, "
                               f"targets {self.target_images.shape})")

    def __len__(self) -> int:
        """Number of states."""
        return int(self.frames.shape[0])

    @classmethod
    def from_episode(cls, episode: TrackArrays, metric_waypoint_spacing: float, name: str = "") -> TrackSequence:
        """The training data of a drive recorded in memory (:func:`pipeline.sim.tracks.tracking_drives`' episodes).

        Args:
            episode: the drive's frames, expert labels and target views (its arrays are shared, not copied).
            metric_waypoint_spacing: metres per step (action label scale).
            name: identifier.

        Raises:
            DatasetError: inconsistent shapes.
        """
        return cls(frames=episode.frames, actions=episode.actions, target_steps=episode.target_steps,
                   target_passed=episode.target_passed, target_images=episode.target_images,
                   metric_waypoint_spacing=metric_waypoint_spacing, name=name)


@dataclass
class TrackDataset:
    """Samples of tracking drives: (context, target view, expert waypoints, expert temporal distance).

    Per sample (a state t of a drive): with probability ``negative_prob`` the goal is a target view of another
    drive (label ``max_dist_cat``, no action loss); otherwise a target of this drive drawn uniformly among
    those within ``max_dist_cat`` steps (the nearest one when none is), label = the expert's steps clipped to
    ``max_dist_cat``, action loss unless the target is behind the state. The interface is
    :class:`NomadDataset`'s (``use_features``, ``batch``, ``len``), so :func:`pipeline.vnm.train.train` takes
    either.

    With ``degraded_prob`` > 0 a goal is, that often, a splat-like degraded copy of the target view
    (:func:`pipeline.vnm.images.degrade_like_splat`, one fixed copy per target, seeded by ``seed``).

    With ``stuck_stop_m`` > 0 a state whose expert label is a stop (every waypoint within that radius) although the
    goal is more than a step away gets no action loss: the expert did not arrive there but was blocked (pressed
    into a corner until the drive is cut as stuck) or turned in place, and NoMaD's waypoints, positions only,
    would teach "arrived" mid-path. Its distance labels still count.

    With ``flip_prob`` > 0 a sample is, that often, shown in the mirrored world: context and goal flipped left to
    right and the waypoints' lateral coordinate negated (the temporal distance is unchanged). A scene and its
    mirror image are different scenes to the encoder, so this doubles the scenes it learns from.

    Args:
        tracks: the drives.
        cfg: sampling parameters (context size, horizon, image size, max_dist_cat).
        negative_prob: share of negatives.
        degraded_prob: share of goals shown as their degraded copy.
        seed: seed of the degradations.
        flip_prob: share of samples shown mirrored.
        stuck_stop_m: radius (m) of a stop label that is masked away from the goal; 0: every label counts.
    """

    tracks: list[TrackSequence]
    cfg: DatasetConfig = field(default_factory=DatasetConfig)
    negative_prob: float = 0.1
    degraded_prob: float = 0.0
    seed: int = 0
    flip_prob: float = 0.0
    stuck_stop_m: float = 0.0

    def __post_init__(self) -> None:
        """Resize the frames and targets and index the states.

        Raises:
            DatasetError: no drive.
        """
        if not self.tracks:
            raise DatasetError("tracks: no tracking drives")
        c = self.cfg
        self._frames = [resize_images(t.frames, c.image_size, c.crop_aspect) for t in self.tracks]
        self._targets = [resize_images(t.target_images, c.image_size, c.crop_aspect) for t in self.tracks]
        self._degraded: list[torch.Tensor] = []
        if self.degraded_prob > 0:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5B]))
            self._degraded = [resize_images(degrade_like_splat(t.target_images, rng), c.image_size, c.crop_aspect)
                              for t in self.tracks]
        self.index = [(ti, t) for ti, tr in enumerate(self.tracks) for t in range(tr.frames.shape[0])]
        # Per drive and state: the label is a stop short of the goal (the last target, > 1 expert step away).
        self._stuck = [(waypoint_reach(tr.actions) < self.stuck_stop_m)
                       & (tr.target_steps[:, -1] > 1.0) for tr in self.tracks]
        self._features = False
        # Mirrored copies (frames, targets, degraded targets flipped along their width), only when flips are drawn.
        self._mirror: _ImageSets | None = None
        if self.flip_prob > 0:
            self._mirror = _map_sets(lambda x: x.flip(-1), (self._frames, self._targets, self._degraded))

    def use_features(self, extract: Callable[[torch.Tensor], torch.Tensor], chunk: int = 256) -> None:
        """Replace frames and targets (and their mirror images) by frozen-trunk features (each image encoded
        once)."""
        def encode(x: torch.Tensor) -> torch.Tensor:
            return encode_features(extract, x, chunk)

        self._frames, self._targets, self._degraded = _map_sets(encode, (self._frames, self._targets, self._degraded))
        if self._mirror is not None:
            self._mirror = _map_sets(encode, self._mirror)
        self._features = True

    def __len__(self) -> int:
        """Number of states."""
        return len(self.index)

    def get(
        self, i: int, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, NDArray[np.float64], float, float, bool]:
        """One sample: (obs, goal, actions (T, 2) in spacing units, distance, action_mask, is_negative)."""
        c = self.cfg
        ti, t = self.index[i]
        tr = self.tracks[ti]
        # The flip is drawn only when enabled, so flip_prob = 0 keeps every other draw (and artefact) as before.
        mirror = self._mirror if self._mirror is not None and rng.random() < self.flip_prob else None
        flip = mirror is not None
        all_frames, all_targets, all_degraded = mirror or (self._frames, self._targets, self._degraded)
        frames = all_frames[ti]
        ctx = [max(t - k * c.waypoint_spacing, 0) for k in range(c.context_size, -1, -1)]
        obs = frames[ctx].reshape(-1, *frames.shape[-2:])
        actions = tr.actions[t] / tr.metric_waypoint_spacing
        if flip:
            actions = actions * np.array([1.0, -1.0])
        if len(self.tracks) > 1 and rng.random() < self.negative_prob:
            tj = int(rng.integers(0, len(self.tracks) - 1))
            tj = tj + 1 if tj >= ti else tj
            goal = all_targets[tj][int(rng.integers(0, all_targets[tj].shape[0]))]
            return obs, goal, actions, float(c.max_dist_cat), 0.0, True
        steps = tr.target_steps[t]
        k = draw_target(steps, c.max_dist_cat, rng)
        dist = float(min(steps[k], c.max_dist_cat))
        mask = 0.0 if tr.target_passed[t, k] or self._stuck[ti][t] else 1.0
        degraded = self._degraded and rng.random() < self.degraded_prob
        goal = (all_degraded if degraded else all_targets)[ti][k]
        return obs, goal, actions, dist, mask, False

    def batch(self, indices: NDArray[np.int64], rng: np.random.Generator) -> Batch:
        """Collate samples into a :class:`Batch`."""
        items = [self.get(int(i), rng) for i in indices]
        return collate(items, self._features)


def collate(items: list[tuple[torch.Tensor, torch.Tensor, NDArray[np.float64], float, float, bool]],
            features: bool) -> Batch:
    """Samples -> :class:`Batch` (uint8 images normalised here; features only cast to float)."""
    if features:
        obs = torch.stack([it[0] for it in items]).float()
        goal = torch.stack([it[1] for it in items]).float()
    else:
        obs = normalize_images(
            torch.stack([it[0] for it in items]).reshape(len(items), -1, 3, *items[0][0].shape[-2:])
        ).flatten(1, 2)
        goal = normalize_images(torch.stack([it[1] for it in items]))
    return Batch(
        obs=obs,
        goal=goal,
        actions=torch.tensor(np.stack([it[2] for it in items]), dtype=torch.float32),
        distance=torch.tensor([it[3] for it in items], dtype=torch.float32),
        action_mask=torch.tensor([it[4] for it in items], dtype=torch.float32),
        negative=torch.tensor([it[5] for it in items], dtype=torch.bool),
    )
