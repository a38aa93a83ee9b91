"""Image-based Topological Graph (ITG) baselines: NoMaD w/ ITG and NoMaD w/o ITG (GSplatVNM, Sec. IV).

**NoMaD w/ ITG.** Nodes are the image-DB indices. For a candidate ordered pair (i, j) the NoMaD distance head
predicts phi(i -> j), the temporal distance from an observation at node i to the goal image j. A directed edge
i -> j exists when phi(i -> j) <= ``threshold_units`` (weight = phi); in undirected mode both directions are
evaluated and combined (max / mean / min) into one weight. Plans are Dijkstra shortest paths; start and goal
nodes are the DB images with the smallest predicted distance to the robot's start observation / the goal image
(:func:`locate`).

**Units.** The distance head is trained on labels counted in waypoint steps of its training data (one
step = ``metric_waypoint_spacing x waypoint_spacing`` metres; our simulator at full speed: 0.25 m/s x 0.5 s =
0.125 m).
The paper's 5 m threshold is therefore ``5 / metres_per_unit`` units (40 for 0.125 m/step;
:meth:`ItgConfig.from_metres`). The head only sees labels up to ``max_dist_cat`` (20 by default, negatives are
labelled 20), so a threshold above that connects nearly every pair; pick ``threshold_units < max_dist_cat``.

**Observation context.** ``context="repeat"`` (default): node i's context is its own image repeated
``context_size + 1`` times, exactly what :class:`pipeline.vnm.Navigator` feeds on its first tick. The
alternative ``"predecessors"`` uses DB images i - c .. i (clipped at 0); it is only meaningful for a DB
whose index order is a dense, temporally ordered recording (a sparse DB's predecessors are metres apart, far
from the training context spacing).

**Candidate pairs.** ``pairing="all"`` evaluates all N (N - 1) ordered pairs. ``"knn"`` evaluates, per
node, its ``knn`` nearest neighbours by a cheap global descriptor (cosine similarity of the obs-encoder
tokens, which are computed anyway, or of 8x8 thumbnails) plus its temporal neighbours
|i - j| <= ``temporal_window``, with the candidate set made symmetric: O(N k) head evaluations instead of
O(N^2). ``"auto"`` picks all pairs up to ``all_pairs_max_nodes`` nodes.

**NoMaD w/o ITG.** :func:`no_itg_targets`: the DB indices between the start and goal nodes in collection
order, forward or reverse.
"""

from __future__ import annotations

import heapq
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from numpy.typing import NDArray

from pipeline.vnm.images import normalize_images, preprocess, resize_images
from pipeline.vnm.model import NoMaD

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]

_GRAPH_MAGIC = b"ITG1"
_GRAPH_HEADER = struct.Struct("<4sIBI")  # magic, n_nodes, directed, n_edges


class ItgError(ValueError):
    """Base class of the ITG library's bad-input errors."""


class ItgConfigError(ItgError):
    """An :class:`ItgConfig` field is out of range (the message names the field)."""


class ItgInputError(ItgError):
    """An image array, node index or graph blob passed in is malformed (the message names the argument)."""


@dataclass(frozen=True)
class ItgConfig:
    """ITG construction parameters.

    Attributes:
        threshold_units: edge when the predicted distance <= this, in distance-head units (training steps).
        metres_per_unit: metres per distance-head unit (training data's metric_waypoint_spacing x
            waypoint_spacing; 0.125 for our simulator at full speed). Only used for reporting and
            :meth:`from_metres`.
        directed: directed edges i -> j weighted phi(i -> j); False: one undirected edge per pair.
        symmetrize: undirected weight from the two directions: "max" (both must pass), "mean" or "min".
        pairing: "all", "knn" or "auto" (all pairs up to ``all_pairs_max_nodes`` nodes, else knn).
        all_pairs_max_nodes: the "auto" switch-over size.
        knn: descriptor neighbours per node for "knn" pairing.
        temporal_window: DB-index neighbours |i - j| <= this are always candidates in "knn" pairing.
        descriptor: "encoder" (cosine of NoMaD obs-encoder tokens) or "thumbnail" (cosine of mean-removed
            8x8 RGB thumbnails).
        max_edges_per_node: keep at most this many lightest edges per node (directed: out-edges per source;
            undirected: greedy lightest-first with both endpoints under the cap); 0 = no cap.
        context: "repeat" (node's own image repeated) or "predecessors" (DB images i - c .. i).
        batch_size: pairs per distance-head forward pass.
        crop_aspect: centre-crop aspect before resizing (must match the model's training).
        min_edge_cost: Dijkstra cost of an edge is max(weight, this) (the head can predict <= 0).
    """

    threshold_units: float = 10.0
    metres_per_unit: float = 0.125
    directed: bool = True
    symmetrize: Literal["max", "mean", "min"] = "max"
    pairing: Literal["all", "knn", "auto"] = "auto"
    all_pairs_max_nodes: int = 150
    knn: int = 16
    temporal_window: int = 2
    descriptor: Literal["encoder", "thumbnail"] = "encoder"
    max_edges_per_node: int = 0
    context: Literal["repeat", "predecessors"] = "repeat"
    batch_size: int = 64
    crop_aspect: float | None = None
    min_edge_cost: float = 1e-3

    def __post_init__(self) -> None:
        """Raises:
        ItgConfigError: a field out of range (named).
        """
        if not np.isfinite(self.threshold_units):
            raise ItgConfigError(f"ItgConfig.threshold_units must be finite, got {self.threshold_units}")
        if not self.metres_per_unit > 0:
            raise ItgConfigError(f"ItgConfig.metres_per_unit must be > 0, got {self.metres_per_unit}")
        choices = {
            "symmetrize": ("max", "mean", "min"),
            "pairing": ("all", "knn", "auto"),
            "descriptor": ("encoder", "thumbnail"),
            "context": ("repeat", "predecessors"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                value = getattr(self, name)
                raise ItgConfigError(f"ItgConfig.{name} must be one of {allowed}, got {value!r}")
        for name in ("all_pairs_max_nodes", "knn", "batch_size"):
            if getattr(self, name) < 1:
                raise ItgConfigError(f"ItgConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("temporal_window", "max_edges_per_node"):
            if getattr(self, name) < 0:
                raise ItgConfigError(f"ItgConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.min_edge_cost > 0:
            raise ItgConfigError(f"ItgConfig.min_edge_cost must be > 0, got {self.min_edge_cost}")

    @staticmethod
    def from_metres(threshold_m: float, metres_per_unit: float, **kwargs: object) -> ItgConfig:
        """Config with a metric threshold in head units: threshold_units = threshold_m / metres_per_unit.

        Args:
            threshold_m: edge threshold in metres (the paper: 5.0).
            metres_per_unit: metres per distance-head unit.
            **kwargs: other :class:`ItgConfig` fields.

        Returns:
            The config.

        Raises:
            ItgConfigError: non-positive ``metres_per_unit`` or another bad field.
        """
        if not metres_per_unit > 0:
            raise ItgConfigError(f"ItgConfig.metres_per_unit must be > 0, got {metres_per_unit}")
        return ItgConfig(threshold_units=threshold_m / metres_per_unit, metres_per_unit=metres_per_unit,
                         **kwargs)  # type: ignore[arg-type]

    @property
    def threshold_metres(self) -> float:
        """The edge threshold in metres."""
        return self.threshold_units * self.metres_per_unit

    def uses_all_pairs(self, n_nodes: int) -> bool:
        """Whether a DB of ``n_nodes`` images is paired exhaustively."""
        return self.pairing == "all" or (self.pairing == "auto" and n_nodes <= self.all_pairs_max_nodes)


@dataclass(frozen=True, eq=False)
class Itg:
    """An image-based topological graph.

    Attributes:
        images: (N, H, W, 3) uint8 DB images (node i = image i), kept for :func:`locate`.
        src: (E,) int64 edge sources.
        dst: (E,) int64 edge targets (undirected graphs: src < dst, one row per edge).
        weight: (E,) float64 predicted distance of each edge (head units).
        cfg: the construction config (directedness, context mode, crop, Dijkstra cost floor).
        n_pairs_evaluated: ordered pairs sent through the distance head while building.
    """

    images: NDArray[np.uint8]
    src: I64
    dst: I64
    weight: F64
    cfg: ItgConfig
    n_pairs_evaluated: int = 0
    _encoder: list[_NodeEncoder] = field(default_factory=list, init=False, repr=False, compare=False)

    def encoder(self, model: NoMaD) -> _NodeEncoder:
        """The DB images' preprocessed inputs (trunk features) and tokens for ``model``, computed once."""
        if not self._encoder or self._encoder[0].model is not model:
            self._encoder[:] = [_NodeEncoder(model, self.images, self.cfg)]
        return self._encoder[0]

    def __post_init__(self) -> None:
        """Raises:
        ItgInputError: malformed images or edge arrays (named).
        """
        _check_images(self.images, "images")
        e = self.src.shape
        if self.src.ndim != 1 or self.dst.shape != e or self.weight.shape != e:
            raise ItgInputError(
                f"Itg: src/dst/weight must be equal-length 1-D arrays, got {self.src.shape}, "
                f"{self.dst.shape}, {self.weight.shape}"
            )
        n = self.n_nodes
        if e[0] and (min(self.src.min(), self.dst.min()) < 0 or max(self.src.max(), self.dst.max()) >= n):
            raise ItgInputError(f"Itg: edge endpoints must lie in [0, {n})")
        if e[0] and np.any(self.src == self.dst):
            raise ItgInputError("Itg: self-loops are not allowed")
        if not self.cfg.directed and e[0] and np.any(self.src > self.dst):
            raise ItgInputError("Itg: undirected edges must be stored with src < dst")

    @property
    def n_nodes(self) -> int:
        """Number of nodes (DB images)."""
        return int(self.images.shape[0])

    @property
    def n_edges(self) -> int:
        """Number of stored edges."""
        return int(self.src.shape[0])

    @property
    def directed(self) -> bool:
        """Whether edges are directed."""
        return self.cfg.directed

    def neighbours(self) -> list[list[tuple[int, float]]]:
        """Adjacency lists (undirected edges appear in both directions).

        Returns:
            For each node, (neighbour, weight) pairs sorted by neighbour index.
        """
        adj: list[list[tuple[int, float]]] = [[] for _ in range(self.n_nodes)]
        for s, d, w in zip(self.src.tolist(), self.dst.tolist(), self.weight.tolist(), strict=True):
            adj[s].append((d, w))
            if not self.directed:
                adj[d].append((s, w))
        for a in adj:
            a.sort()
        return adj


def _check_images(images: object, name: str) -> None:
    a = np.asarray(images)
    if a.ndim != 4 or a.shape[-1] != 3 or a.dtype != np.uint8 or a.shape[0] < 1:
        raise ItgInputError(f"{name}: expected uint8 (N, H, W, 3) with N >= 1, got {a.dtype} {a.shape}")


class _NodeEncoder:
    """Preprocessed DB images and their cached obs-encoder tokens for one model."""

    def __init__(self, model: NoMaD, images: NDArray[np.uint8], cfg: ItgConfig) -> None:
        self.model = model.eval()
        self.cfg = cfg
        self.c = model.config.context_size
        x = preprocess(images, model.config.image_size, cfg.crop_aspect)  # (N, 3, h, w)
        # A frozen-trunk model's trunk runs once per DB image here, not twice per evaluated pair; the published
        # encoder's features() is the identity.
        ve, bs = model.vision_encoder, cfg.batch_size
        with torch.inference_mode():
            self.x = torch.cat([ve.features(x[s : s + bs]) for s in range(0, len(x), bs)]) if len(x) else x
        self._tokens: torch.Tensor | None = None

    @property
    def tokens(self) -> torch.Tensor:
        """(N, D) obs-encoder tokens of the DB images (computed on first use)."""
        if self._tokens is None:
            ve, bs = self.model.vision_encoder, self.cfg.batch_size
            with torch.inference_mode():
                chunks = [ve.encode_frames(self.x[s : s + bs]) for s in range(0, len(self.x), bs)]
                self._tokens = torch.cat(chunks)
        return self._tokens

    def context_tokens(self, idx: torch.Tensor) -> torch.Tensor:
        """(B,) node indices -> (B, c + 1, D) context tokens, oldest first."""
        if self.cfg.context == "repeat":
            return self.tokens[idx][:, None].expand(-1, self.c + 1, -1)
        offs = torch.arange(-self.c, 1)
        ctx = (idx[:, None] + offs[None]).clamp_min(0)
        return self.tokens[ctx]


@torch.inference_mode()
def _head(model: NoMaD, obs_tokens: torch.Tensor, current: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Distance head for a batch: obs_tokens (B, c+1, D), current (B, 3, h, w), goal (B, 3, h, w) -> (B,)."""
    ve = model.vision_encoder
    goal_tok = ve.encode_goal(current, goal)
    cond = ve.fuse(obs_tokens, goal_tok, torch.zeros(current.shape[0], dtype=torch.long))
    out: torch.Tensor = model.dist_pred_net(cond).squeeze(-1)
    return out


def _pair_distances(enc: _NodeEncoder, src: I64, dst: I64) -> F64:
    out = np.empty(src.shape[0], dtype=np.float64)
    bs = enc.cfg.batch_size
    for s in range(0, src.shape[0], bs):
        i = torch.from_numpy(src[s : s + bs])
        j = torch.from_numpy(dst[s : s + bs])
        d = _head(enc.model, enc.context_tokens(i), enc.x[i], enc.x[j])
        out[s : s + bs] = d.double().numpy()
    return out


def pair_distances(
    model: NoMaD,
    db_images: NDArray[np.uint8],
    src: Sequence[int] | I64,
    dst: Sequence[int] | I64,
    cfg: ItgConfig,
) -> F64:
    """Predicted distances phi(src -> dst) between DB images (the quantity the ITG thresholds).

    Args:
        model: NoMaD (eval mode, no gradients).
        db_images: (N, H, W, 3) uint8 DB images.
        src: (P,) observation node per pair (its context per ``cfg.context``).
        dst: (P,) goal node per pair.
        cfg: batch size, context mode and crop.

    Returns:
        (P,) predicted distances in head units.

    Raises:
        ItgInputError: malformed images or indices out of range.
    """
    _check_images(db_images, "db_images")
    s = np.asarray(src, dtype=np.int64).reshape(-1)
    d = np.asarray(dst, dtype=np.int64).reshape(-1)
    n = int(np.asarray(db_images).shape[0])
    if s.shape != d.shape:
        raise ItgInputError(f"src/dst: lengths differ ({s.shape[0]} vs {d.shape[0]})")
    if s.size and (min(s.min(), d.min()) < 0 or max(s.max(), d.max()) >= n):
        raise ItgInputError(f"src/dst: node indices must lie in [0, {n})")
    return _pair_distances(_NodeEncoder(model, db_images, cfg), s, d)


def _descriptors(enc: _NodeEncoder, images: NDArray[np.uint8]) -> torch.Tensor:
    if enc.cfg.descriptor == "encoder":
        f = enc.tokens.double()
    else:
        thumbs = normalize_images(resize_images(images, (8, 8), enc.cfg.crop_aspect))
        f = thumbs.reshape(len(images), -1).double()
    f = f - f.mean(dim=1, keepdim=True)
    return f / f.norm(dim=1, keepdim=True).clamp_min(1e-12)


def candidate_pairs(descriptors: torch.Tensor, cfg: ItgConfig) -> tuple[I64, I64]:
    """Ordered candidate pairs for "knn" pairing from unit descriptors.

    Args:
        descriptors: (N, F) unit-norm global descriptors.
        cfg: ``knn`` and ``temporal_window``.

    Returns:
        (src, dst) int64 arrays of the symmetric candidate set, sorted by (src, dst), no self-pairs.
    """
    n = descriptors.shape[0]
    sim = descriptors @ descriptors.T
    sim.fill_diagonal_(-np.inf)
    k = min(cfg.knn, n - 1)
    keys: list[I64] = []
    if k > 0:
        # stable ordering: torch.topk ties are broken arbitrarily, so sort (-sim, index) with numpy
        order = np.argsort(-sim.numpy(), axis=1, kind="stable")[:, :k]
        rows = np.repeat(np.arange(n, dtype=np.int64), k)
        nb = order.reshape(-1).astype(np.int64)
        keys += [rows * n + nb, nb * n + rows]
    for off in range(1, min(cfg.temporal_window, n - 1) + 1):
        a = np.arange(n - off, dtype=np.int64)
        keys += [a * n + a + off, (a + off) * n + a]
    if not keys:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    u = np.unique(np.concatenate(keys))
    return u // n, u % n


def _all_pairs(n: int) -> tuple[I64, I64]:
    i, j = np.meshgrid(np.arange(n, dtype=np.int64), np.arange(n, dtype=np.int64), indexing="ij")
    m = i != j
    return i[m], j[m]


def _select_edges(src: I64, dst: I64, d: F64, n: int, cfg: ItgConfig) -> tuple[I64, I64, F64]:
    if cfg.directed:
        keep = d <= cfg.threshold_units
        s, t, w = src[keep], dst[keep], d[keep]
        order = np.lexsort((t, w, s))  # by source, then weight, then target
        s, t, w = s[order], t[order], w[order]
        if cfg.max_edges_per_node and s.size:
            first = np.searchsorted(s, s, side="left")
            rank = np.arange(s.size) - first
            m = rank < cfg.max_edges_per_node
            s, t, w = s[m], t[m], w[m]
        order = np.lexsort((t, s))
        return s[order], t[order], w[order]
    lookup = dict(zip((src * n + dst).tolist(), d.tolist(), strict=True))
    up = src < dst
    a, b, dab = src[up], dst[up], d[up]
    dba = np.array([lookup[k] for k in (b * n + a).tolist()], dtype=np.float64)
    pair = np.stack([dab, dba])
    w = {"max": pair.max(axis=0), "mean": pair.mean(axis=0), "min": pair.min(axis=0)}[cfg.symmetrize]
    keep = w <= cfg.threshold_units
    a, b, w = a[keep], b[keep], w[keep]
    if cfg.max_edges_per_node:
        order = np.lexsort((b, a, w))
        deg = np.zeros(n, dtype=np.int64)
        m = np.zeros(a.size, dtype=bool)
        cap = cfg.max_edges_per_node
        for e in order.tolist():
            if deg[a[e]] < cap and deg[b[e]] < cap:
                m[e] = True
                deg[a[e]] += 1
                deg[b[e]] += 1
        a, b, w = a[m], b[m], w[m]
    order = np.lexsort((b, a))
    return a[order], b[order], w[order]


def build_itg(model: NoMaD, db_images: NDArray[np.uint8], cfg: ItgConfig | None = None) -> Itg:
    """Build the ITG over an image DB with batched distance-head evaluation.

    Args:
        model: NoMaD (used in eval mode, no gradients).
        db_images: (N, H, W, 3) uint8 RGB DB images in collection order (node i = image i).
        cfg: construction parameters.

    Returns:
        The graph (edges sorted by (src, dst)).

    Raises:
        ItgInputError: ``db_images`` malformed.
    """
    cfg = cfg or ItgConfig()
    _check_images(db_images, "db_images")
    images = np.asarray(db_images)
    n = images.shape[0]
    enc = _NodeEncoder(model, images, cfg)
    if n == 1:
        src, dst = np.zeros(0, np.int64), np.zeros(0, np.int64)
    elif cfg.uses_all_pairs(n):
        src, dst = _all_pairs(n)
    else:
        src, dst = candidate_pairs(_descriptors(enc, images), cfg)
    d = _pair_distances(enc, src, dst)
    s, t, w = _select_edges(src, dst, d, n, cfg)
    itg = Itg(images=images, src=s, dst=t, weight=w, cfg=cfg, n_pairs_evaluated=int(src.size))
    itg._encoder.append(enc)  # locate() reuses the features and tokens
    return itg


def locate(
    model: NoMaD,
    itg: Itg,
    image: NDArray[np.uint8],
    direction: Literal["to_node", "from_node"] = "to_node",
) -> tuple[int, float]:
    """The node with the smallest predicted distance to an image (start / goal node selection).

    Args:
        model: NoMaD (eval mode).
        itg: the graph (its images, context mode, crop and batch size are used).
        image: (H, W, 3) uint8 query image.
        direction: "to_node": phi(image -> node), the query is the observation (its own image repeated as the
            context), for the robot's start view; "from_node": phi(node -> image), the query is the goal,
            for goal-node selection.

    Returns:
        (node index, predicted distance in head units); ties go to the lowest index.

    Raises:
        ItgInputError: ``image`` malformed or ``direction`` unknown.
    """
    q = np.asarray(image)
    if q.ndim != 3 or q.shape[-1] != 3 or q.dtype != np.uint8:
        raise ItgInputError(f"image: expected uint8 (H, W, 3), got {q.dtype} {q.shape}")
    if direction not in ("to_node", "from_node"):
        raise ItgInputError(f"direction: must be 'to_node' or 'from_node', got {direction!r}")
    cfg = itg.cfg
    enc = itg.encoder(model)
    with torch.inference_mode():
        qx = model.vision_encoder.features(preprocess(q, model.config.image_size, cfg.crop_aspect))  # (1, C, h, w)
        qtok = model.vision_encoder.encode_frames(qx)[:, None].expand(-1, enc.c + 1, -1)  # (1, c + 1, D)
    n = itg.n_nodes
    dist = np.empty(n, dtype=np.float64)
    for s in range(0, n, cfg.batch_size):
        idx = torch.arange(s, min(n, s + cfg.batch_size))
        b = idx.shape[0]
        if direction == "to_node":
            d = _head(model, qtok.expand(b, -1, -1), qx.expand(b, -1, -1, -1), enc.x[idx])
        else:
            d = _head(model, enc.context_tokens(idx), enc.x[idx], qx.expand(b, -1, -1, -1))
        dist[s : s + b] = d.double().numpy()
    k = int(np.argmin(dist))
    return k, float(dist[k])


def _check_node(name: str, v: int, n: int) -> None:
    if not 0 <= int(v) < n:
        raise ItgInputError(f"{name}: node {v} outside [0, {n})")


def itg_targets(itg: Itg, start_node: int, goal_node: int) -> list[int] | None:
    """Dijkstra shortest path on the ITG (edge cost = max(weight, cfg.min_edge_cost)).

    Args:
        itg: the graph.
        start_node: start node (from :func:`locate` on the start observation).
        goal_node: goal node.

    Returns:
        Node indices from start to goal inclusive ([start] when equal), or None when the goal is unreachable.
        Ties between equal-cost paths are broken deterministically (lowest node index popped first).

    Raises:
        ItgInputError: a node index out of range.
    """
    n = itg.n_nodes
    _check_node("start_node", start_node, n)
    _check_node("goal_node", goal_node, n)
    s, g = int(start_node), int(goal_node)
    floor = itg.cfg.min_edge_cost
    adj = itg.neighbours()
    dist = np.full(n, np.inf)
    prev = np.full(n, -1, dtype=np.int64)
    done = np.zeros(n, dtype=bool)
    dist[s] = 0.0
    heap: list[tuple[float, int]] = [(0.0, s)]
    while heap:
        du, u = heapq.heappop(heap)
        if done[u]:
            continue
        done[u] = True
        if u == g:
            break
        for v, w in adj[u]:
            nd = du + max(w, floor)
            if nd < dist[v]:
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd, v))
    if not done[g]:
        return None
    path = [g]
    while path[-1] != s:
        path.append(int(prev[path[-1]]))
    return path[::-1]


def no_itg_targets(n_db: int, start_node: int, goal_node: int) -> list[int]:
    """NoMaD w/o ITG: the collected sequence between the two nodes, forward or reverse.

    Args:
        n_db: DB size (images in collection order).
        start_node: start node.
        goal_node: goal node.

    Returns:
        start_node, start_node +- 1, ..., goal_node (inclusive).

    Raises:
        ItgInputError: ``n_db`` < 1 or a node out of range.
    """
    if n_db < 1:
        raise ItgInputError(f"n_db: must be >= 1, got {n_db}")
    _check_node("start_node", start_node, n_db)
    _check_node("goal_node", goal_node, n_db)
    step = 1 if goal_node >= start_node else -1
    return list(range(int(start_node), int(goal_node) + step, step))


def encode_graph(itg: Itg) -> bytes:
    """The graph part of an ITG as a compact little-endian blob (what :func:`itg_storage_bytes` counts).

    Layout: header (magic ``ITG1``, uint32 n_nodes, uint8 directed, uint32 n_edges), then int32 src[E],
    int32 dst[E], float32 weight[E].

    Args:
        itg: the graph.

    Returns:
        The blob.
    """
    head = _GRAPH_HEADER.pack(_GRAPH_MAGIC, itg.n_nodes, int(itg.directed), itg.n_edges)
    return (head + itg.src.astype("<i4").tobytes() + itg.dst.astype("<i4").tobytes()
            + itg.weight.astype("<f4").tobytes())


def decode_graph(blob: bytes) -> tuple[int, bool, I64, I64, F64]:
    """Inverse of :func:`encode_graph`.

    Args:
        blob: bytes from :func:`encode_graph`.

    Returns:
        (n_nodes, directed, src (E,), dst (E,), weight (E,) rounded to float32).

    Raises:
        ItgInputError: not an ITG blob or truncated.
    """
    hs = _GRAPH_HEADER.size
    if len(blob) < hs:
        raise ItgInputError(f"graph blob: {len(blob)} bytes, shorter than the {hs}-byte header")
    magic, n, directed, e = _GRAPH_HEADER.unpack(blob[:hs])
    if magic != _GRAPH_MAGIC:
        raise ItgInputError(f"graph blob: bad magic {magic!r}")
    if len(blob) != hs + 12 * e:
        raise ItgInputError(f"graph blob: {len(blob)} bytes, expected {hs + 12 * e} for {e} edges")
    src = np.frombuffer(blob, "<i4", e, hs).astype(np.int64)
    dst = np.frombuffer(blob, "<i4", e, hs + 4 * e).astype(np.int64)
    w = np.frombuffer(blob, "<f4", e, hs + 8 * e).astype(np.float64)
    return int(n), bool(directed), src, dst, w


def itg_from_bytes(db_images: NDArray[np.uint8], blob: bytes, cfg: ItgConfig) -> Itg:
    """Rebuild an :class:`Itg` from its DB images and an :func:`encode_graph` blob (e.g. from an artefact).

    Args:
        db_images: (N, H, W, 3) uint8 DB images the graph was built on.
        blob: the graph blob.
        cfg: the construction config (its ``directed`` must match the blob's).

    Returns:
        The graph (weights rounded to float32 by the blob).

    Raises:
        ItgInputError: malformed blob, node count or directedness differing from ``db_images`` / ``cfg``.
    """
    _check_images(db_images, "db_images")
    n, directed, src, dst, w = decode_graph(blob)
    if n != np.asarray(db_images).shape[0]:
        raise ItgInputError(f"graph blob: {n} nodes but db_images holds {np.asarray(db_images).shape[0]}")
    if directed != cfg.directed:
        raise ItgInputError(f"graph blob: directed={directed} but cfg.directed={cfg.directed}")
    return Itg(images=np.asarray(db_images), src=src, dst=dst, weight=w, cfg=cfg)


def itg_storage_bytes(db_image_bytes: Sequence[int], itg: Itg) -> int:
    """Storage of the ITG representation (paper Table II): the DB images as stored plus the graph blob.

    Args:
        db_image_bytes: (N,) stored size of each DB image (e.g. its encoded PNG/JPEG length).
        itg: the graph over those images.

    Returns:
        Total bytes.

    Raises:
        ItgInputError: length differs from the node count or a negative size.
    """
    sizes = [int(b) for b in db_image_bytes]
    if len(sizes) != itg.n_nodes:
        raise ItgInputError(f"db_image_bytes: {len(sizes)} sizes for {itg.n_nodes} nodes")
    if any(b < 0 for b in sizes):
        raise ItgInputError("db_image_bytes: sizes must be >= 0")
    return sum(sizes) + len(encode_graph(itg))
