"""Progress filter along a target sequence: a histogram belief over the robot's position along the target path.

The navigator's ``localizer="odometry"`` (:class:`pipeline.vnm.navigate.NavigatorConfig`). The path is cut into
``cells_per_node`` cells per node; cell ``i`` lies ``i / cells_per_node`` nodes along it and belongs to node
``(i + cells_per_node // 2) // cells_per_node`` (the node nearest it). Each tick:

1. :meth:`ProgressFilter.predict`: the belief moves forward by the odometry distance driven, in nodes (exactly, by
   linear interpolation between the two neighbouring cell shifts), and is blurred by a Gaussian whose variance
   grows with that distance (driving adds uncertainty, turning in place does not); mass beyond the last node
   stays on it.
2. :meth:`ProgressFilter.update`: the belief is multiplied by a weight per node (the measurement: the distance
   head's predictions turned into likelihood ratios by :func:`distance_weights`) and normalised.

The most likely node (:meth:`ProgressFilter.most_likely`) is the navigator's closest node.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from pipeline.vnm.errors import VnmConfigError


def distance_weights(distances: NDArray[np.float64], cap: float, tau: float) -> NDArray[np.float64]:
    """Likelihood ratios of the predicted temporal distances against an uninformative reading.

    A target predicted at ``d`` steps weighs ``exp((cap - min(d, cap)) / tau)``: 1 at or above ``cap`` (as a target
    outside the window), ``exp(cap / tau)`` at 0.

    Args:
        distances: (W,) predicted distances (steps).
        cap: distance at and above which a prediction carries no information.
        tau: temperature (steps).

    Returns:
        (W,) weights >= 1.
    """
    d = np.minimum(np.asarray(distances, dtype=np.float64), cap)
    return np.exp((cap - d) / tau)


class ProgressFilter:
    """Histogram belief over the position along a sequence of ``num_nodes`` nodes."""

    def __init__(self, num_nodes: int, cells_per_node: int = 4, start_node: int = 0) -> None:
        """Args:
            num_nodes: nodes in the sequence (>= 1).
            cells_per_node: cells per node (>= 1).
            start_node: the node the belief starts on.

        Raises:
            VnmConfigError: a count below 1 or ``start_node`` outside the sequence.
        """
        if num_nodes < 1 or cells_per_node < 1:
            raise VnmConfigError(f"ProgressFilter: num_nodes {num_nodes} and cells_per_node {cells_per_node} "
                                 "must be >= 1")
        self.num_nodes = num_nodes
        self.m = cells_per_node
        self.num_cells = (num_nodes - 1) * cells_per_node + 1
        self.node_of_cell = np.minimum((np.arange(self.num_cells) + cells_per_node // 2) // cells_per_node,
                                       num_nodes - 1)
        self.belief: NDArray[np.float64]
        self.reset(start_node)

    def reset(self, node: int | None = None) -> None:
        """All mass on ``node``'s centre cell; None: uniform over the sequence (a global re-localisation).

        Raises:
            VnmConfigError: ``node`` outside the sequence.
        """
        if node is None:
            self.belief = np.full(self.num_cells, 1.0 / self.num_cells)
            return
        if not 0 <= node < self.num_nodes:
            raise VnmConfigError(f"ProgressFilter: node {node} outside [0, {self.num_nodes})")
        self.belief = np.zeros(self.num_cells)
        self.belief[node * self.m] = 1.0

    def predict(self, moved_nodes: float, var_per_node: float) -> None:
        """Motion update: shift forward by ``moved_nodes`` (>= 0; negative counts as 0) and blur by a Gaussian of
        variance ``var_per_node * moved_nodes`` nodes^2.

        Args:
            moved_nodes: distance driven since the last update, in nodes.
            var_per_node: progress variance per node driven (nodes^2).
        """
        moved = max(0.0, float(moved_nodes))
        mu = moved * self.m  # cells
        if mu <= 0.0:
            return
        k = int(math.floor(mu))
        f = mu - k
        b = (1.0 - f) * self._shift(self.belief, k) + f * self._shift(self.belief, k + 1)
        sigma = math.sqrt(max(0.0, var_per_node) * moved) * self.m  # cells
        if sigma > 0.3:
            half = int(math.ceil(4.0 * sigma))
            o = np.arange(-half, half + 1, dtype=np.float64)
            kern = np.exp(-0.5 * (o / sigma) ** 2)
            kern /= kern.sum()
            full = np.convolve(b, kern)  # index j is cell j - half
            blurred = full[half:half + self.num_cells].copy()
            blurred[0] += full[:half].sum()  # mass blurred off either end stays at that end
            blurred[-1] += full[half + self.num_cells:].sum()
            b = blurred
        self.belief = b / b.sum()

    def _shift(self, b: NDArray[np.float64], k: int) -> NDArray[np.float64]:
        """``b`` moved ``k`` cells forward; what passes the last cell stays on it."""
        if k <= 0:
            return b.copy()
        out = np.zeros_like(b)
        if k < len(b):
            out[k:] = b[:-k]
            out[-1] += b[len(b) - k:].sum()
        else:
            out[-1] = b.sum()
        return out

    def update(self, start: int, weights: NDArray[np.float64]) -> None:
        """Measurement update: the cells of nodes ``start .. start + len(weights) - 1`` are multiplied by their
        node's weight (the others by 1) and the belief is normalised.

        Raises:
            VnmConfigError: the weighted nodes do not lie in the sequence, or a weight is not finite and > 0.
        """
        w = np.asarray(weights, dtype=np.float64)
        if start < 0 or start + len(w) > self.num_nodes:
            raise VnmConfigError(f"ProgressFilter.update: nodes {start}..{start + len(w) - 1} outside "
                                 f"[0, {self.num_nodes})")
        if not (np.all(np.isfinite(w)) and np.all(w > 0)):
            raise VnmConfigError("ProgressFilter.update: weights must be finite and > 0")
        per_node = np.ones(self.num_nodes)
        per_node[start:start + len(w)] = w
        b = self.belief * per_node[self.node_of_cell]
        self.belief = b / b.sum()

    def node_probabilities(self) -> NDArray[np.float64]:
        """(num_nodes,) the belief summed per node."""
        return np.asarray(np.bincount(self.node_of_cell, weights=self.belief, minlength=self.num_nodes),
                          dtype=np.float64)

    def most_likely(self) -> int:
        """The node holding the most belief (the first on a tie)."""
        return int(np.argmax(self.node_probabilities()))

    def mean_nodes(self) -> float:
        """The belief's mean position along the sequence (nodes)."""
        return float(np.dot(self.belief, np.arange(self.num_cells)) / self.m)
