"""Differential-drive robot on the occupancy grid, with noisy wheel odometry.

The robot's centre never leaves the grid's free space: each sub-step that would enter a non-free cell is
replaced by its largest admissible component along x or y (sliding along walls), or dropped (stop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.geometry import wrap_angle
from pipeline.sim.errors import ConfigError
from pipeline.sim.occupancy import OccupancyGrid


@dataclass(frozen=True)
class RobotConfig:
    """Robot limits and odometry noise (paper: v in [0, 0.25] m/s, w in [-0.5, 0.5] rad/s, 0.5 s steps).

    Attributes:
        radius: body radius (m); the grid must be inflated by it.
        dt: control period (s).
        v_max: maximum forward speed (m/s); reverse is not allowed.
        w_max: maximum turn rate magnitude (rad/s).
        odom_noise_v, odom_noise_w: multiplicative odometry noise (std of the relative error per step).
        odom_noise_v_add, odom_noise_w_add: additive odometry noise (std, m/s and rad/s).
        substeps: integration sub-steps per ``dt``.
    """

    radius: float = 0.18
    dt: float = 0.5
    v_max: float = 0.25
    w_max: float = 0.5
    odom_noise_v: float = 0.02
    odom_noise_w: float = 0.02
    odom_noise_v_add: float = 0.0
    odom_noise_w_add: float = 0.0
    substeps: int = 10

    def __post_init__(self) -> None:
        for name in ("radius", "dt", "v_max", "w_max"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"RobotConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("odom_noise_v", "odom_noise_w", "odom_noise_v_add", "odom_noise_w_add"):
            if getattr(self, name) < 0:
                raise ConfigError(f"RobotConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.substeps < 1:
            raise ConfigError(f"RobotConfig.substeps must be >= 1, got {self.substeps}")


@dataclass(frozen=True)
class StepResult:
    """Outcome of one control period.

    Attributes:
        pose: true pose (x, y, yaw) after the step.
        odom: odometry pose estimate after the step (odometry frame).
        cmd: the clamped command (v, w) that was applied.
        collided: True if any sub-step was blocked or deflected.
        moved: true distance travelled (m).
    """

    pose: tuple[float, float, float]
    odom: tuple[float, float, float]
    cmd: tuple[float, float]
    collided: bool
    moved: float


class RobotSim:
    """Differential-drive simulator.

    Args:
        grid: traversability grid (inflated by ``cfg.radius``).
        cfg: robot configuration.
        start: initial true pose (x, y, yaw); must be free.
        rng: seeded generator for the odometry noise.
        odom_start: initial odometry pose (default (0, 0, 0): odometry has its own frame).

    Raises:
        ConfigError: the start pose is not in free space.
    """

    def __init__(
        self,
        grid: OccupancyGrid,
        cfg: RobotConfig,
        start: tuple[float, float, float],
        rng: np.random.Generator,
        odom_start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        if not grid.is_free(start[0], start[1]):
            raise ConfigError(f"start pose {start} is not in the grid's free space")
        self.grid = grid
        self.cfg = cfg
        self.rng = rng
        self.pose = (float(start[0]), float(start[1]), float(wrap_angle(start[2])))
        self.odom = tuple(float(v) for v in odom_start)  # type: ignore[assignment]
        self.t = 0.0

    def clamp(self, v: float, w: float) -> tuple[float, float]:
        """Clamp a command to the robot's limits (v in [0, v_max], w in [-w_max, w_max]); NaN -> 0."""
        v = 0.0 if not math.isfinite(v) else min(max(v, 0.0), self.cfg.v_max)
        w = 0.0 if not math.isfinite(w) else min(max(w, -self.cfg.w_max), self.cfg.w_max)
        return v, w

    def step(self, v: float, w: float) -> StepResult:
        """Apply (v, w) for one period ``dt`` (sub-stepped, collision-checked) and update odometry.

        Args:
            v: forward speed command (m/s).
            w: turn-rate command (rad/s).

        Returns:
            :class:`StepResult`.
        """
        v, w = self.clamp(v, w)
        h = self.cfg.dt / self.cfg.substeps
        x, y, th = self.pose
        collided = False
        moved = 0.0
        ds_robot = 0.0  # executed forward distance (for odometry)
        dth_total = 0.0
        for _ in range(self.cfg.substeps):
            dth = w * h
            if abs(dth) > 1e-12:
                r = v / w
                dx = r * (math.sin(th + dth) - math.sin(th))
                dy = -r * (math.cos(th + dth) - math.cos(th))
            else:
                dx, dy = v * h * math.cos(th), v * h * math.sin(th)
            nx, ny = x + dx, y + dy
            if (dx or dy) and not self.grid.is_free(nx, ny):
                collided = True
                if abs(dx) >= abs(dy):
                    cands = [(x + dx, y), (x, y + dy)]
                else:
                    cands = [(x, y + dy), (x + dx, y)]
                for cx, cy in cands:
                    if self.grid.is_free(cx, cy):
                        nx, ny = cx, cy
                        break
                else:
                    nx, ny = x, y
            step_len = math.hypot(nx - x, ny - y)
            # Executed forward motion seen by the wheels: projection on the heading (sliding counts partly).
            ds_robot += (nx - x) * math.cos(th + dth / 2) + (ny - y) * math.sin(th + dth / 2)
            moved += step_len
            x, y, th = nx, ny, th + dth
            dth_total += dth
        self.pose = (x, y, float(wrap_angle(th)))
        self.t += self.cfg.dt
        # Wheel odometry: noisy measurement of the executed motion, integrated with the midpoint rule.
        c = self.cfg
        ds_m = (
            ds_robot * (1.0 + c.odom_noise_v * self.rng.standard_normal())
            + c.odom_noise_v_add * c.dt * self.rng.standard_normal()
        )
        dth_m = (
            dth_total * (1.0 + c.odom_noise_w * self.rng.standard_normal())
            + c.odom_noise_w_add * c.dt * self.rng.standard_normal()
        )
        ox, oy, oth = self.odom
        mid = oth + dth_m / 2.0
        self.odom = (ox + ds_m * math.cos(mid), oy + ds_m * math.sin(mid), float(wrap_angle(oth + dth_m)))
        return StepResult(self.pose, self.odom, (v, w), collided, moved)  # type: ignore[arg-type]
