"""Tests for navwm.model.goal_verifier and its trainer: inputs, the grid reading, bad input named, the
combination with the critic, checkpoints, the Predictor's near-goal wiring, learning where a warped goal stands."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
import torch

from navwm.model.goal_verifier import (GoalVerifier, GoalVerifierConfig, GoalVerifierError, beyond_verifier, combine_readings, polar_poses,
                                       verifier_inputs)  # fmt: skip
from navwm.train.goal_verifier import NEGATIVE_RANGE_M, GoalVerifierTrainConfig, bearing_errors, negative_range, negatives, train_goal_verifier


def _intrinsics(s=16, hfov=90.0):
    from navwm.camera import CameraIntrinsics

    return CameraIntrinsics.from_fov(s, s, hfov)


def _scene(n=6, s=16, seed=0, poses=None):
    """Random textured frames with a depth of 1.5-4 m and goals that are the frames warped to `poses`
    (or to random poses in reach): what a verifier has to find again."""
    g = torch.Generator().manual_seed(seed)
    frame = torch.nn.functional.interpolate(torch.rand(n, 3, s // 4, s // 4, generator=g), size=(s, s), mode="nearest")
    depth = torch.rand(n, 1, 1, 1, generator=g).expand(n, 1, s, s)[:, 0] * 2.5 + 1.5
    rng = np.random.default_rng(seed)
    if poses is None:
        r, b = rng.uniform(0.4, 1.2, n), np.radians(rng.uniform(-30, 30, n))
        poses = np.stack([r * np.cos(b), r * np.sin(b), b + np.radians(rng.uniform(-20, 20, n))], 1)
    from navwm.model.warp import forward_warp

    w = forward_warp(frame, depth.contiguous(), torch.tensor(poses, dtype=torch.float32), _intrinsics(s), supersample=1)
    return {"frame": (frame.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8), "goal": (w.warped.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8),
            "depth": depth.numpy().astype(np.float32), "pose": np.asarray(poses, np.float64)}  # fmt: skip


def test_config_and_inputs_refuse_bad_values_by_name():
    with pytest.raises(ValueError, match="combine"):
        GoalVerifierConfig(combine="max")
    with pytest.raises(ValueError, match="near_m"):
        GoalVerifierConfig(near_m=0)
    with pytest.raises(ValueError, match="far_gate"):
        GoalVerifierConfig(far_gate=1.5)
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="confidence_gate"):
            GoalVerifierConfig(confidence_gate=bad)
    with pytest.raises(ValueError, match="multiple of 16"):
        GoalVerifierConfig(image_size=20)
    with pytest.raises(ValueError, match="positive ranges"):
        GoalVerifierConfig(ranges_m=(0.0, 1.0))
    net = GoalVerifier(GoalVerifierConfig(image_size=16, channels=8))
    d = _scene(n=3)
    f = torch.from_numpy(d["frame"]).permute(0, 3, 1, 2).float() / 255
    x = verifier_inputs(f, f, torch.from_numpy(d["depth"]), torch.zeros(3, 3), _intrinsics())
    assert x.shape == (3, 10, 16, 16) and bool(torch.isfinite(x).all())
    assert net(x).shape == (3,)
    with pytest.raises(ValueError, match=r"need inputs \(P, 10, 16, 16\)"):
        net(x[:, :6])
    with pytest.raises(ValueError, match="GoalVerifier.read: need frame and goal"):
        net.read(f[:1], f[:1, :, :8], torch.from_numpy(d["depth"][:1]), _intrinsics())
    bad = f[:1].clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        net.read(bad, f[:1], torch.from_numpy(d["depth"][:1]), _intrinsics())


def test_read_searches_the_grid_then_refines_around_its_best():
    cfg = GoalVerifierConfig(image_size=16, channels=8, ranges_m=(0.5, 1.0), bearings_deg=(-20.0, 0.0, 20.0), yaw_offsets_deg=(0.0,))
    net = GoalVerifier(cfg)
    grid = net.coarse_grid()
    assert grid.shape == (6, 3)
    np.testing.assert_allclose(torch.hypot(grid[:, 0], grid[:, 1]).numpy(), [0.5] * 3 + [1.0] * 3, rtol=1e-6)
    fine = net.fine_grid(grid[4])  # range 1 m, bearing 0
    assert fine.shape == (3 * 5 * 3, 3)
    r = torch.hypot(fine[:, 0], fine[:, 1])
    assert math.isclose(float(r.min()), math.exp(-0.15), rel_tol=1e-5) and math.isclose(float(r.max()), math.exp(0.15), rel_tol=1e-5)
    d = _scene(n=1)
    f = torch.from_numpy(d["frame"]).permute(0, 3, 1, 2).float() / 255
    out = net.read(f, f, torch.from_numpy(d["depth"]), _intrinsics())
    assert out.shape == (3,) and np.isfinite(out).all() and 0.4 < math.hypot(out[0], out[1]) < 1.2


def test_scores_run_at_the_verifiers_precision_and_the_predictor_sets_its_own(monkeypatch):
    """GoalVerifier.precision: float32 scores are the CNN's own float32 outputs on verifier_inputs; bfloat16
    ones differ from them, by rounding; None takes the CPU's (navwm.inference.default_precision);
    a Predictor hands its precision to the verifier it attaches; bad values are named."""
    import navwm.inference as inference

    cfg = GoalVerifierConfig(image_size=16, channels=8, ranges_m=(0.5, 1.0), bearings_deg=(-20.0, 0.0, 20.0), yaw_offsets_deg=(0.0,))
    torch.manual_seed(0)
    net = GoalVerifier(cfg, precision="float32")
    d = _scene(n=1)
    f = torch.from_numpy(d["frame"]).permute(0, 3, 1, 2).float() / 255
    g = torch.from_numpy(d["goal"]).permute(0, 3, 1, 2).float() / 255
    depth, grid = torch.from_numpy(d["depth"]), net.coarse_grid()
    n = len(grid)
    with torch.no_grad():
        want = net(verifier_inputs(f.expand(n, -1, -1, -1), g.expand(n, -1, -1, -1), depth.expand(n, -1, -1), grid, _intrinsics()))
    got = net.scores(f, g, depth, grid, _intrinsics())
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    net.precision = "bfloat16"
    low = net.scores(f, g, depth, grid, _intrinsics())
    assert not torch.equal(low, want)
    torch.testing.assert_close(low, want, rtol=0, atol=0.2)  # the scores are of order 1
    for expect in ("bfloat16", "float32"):
        monkeypatch.setattr(inference, "default_precision", lambda expect=expect: expect)
        assert GoalVerifier(cfg).precision == expect
    with pytest.raises(ValueError, match="precision must be.*'half'"):
        GoalVerifier(cfg, precision="half")
    from test_frame_refiner import _tiny_predictor

    pr = _tiny_predictor()
    s = pr.cfg.frames.image_size
    pr.attach_goal_verifier(GoalVerifier(GoalVerifierConfig(image_size=s, channels=8), precision="bfloat16"))
    assert pr.goal_verifier.precision == pr.precision


def test_reading_confidence_is_the_coarse_softmax_peak(monkeypatch):
    """`reading` gives `read`'s pose and the peak of the coarse pass's softmax: 1 / G for a flat score, near 1
    where one pose of the grid stands out."""
    cfg = GoalVerifierConfig(image_size=16, channels=8, ranges_m=(0.5, 1.0), bearings_deg=(-20.0, 0.0, 20.0), yaw_offsets_deg=(0.0,))
    net = GoalVerifier(cfg, precision="float32")
    d = _scene(n=1)
    f = torch.from_numpy(d["frame"]).permute(0, 3, 1, 2).float() / 255
    depth = torch.from_numpy(d["depth"])
    pose, conf = net.reading(f, f, depth, _intrinsics())
    np.testing.assert_array_equal(pose, net.read(f, f, depth, _intrinsics()))
    assert 1 / 6 <= conf <= 1.0
    grid = net.coarse_grid()
    peak = torch.zeros(len(grid))
    peak[4] = 20.0  # one coarse pose far above the rest
    monkeypatch.setattr(net, "scores", lambda fr, g, dp, poses, k: peak if len(poses) == len(grid) else torch.zeros(len(poses)))
    pose, conf = net.reading(f, f, depth, _intrinsics())
    assert conf > 0.999 and math.isclose(math.hypot(pose[0], pose[1]), 1.0 * math.exp(-0.15), rel_tol=1e-5)  # the fine grid's first
    monkeypatch.setattr(net, "scores", lambda fr, g, dp, poses, k: torch.zeros(len(poses)))
    assert math.isclose(net.reading(f, f, depth, _intrinsics())[1], 1 / 6, rel_tol=1e-9)


def test_beyond_verifier_raises_a_near_range_and_keeps_the_bearing():
    sp = 0.25
    c = np.array([2.0, 2.0, 0.3, 7.0])  # 0.71 m at 45 degrees
    out = beyond_verifier(c, 3.0, sp)
    assert math.isclose(math.hypot(out[0], out[1]) * sp, 3.0, rel_tol=1e-12)
    assert math.isclose(math.atan2(out[1], out[0]), math.pi / 4, rel_tol=1e-12) and out[2] == 0.3 and out[3] == 7.0
    far = np.array([20.0, -4.0, 0.0, 30.0])
    np.testing.assert_array_equal(beyond_verifier(far, 3.0, sp), far)  # already beyond: unchanged
    np.testing.assert_allclose(beyond_verifier(np.zeros(4), 3.0, sp)[:2], [12.0, 0.0])  # no bearing at all: straight ahead
    with pytest.raises(ValueError, match="beyond_verifier"):
        beyond_verifier(np.array([np.nan, 0, 0, 0]), 3.0, sp)


def test_combine_readings_means_the_bearings_or_replaces():
    sp = 0.25
    critic = np.array([8.0, 0.0, 0.0, 12.0])  # 2 m straight ahead, in spacing units
    b = math.radians(40.0)
    ver = np.array([1.0 * math.cos(b), 1.0 * math.sin(b), 0.3])  # 1 m at 40 degrees, metres
    m = combine_readings(critic, ver, sp, "mean")
    assert math.isclose(math.degrees(math.atan2(m[1], m[0])), 20.0, abs_tol=1e-9)
    assert math.isclose(math.hypot(m[0], m[1]) * sp, 1.5, rel_tol=1e-9) and m[2] == 0.3 and m[3] == 12.0
    r = combine_readings(critic, ver, sp, "replace")
    np.testing.assert_allclose(r, [ver[0] / sp, ver[1] / sp, 0.3, 12.0])
    with pytest.raises(ValueError, match="mode must be one of"):
        combine_readings(critic, ver, sp, "max")
    with pytest.raises(ValueError, match="finite critic reading"):
        combine_readings(critic[:3], ver, sp)


def test_checkpoint_round_trip_and_broken_folders_are_named(tmp_path):
    net = GoalVerifier(GoalVerifierConfig(image_size=16, channels=8, near_m=2.5, combine="replace"))
    net.save_pretrained(tmp_path / "v", metrics={"val": {"bearing_deg": 1.0}})
    back = GoalVerifier.from_pretrained(tmp_path / "v")
    assert back.config == net.config
    for k, v in net.state_dict().items():
        torch.testing.assert_close(back.state_dict()[k], v)
    with pytest.raises(GoalVerifierError, match="does not exist"):
        GoalVerifier.from_pretrained(tmp_path / "none")
    (tmp_path / "v" / "config.json").write_text('{"type": "navwm-frame-refiner", "version": 1}')
    with pytest.raises(GoalVerifierError, match="not a goal-verifier config"):
        GoalVerifier.from_pretrained(tmp_path / "v")


def test_negatives_cover_the_three_kinds():
    rng = np.random.default_rng(0)
    true = np.array([1.0, 1.0, 0.5])  # 45 degrees, 1.41 m
    neg = negatives(true, 30, rng)
    assert neg.shape == (30, 3) and np.isfinite(neg).all()
    b = np.degrees(np.arctan2(neg[:, 1], neg[:, 0]))
    pulled = b[1::3]  # the bearing pulled towards ahead: between 0 and the true 45 degrees
    assert (pulled >= -1e-9).all() and (pulled <= 45 * 0.7 + 1e-9).all()
    assert np.abs(b[2::3]).max() <= 65 + 1e-9
    with pytest.raises(ValueError, match="steps must be >= 1"):
        GoalVerifierTrainConfig(steps=0)
    with pytest.raises(ValueError, match="min_range_m"):
        GoalVerifierTrainConfig(min_range_m=3.0, max_range_m=1.0)
    with pytest.raises(ValueError, match="range_law"):
        GoalVerifierTrainConfig(range_law="normal")
    # A grid that reaches farther stretches the uniform negatives with it; the default grid keeps NEGATIVE_RANGE_M.
    assert negative_range(GoalVerifierConfig()) == NEGATIVE_RANGE_M
    far = negative_range(GoalVerifierConfig(ranges_m=(0.5, 2.0, 11.5)))
    assert far == (NEGATIVE_RANGE_M[0], 1.25 * 11.5)
    r = np.hypot(*negatives(true, 300, np.random.default_rng(1), far)[2::3, :2].T)
    assert r.min() >= far[0] - 1e-9 and r.max() <= far[1] + 1e-9 and r.max() > NEGATIVE_RANGE_M[1]


def test_training_learns_to_rank_the_true_warp_first():
    """Goals are the frames warped to a known pose: after a short training the true pose outscores
    the perturbed ones on most held-out pairs (chance: 1 in 3). At 32 px: at 16 px the last block's
    GroupNorm normalises one or two values a group, the scores collapse to a constant and a tie
    ranked the true pose (row 0) first, which is why the win is strict."""
    cfg = GoalVerifierConfig(image_size=32, channels=8)
    train = _scene(n=48, s=32, seed=1)
    tcfg = GoalVerifierTrainConfig(steps=100, batch=8, negatives=7, lr=3e-3, log_every=100)
    model = train_goal_verifier(train, tcfg, cfg, _intrinsics(32))
    test = _scene(n=16, s=32, seed=2)
    rng = np.random.default_rng(5)
    wins = 0
    for i in range(16):
        hyp = np.concatenate([test["pose"][i][None], negatives(test["pose"][i], 6, rng)[0::3]])  # the true pose and perturbed ones
        f = torch.from_numpy(test["frame"][i : i + 1]).permute(0, 3, 1, 2).float() / 255
        g = torch.from_numpy(test["goal"][i : i + 1]).permute(0, 3, 1, 2).float() / 255
        s = model.scores(f, g, torch.from_numpy(test["depth"][i : i + 1]), torch.tensor(hyp, dtype=torch.float32), _intrinsics(32))
        wins += int(bool((s[0] > s[1:]).all()))
    assert wins >= 12, f"the true pose ranked strictly first on {wins} / 16 held-out pairs (chance: ~5)"
    e = bearing_errors(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([[1.0, 1.0], [1.0, 0.0]]))
    np.testing.assert_allclose(e, [45.0, 90.0])


def test_predictor_combines_near_readings_only(tmp_path, monkeypatch):
    from test_frame_refiner import _tiny_predictor

    pr = _tiny_predictor()
    s = pr.cfg.frames.image_size
    with pytest.raises(ValueError, match="goal verifier reads"):
        pr.attach_goal_verifier(GoalVerifier(GoalVerifierConfig(image_size=2 * s if s % 16 == 0 else 16 * (s // 16 + 1))))
    net = GoalVerifier(GoalVerifierConfig(image_size=s, channels=8, near_m=3.0, combine="replace", ranges_m=(1.0,), bearings_deg=(30.0,),
                                          yaw_offsets_deg=(0.0,), refine_range=0.0, refine_bearing_deg=(0.0,), refine_yaw_deg=(0.0,)))  # fmt: skip
    net.save_pretrained(tmp_path / "ck" / "goal_verifier")
    pr.attach_planning(tmp_path / "ck")
    assert pr.goal_verifier is not None
    sp = 0.25
    enc = types.SimpleNamespace(obs_image=torch.rand(1, 3, s, s), warp_depth=torch.full((1, s, s), 2.0), prior_depth=None, goal_latent=torch.zeros(1),
                                obs_latent=torch.zeros(1))  # fmt: skip
    goal = np.zeros((s, s, 3), np.uint8)
    assert not pr.has_goal_head and pr.goal_reader is None
    far = np.array([20.0, 0.0, 0.0, 30.0])  # 5 m: beyond near_m, the critic's reading stays
    monkeypatch.setattr(pr, "critic_goal_estimate", lambda z, g: far.copy())
    monkeypatch.setattr(pr, "critic_goal_reading", lambda z, g: (far.copy(), 0.05))
    np.testing.assert_array_equal(pr.estimate_goal(enc, goal, spacing=sp, verify=True), far)
    near = np.array([4.0, 0.0, 0.0, 6.0])  # 1 m: the verifier's one-pose grid answers 1 m at 30 degrees
    monkeypatch.setattr(pr, "critic_goal_estimate", lambda z, g: near.copy())
    monkeypatch.setattr(pr, "critic_goal_reading", lambda z, g: (near.copy(), 0.05))
    np.testing.assert_array_equal(pr.estimate_goal(enc, goal, spacing=sp), near)  # not asked: the critic's alone
    out = pr.estimate_goal(enc, goal, spacing=sp, verify=True)
    np.testing.assert_allclose(out[:2] * sp, [math.cos(math.radians(30)), math.sin(math.radians(30))], atol=1e-6)
    assert out[3] == 6.0
    # A one-pose grid is always sure of itself (softmax peak 1): a gate below 1 keeps the reading; an unsure
    # reading (scripted peak 0.02 under a gate of 0.05) is read as beyond the grid, at near_m on the critic's bearing.
    pr.goal_verifier.config.confidence_gate = 0.05
    np.testing.assert_allclose(pr.estimate_goal(enc, goal, spacing=sp, verify=True)[:2] * sp, out[:2] * sp, atol=1e-6)
    real = pr.goal_verifier.reading
    monkeypatch.setattr(pr.goal_verifier, "reading", lambda *a: (real(*a)[0], 0.02))
    gated = pr.estimate_goal(enc, goal, spacing=sp, verify=True)
    np.testing.assert_allclose(gated, [3.0 / sp, 0.0, 0.0, 6.0])
    monkeypatch.setattr(pr.goal_verifier, "reading", real)
    pr.goal_verifier.config.confidence_gate = 0.0
    pr.goal_verifier.config.far_gate = 0.3  # a goal the critic does not recognise (p_far 0.5): the critic's reading
    monkeypatch.setattr(pr, "critic_goal_reading", lambda z, g: (near.copy(), 0.5))
    np.testing.assert_array_equal(pr.estimate_goal(enc, goal, spacing=sp, verify=True), near)
    pr.attach_goal_verifier(None)
    with pytest.raises(ValueError, match="no goal verifier attached"):
        pr.estimate_goal(enc, goal, spacing=sp, verify=True)
    from navwm.eval.planner import PlannerConfig, PlannerError, plan

    ctx = np.zeros((pr.cfg.frames.context, s, s, 3), np.uint8)
    with pytest.raises(PlannerError, match="no goal verifier"):
        plan(pr, ctx, goal, goal, config=PlannerConfig(scorer="intent", verify_goal=True))
    assert polar_poses(torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([0.0])).shape == (1, 3)


def test_trainer_refuses_bad_folders_and_values_in_one_line(tmp_path, capsys):
    from navwm.train.goal_verifier import main

    with pytest.raises(SystemExit) as e:
        main(["--ckpt", str(tmp_path / "nowhere"), "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "nowhere" in err and len(err.strip().splitlines()) == 1
    assert err.startswith("navwm-train-goal-verifier: error:")
    for flag, value, says in (("--steps", "0", "steps must be >= 1"), ("--max-range-m", "0.1", "min_range_m <= max_range_m"),
                              ("--near", "0", "near_m must be a positive"), ("--ranges", "1,far", "--ranges '1,far'"),
                              ("--ranges", "0,1", "positive ranges")):
        with pytest.raises(SystemExit) as e:
            main(["--ckpt", str(tmp_path / "nowhere"), "--data", str(tmp_path), "--out", str(tmp_path / "run"), flag, value])
        err = capsys.readouterr().err
        assert e.value.code == 2 and says in err and len(err.strip().splitlines()) == 1, err
