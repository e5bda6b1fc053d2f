"""Unicycle kinematics of the benchmark robot (DESIGN.md section 2).

The robot is a differential-drive ground vehicle controlled at `navwm.constants.CONTROL_HZ`
(4 Hz, like the GNM datasets). A control is (v, w): forward speed (m/s) and yaw rate (rad/s),
held constant over one control period dt, so one step moves along a circular arc. Integrating
the arc exactly (instead of Euler) keeps the recorded poses consistent with the yaw, which the
GNM forward-progress filter relies on.

Shapes: B independent robots (or one pose (3,)), poses are (x, y, yaw) in world metres/radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navwm.constants import CONTROL_HZ
from navwm.geometry import wrap_angle


@dataclass(frozen=True)
class KinematicsConfig:
    """Limits of the robot; speeds in m/s, yaw rate in rad/s, at `hz` control steps per second."""

    hz: float = CONTROL_HZ
    min_speed: float = 0.6  # 0.15 m per step at 4 Hz: the robot never stands still
    max_speed: float = 1.4  # 0.35 m per step at 4 Hz
    max_yaw_rate: float = 1.6  # rad/s, 0.4 rad per step at 4 Hz

    def __post_init__(self) -> None:
        if not (np.isfinite(self.hz) and self.hz > 0):
            raise ValueError(f"KinematicsConfig.hz must be positive, got {self.hz}")
        if not (0.0 <= self.min_speed <= self.max_speed):
            raise ValueError(
                f"KinematicsConfig needs 0 <= min_speed <= max_speed, got {self.min_speed}, {self.max_speed}"
            )
        if not self.max_yaw_rate > 0:
            raise ValueError(f"KinematicsConfig.max_yaw_rate must be positive, got {self.max_yaw_rate}")

    @property
    def dt(self) -> float:
        return 1.0 / self.hz

    @property
    def min_step(self) -> float:
        """Shortest step length (metres per control period)."""
        return self.min_speed * self.dt

    @property
    def max_step(self) -> float:
        """Longest step length (metres per control period)."""
        return self.max_speed * self.dt

    @property
    def max_dyaw(self) -> float:
        """Largest heading change per control period (radians)."""
        return self.max_yaw_rate * self.dt


def integrate(pose: np.ndarray, v: np.ndarray | float, w: np.ndarray | float, dt: float) -> np.ndarray:
    """Exact unicycle arc: pose (..., 3) with (v, w) held for dt -> next pose (..., 3).

    For |w| -> 0 the arc formula is replaced by its straight-line limit to avoid 0/0.
    """
    pose = np.asarray(pose, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    x, y, yaw = pose[..., 0], pose[..., 1], pose[..., 2]
    dyaw = w * dt
    dist = v * dt
    # Chord length and direction of a circular arc: the chord points along yaw + dyaw/2 and its
    # length is dist * sinc(dyaw/2) (np.sinc is sin(pi x)/(pi x)).
    chord = dist * np.sinc(dyaw / (2.0 * np.pi))
    heading = yaw + 0.5 * dyaw
    out = np.stack([x + chord * np.cos(heading), y + chord * np.sin(heading), wrap_angle(yaw + dyaw)], axis=-1)
    return out


def arc_points(pose: np.ndarray, v: float, w: float, dt: float, n: int) -> np.ndarray:
    """Positions (n + 1, 2) sampled uniformly in time along one control step, both ends included.

    Used for collision checking the swept path of a step, not only its endpoint.
    """
    ts = np.linspace(0.0, dt, n + 1)  # (n+1,)
    # Per-sample durations: integrating (v*t, w*t) for one unit of time equals (v, w) for t.
    poses = integrate(np.broadcast_to(np.asarray(pose, dtype=np.float64), (n + 1, 3)), v * ts, w * ts, 1.0)
    return poses[:, :2]
