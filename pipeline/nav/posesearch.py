"""Global pose search in the splat from one image (GSplatVNM eq. 2) with Optuna TPE.

``L(q) = perceptual_distance(I*, render(q)) + collision_penalty * 1[robot sphere at q collides]`` is
minimised over
``q = (x, y, yaw)`` with a seeded ``TPESampler`` (multivariate, constant liar so batches of trials can be
asked and
rendered together). ``x, y`` bounds = the DB camera positions' bounding box grown by ``bounds_margin``; yaw in
[-pi, pi). The fixed z, roll and pitch live in the render callback (see
:class:`pipeline.nav.camera.CameraRig`).

Beyond the paper:

* **Retrieval seeding**: the ``n_seeds`` DB images whose global descriptors (pooled EfficientNet-Lite0
  features,
  cosine similarity) are closest to the target's are enqueued as the first trials (``study.enqueue_trial``).
* **Coarse-to-fine sweep** (``grid_spacing`` > 0): the perceptual loss's basin is narrow (about 0.25 m and
  20 deg in our scenes), so a query that faces a direction no DB image faces is often missed by retrieval
  seeds and TPE alike. Before TPE, every pose of a lattice over the bounds (``grid_spacing`` apart, cells
  that collide dropped) times ``grid_yaws`` headings is scored with a cheap, smoother *coarse* loss (a
  low-resolution render and metric, whose basin is wider); the ``grid_keep`` best distinct basins are
  refined with the coarse loss (``grid_refine_evals`` each) and enqueued as the first fine trials. The
  lattice does not depend on the query: :func:`build_coarse_bank` renders and encodes it once per map, and
  every query's sweep is then one feature comparison (the same losses).
* **Local refinement**: the last ``refine_fraction`` of the trial budget runs a (1+lambda) evolution strategy
  from
  each of the ``refine_starts`` best distinct basins found so far (Gaussian steps from a seeded
  ``numpy.random.Generator``; step x1.5 after an improvement, x0.6 otherwise), racing them by successive
  halving
  (the worse half is dropped every ``refine_rounds_per_stage`` batches, down to two basins); the samples are
  enqueued into the same
  study, so they count as trials and show in its history.
* **Confidence**: ``1 - exp(-gap / confidence_temperature)`` where ``gap`` is the loss of the best trial
  *outside*
  the best trial's basin (farther than ``basin_radius`` or ``basin_yaw_deg`` away) minus the best loss: 0
  when a
  different pose explains the image equally well, -> 1 when the best basin is clearly better (1 if no trial
  lies
  outside the basin).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import optuna
import torch
from numpy.typing import NDArray

from pipeline.nav.ellipsoid import EllipsoidSet
from pipeline.nav.errors import NavInputError
from pipeline.nav.perceptual import EfficientNetPerceptual, ImageBatch, PerceptualDistance

F64 = NDArray[np.float64]
BoolA = NDArray[np.bool_]
RenderFn = Callable[[F64], ImageBatch]
CollisionFn = Callable[[F64], BoolA]


@dataclass(frozen=True)
class PoseSearchConfig:
    """Pose search settings.

    Attributes:
        n_trials: fine loss evaluations (renders), seeds, sweep winners and refinement included.
        batch_size: trials asked, rendered and scored together.
        seed: seed of the TPE sampler and of the refinement RNG.
        n_seeds: DB images enqueued by retrieval (0 disables seeding).
        n_startup_trials: TPE's random start-up trials.
        bounds_margin: growth of the DB xy bounding box.
        collision_penalty: weight of the collision indicator (paper: 1).
        refine_fraction: share of ``n_trials`` spent on local refinement around the incumbent (0 = pure TPE).
        refine_sigma_xy: initial xy step of the refinement (world units; scale it with the scene).
        refine_sigma_yaw: initial yaw step of the refinement (rad).
        refine_starts: number of distinct basins (best trials farther apart than the basin size) refined at
        first.
        refine_rounds_per_stage: refinement rounds (batches) after which the worse half of the basins is
        dropped.
        basin_radius: xy radius of the best trial's basin (confidence).
        basin_yaw_deg: yaw half-width of the basin (deg).
        confidence_temperature: loss scale of the confidence.
        grid_spacing: lattice step of the coarse sweep (world units; 0 = no sweep).
        grid_yaws: headings per lattice cell (evenly spaced from 0).
        grid_keep: distinct coarse basins refined and handed to the fine search.
        grid_refine_evals: coarse evaluations of the local refinement of each kept basin.
    """

    n_trials: int = 200
    batch_size: int = 8
    seed: int = 0
    n_seeds: int = 5
    n_startup_trials: int = 20
    bounds_margin: float = 0.5
    collision_penalty: float = 1.0
    refine_fraction: float = 0.5
    refine_sigma_xy: float = 0.3
    refine_sigma_yaw: float = 0.2
    refine_starts: int = 6
    refine_rounds_per_stage: int = 2
    basin_radius: float = 0.5
    basin_yaw_deg: float = 30.0
    confidence_temperature: float = 0.05
    grid_spacing: float = 0.0
    grid_yaws: int = 12
    grid_keep: int = 8
    grid_refine_evals: int = 24

    def __post_init__(self) -> None:
        for name in ("n_trials", "batch_size"):
            if getattr(self, name) < 1:
                raise NavInputError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.refine_starts < 1 or self.refine_rounds_per_stage < 1:
            raise NavInputError(
                f"refine_starts and refine_rounds_per_stage must be >= 1, got {self.refine_starts}, "
                f"{self.refine_rounds_per_stage}"
            )
        if self.grid_spacing < 0 or self.grid_yaws < 1 or self.grid_keep < 1 or self.grid_refine_evals < 0:
            raise NavInputError(
                "grid_spacing must be >= 0, grid_yaws and grid_keep >= 1 and grid_refine_evals >= 0, got "
                f"{self.grid_spacing}, {self.grid_yaws}, {self.grid_keep}, {self.grid_refine_evals}"
            )
        for name in ("n_seeds", "n_startup_trials"):
            if getattr(self, name) < 0:
                raise NavInputError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.refine_fraction < 1.0:
            raise NavInputError(f"refine_fraction must be in [0, 1), got {self.refine_fraction}")
        for name in ("bounds_margin", "collision_penalty"):
            if not getattr(self, name) >= 0:
                raise NavInputError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in (
            "refine_sigma_xy",
            "refine_sigma_yaw",
            "basin_radius",
            "basin_yaw_deg",
            "confidence_temperature",
        ):
            if not getattr(self, name) > 0:
                raise NavInputError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class PoseEstimate:
    """Result of :func:`search_pose`.

    Attributes:
        x, y, yaw: best pose (yaw in [-pi, pi)).
        loss: its loss (perceptual distance + collision penalty).
        confidence: in [0, 1] (see module docstring).
        trials: number of fine loss evaluations.
        runner_up_gap: best loss outside the best basin minus ``loss`` (inf if none).
        seed_indices: DB indices enqueued by retrieval (best match first).
        history_poses: (T, 3) every evaluated pose in trial order.
        history_losses: (T,) their losses.
        coarse_trials: coarse-loss evaluations of the sweep (0 without one).
        sweep_poses: (K, 3) the refined coarse basins handed to the fine search, best first.
    """

    x: float
    y: float
    yaw: float
    loss: float
    confidence: float
    trials: int
    runner_up_gap: float
    seed_indices: tuple[int, ...] = ()
    history_poses: F64 = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    history_losses: F64 = field(default_factory=lambda: np.zeros(0), repr=False)
    coarse_trials: int = 0
    sweep_poses: F64 = field(default_factory=lambda: np.zeros((0, 3)), repr=False)

    @property
    def pose(self) -> tuple[float, float, float]:
        """``(x, y, yaw)``."""
        return (self.x, self.y, self.yaw)


def retrieve(target_descriptor: F64, db_descriptors: F64, k: int) -> NDArray[np.intp]:
    """Indices of the ``k`` DB descriptors most cosine-similar to the target (best first, ties by index).

    Args:
        target_descriptor: (D,) descriptor.
        db_descriptors: (N, D) descriptors.
        k: number of results (clipped to N).

    Returns:
        (min(k, N),) indices.
    """
    t = np.asarray(target_descriptor, dtype=np.float64).ravel()
    db = np.asarray(db_descriptors, dtype=np.float64)
    if db.ndim != 2 or db.shape[1] != t.shape[0]:
        raise NavInputError(f"db_descriptors: expected (N, {t.shape[0]}), got {db.shape}")
    sim = (db @ t) / (np.linalg.norm(db, axis=1) * np.linalg.norm(t) + 1e-12)
    order = np.lexsort((np.arange(sim.shape[0]), -sim))
    return order[: min(k, sim.shape[0])]


def sweep_lattice(lo: F64, hi: F64, spacing: float, n_yaws: int, collision_fn: CollisionFn | None) -> F64:
    """The coarse sweep's poses: a square lattice over ``[lo, hi]`` (cell centres, ``spacing`` apart) without
    the cells where ``collision_fn`` reports a collision, times ``n_yaws`` evenly spaced headings.

    Args:
        lo, hi: (2,) xy bounds.
        spacing: lattice step (> 0).
        n_yaws: headings per cell (>= 1).
        collision_fn: ``poses (B, 3) -> (B,) bool`` or None (keep every cell).

    Returns:
        (P * n_yaws, 3) poses, cell-major (row-major over y, then x), yaws ``2 pi k / n_yaws`` wrapped to
        [-pi, pi).

    Raises:
        NavInputError: a non-positive spacing or heading count.
    """
    if not spacing > 0 or n_yaws < 1:
        raise NavInputError(f"sweep_lattice: spacing must be > 0 and n_yaws >= 1, got {spacing}, {n_yaws}")
    axes = []
    for d in range(2):
        n = max(1, int(math.floor((hi[d] - lo[d]) / spacing)))
        off = 0.5 * ((hi[d] - lo[d]) - (n - 1) * spacing)
        axes.append(lo[d] + off + spacing * np.arange(n))
    gx, gy = np.meshgrid(axes[0], axes[1])
    cells = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    if collision_fn is not None and len(cells):
        cells = cells[~np.asarray(collision_fn(cells), dtype=bool).reshape(-1)]
    yaws = np.asarray(_wrap(2.0 * np.pi * np.arange(n_yaws) / n_yaws), dtype=np.float64)
    return np.column_stack([np.repeat(cells[:, :2], n_yaws, axis=0), np.tile(yaws, len(cells))])


def sweep_basin(cfg: PoseSearchConfig) -> tuple[float, float]:
    """The coarse sweep's basin: ``(xy radius, yaw half-width in rad)`` within which two lattice poses count as one
    basin (at least one lattice step and one heading step, so neighbours of a cell merge)."""
    return max(cfg.basin_radius, cfg.grid_spacing), max(math.radians(cfg.basin_yaw_deg), math.pi / cfg.grid_yaws)


def _coarse_sweep(
    target: ImageBatch,
    render_fn: RenderFn,
    metric: PerceptualDistance,
    collision_fn: CollisionFn | None,
    lo: F64,
    hi: F64,
    cfg: PoseSearchConfig,
    rng: np.random.Generator,
    bank: CoarseBank | None = None,
) -> tuple[F64, int]:
    """Score the lattice with the coarse loss (from ``bank``'s features when given), then refine its
    ``grid_keep`` best distinct basins.

    Returns:
        ((K, 3) refined basins, best first; number of coarse evaluations).
    """
    if bank is not None:
        if (bank.spacing, bank.n_yaws) != (float(cfg.grid_spacing), int(cfg.grid_yaws)):
            raise NavInputError(
                f"coarse_bank: built with spacing {bank.spacing} and {bank.n_yaws} yaws, the search asks for "
                f"{cfg.grid_spacing} and {cfg.grid_yaws}"
            )
        if not isinstance(metric, EfficientNetPerceptual):
            raise NavInputError("coarse_bank: needs an EfficientNetPerceptual coarse metric")
        grid = bank.poses
    else:
        grid = sweep_lattice(lo, hi, cfg.grid_spacing, cfg.grid_yaws, collision_fn)
    if len(grid) == 0:
        return np.zeros((0, 3)), 0
    if bank is not None and isinstance(metric, EfficientNetPerceptual):
        losses = metric.distance_to_features(target, bank.features)
    else:
        losses = np.concatenate(
            [
                _evaluate(grid[k : k + cfg.batch_size], target, render_fn, None, metric, 0.0)
                for k in range(0, len(grid), cfg.batch_size)
            ]
        )
    radius, yaw_tol = sweep_basin(cfg)
    starts = _distinct_starts(grid, losses, cfg.grid_keep, radius, yaw_tol)
    best_q = grid[starts].copy()
    best_l = losses[starts].copy()
    n_eval = len(grid)
    # (1+lambda) steps on all kept basins at once: lambda = batch_size // K (at least 1) per basin and round
    per = max(1, cfg.batch_size // len(starts))
    sigma = np.array([0.5 * cfg.grid_spacing, 0.5 * cfg.grid_spacing, math.pi / cfg.grid_yaws])
    scale = np.ones(len(starts))
    left = cfg.grid_refine_evals * len(starts)
    while left > 0:
        owner = np.repeat(np.arange(len(starts)), per)[:left]
        cands = best_q[owner] + rng.normal(size=(len(owner), 3)) * sigma * scale[owner][:, None]
        cands[:, :2] = np.clip(cands[:, :2], lo, hi)
        cl = np.concatenate(
            [
                _evaluate(cands[k : k + cfg.batch_size], target, render_fn, collision_fn, metric, 1.0)
                for k in range(0, len(cands), cfg.batch_size)
            ]
        )
        n_eval += len(cands)
        left -= len(cands)
        improved = np.zeros(len(starts), dtype=bool)
        for j, o in enumerate(owner):
            if cl[j] < best_l[o]:
                best_l[o], best_q[o], improved[o] = cl[j], cands[j].copy(), True
        scale = np.where(improved, np.minimum(scale * 1.5, 2.0), scale * 0.6)
    order = np.argsort(best_l, kind="stable")
    return best_q[order], n_eval


def search_bounds(db_poses: F64, cfg: PoseSearchConfig) -> tuple[F64, F64]:
    """The xy search box: the DB camera positions' bounding box grown by ``cfg.bounds_margin``.

    Args:
        db_poses: (N, 3) DB camera poses.
        cfg: search settings.

    Returns:
        ``(lo, hi)``, each (2,).

    Raises:
        NavInputError: not a finite (N, 3) array with N >= 1.
    """
    db = np.asarray(db_poses, dtype=np.float64)
    if db.ndim != 2 or db.shape[1] != 3 or db.shape[0] < 1 or not np.all(np.isfinite(db)):
        raise NavInputError(f"db_poses: expected finite (N, 3) with N >= 1, got {db.shape}")
    lo = db[:, :2].min(axis=0) - cfg.bounds_margin
    hi = db[:, :2].max(axis=0) + cfg.bounds_margin
    return lo, np.maximum(hi, lo + 1e-6)


@dataclass(frozen=True)
class CoarseBank:
    """The coarse sweep's lattice, rendered and encoded once per map: it does not depend on the query.

    Attributes:
        poses: (P, 3) lattice poses (:func:`sweep_lattice` over :func:`search_bounds`).
        features: the coarse metric's unit-normalised taps of their renders, ``L`` tensors (P, C_l, H_l, W_l).
        spacing: lattice step it was built with.
        n_yaws: headings per cell it was built with.
    """

    poses: F64
    features: list[torch.Tensor]
    spacing: float
    n_yaws: int

    @property
    def nbytes(self) -> int:
        """Memory held by the features."""
        return int(sum(f.numel() * f.element_size() for f in self.features))


def build_coarse_bank(
    render_fn: RenderFn,
    metric: EfficientNetPerceptual,
    collision_fn: CollisionFn | None,
    db_poses: F64,
    cfg: PoseSearchConfig,
) -> CoarseBank:
    """Render and encode the coarse lattice once, for every :func:`search_pose` over the same map.

    Rendered in ``cfg.batch_size`` chunks, like the sweep without a bank, so the losses are the same values.

    Args:
        render_fn: the coarse renderer ``poses (B, 3) -> images (B, H, W, 3)``.
        metric: the coarse metric.
        collision_fn: drops lattice cells that collide (as in the sweep).
        db_poses: (N, 3) DB camera poses (the search bounds).
        cfg: settings (``grid_spacing`` > 0).

    Returns:
        The bank.

    Raises:
        NavInputError: ``grid_spacing`` is 0, bad DB poses, or a renderer returning the wrong count.
    """
    if not cfg.grid_spacing > 0:
        raise NavInputError("build_coarse_bank: grid_spacing must be > 0 (the coarse sweep is off)")
    lo, hi = search_bounds(db_poses, cfg)
    grid = sweep_lattice(lo, hi, cfg.grid_spacing, cfg.grid_yaws, collision_fn)
    chunks: list[list[torch.Tensor]] = []
    for k in range(0, len(grid), cfg.batch_size):
        q = grid[k : k + cfg.batch_size]
        images = render_fn(q)
        if len(images) != q.shape[0]:
            raise NavInputError(f"render_fn: returned {len(images)} images for {q.shape[0]} poses")
        chunks.append(metric.features(images))
    feats = [torch.cat([c[i] for c in chunks]) for i in range(len(chunks[0]))] if chunks else []
    return CoarseBank(poses=grid, features=feats, spacing=float(cfg.grid_spacing), n_yaws=int(cfg.grid_yaws))


def make_collision_fn(ellipsoids: EllipsoidSet, z: float, radius: float) -> CollisionFn:
    """Collision indicator of a robot sphere of ``radius`` centred at ``(x, y, z)`` for poses (B, 3) -> (B,)
    bool.

    Pass ``ellipsoids.in_band(z_lo, z_hi)`` to ignore the floor when the sphere would reach it.
    """

    def collides(poses: F64) -> BoolA:
        q = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        return ellipsoids.sphere_collides(np.column_stack([q[:, :2], np.full(q.shape[0], z)]), radius)

    return collides


def search_pose(
    target_rgb: ImageBatch,
    render_fn: RenderFn,
    collision_fn: CollisionFn | None,
    db_poses: F64,
    db_descriptors: F64 | None,
    cfg: PoseSearchConfig | None = None,
    metric: PerceptualDistance | None = None,
    descriptor_model: EfficientNetPerceptual | None = None,
    coarse_render_fn: RenderFn | None = None,
    coarse_metric: PerceptualDistance | None = None,
    coarse_bank: CoarseBank | None = None,
) -> PoseEstimate:
    """Estimate the planar pose of ``target_rgb`` in the splat.

    Args:
        target_rgb: (H, W, 3) query image (uint8 or float in [0, 1]).
        render_fn: ``poses (B, 3) -> images (B, H, W, 3)`` rendered from the splat.
        collision_fn: ``poses (B, 3) -> (B,) bool`` (None = no collision term).
        db_poses: (N, 3) DB camera poses ``(x, y, yaw)`` (bounds and retrieval seeds).
        db_descriptors: (N, D) DB global descriptors from ``descriptor_model.descriptor`` (None = no seeding).
        cfg: settings (default :class:`PoseSearchConfig`).
        metric: perceptual distance (default: EfficientNet-Lite0 LPIPS-style).
        descriptor_model: model giving the target's descriptor (default: ``metric`` if it is an
            :class:`EfficientNetPerceptual`, else a new one).
        coarse_render_fn: renderer of the coarse sweep (default ``render_fn``; a lower resolution is cheaper).
        coarse_metric: loss of the coarse sweep (default ``metric``; a low working resolution widens the
            basin).
        coarse_bank: the lattice's coarse features from :func:`build_coarse_bank` with the same DB poses,
            renderer and metric (the same losses without rendering the lattice again for every query).

    Returns:
        The estimate with confidence and trial history.

    Raises:
        NavInputError: on bad DB arrays, or when render/collision callbacks return the wrong shapes.
    """
    cfg = cfg or PoseSearchConfig()
    lo, hi = search_bounds(db_poses, cfg)
    db = np.asarray(db_poses, dtype=np.float64)
    metric = metric or EfficientNetPerceptual()
    dists: dict[str, optuna.distributions.BaseDistribution] = {
        "x": optuna.distributions.FloatDistribution(float(lo[0]), float(hi[0])),
        "y": optuna.distributions.FloatDistribution(float(lo[1]), float(hi[1])),
        "yaw": optuna.distributions.FloatDistribution(-math.pi, math.pi),
    }

    seeds: tuple[int, ...] = ()
    if db_descriptors is not None and cfg.n_seeds > 0:
        desc = descriptor_model or (
            metric if isinstance(metric, EfficientNetPerceptual) else EfficientNetPerceptual()
        )
        if np.asarray(db_descriptors).shape[0] != db.shape[0]:
            raise NavInputError(
                f"db_descriptors: {np.asarray(db_descriptors).shape[0]} rows for {db.shape[0]} db_poses"
            )
        seeds = tuple(int(i) for i in retrieve(desc.descriptor(target_rgb)[0], db_descriptors, cfg.n_seeds))

    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        sampler = optuna.samplers.TPESampler(
            seed=cfg.seed, multivariate=True, constant_liar=True, n_startup_trials=cfg.n_startup_trials
        )
        study = optuna.create_study(direction="minimize", sampler=sampler)
        for i in seeds[: cfg.n_trials]:
            study.enqueue_trial(_params(db[i], lo, hi))
        poses_hist: list[F64] = []
        loss_hist: list[F64] = []
        rng = np.random.default_rng(cfg.seed)
        sweep, n_coarse = np.zeros((0, 3)), 0
        if cfg.grid_spacing > 0:
            sweep, n_coarse = _coarse_sweep(
                target_rgb, coarse_render_fn or render_fn, coarse_metric or metric, collision_fn, lo, hi, cfg, rng,
                coarse_bank,
            )
            for q in sweep[: max(0, cfg.n_trials - len(seeds))]:
                study.enqueue_trial(_params(q, lo, hi))

        def run_batch(n: int) -> None:
            trials = [study.ask(dists) for _ in range(n)]
            q = np.array([[t.params["x"], t.params["y"], t.params["yaw"]] for t in trials])
            losses = _evaluate(q, target_rgb, render_fn, collision_fn, metric, cfg.collision_penalty)
            for t, v in zip(trials, losses, strict=True):
                study.tell(t, float(v))
            poses_hist.append(q)
            loss_hist.append(losses)

        n_refine = int(round(cfg.refine_fraction * cfg.n_trials))
        n_tpe = cfg.n_trials - n_refine
        done = 0
        while done < n_tpe:
            n = min(cfg.batch_size, n_tpe - done)
            run_batch(n)
            done += n
        if n_refine:
            hp0, hl0 = np.concatenate(poses_hist), np.concatenate(loss_hist)
            starts = _distinct_starts(
                hp0, hl0, cfg.refine_starts, cfg.basin_radius, math.radians(cfg.basin_yaw_deg)
            )
            inc_pose = [hp0[i].copy() for i in starts]
            inc_loss = [float(hl0[i]) for i in starts]
            sigma = np.array([cfg.refine_sigma_xy, cfg.refine_sigma_xy, cfg.refine_sigma_yaw])
            scale = np.ones(len(starts))
            live = list(range(len(starts)))
            left, rounds = n_refine, 0
            while left > 0:
                n = min(max(cfg.batch_size, len(live)), left)
                left -= n
                owner = np.array(live)[np.arange(n) % len(live)]
                steps = rng.normal(size=(n, 3)) * sigma * scale[owner][:, None]
                cands = np.array([inc_pose[o] for o in owner]) + steps
                for cand in cands:
                    study.enqueue_trial(_params(cand, lo, hi))
                run_batch(n)
                q, losses = poses_hist[-1], loss_hist[-1]
                improved = np.zeros(len(starts), dtype=bool)
                for j, o in enumerate(owner):
                    if losses[j] < inc_loss[o]:
                        inc_loss[o], inc_pose[o], improved[o] = float(losses[j]), q[j].copy(), True
                # success rule: widen after an improvement, shrink otherwise
                tried = np.isin(np.arange(len(starts)), owner)
                scale = np.where(tried, np.where(improved, np.minimum(scale * 1.5, 2.0), scale * 0.6), scale)
                rounds += 1
                if rounds % cfg.refine_rounds_per_stage == 0 and len(live) > 2:
                    # keep at least two basins so the runner-up (confidence) is refined as well as the best
                    live = sorted(live, key=lambda o: inc_loss[o])[: max(2, len(live) // 2)]
    finally:
        optuna.logging.set_verbosity(verbosity)

    hp, hl = np.concatenate(poses_hist), np.concatenate(loss_hist)
    b = int(np.argmin(hl))
    gap = _runner_up_gap(hp, hl, b, cfg.basin_radius, math.radians(cfg.basin_yaw_deg))
    conf = (
        1.0 if not math.isfinite(gap) else float(1.0 - math.exp(-max(gap, 0.0) / cfg.confidence_temperature))
    )
    return PoseEstimate(
        x=float(hp[b, 0]),
        y=float(hp[b, 1]),
        yaw=float(_wrap(hp[b, 2])),
        loss=float(hl[b]),
        confidence=conf,
        trials=int(hl.shape[0]),
        runner_up_gap=float(gap),
        seed_indices=seeds,
        history_poses=hp,
        history_losses=hl,
        coarse_trials=n_coarse,
        sweep_poses=sweep,
    )


def pose_error(est: PoseEstimate | Sequence[float], gt: Sequence[float]) -> tuple[float, float]:
    """Position error (world units) and absolute yaw error (deg, wrapped to [0, 180]).

    Args:
        est: estimate or ``(x, y, yaw)``.
        gt: ground truth ``(x, y, yaw)``.

    Returns:
        ``(position_error, yaw_error_deg)``.
    """
    e = est.pose if isinstance(est, PoseEstimate) else tuple(float(v) for v in est)
    if len(e) != 3 or len(gt) != 3:
        raise NavInputError(f"pose_error: expected (x, y, yaw) poses, got {len(e)} and {len(gt)} values")
    pos = math.hypot(e[0] - gt[0], e[1] - gt[1])
    return pos, abs(math.degrees(float(_wrap(e[2] - gt[2]))))


def pe_success(
    est: PoseEstimate | Sequence[float], gt: Sequence[float], radius: float, yaw_deg: float = 30.0
) -> bool:
    """PE success: position within ``radius`` and yaw within ``yaw_deg`` of the ground truth."""
    pos, yaw = pose_error(est, gt)
    return pos <= radius and yaw <= yaw_deg


def pe_sr(
    ests: Sequence[PoseEstimate | Sequence[float]],
    gts: Sequence[Sequence[float]],
    radius: float,
    yaw_deg: float = 30.0,
) -> float:
    """Pose-estimation success rate over paired estimates and ground truths.

    Raises:
        NavInputError: if the lists are empty or of different lengths.
    """
    if len(ests) != len(gts) or not ests:
        raise NavInputError(
            f"pe_sr: need equal, non-empty lists, got {len(ests)} estimates and {len(gts)} poses"
        )
    return sum(pe_success(e, g, radius, yaw_deg) for e, g in zip(ests, gts, strict=True)) / len(ests)


# ---------------------------------------------------------------------- internals
def _wrap(a: float | F64) -> float | F64:
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def _params(q: F64, lo: F64, hi: F64) -> dict[str, float]:
    return {
        "x": float(np.clip(q[0], lo[0], hi[0])),
        "y": float(np.clip(q[1], lo[1], hi[1])),
        "yaw": float(np.clip(_wrap(q[2]), -math.pi, math.pi)),
    }


def _evaluate(
    q: F64,
    target: ImageBatch,
    render_fn: RenderFn,
    collision_fn: CollisionFn | None,
    metric: PerceptualDistance,
    penalty: float,
) -> F64:
    images = render_fn(q)
    if len(images) != q.shape[0]:
        raise NavInputError(f"render_fn: returned {len(images)} images for {q.shape[0]} poses")
    loss = np.asarray(metric.distance(target, images), dtype=np.float64)
    if collision_fn is not None and penalty > 0:
        hit = np.asarray(collision_fn(q), dtype=bool).reshape(-1)
        if hit.shape[0] != q.shape[0]:
            raise NavInputError(f"collision_fn: returned {hit.shape[0]} values for {q.shape[0]} poses")
        loss = loss + penalty * hit
    return loss


def _runner_up_gap(poses: F64, losses: F64, best: int, radius: float, yaw_tol: float) -> float:
    d_xy = np.hypot(poses[:, 0] - poses[best, 0], poses[:, 1] - poses[best, 1])
    d_yaw = np.abs(_wrap(poses[:, 2] - poses[best, 2]))
    outside = (d_xy > radius) | (d_yaw > yaw_tol)
    if not np.any(outside):
        return math.inf
    return float(losses[outside].min() - losses[best])


def _distinct_starts(poses: F64, losses: F64, k: int, radius: float, yaw_tol: float) -> list[int]:
    """Indices of up to ``k`` best trials, each outside the basins of the ones picked before."""
    picked: list[int] = []
    for i in np.argsort(losses, kind="stable"):
        if all(
            math.hypot(poses[i, 0] - poses[j, 0], poses[i, 1] - poses[j, 1]) > radius
            or abs(float(_wrap(poses[i, 2] - poses[j, 2]))) > yaw_tol
            for j in picked
        ):
            picked.append(int(i))
            if len(picked) == k:
                break
    return picked
