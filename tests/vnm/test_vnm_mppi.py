"""MPPI drives a differential-drive robot (own kinematic model here) to pose targets; limits and seeding."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.vnm.errors import InputShapeError, VnmConfigError
from pipeline.vnm.mppi import MPPI, MPPIConfig, diff_drive_rollout


def simulate(
    target: tuple[float, float], steps: int = 60, seed: int = 0
) -> tuple[float, list[tuple[float, float]]]:
    """Closed loop: waypoints every 0.5 s along the line to the target (0.125 m apart), fine integration."""
    mppi = MPPI(MPPIConfig(seed=seed))
    x = np.zeros(3)
    tgt = np.asarray(target, float)
    cmds = []
    for _ in range(steps):
        c, s = np.cos(x[2]), np.sin(x[2])
        d = tgt - x[:2]
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        dist = float(np.linalg.norm(local))
        if dist < 0.05:
            break
        wp = local[None] / dist * np.minimum((np.arange(8) + 1) * 0.125, dist)[:, None]
        v, w = mppi.command(wp)
        cmds.append((v, w))
        for _ in range(50):  # 0.5 s in 10 ms steps
            x += 0.01 * np.array([v * np.cos(x[2]), v * np.sin(x[2]), w])
    return float(np.linalg.norm(tgt - x[:2])), cmds


@pytest.mark.parametrize("target", [(2.0, 0.0), (1.5, 1.0), (-1.0, 0.5), (0.3, -1.5)])
def test_mppi_reaches_pose_target(target: tuple[float, float]) -> None:
    err, cmds = simulate(target)
    assert err < 0.2
    v = np.array(cmds)
    assert np.all(v[:, 0] >= 0.0) and np.all(v[:, 0] <= 0.25 + 1e-12)
    assert np.all(np.abs(v[:, 1]) <= 0.5 + 1e-12)


def test_mppi_is_seeded() -> None:
    _, a = simulate((1.0, 1.0), steps=5, seed=3)
    _, b = simulate((1.0, 1.0), steps=5, seed=3)
    _, c = simulate((1.0, 1.0), steps=5, seed=4)
    assert a == b and a != c


def test_rollout_and_reference() -> None:
    roll = diff_drive_rollout(np.zeros(3), np.array([[[0.2, 0.0], [0.0, 0.5]]]), dt=0.5, substeps=4)
    assert np.allclose(roll[0, 0], [0.1, 0.0, 0.0]) and np.allclose(roll[0, 1], [0.1, 0.0, 0.25])
    m = MPPI(MPPIConfig(horizon=4))
    ref = m.reference(np.array([[1.0, 0.0], [2.0, 2.0]]), waypoint_dt=1.0)  # due at t = 1 s and 2 s
    assert np.allclose(ref, [[0.5, 0.0], [1.0, 0.0], [1.5, 1.0], [2.0, 2.0]])
    with pytest.raises(InputShapeError):
        m.command(np.zeros((8, 3)))
    with pytest.raises(VnmConfigError):
        MPPIConfig(v_min=1.0, v_max=0.5)
