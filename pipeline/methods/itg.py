"""The NoMaD baselines: ``itg`` (w/ ITG) and ``no-itg`` (w/o ITG): DB images between the VNM-located start and
goal nodes, along a path in the image topological graph (``itg``) or the exploration sequence (``no-itg``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from pipeline.artefacts import episodes as episodes_art
from pipeline.artefacts import targets as out
from pipeline.core.stage import Dep, StageContext
from pipeline.io.mcap_io import McapWriter, timestamp
from pipeline.io.schemas import pb


def deps(cfg: Any) -> dict[str, Dep]:
    """The DB, the episodes, the VNM (its distance head locates nodes and weighs edges) and the scene (for the
    success radius of the located nodes)."""
    return {"explore": Dep("explore"), "episodes": Dep("episodes"), "vnm": Dep("vnm"), "scene": Dep("scene")}


def build(ctx: StageContext, cfg: Any, w: McapWriter, episodes: list[Any], goal_images: dict[int, Any],
          advance: Callable[[], None]) -> int:
    """Write every episode's targets; returns the DB images' bytes (plus the graph's for ``itg``)."""
    from pipeline.artefacts.explore import read_explore
    from pipeline.artefacts.scene import scene_name, success_radius
    from pipeline.artefacts.vnm import load_vnm
    from pipeline.baselines import Itg, build_itg, encode_graph, itg_targets, locate, no_itg_targets
    from pipeline.io import messages as fx
    from pipeline.nav.posesearch import pose_error

    vnm = load_vnm(ctx.input("vnm"))
    with ctx.open_input("explore") as r:
        ex = read_explore(r)
        db_msgs = [m for _, m in r.messages("/camera/image")]
    storage = sum(len(m.data) for m in db_msgs)  # the DB images themselves
    with ctx.open_input("episodes") as r:
        starts = episodes_art.read_images(r, "start")
    icfg = replace(cfg.itg, metres_per_unit=vnm.metres_per_unit)
    if cfg.method == "itg":
        itg = build_itg(vnm.model, ex.images, icfg)
        graph = ctx.path(out.ITG_GRAPH)
        graph.write_bytes(encode_graph(itg))
        w.add_sidecar(out.ITG_GRAPH, graph, "application/x-gsplatvnm-itg")
        storage += graph.stat().st_size  # plus the graph
    else:  # w/o ITG only locates the start and goal nodes: a graph without edges
        empty = np.zeros(0, dtype=np.int64)
        itg = Itg(images=ex.images, src=empty, dst=empty, weight=np.zeros(0), cfg=icfg)
    with ctx.open_input("scene") as r:
        radius = success_radius(scene_name(r), cfg.success_radius)
    for ep in episodes:
        s_node, _ = locate(vnm.model, itg, starts[ep.index], direction="to_node")
        goal = fx.decode_image(goal_images[ep.index], f"{ctx.input('episodes').mcap}: topic '/episodes/goal_image'")
        g_node, _ = locate(vnm.model, itg, goal, direction="from_node")
        for role, node, truth in (("start", s_node, ep.start), ("goal", g_node, ep.goal)):
            x, y, yaw = (float(v) for v in ex.pose_gt[node])
            pos, yaw_err = pose_error((x, y, yaw), (truth.x, truth.y, truth.yaw))
            t = out.target_time(ep.index, 0 if role == "start" else 1)
            w.write("/targets/localization", pb.PoseEstimate(
                timestamp=timestamp(t), episode=ep.index, role=role, estimate=pb.Pose2D(x=x, y=y, yaw=yaw),
                truth=truth, position_error_m=pos, yaw_error_deg=yaw_err,
                pe_success=bool(pos <= radius and yaw_err <= cfg.yaw_threshold_deg)), t)
        nodes = (itg_targets(itg, s_node, g_node) if cfg.method == "itg"
                 else no_itg_targets(len(db_msgs), s_node, g_node))
        if nodes is None:
            reason = f"goal node {g_node} unreachable from {s_node} in the ITG"
            out.write_plan(w, ep.index, np.zeros((0, 3)), False, reason, cfg.method)
            advance()
            continue
        nodes = nodes[1:] if len(nodes) > 1 else nodes  # the start node's view is what the robot already sees
        out.write_plan(w, ep.index, ex.pose_gt[nodes], True, "", cfg.method)
        for k, n in enumerate(nodes):
            out.write_image(w, ep.index, k, db_msgs[n].data, db_msgs[n].format)
        out.write_goal(w, ep.index, len(nodes), goal_images[ep.index])
        advance()
    return storage
