"""Planar pose geometry shared by data, model, evaluation and app (GNM conventions).

World frame is z-up; a robot pose is (x, y, yaw) with yaw counter-clockwise from +x.
The robot frame has x forward and y left. Waypoints are future positions expressed in the
*current* robot frame and divided by the dataset's `metric_waypoint_spacing`; an action is
the step between consecutive waypoints, a = (dx, dy, dyaw), in the same current frame and
units, with yaw differences wrapped to (-pi, pi]. So `cumsum(actions) == waypoints`.

Shapes: T poses along a trajectory, N future steps.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles (radians) to (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi  # [-pi, pi)
    return np.where(w == -np.pi, np.pi, w)


def rot2(yaw: np.ndarray | float) -> np.ndarray:
    """2x2 rotation matrices for yaw angles: (...,) -> (..., 2, 2)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_local(positions: np.ndarray, yaws: np.ndarray, origin_xy: np.ndarray, origin_yaw: float):
    """Express world poses in the robot frame of `origin`.

    positions (T, 2) metres, yaws (T,) radians -> local positions (T, 2) metres, local yaws (T,).
    """
    d = np.asarray(positions, dtype=np.float64) - np.asarray(origin_xy, dtype=np.float64)
    c, s = np.cos(origin_yaw), np.sin(origin_yaw)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)
    return local, wrap_angle(np.asarray(yaws, dtype=np.float64) - origin_yaw)


def to_local_rows(xy: np.ndarray, yaw: np.ndarray, origin_xy: np.ndarray, origin_yaw: np.ndarray, spacing=1.0) -> np.ndarray:
    """`to_local` with one origin per row: poses (B, 2) / (B,) in the robot frames of origins (B, 2) /
    (B,) -> (B, 3) float32 x, y (divided by `spacing`, a scalar or (B,)), yaw wrapped."""
    d = np.asarray(xy, np.float64) - np.asarray(origin_xy, np.float64)  # (B, 2)
    c, s = np.cos(origin_yaw), np.sin(origin_yaw)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1) / np.reshape(np.asarray(spacing, np.float64), (-1, 1))
    return np.concatenate([local, wrap_angle(np.asarray(yaw, np.float64) - origin_yaw)[:, None]], 1).astype(np.float32)


def to_world(local_xy: np.ndarray, local_yaw: np.ndarray, origin_xy: np.ndarray, origin_yaw: float):
    """Inverse of `to_local`: (T, 2), (T,) in the origin's frame -> world (T, 2), (T,)."""
    local_xy = np.asarray(local_xy, dtype=np.float64)
    c, s = np.cos(origin_yaw), np.sin(origin_yaw)
    world = np.stack(
        [c * local_xy[:, 0] - s * local_xy[:, 1], s * local_xy[:, 0] + c * local_xy[:, 1]], axis=-1
    ) + np.asarray(origin_xy, dtype=np.float64)
    return world, wrap_angle(np.asarray(local_yaw, dtype=np.float64) + origin_yaw)


def future_waypoints(positions: np.ndarray, yaws: np.ndarray, t: int, n: int, spacing: float) -> np.ndarray:
    """Waypoints (n, 3) = (x, y, yaw) of poses t+1..t+n in the frame of pose t; x, y in spacing units.

    positions (T, 2), yaws (T,); requires t + n < T.
    """
    if t + n >= len(positions):
        raise ValueError(f"future_waypoints: t={t} + n={n} runs past a trajectory of {len(positions)} poses")
    xy, yaw = to_local(positions[t + 1 : t + 1 + n], yaws[t + 1 : t + 1 + n], positions[t], float(yaws[t]))
    return np.concatenate([xy / spacing, yaw[:, None]], axis=-1)


def expert_waypoints(expert: np.ndarray, positions: np.ndarray, yaws: np.ndarray, t: int, n: int, spacing: float) -> np.ndarray:
    """Waypoints (n, 3) of the expert's next n poses from pose t (expert (T, H, 3) world, the data's
    expert.npz) in the frame of pose t; x, y in spacing units, as `future_waypoints` gives the recorded ones."""
    if n > expert.shape[1]:
        raise ValueError(f"expert_waypoints: the expert labels hold {expert.shape[1]} poses per frame, the model's horizon is {n}")
    xy, yaw = to_local(expert[t, :n, :2], expert[t, :n, 2], positions[t], float(yaws[t]))
    return np.concatenate([xy / spacing, yaw[:, None]], axis=-1)


def waypoints_to_actions(waypoints: np.ndarray) -> np.ndarray:
    """Per-step actions (n, 3) from waypoints (n, 3): a_k = w_k - w_{k-1} with w_0 = 0, yaw wrapped."""
    w = np.asarray(waypoints, dtype=np.float64)
    prev = np.concatenate([np.zeros_like(w[:1]), w[:-1]], axis=0)
    a = w - prev
    a[:, 2] = wrap_angle(a[:, 2])
    return a


def actions_to_waypoints(actions: np.ndarray) -> np.ndarray:
    """Inverse of `waypoints_to_actions`: cumulative sum, yaw wrapped. (n, 3) -> (n, 3)."""
    w = np.cumsum(np.asarray(actions, dtype=np.float64), axis=0)
    w[:, 2] = wrap_angle(w[:, 2])
    return w


def forward_progress(positions: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """Forward progress of each step (T-1,) metres: dx*cos(yaw_prev) + dy*sin(yaw_prev).

    Upstream GNM processing splits trajectories where this is below 1e-5 (backward or standing).
    """
    d = np.diff(np.asarray(positions, dtype=np.float64), axis=0)
    y = np.asarray(yaws, dtype=np.float64)[:-1]
    return d[:, 0] * np.cos(y) + d[:, 1] * np.sin(y)
