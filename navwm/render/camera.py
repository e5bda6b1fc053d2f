"""Pinhole camera of the benchmark robot (DESIGN.md section 2: "rendered by ray casting").

Conventions (fixed for the whole project, see `navwm.constants`):

* World z-up, metres. A robot pose is (x, y, yaw), yaw counter-clockwise from +x.
* The camera sits at (x, y, camera_height) and looks along yaw with a horizontal optical
  axis and no roll.
* Camera frame = OpenCV: x right, y down, z forward (the optical axis). Image row 0 is the
  top, column 0 the left; the robot's +y side appears on the image left.
* Pixel (row r, col c) has its centre at image coordinates (u, v) = (c + 0.5, r + 0.5), so
  with `cx = W / 2` the optical axis passes exactly through the image centre.

Shapes: B poses, H x W pixels, P = H * W rays per pose, N arbitrary points.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from navwm.camera import CameraIntrinsics  # the one intrinsics type (re-exported here for navwm.render)

__all__ = ["CameraIntrinsics", "camera_axes", "camera_rays", "pose_rays", "project_points"]


def camera_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """Unit ray directions in the camera frame (x right, y down, z forward), row-major.

    -> (P, 3) float32 with P = H * W; ray p = r * W + c goes through the centre of pixel (r, c).
    The array is cached per intrinsics and read-only.
    """
    return _camera_rays_cached(intrinsics)


@functools.lru_cache(maxsize=16)
def _camera_rays_cached(k: CameraIntrinsics) -> np.ndarray:
    u = (np.arange(k.width, dtype=np.float64) + 0.5 - k.cx) / k.fx  # (W,)
    v = (np.arange(k.height, dtype=np.float64) + 0.5 - k.cy) / k.fy  # (H,)
    uu, vv = np.meshgrid(u, v)  # (H, W) each
    d = np.stack([uu, vv, np.ones_like(uu)], axis=-1).reshape(-1, 3)  # (P, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d.astype(np.float32)
    d.flags.writeable = False
    return d


def _as_poses(poses) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"poses must have shape (B, 3) or (3,) = (x, y, yaw), got {np.shape(poses)}")
    if not np.all(np.isfinite(p)):
        raise ValueError("poses contain non-finite values")
    return p


def camera_axes(yaw: np.ndarray) -> np.ndarray:
    """World-from-camera rotations for yaws (B,) -> (B, 3, 3); columns = camera x, y, z in world.

    Camera x (right) = robot -y, camera y (down) = world -z, camera z (forward) = robot +x.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    z = np.zeros_like(c)
    right = np.stack([s, -c, z], axis=-1)  # (B, 3)
    down = np.stack([z, z, z - 1.0], axis=-1)  # (B, 3)
    fwd = np.stack([c, s, z], axis=-1)  # (B, 3)
    return np.stack([right, down, fwd], axis=-1)  # (B, 3, 3)


def pose_rays(poses, intrinsics: CameraIntrinsics, camera_height: float) -> tuple[np.ndarray, np.ndarray]:
    """World rays for robot poses.

    poses (B, 3) or (3,) world (x, y, yaw) -> origins (B, 3) float32, directions (B, P, 3) float32
    (unit length). The z-depth of a hit at distance t along ray p is `t * camera_rays(k)[p, 2]`.
    """
    p = _as_poses(poses)  # (B, 3)
    if not math.isfinite(camera_height) or camera_height <= 0:
        raise ValueError(f"camera_height={camera_height!r} must be a positive number of metres")
    d_cam = camera_rays(intrinsics)  # (P, 3)
    c = np.cos(p[:, 2]).astype(np.float32)[:, None]  # (B, 1)
    s = np.sin(p[:, 2]).astype(np.float32)[:, None]
    dx, dy, dz = d_cam[:, 0], d_cam[:, 1], d_cam[:, 2]  # (P,) right, down, forward
    # world = right * dx + down * dy + forward * dz with the axes of `camera_axes` (rotation about z only).
    dirs = np.empty((len(p), len(d_cam), 3), np.float32)  # (B, P, 3)
    dirs[..., 0] = s * dx + c * dz
    dirs[..., 1] = -c * dx + s * dz
    dirs[..., 2] = -dy
    origins = np.concatenate([p[:, :2], np.full((len(p), 1), camera_height)], axis=1).astype(np.float32)
    return origins, dirs


def project_points(points, pose, intrinsics: CameraIntrinsics, camera_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into the image of one pose.

    points (N, 3) world metres, pose (3,) -> pixel coordinates (N, 2) float64 as (u, v) with
    u = column + 0.5 and v = row + 0.5 at pixel centres, and z-depth (N,) metres (<= 0 behind).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = _as_poses(pose)[0]
    rot = camera_axes(p[None, 2])[0]  # (3, 3) world-from-camera
    rel = pts - np.array([p[0], p[1], camera_height])  # (N, 3)
    cam = rel @ rot  # (N, 3) camera frame
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.fx * cam[:, 0] / z + intrinsics.cx
        v = intrinsics.fy * cam[:, 1] / z + intrinsics.cy
    return np.stack([u, v], axis=-1), z
