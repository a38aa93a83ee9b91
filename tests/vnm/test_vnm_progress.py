"""Progress filter (``localizer="odometry"``): motion and measurement updates of the belief along the sequence."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.vnm.errors import VnmConfigError
from pipeline.vnm.progress import ProgressFilter, distance_weights


def variance_nodes(f: ProgressFilter) -> float:
    x = np.arange(f.num_cells) / f.m
    mean = float(np.dot(f.belief, x))
    return float(np.dot(f.belief, (x - mean) ** 2))


def test_motion_moves_the_mean_by_the_distance_driven_and_spreads_with_it() -> None:
    f = ProgressFilter(20, cells_per_node=4, start_node=3)
    assert f.most_likely() == 3 and f.mean_nodes() == 3.0
    for _ in range(10):  # 10 ticks of 0.3 nodes (0.15 m at 0.5 m spacing), far from both ends
        f.predict(0.3, var_per_node=0.25)
    assert f.belief.sum() == pytest.approx(1.0)
    assert f.mean_nodes() == pytest.approx(6.0, abs=1e-9), "linear interpolation keeps the mean exact"
    # each tick adds 0.25 * 0.3 nodes^2 of blur plus the interpolation's own spread (under 1/4 cell^2 a tick)
    assert 0.75 <= variance_nodes(f) <= 0.75 + 10 * 0.25 / 16 + 1e-9
    assert f.most_likely() == 6
    before = f.belief.copy()
    f.predict(0.0, 0.25)
    f.predict(-1.0, 0.25)
    np.testing.assert_array_equal(f.belief, before)  # turning in place (or odometry backwards) moves nothing


def test_mass_driven_past_the_last_node_stays_on_it() -> None:
    f = ProgressFilter(4, cells_per_node=4, start_node=2)
    for _ in range(20):
        f.predict(0.5, 0.25)
    assert f.belief.sum() == pytest.approx(1.0)
    assert f.most_likely() == 3 and f.node_probabilities()[-1] > 0.9  # the last tick's blur reaches back
    assert f.mean_nodes() > 2.8


def test_measurement_moves_the_belief_to_the_target_the_head_sees() -> None:
    f = ProgressFilter(10, cells_per_node=4, start_node=2)
    f.predict(0.25, 0.25)
    assert f.most_likely() == 2
    f.update(1, distance_weights(np.array([14.0, 9.0, 2.0]), cap=10.0, tau=3.0))  # node 3 in view
    assert f.most_likely() == 3
    # readings at or above the cap carry no information: the belief does not change
    before = f.belief.copy()
    f.update(2, distance_weights(np.array([12.0, 10.0, 19.0]), cap=10.0, tau=3.0))
    np.testing.assert_allclose(f.belief, before)


def test_weights_and_errors() -> None:
    w = distance_weights(np.array([0.0, 3.0, 10.0, 25.0]), cap=10.0, tau=3.0)
    np.testing.assert_allclose(w, [np.exp(10 / 3), np.exp(7 / 3), 1.0, 1.0])
    f = ProgressFilter(5, 2, 0)
    with pytest.raises(VnmConfigError, match="outside"):
        f.update(4, np.ones(2))
    with pytest.raises(VnmConfigError, match="finite"):
        f.update(0, np.array([1.0, np.nan]))
    with pytest.raises(VnmConfigError, match="outside"):
        f.reset(5)
    with pytest.raises(VnmConfigError):
        ProgressFilter(0)
    f.reset(None)
    np.testing.assert_allclose(f.belief, np.full(f.num_cells, 1 / f.num_cells))
