"""Tests for navwm.model.rays: Plücker ray fields of the target camera in the current frame."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from navwm.camera import CameraIntrinsics
from navwm.model.rays import (
    as_intrinsics,
    camera_flow_field,
    pixel_grid_directions,
    plucker_ray_field,
    relative_pose_to_camera,
)

K = CameraIntrinsics(width=64, height=48, fx=40.0, fy=40.0, cx=32.0, cy=24.0)
TOL = dict(atol=1e-6, rtol=1e-6)


def _pose(*rows):
    return torch.tensor(rows, dtype=torch.float64)


def test_identity_pose_gives_own_rays_with_zero_moment():
    f = plucker_ray_field(_pose([0.0, 0.0, 0.0]), K, (6, 8))  # (1, 6, 6, 8)
    assert f.shape == (1, 6, 6, 8)
    own = pixel_grid_directions(K, (6, 8), dtype=torch.float64).permute(2, 0, 1)  # (3, 6, 8)
    torch.testing.assert_close(f[0, :3], own, **TOL)
    torch.testing.assert_close(f[0, 3:], torch.zeros_like(own), **TOL)
    # Cell (i, j) centre ray: ((j + 0.5) * 8 - cx) / fx etc., here checked for the corner cell.
    d = torch.tensor([(4.0 - 32.0) / 40.0, (4.0 - 24.0) / 40.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(f[0, :3, 0, 0], d / d.norm(), **TOL)


def test_directions_are_unit_norm():
    g = torch.Generator().manual_seed(0)
    pose = torch.randn(5, 3, generator=g, dtype=torch.float64)
    f = plucker_ray_field(pose, K, (4, 4), camera_height=0.5)
    torch.testing.assert_close(f[:, :3].norm(dim=1), torch.ones(5, 4, 4, dtype=torch.float64), **TOL)
    # Plücker constraint: the moment is orthogonal to the direction.
    torch.testing.assert_close((f[:, :3] * f[:, 3:]).sum(1), torch.zeros(5, 4, 4, dtype=torch.float64), **TOL)


def test_pure_yaw_rotates_directions_and_keeps_moments_zero():
    yaw = 0.4
    f = plucker_ray_field(_pose([0.0, 0.0, yaw]), K, (6, 8))
    own = pixel_grid_directions(K, (6, 8), dtype=torch.float64)  # (6, 8, 3)
    # A left turn (positive yaw) is a rotation about the camera's up axis (-y):
    # x' = x cos + z (-sin), z' = x sin + z cos.
    c, s = math.cos(yaw), math.sin(yaw)
    rot = torch.tensor([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]], dtype=torch.float64)
    expect = torch.einsum("ij,hwj->ihw", rot, own)  # (3, 6, 8)
    torch.testing.assert_close(f[0, :3], expect, **TOL)
    torch.testing.assert_close(f[0, 3:], torch.zeros_like(expect), **TOL)
    # The optical axis of the target camera now points left (negative camera x).
    fwd = relative_pose_to_camera(_pose([0.0, 0.0, yaw]))[0][0] @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(fwd, torch.tensor([-s, 0.0, c], dtype=torch.float64), **TOL)


def test_translation_moments_equal_origin_cross_direction():
    dx, dy = 0.7, 0.2
    f = plucker_ray_field(_pose([dx, dy, 0.0]), K, (3, 5))
    d = f[0, :3]  # (3, 3, 5)
    own = pixel_grid_directions(K, (3, 5), dtype=torch.float64).permute(2, 0, 1)
    torch.testing.assert_close(d, own, **TOL)  # pure translation keeps directions
    # Robot forward dx is camera +z, robot left dy is camera -x.
    o = torch.tensor([-dy, 0.0, dx], dtype=torch.float64)
    expect = torch.linalg.cross(o[:, None, None].expand_as(d), d, dim=0)
    torch.testing.assert_close(f[0, 3:], expect, **TOL)
    # Explicit components for the forward-only part: o = (0, 0, dx) -> m = (-dx * d_y, dx * d_x, 0).
    g = plucker_ray_field(_pose([dx, 0.0, 0.0]), K, (3, 5))[0]
    torch.testing.assert_close(g[3], -dx * g[1], **TOL)
    torch.testing.assert_close(g[4], dx * g[0], **TOL)
    torch.testing.assert_close(g[5], torch.zeros_like(g[5]), **TOL)


def test_camera_height_moves_the_reference_point():
    h = 0.8
    f = plucker_ray_field(_pose([0.0, 0.0, 0.0]), K, (2, 2), camera_height=h)[0]
    d = f[:3]
    o = torch.tensor([0.0, -h, 0.0], dtype=torch.float64)  # the camera is h above the origin
    torch.testing.assert_close(f[3:], torch.linalg.cross(o[:, None, None].expand_as(d), d, dim=0), **TOL)


def test_intrinsics_forms_agree_and_bad_input_raises():
    pose = _pose([0.3, -0.1, 0.2])
    a = plucker_ray_field(pose, K, (4, 4))
    b = plucker_ray_field(pose, (40.0, 40.0, 32.0, 24.0, 64.0, 48.0), (4, 4))
    c = plucker_ray_field(pose, SimpleNamespace(width=64, height=48, fx=40, fy=40, cx=32, cy=24), (4, 4))
    d = plucker_ray_field(pose, dict(width=64, height=48, fx=40, fy=40, cx=32, cy=24), (4, 4))
    for other in (b, c, d):
        torch.testing.assert_close(other, a, atol=0.0, rtol=0.0)
    with pytest.raises(ValueError, match="rel_pose"):
        plucker_ray_field(torch.zeros(3), K, (4, 4))
    with pytest.raises(ValueError, match="lacks"):
        as_intrinsics(SimpleNamespace(width=64, height=48))
    with pytest.raises(ValueError, match="fx"):
        CameraIntrinsics(width=64, height=48, fx=0.0, fy=1.0, cx=0.0, cy=0.0)
    with pytest.raises(ValueError, match="grid_hw"):
        plucker_ray_field(pose, K, (0, 4))


def test_flow_field_zero_for_identity_and_sign_for_yaw():
    flow0 = camera_flow_field(_pose([0.0, 0.0, 0.0]), K, (4, 4))
    torch.testing.assert_close(flow0, torch.zeros(1, 2, 4, 4, dtype=torch.float64), **TOL)
    # Turning left: target pixels' content sits further LEFT in the current image (u' < u).
    flow = camera_flow_field(_pose([0.0, 0.0, 0.2]), K, (4, 4))
    assert flow.shape == (1, 2, 4, 4)
    assert bool((flow[0, 0] < 0).all())
    # Moving forward: content seen at the target image centre-right lies closer to the centre now.
    fwd = camera_flow_field(_pose([1.0, 0.0, 0.0]), K, (4, 4), depth=3.0)
    assert bool((fwd[0, 0, :, 2:] < 0).all()) and bool((fwd[0, 0, :, :2] > 0).all())
