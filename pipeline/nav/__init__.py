"""Navigation in the splat: ellipsoid collision distance, clearance map, A*, perceptual distance, pose search.

Public entry points (the stages wire these):

* :class:`~pipeline.nav.ellipsoid.EllipsoidSet` (``from_gaussians``, ``min_distance``, ``sphere_collides``)
* :func:`~pipeline.nav.clearance.build_clearance_map` on a :class:`~pipeline.nav.clearance.GridSpec`
* :func:`~pipeline.nav.astar.plan_path`
* :class:`~pipeline.nav.perceptual.EfficientNetPerceptual`, :class:`~pipeline.nav.perceptual.LpipsAlex`
* :class:`~pipeline.nav.camera.CameraRig`
* :func:`~pipeline.nav.posesearch.search_pose`, :func:`~pipeline.nav.posesearch.pose_error`,
  :func:`~pipeline.nav.posesearch.pe_sr`

Import from the submodules (this package imports nothing itself, so ``pipeline.nav.ellipsoid`` stays free of
torch/optuna).
"""
