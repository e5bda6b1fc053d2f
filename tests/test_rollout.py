"""Rollouts: a closed-loop episode driving straight to a goal in an empty walled scene succeeds,
contacts are counted / stop the episode, a step into a wall slides along it, the privileged
expert reaches a goal behind a wall, imagined and replay modes run on a tiny model."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from navwm.eval import rollout as R
from navwm.inference import Prediction, Predictor
from navwm.model.config import preset
from navwm.model.navwm import NavWM
from navwm.render import CameraIntrinsics, Renderer
from navwm.scenes import Material, SceneBuilder

SIZE = 32
SPACING = 0.25
INTR = CameraIntrinsics.from_fov(SIZE, SIZE, 90.0)
FLOOR = Material("floor", "checker", (0.6, 0.6, 0.6), (0.3, 0.3, 0.3), 0.5)
WALL = Material("wall", "brick", (0.7, 0.3, 0.2), (0.8, 0.8, 0.8), 0.25)


@pytest.fixture(scope="module")
def scene():
    """A floor from (-2, -3) to (10, 3) closed by four walls, and one wall across x = 6 at y > -1."""
    b = SceneBuilder("empty-test")
    b.add_quad((-2.0, -3.0), (10.0, 3.0), 0.0, "floor", FLOOR)
    for a, c in (((-2, -3), (10, -3)), ((10, -3), (10, 3)), ((10, 3), (-2, 3)), ((-2, 3), (-2, -3))):
        b.add_wall(a, c, WALL, height=2.5)
    b.add_wall((6.0, -1.0), (6.0, 3.0), WALL, height=2.5)
    return b.build()


def episode(scene, start, goal, n_ctx=2, intr=INTR) -> R.EpisodeData:
    """An episode on a straight recorded line from start to goal (poses every SPACING metres)."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    d = goal[:2] - start[:2]
    steps = int(round(np.linalg.norm(d) / SPACING))
    yaw = float(np.arctan2(d[1], d[0]))
    gt = np.array([[*(start[:2] + d * i / steps), yaw] for i in range(steps + 1)])
    back = np.array([[*(start[:2] - (n_ctx - i) * SPACING * np.array([np.cos(yaw), np.sin(yaw)])), yaw] for i in range(n_ctx)])
    r = Renderer(scene)
    frames = r.render(gt, intr).rgb
    return R.EpisodeData(id="test/ep", group="seen", start_pose=gt[0], goal_pose=gt[-1], context=r.render(back, intr).rgb,
                         obs=frames[0], goal_frame=frames[-1], spacing=SPACING, gt_poses=gt, recorded_frames=frames,
                         scene=scene, intrinsics=intr, camera_height=scene.camera_height)  # fmt: skip


class StraightStub:
    """Always proposes straight / left / right, straight being the most probable (no world model)."""

    def __init__(self):
        self.cfg = SimpleNamespace(frames=SimpleNamespace(context=2, horizon=2, image_size=SIZE, spacing=SPACING))
        self.model = SimpleNamespace(trajectory=object(), world_model=None)
        self.has_trajectory, self.has_world_model, self.has_reasoning, self.critic = True, False, False, None
        self.device = torch.device("cpu")
        self.network_modules = dict  # no network: a decision's cost counts nothing
        self.reason_current = lambda enc: None  # no current-frame maps
        self.seen: list[np.ndarray] = []

    def encode(self, context, obs, goal=None):
        assert np.asarray(context).shape == (2, SIZE, SIZE, 3)
        self.seen.append(np.asarray(obs))
        return None

    def predict(self, context, obs, goal=None, spacing=None, imagine=True, reason=True, steps=None, seed=0, encoded=None):
        wp = np.array([[[1, 0, 0], [2, 0, 0]], [[1, 0.3, 0.3], [1.9, 0.9, 0.6]], [[1, -0.3, -0.3], [1.9, -0.9, -0.6]]], float)
        return Prediction(waypoints=wp, probs=np.array([0.6, 0.2, 0.2]), targets=wp[:, -1, :2], anchors=wp[:, -1, :2], spacing=spacing)


def test_closed_loop_drives_straight_to_the_goal(scene):
    data = episode(scene, (0.0, 0.0, 0.0), (3.0, 0.0, 0.0))
    stub = StraightStub()
    res = R.run_rollout(data, stub, R.RolloutConfig(mode="closed_loop", policy="intent"))
    assert res["success"] and res["reason"] == "success" and res["collisions"] == 0
    # 0.25 m per step: x = 2.75 is the first position strictly within 0.5 m of x = 3.
    assert res["steps"] == 11 and res["decisions"] == 11
    path = np.asarray(res["path"])
    torch.testing.assert_close(torch.tensor(path[-1]), torch.tensor([2.75, 0.0, 0.0], dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(torch.tensor([res["ate"], res["rpe"]], dtype=torch.float64), torch.zeros(2, dtype=torch.float64), atol=1e-9, rtol=0)
    # Every observation after the first was rendered at the new pose: it equals the recorded frame there.
    np.testing.assert_array_equal(stub.seen[5], data.recorded_frames[5])


def test_closed_loop_collisions_count_or_stop(scene):
    # Heading at the wall across x = 6; the goal lies behind it.
    data = episode(scene, (4.5, 0.0, 0.0), (8.0, 0.0, 0.0))
    res = R.run_rollout(data, StraightStub(), R.RolloutConfig(mode="closed_loop", policy="intent", on_collision="stop"))
    assert not res["success"] and res["reason"] == "collision" and res["collisions"] == 1
    assert np.asarray(res["path"])[-1, 0] < 6.0 - scene.robot_radius  # never inside the inflated wall
    st = R.start_rollout(data, StraightStub(), R.RolloutConfig(mode="closed_loop", policy="intent", on_collision="count"))
    while not st.done:  # the stepping API, one decision at a time
        before = st.decisions
        R.step(st)
        assert st.decisions == before + 1
    assert st.reason == "budget" and st.steps == st.budget == int(np.ceil(1.5 * data.length))
    assert st.collisions == st.budget - 4  # 4 free steps to x = 5.5, then blocked every step


class DiagonalStub(StraightStub):
    """Always steps 45 degrees to the left without turning (a policy pressing into a wall on its left)."""

    def predict(self, context, obs, goal=None, spacing=None, imagine=True, reason=True, steps=None, seed=0, encoded=None):
        wp = np.array([[[0.7, 0.7, 0.0], [1.4, 1.4, 0.0]]], float)
        return Prediction(waypoints=wp, probs=np.array([1.0]), targets=wp[:, -1, :2], anchors=wp[:, -1, :2], spacing=spacing)


def test_closed_loop_slides_along_the_wall_and_counts_contacts(scene):
    # Heading +x at x = 4.5 with the wall across x = 6 ahead (y > -1): steps at 45 degrees into it.
    data = episode(scene, (4.5, 0.0, 0.0), (8.0, 0.0, 0.0))
    st = R.start_rollout(data, DiagonalStub(), R.RolloutConfig(mode="closed_loop", policy="intent"))
    while not st.done:
        R.step(st)
    path = np.stack(st.path)
    grid = scene.occupancy
    assert grid.is_free(path[:, :2]).all()  # never inside the inflated geometry
    face = 6.0 - scene.robot_radius
    assert path[:, 0].max() < face + grid.resolution  # the inflated wall's face, to one grid cell
    # Without a slide the robot would freeze at the face at y ~ 1.2; sliding, it goes on in +y
    # along the face (until the wall along y = 3 stops it in the corner).
    at_face = np.flatnonzero(path[:, 0] > face - 2 * grid.resolution)
    assert len(at_face) > 2 and path[-1, 1] > path[at_face[0], 1] + 0.5
    assert st.collisions >= 3 and R.summarize(st)["contact_model"] == "slide"


def test_expert_ceiling_goes_around_the_wall(scene):
    # The goal lies behind the wall across x = 6 (y > -1): the straight policy stays stuck at the
    # wall, the privileged expert (A* with the map) drives around its end at y = -1.
    data = episode(scene, (4.5, 0.0, 0.0), (8.0, 0.0, 0.0))
    stuck = R.run_rollout(data, StraightStub(), R.RolloutConfig(mode="closed_loop", policy="intent"))
    res = R.run_rollout(data, None, R.RolloutConfig(mode="closed_loop", policy="expert", budget_factor=3.0))
    assert not stuck["success"] and stuck["collisions"] > 0
    assert res["success"] and res["collisions"] == 0 and res["policy"] == "expert" and res["scorer"] == "map"
    path = np.asarray(res["path"])
    assert path[:, 1].min() < -1.0 and scene.occupancy.is_free(path[:, :2]).all()
    steps = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)
    assert steps.max() <= 0.35 + 1e-9  # the robot's kinematic step limit
    with pytest.raises(ValueError, match="closed_loop"):
        R.RolloutConfig(mode="imagined", policy="expert")


def test_imagined_and_replay_modes_on_a_tiny_model(scene):
    torch.manual_seed(0)
    m = NavWM(preset("tiny"))
    m.set_anchors(np.array([[2.0, 0.0], [1.5, 1.0], [1.5, -1.0], [1.0, 0.0]], np.float32))
    pred = Predictor(m.eval())
    # Recorded frames at 48 px, imagined ones at the model's 32 px: the history mixes both.
    data = episode(scene, (0.0, 0.0, 0.0), (2.0, 0.0, 0.0), intr=CameraIntrinsics.from_fov(48, 48, 90.0))
    n0 = len(data.context) + 1
    for policy in ("foresight", "cem", "sample"):
        cfg = R.RolloutConfig(mode="imagined", policy=policy, execute=2, budget_factor=1.0)
        cfg.cem.samples, cfg.cem.elites, cfg.cem.iterations = 4, 1, 1
        st = R.start_rollout(data, pred, cfg)
        R.step(st)
        assert st.steps == 2 and len(st.path) == 3 and len(st.history) == n0 + 2
        assert st.history[-1].shape == (SIZE, SIZE, 3) and st.last_plan.planner == policy
        # The executed poses come from the chosen plan's waypoints, integrated in the world frame.
        wp = st.last_plan.waypoints[1]
        torch.testing.assert_close(torch.tensor(st.path[-1][:2]), torch.tensor(wp[:2] * SPACING, dtype=torch.float64), atol=1e-6, rtol=0)
        while not st.done:
            R.step(st)
        res = R.summarize(st)
        assert res["reason"] in ("success", "budget") and res["steps"] <= st.budget and res["collisions"] == 0
    # The imagined frames the agent saw are the planner's own imagination of the chosen candidate.
    st = R.start_rollout(data, pred, R.RolloutConfig(mode="imagined", policy="foresight"))
    R.step(st)
    np.testing.assert_array_equal(st.history[-1], st.last_plan.frames[st.last_plan.index, 0])

    rep = R.run_rollout(data, None, R.RolloutConfig(mode="replay"))
    assert rep["success"] and rep["steps"] == data.length - 1  # within 0.5 m one step before the goal
    torch.testing.assert_close(torch.tensor([rep["ate"], rep["rpe"]], dtype=torch.float64), torch.zeros(2, dtype=torch.float64), atol=1e-9, rtol=0)


def test_user_steps_and_switching_between_imagination_and_reality(scene):
    """DIAMOND's play mode on a rollout: the user drives one waypoint (imagined by the world model,
    then rendered by the scene), and the rollout switches between imagination and reality at the
    same pose; path, steps and budget carry on through the switches."""
    torch.manual_seed(0)
    m = NavWM(preset("tiny"))
    m.set_anchors(np.array([[2.0, 0.0], [1.5, 1.0], [1.5, -1.0], [1.0, 0.0]], np.float32))
    pred = Predictor(m.eval())
    data = episode(scene, (0.0, 0.0, 0.0), (3.0, 0.0, 0.0))
    real = Renderer(scene)

    def seen_for_real(pose):
        return real.render(np.asarray(pose)[None], INTR, scene.camera_height).rgb[0]

    st = R.start_rollout(data, pred, R.RolloutConfig(mode="imagined", policy="foresight", seed=5))
    n0, budget = len(st.history), st.budget
    # The oracle of a user step in imagination: the world model imagining that one pose from the same frames.
    ctx, obs = R._model_inputs(st)
    want = pred.imagine_poses(pred.encode(ctx, obs), np.array([[1.0, 0.0, 0.0]]), SPACING, steps=st.config.planner.steps, seed=5)[0]
    R.user_step(st, (1.0, 0.0, 0.0))
    assert st.last_plan is None and st.steps == 1 and st.decisions == 1 and len(st.history) == n0 + 1
    np.testing.assert_allclose(st.pose, [SPACING, 0.0, 0.0], atol=1e-9)
    np.testing.assert_array_equal(st.history[-1], want)
    # To reality at the same pose: the newest view becomes the scene's, nothing else moves.
    R.switch_mode(st, "closed_loop")
    assert st.config.mode == "closed_loop" and st.switches == [(1, "closed_loop")] and len(st.history) == n0 + 1
    np.testing.assert_array_equal(st.history[-1], seen_for_real(st.pose))
    R.user_step(st, (1.0, 0.0, 0.0))
    np.testing.assert_array_equal(st.history[-1], seen_for_real(st.pose))
    R.step(st)  # the policy decides on the real view and the scene renders what it reaches
    np.testing.assert_array_equal(st.history[-1], seen_for_real(st.pose))
    # Back to imagination: the next view is the planner's own imagination again.
    R.switch_mode(st, "imagined")
    R.switch_mode(st, "imagined")  # the same mode: nothing happens
    assert st.switches == [(1, "closed_loop"), (3, "imagined")]
    R.step(st)
    np.testing.assert_array_equal(st.history[-1], st.last_plan.frames[st.last_plan.index, 0])
    assert st.steps == 4 and len(st.path) == 5 and st.budget == budget and st.collisions == 0
    # What cannot switch, and what a user step refuses.
    with pytest.raises(ValueError, match="mode must be one of"):
        R.switch_mode(st, "replay")
    with pytest.raises(ValueError, match="dx, dy, dyaw"):
        R.user_step(st, (1.0, float("nan"), 0.0))
    rep = R.start_rollout(data, None, R.RolloutConfig(mode="replay"))
    with pytest.raises(ValueError, match="recording"):
        R.switch_mode(rep, "imagined")
    with pytest.raises(ValueError, match="recording"):
        R.user_step(rep, (1.0, 0.0, 0.0))
    no_scene = R.start_rollout(dataclasses.replace(data, scene=None), pred, R.RolloutConfig(mode="imagined"))
    with pytest.raises(ValueError, match="scene"):
        R.switch_mode(no_scene, "closed_loop")
    stub = R.start_rollout(data, StraightStub(), R.RolloutConfig(mode="closed_loop", policy="intent"))
    with pytest.raises(ValueError, match="world model"):
        R.switch_mode(stub, "imagined")


def test_rollout_config_validation():
    with pytest.raises(ValueError, match="mode"):
        R.RolloutConfig(mode="dream")
    with pytest.raises(ValueError, match="execute"):
        R.RolloutConfig(execute=0)
    with pytest.raises(ValueError, match="on_collision"):
        R.RolloutConfig(on_collision="bounce")


class GoalAheadStub(StraightStub):
    """StraightStub with a goal estimate that always says "straight ahead, 12 units": a planner that
    steers by it alone pushes into any wall ahead for ever."""

    def __init__(self):
        super().__init__()
        self.has_reasoning = self.has_goal_estimate = True
        self.foresight_weights = None
        self.cfg = SimpleNamespace(frames=SimpleNamespace(context=2, horizon=2, image_size=SIZE, spacing=SPACING, hfov_deg=90.0, camera_height=0.5))

    def predict(self, context, obs, goal=None, spacing=None, imagine=True, reason=True, steps=None, seed=0, encoded=None):
        p = super().predict(context, obs, goal, spacing, imagine, reason, steps, seed, encoded)
        p.goal_estimate = np.array([12.0, 0.0, 0.0, 12.0])
        return p


def test_memory_feels_the_wall_and_turns_away_from_it(scene):
    """Heading at the wall across x = 6: without memory the goal scorer drives into it every step;
    with the contact memory and the escape turn the robot turns in place after the first contact
    and the contacts stop (navwm.eval.memory)."""
    from navwm.eval.memory import MemoryConfig
    from navwm.eval.planner import PlannerConfig

    data = episode(scene, (4.5, 0.0, 0.0), (8.0, 0.0, 0.0))
    base = R.RolloutConfig(mode="closed_loop", policy="foresight", planner=PlannerConfig(scorer="goal"))
    plain = R.run_rollout(data, GoalAheadStub(), base)
    assert plain["memory"] is None and plain["escapes"] == 0
    assert plain["collisions"] == plain["steps"] - 4  # pressed against the face from step 5 on
    st = R.start_rollout(data, GoalAheadStub(), dataclasses.replace(base, memory=MemoryConfig()))
    while not st.done:
        R.step(st)
    res = R.summarize(st)
    assert res["memory"] == "goal+bumps+escape" and res["escapes"] >= 1
    first = next(i for i, dl in enumerate(st.decisions_log) if dl["escape"])
    assert "escape" in st.decisions_log[first]["explanation"]
    assert abs(st.path[first + 1][2]) > 0.3  # it turned in place
    np.testing.assert_allclose(st.path[first + 1][:2], st.path[first][:2], atol=1e-9)
    assert res["collisions"] < plain["collisions"] / 2


class GoalBehindStub(GoalAheadStub):
    """A goal estimate that always says "behind, 4 units"; appends the planner's motion primitives
    after its three forward proposals as the Predictor does (Predictor.predict's extra_waypoints)."""

    def predict(self, context, obs, goal=None, spacing=None, imagine=True, reason=True, steps=None, seed=0, encoded=None, extra_waypoints=None):
        p = super().predict(context, obs, goal, spacing, imagine, reason, steps, seed, encoded)
        if extra_waypoints is not None:
            extra, ep = extra_waypoints(p.waypoints, p.probs) if callable(extra_waypoints) else (extra_waypoints, None)
            p.waypoints = np.concatenate([p.waypoints, extra])
            p.probs = np.concatenate([p.probs, ep if ep is not None else np.full(len(extra), p.probs.min())])
        p.goal_estimate = self.goal_estimate
        return p

    goal_estimate = np.array([-4.0, 0.0, 0.0, 4.0])


def test_motion_primitives_let_the_robot_turn_round_to_a_goal_behind(scene):
    """With the goal behind, the three forward proposals all drive away from it; with turn-in-place
    primitives beside them the planner turns round first, and the rollout counts those picks."""
    from navwm.eval.planner import PlannerConfig

    data = episode(scene, (2.0, 0.0, 0.0), (5.0, 0.0, 0.0))
    base = R.RolloutConfig(mode="closed_loop", policy="foresight", planner=PlannerConfig(scorer="goal"))
    plain = R.run_rollout(data, GoalBehindStub(), base)
    assert plain["primitive_picks"] == 0
    st = R.start_rollout(data, GoalBehindStub(), dataclasses.replace(base, planner=PlannerConfig(scorer="goal", primitives=((0.0, 0.6), (0.0, -0.6)))))
    R.step(st)
    assert st.decisions_log[0]["index"] >= 3 and st.decisions_log[0]["proposals"] == 3
    np.testing.assert_allclose(st.path[1][:2], st.path[0][:2], atol=1e-9)  # turned in place
    assert abs(st.path[1][2] - st.path[0][2]) > 0.5
    while not st.done:
        R.step(st)
    assert R.summarize(st)["primitive_picks"] >= 1


class GoalLeftStub(GoalBehindStub):
    """Every proposal and a goal estimate 20 degrees to the left of the straight one at 8 units."""

    goal_estimate = np.array([8.0 * np.cos(np.radians(20.0)), 8.0 * np.sin(np.radians(20.0)), 0.0, 8.0])


def test_steered_copies_of_the_top_proposal_turn_the_robot_to_a_goal_beside_its_path(scene):
    """PlannerConfig.steer: rotated copies of the most probable proposal keep its probability, so the
    goal term turns the robot toward a goal no proposal points at; the rollout counts those picks
    apart from the primitives'."""
    from navwm.eval.planner import PlannerConfig

    data = episode(scene, (0.0, 0.0, 0.0), (3.0, 0.0, 0.0))
    cfg = R.RolloutConfig(mode="closed_loop", policy="foresight", planner=PlannerConfig(scorer="goal", steer=(-10.0, 10.0, 20.0)))
    st = R.start_rollout(data, GoalLeftStub(), cfg)
    R.step(st)
    dl = st.decisions_log[0]
    assert dl["proposals"] == 3 and dl["steered"] == 3
    assert st.last_plan.candidates.shape[0] == 6 and np.all(st.last_plan.probs[3:] == 0.6)  # the top proposal's probability
    # The left proposal's end (1.9, 0.9) lies 25 degrees off: the straight one steered by +20 points at the goal.
    assert dl["index"] == 5
    np.testing.assert_allclose(st.path[1][2] - st.path[0][2], np.radians(20.0), atol=1e-6)
    while not st.done:
        R.step(st)
    res = R.summarize(st)
    assert res["steer_picks"] >= 1 and res["primitive_picks"] == 0


class FarGateStub(GoalAheadStub):
    """GoalAheadStub with a critic whose p_far is scripted per decision (navwm.eval.memory far_gate)."""

    def __init__(self, p_far):
        super().__init__()
        self.critic = object()
        self.p_far = list(p_far)
        self.asked = 0

    def encode(self, context, obs, goal=None):
        super().encode(context, obs, goal)
        return SimpleNamespace(obs_latent=torch.zeros(1, 4, 4, 4), goal_latent=torch.zeros(1, 4, 4, 4))

    def encode_images(self, images):
        return torch.zeros(1, 4, 4, 4)

    def critic_far_probability(self, obs_latent, goal_latent):
        assert tuple(obs_latent.shape) == tuple(goal_latent.shape) == (1, 4, 4, 4)
        self.asked += 1
        return self.p_far[min(self.asked - 1, len(self.p_far) - 1)]


def test_far_gate_asks_the_critic_each_decision_and_carries_the_goal_between_recognised_readings(scene):
    """With memory far_gate the planner passes each reading's p_far from the critic: the first reading
    (recognised) is fused, the later ones (p_far 0.9) are not, so the goal stays where the first one
    put it in the world while the robot drives towards it. Without a critic the gate is refused."""
    from navwm.eval.memory import MemoryConfig
    from navwm.eval.planner import PlannerConfig, PlannerError

    data = episode(scene, (0.0, 0.0, 0.0), (3.0, 0.0, 0.0))
    cfg = R.RolloutConfig(mode="closed_loop", policy="foresight", planner=PlannerConfig(scorer="goal"), memory=MemoryConfig(far_gate=0.2))
    stub = FarGateStub([0.05, 0.9])
    st = R.start_rollout(data, stub, cfg)
    for _ in range(3):
        R.step(st)
    log = st.memory.log
    assert stub.asked == len(log) >= 3
    assert [e["unrecognised"] for e in log[:3]] == [False, True, True]
    assert [e["n"] for e in log[:3]] == [1, 1, 1]
    # the fused goal, 12 units ahead of the start, comes nearer as the robot drives along x
    assert log[2]["fused"][0] < log[0]["fused"][0] - 0.5
    with pytest.raises(PlannerError, match="far_gate"):
        R.run_rollout(data, GoalAheadStub(), cfg)


class TrueGoalStub(GoalBehindStub):
    """GoalBehindStub whose goal estimate is the truth: the episode's goal position in the frame of the
    rollout's pose (`state` set after start_rollout), in spacing units; it hands the estimate to the
    planner's own candidates as the Predictor does."""

    state = None

    def predict(self, context, obs, goal=None, spacing=None, imagine=True, reason=True, steps=None, seed=0, encoded=None, extra_waypoints=None):
        from navwm.geometry import to_local

        pose = self.state.pose
        xy, _ = to_local(self.state.data.goal_pose[None, :2], np.zeros(1), pose[:2], float(pose[2]))
        est = np.array([*(xy[0] / SPACING), 0.0, 4.0])
        p = StraightStub.predict(self, context, obs, goal, spacing, imagine, reason, steps, seed, encoded)
        if extra_waypoints is not None:
            extra, ep = extra_waypoints(p.waypoints, p.probs, goal_estimate=est)
            p.waypoints = np.concatenate([p.waypoints, extra])
            p.probs = np.concatenate([p.probs, ep if ep is not None else np.full(len(extra), p.probs.min())])
        p.goal_estimate = est
        return p


def test_the_arc_to_a_near_goal_is_picked_and_executed_beside_the_proposals(scene):
    """PlannerConfig.seek_goal: a goal 1 m away 25 degrees to the left, which no proposal (straight,
    and 0.3 rad a step either way) ends on; the arc through the estimate, beside them with the top
    proposal's probability, ends nearest the goal term's target, is picked and its first waypoint
    executed, and the goal is reached (within 0.15 m here) no later. The rollout counts those picks."""
    from navwm.eval.planner import PlannerConfig, goal_seek_waypoints

    b = np.radians(25.0)
    data = episode(scene, (1.0, 0.0, 0.0), (1.0 + np.cos(b), np.sin(b), 0.0))
    data = dataclasses.replace(data, start_pose=np.array([1.0, 0.0, 0.0]))  # heading +x: the goal 25 degrees to the left
    runs = {}
    for name, seek in (("plain", 0.0), ("seek", 2.0)):
        stub = TrueGoalStub()
        st = R.start_rollout(data, stub, R.RolloutConfig(mode="closed_loop", policy="foresight", success_radius=0.15,
                                                          planner=PlannerConfig(scorer="goal", seek_goal=seek)))  # fmt: skip
        stub.state = st
        R.step(st)
        first = st.decisions_log[0]
        if seek:
            assert first["proposals"] == 3 and first["seek"] == 3 and first["index"] == 3
            want = goal_seek_waypoints(np.array([np.cos(b), np.sin(b)]) / SPACING, 2, SPACING)[0, 0]
            np.testing.assert_allclose(st.path[1], [1.0 + want[0] * SPACING, want[1] * SPACING, want[2]], atol=1e-9)
        else:
            assert first["seek"] is None and first["proposals"] == 3
        while not st.done:
            R.step(st)
        runs[name] = R.summarize(st)
    assert runs["seek"]["success"] and runs["seek"]["seek_picks"] >= 1 and runs["plain"]["seek_picks"] == 0
    assert runs["seek"]["steps"] <= runs["plain"]["steps"]
