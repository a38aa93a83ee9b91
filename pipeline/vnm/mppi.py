"""MPPI (model predictive path integral) control of a differential-drive robot, vectorised in numpy.

State (x, y, yaw) in the current robot frame (the robot is at the origin facing +x when
:meth:`MPPI.command` is called); controls (v, w) within [v_min, v_max] x [w_min, w_max], held for ``dt``
seconds and integrated with ``substeps`` Euler sub-steps. Cost of a sampled control sequence U (T, 2):

    sum_t w_track |p_t - r_t|^2 + w_terminal |p_T - r_T|^2
    + sum_t (u_t - u_{t-1})^T diag(w_smooth) (u_t - u_{t-1}) + sum_t u_t^T diag(w_control) u_t

with r_t the reference waypoints interpolated at the rollout times (waypoint k is due at (k + 1)
waypoint_dt). Weights are softmax(-(S - min S) / lambda); the plan is the weighted mean of the (clipped)
samples, warm-started by shifting the previous plan one step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.vnm.errors import InputShapeError, VnmConfigError

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class MPPIConfig:
    """MPPI parameters (defaults: GSplatVNM robot limits, 0.5 s steps, horizon 8).

    Attributes:
        horizon: planning steps T.
        num_samples: sampled control sequences K.
        dt: control period (s).
        substeps: Euler sub-steps per period.
        v_min: minimum linear speed (m/s).
        v_max: maximum linear speed (m/s).
        w_min: minimum angular speed (rad/s).
        w_max: maximum angular speed (rad/s).
        noise_sigma: standard deviation of the (v, w) perturbations.
        lambda_: temperature.
        w_track: weight of the waypoint tracking error (1/m^2).
        w_terminal: extra weight on the last waypoint.
        w_smooth: weights of (dv, dw) between consecutive controls.
        w_control: weights of (v, w) magnitude.
        seed: RNG seed.
    """

    horizon: int = 8
    num_samples: int = 512
    dt: float = 0.5
    substeps: int = 4
    v_min: float = 0.0
    v_max: float = 0.25
    w_min: float = -0.5
    w_max: float = 0.5
    noise_sigma: tuple[float, float] = (0.1, 0.35)
    lambda_: float = 0.02
    w_track: float = 10.0
    w_terminal: float = 20.0
    w_smooth: tuple[float, float] = (2.0, 0.2)
    w_control: tuple[float, float] = (0.0, 0.01)
    seed: int = 0

    def __post_init__(self) -> None:
        """Raises:
        VnmConfigError: a field out of range (named).
        """
        if self.horizon < 1 or self.num_samples < 2 or self.substeps < 1:
            raise VnmConfigError("MPPIConfig.horizon, substeps must be >= 1 and num_samples >= 2")
        if not self.dt > 0:
            raise VnmConfigError("MPPIConfig.dt must be > 0")
        if self.v_min > self.v_max or self.w_min > self.w_max:
            raise VnmConfigError("MPPIConfig: v_min/w_min must not exceed v_max/w_max")
        if not self.lambda_ > 0:
            raise VnmConfigError("MPPIConfig.lambda_ must be > 0")


def diff_drive_rollout(state: F64, controls: F64, dt: float, substeps: int) -> F64:
    """Integrate differential-drive kinematics for a batch of control sequences.

    Args:
        state: (3,) or (K, 3) initial (x, y, yaw).
        controls: (K, T, 2) (v, w) per step.
        dt: step duration (s).
        substeps: Euler sub-steps per step.

    Returns:
        (K, T, 3) states at the end of each step.
    """
    k, t_len, _ = controls.shape
    s = np.broadcast_to(np.asarray(state, dtype=np.float64), (k, 3)).copy()
    out = np.empty((k, t_len, 3))
    h = dt / substeps
    for t in range(t_len):
        v, w = controls[:, t, 0], controls[:, t, 1]
        for _ in range(substeps):
            s[:, 0] += v * np.cos(s[:, 2]) * h
            s[:, 1] += v * np.sin(s[:, 2]) * h
            s[:, 2] += w * h
        out[:, t] = s
    return out


class MPPI:
    """Sampling-based MPC tracking robot-frame waypoints."""

    def __init__(self, cfg: MPPIConfig | None = None) -> None:
        """Args:
        cfg: parameters.
        """
        self.cfg = cfg or MPPIConfig()
        self.lo = np.array([self.cfg.v_min, self.cfg.w_min])
        self.hi = np.array([self.cfg.v_max, self.cfg.w_max])
        self.reset()

    def reset(self) -> None:
        """Forget the warm start, the previous control and reseed the RNG."""
        self.rng = np.random.default_rng(self.cfg.seed)
        self.U = np.zeros((self.cfg.horizon, 2))
        self.u_prev = np.zeros(2)
        self.last_rollouts: F64 | None = None
        self.last_plan: F64 | None = None

    def hold(self) -> None:
        """The robot stands still: clear the warm-start plan and the previous control (the RNG stream goes on)."""
        self.U = np.zeros((self.cfg.horizon, 2))
        self.u_prev = np.zeros(2)

    def reference(self, waypoints: F64, waypoint_dt: float) -> F64:
        """Waypoints interpolated at the rollout times (t + 1) dt, t = 0 .. T-1 (held at the last waypoint).

        Args:
            waypoints: (N, 2) robot-frame positions; waypoint k is due at (k + 1) waypoint_dt.
            waypoint_dt: time between waypoints (s).

        Returns:
            (T, 2) reference positions.
        """
        times = (np.arange(waypoints.shape[0]) + 1) * waypoint_dt
        q = (np.arange(self.cfg.horizon) + 1) * self.cfg.dt
        tt = np.concatenate([[0.0], times])
        return np.stack(
            [np.interp(q, tt, np.concatenate([[0.0], waypoints[:, i]])) for i in range(2)], axis=-1
        )

    def costs(self, controls: F64, ref: F64) -> tuple[F64, F64]:
        """Cost of each control sequence.

        Args:
            controls: (K, T, 2).
            ref: (T, 2) reference positions.

        Returns:
            ((K,) costs, (K, T, 3) rollouts).
        """
        c = self.cfg
        roll = diff_drive_rollout(np.zeros(3), controls, c.dt, c.substeps)
        err = np.sum((roll[:, :, :2] - ref[None]) ** 2, axis=-1)
        cost = c.w_track * err.sum(axis=1) + c.w_terminal * err[:, -1]
        prev = np.concatenate(
            [np.broadcast_to(self.u_prev, (controls.shape[0], 1, 2)), controls[:, :-1]], axis=1
        )
        du = controls - prev
        cost += (du**2 @ np.asarray(c.w_smooth)).sum(axis=1)
        cost += (controls**2 @ np.asarray(c.w_control)).sum(axis=1)
        return cost, roll

    def command(self, waypoints: F64, waypoint_dt: float | None = None) -> tuple[float, float]:
        """Plan and return the first control; the plan is shifted for the next call.

        Args:
            waypoints: (N, 2) target positions in the current robot frame (metres).
            waypoint_dt: time between waypoints (default ``cfg.dt``).

        Returns:
            (v, w) to apply for the next ``dt`` seconds.

        Raises:
            InputShapeError: waypoints not (N, 2) finite.
        """
        wp = np.asarray(waypoints, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 1 or not np.all(np.isfinite(wp)):
            raise InputShapeError(f"waypoints: expected finite (N, 2), got {wp.shape}")
        c = self.cfg
        ref = self.reference(wp, c.dt if waypoint_dt is None else waypoint_dt)
        noise = self.rng.standard_normal((c.num_samples, c.horizon, 2)) * np.asarray(c.noise_sigma)
        noise[0] = 0.0  # the current plan itself is always a candidate
        samples = np.clip(self.U[None] + noise, self.lo, self.hi)
        cost, roll = self.costs(samples, ref)
        wts = np.exp(-(cost - cost.min()) / c.lambda_)
        wts /= wts.sum()
        plan = np.clip(np.einsum("k,ktc->tc", wts, samples), self.lo, self.hi)
        self.last_rollouts = roll
        self.last_plan = plan
        u0 = plan[0].copy()
        self.U = np.concatenate([plan[1:], plan[-1:]], axis=0)
        self.u_prev = u0
        return float(u0[0]), float(u0[1])
