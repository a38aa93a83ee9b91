"""The navigation methods: how each one makes the target views a rollout follows (a registry, not branches).

A :class:`Method` names its targets builder module (imported by name when the ``targets`` stage runs it, so the
stage's cache key covers that module only: :attr:`Method.module` is its ``code_for``) and what the other stages
need to know about it. A builder module defines::

    def deps(cfg) -> dict[str, Dep]                       # the targets stage's inputs for this method
    def build(ctx, cfg, w, episodes, goal_images, advance) -> int   # writes the targets; returns storage bytes

Built in (the paper's four first):

* ``gsplatvnm``: images rendered in the splat along the ``plan`` stage's path (the paper's method);
* ``itg``: NoMaD w/ ITG: DB images along a Dijkstra path in an image topological graph whose edges are the VNM's
  predicted distances below a threshold; start/goal nodes are the DB images with the smallest distance;
* ``no-itg``: NoMaD w/o ITG: the exploration sequence between those start and goal nodes (forward or reverse);
* ``oracle``: images rendered by the simulator along the ground-truth shortest path (an upper bound that
  separates VNM tracking from localisation and planning);
* ``splat-oracle``: images rendered by the splat at those same ground-truth poses (mapped into the splat's frame
  by the SfM alignment): rendering is measured apart from localisation and planning;
* ``gsplatvnm-replan``: the gsplatvnm targets; its rollouts re-localise, re-plan and re-render them when the
  robot is stuck (:mod:`pipeline.nav.replan`, the paper's future work), so ``gsplatvnm`` stays the paper's.

A plugin (``GSPLATVNM_PLUGINS``) adds a method with :func:`register_method`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType

from pipeline.errors import ConfigError


@dataclass(frozen=True)
class Method:
    """A registered method.

    Attributes:
        name: the ``method`` parameter's value.
        module: the targets builder module (``deps``, ``build``).
        description: one line for ``pipeline params`` and reports.
        paper: one of the paper's columns (GSplatVNM, NoMaD w/ ITG, w/o ITG) or its upper bound (oracle): the
            sweep's and demo's default methods.
        world_targets: the targets stand at ground-truth world poses (no localisation: PE counts as success,
            and ``rollout.localization=truth`` applies).
        replans: its rollouts re-localise and re-plan in the splat when stuck (they need the splat, explore,
            localize, plan and sfm artefacts).
    """

    name: str
    module: str
    description: str
    paper: bool = False
    world_targets: bool = False
    replans: bool = False

    def builder(self) -> ModuleType:
        """The targets builder module."""
        return importlib.import_module(self.module)


_REGISTRY: dict[str, Method] = {}


def register_method(method: Method) -> Method:
    """Add (or replace) a method; returns it."""
    _REGISTRY[method.name] = method
    return method


def get_method(name: str) -> Method:
    """The method called ``name``.

    Raises:
        ConfigError: no such method (naming the known ones).
    """
    if name not in _REGISTRY:
        raise ConfigError(f"method: {name!r} is not one of {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


def method_names() -> tuple[str, ...]:
    """Every registered method, in registration order."""
    return tuple(_REGISTRY)


def paper_methods() -> tuple[str, ...]:
    """The paper's methods and the oracle (the sweep's and demo's default)."""
    return tuple(m.name for m in _REGISTRY.values() if m.paper)


for _m in (
    Method("gsplatvnm", "pipeline.methods.gsplatvnm",
           "splat renders along the A* plan between the localised start and goal (the paper's method)", paper=True),
    Method("itg", "pipeline.methods.itg", "NoMaD w/ ITG: DB images along a path in the image topological graph",
           paper=True),
    Method("no-itg", "pipeline.methods.itg", "NoMaD w/o ITG: the exploration sequence between the located nodes",
           paper=True),
    Method("oracle", "pipeline.methods.oracle", "simulator renders along the true shortest path (upper bound)",
           paper=True, world_targets=True),
    Method("splat-oracle", "pipeline.methods.splat_oracle", "splat renders at the true shortest path's poses",
           world_targets=True),
    Method("gsplatvnm-replan", "pipeline.methods.gsplatvnm",
           "the gsplatvnm targets; rollouts re-localise, re-plan and re-render when stuck", replans=True),
):
    register_method(_m)
