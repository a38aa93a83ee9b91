"""ITG baselines on a real (randomly initialised, 32x32) NoMaD: invariants that hold for any weights."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from pipeline.baselines import (
    Itg,
    ItgConfig,
    ItgConfigError,
    ItgInputError,
    build_itg,
    decode_graph,
    encode_graph,
    itg_from_bytes,
    itg_storage_bytes,
    itg_targets,
    locate,
    no_itg_targets,
    pair_distances,
)
from pipeline.vnm.images import preprocess
from pipeline.vnm.model import NoMaD, NomadConfig, build_model_seeded

N = 9
Img = NDArray[np.uint8]
Mat = NDArray[np.float64]


def smooth_images(n: int, seed: int, size: int = 32) -> NDArray[np.uint8]:
    """n distinct smooth random RGB images (low-frequency noise, upsampled)."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, (n, 4, 4, 3))
    idx = np.arange(size) * 4 // size
    return coarse[:, idx][:, :, idx].astype(np.uint8)


@pytest.fixture(scope="module")
def model() -> NoMaD:
    cfg = replace(NomadConfig.small(), image_size=(32, 32))
    return build_model_seeded(cfg, 0).eval()


@pytest.fixture(scope="module")
def db() -> NDArray[np.uint8]:
    return smooth_images(N, 1)


@pytest.fixture(scope="module")
def dmat(model: NoMaD, db: NDArray[np.uint8]) -> NDArray[np.float64]:
    """Full predicted-distance matrix D[i, j] = phi(i -> j) (diagonal included)."""
    i, j = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    return pair_distances(model, db, i.ravel(), j.ravel(), ItgConfig()).reshape(N, N)


def _off_diag_median(d: NDArray[np.float64]) -> float:
    return float(np.median(d[~np.eye(len(d), dtype=bool)]))


def test_pair_distances_match_the_official_forward_path(model: NoMaD, db: NDArray[np.uint8]) -> None:
    c = model.config.context_size
    x = preprocess(db, model.config.image_size)
    src, dst = np.array([0, 3, 5, 8, 2]), np.array([4, 3, 1, 0, 7])
    for context in ("repeat", "predecessors"):
        got = pair_distances(model, db, src, dst, ItgConfig(context=context, batch_size=2))
        obs = []
        for i in src:
            frames = [i] * (c + 1) if context == "repeat" else [max(i - k, 0) for k in range(c, -1, -1)]
            obs.append(torch.cat([x[f] for f in frames], dim=0))
        with torch.inference_mode():
            cond = model("vision_encoder", obs_img=torch.stack(obs), goal_img=x[dst],
                         input_goal_mask=torch.zeros(len(src), dtype=torch.long))
            ref = model("dist_pred_net", obsgoal_cond=cond).squeeze(-1).double().numpy()
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5)
    one = pair_distances(model, db, src, dst, ItgConfig(batch_size=1))
    five = pair_distances(model, db, src, dst, ItgConfig(batch_size=5))
    np.testing.assert_allclose(one, five, rtol=1e-4, atol=1e-5)


def test_directed_edges_follow_the_threshold(model: NoMaD, db: Img, dmat: Mat) -> None:
    thr = _off_diag_median(dmat)
    g = build_itg(model, db, ItgConfig(threshold_units=thr, pairing="all"))
    assert g.n_pairs_evaluated == N * (N - 1)
    want = {(i, j) for i in range(N) for j in range(N) if i != j and dmat[i, j] <= thr}
    assert set(zip(g.src.tolist(), g.dst.tolist(), strict=True)) == want
    assert 0 < g.n_edges < N * (N - 1)
    np.testing.assert_allclose(g.weight, dmat[g.src, g.dst], rtol=1e-4, atol=1e-5)
    assert np.all(g.weight <= thr)


@pytest.mark.parametrize("rule", ["max", "mean", "min"])
def test_undirected_edges_combine_both_directions(
    model: NoMaD, db: Img, dmat: Mat, rule: str
) -> None:
    thr = _off_diag_median(dmat)
    g = build_itg(model, db, ItgConfig(threshold_units=thr, pairing="all", directed=False,
                                       symmetrize=rule))  # type: ignore[arg-type]
    pair = np.stack([dmat, dmat.T])
    comb = {"max": pair.max(axis=0), "mean": pair.mean(axis=0), "min": pair.min(axis=0)}[rule]
    want = {(i, j) for i in range(N) for j in range(i + 1, N) if comb[i, j] <= thr}
    assert set(zip(g.src.tolist(), g.dst.tolist(), strict=True)) == want
    assert np.all(g.src < g.dst)
    np.testing.assert_allclose(g.weight, comb[g.src, g.dst], rtol=1e-4, atol=1e-5)
    adj = g.neighbours()
    for i in range(N):
        for j, w in adj[i]:
            assert (i, w) in adj[j]


def test_max_edges_per_node_keeps_the_lightest(model: NoMaD, db: Img, dmat: Mat) -> None:
    thr = float(np.max(dmat)) + 1.0  # every pair passes: the cap decides
    g = build_itg(model, db, ItgConfig(threshold_units=thr, pairing="all", max_edges_per_node=2))
    for i in range(N):
        out = g.dst[g.src == i]
        assert len(out) == 2
        others = [j for j in range(N) if j != i]
        lightest = sorted(others, key=lambda j: (dmat[i, j], j))[:2]
        assert set(out.tolist()) == set(lightest)
    ucfg = ItgConfig(threshold_units=thr, pairing="all", directed=False, max_edges_per_node=2)
    u = build_itg(model, db, ucfg)
    deg = np.bincount(np.concatenate([u.src, u.dst]), minlength=N)
    assert deg.max() <= 2 and u.n_edges >= N // 2


def test_knn_pairing_finds_descriptor_neighbours_and_scales(model: NoMaD) -> None:
    base = smooth_images(6, 7)
    rng = np.random.default_rng(3)
    twins = np.clip(base.astype(int) + rng.integers(-3, 4, base.shape), 0, 255).astype(np.uint8)
    # image k (k < 6) and its near-duplicate 6 + k sit far apart in DB order
    imgs = np.concatenate([base, twins])
    n = len(imgs)
    big = 1e6
    cfg = ItgConfig(threshold_units=big, pairing="knn", knn=1, temporal_window=0, descriptor="thumbnail")
    g = build_itg(model, imgs, cfg)
    pairs = set(zip(g.src.tolist(), g.dst.tolist(), strict=True))
    want = {(k, k + 6) for k in range(6)} | {(k + 6, k) for k in range(6)}
    assert pairs == want and g.n_pairs_evaluated == len(want)
    gt = build_itg(model, imgs, replace(cfg, temporal_window=1))
    pt = set(zip(gt.src.tolist(), gt.dst.tolist(), strict=True))
    assert want <= pt and all((i, i + 1) in pt and (i + 1, i) in pt for i in range(n - 1))
    # with k >= n - 1 the knn graph is the all-pairs graph
    full = build_itg(model, imgs, ItgConfig(threshold_units=0.0, pairing="all"))
    knn_full = build_itg(model, imgs, ItgConfig(threshold_units=0.0, pairing="knn", knn=n))
    assert np.array_equal(full.src, knn_full.src) and np.array_equal(full.dst, knn_full.dst)
    np.testing.assert_allclose(full.weight, knn_full.weight, rtol=1e-4, atol=1e-5)
    enc = build_itg(model, imgs, ItgConfig(threshold_units=big, pairing="knn", knn=2, temporal_window=1))
    assert enc.n_pairs_evaluated <= n * 2 * (2 + 1) < n * (n - 1)
    assert ItgConfig(pairing="auto", all_pairs_max_nodes=11).uses_all_pairs(11)
    assert not ItgConfig(pairing="auto", all_pairs_max_nodes=11).uses_all_pairs(12)


def test_build_is_deterministic(model: NoMaD, db: Img, dmat: Mat) -> None:
    cfg = ItgConfig(threshold_units=_off_diag_median(dmat), pairing="knn", knn=3)
    a, b = build_itg(model, db, cfg), build_itg(model, db, cfg)
    assert np.array_equal(a.src, b.src) and np.array_equal(a.dst, b.dst)
    assert np.array_equal(a.weight, b.weight)


def _scipy_path_cost(g: Itg, s: int, t: int) -> float:
    w = np.maximum(g.weight, g.cfg.min_edge_cost)
    m = csr_matrix((w, (g.src, g.dst)), shape=(g.n_nodes, g.n_nodes))
    return float(dijkstra(m, directed=g.directed, indices=s)[t])


def _path_cost(g: Itg, path: list[int]) -> float:
    lut = {}
    for s, d, w in zip(g.src.tolist(), g.dst.tolist(), g.weight.tolist(), strict=True):
        lut[(s, d)] = max(w, g.cfg.min_edge_cost)
        if not g.directed:
            lut[(d, s)] = max(w, g.cfg.min_edge_cost)
    return sum(lut[(a, b)] for a, b in zip(path[:-1], path[1:], strict=True))


@pytest.mark.parametrize("directed", [True, False])
def test_dijkstra_on_a_built_graph_is_shortest(
    model: NoMaD, db: Img, dmat: Mat, directed: bool
) -> None:
    thr = float(np.quantile(dmat[~np.eye(N, dtype=bool)], 0.4))
    g = build_itg(model, db, ItgConfig(threshold_units=thr, pairing="all", directed=directed))
    found = 0
    for s in range(N):
        for t in range(N):
            path = itg_targets(g, s, t)
            ref = _scipy_path_cost(g, s, t)
            if path is None:
                assert np.isinf(ref)
                continue
            found += 1
            assert path[0] == s and path[-1] == t and len(set(path)) == len(path)
            assert _path_cost(g, path) == pytest.approx(ref, rel=1e-9)
    assert found > N  # some multi-node routes exist


def test_dijkstra_hand_graph_disconnected_and_direction() -> None:
    imgs = smooth_images(6, 2)
    cfg = ItgConfig(min_edge_cost=0.01)
    # 0 -> 1 -> 2 (cheap) and 0 -> 2 (expensive); 3 <-> 4 separate; 5 isolated; a negative predicted weight
    g = Itg(images=imgs, src=np.array([0, 0, 1, 3, 4]), dst=np.array([1, 2, 2, 4, 3]),
            weight=np.array([1.0, 5.0, -2.0, 1.0, 1.0]), cfg=cfg)
    assert itg_targets(g, 0, 2) == [0, 1, 2]
    assert itg_targets(g, 2, 0) is None  # directed: no way back
    assert itg_targets(g, 0, 4) is None and itg_targets(g, 5, 0) is None
    assert itg_targets(g, 3, 3) == [3]
    # predicted distances <= 0 cost min_edge_cost: the 3-hop detour (0.3 + 0.01 + 0.3) loses to 0 -> 3 (0.5)
    neg = Itg(images=imgs, src=np.array([0, 0, 1, 2]), dst=np.array([1, 3, 2, 3]),
              weight=np.array([0.3, 0.5, -1.0, 0.3]), cfg=cfg)
    assert itg_targets(neg, 0, 3) == [0, 3]
    u = Itg(images=imgs, src=np.array([0, 1]), dst=np.array([1, 2]), weight=np.array([1.0, 1.0]),
            cfg=replace(cfg, directed=False))
    assert itg_targets(u, 2, 0) == [2, 1, 0]
    with pytest.raises(ItgInputError, match="goal_node"):
        itg_targets(g, 0, 6)
    with pytest.raises(ItgInputError, match="src < dst"):
        Itg(images=imgs, src=np.array([2]), dst=np.array([1]), weight=np.array([1.0]),
            cfg=replace(cfg, directed=False))
    with pytest.raises(ItgInputError, match="self-loops"):
        Itg(images=imgs, src=np.array([2]), dst=np.array([2]), weight=np.array([1.0]), cfg=cfg)


def test_locate_agrees_with_pair_distances(model: NoMaD, db: Img, dmat: Mat) -> None:
    g = build_itg(model, db, ItgConfig(threshold_units=_off_diag_median(dmat), pairing="all", batch_size=4))
    for j in (0, 4, 8):
        node, d = locate(model, g, db[j])  # query = image j as the observation: row j of phi
        assert node == int(np.argmin(dmat[j])) and d == pytest.approx(float(dmat[j].min()), abs=1e-5)
        node, d = locate(model, g, db[j], direction="from_node")  # query = goal image j: column j of phi
        assert node == int(np.argmin(dmat[:, j])) and d == pytest.approx(float(dmat[:, j].min()), abs=1e-5)
    with pytest.raises(ItgInputError, match="image"):
        locate(model, g, db[0].astype(np.float32))
    with pytest.raises(ItgInputError, match="direction"):
        locate(model, g, db[0], direction="sideways")  # type: ignore[arg-type]


def test_no_itg_sequence_direction() -> None:
    assert no_itg_targets(10, 2, 6) == [2, 3, 4, 5, 6]
    assert no_itg_targets(10, 7, 3) == [7, 6, 5, 4, 3]
    assert no_itg_targets(10, 4, 4) == [4]
    with pytest.raises(ItgInputError, match="start_node"):
        no_itg_targets(10, 10, 3)
    with pytest.raises(ItgInputError, match="n_db"):
        no_itg_targets(0, 0, 0)


def test_storage_counts_images_plus_graph_blob(model: NoMaD, db: Img, dmat: Mat) -> None:
    g = build_itg(model, db, ItgConfig(threshold_units=_off_diag_median(dmat), pairing="all"))
    blob = encode_graph(g)
    n, directed, src, dst, w = decode_graph(blob)
    assert (n, directed) == (N, True)
    assert np.array_equal(src, g.src) and np.array_equal(dst, g.dst)
    np.testing.assert_allclose(w, g.weight, rtol=1e-6)
    back = itg_from_bytes(db, blob, g.cfg)
    assert itg_targets(back, 0, N - 1) == itg_targets(g, 0, N - 1)
    with pytest.raises(ItgInputError, match="directed"):
        itg_from_bytes(db, blob, replace(g.cfg, directed=False))
    with pytest.raises(ItgInputError, match="nodes"):
        itg_from_bytes(db[:-1], blob, g.cfg)
    sizes = [1000 + i for i in range(N)]
    assert itg_storage_bytes(sizes, g) == sum(sizes) + 13 + 12 * g.n_edges == sum(sizes) + len(blob)
    with pytest.raises(ItgInputError, match="db_image_bytes"):
        itg_storage_bytes(sizes[:-1], g)
    with pytest.raises(ItgInputError, match="magic"):
        decode_graph(b"XXXX" + blob[4:])
    with pytest.raises(ItgInputError, match="bytes"):
        decode_graph(blob[:-1])


def test_config_validation_and_units() -> None:
    c = ItgConfig.from_metres(5.0, 0.125)
    assert c.threshold_units == pytest.approx(40.0) and c.threshold_metres == pytest.approx(5.0)
    with pytest.raises(ItgConfigError, match="metres_per_unit"):
        ItgConfig(metres_per_unit=0.0)
    with pytest.raises(ItgConfigError, match="pairing"):
        ItgConfig(pairing="some")  # type: ignore[arg-type]
    with pytest.raises(ItgConfigError, match="batch_size"):
        ItgConfig(batch_size=0)
    with pytest.raises(ItgConfigError, match="threshold_units"):
        ItgConfig(threshold_units=float("nan"))
    with pytest.raises(ItgInputError, match="db_images"):
        build_itg(build_model_seeded(replace(NomadConfig.small(), image_size=(32, 32)), 0),
                  np.zeros((3, 8, 8), np.uint8))
