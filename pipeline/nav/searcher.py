"""The pose search over one splat, set up once for any number of query images (GSplatVNM eq. 2).

Used by the ``localize`` stage for the episodes' start and goal images and by the ``gsplatvnm-replan`` rollouts
to re-localise the robot's current view.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import matrix_to_pose2d
from pipeline.io.images import resize_rgb
from pipeline.nav.ellipsoid import EllipsoidSet
from pipeline.nav.splatcam import SplatCamera


def perceptual_metric(cfg: Any) -> Any:
    """The fine search's image distance of the localize settings ``cfg`` (``metric``, ``lpips_*``)."""
    from pipeline.nav.perceptual import EfficientNetPerceptual, LpipsAlex, SsimDistance

    if cfg.metric == "lpips":
        return LpipsAlex.from_files(cfg.lpips_trunk, cfg.lpips_lin)
    if cfg.metric == "ssim":
        return SsimDistance()
    return EfficientNetPerceptual()


@dataclass
class PoseSearcher:
    """The pose search over one splat, set up once for any number of query images: the fine and coarse
    renderers, the perceptual metrics, the DB descriptors (retrieval seeds), the collision test and the coarse
    lattice (:func:`pipeline.nav.posesearch.build_coarse_bank`). Used by ``localize`` for the episodes' start
    and goal images and by the ``gsplatvnm-replan`` rollouts to re-localise the robot's current view."""

    cam: SplatCamera
    coarse_cam: SplatCamera
    act: Any  # the activated splat
    metric: Any
    desc_model: Any
    coarse_metric: Any
    collide: Any
    db_poses: NDArray[np.float64]
    db_desc: NDArray[np.float64]
    scfg: Any  # PoseSearchConfig
    batch_size: int
    bank: Any = None  # CoarseBank | None
    bank_seconds: float = 0.0

    def search(self, rgb: NDArray[np.uint8], seed: int | None = None) -> Any:
        """The :class:`pipeline.nav.posesearch.PoseEstimate` (splat frame) of one (H, W, 3) image, searched
        with the localize settings (``seed`` replaces their sampler seed)."""
        from pipeline.nav.posesearch import search_pose

        target = resize_rgb(rgb, self.cam.width, self.cam.height)
        scfg = self.scfg if seed is None else replace(self.scfg, seed=int(seed))
        return search_pose(target, lambda q: self.cam.render(self.act, q, self.batch_size), self.collide,
                           self.db_poses, self.db_desc, scfg, metric=self.metric, descriptor_model=self.desc_model,
                           coarse_render_fn=self._coarse_render, coarse_metric=self.coarse_metric,
                           coarse_bank=self.bank)

    def _coarse_render(self, q: NDArray[np.float64]) -> NDArray[np.uint8]:
        return self.coarse_cam.render(self.act, q, 2 * self.batch_size)


def pose_searcher(model: Any, cam: SplatCamera, coarse_cam: SplatCamera, T_db: NDArray[np.float64],
                  db_rgb: NDArray[np.uint8], cfg: Any, coarse: bool = True) -> PoseSearcher:
    """Set up the pose search of ``cfg`` over a splat and its exploration DB.

    Args:
        model: the splat (:class:`~pipeline.splat.model.GaussianModel`).
        cam: renders the fine search's views; coarse_cam: the coarse lattice's.
        T_db: (N, 4, 4) the splat's training (DB) cameras ``T_splat_cam``.
        db_rgb: (N, H, W, 3) their images, in the same order.
        cfg: the localize settings (``pipeline.stages.localize.LocalizeConfig``: search budget, lattice,
            metric, collision ellipsoids).
        coarse: build the coarse lattice now (when ``cfg.search.grid_spacing`` > 0).
    """
    from pipeline.nav.perceptual import EfficientNetPerceptual, PerceptualConfig
    from pipeline.nav.posesearch import build_coarse_bank, make_collision_fn

    metric = perceptual_metric(cfg)
    db_rgb = np.stack([resize_rgb(im, cam.width, cam.height) for im in db_rgb])
    db_poses = np.array([matrix_to_pose2d(T) for T in T_db])
    desc_model = metric if isinstance(metric, EfficientNetPerceptual) else EfficientNetPerceptual()
    db_desc = np.concatenate([desc_model.descriptor(db_rgb[i:i + 16]) for i in range(0, len(db_rgb), 16)])
    ells = EllipsoidSet.from_splat(model, cfg.confidence_scale, cfg.opacity_min)
    collide = make_collision_fn(ells.in_band(0.1, 1.2), cam.rig.height, cfg.robot_radius)
    scfg = replace(cfg.search, seed=cfg.seed)
    render_model = model  # the collision ellipsoids above keep every Gaussian; the renders may leave faint ones out
    if cfg.render_opacity_min > 0:
        from pipeline.splat.model import prune_opacity

        render_model, _ = prune_opacity(model, cfg.render_opacity_min)
    coarse_metric = EfficientNetPerceptual(PerceptualConfig(size=(cfg.coarse_height, cfg.coarse_width)))
    out = PoseSearcher(cam=cam, coarse_cam=coarse_cam, act=render_model.activated(), metric=metric,
                       desc_model=desc_model, coarse_metric=coarse_metric, collide=collide, db_poses=db_poses,
                       db_desc=db_desc, scfg=scfg, batch_size=scfg.batch_size)
    if coarse and scfg.grid_spacing > 0:  # the coarse lattice is the same for every query: render it once
        t0 = time.perf_counter()
        out.bank = build_coarse_bank(out._coarse_render, coarse_metric, collide, db_poses, scfg)
        out.bank_seconds = time.perf_counter() - t0
    return out
