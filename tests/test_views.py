"""Off-route views (navwm.train.views) and the critic's pose head trained on them: the views lie in
free space beside their route frame and are what the scene's renderer shows from their pose; the
critic encodes them with the cache's own VAE only (another VAE is refused by name); view pairs are
labelled with the goal frame's pose seen from the view; and a short training on view pairs learns them.
Approach views stand 0.3-3 m before their goal frame with the goal at the bearing they were drawn with."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from navwm.data.gnm import GNMRoot
from navwm.eval.rollout import scene_and_renderer
from navwm.geometry import to_local
from navwm.model.critic import GoalDistanceCritic
from navwm.render import CameraIntrinsics
from navwm.train import critic as T
from navwm.train.views import render_approach, render_off_route
from navwm.train.vae import load_vae
from test_critic import POSE, FakePoseRoutes
from test_latents import pipeline  # noqa: F401  (the tiny benchmark, VAE and latent cache fixture)


def _trajectories(data):
    gnm = GNMRoot(data)
    ds = gnm.datasets[0]
    return gnm, ds, [gnm.load_trajectory(ds, n) for n in gnm.traj_names(ds, "train")]


def test_views_lie_in_free_space_beside_their_route_and_show_the_scene(pipeline):  # noqa: F811
    _, data, _ = pipeline
    gnm, ds, trajs = _trajectories(data)
    v = render_off_route(trajs, 6, np.random.default_rng(0), 32, lateral_m=0.4)
    assert len(v) == 6 * len(trajs) and v.frames.shape == (len(v), 32, 32, 3) and v.frames.dtype == np.uint8
    again = render_off_route(trajs, 6, np.random.default_rng(0), 32, lateral_m=0.4)
    np.testing.assert_array_equal(v.frames, again.frames)  # deterministic for a seed
    for i in range(len(v)):
        tr = trajs[v.traj[i]]
        meta = tr.meta
        scene, renderer = scene_and_renderer(meta["scene"]["family"], int(meta["scene"]["seed"]))
        assert scene.occupancy.is_free(v.pose[i, :2])
        assert np.hypot(*(v.pose[i, :2] - tr.position[v.t[i]])) < 5 * 0.4  # beside route frame t (5 sigma)
        if i < 3:  # the view is what the renderer shows from its pose, with the trajectory's camera
            rgb = renderer.render(v.pose[i][None], CameraIntrinsics.from_dict(meta["camera"]),
                                  float(meta.get("camera_height", scene.camera_height))).rgb[0]  # fmt: skip
            np.testing.assert_array_equal(v.frames[i], rgb)
    turned = np.abs(np.arctan2(np.sin(v.pose[:, 2] - [trajs[j].yaw[t] for j, t in zip(v.traj, v.t)]),
                               np.cos(v.pose[:, 2] - [trajs[j].yaw[t] for j, t in zip(v.traj, v.t)])))  # fmt: skip
    assert turned.max() > np.radians(60)  # some views look well away from the route
    with pytest.raises(ValueError, match="per_traj"):
        render_off_route(trajs, 0, np.random.default_rng(0), 32)


def test_approach_views_stand_before_their_goal_with_it_in_the_drawn_bearing(pipeline):  # noqa: F811
    _, data, _ = pipeline
    gnm, ds, trajs = _trajectories(data)
    v = render_approach(trajs, 6, np.random.default_rng(0), 32, min_range_m=0.5, max_range_m=2.0, bearing_deg=50.0)
    assert len(v) > 0 and v.frames.shape == (len(v), 32, 32, 3)
    np.testing.assert_array_equal(v.frames, render_approach(trajs, 6, np.random.default_rng(0), 32, min_range_m=0.5, max_range_m=2.0,
                                                            bearing_deg=50.0).frames)  # fmt: skip
    bearings = []
    for i in range(len(v)):
        tr = trajs[v.traj[i]]
        scene, _ = scene_and_renderer(tr.meta["scene"]["family"], int(tr.meta["scene"]["seed"]))
        assert scene.occupancy.is_free(v.pose[i, :2])
        goal = tr.position[v.t[i]]
        xy, _ = to_local(goal[None], np.array([tr.yaw[v.t[i]]]), v.pose[i, :2], float(v.pose[i, 2]))
        r = float(np.hypot(*xy[0]))
        assert 0.5 - 1e-9 <= r <= 2.0 + 1e-9  # the drawn range, in metres
        bearings.append(np.degrees(np.arctan2(xy[0, 1], xy[0, 0])))
    bearings = np.array(bearings)
    assert np.abs(bearings).max() <= 50.0 + 1e-6 and (bearings > 10).any() and (bearings < -10).any()  # on both sides, never beyond
    with pytest.raises(ValueError, match="min_range_m"):
        render_approach(trajs, 2, np.random.default_rng(0), 32, min_range_m=2.0, max_range_m=1.0)
    with pytest.raises(ValueError, match="'lognormal'"):
        render_approach(trajs, 2, np.random.default_rng(0), 32, range_law="lognormal")


def test_far_approach_views_in_log_range_keep_a_free_line_to_their_goal(pipeline):  # noqa: F811
    """range_law="log" spreads the views' distances in log metres; line_of_sight keeps only views whose straight
    segment to the goal frame is free in the (inflated) occupancy grid."""
    _, data, _ = pipeline
    gnm, ds, trajs = _trajectories(data)
    v = render_approach(trajs, 12, np.random.default_rng(1), 32, min_range_m=0.3, max_range_m=8.0, range_law="log", line_of_sight=True)
    assert len(v) > 0
    ranges = []
    for i in range(len(v)):
        tr = trajs[v.traj[i]]
        scene, _ = scene_and_renderer(tr.meta["scene"]["family"], int(tr.meta["scene"]["seed"]))
        goal = tr.position[v.t[i]]
        r = float(np.hypot(*(goal - v.pose[i, :2])))
        seg = v.pose[i, :2][None] + np.linspace(0, 1, max(2, int(np.ceil(r / 0.05)) + 1))[:, None] * (goal - v.pose[i, :2])[None]  # every 5 cm
        assert scene.occupancy.is_free(seg).all()
        ranges.append(r)
    assert 0.3 - 1e-9 <= min(ranges) and max(ranges) <= 8.0 + 1e-9


def test_critic_views_are_encoded_by_the_caches_vae_only(pipeline, tmp_path):  # noqa: F811
    base, data, cache = pipeline
    gnm, ds, trajs = _trajectories(data)
    routes = T.LatentRoutes(data, cache, {ds: gnm.traj_names(ds, "train")})
    views = T.encode_views(routes, base / "vae" / "final", 3, np.random.default_rng(1))
    assert views.latents.shape == (len(views), *routes.latent_shape) and views.latents.dtype == np.float16
    frames = render_off_route(trajs, 3, np.random.default_rng(1), 32)
    vae = load_vae(base / "vae" / "final")
    with torch.no_grad():
        want = vae.encode_scaled(torch.from_numpy(frames.frames).permute(0, 3, 1, 2).float() / 255.0).numpy()
    np.testing.assert_allclose(views.latents.astype(np.float32), want, atol=2e-2, rtol=1e-2)  # float16 storage
    np.testing.assert_allclose(views.pose[:, :2] * gnm.spacing(ds), frames.pose[:, :2], atol=1e-9)  # spacing units
    other = tmp_path / "other_vae"
    shutil.copytree(base / "vae" / "final", other)
    w = load_vae(other).state_dict()
    from safetensors.torch import save_file

    save_file({k: (t + 0.01 if t.is_floating_point() else t).contiguous() for k, t in w.items()}, str(other / "model.safetensors"))
    with pytest.raises(ValueError, match="other_vae.*not the VAE that made the latent cache"):
        T.encode_views(routes, other, 3, np.random.default_rng(1))
    with pytest.raises(FileNotFoundError, match="no model.safetensors"):
        T.encode_views(routes, tmp_path, 3, np.random.default_rng(1))


def _route_views(routes, per_traj=8, turn=0.0, seed=0):
    """Views standing exactly on route frames (their latents), turned by `turn`: labels are checkable."""
    rng = np.random.default_rng(seed)
    traj = np.repeat(np.arange(len(routes.lengths)), per_traj)
    t = np.array([rng.integers(routes.lengths[j]) for j in traj])
    lat = np.stack([routes.latents[j][i] for j, i in zip(traj, t)])
    pose = np.stack([np.r_[routes.poses[j][0][i], routes.poses[j][1][i] + turn] for j, i in zip(traj, t)])
    return T.LatentViews(lat, pose, traj.astype(np.int64), t.astype(np.int64))


def test_view_pairs_are_labelled_from_the_views_pose():
    routes = FakePoseRoutes([20, 30], ["a/0", "b/0"])
    views = _route_views(routes, 5, turn=np.pi / 2)  # on the route, turned left by 90 degrees
    v, j, g = T.sample_view_pose_pairs(views, routes.lengths, 400, np.random.default_rng(0), 6)
    assert (j == views.traj[v]).all() and (g >= views.t[v]).all() and (g - views.t[v] <= 6).all() and (g < routes.lengths[j]).all()
    got = T.view_relative_pose(routes, views, v, g).numpy()
    # The route runs along +x one unit a frame; seen from a pose turned to +y the goal lies to the right.
    off = (g - views.t[v]).astype(np.float32)
    np.testing.assert_allclose(got, np.stack([np.zeros_like(off), -off, np.full_like(off, -np.pi / 2)], 1), atol=1e-5)
    for i in range(20):  # and to_local agrees
        pos, yaw = routes.poses[j[i]]
        xy, dy = to_local(pos[g[i]][None], yaw[g[i]][None], views.pose[v[i], :2], float(views.pose[v[i], 2]))
        np.testing.assert_allclose(got[i], [xy[0, 0], xy[0, 1], dy[0]], atol=1e-5)
    with pytest.raises(ValueError, match="no views"):
        T.sample_view_pose_pairs(T.LatentViews(views.latents[:0], views.pose[:0], views.traj[:0], views.t[:0]), routes.lengths, 4,
                                 np.random.default_rng(0), 6)  # fmt: skip


@pytest.mark.slow
def test_short_training_on_view_pairs_learns_them(tmp_path):
    routes = FakePoseRoutes([40, 40, 30, 30], ["a/0", "a/0", "b/0", "b/1"])
    views, val_views = _route_views(routes, 16, seed=0), _route_views(routes, 8, seed=1)
    cfg = T.CriticTrainConfig(steps=150, batch=32, lr=3e-3, warmup=10, val_every=75, ckpt_every=75, noise=0.0, pose_batch=64, view_share=0.5)
    before = T.evaluate_view_pose(GoalDistanceCritic(POSE), routes, val_views, pairs=256)
    T.train_critic(routes, routes, tmp_path / "run", cfg, POSE, views=views, val_views=val_views)
    critic = GoalDistanceCritic.from_pretrained(tmp_path / "run" / "final")
    after = T.evaluate_view_pose(critic, routes, val_views, pairs=256)
    assert after["xy_error"] < 0.5 * before["xy_error"] and after["xy_error"] < 0.6 * after["zero_xy_error"]
    m = json.loads((tmp_path / "run" / "final" / "metrics.json").read_text())
    assert m["chosen_by"] == "validation pose xy_error (route and view pairs)" and "pose_views" in m["validation"]
    with pytest.raises(ValueError, match="view_share"):
        T.CriticTrainConfig(view_share=1.5)
    with pytest.raises(ValueError, match="approach_share"):
        T.CriticTrainConfig(view_share=0.6, approach_share=0.5)


@pytest.mark.slow
def test_short_training_on_approach_pairs_learns_them(tmp_path):
    """Approach views are paired with their own frame t (offset 0): views turned by 60 degrees on the
    route read the goal frame beside them, which only the approach pairs teach."""
    routes = FakePoseRoutes([40, 40, 30, 30], ["a/0", "a/0", "b/0", "b/1"])
    appr, val_appr = _route_views(routes, 16, turn=np.pi / 3, seed=0), _route_views(routes, 8, turn=np.pi / 3, seed=1)
    v, j, g = T.sample_view_pose_pairs(appr, routes.lengths, 50, np.random.default_rng(0), 0)
    assert (g == appr.t[v]).all()
    cfg = T.CriticTrainConfig(steps=150, batch=32, lr=3e-3, warmup=10, val_every=75, ckpt_every=75, noise=0.0, pose_batch=64, view_share=0.0,
                              approach_share=0.5)  # fmt: skip

    def yaw_error(critic) -> float:  # mean |yaw^ - (-60 degrees)| on the validation views, degrees
        with torch.no_grad():
            y = critic.goal_pose(torch.from_numpy(val_appr.latents), routes.gather(val_appr.traj, val_appr.t))[:, 2].numpy()
        return float(np.degrees(np.abs(y + np.pi / 3)).mean())

    before = yaw_error(GoalDistanceCritic(POSE))
    T.train_critic(routes, routes, tmp_path / "run", cfg, POSE, approach=appr, val_approach=val_appr)
    m = json.loads((tmp_path / "run" / "final" / "metrics.json").read_text())
    assert m["chosen_by"] == "validation pose xy_error (with approach pairs)" and "pose_approach" in m["validation"]
    after = yaw_error(GoalDistanceCritic.from_pretrained(tmp_path / "run" / "final"))
    assert after < 15.0 < 0.5 * before  # the goal frame's -60 degree turn, learnt


def test_a_views_cache_of_other_settings_is_refused(tmp_path):
    import argparse

    routes = FakePoseRoutes([20, 30], ["a/0", "b/0"])
    a = argparse.Namespace(out=str(tmp_path), views=6, seed=0, views_vae=None)
    v = _route_views(routes, 2)
    np.savez(tmp_path / "views_train.npz", latents=v.latents, pose=v.pose, traj=v.traj, t=v.t)  # no record of its settings
    with pytest.raises(ValueError, match="views_train.npz: views made with other settings"):
        T._views(a, routes, routes)
    for part, per in (("train", 6), ("val", 4)):  # made with these settings: reused as it is
        np.savez(tmp_path / f"views_{part}.npz", latents=v.latents, pose=v.pose, traj=v.traj, t=v.t, made_with=np.array([per, 0, 2]))
    got, _ = T._views(a, routes, routes)
    np.testing.assert_array_equal(got.latents, v.latents)
    with pytest.raises(ValueError, match="other settings than --views 12"):
        T._views(argparse.Namespace(out=str(tmp_path), views=12, seed=0, views_vae=None), routes, routes)


def test_loop_states_are_rendered_from_their_poses_and_paired_with_their_goal(pipeline, tmp_path):  # noqa: F811
    """encode_loop_states: recorded closed-loop states (dataset, traj, goal frame, world pose) become
    views of their trajectory's scene from that pose, paired with the goal frame; a state of a
    trajectory outside the training routes is refused by name; render_at refuses bad poses."""
    from navwm.train.views import render_at

    base, data, cache = pipeline
    gnm, ds, trajs = _trajectories(data)
    names = gnm.traj_names(ds, "train")
    outside = [(d, n) for d in gnm.datasets for n in gnm.traj_names(d, "test")][0]  # cached, but not a training route
    routes = T.LatentRoutes(data, cache, {ds: names[:1]})
    tr = gnm.load_trajectory(ds, names[0])
    pose = np.array([[*tr.position[2], tr.yaw[2] + 0.4], [*tr.position[0], tr.yaw[0]]])
    f = tmp_path / "states.npz"
    np.savez(f, dataset=np.array([ds, ds]), traj=np.array([names[0], names[0]]), goal=np.array([5, 3]), pose=pose)
    views = T.encode_loop_states(routes, base / "vae" / "final", [f])
    assert len(views) == 2 and views.traj.tolist() == [0, 0] and views.t.tolist() == [5, 3]
    np.testing.assert_allclose(views.pose[:, :2] * gnm.spacing(ds), pose[:, :2], atol=1e-9)
    rgb = render_at([tr], np.zeros(2, np.int64), np.array([5, 3]), pose, 32).frames
    vae = load_vae(base / "vae" / "final")
    with torch.no_grad():
        want = vae.encode_scaled(torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255.0).numpy()
    np.testing.assert_allclose(views.latents.astype(np.float32), want, atol=2e-2, rtol=1e-2)
    v, j, g = T.sample_view_pose_pairs(views, routes.lengths, 8, np.random.default_rng(0), 0)
    assert (g == views.t[v]).all()  # paired with the episode's goal frame itself
    np.savez(tmp_path / "other.npz", dataset=np.array([outside[0]]), traj=np.array([outside[1]]), goal=np.array([3]), pose=pose[:1])
    with pytest.raises(ValueError, match=f"other.npz: a state of trajectory {outside[0]}/{outside[1]}, which is not among the training routes"):
        T.encode_loop_states(routes, base / "vae" / "final", [tmp_path / "other.npz"])
    with pytest.raises(ValueError, match="finite"):
        render_at([tr], np.zeros(1, np.int64), np.array([3]), np.array([[np.nan, 0.0, 0.0]]), 32)
    with pytest.raises(ValueError, match="beyond trajectory"):
        render_at([tr], np.zeros(1, np.int64), np.array([len(tr)]), pose[:1], 32)
