"""Planners: the foresight planner picks the candidate whose imagined end frame is the goal; CEM
converges on a toy score; network evaluations are counted exactly."""

from __future__ import annotations

import dataclasses

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from navwm.eval import planner as P
from navwm.inference import Prediction, Predictor
from navwm.model.config import preset
from navwm.model.navwm import NavWM

K, N, C, H = 4, 2, 4, 8
SIZE = 32


class StubPredictor:
    """The Predictor surface the planner uses, with scripted proposals and imagination: candidate
    `winner` imagines the goal itself as its last frame, the others imagine noise."""

    def __init__(self, goal: np.ndarray, winner: int, probs: np.ndarray):
        self.cfg = SimpleNamespace(frames=SimpleNamespace(context=2, horizon=N, image_size=SIZE, spacing=0.25, hfov_deg=90.0, camera_height=0.5))
        self.has_trajectory = self.has_world_model = True
        self.has_reasoning = False
        self.critic = self.foresight_weights = None
        self.device = torch.device("cpu")
        self.goal, self.winner, self.probs = goal, winner, probs
        rng = np.random.default_rng(1)
        self.goal_latent = torch.from_numpy(rng.standard_normal((C, H, H))).float()
        self.latents = torch.from_numpy(rng.standard_normal((K, N, C, H, H))).float()
        self.latents[winner, -1] = self.goal_latent
        self.frames = rng.integers(0, 256, (K, N, SIZE, SIZE, 3), dtype=np.uint8)
        self.frames[winner, -1] = goal
        self.waypoints = np.stack([np.stack([[i + 1.0, 0.5 * (k - 1.5) * (i + 1), 0.0] for i in range(N)]) for k in range(K)])

    def network_modules(self):
        return {}

    def reason_current(self, enc):
        return None  # no current-frame maps: safety falls back to the future-pose maps

    def encode(self, context, obs, goal=None):
        return SimpleNamespace(obs_latent=torch.zeros(1, C, H, H))

    def encode_images(self, images):
        return self.goal_latent[None]

    def predict(self, context, obs, goal=None, spacing=None, imagine=True, reason=True, steps=None, seed=0, encoded=None):
        p = Prediction(waypoints=self.waypoints, probs=self.probs, targets=self.waypoints[:, -1, :2], anchors=self.waypoints[:, -1, :2], spacing=spacing)
        if imagine:
            p.latents, p.frames = self.latents, self.frames
        return p


@pytest.fixture()
def goal():
    return np.random.default_rng(2).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)


@pytest.mark.parametrize("scorer", ["latent", "ssim", "psnr"])
def test_foresight_picks_the_candidate_that_imagines_the_goal(goal, scorer):
    probs = np.array([0.4, 0.3, 0.2, 0.1])
    stub = StubPredictor(goal, winner=3, probs=probs)  # the least probable candidate reaches the goal
    ctx = np.zeros((2, SIZE, SIZE, 3), np.uint8)
    r = P.plan(stub, ctx, ctx[0], goal, config=P.PlannerConfig(scorer=scorer))
    assert r.index == 3 and r.planner == "foresight" and r.scorer == scorer
    assert r.scores.shape == (K,) and np.argmax(r.scores) == 3
    np.testing.assert_array_equal(r.waypoints, stub.waypoints[3])
    assert "candidate 3" in r.explanation and "runner-up" in r.explanation and "intent probability 0.100" in r.explanation
    # Restricted to the two most probable candidates, the goal-imagining one cannot compete.
    r2 = P.plan(stub, ctx, ctx[0], goal, config=P.PlannerConfig(scorer=scorer, top_k=2))
    assert r2.index in (0, 1) and np.isneginf(r2.scores[2:]).all()


def test_intent_scorer_and_raw_policies(goal):
    probs = np.array([0.1, 0.6, 0.2, 0.1])
    stub = StubPredictor(goal, winner=3, probs=probs)
    ctx = np.zeros((2, SIZE, SIZE, 3), np.uint8)
    assert P.plan(stub, ctx, ctx[0], goal, config=P.PlannerConfig(scorer="intent")).index == 1
    assert P.policy_plan(stub, ctx, ctx[0], goal, "intent").index == 1
    draws = [P.policy_plan(stub, ctx, ctx[0], goal, "sample", rng=np.random.default_rng(s)).index for s in range(200)]
    freq = np.bincount(draws, minlength=K) / len(draws)
    torch.testing.assert_close(torch.tensor(freq), torch.tensor(probs), atol=0.08, rtol=0)  # drawn by intent probability


def test_cem_converges_on_a_toy_score():
    n = 4
    target = P.straight_line_waypoints([1.5], [0.2], n)[0, -1, :2]  # where (speed 1.5, turn 0.2) ends

    def score(wp):
        return -((wp[:, -1, :2] - target) ** 2).sum(-1)

    cfg = P.CEMConfig(samples=64, iterations=8, elites=8, seed=0)
    tr = P.cem_optimize(score, n, cfg)
    torch.testing.assert_close(torch.tensor(tr.means[-1]), torch.tensor([1.5, 0.2], dtype=torch.float64), atol=0.08, rtol=0)
    assert np.linalg.norm(tr.waypoints[tr.best, -1, :2] - target) < 0.05
    assert tr.stds[-1].max() < tr.stds[0].max()  # the search narrowed
    assert tr.evaluated == 64 + 7 * (64 - 8)  # elites survive with their scores and are not re-scored
    # Straight lines: zero turn rate keeps y = 0 and yaw = 0.
    wp = P.straight_line_waypoints([1.0], [0.0], 3)[0]
    torch.testing.assert_close(torch.tensor(wp), torch.tensor([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]], dtype=torch.float64), atol=1e-12, rtol=0)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    m = NavWM(preset("tiny"))
    m.set_anchors(np.array([[2.0, 0.0], [1.5, 1.0], [1.5, -1.0], [1.0, 0.0]], np.float32))
    return Predictor(m.eval())


def test_real_model_with_monkeypatched_imagination_and_eval_counts(tiny, monkeypatch):
    rng = np.random.default_rng(0)
    ctx = rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8)
    obs, goal = ctx[0], rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    steps = tiny.cfg.world_model.sample_steps
    k, n = tiny.cfg.trajectory.num_anchors, tiny.cfg.frames.horizon

    r = P.plan(tiny, ctx, obs, goal)  # the real, untrained imagination
    assert r.frames.shape == (k, n, SIZE, SIZE, 3) and r.cost.cdit_calls == steps and r.cost.cdit_frames == steps * k * n
    assert r.cost.encoder_calls == 1 and r.cost.frames_imagined == k * n and r.cost.wall_ms > 0

    goal_latent = tiny.encode_images(goal)[0]
    real = tiny.model.imagine

    def imagine(enc, waypoints, spacing, steps=None, generator=None, return_prior=False, noise=None):
        z, prior = real(enc, waypoints, spacing, steps=steps, generator=generator, return_prior=True, noise=noise)  # (1, K, N, C, h, w)
        z[0, 2, -1] = goal_latent  # candidate 2 ends exactly at the goal
        return (z, prior) if return_prior else z

    monkeypatch.setattr(tiny.model, "imagine", imagine)
    r = P.plan(tiny, ctx, obs, goal, config=P.PlannerConfig(scorer="latent"))
    assert r.index == 2
    torch.testing.assert_close(torch.tensor(r.scores[2]), torch.tensor(0.0, dtype=torch.float64), atol=1e-12, rtol=0)
    monkeypatch.undo()

    cfg = P.CEMConfig(samples=6, iterations=2, elites=2)
    c = P.cem_plan(tiny, ctx, obs, goal, config=cfg)
    assert c.planner == "cem" and c.candidates.shape == (6, n, 3) and c.frames.shape == (6, 1, SIZE, SIZE, 3)
    assert c.cost.cdit_calls == cfg.iterations * steps
    assert c.cost.cdit_frames == steps * (6 + (6 - 2)) and c.cost.frames_imagined == 10
    assert "cem" in c.explanation and "sequences imagined" in c.explanation


def test_planner_errors(tiny):
    cfg = preset("tiny")
    import dataclasses

    no_wm = Predictor(NavWM(dataclasses.replace(cfg, world_model=dataclasses.replace(cfg.world_model, enabled=False))))
    img = np.zeros((SIZE, SIZE, 3), np.uint8)
    with pytest.raises(P.PlannerError, match="no world model"):
        P.plan(no_wm, np.stack([img, img]), img, img)
    with pytest.raises(P.PlannerError, match="no world model"):
        P.cem_plan(no_wm, np.stack([img, img]), img, img)
    assert P.plan(no_wm, np.stack([img, img]), img, img, config=P.PlannerConfig(scorer="intent")).scorer == "intent"
    with pytest.raises(ValueError, match="scorer"):
        P.PlannerConfig(scorer="clip")
    with pytest.raises(ValueError, match="elites"):
        P.CEMConfig(samples=4, elites=4)


def test_arrival_rule_picks_the_candidate_that_imagines_the_goal_and_stops_there():
    """Issue 14's goal-approach rule: the candidate whose imagined frame n matches the goal image is
    chosen and only its first n waypoints are executed; with no match in reach, the score decides."""
    from navwm.eval.planner import ArrivalRule, apply_arrival

    rng = np.random.default_rng(0)
    k, n, s = 4, 4, 32
    goal = (rng.random((s, s, 3)) * 255).astype(np.uint8)
    obs = (rng.random((s, s, 3)) * 255).astype(np.uint8)  # unrelated to the goal
    frames = (rng.random((k, n, s, s, 3)) * 255).astype(np.uint8)
    scores = np.zeros(k)
    assert apply_arrival(ArrivalRule(0.45, 0.1), frames, goal, obs, scores) is None  # noise matches nothing
    frames[2, 1] = goal
    assert apply_arrival(ArrivalRule(0.45, 0.1), frames, goal, obs, scores) == (2, 2)
    scores[2] = -np.inf  # outside top_k: it does not compete
    assert apply_arrival(ArrivalRule(0.45, 0.1), frames, goal, obs, scores) is None
    scores[2] = 0.0
    assert apply_arrival(ArrivalRule(0.45, 0.1), frames, goal, goal, scores) is None  # already there: no gain over the current view
    with pytest.raises(ValueError, match="ArrivalRule"):
        ArrivalRule(2.0, 0.1)


def test_bad_arrival_and_near_goal_values_are_refused_with_their_value():
    from navwm.eval.report import build_parser
    from navwm.model.config import FrameConfig

    base = ["--ckpt", "a=b", "--data", "d", "--out", "o"]
    assert build_parser().parse_args(base + ["--arrival", "0.45,0.1"]).arrival == P.ArrivalRule(0.45, 0.1)
    for bad in ("0.4", "x,y", "3,0.1"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(base + ["--arrival", bad])
    with pytest.raises(ValueError, match="goal_near_share"):
        FrameConfig(goal_near_share=1.5)


def test_goal_scorer_steers_by_the_critics_pose_head(tiny):
    """Without a goal head of its own, a checkpoint whose critic has a pose head estimates the goal
    with it (Predictor.has_goal_estimate); the goal scorer picks the candidate ending nearest to it."""
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    img = np.random.default_rng(3).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    ctx = np.stack([img, img])
    assert not tiny.has_goal_head and not tiny.has_goal_estimate
    with pytest.raises(P.PlannerError, match="goal estimate"):
        P.plan(tiny, ctx, img, img, config=P.PlannerConfig(scorer="goal"))
    c, h = tiny.encode_images(img).shape[1:3]
    critic = GoalDistanceCritic(CriticConfig(latent_channels=c, latent_size=h, channels=(8, 8), hidden=8, pose_head=True, pose_scale=1.0))
    with torch.no_grad():  # a critic that always answers "the goal is at (1.5, -1.0)"
        critic.mlp[-1].weight.zero_()
        critic.mlp[-1].bias.copy_(torch.tensor([1.0, -5.0, 1.5, -1.0, 0.0]))
    try:
        tiny.attach_critic(critic)
        assert tiny.has_goal_estimate
        pred = tiny.predict(ctx, img, img, imagine=False, reason=False)
        np.testing.assert_allclose(pred.goal_estimate, [1.5, -1.0, 0.0, np.expm1(1.0)], atol=1e-6)
        r = P.plan(tiny, ctx, img, img, config=P.PlannerConfig(scorer="goal"))
        from navwm.eval.scorers import ScoreInputs, score_goal

        expected = score_goal(ScoreInputs(waypoints=r.candidates, goal_estimate=pred.goal_estimate))
        np.testing.assert_allclose(r.scores, expected, atol=1e-9)
        assert r.index == int(np.argmax(expected))
    finally:
        tiny.critic = None


def test_final_approach_executes_one_waypoint_within_the_radius(tiny):
    """PlannerConfig.approach_radius: with the goal estimated nearer than the radius the pick executes one
    waypoint (stop_after 1, said in the explanation); farther, or off, the caller's `execute` stands."""
    from navwm.eval.report import build_parser
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    img = np.random.default_rng(5).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    ctx = np.stack([img, img])
    c, h = tiny.encode_images(img).shape[1:3]
    critic = GoalDistanceCritic(CriticConfig(latent_channels=c, latent_size=h, channels=(8, 8), hidden=8, pose_head=True, pose_scale=1.0))
    with torch.no_grad():  # "the goal is at (2, 0) spacing units"
        critic.mlp[-1].weight.zero_()
        critic.mlp[-1].bias.copy_(torch.tensor([1.0, -5.0, 2.0, 0.0, 0.0]))
    try:
        tiny.attach_critic(critic)
        sp = 0.25  # 2 spacing units = 0.5 m
        near = P.plan(tiny, ctx, img, img, spacing=sp, config=P.PlannerConfig(scorer="goal", approach_radius=1.0))
        assert near.stop_after == 1 and "final approach" in near.explanation
        far = P.plan(tiny, ctx, img, img, spacing=sp, config=P.PlannerConfig(scorer="goal", approach_radius=0.4))
        off = P.plan(tiny, ctx, img, img, spacing=sp, config=P.PlannerConfig(scorer="goal"))
        assert far.stop_after is None and off.stop_after is None and far.index == off.index == near.index
    finally:
        tiny.critic = None
    with pytest.raises(ValueError, match="approach_radius"):
        P.PlannerConfig(approach_radius=-1.0)
    base = ["--ckpt", "a=b", "--data", "d", "--out", "o"]
    assert build_parser().parse_args(base + ["--approach-radius", "1.5"]).approach_radius == 1.5
    for bad in ("-1", "x", "inf"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(base + ["--approach-radius", bad])


def test_the_goal_image_is_encoded_once_per_decision(tiny, monkeypatch):
    """The goal's latent comes from the encode of the decision (Encoded.goal_latent): the critic's goal
    estimate and the world-model scorers reuse it instead of running the VAE on the goal again."""
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    rng = np.random.default_rng(4)
    img, goal = (rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8) for _ in range(2))
    ctx = np.stack([img, img])
    c, h = tiny.encode_images(img).shape[1:3]
    critic = GoalDistanceCritic(CriticConfig(latent_channels=c, latent_size=h, channels=(8, 8), hidden=8, pose_head=True))
    seen = []
    real = tiny.encode_images

    def counting(images):
        a = np.asarray(images) if not isinstance(images, torch.Tensor) else None
        seen.append(a is not None and a.shape == goal.shape and np.array_equal(a, goal))
        return real(images)

    monkeypatch.setattr(tiny, "encode_images", counting)
    try:
        tiny.attach_critic(critic)
        r = P.plan(tiny, ctx, img, goal, config=P.PlannerConfig(scorer="latent"))
        assert r.prediction.goal_estimate is not None  # the critic read the goal ...
        assert sum(seen) == 1  # ... from the one encode of the decision
        torch.testing.assert_close(r.encoded.goal_latent, real(goal))
    finally:
        tiny.critic = None


def test_motion_primitives_compete_beside_the_proposals_and_win_when_the_goal_is_behind(tiny):
    """PlannerConfig.primitives: (forward step, turn) candidates held for the horizon are appended after
    the K proposals, imagined like them (K + P candidates), given the smallest proposal probability, and
    picked when the goal lies where no proposal goes (here: behind on the left, which only the left turn
    in place approaches)."""
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    img = np.random.default_rng(4).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    ctx = np.stack([img, img])
    k, n = tiny.cfg.trajectory.num_anchors, tiny.cfg.frames.horizon
    prims = ((0.0, 0.6), (0.0, -0.6), (0.6, 0.5))
    c, h = tiny.encode_images(img).shape[1:3]
    critic = GoalDistanceCritic(CriticConfig(latent_channels=c, latent_size=h, channels=(8, 8), hidden=8, pose_head=True, pose_scale=1.0))
    with torch.no_grad():  # a critic that always answers "the goal is at (-0.5, 0.5)": behind, to the left
        critic.mlp[-1].weight.zero_()
        critic.mlp[-1].bias.copy_(torch.tensor([1.0, -5.0, -0.5, 0.5, 0.0]))
    try:
        tiny.attach_critic(critic)
        r = P.plan(tiny, ctx, img, img, config=P.PlannerConfig(scorer="goal", primitives=prims))
        assert r.candidates.shape == (k + len(prims), n, 3) and r.probs.shape == (k + len(prims),)
        np.testing.assert_allclose(r.candidates[k:], P.straight_line_waypoints([0.0, 0.0, 0.6], [0.6, -0.6, 0.5], n), atol=1e-6)
        assert np.all(r.probs[k:] == r.probs[:k].min())
        assert r.index == k  # the left turn in place: the only candidate that stays near the goal behind
        base = P.plan(tiny, ctx, img, img, config=P.PlannerConfig(scorer="goal"))
        assert base.candidates.shape[0] == k and base.index < k
        # Imagined and reasoned about like the proposals.
        pred = tiny.predict(ctx, img, img, extra_waypoints=P.straight_line_waypoints([0.0], [0.6], n))
        assert pred.frames.shape[:2] == (k + 1, n) and pred.depth.shape[:2] == (k + 1, n)
        with pytest.raises(ValueError, match="extra_waypoints"):
            tiny.predict(ctx, img, img, extra_waypoints=np.zeros((1, n + 1, 3)))
    finally:
        tiny.critic = None
    for bad in (((2.5, 0.0),), ((0.5, 1.5),), ((float("nan"), 0.0),)):
        with pytest.raises(ValueError, match="primitives"):
            P.PlannerConfig(primitives=bad)
    from navwm.eval.report import build_parser

    base_args = ["--ckpt", "a=b", "--data", "d", "--out", "o"]
    assert build_parser().parse_args(base_args + ["--primitives", "0:0.6,0.6:-0.5"]).primitives == ((0.0, 0.6), (0.6, -0.5))
    for bad in ("0:0.6:1", "x:1", "3:0"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(base_args + ["--primitives", bad])


@pytest.mark.parametrize("scorer,frames", [("latent", 1), ("latent_intent", 1), ("ssim", 1), ("intent", 0)])
def test_imagine_scored_chooses_what_imagining_everything_chooses(tiny, scorer, frames):
    """PlannerConfig.imagine "scored" (the closed-loop rollouts): only the frames the scorer reads,
    each with its row of the one-batch z_0, so the same pick and scores with fewer CDiT frames."""
    s, m = tiny.cfg.frames.image_size, tiny.cfg.frames.context
    rng = np.random.default_rng(4)
    ctx, obs, goal = rng.integers(0, 256, (m, s, s, 3), dtype=np.uint8), rng.integers(0, 256, (s, s, 3), dtype=np.uint8), rng.integers(0, 256, (s, s, 3), dtype=np.uint8)
    prims = ((0.0, 0.5), (1.0, -0.3))
    full = P.plan(tiny, ctx, obs, goal, config=P.PlannerConfig(scorer=scorer, seed=3, primitives=prims))
    lazy = P.plan(tiny, ctx, obs, goal, config=P.PlannerConfig(scorer=scorer, seed=3, primitives=prims, imagine="scored"))
    k, n = full.candidates.shape[:2]
    steps = tiny.cfg.world_model.sample_steps
    assert lazy.index == full.index
    np.testing.assert_allclose(lazy.scores, full.scores, rtol=1e-5, atol=1e-6)
    assert full.cost.cdit_frames == steps * (k * n if scorer != "intent" else 0) and lazy.cost.cdit_frames == steps * k * frames
    if frames:
        torch.testing.assert_close(lazy.latents[:, -1], full.latents[:, -1], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="imagine must be 'all' or 'scored'"):
        P.PlannerConfig(imagine="some")


def test_steered_copies_of_the_most_probable_proposal_keep_its_probability_and_win_a_goal_beside_it(tiny):
    """PlannerConfig.steer: the most probable proposal rotated about the robot by each angle is appended
    after the K proposals (before any primitive), with its probability; the goal term picks the copy
    that ends on the goal estimate. Bad angles and the CLI's magnitudes are checked."""
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    img = np.random.default_rng(5).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    ctx = np.stack([img, img])
    k, n = tiny.cfg.trajectory.num_anchors, tiny.cfg.frames.horizon
    c, h = tiny.encode_images(img).shape[1:3]
    critic = GoalDistanceCritic(CriticConfig(latent_channels=c, latent_size=h, channels=(8, 8), hidden=8, pose_head=True, pose_scale=1.0))
    try:
        tiny.attach_critic(critic)
        base = P.plan(tiny, ctx, img, img, config=P.PlannerConfig(scorer="goal"))
        top = int(np.argmax(base.probs))
        want = P.rotate_waypoints(base.candidates[top], np.radians([12.0]))[0]
        with torch.no_grad():  # a critic that always answers "the goal is where the top proposal ends, turned by 12 degrees"
            critic.mlp[-1].weight.zero_()
            critic.mlp[-1].bias.copy_(torch.tensor([1.0, -5.0, float(want[-1, 0]), float(want[-1, 1]), 0.0]))
        cfg = P.PlannerConfig(scorer="goal", steer=(-12.0, 12.0), primitives=((0.0, 0.6),))
        r = P.plan(tiny, ctx, img, img, config=cfg)
        assert r.candidates.shape == (k + 3, n, 3)
        np.testing.assert_allclose(r.candidates[:k], base.candidates, atol=1e-6)
        np.testing.assert_allclose(r.candidates[k + 1], want, atol=1e-5)
        np.testing.assert_allclose(r.probs[k:k + 2], base.probs[top])
        np.testing.assert_allclose(r.probs[k + 2], base.probs.min())
        np.testing.assert_allclose(r.candidates[k + 2], P.straight_line_waypoints([0.0], [0.6], n)[0], atol=1e-6)
        assert r.index == k + 1
    finally:
        tiny.critic = None
    # rotate_waypoints: a quarter turn maps forward onto left and adds to the yaw (wrapped)
    np.testing.assert_allclose(P.rotate_waypoints(np.array([[1.0, 0.0, 3.0]]), [np.pi / 2])[0, 0], [0.0, 1.0, 3.0 + np.pi / 2 - 2 * np.pi], atol=1e-12)
    for bad in ((0.0,), (50.0,), (float("nan"),)):
        with pytest.raises(ValueError, match="steer"):
            P.PlannerConfig(steer=bad)
    from navwm.eval.report import build_parser

    base_args = ["--ckpt", "a=b", "--data", "d", "--out", "o"]
    assert build_parser().parse_args(base_args + ["--steer", "8,4"]).steer == (-8.0, -4.0, 4.0, 8.0)
    for bad in ("0", "60", "x"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(base_args + ["--steer", bad])


def test_near_goal_drops_the_intent_term_within_the_radius(tiny):
    """PlannerConfig.near_goal: with the goal estimated nearer than the radius the foresight score is the
    goal term alone (said in the explanation); farther, or off, the intent term counts as before."""
    from navwm.eval.report import build_parser
    from navwm.eval.scorers import ForesightWeights, ScoreInputs, score_goal, score_intent
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    img = np.random.default_rng(6).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    ctx = np.stack([img, img])
    c, h = tiny.encode_images(img).shape[1:3]
    critic = GoalDistanceCritic(CriticConfig(latent_channels=c, latent_size=h, channels=(8, 8), hidden=8, pose_head=True, pose_scale=1.0))
    with torch.no_grad():  # "the goal is at (2, 1) spacing units"
        critic.mlp[-1].weight.zero_()
        critic.mlp[-1].bias.copy_(torch.tensor([1.0, -5.0, 2.0, 1.0, 0.0]))
    w = ForesightWeights(progress=0.0, safety=0.0, intent=1.0, goal=2.0, chosen_on={"split": "test"})
    try:
        tiny.attach_critic(critic)
        sp = 0.25  # the goal 0.56 m away
        near = P.plan(tiny, ctx, img, img, spacing=sp, config=P.PlannerConfig(scorer="foresight", weights=w, near_goal=1.0))
        far = P.plan(tiny, ctx, img, img, spacing=sp, config=P.PlannerConfig(scorer="foresight", weights=w, near_goal=0.5))
        off = P.plan(tiny, ctx, img, img, spacing=sp, config=P.PlannerConfig(scorer="foresight", weights=w))
        inp = ScoreInputs(waypoints=near.candidates, goal_estimate=near.prediction.goal_estimate, probs=near.probs)
        np.testing.assert_allclose(near.scores, 2.0 * score_goal(inp), atol=1e-9)
        assert "intent term is dropped" in near.explanation
        np.testing.assert_allclose(off.scores, 2.0 * score_goal(inp) + score_intent(inp), atol=1e-9)
        np.testing.assert_allclose(far.scores, off.scores, atol=1e-12)
        assert "intent term is dropped" not in far.explanation
    finally:
        tiny.critic = None
    with pytest.raises(ValueError, match="near_goal"):
        P.PlannerConfig(near_goal=-1.0)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="near_progress"):
            P.PlannerConfig(near_goal=1.0, near_progress=bad)
    base = ["--ckpt", "a=b", "--data", "d", "--out", "o"]
    assert build_parser().parse_args(base + ["--near-goal", "2"]).near_goal == 2.0
    assert build_parser().parse_args(base + ["--near-goal", "2"]).near_progress is None
    assert build_parser().parse_args(base + ["--near-goal", "2", "--near-progress", "2"]).near_progress == 2.0
    for bad in ("-1", "x", "nan"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(base + ["--near-progress", bad])
    for bad in ("-1", "x", "inf"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(base + ["--near-goal", bad])


def test_critic_far_probability_is_the_sigmoid_of_the_far_logit_and_feeds_the_far_gate(tiny):
    """Predictor.critic_far_probability reads the critic's far_logit for the frame and goal; the planner
    hands it to the memory's far_gate, which leaves out the reading of a goal the critic does not
    recognise (navwm.eval.memory)."""
    from navwm.eval.memory import MemoryConfig, NavMemory
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    img = np.random.default_rng(7).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    ctx = np.stack([img, img])
    c, h = tiny.encode_images(img).shape[1:3]
    critic = GoalDistanceCritic(CriticConfig(latent_channels=c, latent_size=h, channels=(8, 8), hidden=8, pose_head=True, pose_scale=1.0))
    with pytest.raises(ValueError, match="no critic"):
        tiny.critic_far_probability(tiny.encode_images(img), tiny.encode_images(img))
    try:
        tiny.attach_critic(critic)
        for logit, gated in ((2.0, True), (-3.0, False)):  # p_far 0.88: not recognised; 0.05: recognised
            with torch.no_grad():
                critic.mlp[-1].weight.zero_()
                critic.mlp[-1].bias.copy_(torch.tensor([1.0, logit, 1.5, -1.0, 0.0]))
            z = tiny.encode_images(img)
            assert tiny.critic_far_probability(z, z) == pytest.approx(1.0 / (1.0 + np.exp(-logit)), abs=1e-6)
            mem = NavMemory(1.0, MemoryConfig(far_gate=0.2))
            mem.move(np.zeros(3))
            P.plan(tiny, ctx, img, img, config=P.PlannerConfig(scorer="goal"), memory=mem)
            assert mem.log[-1]["unrecognised"] is gated and mem.log[-1]["used"] is not gated
    finally:
        tiny.critic = None


def test_near_progress_sets_the_progress_weight_within_the_near_goal_radius(tiny):
    """PlannerConfig.near_progress: within near_goal the foresight score's progress weight becomes it
    (the intent term dropped as before), and the frames it reads are imagined; farther, the checkpoint's
    weights stand."""
    from navwm.eval.scorers import ForesightWeights, ScoreInputs, current_distance, critic_distances, score_goal
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    img = np.random.default_rng(8).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    ctx = np.stack([img, img])
    c, h = tiny.encode_images(img).shape[1:3]
    critic = GoalDistanceCritic(CriticConfig(latent_channels=c, latent_size=h, channels=(8, 8), hidden=8, pose_head=True, pose_scale=1.0))
    with torch.no_grad():  # "the goal is at (2, 1) spacing units"; the steps read from the frame itself
        critic.mlp[-1].weight.mul_(0.0)
        critic.mlp[-1].weight[0].normal_(0.0, 0.5, generator=torch.Generator().manual_seed(0))
        critic.mlp[-1].bias.copy_(torch.tensor([1.0, -5.0, 2.0, 1.0, 0.0]))
    w = ForesightWeights(progress=0.0, safety=0.0, intent=1.0, goal=2.0, chosen_on={"split": "test"})
    try:
        tiny.attach_critic(critic)
        sp = 0.25  # the goal 0.56 m away
        cfg = P.PlannerConfig(scorer="foresight", weights=w, near_goal=1.0, near_progress=3.0, imagine="scored")
        near = P.plan(tiny, ctx, img, img, spacing=sp, config=cfg)
        assert near.prediction.latents is not None  # the progress term reads the imagined frames
        inp = ScoreInputs(waypoints=near.candidates, goal_estimate=near.prediction.goal_estimate, probs=near.probs)
        z = tiny.encode_images(img)[0]
        d, _ = critic_distances(critic, near.prediction.latents, z)
        progress = current_distance(critic, z, z) - d.mean(1)
        np.testing.assert_allclose(near.scores, 2.0 * score_goal(inp) + 3.0 * progress, atol=1e-5)
        far = P.plan(tiny, ctx, img, img, spacing=sp, config=dataclasses.replace(cfg, near_goal=0.5))
        assert far.prediction.latents is None  # progress weight 0 beyond the radius: nothing imagined
        assert "intent term is dropped" not in far.explanation
    finally:
        tiny.critic = None


def test_the_arc_to_the_goal_ends_on_a_reachable_goal_keeps_it_in_view_and_respects_the_robot():
    """goal_seek_waypoints: n equal steps on the circle tangent to the heading through the goal; on it
    the goal's bearing from each waypoint shrinks linearly to 0 (it stays in view); steps and turns
    stay within the robot's limits (a tight arc is driven slower, a far goal along the arc's start);
    a goal behind is turned to on the spot; bad input names the value."""
    from navwm.robot.kinematics import KinematicsConfig

    kin, sp, n = KinematicsConfig(), 0.3, 4
    max_step, max_dyaw = kin.max_step / sp, kin.max_dyaw

    def check(goal, reached):
        w = P.goal_seek_waypoints(goal, n, sp)[0]
        path = np.concatenate([np.zeros((1, 3)), w])
        steps = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)
        turns = np.diff(path[:, 2])
        assert np.all(steps <= max_step + 1e-9) and np.all(np.abs(turns) <= max_dyaw + 1e-9)
        kappa = 2 * goal[1] / (goal[0] ** 2 + goal[1] ** 2)
        centre = np.array([0.0, 1 / kappa])  # every waypoint and the goal on one circle
        np.testing.assert_allclose(np.linalg.norm(w[:, :2] - centre, axis=1), abs(1 / kappa), atol=1e-9)
        poses = path[:-1] if reached else path  # (on the goal its bearing is undefined)
        rel = np.arctan2(goal[1] - poses[:, 1], goal[0] - poses[:, 0]) - poses[:, 2]  # the goal's bearing from each pose
        rel = np.abs((rel + np.pi) % (2 * np.pi) - np.pi)
        assert np.all(np.diff(rel) < 0)
        if reached:
            np.testing.assert_allclose(rel, rel[0] * (1 - np.arange(n) / n), atol=1e-9)  # linearly to 0
        if reached:
            np.testing.assert_allclose(w[-1, :2], goal, atol=1e-9)
        else:
            assert np.linalg.norm(w[-1, :2] - goal) > 0.2
        return steps

    steps = check(np.array([3.0, 2.0]), reached=True)  # 3.6 units, 34 degrees: within 4 steps and the turn rate
    np.testing.assert_allclose(steps, steps[0])  # equal steps
    assert np.allclose(check(np.array([10.0, 3.0]), reached=False), max_step, rtol=1e-3)  # far: full steps (chords of arcs) along the start
    tight = P.goal_seek_waypoints([0.5, 1.0], n, sp)[0]  # 63 degrees at 1.1 units: slower, at the turn rate
    np.testing.assert_allclose(np.diff(np.concatenate([[0.0], tight[:, 2]])), max_dyaw, atol=1e-9)
    check(np.array([0.5, 1.0]), reached=False)
    np.testing.assert_allclose(P.goal_seek_waypoints([4.0, 0.0], n, sp)[0], [[1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]], atol=1e-12)
    behind = P.goal_seek_waypoints([-2.0, -1.0], n, sp)[0]
    np.testing.assert_allclose(behind[:, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(behind[:, 2], -max_dyaw * np.arange(1, n + 1), atol=1e-12)  # to the right, the goal's side
    with pytest.raises(ValueError, match="goal_seek_waypoints.*nan"):
        P.goal_seek_waypoints([float("nan"), 1.0], n, sp)


def test_the_arc_to_a_near_goal_competes_beside_the_proposals_and_wins_where_none_ends(tiny):
    """PlannerConfig.seek_goal: while the goal estimate lies within it, the arc to the estimate is appended
    after the proposals and primitives, with the most probable proposal's probability; the goal term picks it when the goal lies where no proposal ends. Beyond the radius nothing is
    added. Bad radii and the CLI's are refused."""
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    img = np.random.default_rng(6).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    ctx = np.stack([img, img])
    k, n = tiny.cfg.trajectory.num_anchors, tiny.cfg.frames.horizon
    sp = tiny.cfg.frames.spacing
    c, h = tiny.encode_images(img).shape[1:3]
    critic = GoalDistanceCritic(CriticConfig(latent_channels=c, latent_size=h, channels=(8, 8), hidden=8, pose_head=True, pose_scale=1.0))
    goal = np.array([1.2, -0.9])  # spacing units, 37 degrees to the right
    with torch.no_grad():  # a critic that always puts the goal there
        critic.mlp[-1].weight.zero_()
        critic.mlp[-1].bias.copy_(torch.tensor([1.0, -5.0, *goal, 0.0]))
    try:
        tiny.attach_critic(critic)
        near = float(np.hypot(*goal)) * sp + 0.01
        r = P.plan(tiny, ctx, img, img, config=P.PlannerConfig(scorer="goal", primitives=((0.0, 0.6),), seek_goal=near))
        assert r.candidates.shape == (k + 2, n, 3) and r.seek_index == k + 1
        np.testing.assert_allclose(r.candidates[k + 1], P.goal_seek_waypoints(goal, n, sp)[0], atol=1e-5)
        assert r.probs[k + 1] == r.probs[:k].max()
        assert r.index == k + 1
        far = P.plan(tiny, ctx, img, img, config=P.PlannerConfig(scorer="goal", primitives=((0.0, 0.6),), seek_goal=near - 0.02))
        assert far.candidates.shape[0] == k + 1 and far.seek_index is None and far.index != k + 1
    finally:
        tiny.critic = None
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="seek_goal"):
            P.PlannerConfig(seek_goal=bad)
    from navwm.eval.report import build_parser

    base_args = ["--ckpt", "a=b", "--data", "d", "--out", "o"]
    assert build_parser().parse_args(base_args + ["--seek-goal", "1.5"]).seek_goal == 1.5
    for bad in ("-1", "x"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(base_args + ["--seek-goal", bad])


def test_chosen_loop_sets_the_loop_settings_and_leaves_the_verifier_off_without_one(tiny):
    """navwm.eval.planner.chosen_loop: CHOSEN_LOOP's settings on top of the given config (its scorer and seed kept);
    a predictor without a goal verifier gets the rest. navwm-eval --chosen-loop sets the same flags and refuses
    to be combined with them; --memory chosen is CHOSEN_MEMORY."""
    from navwm.eval.memory import MemoryConfig
    from navwm.eval.report import build_parser, main

    base_cfg = P.PlannerConfig(scorer="foresight", seed=3)
    cfg = P.chosen_loop(base_cfg)
    assert (cfg.near_goal, cfg.verify_goal, cfg.seek_goal) == (P.CHOSEN_LOOP["near_goal"], P.CHOSEN_LOOP["verify_goal"], P.CHOSEN_LOOP["seek_goal"])
    assert cfg.near_goal > 0 and cfg.seek_goal > 0 and cfg.verify_goal and (cfg.scorer, cfg.seed) == ("foresight", 3)
    assert base_cfg.near_goal == 0.0  # not changed in place
    assert tiny.goal_verifier is None
    bare = P.chosen_loop(base_cfg, tiny)
    assert not bare.verify_goal and bare.near_goal == cfg.near_goal and bare.seek_goal == cfg.seek_goal
    base = ["--ckpt", "a=b", "--data", "d", "--out", "o"]
    assert build_parser().parse_args(base + ["--memory", "chosen"]).memory == MemoryConfig.from_parts(P.CHOSEN_MEMORY)
    for flag in (["--near-goal", "1"], ["--seek-goal", "1"], ["--goal-verifier"]):
        with pytest.raises(SystemExit, match="--chosen-loop"):
            main(base + ["--chosen-loop"] + flag)
