"""Feasibility probe for issue #17 item 3 (validation caches only): localise each start/goal query by geometry
against the DB instead of by renders of the splat, and compare with the splat search's estimates.

For each query: SIFT features (pycolmap, CPU), mutual nearest-neighbour matches with a ratio test to every DB
image, the 4 DB images with the most matches, two-view triangulation of the query's matched keypoints between
each pair of them from their SfM poses (the DB keypoints of a pair must match each other too), then
``pycolmap.estimate_and_refine_absolute_pose`` (RANSAC + refinement). The pose goes to the world by the sfm
artefact's ground-truth similarity, as the localize stage's evaluation does, and counts as found within
``radius`` and 30 degrees.

Usage: ``python probe.py CACHE [RADIUS] [OUT.csv]``, where CACHE holds one sfm, explore and episodes artefact and
the localize artefacts to compare with. Reads artefacts only.
"""

from __future__ import annotations

import csv
import glob
import sys
import time
from typing import Any

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import pycolmap
import torch
from numpy.typing import NDArray

from pipeline.artefacts import episodes as episodes_art
from pipeline.artefacts.explore import read_explore
from pipeline.artefacts.localize import read_estimates
from pipeline.artefacts.sfm import read_sfm
from pipeline.geometry import matrix_to_pose2d, to_metric
from pipeline.io.mcap_io import McapReader
from pipeline.nav.posesearch import pose_error

F64 = NDArray[np.float64]


def features(sift: Any, rgb: NDArray[np.uint8]) -> tuple[F64, torch.Tensor]:
    """(N, 2) keypoint pixels and (N, 128) unit-norm descriptors of one RGB image."""
    grey = (rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0
    kp, desc = sift.extract(grey)
    d = torch.from_numpy(np.asarray(desc, dtype=np.float32))
    return np.asarray(kp)[:, :2].astype(np.float64), d / d.norm(dim=1, keepdim=True).clamp_min(1e-6)


def match(da: torch.Tensor, db: torch.Tensor, ratio: float = 0.8) -> NDArray[np.int64]:
    """(M, 2) index pairs: mutual nearest neighbours that pass the ratio test."""
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    sim = da @ db.T
    v, i = sim.topk(2, dim=1)
    d1, d2 = (2 - 2 * v[:, 0]).clamp_min(0).sqrt(), (2 - 2 * v[:, 1]).clamp_min(0).sqrt()
    a = torch.arange(len(da))
    ok = (d1 < ratio * d2) & (sim.argmax(dim=0)[i[:, 0]] == a)
    return torch.stack([a[ok], i[ok, 0]], 1).numpy()


def triangulate(K_inv: F64, Pa: F64, Pb: F64, xa: F64, xb: F64) -> tuple[F64, NDArray[np.bool_]]:
    """Linear two-view triangulation from 3x4 ``cam_from_sfm`` matrices; returns points and in-front flags."""
    na = (K_inv @ np.c_[xa, np.ones(len(xa))].T).T
    nb = (K_inv @ np.c_[xb, np.ones(len(xb))].T).T
    pts = []
    for (u, v, _), (u2, v2, _) in zip(na, nb, strict=True):
        A = np.stack([u * Pa[2] - Pa[0], v * Pa[2] - Pa[1], u2 * Pb[2] - Pb[0], v2 * Pb[2] - Pb[1]])
        X = np.linalg.svd(A)[2][-1]
        pts.append(X[:3] / X[3])
    P = np.array(pts).reshape(-1, 3)
    za = (Pa[:, :3] @ P.T + Pa[:, 3:]).T[:, 2]
    zb = (Pb[:, :3] @ P.T + Pb[:, 3:]).T[:, 2]
    return P, (za > 0) & (zb > 0)


def main(cache: str, radius: float, out: str | None) -> None:
    """Localise every query of the cache's episodes and print the comparison."""

    def one(stage: str) -> str:
        return glob.glob(f"{cache}/objects/*/*/{stage}.mcap")[0]

    with McapReader(one("sfm")) as r:
        sf = read_sfm(r)
    with McapReader(one("explore")) as r:
        ex = read_explore(r)
    with McapReader(one("episodes")) as r:
        episodes = episodes_art.read_episodes(r)
        images = {role: episodes_art.read_images(r, role) for role in episodes_art.ROLES}
    loc = {}
    for path in sorted(glob.glob(f"{cache}/objects/*/*/localize.mcap")):
        with McapReader(path) as r:
            loc[path.split("/")[-2][:8]] = {k: bool(v.pe_success) for k, v in read_estimates(r).items()}
    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = 2000
    sift = pycolmap.Sift(opts, device=pycolmap.Device.cpu)
    idx = {int(t): i for i, t in enumerate(ex.t_ns)}
    times = sorted(sf.poses)
    t0 = time.perf_counter()
    db = [features(sift, ex.images[idx[t]]) for t in times]
    P = [np.linalg.inv(sf.poses[t])[:3] for t in times]
    K_inv = np.linalg.inv(sf.K)
    cam = pycolmap.Camera(model="PINHOLE", width=sf.width, height=sf.height,
                          params=[sf.K[0, 0], sf.K[1, 1], sf.K[0, 2], sf.K[1, 2]])
    print(f"DB: {len(times)} images, features in {time.perf_counter() - t0:.1f} s")
    rows = []
    t0 = time.perf_counter()
    for ep in episodes:
        for role in episodes_art.ROLES:
            q_kp, q_d = features(sift, images[role][ep.index])
            ms = [dict(match(q_d, d[1])) for d in db]
            order = np.argsort([-len(m) for m in ms])[:4]
            pts2: list[F64] = []
            pts3: list[F64] = []
            used: set[int] = set()
            for ia, a in enumerate(order):
                for b in order[ia + 1:]:
                    common = [q for q in ms[a] if q in ms[b] and q not in used]
                    if len(common) < 6:
                        continue
                    pair = dict(match(db[a][1][[ms[a][q] for q in common]], db[b][1][[ms[b][q] for q in common]], 0.9))
                    keep = [common[i] for i, j in pair.items() if i == j]
                    if len(keep) < 6:
                        continue
                    X, front = triangulate(K_inv, P[a], P[b], db[a][0][[ms[a][q] for q in keep]],
                                           db[b][0][[ms[b][q] for q in keep]])
                    for q, x, f in zip(keep, X, front, strict=True):
                        if f:
                            used.add(q)
                            pts2.append(q_kp[q])
                            pts3.append(x)
            res = None
            if len(pts2) >= 6:
                res = pycolmap.estimate_and_refine_absolute_pose(np.array(pts2), np.array(pts3), cam)
            truth = ep.start if role == "start" else ep.goal
            key = (ep.index, role)
            if res is None:
                rows.append([*key, 0, "", "", len(pts2), 0] + [int(v[key]) for v in loc.values()])
                continue
            T_cam_sfm = np.eye(4)
            T_cam_sfm[:3] = res["cam_from_world"].matrix()
            world = matrix_to_pose2d(to_metric(sf.gt_sim3, np.linalg.inv(T_cam_sfm)))
            pe, ye = pose_error(world, (truth.x, truth.y, truth.yaw))
            ok = int(pe <= radius and ye <= 30.0)
            rows.append([*key, ok, f"{pe:.3f}", f"{ye:.1f}", len(pts2), int(res["num_inliers"])]
                        + [int(v[key]) for v in loc.values()])
    print(f"{len(rows)} queries in {time.perf_counter() - t0:.1f} s; PnP found {sum(r[2] for r in rows)}")
    for j, name in enumerate(loc):
        s = [r[7 + j] for r in rows]
        p = [r[2] for r in rows]
        print(f"splat {name}: found {sum(s)}, both {sum(a and b for a, b in zip(s, p, strict=True))}, "
              f"either {sum(a or b for a, b in zip(s, p, strict=True))}")
    if out:
        with open(out, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["episode", "role", "pnp_success", "pnp_position_error_m", "pnp_yaw_error_deg", "pnp_points",
                        "pnp_inliers"] + [f"splat_success_{k}" for k in loc])
            w.writerows(rows)


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]) if len(sys.argv) > 2 else 0.5, sys.argv[3] if len(sys.argv) > 3 else None)
