"""The RGB goal reader: its pairs carry the right pose and step labels, mirroring negates the lateral
parts, the network round-trips through its folder strictly and refuses bad input by name, a short
training run learns a pose that is readable from the frames and resumes exactly, and a Predictor
with a reader attached steers by it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from navwm.geometry import to_local
from navwm.model.goal_reader import GoalReader, GoalReaderConfig, GoalReaderError, reader_loss
from navwm.train import goal_reader as T

TINY = GoalReaderConfig(image_size=16, channels=(8, 8), fuse=8, hidden=32, dropout=0.0, max_offset=12)


def fake_routes(lengths, scenes, size=16, seed=0) -> T.Routes:
    """Trajectories on circles-and-lines of a flat world whose frames show the robot's pose: channel 0
    its x, 1 its y, 2 cos yaw (a frame that names its pose, so a relative pose can be learned)."""
    rng = np.random.default_rng(seed)
    pos, yaw, frames = [], [], []
    for n in lengths:
        th = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0, 0.35, n))
        xy = rng.uniform(-2, 2, 2) + np.cumsum(np.stack([np.cos(th), np.sin(th)], 1) * 0.25, 0)
        pos.append(xy), yaw.append(th)
        img = np.zeros((n, size, size, 3), np.float64)
        img[..., 0] = (0.5 + xy[:, 0, None, None] / 12).clip(0, 1)
        img[..., 1] = (0.5 + xy[:, 1, None, None] / 12).clip(0, 1)
        img[:, : size // 2, :, 2] = (0.5 + 0.5 * np.cos(th))[:, None, None]
        img[:, size // 2 :, :, 2] = (0.5 + 0.5 * np.sin(th))[:, None, None]
        frames.append((img * 255).round().astype(np.uint8))
    lengths = np.asarray(lengths, np.int64)
    return T.Routes(ids=[("d", f"t{i}") for i in range(len(lengths))], scenes=np.unique(scenes, return_inverse=True)[1],
                    start=np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths=lengths, position=np.concatenate(pos),
                    yaw=np.concatenate(yaw), spacing=np.full(len(lengths), 0.25), frames=np.concatenate(frames))  # fmt: skip


def test_route_and_scene_pairs_are_labelled_with_the_goal_pose():
    r = fake_routes([30, 20, 40], ["a", "a", "b"])
    p = T.sample_pairs(r, 2000, np.random.default_rng(0), max_offset=12, scene_share=0.3, max_range_m=3.0)
    route, scene = p.steps >= 0, p.steps < 0
    assert abs(scene.mean() - 0.3) < 0.05
    traj = np.searchsorted(r.start, p.rz, side="right") - 1
    traj_g = np.searchsorted(r.start, p.rg, side="right") - 1
    # Route pairs: one trajectory, the goal exactly `steps` frames ahead, every offset 1..12.
    assert (traj[route] == traj_g[route]).all()
    np.testing.assert_array_equal(p.rg[route] - p.rz[route], p.steps[route])
    assert set(np.unique(p.steps[route])) == set(range(1, 13))
    # Scene pairs: another trajectory (or frame) of the same scene, within range.
    assert (r.scenes[traj[scene]] == r.scenes[traj_g[scene]]).all()
    assert (np.hypot(*(r.position[p.rg[scene]] - r.position[p.rz[scene]]).T) <= 3.0).all()
    # The label is the goal frame's pose in the frame's robot frame, in spacing units.
    for i in np.flatnonzero(route)[:20].tolist() + np.flatnonzero(scene)[:20].tolist():
        xy, yaw = to_local(r.position[p.rg[i]][None], r.yaw[p.rg[i]][None], r.position[p.rz[i]], float(r.yaw[p.rz[i]]))
        np.testing.assert_allclose(p.pose[i], [xy[0, 0] / 0.25, xy[0, 1] / 0.25, yaw[0]], atol=1e-4)
    # An evaluation band narrows the offsets.
    band = T.sample_pairs(r, 300, np.random.default_rng(1), max_offset=12, offsets=(5, 8))
    assert band.steps.min() >= 5 and band.steps.max() <= 8
    with pytest.raises(ValueError, match="offers offsets"):
        T.sample_pairs(r, 10, np.random.default_rng(0), max_offset=12, offsets=(50, 60))


def test_view_pairs_read_the_rendered_view_and_label_from_its_pose():
    import dataclasses

    r = fake_routes([30, 20], ["a", "a"])
    rng = np.random.default_rng(0)
    vt, vj = np.array([3, 10, 0]), np.array([0, 0, 1])
    vpose = np.stack([np.r_[r.position[r.start[j] + t] + [0.3, -0.2], r.yaw[r.start[j] + t] + 1.0] for j, t in zip(vj, vt)])
    views = np.full((3, 16, 16, 3), 7, np.uint8) + np.arange(3, dtype=np.uint8)[:, None, None, None]
    r = dataclasses.replace(r, view_frames=views, view_pose=vpose, view_traj=vj, view_t=vt)
    p = T.sample_pairs(r, 600, rng, max_offset=12, scene_share=0.2, view_share=0.5)
    assert abs(p.view.mean() - 0.5) < 0.07 and (p.steps[p.view] == -1).all() and abs((p.steps < 0).mean() - 0.7) < 0.07  # scene_share is of all pairs
    for i in np.flatnonzero(p.view)[:30]:
        v = p.rz[i]
        j, g = vj[v], p.rg[i]
        assert r.start[j] + vt[v] <= g < r.start[j] + r.lengths[j]  # the goal: the view's route, at or after its frame
        xy, yaw = to_local(r.position[g][None], r.yaw[g][None], vpose[v, :2], float(vpose[v, 2]))
        np.testing.assert_allclose(p.pose[i], [xy[0, 0] / 0.25, xy[0, 1] / 0.25, yaw[0]], atol=1e-4)
    obs, goal, _, _ = T.batch_tensors(r, p)
    np.testing.assert_allclose(obs[p.view, 0, 0, 0].numpy() * 255, 7 + p.rz[p.view], atol=1e-3)  # the view's own pixels
    np.testing.assert_allclose(obs[~p.view].numpy(), torch.from_numpy(r.frames[p.rz[~p.view]]).permute(0, 3, 1, 2).numpy() / 255.0)
    assert "views" in T.eval_pairs(r, 32, 12, 0)
    with pytest.raises(ValueError, match="no rendered views"):
        T.sample_view_pairs(fake_routes([10], ["a"]), 4, rng, 5)


def test_mirroring_flips_both_frames_and_negates_lateral_pose():
    r = fake_routes([30, 30], ["a", "a"])
    p = T.sample_pairs(r, 64, np.random.default_rng(0), max_offset=10)
    obs0, goal0, pose0, _ = T.batch_tensors(r, p)
    obs1, goal1, pose1, steps = T.batch_tensors(r, p, np.random.default_rng(3), jitter=0.0)
    flip = (pose1[:, 1] != pose0[:, 1]) | (pose1[:, 2] != pose0[:, 2])
    assert 10 < int(flip.sum()) < 54
    torch.testing.assert_close(pose1[flip], pose0[flip] * torch.tensor([1.0, -1.0, -1.0]))
    torch.testing.assert_close(obs1[flip], obs0[flip].flip(-1))
    torch.testing.assert_close(goal1[flip], goal0[flip].flip(-1))
    torch.testing.assert_close(obs1[~flip], obs0[~flip])
    np.testing.assert_array_equal(steps.numpy(), p.steps)
    jit = T.batch_tensors(r, p, np.random.default_rng(3), jitter=0.3)[0]
    assert jit.min() >= 0 and jit.max() <= 1 and not torch.equal(jit, obs1)


def test_loss_is_lowest_at_the_true_pose_and_counts_known_steps_only():
    target = torch.tensor([[8.0, 4.0, 0.5], [2.0, -1.0, -0.3]])
    good = torch.tensor([[2.0, 1.0, float(np.cos(0.5)), float(np.sin(0.5)), float(np.log1p(10))],
                         [0.5, -0.25, float(np.cos(-0.3)), float(np.sin(-0.3)), 0.0]])  # fmt: skip
    steps = torch.tensor([10, -1])
    l_good, parts = reader_loss(good, target, 4.0, steps)
    assert l_good < 1e-6 and parts["steps"] < 1e-6
    for i, d in ((0, 0.5), (1, -0.5), (2, 0.3), (3, 0.3)):
        bad = good.clone()
        bad[0, i] += d
        assert reader_loss(bad, target, 4.0, steps)[0] > l_good + 1e-4, i
    bad = good.clone()
    bad[1, 4] = 5.0  # the steps of a scene pair are unknown: no loss on them
    torch.testing.assert_close(reader_loss(bad, target, 4.0, steps)[0], l_good)


def test_reader_round_trip_strict_load_and_bad_input(tmp_path):
    torch.manual_seed(0)
    m = GoalReader(TINY).eval()
    obs, goal = torch.rand(3, 3, 16, 16), torch.rand(1, 3, 16, 16)
    est = m.estimate(obs, goal)
    assert est.shape == (3, 4) and torch.isfinite(est).all() and (est[:, 3] >= 0).all()
    m.save_pretrained(tmp_path / "r", metrics={"step": 1})
    back = GoalReader.from_pretrained(tmp_path / "r")
    torch.testing.assert_close(back.estimate(obs, goal), est, atol=0, rtol=0)
    assert json.loads((tmp_path / "r" / "metrics.json").read_text()) == {"step": 1}
    T.main(["--export", str(tmp_path / "r"), str(tmp_path / "half")])  # the shipped copy: float16 weights, read back as float32
    half = GoalReader.from_pretrained(tmp_path / "half")
    assert all(v.dtype == torch.float32 for v in half.state_dict().values())
    torch.testing.assert_close(half.estimate(obs, goal), est, atol=2e-2, rtol=2e-2)
    assert json.loads((tmp_path / "half" / "metrics.json").read_text())["weights"] == "float16"
    assert (tmp_path / "half" / "model.safetensors").stat().st_size < 0.6 * (tmp_path / "r" / "model.safetensors").stat().st_size
    with pytest.raises(ValueError, match=r"obs must be \(B, 3, 16, 16\)"):
        m(torch.rand(2, 3, 32, 32), goal)
    with pytest.raises(ValueError, match="goal must be"):
        m(obs, torch.rand(1, 16, 16, 3))
    with pytest.raises(GoalReaderError, match="does not exist"):
        GoalReader.from_pretrained(tmp_path / "nope")
    with pytest.raises(SystemExit) as e:  # the CLI says it in one line, naming the folder
        T.main(["--export", str(tmp_path / "nope"), str(tmp_path / "out")])
    assert e.value.code == 2 and not (tmp_path / "out").exists()
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())
    (tmp_path / "r" / "config.json").write_text(json.dumps({**cfg, "type": "navwm-critic"}))
    with pytest.raises(GoalReaderError, match="type tag"):
        GoalReader.from_pretrained(tmp_path / "r")
    (tmp_path / "r" / "config.json").write_text(json.dumps({**cfg, "fuse": 16}))
    with pytest.raises(GoalReaderError, match="keys / shapes differ"):
        GoalReader.from_pretrained(tmp_path / "r")
    with pytest.raises(ValueError, match="divisible"):
        GoalReaderConfig(image_size=20, channels=(8, 8, 8))


@pytest.mark.slow
def test_short_training_learns_the_goal_pose_and_resumes_exactly(tmp_path):
    tr, va = fake_routes([40, 40, 30, 30], ["a", "a", "b", "b"]), fake_routes([30, 30], ["c", "c"], seed=1)
    cfg = T.ReaderTrainConfig(steps=400, batch=32, lr=3e-3, warmup=10, val_every=200, ckpt_every=100, val_pairs=128, scene_share=0.2,
                              max_range_m=4.0, jitter=0.0)  # fmt: skip
    pairs = T.eval_pairs(va, 128, TINY.max_offset, 0)
    torch.manual_seed(0)
    before = T.evaluate_reader(GoalReader(TINY), va, pairs)["all"]
    T.train_reader(tr, va, tmp_path / "full", cfg, TINY)
    full = GoalReader.from_pretrained(tmp_path / "full" / "final")
    after = T.evaluate_reader(full, va, pairs)["all"]
    assert after["pos_m"] < 0.7 * before["pos_m"] and after["within_05"] > 1.5 * before["within_05"]
    metrics = json.loads((tmp_path / "full" / "final" / "metrics.json").read_text())
    assert metrics["chosen_by"].startswith("validation bearing error") and metrics["step"] in (200, 400)
    # Stopped after step 200 (its checkpoint) and resumed: the same weights as one uninterrupted run.
    assert T.train_reader(tr, va, tmp_path / "part", cfg, TINY, stop_after=200) is None
    assert not (tmp_path / "part" / "final").exists()
    T.train_reader(tr, va, tmp_path / "part", cfg, TINY)
    resumed = GoalReader.from_pretrained(tmp_path / "part" / "final")
    for (k, a), (_, b) in zip(full.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0, msg=k)


def test_predictor_steers_by_an_attached_reader(tmp_path):
    from navwm.inference import Predictor
    from navwm.model.config import preset
    from navwm.model.navwm import NavWM

    torch.manual_seed(0)
    pr = Predictor(NavWM(preset("tiny")).eval())
    s = pr.cfg.frames.image_size
    assert not pr.has_goal_estimate
    rng = np.random.default_rng(0)
    ctx = rng.integers(0, 255, (pr.cfg.frames.context, s, s, 3), dtype=np.uint8)
    obs, goal = ctx[-1], rng.integers(0, 255, (s, s, 3), dtype=np.uint8)
    reader = GoalReader(GoalReaderConfig(image_size=s, channels=(8, 8), fuse=8, hidden=16))
    with torch.no_grad():
        reader.head[-1].bias.copy_(torch.tensor([1.5, -0.5, 0.0, 1.0, float(np.log1p(7.0))]))
        reader.head[-1].weight.zero_()
    reader.save_pretrained(tmp_path / "ck" / "goal_reader")
    pr.attach_planning(tmp_path / "ck")
    assert pr.has_goal_estimate and pr.goal_reader is not None
    est = pr.estimate_goal(pr.encode(ctx, obs, goal), goal)
    np.testing.assert_allclose(est, [1.5 * 4.0, -0.5 * 4.0, np.pi / 2, 7.0], atol=1e-5)
    assert pr.predict(ctx, obs, goal, imagine=False).goal_estimate is not None
    other = s * 2
    with pytest.raises(ValueError, match=f"reads {other}"):
        pr.attach_goal_reader(GoalReader(GoalReaderConfig(image_size=other, channels=(8, 8), fuse=8, hidden=16)))
