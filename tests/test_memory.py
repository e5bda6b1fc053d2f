"""The planner's episode memory (navwm.eval.memory): odometry-fused goal tracking against closed
form, the contact memory's geometry, the escape turn, and their use by the planner and the rollout."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navwm.eval import planner as P
from navwm.eval import scorers as S
from navwm.eval.memory import MemoryConfig, NavMemory, fuse_goal, goal_key

SPACING = 0.25


def _local(goal_xy, pose):
    """The goal (2,) world metres seen from `pose` (3,), in spacing units (robot frame)."""
    d = np.asarray(goal_xy, np.float64) - pose[:2]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]) / SPACING


def test_exact_measurements_from_a_moving_robot_fuse_to_the_goal():
    goal = np.array([3.0, 0.7])
    mem = NavMemory(SPACING)
    for t in range(6):
        pose = np.array([0.3 * t, 0.05 * t, 0.1 * t])
        mem.move(pose)
        loc = _local(goal, pose)
        out = mem.goal_estimate("g", np.array([loc[0], loc[1], 0.2, 9.0]))
        np.testing.assert_allclose(out[:2], loc, atol=1e-9)
        assert out[2] == 0.2 and out[3] == 9.0  # the latest measurement's yaw and steps


def test_fusion_averages_along_the_bearing_and_weights_near_ranges_more():
    cfg = MemoryConfig(robust_scale=1e9)  # plain least squares: closed form
    # Two measurements along one bearing (x axis), from positions 0 and 4: points 10 and 12.
    g = fuse_goal(np.array([[0.0, 0.0], [4.0, 0.0]]), np.zeros(2), np.array([10.0, 8.0]), cfg)
    a, b = cfg.range_sigma
    w = np.array([1 / (a + b * 10) ** 2, 1 / (a + b * 8) ** 2])
    np.testing.assert_allclose(g, [(w * [10.0, 12.0]).sum() / w.sum(), 0.0], atol=1e-9)
    assert abs(g[0] - 12.0) < abs(g[0] - 10.0)  # the nearer measurement weighs more


def test_saturated_ranges_weigh_less_and_an_outlier_is_bounded():
    cfg = MemoryConfig()
    pos = np.zeros((6, 2))
    r = np.array([14.0, 4.0, 4.0, 4.0, 4.0, 4.0])  # the 14 is beyond range_saturation: a weak lower bound
    g = fuse_goal(pos, np.zeros(6), r, cfg)
    assert abs(g[0] - 4.0) < 0.2
    bearings = np.array([0, 0, 0, 0, 0, 1.5])  # one bearing 86 degrees off
    g2 = fuse_goal(np.zeros((6, 2)), bearings, np.full(6, 4.0), cfg)
    plain = (4.0 * np.stack([np.cos(bearings), np.sin(bearings)], 1)).mean(0)  # the mean of the measured points: 0.9 off
    assert np.hypot(*(g2 - [4.0, 0.0])) < 0.6 < np.hypot(*(plain - [4.0, 0.0]))


def test_a_measurement_right_after_a_contact_is_left_out():
    mem = NavMemory(SPACING)
    mem.move([0.0, 0.0, 0.0])
    mem.goal_estimate("g", [8.0, 0.0, 0.0, 0.0])
    mem.add_contact([0.0, 0.0], [0.25, 0.0], [0.0, 0.0])
    mem.move([0.0, 0.0, 1.0])  # turned against the wall
    out = mem.goal_estimate("g", [8.0, 0.0, 0.0, 0.0])  # "straight ahead" again: not used
    assert mem.log[-1]["used"] is False
    np.testing.assert_allclose(out[:2], [8.0 * math.cos(1.0), -8.0 * math.sin(1.0)], atol=1e-9)


def test_goal_tracks_are_per_goal_image_and_goal_off_passes_the_measurement_through():
    mem = NavMemory(SPACING)
    a, b = np.zeros((4, 4, 3), np.uint8), np.ones((4, 4, 3), np.uint8)
    assert goal_key(a) != goal_key(b) and goal_key(a) == goal_key(a.copy())
    mem.goal_estimate(goal_key(a), [5.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(mem.goal_estimate(goal_key(b), [2.0, 1.0, 0.0, 0.0])[:2], [2.0, 1.0])
    off = NavMemory(SPACING, MemoryConfig(goal=False))
    np.testing.assert_array_equal(off.goal_estimate("g", [5.0, 1.0, 0.1, 3.0]), [5.0, 1.0, 0.1, 3.0])


def test_bad_values_are_refused_with_their_value():
    with pytest.raises(ValueError, match="spacing"):
        NavMemory(0.0)
    with pytest.raises(ValueError, match="finite"):
        NavMemory(SPACING).goal_estimate("g", [np.nan, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="'wings'"):
        MemoryConfig.from_parts("goal,wings")
    with pytest.raises(ValueError, match="noise model"):
        MemoryConfig(bearing_sigma=0.0)
    assert MemoryConfig.from_parts("") is None
    cfg = MemoryConfig.from_parts("bumps,goal")
    assert (cfg.goal, cfg.bumps, cfg.escape) == (True, True, False) and cfg.describe() == "goal+bumps"


def test_a_contact_leaves_a_surface_one_radius_beyond_the_reached_position():
    mem = NavMemory(SPACING, MemoryConfig(bump_points=3, bump_width=0.4))
    mem.move([1.0, 2.0, math.pi / 2])  # facing +y in the world
    mem.add_contact([1.0, 2.0], [1.0, 2.25], [1.0, 2.1])
    assert mem.contact_since_move
    pts = mem.obstacles()  # robot frame (forward, left)
    np.testing.assert_allclose(pts, [[0.4, -0.2], [0.4, 0.0], [0.4, 0.2]], atol=1e-9)
    mem.move([1.0, 2.0, math.pi / 2])
    assert mem.last_contact and not mem.contact_since_move


def test_escape_turns_towards_the_freer_side_and_stays_in_place():
    mem = NavMemory(SPACING)
    geo = S.FootprintGeometry()
    wall_right = np.array([[0.3, -0.3 - 0.1 * i] for i in range(8)])  # obstacles ahead and to the right

    wp, why = mem.escape_waypoints(lambda probes: S.path_clearance(wall_right, probes, geo), 4)
    np.testing.assert_array_equal(wp[:, :2], 0.0)
    np.testing.assert_allclose(wp[:, 2], [math.pi / 8, math.pi / 4, 3 * math.pi / 8, math.pi / 2], atol=1e-12)
    assert "left" in why
    wp2, why2 = mem.escape_waypoints(lambda probes: np.array([1.0, 1.0]), 4, goal_xy=np.array([3.0, -1.0]))
    assert wp2[-1, 2] < 0 and "goal" in why2


def _stub_predictor(goal_measurement):
    """A Predictor surface whose candidates all drive straight ahead but one that veers left, and a
    goal estimate fixed at `goal_measurement` (4,)."""
    from types import SimpleNamespace

    import torch

    from navwm.inference import Prediction

    wp = np.array([[[1.0 * (i + 1), 0.0, 0.0] for i in range(4)], [[1.0 * (i + 1), 0.1 * (i + 1), 0.0] for i in range(4)],
                   [[0.2 * (i + 1), 1.0 * (i + 1), 1.2] for i in range(4)]])  # fmt: skip

    class Stub:
        cfg = SimpleNamespace(frames=SimpleNamespace(context=1, horizon=4, image_size=8, spacing=SPACING, hfov_deg=90.0, camera_height=0.5))
        has_trajectory, has_world_model, has_reasoning, has_goal_estimate = True, False, True, True
        critic = foresight_weights = None
        device = torch.device("cpu")

        def network_modules(self):
            return {}

        def reason_current(self, enc):
            return None

        def encode(self, context, obs, goal=None):
            return SimpleNamespace(obs_latent=torch.zeros(1, 1, 4, 4))

        def predict(self, context, obs, goal=None, spacing=None, imagine=True, reason=True, steps=None, seed=0, encoded=None):
            return Prediction(waypoints=wp, probs=np.array([0.5, 0.3, 0.2]), targets=wp[:, -1, :2], anchors=None, spacing=spacing,
                              goal_estimate=np.array(goal_measurement, np.float64))  # fmt: skip

    return Stub()


def test_planner_uses_the_fused_goal_the_remembered_wall_and_the_escape_turn():
    img = np.zeros((8, 8, 3), np.uint8)
    ctx = img[None]
    pred = _stub_predictor([4.0, 0.0, 0.0, 4.0])
    mem = NavMemory(SPACING)
    mem.move([0.0, 0.0, 0.0])
    r = P.plan(pred, ctx, img, img, config=P.PlannerConfig(scorer="goal"), memory=mem)
    assert r.override is None and r.index == 0  # straight ahead to (4, 0)
    np.testing.assert_allclose(r.prediction.goal_estimate, r.prediction.goal_measurement)
    # A wall right ahead, felt: the straight candidates now touch it; the safety term says so.
    mem.add_contact([0.0, 0.0], [0.5, 0.0], [0.25, 0.0])  # the surface at 0.55 m ahead
    mem.move([0.0, 0.0, 0.0])
    inp = S.ScoreInputs(waypoints=_stub_predictor([4, 0, 0, 0]).predict(None, None, spacing=SPACING).waypoints, spacing=SPACING,
                        extra_obstacles=mem.obstacles())  # fmt: skip
    safety = S.score_safety(inp)
    assert max(safety[0], safety[1]) < -0.85 and safety[2] > -0.2  # straight through it / veering off
    # Every candidate touches the remembered wall (a wide one now) after a contact: the escape turn.
    wide = NavMemory(SPACING, MemoryConfig(bump_width=3.0, bump_points=31))
    wide.move([0.0, 0.0, 0.0])
    wide.add_contact([0.0, 0.0], [0.25, 0.0], [0.0, 0.0])
    wide.move([0.0, 0.0, 0.0])
    r2 = P.plan(pred, ctx, img, img, config=P.PlannerConfig(scorer="goal"), memory=wide)
    assert r2.override is not None and "escape" in r2.explanation
    np.testing.assert_array_equal(r2.waypoints[:, :2], 0.0)
    assert abs(r2.waypoints[-1, 2]) == pytest.approx(math.pi / 2)
    # Without a contact in the decision before, no escape: the safety term alone speaks.
    wide.move([0.0, 0.0, 0.0])
    assert P.plan(pred, ctx, img, img, config=P.PlannerConfig(scorer="goal"), memory=wide).override is None


def test_explore_penalises_ends_near_places_visited_before():
    mem = NavMemory(SPACING, MemoryConfig(explore=True, explore_skip=1, explore_weight=2.0, explore_radius=0.5))
    np.testing.assert_array_equal(mem.explore_scores(np.array([[1.0, 0.0]])), [0.0])  # nothing visited yet
    for x in (0.0, 1.0, 2.0):
        mem.move([x, 0.0, 0.0])
    mem.move([2.0, 0.0, math.pi])  # turned back at x = 2: the place of the newest decision is skipped
    ends = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])  # robot frame: back to x = 1, sideways to (2, -1), x = 2 itself
    sc = mem.explore_scores(ends)
    np.testing.assert_allclose(sc[0], -2.0, atol=1e-9)  # exactly on the place visited at x = 1
    np.testing.assert_allclose(sc[1], -2.0 * math.exp(-1.0 / (2 * 0.25)), atol=1e-9)  # 1 m from x = 2's first visit
    assert sc[2] == pytest.approx(-2.0)  # x = 2 was visited before (its first decision)
    off = NavMemory(SPACING)  # explore is off by default
    off.move([0.0, 0.0, 0.0]); off.move([0.0, 0.0, 0.0]); off.move([0.0, 0.0, 0.0])
    np.testing.assert_array_equal(off.explore_scores(np.zeros((2, 2))), [0.0, 0.0])


def test_grid_geodesic_against_closed_form_and_around_a_wall():
    """_grid_geodesic on an open grid: straight and diagonal runs cost 1 and sqrt(2) cells; a wall
    makes the path go round its end; blocked and cut-off cells are inf."""
    from navwm.eval.memory import _grid_geodesic

    free = np.ones((21, 21), bool)
    d = _grid_geodesic(free, (10, 10), 0.1)
    assert d[10, 10] == 0.0
    np.testing.assert_allclose([d[10, 15], d[15, 10], d[15, 15], d[13, 14]], [0.5, 0.5, 5 * 0.1 * math.sqrt(2), 0.1 * (3 * math.sqrt(2) + 1)], atol=1e-9)
    free[5, 0:18] = False  # a wall across row 5, open at columns 18..20
    d = _grid_geodesic(free, (10, 10), 0.1)
    assert np.isinf(d[5, 3]) and d[0, 10] > 1.0 + 0.5  # round the wall's end at column 18, not 1.0 straight
    cut = np.ones((9, 9), bool)
    cut[4, :] = False
    assert np.isinf(_grid_geodesic(cut, (0, 0), 0.1)[8, 8])
    diag = np.ones((3, 3), bool)
    diag[0, 1] = diag[1, 0] = False  # two diagonal obstacle cells: no squeezing between them
    assert np.isinf(_grid_geodesic(diag, (0, 0), 0.1)[1, 1])


def test_the_map_steers_the_goal_term_round_a_seen_wall():
    """map part: a wall seen 1 m ahead (open on the left) between the robot and a goal 3 m ahead. The
    straight-line goal term prefers the candidate into the wall; the geodesic one prefers the left
    candidate, round the wall's open end. Views are kept in the odometry frame, so after the robot
    turns the same wall stays where it was."""
    m = NavMemory(0.25, MemoryConfig.from_parts("map"))
    assert m.config.map and not m.config.goal and m.config.describe() == "map"
    m.move(np.array([0.0, 0.0, 0.0]))
    wall = np.stack([np.full(40, 1.0), np.linspace(-2.0, 1.5, 40)], 1)  # metres (forward, left)
    m.add_view(wall)
    ends = np.array([[0.8, 0.0], [0.6, 0.6], [0.6, -0.6]])  # metres: ahead, left, right
    straight = S.score_goal(S.ScoreInputs(waypoints=np.repeat(ends[:, None] / 0.25, 2, 1), goal_estimate=np.array([12.0, 0.0, 0.0, 12.0])))
    assert int(np.argmax(straight)) == 0
    inp = S.ScoreInputs(waypoints=np.repeat(ends[:, None] / 0.25, 2, 1), goal_estimate=np.array([12.0, 0.0, 0.0, 12.0]), spacing=0.25,
                        goal_field=lambda target: m.goal_field([3.0, 0.0]))
    geo = S.score_goal(inp)
    assert int(np.argmax(geo)) == 1 and geo[0] == geo.min()
    m.move(np.array([0.0, 0.0, math.pi / 2]))  # turned left in place: the wall is now on the right
    np.testing.assert_allclose(m.map_points()[:, 1], -1.0, atol=1e-9)
    off = NavMemory(0.25, MemoryConfig.from_parts("bumps"))
    off.add_view(wall)
    assert off.views == []  # map off: nothing kept
    with pytest.raises(ValueError, match="map settings"):
        MemoryConfig(map_cell=0.0)


def test_planner_reads_the_current_depth_into_the_map_and_goes_round_the_wall():
    """The planner adds each decision's current-frame obstacles (world reasoning's depth) to the map,
    and the goal scorer then ranks the candidates that end inside the (grown) wall last and picks the
    one that turns away from it, where the straight-line goal term drives into the wall."""
    img = np.zeros((8, 8, 3), np.uint8)
    pred = _stub_predictor([8.0, 0.0, 0.0, 8.0])  # the goal 2 m straight ahead

    r = 16
    depth = np.full((r, r), np.inf)
    depth[:, : r // 2 + 2] = 1.2  # a wall 1.2 m ahead over the left half of the view and just past the centre
    pred.reason_current = lambda enc: (depth, None)
    plain = P.plan(pred, img[None], img, img, config=P.PlannerConfig(scorer="goal"), memory=NavMemory(SPACING, MemoryConfig.from_parts("bumps")))
    assert plain.index == 0  # straight ahead, into the wall
    mem = NavMemory(SPACING, MemoryConfig.from_parts("map"))
    mem.move([0.0, 0.0, 0.0])
    r2 = P.plan(pred, img[None], img, img, config=P.PlannerConfig(scorer="goal"), memory=mem)
    assert len(mem.views) == 1 and len(mem.views[0]) > 0
    assert r2.index == 2  # the candidate that turns away before the wall (the other two end inside it, grown by the body)


def test_without_obstacles_the_geodesic_goal_term_ranks_like_the_straight_one():
    """Pulled in to the candidates' reach (as score_goal does), the map's goal term equals the
    straight-line one up to the grid's discretisation when nothing is mapped."""
    m = NavMemory(0.25, MemoryConfig.from_parts("map"))
    m.move(np.array([0.0, 0.0, 0.0]))
    rng = np.random.default_rng(0)
    ends = np.stack([rng.uniform(1.0, 5.5, 8), rng.uniform(-2.0, 2.0, 8)], 1)  # spacing units
    wp = np.repeat(ends[:, None], 2, 1)
    est = np.array([11.0, 5.0, 0.0, 12.0])
    straight = S.score_goal(S.ScoreInputs(waypoints=wp, goal_estimate=est))
    geo = S.score_goal(S.ScoreInputs(waypoints=wp, goal_estimate=est, spacing=0.25, goal_field=m.goal_field))
    np.testing.assert_allclose(geo, straight, atol=0.1 / 0.25 * 1.2)  # a few cells of 0.1 m, in spacing units
    assert np.argmax(geo) == np.argmax(straight)


def test_goal_reset_restarts_the_track_when_a_reading_disagrees_and_keeps_agreeing_ones():
    """goal_reset: readings that agree with the track keep fusing (the fused goal is steadier than
    each); a reading far outside its own error scales restarts the track, so the estimate is that
    reading; with the reset off the same reading is outvoted by the old ones."""
    goal = np.array([3.0, 0.0])
    noisy = [np.array([0.3, 0.2]), np.array([-0.3, -0.2]), np.array([0.2, -0.3])]  # spacing units
    on, off = NavMemory(SPACING, MemoryConfig(goal_reset=1.0)), NavMemory(SPACING)
    for t, e in enumerate(noisy):
        pose = np.array([0.2 * t, 0.0, 0.0])
        for mem in (on, off):
            mem.move(pose)
            mem.goal_estimate("g", np.r_[_local(goal, pose) + e, 0.0, 5.0])
    assert not any(e["reset"] for e in on.log) and len(on.tracks["g"].ranges) == 3
    np.testing.assert_allclose(on.log[-1]["fused"], off.log[-1]["fused"])  # no reset: the same fusion
    # The reading swings 40 degrees (the goal 2 m to the side: a goal out of view whose reading wanders):
    # 1.8 of its own scales off the track (the lateral scale is 0.2 r + 1 spacing units).
    pose = np.array([0.6, 0.0, 0.0])
    far = np.r_[_local(goal + [0.0, 2.0], pose), 0.0, 5.0]
    for mem in (on, off):
        mem.move(pose)
    assert 1.5 < on._innovation(on.tracks["g"], pose[:2] / SPACING, far[:2]) < 2.0
    np.testing.assert_allclose(on.goal_estimate("g", far)[:2], far[:2], atol=1e-9)
    assert on.log[-1]["reset"] and len(on.tracks["g"].ranges) == 1
    kept = off.goal_estimate("g", far)[:2]
    assert np.hypot(*(kept - far[:2])) > 2.0  # without the reset, the three old readings outvote it


def test_memory_settings_parse_describe_and_refuse_bad_values():
    cfg = MemoryConfig.from_parts("goal,bumps,escape,goal_reset=3")
    assert cfg.goal_reset == 3.0 and cfg.describe() == "goal+bumps+escape+goal_reset=3"
    assert MemoryConfig.from_parts("bumps,escape").describe() == "bumps+escape"
    with pytest.raises(ValueError, match="'wingspan'"):
        MemoryConfig.from_parts("goal,wingspan=3")
    with pytest.raises(ValueError, match="'goal_reset=x'"):
        MemoryConfig.from_parts("goal,goal_reset=x")
    with pytest.raises(ValueError, match="without a part"):
        MemoryConfig.from_parts("goal_reset=3")
    with pytest.raises(ValueError, match="goal_reset"):
        MemoryConfig(goal_reset=-1.0)


def test_view_gate_keeps_a_goal_out_of_view_on_odometry_and_reads_it_again_in_view():
    """view_gate: once the tracked goal lies beyond the gate angle of the heading, a reading (which
    then says "ahead" whatever the truth) is left out and the estimate follows the robot's motion;
    with the goal back in view, readings fuse again. Off (0), the wrong reading is fused."""
    goal = np.array([4.0, 0.0])
    gated, plain = NavMemory(SPACING, MemoryConfig(view_gate=40.0)), NavMemory(SPACING)
    for mem in (gated, plain):
        mem.move(np.zeros(3))
        mem.goal_estimate("g", np.r_[_local(goal, np.zeros(3)), 0.0, 5.0])
    # The robot turns 90 degrees left: the goal is now to its right, out of view; the reader says "ahead".
    pose = np.array([0.0, 0.0, np.pi / 2])
    ahead = np.array([3.0, 0.0, 0.0, 5.0])
    for mem in (gated, plain):
        mem.move(pose)
    est = gated.goal_estimate("g", ahead)
    np.testing.assert_allclose(est[:2], _local(goal, pose), atol=1e-6)  # carried by odometry
    assert gated.log[-1]["gated"] and not gated.log[-1]["used"] and len(gated.tracks["g"].ranges) == 1
    assert np.hypot(*(plain.goal_estimate("g", ahead)[:2] - _local(goal, pose))) > 1.0  # fused: pulled off the goal
    # Facing the goal again, a reading is used.
    pose = np.array([0.5, 0.0, 0.1])
    gated.move(pose)
    gated.goal_estimate("g", np.r_[_local(goal, pose), 0.0, 5.0])
    assert gated.log[-1]["used"] and not gated.log[-1]["gated"] and len(gated.tracks["g"].ranges) == 2
    assert MemoryConfig.from_parts("goal,view_gate=40").describe() == "goal+view_gate=40"
    with pytest.raises(ValueError, match="view_gate"):
        MemoryConfig(view_gate=200.0)


def test_range_gate_fuses_only_near_readings_and_passes_far_ones_through_until_then():
    """range_gate: a reading farther than the gate (metres) is not fused; while the track is empty the
    decision uses that reading as it is. Once a near reading is fused, a later far (short-placed) one
    does not move the fused goal."""
    goal = np.array([6.0, 0.0])
    mem = NavMemory(SPACING, MemoryConfig(range_gate=4.0))
    mem.move(np.zeros(3))
    far = np.array([5.0 / SPACING, 0.0, 0.0, 9.0])  # 6 m away, read at 5 m: beyond the 4 m gate
    est = mem.goal_estimate("g", far)
    np.testing.assert_allclose(est, far)  # passed through
    assert mem.log[-1]["far"] and not mem.log[-1]["used"] and "g" in mem.tracks and not mem.tracks["g"].ranges
    pose = np.array([3.0, 0.0, 0.0])
    mem.move(pose)
    near = np.r_[_local(goal, pose), 0.0, 5.0]  # 3 m: fused
    np.testing.assert_allclose(mem.goal_estimate("g", near)[:2], near[:2], atol=1e-6)
    assert mem.log[-1]["used"] and len(mem.tracks["g"].ranges) == 1
    pose = np.array([2.0, 0.0, 0.0])  # backed off; the reader says 4.5 m (far, wrong): left out
    mem.move(pose)
    np.testing.assert_allclose(mem.goal_estimate("g", np.array([4.5 / SPACING, 1.0, 0.0, 9.0]))[:2], _local(goal, pose), atol=1e-6)
    assert mem.log[-1]["far"] and len(mem.tracks["g"].ranges) == 1
    _setting_round_trip_and_refusals("range_gate", 4, (-1.0, float("nan"), float("inf")))


def test_far_gate_fuses_only_recognised_readings_and_carries_the_goal_by_odometry():
    """far_gate: a reading whose p_far (the critic: "not on the route ahead of this frame") exceeds the
    gate is not fused; while the track is empty it is used as it is. Once a recognised reading is
    fused, an unrecognised one (the pose head's "ahead" for a goal behind the robot) does not move the
    goal, which follows the robot's odometry."""
    goal = np.array([3.0, 1.0])
    mem = NavMemory(SPACING, MemoryConfig(far_gate=0.2))
    mem.move(np.zeros(3))
    guess = np.array([2.0 / SPACING, 0.0, 0.0, 9.0])
    np.testing.assert_allclose(mem.goal_estimate("g", guess, p_far=0.6), guess)  # passed through, not fused
    assert mem.log[-1]["unrecognised"] and not mem.log[-1]["used"] and not mem.tracks["g"].ranges
    seen = np.r_[_local(goal, np.zeros(3)), 0.0, 5.0]
    np.testing.assert_allclose(mem.goal_estimate("g", seen, p_far=0.05)[:2], seen[:2], atol=1e-6)
    assert mem.log[-1]["used"] and not mem.log[-1]["unrecognised"]
    pose = np.array([3.5, 0.0, 0.0])  # drove past it: the goal is behind and to the left
    mem.move(pose)
    ahead = np.array([1.5 / SPACING, 0.0, 0.0, 9.0])  # the pose head's answer for a goal it cannot see
    est = mem.goal_estimate("g", ahead, p_far=0.9)
    np.testing.assert_allclose(est[:2], _local(goal, pose), atol=1e-6)
    assert est[0] < 0  # behind the robot: the planner turns back
    assert len(mem.tracks["g"].ranges) == 1
    with pytest.raises(ValueError, match="p_far"):
        mem.goal_estimate("g", ahead)  # the gate needs the reading's p_far
    with pytest.raises(ValueError, match="p_far"):
        mem.goal_estimate("g", ahead, p_far=1.5)
    off = NavMemory(SPACING, MemoryConfig())
    off.move(np.zeros(3))
    np.testing.assert_allclose(off.goal_estimate("g", ahead), ahead)  # gate off: no p_far needed
    _setting_round_trip_and_refusals("far_gate", 0.1, (-0.1, 1.0, float("nan")))


def test_near_gate_keeps_the_farther_readings_goal_for_the_last_metres():
    """near_gate: a reading nearer than the gate (metres) is not fused; the goal fused from the
    farther readings is carried by odometry instead, so a wrong near reading (the pose head's worst)
    does not turn the robot away in the last metre. With an empty track it is used as it is."""
    goal = np.array([4.0, -0.3])
    mem = NavMemory(SPACING, MemoryConfig(near_gate=1.5))
    mem.move(np.array([3.0, 0.0, 0.0]))
    close = np.array([1.0 / SPACING, 0.5, 0.0, 2.0])
    np.testing.assert_allclose(mem.goal_estimate("g", close), close)  # nothing fused yet: as it is
    assert mem.log[-1]["near"] and not mem.log[-1]["used"]
    mem = NavMemory(SPACING, MemoryConfig(near_gate=1.5))
    mem.move(np.zeros(3))
    mem.goal_estimate("g", np.r_[_local(goal, np.zeros(3)), 0.0, 9.0])  # 4 m away: fused
    pose = np.array([3.2, 0.0, 0.0])
    mem.move(pose)
    wrong = np.array([0.2 / SPACING, 1.0 / SPACING, 0.0, 1.0])  # read at ~1 m, to the left: the goal is to the right
    est = mem.goal_estimate("g", wrong)
    np.testing.assert_allclose(est[:2], _local(goal, pose), atol=1e-6)
    assert mem.log[-1]["near"] and len(mem.tracks["g"].ranges) == 1
    _setting_round_trip_and_refusals("near_gate", 1.5, (-1.0, float("nan"), float("inf")))


def test_goal_recognition_probe_figures_on_crafted_readings():
    """bench/goal_recognition.py (the far gate's measurement): AUC with ties, and the per-class /
    per-gate figures from readings whose answers are known."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("goal_recognition", Path(__file__).resolve().parents[1] / "bench" / "goal_recognition.py")
    gr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gr)
    assert gr.auc(np.array([3.0, 2.0, 1.0, 0.0]), np.array([True, True, False, False])) == 1.0
    assert gr.auc(np.array([0.0, 1.0]), np.array([True, False])) == 0.0
    assert gr.auc(np.ones(4), np.array([True, False, True, False])) == 0.5  # all tied: chance
    assert math.isnan(gr.auc(np.ones(3), np.ones(3, bool)))
    # two goals in view read well with p_far 0.05, two hidden ones read 90 degrees off with p_far 0.6,
    # one 0.5 m away (left out: under 1 m)
    r = {"visibility": np.array(["in_view", "in_view", "hidden", "hidden", "in_view"]), "true_range": np.array([3.0, 4.0, 5.0, 6.0, 0.5]),
         "read_range": np.array([2.5, 3.5, 2.0, 2.0, 0.5]), "p_far": np.array([0.05, 0.05, 0.6, 0.6, 0.0]),
         "bearing_error": np.array([2.0, 4.0, 90.0, 90.0, 1.0])}
    s = gr.summarize(r)
    assert s["decisions"] == 4 and s["auc_in_view"] == 1.0 and s["median_error"] == 47.0
    assert s["classes"]["in_view"] == {"n": 2, "error": 3.0, "p_far": 0.05, "true_over_read": pytest.approx((3 / 2.5 + 4 / 3.5) / 2)}
    assert s["classes"]["hidden"]["error"] == 90.0 and "beside" not in s["classes"]
    g01 = s["gates"][0]
    assert g01["p_far_below"] == 0.1 and g01["kept"] == 0.5 and g01["in_view"] == 1.0 and g01["error"] == 3.0 and g01["off_45"] == 0.0
    assert s["gates"][-1]["p_far_below"] == 0.5 and s["gates"][-1]["kept"] == 0.5
    assert [b["read_m"] for b in s["recognised_by_range"]] == [[2, 3], [3, 4]]


def _setting_round_trip_and_refusals(name: str, good: float, bad: tuple) -> None:
    """A MemoryConfig setting given as NAME=VALUE shows in describe(); each bad value is refused by name."""
    assert MemoryConfig.from_parts(f"goal,{name}={good:g}").describe() == f"goal+{name}={good:g}"
    for value in bad:
        with pytest.raises(ValueError, match=name):
            MemoryConfig(**{name: value})
