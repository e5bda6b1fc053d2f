"""Pose conventions (DESIGN.md section 2): robot frame x forward / y left, yaw CCW, wrapping."""

import numpy as np
import pytest

from navwm import geometry as g


def test_wrap_angle_range_and_pi():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi + 1e-9, 2 * np.pi, 7.0])
    w = g.wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(w[[1, 2, 3]], np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-9)


def test_to_local_known_case_and_inverse():
    # Robot at (1, 2) facing +y: a point 1 m further along +y is 1 m straight ahead (x forward),
    # a point at smaller x is to the robot's left (+y local).
    pts = np.array([[1.0, 3.0], [0.0, 2.0]])
    local, yaw = g.to_local(pts, np.array([np.pi / 2, np.pi]), np.array([1.0, 2.0]), np.pi / 2)
    np.testing.assert_allclose(local, [[1.0, 0.0], [0.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(yaw, [0.0, np.pi / 2], atol=1e-12)
    back, back_yaw = g.to_world(local, yaw, np.array([1.0, 2.0]), np.pi / 2)
    np.testing.assert_allclose(back, pts, atol=1e-12)
    np.testing.assert_allclose(back_yaw, g.wrap_angle([np.pi / 2, np.pi]), atol=1e-12)


def test_waypoints_actions_roundtrip_and_units():
    rng = np.random.default_rng(0)
    yaw = np.cumsum(rng.uniform(-0.3, 0.3, 12))
    pos = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], -1), 0)
    wp = g.future_waypoints(pos, yaw, t=3, n=5, spacing=0.25)
    assert wp.shape == (5, 3)
    # One step of 0.25 m is one spacing unit.
    np.testing.assert_allclose(np.linalg.norm(wp[0, :2]), 1.0, atol=1e-9)
    act = g.waypoints_to_actions(wp)
    np.testing.assert_allclose(g.actions_to_waypoints(act), wp, atol=1e-12)
    with pytest.raises(ValueError, match="runs past"):
        g.future_waypoints(pos, yaw, t=8, n=5, spacing=0.25)


def test_forward_progress_flags_backward_and_standing():
    pos = np.array([[0, 0], [1, 0], [1, 0], [0.5, 0]], dtype=float)
    yaw = np.zeros(4)
    fp = g.forward_progress(pos, yaw)
    np.testing.assert_allclose(fp, [1.0, 0.0, -0.5])
