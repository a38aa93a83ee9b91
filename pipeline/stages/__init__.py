"""All built-in stages, one module per stage, each registered by name with :func:`pipeline.core.stage.stage`.

Graph (``pipeline stages`` prints it with descriptions)::

    scene -> explore -> sfm -> splat -> localize -> plan -> targets -> rollout -> evaluate -> sweep
    scene -> episodes ----------------^                                ^
    vnm (training scenes) ---------------------------------------------+
    val-<k> scenes -> episodes, targets, rollout -> tracking (the tracking benchmark)
"""

from __future__ import annotations

import importlib

STAGE_MODULES: tuple[str, ...] = (
    "scene", "explore", "episodes", "sfm", "splat", "localize", "plan", "targets", "vnm", "rollout", "evaluate",
    "sweep", "tracking", "trackdata",
)

for _m in STAGE_MODULES:
    importlib.import_module(f"pipeline.stages.{_m}")
