"""The privileged expert: the closed loop's ceiling (issue 14).

It sees the map, not the images: A* on the scene's occupancy grid from the episode's start to its
goal position (`Planner.plan_via_free`, so a start near a wall still gets a path), then a clean
pure pursuit of that path, i.e. the benchmark driver (`navwm.robot.driver`) without its noise:
the nominal step slowed before turns, the driver's collision-checked command choice on the
execution grid (`_safe_command`), and where a wall is too close for that, the recovery
manoeuvres of `navwm.robot.recovery.escape_command` on the scene grid; as a last resort it turns
in place. Whatever SR a policy reaches on the same episodes, under the same contact model and
step budget, this is what a planner with perfect knowledge of the scene reaches.

`relabel_poses` is the same expert as a labeller (issue 14, DAgger-style relabelling of the expert's
own route): from every recorded pose of a drive it simulates the next poses the expert would drive
along that drive's planned path, at the drive's own mean step length. The noisy driver's recorded
future is what a policy sees happen; the expert's is what the route asks for from where the robot
is, which the observation and the goal determine far better (no heading noise, no drifting bias, no
speed jitter, and a return to the route after a drift).

Shapes: poses (3,) world x, y metres and yaw radians; plans (k, 3).
"""

from __future__ import annotations

import math

import numpy as np

from navwm.geometry import wrap_angle
from navwm.robot.driver import DriverConfig, _safe_command
from navwm.robot.kinematics import integrate
from navwm.robot.planner import Planner, dilate
from navwm.robot.recovery import PathFollower, escape_command
from navwm.scenes.scene import OccupancyGrid

EXPLANATION = "privileged expert: A* on the occupancy map, clean pure pursuit (no image)"


class PrivilegedExpert:
    """A* + clean pure pursuit from `start_xy` to `goal_xy` on `grid` (module docstring)."""

    def __init__(self, grid: OccupancyGrid, start_xy: np.ndarray, goal_xy: np.ndarray, cfg: DriverConfig | None = None,
                 step_m: float | None = None, path: np.ndarray | None = None):  # fmt: skip
        """`path` (P, 2): follow this path (e.g. a recorded drive's own plan) instead of planning one."""
        self.cfg = cfg or DriverConfig()
        kin = self.cfg.kinematics
        # The nominal step: the middle of the driver's per-route speed range (~0.25 m at 4 Hz).
        self.step_m = float(np.mean(self.cfg.speed_range)) if step_m is None else float(step_m)
        if not kin.min_step <= self.step_m <= kin.max_step:
            raise ValueError(f"PrivilegedExpert: step_m {self.step_m} outside the kinematic limits [{kin.min_step}, {kin.max_step}]")
        self.grid = grid
        self.exec_grid = dilate(grid, self.cfg.exec_margin_m)
        if path is None:
            self.path = Planner(grid, self.cfg.planner).plan_via_free(np.asarray(start_xy, np.float64), np.asarray(goal_xy, np.float64), grid)
        else:
            self.path = np.asarray(path, np.float64)
            if self.path.ndim != 2 or self.path.shape[1] != 2 or len(self.path) < 2 or not np.isfinite(self.path).all():
                raise ValueError(f"PrivilegedExpert: path must be finite (P >= 2, 2) world metres, got shape {self.path.shape}")
        self.follow = PathFollower(self.path, grid) if self.path is not None else None

    @property
    def has_path(self) -> bool:
        return self.follow is not None

    def _command(self, pose: np.ndarray, alpha: float, chord: float) -> tuple[float, float]:
        cfg, kin = self.cfg, self.cfg.kinematics
        # Slow down for sharp turns as the driver does (minimum step at turn_slowdown_rad off).
        frac = min(1.0, abs(alpha) / cfg.turn_slowdown_rad) if cfg.turn_slowdown_rad > 0 else 0.0
        step = min(self.step_m, kin.max_step - frac * (kin.max_step - kin.min_step))
        w = 2.0 * math.sin(alpha) / max(chord, 1e-6) * step / kin.dt
        cmd = _safe_command(self.exec_grid, pose, step / kin.dt, w, w, cfg)
        if cmd is None:
            cmd = escape_command(self.grid, pose, alpha, chord, cfg)
        if cmd is None:  # boxed in: turn in place towards the target
            cmd = (0.0, math.copysign(kin.max_yaw_rate, alpha if alpha != 0 else 1.0))
        return cmd

    def plan(self, pose: np.ndarray, n: int) -> np.ndarray:
        """The next `n` poses (n, 3) the expert would drive from `pose`, simulated without contact;
        (0, 3) when there is no path. Progress along the path advances by the first step only, so
        the next call starts from wherever the robot really got to."""
        if self.follow is None:
            return np.zeros((0, 3))
        out, p, idx_after_first = [], np.asarray(pose, np.float64).copy(), None
        for i in range(n):
            _, alpha, chord = self.follow.target(p)
            if i == 0:
                idx_after_first = self.follow.idx
            v, w = self._command(p, alpha, chord)
            p = integrate(p, v, w, self.cfg.kinematics.dt)
            p[2] = float(wrap_angle(p[2]))
            out.append(p.copy())
        self.follow.idx = idx_after_first
        return np.stack(out)


def relabel_poses(grid: OccupancyGrid, path: np.ndarray, poses: np.ndarray, horizon: int, cfg: DriverConfig | None = None,
                  step_m: float | None = None) -> np.ndarray:  # fmt: skip
    """The expert's next `horizon` poses from every recorded pose: (T, horizon, 3) world.

    poses (T, 3): a recorded drive along `path` (P, 2), the plan its driver followed. The expert
    (`PrivilegedExpert` on that path) starts at each recorded pose; its progress along the path
    is carried from frame to frame (the recording advances along it), starting from the path point
    nearest the first pose (a later piece of a split drive starts mid-path). `step_m` defaults to
    the drive's mean recorded step, clipped to the kinematic limits, so the labels keep the
    recording's speed, which the context frames show. Once the expert is within the driver's goal
    tolerance of the path's end it stays there (the drive is over)."""
    cfg = cfg or DriverConfig()
    kin = cfg.kinematics
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) < 1 or not np.isfinite(poses).all():
        raise ValueError(f"relabel_poses: poses must be finite (T >= 1, 3), got shape {poses.shape}")
    if horizon < 1:
        raise ValueError(f"relabel_poses: horizon must be >= 1, got {horizon}")
    if step_m is None:
        steps = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
        step_m = float(np.mean(steps)) if len(steps) else float(np.mean(cfg.speed_range))
    step_m = float(np.clip(step_m, kin.min_step, kin.max_step))
    ex = PrivilegedExpert(grid, poses[0, :2], poses[0, :2], cfg, step_m=step_m, path=path)
    ref = ex.follow.ref
    ex.follow.idx = int(np.argmin(np.linalg.norm(ref - poses[0, :2], axis=1)))
    end = ref[-1]
    out = np.empty((len(poses), horizon, 3))
    for i, pose in enumerate(poses):
        plan = ex.plan(pose, horizon)  # advances the progress by its first step only
        # Stay at the end once there (a pursuit of the last point would circle it).
        seq = np.concatenate([pose[None], plan])
        near = np.linalg.norm(seq[:, :2] - end, axis=1) < cfg.goal_tolerance_m
        if near.any():
            j = int(np.argmax(near))
            plan[max(j - 1, 0) :] = seq[j]
        out[i] = plan
    return out
