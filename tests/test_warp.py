"""Tests for navwm.model.warp: the dense flow field made from depth, against closed form and renders."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navwm.model.warp import depth_with_sky, estimate_depth_scale, fill_holes, forward_warp, forward_warp_poses, warp_image
from navwm.render import CameraIntrinsics, Renderer
from navwm.scenes import Material, SceneBuilder

K = CameraIntrinsics(width=32, height=32, fx=16.0, fy=16.0, cx=16.0, cy=16.0)  # 90 deg hfov


def _pose(*p):
    return torch.tensor([p], dtype=torch.float32)


def _centres(k=K):
    v, u = torch.meshgrid(torch.arange(int(k.height)) + 0.5, torch.arange(int(k.width)) + 0.5, indexing="ij")
    return u, v


def test_identity_pose_returns_the_frame_with_zero_flow():
    img = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    depth = torch.full((1, 32, 32), 2.0)
    wp = forward_warp(img, depth, _pose(0.0, 0.0, 0.0), K)
    assert bool((wp.visible == 1).all())
    torch.testing.assert_close(wp.flow, torch.zeros_like(wp.flow), atol=1e-5, rtol=0)
    torch.testing.assert_close(wp.warped, img)


def test_pure_rotation_flow_matches_closed_form_and_ignores_depth():
    """A yaw turn moves every pixel as the homography K R^T K^-1, whatever its depth (sky included)."""
    yaw = 0.2
    u, v = _centres()
    # Target pixel (u, v) sees the direction R d_tgt in the current camera (R: camera yaw about -y).
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    xc, zc = c * x - s * 1.0, s * x + c * 1.0  # R @ (x, y, 1), rotation about the camera's vertical axis
    u_src, v_src = K.fx * xc / zc + K.cx, K.fy * y / zc + K.cy
    expect = torch.stack([u_src - u, v_src - v])  # (2, H, W) backward flow
    for depth in (torch.full((1, 32, 32), 3.0), torch.full((1, 32, 32), math.inf), torch.rand(1, 32, 32) * 5 + 0.5):
        wp = forward_warp(torch.rand(1, 3, 32, 32), depth, _pose(0.0, 0.0, yaw), K, supersample=4)
        vis = wp.visible[0, 0] > 0
        assert vis.float().mean() > 0.7  # the strip that came into view from outside is a hole
        # Splats land anywhere inside the pixel, so the averaged flow is that of a point near the
        # centre: on average within a quarter pixel of closed form, never a whole pixel off.
        err = (wp.flow[0] - expect).abs()[:, vis]
        assert float(err.mean()) < 0.25 and float(err.max()) < 1.0, (float(err.mean()), float(err.max()))
    # A left turn brings new content in on the left: the left columns are holes.
    assert float(wp.visible[0, 0, :, :3].mean()) < 0.2 and float(wp.visible[0, 0, :, -8:].mean()) == 1.0


def test_pure_forward_translation_flow_matches_closed_form():
    """Driving dz forward towards a fronto-parallel wall at depth Z: x_tgt = x * Z / (Z - dz) about the centre."""
    z, dz = 4.0, 1.0
    u, v = _centres()
    # Target pixel sees the wall point at depth Z - dz; in the current frame the same point is at depth Z.
    u_src = (u - K.cx) * (z - dz) / z + K.cx
    v_src = (v - K.cy) * (z - dz) / z + K.cy
    expect = torch.stack([u_src - u, v_src - v])
    wp = forward_warp(torch.rand(1, 3, 32, 32), torch.full((1, 32, 32), z), _pose(dz, 0.0, 0.0), K, supersample=4)
    vis = wp.visible[0, 0] > 0
    err = (wp.flow[0] - expect).abs()[:, vis]
    assert float(err.mean()) < 0.25 and float(err.max()) < 1.0
    torch.testing.assert_close(wp.depth[0, 0][vis], torch.full_like(wp.depth[0, 0][vis], z - dz))
    # Forward motion magnifies the centre of the current view: with 4x4 sub-pixels nothing cracks.
    assert bool((wp.visible == 1).all())
    # Backwards, the target view sees more than the current one: its border is a hole.
    back = forward_warp(torch.rand(1, 3, 32, 32), torch.full((1, 32, 32), z), _pose(-dz, 0.0, 0.0), K)
    assert float(back.visible[0, 0, 0].mean()) < 0.5 and float(back.visible[0, 0, 8:24, 8:24].min()) == 1.0


def test_sky_at_infinity_moves_by_rotation_alone():
    """With depth = inf, a translation leaves the sky in place; with finite depth it moves."""
    img = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    sky = depth_with_sky(torch.zeros(1, 32, 32), no_hit_is_sky=True)
    assert bool(torch.isposinf(sky).all())
    wp = forward_warp(img, sky, _pose(2.0, 0.5, 0.0), K)
    assert bool((wp.visible == 1).all()) and bool(torch.isposinf(wp.depth).all())
    torch.testing.assert_close(wp.flow, torch.zeros_like(wp.flow), atol=1e-5, rtol=0)
    # A surface in front of the sky occludes it (z-buffer): a near band over a sky background.
    d = sky.clone()
    d[:, :, 10:22] = 1.5
    wp2 = forward_warp(img, d, _pose(0.0, 0.0, 0.0), K)
    assert bool(torch.isfinite(wp2.depth[0, 0, :, 11:21]).all())


@pytest.mark.parametrize("bad", ["nan", "zero", "negative", "neg_inf"])
def test_invalid_depth_is_a_documented_hole_never_nan(bad):
    img = torch.rand(1, 3, 32, 32)
    depth = torch.full((1, 32, 32), 2.0)
    value = {"nan": math.nan, "zero": 0.0, "negative": -1.0, "neg_inf": -math.inf}[bad]
    depth[:, 8:16, 8:16] = value
    wp = warp_image(img, depth, _pose(0.0, 0.0, 0.0), K)
    for t in (wp.warped, wp.flow, wp.visible):
        assert bool(torch.isfinite(t).all())
    assert float(wp.visible[0, 0, 9:15, 9:15].max()) == 0.0  # not splatted: a hole
    assert float(wp.visible[0, 0, 20:, 20:].min()) == 1.0


def test_pose_behind_everything_gives_an_empty_view_not_nan():
    """Driving 10 m forward past a wall at 2 m: every point is behind the camera and is dropped."""
    wp = warp_image(torch.rand(2, 3, 32, 32), torch.full((2, 32, 32), 2.0), torch.tensor([[10.0, 0.0, 0.0], [-1.0, 0.0, math.pi]]), K)
    assert float(wp.visible.sum()) == 0.0
    assert bool(torch.isfinite(wp.warped).all()) and bool(torch.isfinite(wp.flow).all())
    with pytest.raises(ValueError, match="rel_pose must be finite"):
        forward_warp(torch.rand(1, 3, 32, 32), torch.ones(1, 32, 32), _pose(math.nan, 0.0, 0.0), K)
    with pytest.raises(ValueError, match="depth must be"):
        forward_warp(torch.rand(1, 3, 32, 32), torch.ones(1, 32), _pose(0.0, 0.0, 0.0), K)


def test_one_source_many_poses_equals_forward_warp_pose_by_pose():
    """forward_warp_poses (the goal verifier's path) gives forward_warp's warped * visible and visible at supersample 1,
    bit for bit, whatever the chunk, with sky, invalid depth and poses that see nothing; bad shapes are named."""
    g = torch.Generator().manual_seed(3)
    img = torch.rand(1, 3, 32, 32, generator=g)
    depth = 0.5 + 4.0 * torch.rand(1, 32, 32, generator=g)
    depth[0, :6] = math.inf  # sky
    depth[0, 10, 3:9] = float("nan")  # invalid: not splatted
    poses = torch.cat([torch.randn(9, 3, generator=g) * torch.tensor([1.0, 1.0, 0.6]), _pose(0.0, 0.0, 0.0), _pose(-20.0, 0.0, 0.0)])
    ref = forward_warp(img.expand(len(poses), -1, -1, -1), depth.expand(len(poses), -1, -1).contiguous(), poses, K, supersample=1)
    for chunk in (1, 4, 64):
        warped, visible = forward_warp_poses(img, depth, poses, K, chunk=chunk)
        assert torch.equal(visible, ref.visible)
        assert torch.equal(warped, ref.warped * ref.visible)
    with pytest.raises(ValueError, match="src .1, C, H, W."):
        forward_warp_poses(img.expand(2, -1, -1, -1), depth, poses, K)
    with pytest.raises(ValueError, match="rel_pose must be finite"):
        forward_warp_poses(img, depth, torch.tensor([[0.0, float("nan"), 0.0]]), K)


def test_fill_holes_keeps_visible_pixels_and_fills_the_rest():
    img = torch.rand(1, 3, 16, 16)
    vis = torch.ones(1, 1, 16, 16)
    vis[:, :, 4:9, 4:9] = 0
    out = fill_holes(img * vis, vis)
    torch.testing.assert_close(out[vis.expand_as(out) > 0], img[vis.expand_as(img) > 0])
    assert bool(torch.isfinite(out).all())
    const = fill_holes(torch.full((1, 1, 16, 16), 0.7) * vis, vis)
    torch.testing.assert_close(const, torch.full_like(const, 0.7))
    assert float(fill_holes(img, torch.zeros(1, 1, 16, 16)).abs().max()) == 0.0


FLOOR = Material("floor", "checker", (0.6, 0.6, 0.6), (0.3, 0.3, 0.3), 0.5)
WALL = Material("wall", "brick", (0.7, 0.3, 0.2), (0.8, 0.8, 0.8), 0.25)
BOX = Material("box", "noise", (0.2, 0.5, 0.7), (0.1, 0.2, 0.3), 0.2)


@pytest.fixture(scope="module")
def static_scene() -> Renderer:
    b = SceneBuilder("warp-test")
    b.add_quad((-30.0, -30.0), (30.0, 30.0), 0.0, "floor", FLOOR)
    b.add_box_bounds((6.0, -30.0, 0.0), (6.5, 30.0, 3.0), "wall", WALL)  # open above: sky over the wall
    b.add_box_bounds((3.0, -0.6, 0.0), (3.6, 0.2, 1.0), "furniture", BOX)
    return Renderer(b.build())


@pytest.mark.parametrize("pose", [(0.5, 0.0, 0.0), (0.25, 0.1, 0.15), (0.0, 0.0, -0.25)])
def test_warp_with_recorded_depth_matches_a_render_at_the_new_pose(static_scene, pose):
    """Render t, warp it by its own depth to `pose`, compare with the render at `pose` on pixels
    visible in both: median absolute error under 0.05 and 90 % of pixels within 0.12 (textures are
    resampled by the splat, so edges of checker squares differ by a pixel)."""
    k = CameraIntrinsics.from_fov(64, 64, 90.0)
    a = static_scene.render(np.array([0.0, 0.0, 0.0]), k)
    b = static_scene.render(np.array(pose), k)
    img = torch.from_numpy(a.rgb[0]).permute(2, 0, 1)[None].float() / 255
    depth = depth_with_sky(torch.from_numpy(a.depth), no_hit_is_sky=True)
    wp = forward_warp(img, depth, torch.tensor([pose], dtype=torch.float32), k)  # the renderer's intrinsics, as they are
    real = torch.from_numpy(b.rgb[0]).permute(2, 0, 1).float() / 255
    vis = wp.visible[0, 0] > 0
    assert float(vis.float().mean()) > 0.6
    err = (wp.warped[0] - real).abs().mean(0)[vis]
    assert float(err.median()) < 0.05, float(err.median())
    assert float((err < 0.12).float().mean()) > 0.9
    # Depth at the new pose agrees with the render's depth where both have a surface.
    rd = torch.from_numpy(b.depth[0])
    both = vis & (rd > 0) & torch.isfinite(wp.depth[0, 0])
    rel = ((wp.depth[0, 0][both] - rd[both]).abs() / rd[both])
    assert float(rel.median()) < 0.02


def test_depth_scale_from_odometry_recovers_metric_depth(static_scene):
    k = CameraIntrinsics.from_fov(64, 64, 90.0)
    a = static_scene.render(np.array([0.0, 0.0, 0.0]), k)
    b = static_scene.render(np.array([0.5, 0.0, 0.0]), k)
    img_a = torch.from_numpy(a.rgb[0]).permute(2, 0, 1).float() / 255
    img_b = torch.from_numpy(b.rgb[0]).permute(2, 0, 1).float() / 255
    metric = depth_with_sky(torch.from_numpy(a.depth[0])[None], no_hit_is_sky=True)[0]
    relative = metric * 0.3  # a relative depth map at the wrong scale
    s = estimate_depth_scale(img_a, img_b, relative, torch.tensor([0.5, 0.0, 0.0]), k)
    assert abs(math.log(s * 0.3)) < math.log(1.25), s
    with pytest.raises(ValueError, match="translation"):
        estimate_depth_scale(img_a, img_b, relative, torch.tensor([0.0, 0.0, 0.3]), k)


def test_lanczos_resampling_is_exact_at_integer_shifts_and_keeps_more_texture_than_bilinear():
    from navwm.model.warp import lanczos_sample

    g = torch.Generator().manual_seed(0)
    src = torch.rand(2, 3, 12, 12, generator=g)
    v, u = torch.meshgrid(torch.arange(12.0) + 0.5, torch.arange(12.0) + 0.5, indexing="ij")
    u, v = u.expand(2, -1, -1), v.expand(2, -1, -1)
    assert torch.allclose(lanczos_sample(src, u, v), src, atol=1e-6)
    shifted = lanczos_sample(src, u + 1.0, v)  # one pixel to the right, border-clamped at the edge
    assert torch.allclose(shifted[..., :-1], src[..., 1:], atol=1e-6)
    assert torch.allclose(shifted[..., -1], src[..., -1], atol=1e-6)
    # At a half-pixel shift every kernel smooths; Lanczos keeps more gradient energy than bilinear.
    half = lanczos_sample(src, u + 0.5, v)[..., 2:-2, 2:-2]
    grid = torch.stack([(u + 0.5) / 12 * 2 - 1, v / 12 * 2 - 1], -1)
    lin = torch.nn.functional.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=False)[..., 2:-2, 2:-2]
    energy = lambda x: (x.diff(dim=-1) ** 2).sum()  # noqa: E731
    assert energy(half) > 1.3 * energy(lin)
    assert torch.isfinite(half).all()


def test_cubic_kernel_sample_is_torchs_bicubic():
    from navwm.model.warp import kernel_sample

    g = torch.Generator().manual_seed(1)
    src = torch.rand(2, 3, 16, 16, generator=g)
    us, vs = torch.rand(2, 16, 16, generator=g) * 16, torch.rand(2, 16, 16, generator=g) * 16
    grid = torch.stack([us / 16 * 2 - 1, vs / 16 * 2 - 1], -1)
    ref = torch.nn.functional.grid_sample(src, grid, mode="bicubic", padding_mode="border", align_corners=False)
    torch.testing.assert_close(kernel_sample(src, us, vs, "cubic"), ref, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="kernel must be"):
        kernel_sample(src, us, vs, "sinc")


@pytest.mark.parametrize("kernel", ["cubic", "lanczos"])
def test_depth_aware_taps_follow_planes_and_stop_at_silhouettes(kernel):
    """On one plane (inverse depth affine in the image: a floor or a wall at a grazing angle, where depth
    changes by 10-30 % a row) the depth-aware taps are the plain ones; across a silhouette a point on
    the foreground takes the foreground's colour alone, where the plain kernel blends in the background."""
    from navwm.model.warp import kernel_sample

    g = torch.Generator().manual_seed(2)
    src = torch.rand(1, 3, 32, 32, generator=g)
    v, u = torch.meshgrid(torch.arange(32.0) + 0.5, torch.arange(32.0) + 0.5, indexing="ij")
    q = 0.05 + 0.02 * v + 0.003 * u  # 1 / depth of a tilted plane: 1.5 .. 20 m
    us, vs = torch.rand(1, 32, 32, generator=g) * 24 + 4, torch.rand(1, 32, 32, generator=g) * 24 + 4
    plain = kernel_sample(src, us, vs, kernel)
    aware = kernel_sample(src, us, vs, kernel, tap_depth=(1 / q)[None], point_depth=1 / (0.05 + 0.02 * vs + 0.003 * us), tolerance=0.05)
    torch.testing.assert_close(aware, plain, atol=1e-5, rtol=0)
    # A fronto-parallel edge: black foreground at 1 m (columns < 16), white background at 5 m.
    depth = torch.where(u < 16, 1.0, 5.0)[None]
    img = torch.where(u < 16, 0.0, 1.0)[None, None].expand(1, 3, 32, 32).contiguous()
    pu, pv = torch.full((1, 1, 1), 15.8), torch.full((1, 1, 1), 10.0)
    assert float(kernel_sample(img, pu, pv, kernel)[0, 0]) > 0.1  # blended across the silhouette
    fg = kernel_sample(img, pu, pv, kernel, tap_depth=depth, point_depth=torch.ones(1, 1, 1))
    bg = kernel_sample(img, pu + 0.5, pv, kernel, tap_depth=depth, point_depth=torch.full((1, 1, 1), 5.0))
    assert abs(float(fg[0, 0])) < 1e-6 and abs(float(bg[0, 0]) - 1.0) < 1e-6
    sky = kernel_sample(img, pu + 0.5, pv, kernel, tap_depth=torch.where(u < 16, 1.0, math.inf)[None], point_depth=torch.full((1, 1, 1), math.inf))
    assert abs(float(sky[0, 0]) - 1.0) < 1e-6  # a sky point samples the sky only
    with pytest.raises(ValueError, match="depth-aware sampling needs"):
        kernel_sample(img, pu, pv, kernel, tap_depth=depth)


def test_guided_upsampling_puts_the_silhouette_on_the_colour_edge():
    from navwm.model.warp import guided_upsample_depth

    img = torch.zeros(1, 3, 64, 64)
    img[..., 33:] = 1.0  # the frame's edge runs between pixels 32 and 33 (inside coarse cell 16)
    coarse = torch.full((1, 32, 32), 1.0)
    coarse[..., 17:] = 5.0  # the coarse depth's edge at pixel 34
    coarse[:, :4] = math.inf  # sky rows
    coarse[:, 20, 2] = math.nan  # an invalid cell, far from the edge
    up = guided_upsample_depth(coarse, img)
    assert up.shape == (1, 64, 64)
    row = up[0, 20]
    torch.testing.assert_close(row[:33], torch.ones(33), atol=1e-4, rtol=0)
    torch.testing.assert_close(row[33:], torch.full((31,), 5.0), atol=1e-4, rtol=0)
    assert bool(torch.isposinf(up[0, :8]).all()) and bool(torch.isfinite(up[0, 10:30]).all())  # the invalid cell's neighbours cover it
    allbad = guided_upsample_depth(torch.full((1, 32, 32), math.nan), img)
    assert bool(torch.isnan(allbad).all())  # no valid cell near: invalid, which the warp masks
    with pytest.raises(ValueError, match="whole multiple"):
        guided_upsample_depth(coarse, torch.zeros(1, 3, 48, 64))


@pytest.mark.parametrize("mode", ["bicubic_depth", "lanczos_depth"])
def test_depth_aware_warp_matches_a_render_and_never_gives_nan(static_scene, mode):
    """The depth-aware modes on the render test of the plain warp, with a coarse (32 x 32) depth as
    world reasoning gives it, up-sampled by the frame's guide; invalid depth still only makes holes."""
    k = CameraIntrinsics.from_fov(64, 64, 90.0)
    pose = (0.5, 0.0, 0.0)
    a = static_scene.render(np.array([0.0, 0.0, 0.0]), k)
    b = static_scene.render(np.array(pose), k)
    img = torch.from_numpy(a.rgb[0]).permute(2, 0, 1)[None].float() / 255
    depth = depth_with_sky(torch.from_numpy(a.depth), no_hit_is_sky=True)
    coarse = -torch.nn.functional.max_pool2d(-torch.where(torch.isinf(depth), 1e8, depth)[:, None], 2)[:, 0]  # nearest surface of each 2x2
    coarse = torch.where(coarse >= 1e8, math.inf, coarse)
    real = torch.from_numpy(b.rgb[0]).permute(2, 0, 1).float() / 255
    errs = {}
    for m, guided in (("bicubic", False), (mode, True)):
        wp = warp_image(img, coarse, torch.tensor([pose]), k, fill=False, mode=m, guided=guided)
        vis = wp.visible[0, 0] > 0
        assert float(vis.float().mean()) > 0.6
        errs[m] = float((wp.warped[0] - real).abs().mean(0)[vis].median())
    assert errs[mode] < 0.05 and errs[mode] < errs["bicubic"] + 0.01, errs
    bad = coarse.clone()
    bad[:, 4:8, 4:8] = math.nan
    bad[:, 10:12, 10:12] = -1.0
    wp = warp_image(img, bad, torch.tensor([pose]), k, mode=mode, guided=True)
    for t in (wp.warped, wp.flow, wp.visible):
        assert bool(torch.isfinite(t).all())


def test_world_model_config_names_a_bad_resampling():
    from navwm.model.config import WorldModelConfig

    cfg = WorldModelConfig(prior="pixel", resample="bicubic_depth", guided_depth=True)
    assert (cfg.resample, cfg.resample_tolerance, cfg.guided_depth) == ("bicubic_depth", 0.1, True)
    assert WorldModelConfig().resample == "bicubic" and not WorldModelConfig().guided_depth  # older checkpoints load as they were
    with pytest.raises(ValueError, match="world_model.resample must be one of"):
        WorldModelConfig(prior="pixel", resample="nearest")
    with pytest.raises(ValueError, match="resample_tolerance"):
        WorldModelConfig(prior="pixel", resample="bicubic_depth", resample_tolerance=0.0)
