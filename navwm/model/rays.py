"""Dense camera-motion fields for the CDiT world model (paper section 3.4, "F").

The paper turns each candidate action into a dense per-pixel field of the camera motion
(it cites light-field networks, i.e. Plücker rays) that is pooled and fused with the flow-time
embedding for AdaLN. This module makes that field from a relative robot pose:

* `relative_pose_to_camera` maps the target robot pose, given in the current robot frame, to the
  rigid transform of the target camera in the current camera frame.
* `plucker_ray_field` casts the target camera's pixel rays on a coarse grid and writes them as
  Plücker coordinates (d, m = o x d) in the current camera frame: six channels per cell.
* `camera_flow_field` is the optical flow that motion induces under a fronto-parallel plane
  (constant depth) assumption, a cheaper 2-channel alternative.

Frames (GNM conventions, see `navwm.geometry`): robot frame x forward, y left, z up; camera frame
x right, y down, z forward (OpenCV). The camera sits on the robot's vertical axis at the same
height on both poses, so the relative camera motion is a yaw about the camera's -y axis plus a
horizontal translation. Poses are METRES and radians: waypoints in spacing units must be
multiplied by `metric_waypoint_spacing` before they come here.

Pixel convention: continuous pixel coordinates, pixel (i, j) covers [j, j+1) x [i, i+1), so an
image centre principal point is cx = width / 2. A grid cell's ray goes through the cell centre.

Shapes: B poses, gh x gw ray grid.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

from navwm.camera import CameraIntrinsics

# Rotation taking camera-frame coordinates to robot-frame coordinates (columns are the camera
# axes x right, y down, z forward written in the robot frame x forward, y left, z up).
_R_ROBOT_FROM_CAM = ((0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0))


def as_intrinsics(intrinsics: Any) -> CameraIntrinsics:
    """The one intrinsics type (navwm.camera.CameraIntrinsics, also the renderer's) from itself, any
    object with width/height/fx/fy/cx/cy attributes, a mapping with those keys, or a sequence
    (fx, fy, cx, cy, width, height). Width and height must be whole numbers of pixels."""
    if isinstance(intrinsics, CameraIntrinsics):
        return intrinsics
    fields = ("width", "height", "fx", "fy", "cx", "cy")
    if isinstance(intrinsics, Mapping):
        missing = [f for f in fields if f not in intrinsics]
        if missing:
            raise ValueError(f"rays: intrinsics mapping lacks {missing}")
        vals = {f: intrinsics[f] for f in fields}
    elif isinstance(intrinsics, Sequence) and not isinstance(intrinsics, str):
        if len(intrinsics) != 6:
            raise ValueError(f"rays: intrinsics sequence must be (fx, fy, cx, cy, width, height), got {intrinsics!r}")
        fx, fy, cx, cy, w, h = intrinsics
        vals = dict(width=w, height=h, fx=fx, fy=fy, cx=cx, cy=cy)
    else:
        missing = [f for f in fields if not hasattr(intrinsics, f)]
        if missing:
            raise ValueError(f"rays: intrinsics object {type(intrinsics).__name__} lacks attributes {missing}")
        vals = {f: getattr(intrinsics, f) for f in fields}
    for f in ("width", "height"):  # 64.0 pixels is 64; 64.5 is a mistake CameraIntrinsics names
        v = vals[f]
        if isinstance(v, float) and v.is_integer():
            vals[f] = int(v)
    return CameraIntrinsics(**{f: vals[f] if f in ("width", "height") else float(vals[f]) for f in fields})


def _check_rel_pose(rel_pose: torch.Tensor) -> None:
    if not isinstance(rel_pose, torch.Tensor) or rel_pose.ndim != 2 or rel_pose.shape[1] != 3:
        shape = tuple(rel_pose.shape) if isinstance(rel_pose, torch.Tensor) else type(rel_pose).__name__
        raise ValueError(f"rays: rel_pose must be a (B, 3) tensor of (dx, dy, dyaw), got {shape}")
    if not rel_pose.is_floating_point():
        raise ValueError(f"rays: rel_pose must be floating point, got {rel_pose.dtype}")


def _check_grid(grid_hw: tuple[int, int]) -> tuple[int, int]:
    if not isinstance(grid_hw, Sequence) or len(grid_hw) != 2 or any(int(g) != g or g < 1 for g in grid_hw):
        raise ValueError(f"rays: grid_hw must be two positive ints, got {grid_hw!r}")
    return int(grid_hw[0]), int(grid_hw[1])


def relative_pose_to_camera(rel_pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Target camera pose in the current camera frame from the target robot pose.

    rel_pose (B, 3) = (dx, dy, dyaw): target robot pose in the current robot frame, metres/rad.
    Returns (R, t), R (B, 3, 3) and t (B, 3), such that a point X_tgt in target camera
    coordinates is X_cur = R @ X_tgt + t in current camera coordinates (t is the target camera
    centre). Because both cameras share the height and sit on the robot's yaw axis, the height
    cancels and t has no vertical (camera y) component.
    """
    _check_rel_pose(rel_pose)
    dtype, device = rel_pose.dtype, rel_pose.device
    dx, dy, dyaw = rel_pose.unbind(-1)  # (B,) each
    c, s = torch.cos(dyaw), torch.sin(dyaw)  # (B,)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rz = torch.stack(
        [torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1), torch.stack([zero, zero, one], -1)], -2
    )  # (B, 3, 3) robot-frame yaw rotation
    r_rc = torch.tensor(_R_ROBOT_FROM_CAM, dtype=dtype, device=device)  # (3, 3)
    rot = r_rc.T @ rz @ r_rc  # (B, 3, 3): cam_cur <- robot_cur <- robot_tgt <- cam_tgt
    t_robot = torch.stack([dx, dy, zero], -1)  # (B, 3)
    t = t_robot @ r_rc  # (B, 3) = (R_rc^T t_robot) per row
    return rot, t


def pixel_grid_directions(intrinsics: Any, grid_hw: tuple[int, int], *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Unit ray directions (gh, gw, 3) through the centres of a gh x gw grid over the image,
    in the camera's own frame (x right, y down, z forward)."""
    k = as_intrinsics(intrinsics)
    gh, gw = _check_grid(grid_hw)
    u = (torch.arange(gw, dtype=torch.float64, device=device) + 0.5) * (k.width / gw)  # (gw,) pixels
    v = (torch.arange(gh, dtype=torch.float64, device=device) + 0.5) * (k.height / gh)  # (gh,) pixels
    vv, uu = torch.meshgrid(v, u, indexing="ij")  # (gh, gw) each
    d = torch.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, torch.ones_like(uu)], -1)  # (gh, gw, 3)
    return (d / d.norm(dim=-1, keepdim=True)).to(dtype)  # (gh, gw, 3)


def plucker_ray_field(
    rel_pose: torch.Tensor, intrinsics: Any, grid_hw: tuple[int, int], camera_height: float = 0.0
) -> torch.Tensor:
    """Plücker ray field (B, 6, gh, gw) of the target camera, expressed in the current camera frame.

    Channels 0:3 are the unit ray directions d, channels 3:6 the moments m = o x d, where o is the
    target camera centre. Coordinates use the current camera's axes; their origin is the point
    `camera_height` metres below the current camera (the robot's footprint on the ground), so
    with the default 0 the origin is the current camera itself and the identity pose has zero
    moments, while a positive height lets the moments carry where the ground plane is.

    rel_pose (B, 3) metres/radians; intrinsics: see `as_intrinsics`; grid_hw (gh, gw).
    """
    _check_rel_pose(rel_pose)
    if not float(camera_height) >= 0.0:
        raise ValueError(f"rays: camera_height must be >= 0 metres, got {camera_height}")
    rot, t = relative_pose_to_camera(rel_pose)  # (B, 3, 3), (B, 3)
    d_cam = pixel_grid_directions(intrinsics, grid_hw, dtype=rel_pose.dtype, device=rel_pose.device)  # (gh, gw, 3)
    d = torch.einsum("bij,hwj->bhwi", rot, d_cam)  # (B, gh, gw, 3) unit: rotations keep norms
    # The ground point below the current camera is +camera_height along camera y (down).
    ref = t.new_tensor([0.0, float(camera_height), 0.0])  # (3,)
    o = (t - ref)[:, None, None, :].expand_as(d)  # (B, gh, gw, 3)
    m = torch.linalg.cross(o, d, dim=-1)  # (B, gh, gw, 3)
    return torch.cat([d, m], -1).permute(0, 3, 1, 2).contiguous()  # (B, 6, gh, gw)


def camera_flow_field(
    rel_pose: torch.Tensor, intrinsics: Any, grid_hw: tuple[int, int], depth: float = 3.0
) -> torch.Tensor:
    """Backward optical flow (B, 2, gh, gw) induced by the camera motion, in units of image size.

    For each grid cell centre (u, v) of the TARGET image, assume the scene is a fronto-parallel
    plane at `depth` metres in front of the target camera, move that point into the current
    camera and project it: flow = ((u' - u) / width, (v' - v) / height), i.e. where the target
    pixel's content sits in the current image. Points that land behind the current camera are
    clamped to 1 cm depth so the field stays finite (their flow is then large, as it should be).
    """
    _check_rel_pose(rel_pose)
    if not float(depth) > 0.0:
        raise ValueError(f"rays: depth must be > 0 metres, got {depth}")
    k = as_intrinsics(intrinsics)
    gh, gw = _check_grid(grid_hw)
    rot, t = relative_pose_to_camera(rel_pose)  # (B, 3, 3), (B, 3)
    d_cam = pixel_grid_directions(k, (gh, gw), dtype=rel_pose.dtype, device=rel_pose.device)  # (gh, gw, 3)
    x_tgt = d_cam / d_cam[..., 2:3] * float(depth)  # (gh, gw, 3) on the plane z = depth
    x_cur = torch.einsum("bij,hwj->bhwi", rot, x_tgt) + t[:, None, None, :]  # (B, gh, gw, 3)
    z = x_cur[..., 2].clamp_min(0.01)  # (B, gh, gw)
    u_cur = k.fx * x_cur[..., 0] / z + k.cx  # (B, gh, gw) pixels
    v_cur = k.fy * x_cur[..., 1] / z + k.cy  # (B, gh, gw) pixels
    u_tgt = k.fx * x_tgt[..., 0] / x_tgt[..., 2] + k.cx  # (gh, gw) pixels (the cell centres)
    v_tgt = k.fy * x_tgt[..., 1] / x_tgt[..., 2] + k.cy  # (gh, gw)
    flow = torch.stack([(u_cur - u_tgt) / k.width, (v_cur - v_tgt) / k.height], 1)  # (B, 2, gh, gw)
    return flow
