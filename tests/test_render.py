"""Renderer tests: analytic depth of known planes, semantic footprint of a known box, sky
misses, yaw consistency, arbitrary-ray casting and camera validation (navwm.render)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navwm.constants import CLASS_ID
from navwm.render import CameraIntrinsics, Renderer, camera_rays, pose_rays, project_points
from navwm.scenes import Material, SceneBuilder

FLOOR = Material("floor", "checker", (0.6, 0.6, 0.6), (0.3, 0.3, 0.3), 0.5)
WALL = Material("wall", "brick", (0.7, 0.3, 0.2), (0.8, 0.8, 0.8), 0.25)
BOX = Material("box", "noise", (0.5, 0.4, 0.2), (0.3, 0.2, 0.1), 0.2)
CAM_H = 0.5
K = CameraIntrinsics.from_fov(40, 30, 90.0)  # fx = fy = 20, cx = 20, cy = 15


def _floor(b: SceneBuilder, half: float = 30.0) -> None:
    b.add_quad((-half, -half), (half, half), 0.0, "floor", FLOOR)


@pytest.fixture(scope="module")
def wall_renderer() -> Renderer:
    """Floor plus a big wall whose camera-facing plane is x = 5, 6 m high."""
    b = SceneBuilder("wall-test")
    _floor(b)
    b.add_box_bounds((5.0, -30.0, 0.0), (5.5, 30.0, 6.0), "wall", WALL)
    return Renderer(b.build())


def _expected_wall_floor(x_cam: float):
    """Analytic labels and z-depth for the wall scene, pixel centres at (c + 0.5, r + 0.5)."""
    rows = np.arange(K.height) + 0.5
    slope = (rows - K.cy) / K.fy  # downward slope of each row's rays per metre of z-depth
    z_wall = 5.0 - x_cam
    hits_wall = CAM_H - slope * z_wall >= 0.0  # the ray reaches the wall plane above the floor
    z = np.where(hits_wall, z_wall, CAM_H / np.where(slope > 0, slope, np.inf))  # = CAM_H * fy / (row - cy)
    return np.repeat(hits_wall[:, None], K.width, 1), np.repeat(z[:, None], K.width, 1).astype(np.float32)


@pytest.mark.parametrize("x_cam", [0.0, 1.5, -2.0])
def test_depth_matches_wall_plane_and_ground_plane(wall_renderer, x_cam):
    out = wall_renderer.render(np.array([x_cam, 0.3, 0.0]), K)
    assert out.rgb.shape == (1, K.height, K.width, 3) and out.rgb.dtype == np.uint8
    assert out.depth.shape == (1, K.height, K.width) and out.depth.dtype == np.float32
    assert out.semantic.dtype == np.uint8
    is_wall, z = _expected_wall_floor(x_cam)
    sem = out.semantic[0]
    # Every row is either wall (rows above the wall's foot line) or floor; no row is borderline
    # for these x_cam values (checked by the labels matching exactly).
    np.testing.assert_array_equal(sem == CLASS_ID["wall"], is_wall)
    np.testing.assert_array_equal(sem == CLASS_ID["floor"], ~is_wall)
    # z-depth == 5 - x_cam on the wall; == camera_height * fy / (row + 0.5 - cy) on the floor.
    # Tolerance: float32 ray directions and embree's float32 hit distance (~1e-6 relative).
    torch.testing.assert_close(torch.from_numpy(out.depth[0]), torch.from_numpy(z), rtol=1e-5, atol=1e-5)


def test_camera_height_override_changes_ground_depth(wall_renderer):
    out = wall_renderer.render(np.array([0.0, 0.0, 0.0]), K, camera_height=0.25)
    row = K.height - 1  # bottom row always sees the floor
    expected = 0.25 * K.fy / (row + 0.5 - K.cy)
    torch.testing.assert_close(torch.from_numpy(out.depth[0, row]), torch.full((K.width,), expected, dtype=torch.float32),
                               rtol=1e-5, atol=1e-5)


def test_semantic_labels_known_box():
    """A 1 m furniture cube in front of the camera covers exactly its projected front face."""
    b = SceneBuilder("box-test")
    _floor(b)
    b.add_box((3.5, 0.0, 0.5), (1.0, 1.0, 1.0), "furniture", BOX)  # front face: x = 3, |y| <= 0.5, z in [0, 1]
    r = Renderer(b.build())
    pose = np.array([0.0, 0.0, 0.0])
    out = r.render(pose, K)
    corners = np.array([[3.0, y, z] for y in (-0.5, 0.5) for z in (0.0, 1.0)])
    uv, depth = project_points(corners, pose, K, CAM_H)
    assert np.all(depth > 0)
    u0, u1 = uv[:, 0].min(), uv[:, 0].max()
    v0, v1 = uv[:, 1].min(), uv[:, 1].max()
    cu = np.arange(K.width)[None, :] + 0.5
    cv = np.arange(K.height)[:, None] + 0.5
    inside = (cu > u0 + 0.5) & (cu < u1 - 0.5) & (cv > v0 + 0.5) & (cv < v1 - 0.5)
    outside = (cu < u0 - 0.5) | (cu > u1 + 0.5) | (cv < v0 - 0.5) | (cv > v1 + 0.5)
    is_box = out.semantic[0] == CLASS_ID["furniture"]
    assert inside.sum() > 20  # the test is about a real footprint, not a pixel or two
    assert is_box[inside].all()
    assert not is_box[outside].any()
    # The front face is a plane at x = 3: z-depth 3 on all of its pixels.
    torch.testing.assert_close(torch.from_numpy(out.depth[0][inside]), torch.full((int(inside.sum()),), 3.0), rtol=1e-5, atol=1e-5)


def test_miss_is_sky_with_zero_depth():
    b = SceneBuilder("small-floor")
    b.add_quad((-1.0, -1.0), (1.0, 1.0), 0.0, "floor", FLOOR)
    r = Renderer(b.build())
    out = r.render(np.zeros(3), K)
    upper = slice(0, K.height // 2)  # rays above the horizon miss everything
    assert (out.semantic[0, upper] == CLASS_ID["sky"]).all()
    assert (out.depth[0, upper] == 0).all()
    # Sky colour: blue dominates red in the upper half.
    rgb = out.rgb[0, upper].astype(int)
    assert (rgb[..., 2] > rgb[..., 0]).all()
    # The floor is only 1 m away in every direction: the bottom row hits it, the horizon row misses.
    assert (out.semantic[0, -1] == CLASS_ID["floor"]).all()
    assert (out.depth[0, K.height // 2] == 0).all()


def test_hits_beyond_max_depth_have_zero_depth():
    b = SceneBuilder("far-wall")
    b.add_box_bounds((80.0, -200.0, 0.0), (81.0, 200.0, 200.0), "wall", WALL)
    out = Renderer(b.build()).render(np.zeros(3), K)
    row = K.height // 2 - 1
    assert (out.semantic[0, row] == CLASS_ID["wall"]).all()
    assert (out.depth[0, row] == 0).all()


def _box_scene(center_xy):
    b = SceneBuilder("yaw-test")
    _floor(b)
    b.add_box((center_xy[0], center_xy[1], 0.6), (0.8, 0.8, 1.2), "furniture", BOX)
    return Renderer(b.build())


def test_yaw_rotates_view_consistently():
    """A box at (3, 0) seen with yaw 0 == the same box at (0, 3) seen with yaw +90 deg."""
    a = _box_scene((3.0, 0.0)).render(np.array([0.0, 0.0, 0.0]), K)
    b = _box_scene((0.0, 3.0)).render(np.array([0.0, 0.0, math.pi / 2]), K)
    np.testing.assert_array_equal(a.semantic, b.semantic)
    torch.testing.assert_close(torch.from_numpy(a.depth), torch.from_numpy(b.depth), rtol=1e-5, atol=1e-4)
    # A box on the robot's left (+y) appears in the left half of the image.
    left = _box_scene((3.0, 1.2)).render(np.zeros(3), K).semantic[0] == CLASS_ID["furniture"]
    cols = np.nonzero(left.any(axis=0))[0]
    assert len(cols) > 0 and cols.max() < K.width // 2


def test_batch_equals_single_renders(wall_renderer):
    poses = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 0.7], [-3.0, 4.0, -2.5]])
    batch = wall_renderer.render(poses, K)
    for i, p in enumerate(poses):
        one = wall_renderer.render(p, K)
        np.testing.assert_array_equal(batch.rgb[i], one.rgb[0])
        np.testing.assert_array_equal(batch.depth[i], one.depth[0])
        np.testing.assert_array_equal(batch.semantic[i], one.semantic[0])


def test_cast_arbitrary_rays(wall_renderer):
    hits = wall_renderer.cast(np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.5]]),
                              np.array([[0.0, 0.0, -2.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    torch.testing.assert_close(torch.from_numpy(hits.distance[:2]), torch.tensor([0.5, 5.0]), rtol=1e-6, atol=1e-6)
    assert np.isinf(hits.distance[2]) and hits.face[2] == -1 and np.isnan(hits.point[2]).all()
    assert hits.hit.tolist() == [True, True, False]
    cls = wall_renderer.scene.face_class[hits.face[:2]]
    assert [int(c) for c in cls] == [CLASS_ID["floor"], CLASS_ID["wall"]]
    torch.testing.assert_close(torch.from_numpy(hits.point[0]), torch.tensor([0.0, 0.0, 0.0]), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="non-zero"):
        wall_renderer.cast(np.zeros((1, 3)), np.zeros((1, 3)))


def test_camera_rays_and_pose_rays():
    d = camera_rays(K)
    assert d.shape == (K.height * K.width, 3)
    torch.testing.assert_close(torch.from_numpy(np.linalg.norm(d, axis=1)), torch.ones(len(d)), rtol=0, atol=1e-6)
    # Top-left pixel looks left (-x cam) and up (-y cam); rows are row-major.
    assert d[0, 0] < 0 and d[0, 1] < 0 and d[K.width - 1, 0] > 0
    origins, dirs = pose_rays(np.array([[1.0, 2.0, math.pi / 2]]), K, 0.4)
    np.testing.assert_allclose(origins, [[1.0, 2.0, 0.4]])
    centre = (K.height // 2) * K.width + K.width // 2  # just right of and below the optical axis
    assert dirs[0, centre, 1] > 0.95  # yaw 90 deg looks along +y
    # Image-left column looks towards the robot's +y, i.e. world -x when facing +y.
    assert dirs[0, (K.height // 2) * K.width, 0] < 0


def test_project_points_inverts_rays():
    pose = np.array([0.5, -1.0, 0.3])
    origins, dirs = pose_rays(pose, K, CAM_H)
    pts = origins[0] + dirs[0, [0, 77, 599]] * np.array([[2.0], [5.0], [9.0]])
    uv, _ = project_points(pts, pose, K, CAM_H)
    idx = np.array([0, 77, 599])
    expected = np.stack([idx % K.width + 0.5, idx // K.width + 0.5], axis=1)
    torch.testing.assert_close(torch.from_numpy(uv), torch.from_numpy(expected.astype(np.float64)), rtol=0, atol=1e-4)


@pytest.mark.parametrize(
    "args, bad",
    [((0, 32, 90.0), "width=0"), ((32, -4, 90.0), "height=-4"), ((32.5, 32, 90.0), "width=32.5"),
     ((32, 32, 0.0), "hfov_deg=0.0"), ((32, 32, 180.0), "hfov_deg=180.0"), ((32, 32, -10.0), "hfov_deg=-10.0")],
)
def test_intrinsics_validation(args, bad):
    with pytest.raises(ValueError, match=bad.replace(".", r"\.")):
        CameraIntrinsics.from_fov(*args)


def test_intrinsics_direct_validation_and_roundtrip():
    with pytest.raises(ValueError, match="fx=0"):
        CameraIntrinsics(width=8, height=8, fx=0, fy=4.0, cx=4.0, cy=4.0)
    with pytest.raises(ValueError, match="height=0"):
        CameraIntrinsics(width=8, height=0, fx=4.0, fy=4.0, cx=4.0, cy=4.0)
    k = CameraIntrinsics.from_fov(64, 48, 90.0)
    assert k.fx == pytest.approx(32.0) and k.cx == 32.0 and k.cy == 24.0
    assert k.hfov_deg == pytest.approx(90.0)
    assert CameraIntrinsics.from_dict(k.to_dict()) == k
    with pytest.raises(ValueError, match="expected keys"):
        CameraIntrinsics.from_dict({"width": 3})


def test_bad_poses_rejected(wall_renderer):
    with pytest.raises(ValueError, match="shape"):
        wall_renderer.render(np.zeros((2, 2)), K)
    with pytest.raises(ValueError, match="non-finite"):
        wall_renderer.render(np.array([0.0, np.nan, 0.0]), K)
    with pytest.raises(ValueError, match="camera_height"):
        wall_renderer.render(np.zeros(3), K, camera_height=-1.0)


def test_split_render_is_bit_identical_to_one_core(monkeypatch):
    """Shares of the batch on forked helper processes change nothing: every operation is per ray
    (any core count, any chunk size); a dead helper is replaced, a busy one's share is rendered
    by the caller, and close() stops them."""
    import os
    import signal
    import threading
    import time

    from navwm.scenes import build_scene

    scene = build_scene("park", 0)  # sky, clouds and textured hits in one frame
    k = CameraIntrinsics.from_fov(48, 40, 90.0)
    rng = np.random.default_rng(3)
    free = np.argwhere(~scene.occupancy.occupied)
    xy = scene.occupancy.cell_to_world(free[rng.integers(len(free), size=5)])
    poses = np.concatenate([xy, rng.uniform(-np.pi, np.pi, (5, 1))], axis=1)
    ref = Renderer(scene, threads=1).render(poses, k)

    def check(out):
        np.testing.assert_array_equal(out.rgb, ref.rgb)
        np.testing.assert_array_equal(out.depth, ref.depth)
        np.testing.assert_array_equal(out.semantic, ref.semantic)

    for threads, chunk in ((2, Renderer.CHUNK), (3, 1000)):
        r = Renderer(scene, threads=threads)
        monkeypatch.setattr(r, "CHUNK", chunk)
        monkeypatch.setattr(r, "MIN_SPLIT_RAYS", 1000)  # 5 small frames split 2 + 3 or 1 + 2 + 2
        check(r.render(poses, k))
        helpers = list(r._helpers)
        assert len(helpers) == threads - 1 and all(h.is_alive() for h in helpers)
        r.close()
        assert not any(h.is_alive() for h in helpers)

    r = Renderer(scene, threads=2)
    monkeypatch.setattr(r, "MIN_SPLIT_RAYS", 1000)
    check(r.render(poses, k))
    os.kill(r._helpers[0].pid, signal.SIGKILL)
    while r._helpers[0].is_alive():
        time.sleep(0.01)
    check(r.render(poses, k))  # forked again
    assert r._helpers[0].is_alive()
    outs = [None] * 4

    def call(i):
        outs[i] = r.render(poses, k)

    workers = [threading.Thread(target=call, args=(i,)) for i in range(4)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    for out in outs:
        check(out)
    r.close()
    r = Renderer(scene, threads=2)
    r.MIN_SPLIT_RAYS = 1000  # not monkeypatch: it would keep the renderer alive
    check(r.render(poses, k))
    pid = r._helpers[0].pid
    del r  # no reference cycle: the helper stops with its renderer
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)


def test_render_threads_validated(monkeypatch, wall_renderer):
    from navwm.render.raycast import default_render_threads

    with pytest.raises(ValueError, match="threads=0"):
        Renderer(wall_renderer.scene, threads=0)
    monkeypatch.setenv("NAVWM_RENDER_THREADS", "two")
    with pytest.raises(ValueError, match="NAVWM_RENDER_THREADS='two'"):
        default_render_threads()
    monkeypatch.setenv("NAVWM_RENDER_THREADS", "1")
    assert default_render_threads() == 1
