"""The Gaussian budget from the mapped area: floor cells holding SfM points, clamped."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.splat.capacity import budget, mapped_area_m2


def test_mapped_area_counts_cells_with_enough_points() -> None:
    rng = np.random.default_rng(0)
    # A 4 m x 2 m floor densely covered (every 0.5 m cell gets points), plus three stray points far away.
    floor = np.c_[rng.uniform(0, 4, 4000), rng.uniform(0, 2, 4000), rng.uniform(0, 2.5, 4000)]
    stray = np.array([[50.0, 50.0, 1.0], [60.0, 50.0, 1.0], [np.nan, 1.0, 1.0]])
    xyz = np.r_[floor, stray]
    assert mapped_area_m2(xyz, 0.5, 3) == pytest.approx(8.0)
    assert mapped_area_m2(xyz, 0.5, 1) == pytest.approx(8.5)  # the two finite strays count with one point
    assert mapped_area_m2(xyz, 1.0, 3) == pytest.approx(8.0)
    # Height does not matter: a wall seen from the floor maps its footprint.
    assert mapped_area_m2(floor * [1, 1, 0], 0.5, 3) == pytest.approx(8.0)
    assert mapped_area_m2(np.zeros((0, 3)), 0.5, 3) == 0.0


def test_budget_is_clamped_and_off_at_zero() -> None:
    assert budget(100.0, 0.0, 5000, 20_000) == 20_000  # rule off: cap_max
    assert budget(100.0, 400.0, 5000, 200_000) == 40_000
    assert budget(100.0, 10.0, 5000, 200_000) == 5000  # at least min_cap
    assert budget(1000.0, 400.0, 5000, 200_000) == 200_000  # at most cap_max
    assert budget(1.0, 400.0, 5000, 300) == 300  # cap_max wins over min_cap


def test_capacity_config_is_checked() -> None:
    from pipeline.stages.splat import CapacityConfig

    with pytest.raises(ConfigError, match="capacity.per_m2"):
        CapacityConfig(per_m2=-1.0)
    with pytest.raises(ConfigError, match="capacity.cell_m"):
        CapacityConfig(cell_m=0.0)
