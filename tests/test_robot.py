"""Robot: unicycle kinematics, A* planner, route driving (collision-free, filtered, turning)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navwm.constants import MIN_FORWARD_PROGRESS_M, MIN_TRAJ_LEN
from navwm.geometry import forward_progress, wrap_angle
from navwm.robot.driver import DriverConfig, Route, drive_route, split_by_progress
from navwm.robot.kinematics import KinematicsConfig, arc_points, integrate
from navwm.robot.planner import Planner, astar, chaikin, path_length, polyline_free, shortcut
from navwm.scenes.builder import BuilderConfig, SceneBuilder
from navwm.scenes.scene import Material, OccupancyGrid

SIZE = 22.0
RADIUS = 0.3


def _mat(name: str) -> Material:
    return Material(name, "checker", (0.6, 0.6, 0.6), (0.3, 0.3, 0.3), 0.5)


@pytest.fixture(scope="module")
def box_world():
    """A 22 x 22 m walled room with furniture boxes; returns (scene, raw boxes [(lo_xy, hi_xy)])."""
    rng = np.random.default_rng(7)
    b = SceneBuilder("robot-test", 0, BuilderConfig(robot_radius=RADIUS))
    b.add_quad((0.0, 0.0), (SIZE, SIZE), 0.0, "floor", _mat("floor"))
    boxes = []
    t = 0.2
    for lo, hi in (((0, 0), (SIZE, t)), ((0, SIZE - t), (SIZE, SIZE)), ((0, 0), (t, SIZE)), ((SIZE - t, 0), (SIZE, SIZE))):
        b.add_box_bounds((*lo, 0.0), (*hi, 2.0), "wall", _mat("wall"))
        boxes.append((np.array(lo, float), np.array(hi, float)))
    # A long wall with two gaps (alternative routes) and scattered furniture.
    for lo, hi in (((4.0, 10.8), (9.0, 11.2)), ((11.0, 10.8), (16.0, 11.2))):
        b.add_box_bounds((*lo, 0.0), (*hi, 2.0), "wall", _mat("wall"))
        boxes.append((np.array(lo), np.array(hi)))
    for _ in range(9):
        c = rng.uniform(2.5, SIZE - 2.5, 2)
        if abs(c[1] - 11.0) < 2.5:
            continue
        h = rng.uniform(0.3, 1.0, 2)
        b.add_box_bounds((*(c - h), 0.0), (*(c + h), 0.8), "furniture", _mat("wood"))
        boxes.append((c - h, c + h))
    b.set_bounds((0.0, 0.0), (SIZE, SIZE))
    return b.build(), boxes


@pytest.fixture(scope="module")
def drives(box_world):
    scene, _ = box_world
    cfg = DriverConfig()
    planner = Planner(scene.occupancy, cfg.planner)
    rng = np.random.default_rng(123)
    return [drive_route(scene, rng, cfg, planner) for _ in range(8)]


def _rect_distance(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    d = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)  # (n, 2)
    return np.linalg.norm(d, axis=1)


def _swept(route: Route, n: int = 12) -> np.ndarray:
    """Points along the executed arcs between consecutive poses (reconstructed exactly)."""
    pts = []
    dt = 1.0
    for i in range(len(route) - 1):
        chord = float(np.linalg.norm(route.positions[i + 1] - route.positions[i]))
        dyaw = float(wrap_angle(route.yaws[i + 1] - route.yaws[i]))
        arc = chord / np.sinc(dyaw / (2 * np.pi))
        pose = np.array([*route.positions[i], route.yaws[i]])
        pts.append(arc_points(pose, arc / dt, dyaw / dt, dt, n))
    return np.concatenate(pts)


# ------------------------------------------------------------------------------ kinematics


def test_integrate_straight_and_arc():
    p = integrate(np.array([1.0, 2.0, math.pi / 2]), 1.0, 0.0, 0.25)
    torch.testing.assert_close(torch.from_numpy(p), torch.tensor([1.0, 2.25, math.pi / 2], dtype=torch.float64))
    # Quarter circle of radius 1 in one step: (0,0,0) -> (1,1,pi/2).
    p = integrate(np.zeros(3), 1.0, 1.0, math.pi / 2)
    torch.testing.assert_close(torch.from_numpy(p), torch.tensor([1.0, 1.0, math.pi / 2], dtype=torch.float64))
    # arc_points end where integrate ends and stay on the circle.
    pts = arc_points(np.zeros(3), 1.0, 1.0, math.pi / 2, 8)
    torch.testing.assert_close(torch.from_numpy(np.linalg.norm(pts - [0.0, 1.0], axis=1)),
                               torch.ones(9, dtype=torch.float64))  # fmt: skip


def test_kinematics_config_validation():
    cfg = KinematicsConfig()
    assert cfg.dt == 0.25 and cfg.min_step == pytest.approx(0.15) and cfg.max_step == pytest.approx(0.35)
    with pytest.raises(ValueError, match="min_speed"):
        KinematicsConfig(min_speed=2.0, max_speed=1.0)
    with pytest.raises(ValueError, match="speed_range"):
        DriverConfig(speed_range=(0.1, 0.3))


# ------------------------------------------------------------------------------ planner


def test_astar_optimal_and_no_corner_cutting():
    blocked = np.zeros((7, 7), bool)
    blocked[1:6, 3] = True  # wall with openings at rows 0 and 6
    path = astar(blocked, (3, 0), (3, 6))
    assert tuple(path[0]) == (3, 0) and tuple(path[-1]) == (3, 6)
    assert not blocked[path[:, 0], path[:, 1]].any()
    steps = np.abs(np.diff(path, axis=0))
    assert steps.max() == 1
    cost = float(np.where(steps.sum(1) == 2, math.sqrt(2), 1.0).sum())
    # Optimum through the opening (0, 3): the diagonal (1,2)->(0,3) would cut the blocked corner
    # (1,3), so the path is (3,0) -> (0,2): 2 diagonals + 1 straight, (0,2) -> (0,4): 2 straight,
    # (0,4) -> (3,6): 2 diagonals + 1 straight.
    assert cost == pytest.approx(4 * math.sqrt(2) + 4.0)
    # Diagonal squeezing between two blocked cells is not allowed.
    b2 = np.zeros((2, 2), bool)
    b2[0, 1] = b2[1, 0] = True
    assert astar(b2, (0, 0), (1, 1)) is None
    blocked[:, 3] = True
    assert astar(blocked, (3, 0), (3, 6)) is None


def test_shortcut_and_chaikin_keep_ends_and_free_space():
    occ = np.zeros((60, 60), bool)
    occ[20:40, 20:40] = True
    grid = OccupancyGrid(occ, np.zeros(2), 0.1)
    pts = np.array([[1.0, 3.0], [1.5, 1.5], [3.0, 1.0], [4.5, 1.5], [5.0, 3.0]])
    s = shortcut(grid, pts, 0.02)
    assert len(s) < len(pts) and np.allclose(s[0], pts[0]) and np.allclose(s[-1], pts[-1])
    assert polyline_free(grid, s, 0.02)
    c = chaikin(pts)
    assert len(c) == 2 * len(pts) - 2 and np.allclose(c[0], pts[0]) and np.allclose(c[-1], pts[-1])
    assert path_length(c) < path_length(pts)


def test_planner_path_collision_free(box_world):
    scene, _ = box_world
    planner = Planner(scene.occupancy)
    path = planner.plan(np.array([3.0, 3.0]), np.array([19.0, 19.0]))
    assert path is not None
    assert np.allclose(path[0], [3.0, 3.0]) and np.allclose(path[-1], [19.0, 19.0])
    assert polyline_free(planner.plan_grid, path, 0.02)
    assert path_length(path) >= math.hypot(16, 16)


# ------------------------------------------------------------------------------ driving


def test_filter_splits_backward_and_standing_steps():
    # 0..4 forward, 4->5 backward, 5..6 forward (piece of 2: dropped), 6->7 standing, 7..11 forward.
    x = [0.0, 0.2, 0.4, 0.6, 0.8, 0.7, 0.9, 0.9, 1.1, 1.3, 1.5, 1.7]
    pos = np.stack([x, np.zeros(len(x))], 1)
    yaw = np.zeros(len(x))
    pieces = split_by_progress(pos, yaw)
    assert pieces == [(0, 5), (7, 12)]
    for a, b in pieces:
        assert b - a >= MIN_TRAJ_LEN
        assert (forward_progress(pos[a:b], yaw[a:b]) >= MIN_FORWARD_PROGRESS_M).all()


def test_routes_never_hit_obstacles(box_world, drives):
    scene, boxes = box_world
    n_routes = 0
    for pieces in drives:
        for r in pieces:
            n_routes += 1
            pts = _swept(r)
            assert scene.occupancy.is_free(pts).all(), "a step crosses a blocked (inflated) cell"
            # Against the raw, un-inflated geometry: the robot's disc (radius 0.3 m) never overlaps
            # a box; tolerance 1e-9 m (exact geometry, no grid involved).
            dmin = min(_rect_distance(pts, lo, hi).min() for lo, hi in boxes)
            assert dmin >= RADIUS - 1e-9, f"robot disc overlaps an obstacle (clearance {dmin:.3f} m)"
    assert n_routes >= 8


def test_routes_filtered_long_and_goal_directed(drives):
    kin = KinematicsConfig()
    total = 0
    for pieces in drives:
        assert pieces, "a drive produced no trajectory"
        for r in pieces:
            assert len(r) >= MIN_TRAJ_LEN
            assert (forward_progress(r.positions, r.yaws) >= MIN_FORWARD_PROGRESS_M).all()
            steps = np.linalg.norm(np.diff(r.positions, axis=0), axis=1)
            # Chords of arcs are at most ~1% shorter than the arc length.
            assert steps.min() >= 0.99 * kin.min_step and steps.max() <= kin.max_step + 1e-9
            assert (np.abs(wrap_angle(np.diff(r.yaws))) <= kin.max_dyaw + 1e-9).all()
            assert path_length(r.path) >= DriverConfig().min_path_m
            total += len(r)
    # Goal-directed routes of >= 15 m at ~0.25 m/step: on average far more than 40 frames.
    assert total / len(drives) > 40


def test_routes_turn_both_ways(drives):
    dyaw = np.concatenate([wrap_angle(np.diff(r.yaws)) for pieces in drives for r in pieces])
    assert (dyaw > 0.1).sum() >= 5 and (dyaw < -0.1).sum() >= 5
    # Real turns, not jitter: net heading change over 12-step (3 s) windows beyond 30 degrees in
    # both directions, several times.
    nets = []
    for pieces in drives:
        for r in pieces:
            d = wrap_angle(np.diff(r.yaws))
            if len(d) >= 12:
                nets.append(np.convolve(d, np.ones(12), "valid")[::6])  # half-overlapping windows
    nets = np.concatenate(nets)
    assert (nets > math.pi / 6).sum() >= 3 and (nets < -math.pi / 6).sum() >= 3


def test_drive_is_deterministic(box_world):
    scene, _ = box_world
    a = drive_route(scene, np.random.default_rng(5))
    b = drive_route(scene, np.random.default_rng(5))
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.positions, y.positions)
        np.testing.assert_array_equal(x.yaws, y.yaws)


def test_drive_without_long_routes_raises():
    occ = np.ones((40, 40), bool)
    occ[5:35, 5:35] = False  # 3 m room: no 15 m path
    from navwm.scenes.scene import Scene
    import trimesh

    scene = Scene("tiny", 0, trimesh.Trimesh(), np.zeros(0, np.uint8), np.zeros(0, np.int32), [],
                  OccupancyGrid(occ, np.zeros(2), 0.1), 0.3, 0.5, True)  # fmt: skip
    with pytest.raises(ValueError, match="tiny-0"):
        drive_route(scene, np.random.default_rng(0), DriverConfig(max_tries=5))


def test_expert_relabelling_returns_to_the_route_at_the_drives_speed_and_stops_at_its_end():
    """navwm.robot.expert.relabel_poses (issue 14): from a recorded pose that drifted off the
    planned path the expert's labels head back to it, advance about the drive's step per step,
    and hold still once the path's end is reached; bad input is refused."""
    from navwm.robot.expert import relabel_poses

    occ = np.zeros((80, 200), bool)  # 4 m x 10 m at 5 cm, walls round the border
    occ[[0, -1], :] = True
    occ[:, [0, -1]] = True
    grid = OccupancyGrid(occ, np.zeros(2), 0.05)
    path = np.stack([np.linspace(1.0, 9.0, 33), np.full(33, 2.0)], 1)
    poses = np.array([[1.0, 2.0, 0.0], [3.0, 2.5, 0.3], [8.9, 2.0, 0.0]])
    out = relabel_poses(grid, path, poses, 4, step_m=0.25)
    assert out.shape == (3, 4, 3) and np.isfinite(out).all()
    steps = np.linalg.norm(np.diff(np.concatenate([poses[:1, :2], out[0, :, :2]]), axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.25, atol=0.02)  # on the path: the drive's step, straight on
    np.testing.assert_allclose(out[0, :, 1], 2.0, atol=0.02)
    assert abs(out[1, -1, 1] - 2.0) < 0.5 - 0.1 and out[1, -1, 2] < 0.3  # drifted 0.5 m off: turning back
    assert np.ptp(out[2], axis=0).max() == 0.0 and np.linalg.norm(out[2, 0, :2] - path[-1]) < 0.4  # at the end: holds
    for bad in (np.full((2, 3), np.nan), np.zeros((2, 2))):
        with pytest.raises(ValueError, match="poses"):
            relabel_poses(grid, path, bad, 4)
    with pytest.raises(ValueError, match="horizon"):
        relabel_poses(grid, path, poses, 0)
    with pytest.raises(ValueError, match="path"):
        relabel_poses(grid, path[:1], poses, 4)
