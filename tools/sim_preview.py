"""Write preview PNGs of simulator envs: a top-down map with the exploration path, and camera views.

Usage::

    .venv/bin/python tools/sim_preview.py --env small [medium large] --out DIR [--db-size 300] [--views 8]

Per env it writes ``<env>_map.png`` (orthographic top-down render without the ceiling, occupancy overlay,
room names, no_explore regions hatched, the exploration path coloured by time, the view positions) and
``<env>_views.png`` (camera images and depth maps of evenly spaced exploration frames).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon as MplPolygon

from pipeline.sim.explore import ExploreConfig, ExploreFrame, explore
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.robot import RobotConfig
from pipeline.sim.scenes import Scene, build_scene


def topdown_image(scene: Scene, px_m: float = 0.02) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Orthographic top-down render of the scene without its ceiling.

    Returns:
        (rgb (H, W, 3) uint8 with row 0 at max y, extent (xmin, xmax, ymin, ymax) for ``imshow``).
    """
    P = scene.vertices[scene.triangles]
    n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    top = float(scene.vertices[:, 2].max())
    ceiling = (n[:, 2] < 0) & (P[:, :, 2].min(axis=1) > top - 1e-3)
    keep = ~ceiling
    s = dataclasses.replace(
        scene, triangles=scene.triangles[keep], tri_uv=scene.tri_uv[keep], tri_chart=scene.tri_chart[keep]
    )
    r = Renderer(s, CameraConfig(width=8, height=8))
    lo, hi = scene.vertices[:, :2].min(axis=0), scene.vertices[:, :2].max(axis=0)
    W, H = int(math.ceil((hi[0] - lo[0]) / px_m)), int(math.ceil((hi[1] - lo[1]) / px_m))
    xs = lo[0] + (np.arange(W) + 0.5) * px_m
    ys = hi[1] - (np.arange(H) + 0.5) * px_m
    gx, gy = np.meshgrid(xs, ys)
    rays = np.zeros((H * W, 6), dtype=np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = gx.ravel(), gy.ravel(), top + 1.0, -1.0
    rgb, _ = r.render_rays(rays)
    return rgb.reshape(H, W, 3), (
        float(lo[0]),
        float(lo[0] + W * px_m),
        float(hi[1] - H * px_m),
        float(hi[1]),
    )


def write_map(
    scene: Scene, grid: OccupancyGrid, frames: list[ExploreFrame], view_idx: list[int], path: Path
) -> None:
    """Top-down map PNG with rooms, no_explore regions, the path and the view positions."""
    img, ext = topdown_image(scene)
    meta = scene.metadata()
    fig, ax = plt.subplots(figsize=(max(6.0, (ext[1] - ext[0]) * 0.7), max(5.0, (ext[3] - ext[2]) * 0.7)))
    ax.imshow(img, extent=ext, interpolation="nearest")
    occ = np.ma.masked_where(grid.free, np.ones(grid.shape))
    gext = (
        grid.origin[0],
        grid.origin[0] + grid.shape[1] * grid.resolution,
        grid.origin[1],
        grid.origin[1] + grid.shape[0] * grid.resolution,
    )
    ax.imshow(occ, extent=gext, origin="lower", cmap="gray", alpha=0.35, vmin=0, vmax=1)
    for room in meta["rooms"]:
        poly = np.asarray(room["polygon"])
        c = poly.mean(axis=0)
        ax.text(
            c[0],
            c[1],
            f"{room['name']}\n{room['area_m2']:.1f} m²",
            ha="center",
            va="center",
            fontsize=8,
            color="white",
            bbox={"facecolor": "black", "alpha": 0.5, "pad": 1},
        )
    for ne in meta["no_explore"]:
        ax.add_patch(
            MplPolygon(
                np.asarray(ne["polygon"]),
                closed=True,
                fill=False,
                hatch="//",
                edgecolor="red",
                lw=1.5,
                label="no_explore",
            )
        )
    P = np.array([f.pose_gt for f in frames])
    sc = ax.scatter(P[:, 0], P[:, 1], c=[f.t for f in frames], cmap="viridis", s=6, zorder=3)
    ax.plot(P[:, 0], P[:, 1], "-", color="yellow", lw=0.8, alpha=0.8, zorder=2)
    ax.plot(P[0, 0], P[0, 1], "o", color="lime", ms=9, mec="black", zorder=4, label="start")
    for k, i in enumerate(view_idx):
        x, y, yaw = frames[i].pose_gt
        ax.annotate(
            "",
            xy=(x + 0.5 * math.cos(yaw), y + 0.5 * math.sin(yaw)),
            xytext=(x, y),
            arrowprops={"arrowstyle": "->", "color": "red", "lw": 2},
            zorder=5,
        )
        ax.text(x, y, f" {k}", color="red", fontsize=10, weight="bold", zorder=5)
    fig.colorbar(sc, ax=ax, label="time (s)", shrink=0.7)
    ax.set_title(
        f"{scene.name}: {meta['area_m2']:.0f} m², {len(frames)} frames (dt 0.5 s), "
        f"free {grid.free_area_m2():.0f} m²"
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_views(frames: list[ExploreFrame], view_idx: list[int], title: str, path: Path) -> None:
    """Camera images (top row of each pair) and depth maps of the chosen frames."""
    cols = min(4, len(view_idx))
    rows = int(math.ceil(len(view_idx) / cols))
    fig, axes = plt.subplots(2 * rows, cols, figsize=(4.2 * cols, 2.5 * 2 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for k, i in enumerate(view_idx):
        f = frames[i]
        r, c = divmod(k, cols)
        axes[2 * r, c].imshow(f.rgb)
        axes[2 * r, c].set_title(
            f"view {k}: frame {f.index}, t={f.t:.1f}s\n"
            f"({f.pose_gt[0]:.2f}, {f.pose_gt[1]:.2f}, {math.degrees(f.pose_gt[2]):.0f}°)",
            fontsize=8,
        )
        d = np.where(np.isfinite(f.depth), f.depth, np.nan)
        axes[2 * r + 1, c].imshow(d, cmap="magma", vmin=0, vmax=6)
        axes[2 * r + 1, c].set_title("depth (0-6 m)", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    """Parse arguments and write the PNGs."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", nargs="+", default=["small"])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--db-size", type=int, default=300)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for env in args.env:
        t0 = time.perf_counter()
        scene = build_scene(env)
        rc = RobotConfig()
        grid = OccupancyGrid.from_scene(scene, rc.radius)
        renderer = Renderer(scene, CameraConfig(width=args.width, height=args.height))
        frames = list(explore(scene, renderer, rc, grid, ExploreConfig(db_size=args.db_size, seed=args.seed)))
        view_idx = np.linspace(0, len(frames) - 1, args.views).round().astype(int).tolist()
        write_map(scene, grid, frames, view_idx, args.out / f"{env}_map.png")
        write_views(
            frames,
            view_idx,
            f"{env}: camera views (320x180, hfov 120°, 0.4 m)",
            args.out / f"{env}_views.png",
        )
        print(
            f"{env}: wrote {args.out / (env + '_map.png')} and {args.out / (env + '_views.png')} "
            f"({time.perf_counter() - t0:.1f} s)"
        )


if __name__ == "__main__":
    main()
