"""The scorer registry on crafted inputs whose right answer is known: a candidate driving into a wall
loses the safety term, a candidate whose imagined frames approach the goal wins goal progress, the
foresight score combines them with the intent prior; bad inputs fail naming the value."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from navwm.constants import CLASS_ID
from navwm.eval import planner as P
from navwm.eval import scorers as S
from navwm.inference import Prediction

R, C, H, N = 16, 2, 4, 3
GEO = S.FootprintGeometry()  # 90 deg, camera 0.5 m up, radius 0.3 m


def wall_view(dist: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth / semantics (R, R) of a wall facing the camera `dist` metres ahead, floor below it."""
    f = R / 2.0  # 90 deg
    rows = (np.arange(R) + 0.5 - R / 2) / f  # (R,) downward slope of each pixel row
    floor_z = np.where(rows > 0, GEO.camera_height / np.maximum(rows, 1e-9), np.inf)  # z where the row meets the floor
    z = np.minimum(np.broadcast_to(floor_z[:, None], (R, R)), dist)
    sem = np.where(z < dist, CLASS_ID["floor"], CLASS_ID["wall"]).astype(np.uint8)
    return z.astype(np.float32), sem


def free_view() -> tuple[np.ndarray, np.ndarray]:
    z, _ = wall_view(1e6)
    z = np.where(np.isfinite(z) & (z < 1e5), z, 0.0).astype(np.float32)  # no hit above the horizon: invalid depth (sky)
    sem = np.where(z > 0, CLASS_ID["floor"], CLASS_ID["sky"]).astype(np.uint8)
    return z, sem


def test_footprint_clearance_geometry():
    z, sem = wall_view(1.2)
    c = S.footprint_clearance(z, sem, GEO)
    assert c == pytest.approx(1.2)
    # Without semantics the height test alone keeps the floor out of the footprint.
    assert S.footprint_clearance(z, None, GEO) == pytest.approx(1.2)
    fz, fs = free_view()
    assert S.footprint_clearance(fz, fs, GEO) == GEO.max_range
    # A pole beside the corridor (1 m ahead, 0.6 m to the right) is no obstacle; inside it is.
    zp = fz.copy()
    col_out = int(R / 2 + 0.6 * (R / 2) / 1.0)  # x = (u - R/2) z / f
    zp[:R // 2 + 2, col_out] = 1.0
    sp = fs.copy()
    sp[:R // 2 + 2, col_out] = CLASS_ID["pole"]
    assert S.footprint_clearance(zp, sp, GEO) == GEO.max_range
    zp[:R // 2 + 2, R // 2] = 1.0
    sp[:R // 2 + 2, R // 2] = CLASS_ID["pole"]
    assert S.footprint_clearance(zp, sp, GEO) == pytest.approx(1.0)
    with pytest.raises(S.ScorerError, match=r"square maps, got shape \(4, 5\)"):
        S.footprint_clearance(np.ones((4, 5)), None, GEO)


def _depth_batch(kinds: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(K, N, R, R) views: 'wall' closes in to 0.15 m by the last pose, 'free' stays open."""
    d, s = [], []
    for k in kinds:
        views = [wall_view(dist) for dist in np.linspace(0.8, 0.15, N)] if k == "wall" else [free_view()] * N
        d.append(np.stack([v[0] for v in views]))
        s.append(np.stack([v[1] for v in views]))
    return np.stack(d), np.stack(s)


def test_a_candidate_into_a_wall_loses_the_safety_term():
    depth, sem = _depth_batch(["free", "wall", "free"])
    inp = S.ScoreInputs(depth=depth, semantic=sem, spacing=0.25, geometry=GEO)
    s = S.score("safety", inp)
    assert s.shape == (3,) and s[0] == 0.0 and s[2] == 0.0
    d_safe = GEO.radius + 0.25
    assert s[1] == pytest.approx(-(d_safe - 0.15) / d_safe)


def test_path_clearance_sweeps_candidates_through_the_current_frames_obstacles():
    """A wall 1.0 m ahead in the CURRENT frame: the straight candidate driving 1.2 m into it loses,
    one that stops short or turns away keeps a full score; the sky and the floor are never obstacles."""
    z, sem = wall_view(1.0)
    pts = S.obstacle_points(z, sem, GEO)
    assert len(pts) and np.allclose(pts[:, 0], 1.0) and np.all(np.abs(pts[:, 1]) <= 1.0 * (1 + 1 / R))  # (forward, left)
    fz, fs = free_view()
    assert len(S.obstacle_points(fz, fs, GEO)) == 0  # floor + sky only
    sp = 0.25
    n = np.arange(1, N + 1)[:, None]
    straight = np.concatenate([1.2 / sp * n / N, 0 * n, 0 * n], 1)  # (N, 3) spacing units: ends 0.2 m past the wall
    short = np.concatenate([0.2 / sp * n / N, 0 * n, 0 * n], 1)  # ends 0.8 m before it
    # Turns away: sideways more than the wall's half width (tan 45 deg x 1 m) before reaching it.
    away = np.concatenate([0.5 / sp * n / N, 2.0 / sp * n / N, 0 * n], 1)
    wp = np.stack([straight, short, away])  # (3, N, 3)
    c = S.path_clearance(pts, wp[..., :2] * sp, GEO)
    assert c[0] < 0.1 and c[1] == pytest.approx(0.8, abs=0.01) and c[2] > GEO.radius + sp
    inp = S.ScoreInputs(current_depth=z, current_semantic=sem, waypoints=wp, spacing=sp, geometry=GEO)
    s = S.score("safety", inp)
    assert s[0] < -0.8 and s[1] == 0.0 and s[2] == 0.0
    # Without the current-frame maps, the future-pose maps decide (the fallback).
    with pytest.raises(S.ScorerError, match="depth"):
        S.score("safety", S.ScoreInputs(spacing=sp, geometry=GEO))
    with pytest.raises(S.ScorerError, match=r"\(K, N, 2\) metres"):
        S.path_clearance(pts, np.zeros((3, 2)), GEO)


class DistanceCritic:
    """A critic whose distance is exactly 10 x the mean squared latent distance (steps)."""

    config = SimpleNamespace(latent_channels=C, latent_size=H)

    def route_distance(self, z, g):
        return 10.0 * ((z - g) ** 2).flatten(1).mean(1)


def approaching_latents(goal: torch.Tensor, obs: torch.Tensor, towards: list[bool]) -> torch.Tensor:
    """(K, N, C, H, H): candidates that move from obs to the goal (towards) or away from it."""
    out = []
    for t in towards:
        a = torch.linspace(0.3, 0.9, N) if t else -torch.linspace(0.3, 0.9, N)
        out.append(torch.stack([obs + ai * (goal - obs) for ai in a]))
    return torch.stack(out)


def test_a_candidate_whose_imagined_frames_approach_the_goal_wins_progress():
    g, o = torch.randn(C, H, H, generator=torch.Generator().manual_seed(0)), torch.zeros(C, H, H)
    lat = approaching_latents(g, o, [False, True, False])
    inp = S.ScoreInputs(latents=lat, goal_latent=g, obs_latent=o, critic=DistanceCritic())
    s = S.score("progress", inp)
    assert int(np.argmax(s)) == 1 and s[1] > 0 > s[0]
    # The formula: D(obs, g) - mean_n D(z_n, g).
    d0 = float(DistanceCritic().route_distance(o[None], g[None])[0])
    dn = DistanceCritic().route_distance(lat[1], g[None].expand(N, -1, -1, -1)).mean()
    assert s[1] == pytest.approx(d0 - float(dn), rel=1e-6)
    with pytest.raises(S.ScorerError, match=r"goal latent of shape \(2, 4, 4\), got \(2, 8, 8\)"):
        S.score("progress", S.ScoreInputs(latents=lat, goal_latent=torch.zeros(C, 8, 8), critic=DistanceCritic()))
    with pytest.raises(S.ScorerError, match="needs critic"):
        S.score("progress", S.ScoreInputs(latents=lat, goal_latent=g))


def test_foresight_combines_progress_safety_and_intent():
    g, o = torch.randn(C, H, H, generator=torch.Generator().manual_seed(1)), torch.zeros(C, H, H)
    # 0: most probable, goes away; 1: approaches the goal but into a wall; 2: approaches, free.
    lat = approaching_latents(g, o, [False, True, True])
    depth, sem = _depth_batch(["free", "wall", "free"])
    probs = np.array([0.6, 0.25, 0.15])
    w = S.ForesightWeights(progress=1.0, safety=20.0, intent=1.0, chosen_on={"split": "test-fixture"})
    inp = S.ScoreInputs(latents=lat, goal_latent=g, obs_latent=o, critic=DistanceCritic(), depth=depth, semantic=sem, spacing=0.25,
                        probs=probs, weights=w, geometry=GEO)
    s = S.score("foresight", inp)
    assert int(np.argmax(s)) == 2
    expect = S.score("progress", inp) + 20.0 * S.score("safety", inp) + np.log(probs)
    np.testing.assert_allclose(s, expect, rtol=1e-12)
    # Beyond the trust radius (the critic puts the goal farther than R steps) progress does not count.
    d0 = float(DistanceCritic().route_distance(o[None], g[None])[0])
    far_trust = S.ForesightWeights(progress=1.0, safety=0.0, intent=1.0, trust_steps=0.5 * d0, chosen_on={"split": "x"})
    np.testing.assert_allclose(S.score("foresight", S.ScoreInputs(**{**inp.__dict__, "weights": far_trust})), np.log(probs), rtol=1e-12)
    near_trust = S.ForesightWeights(progress=1.0, safety=0.0, intent=1.0, trust_steps=2.0 * d0, chosen_on={"split": "x"})
    np.testing.assert_allclose(S.score("foresight", S.ScoreInputs(**{**inp.__dict__, "weights": near_trust})),
                               S.score("progress", inp) + np.log(probs), rtol=1e-12)
    # With the intent prior alone the most probable candidate wins: the terms really decide.
    only_intent = S.ForesightWeights(progress=0.0, safety=0.0, intent=1.0, chosen_on={"split": "x"})
    assert int(np.argmax(S.score("foresight", S.ScoreInputs(probs=probs, weights=only_intent)))) == 0


def test_weights_file_round_trip_and_refusals(tmp_path):
    w = S.ForesightWeights(progress=0.5, safety=2.0, intent=1.0, chosen_on={"split": "val (training scenes)", "samples": 10})
    f = w.save(tmp_path / "w.json")
    assert S.ForesightWeights.load(f) == w
    w10 = S.ForesightWeights(progress=0.5, trust_steps=10.0, chosen_on={"split": "val"})
    assert S.ForesightWeights.load(w10.save(tmp_path / "w10.json")) == w10
    d = json.loads(f.read_text())
    d["scorer"] = "latent_intent"
    (tmp_path / "other.json").write_text(json.dumps(d))
    with pytest.raises(S.ScorerError, match="weights for scorer 'latent_intent', not for 'foresight'"):
        S.ForesightWeights.load(tmp_path / "other.json")
    d["scorer"] = "foresight"
    d["chosen_on"] = {}
    (tmp_path / "nosplit.json").write_text(json.dumps(d))
    with pytest.raises(S.ScorerError, match="which split chose the weights"):
        S.ForesightWeights.load(tmp_path / "nosplit.json")
    (tmp_path / "bad.json").write_text(json.dumps({"type": "navwm"}))
    with pytest.raises(S.ScorerError, match="not a scorer weights file"):
        S.ForesightWeights.load(tmp_path / "bad.json")
    with pytest.raises(S.ScorerError, match="safety must be a finite number >= 0, got -1"):
        S.ForesightWeights(safety=-1)


def test_registry_describes_every_scorer_and_its_needs():
    assert set(S.SCORERS) >= {"latent", "latent_intent", "ssim", "psnr", "intent", "progress", "safety", "foresight"}
    for name in S.SCORERS:
        assert S.get(name).description  # its row of the table
    assert S.missing_needs("foresight", world_model=True, intent=True, critic=False, reasoning=False) == ["critic", "world reasoning"]
    assert S.missing_needs("intent", world_model=False, intent=True, critic=False, reasoning=False) == []
    with pytest.raises(S.ScorerError, match="unknown scorer 'nope'"):
        S.get("nope")
    assert P.SCORERS == S.SCORERS and "foresight" in P.IMAGINING_SCORERS and "safety" not in P.CEM_SCORERS


class ForesightStub:
    """The Predictor surface of the foresight planner with scripted proposals, imagination and geometry."""

    def __init__(self, critic=None, weights=None):
        self.cfg = SimpleNamespace(frames=SimpleNamespace(context=1, horizon=N, image_size=8, spacing=0.25, hfov_deg=90.0, camera_height=0.5))
        self.has_trajectory = self.has_world_model = self.has_reasoning = True
        self.critic, self.foresight_weights = critic, weights
        self.device = torch.device("cpu")
        self.goal_latent = torch.randn(C, H, H, generator=torch.Generator().manual_seed(2))
        self.obs_latent = torch.zeros(C, H, H)

    def network_modules(self):
        return {}

    def reason_current(self, enc):
        return None  # no current-frame maps: safety falls back to the future-pose maps

    def encode(self, context, obs, goal=None):
        return SimpleNamespace(obs_latent=self.obs_latent[None])

    def encode_images(self, images):
        return self.goal_latent[None]

    def predict(self, context, obs, goal=None, spacing=None, imagine=True, reason=True, steps=None, seed=0, encoded=None):
        wp = np.stack([np.stack([[i + 1.0, 0.3 * (k - 1) * (i + 1), 0.0] for i in range(N)]) for k in range(3)])
        p = Prediction(waypoints=wp, probs=np.array([0.6, 0.25, 0.15]), targets=wp[:, -1, :2], anchors=None, spacing=spacing)
        if imagine:
            p.latents = approaching_latents(self.goal_latent, self.obs_latent, [False, True, True])
            p.frames = np.zeros((3, N, 8, 8, 3), np.uint8)
        if reason:
            p.depth, p.semantic = _depth_batch(["free", "wall", "free"])
        return p


def test_planner_runs_the_foresight_scorer_and_names_what_is_missing():
    img = np.zeros((8, 8, 3), np.uint8)
    w = S.ForesightWeights(progress=1.0, safety=20.0, intent=1.0, chosen_on={"split": "fixture"})
    r = P.plan(ForesightStub(DistanceCritic(), w), img[None], img, img, config=P.PlannerConfig(scorer="foresight"))
    assert r.index == 2 and r.scorer == "foresight"
    assert P.plan(ForesightStub(DistanceCritic(), w), img[None], img, img, config=P.PlannerConfig(scorer="intent")).index == 0
    with pytest.raises(P.PlannerError, match="needs critic"):
        P.plan(ForesightStub(None, w), img[None], img, img, config=P.PlannerConfig(scorer="foresight"))
    with pytest.raises(P.PlannerError, match="foresight_weights.json"):
        P.plan(ForesightStub(DistanceCritic(), None), img[None], img, img, config=P.PlannerConfig(scorer="foresight"))
    # A goal image of another size than the observation's and the model's is refused, naming it.
    with pytest.raises(P.PlannerError, match="goal image of size 12x10"):
        P.plan(ForesightStub(DistanceCritic(), w), img[None], img, np.zeros((10, 12, 3), np.uint8), config=P.PlannerConfig(scorer="foresight"))


def test_shipped_checkpoint_plans_with_its_critic_and_weights():
    from pathlib import Path

    from navwm.inference import Predictor

    folder = Path(__file__).resolve().parents[1] / "checkpoints" / "navwm"
    assert sum(f.stat().st_size for f in (folder / "critic").iterdir()) < 2 * 2**20  # the critic ships small
    p = Predictor.from_pretrained(folder)
    assert p.critic is not None and p.foresight_weights is not None
    assert p.foresight_weights.chosen_on["split"] == "val" and p.foresight_weights.chosen_on["carve"]["source_split"] == "train"
    s, m = p.cfg.frames.image_size, p.cfg.frames.context
    frames = np.random.default_rng(0).integers(0, 255, (m + 2, s, s, 3), dtype=np.uint8)
    r = P.plan(p, frames[:m], frames[m], frames[m + 1], config=P.PlannerConfig(scorer="foresight"))
    k = p.cfg.trajectory.num_anchors
    assert r.scores.shape == (k,) and np.isfinite(r.scores).all() and r.scorer == "foresight"
    with pytest.raises(P.PlannerError, match="goal image of size 32x32"):
        P.plan(p, frames[:m], frames[m], np.zeros((32, 32, 3), np.uint8), config=P.PlannerConfig(scorer="foresight"))


def test_weight_grid_search_on_saved_terms():
    from navwm.eval.choose_weights import grid_search

    # Two candidates per sample, the prior prefers 0. Where the critic puts the goal near (d0 = 3) the
    # true path is candidate 1 and progress points at it; where it is far (d0 = 50) the prior is right
    # (candidate 0) and progress is noise. Only a trust radius below 50 gets both halves right.
    rng = np.random.default_rng(0)
    s = 40
    gt = np.zeros((s, N, 3))
    near = np.arange(s) % 2 == 0
    off = np.full((s, N, 3), 2.0)
    wp = np.where(near[:, None, None, None], np.stack([off, gt], 1), np.stack([gt, off], 1))  # (S, 2, N, 3)
    progress = np.where(near[:, None], [[0.0, 5.0]], rng.normal(0, 5, (s, 2)))
    terms = {"progress": progress, "safety": np.zeros((s, 2)), "intent": np.log(np.tile([[0.7, 0.3]], (s, 1))), "d0": np.where(near, 3.0, 50.0)}
    res = grid_search(terms, wp, gt, np.exp(terms["intent"]))
    b = res["best"]
    assert b["progress"] > 0 and b["trust_steps"] < 50 and b["ate"] == 0.0 < res["intent_only"]["ate"]
    assert res["intent_only"]["leaves_top1"] == 0.0


def test_goal_scorer_steers_towards_the_estimated_goal_within_reach():
    """The goal head's scorer (issue 14): the candidate ending nearest the estimated goal wins; a goal
    beyond the horizon pulls towards its direction; a checkpoint without a goal head cannot run it."""
    wp = np.zeros((3, 4, 3))
    wp[0, -1, :2] = (4.0, 0.0)
    wp[1, -1, :2] = (3.0, 2.0)
    wp[2, -1, :2] = (3.0, -2.0)
    s = S.score("goal", S.ScoreInputs(waypoints=wp, goal_estimate=np.array([3.0, 2.2, 0.0, 5.0])))
    assert int(np.argmax(s)) == 1
    far = S.score("goal", S.ScoreInputs(waypoints=wp, goal_estimate=np.array([40.0, -30.0, 0.0, 50.0])))
    assert int(np.argmax(far)) == 2
    with pytest.raises(S.ScorerError, match="goal_estimate"):
        S.score("goal", S.ScoreInputs(waypoints=wp))
    assert S.missing_needs("goal", world_model=True, intent=True, critic=True, reasoning=True) == ["goal estimate"]
    assert S.missing_needs("goal", world_model=False, intent=False, critic=False, reasoning=False, goal_head=True) == []


def test_goal_term_by_closest_approach_prefers_driving_through_the_goal():
    """goal_measure "path": a goal within reach is measured from each candidate's polyline (start, then
    its waypoints), so the straight candidate through the goal beats one ending beside it; beyond reach,
    and with "end", the last waypoints decide as before."""
    n = 4
    straight = np.stack([np.linspace(1, 4, n), np.zeros(n), np.zeros(n)], 1)  # (N, 3) through (2, 0), ends at (4, 0)
    veer = np.stack([np.linspace(0.5, 2, n), np.linspace(0.3, 1.2, n), np.zeros(n)], 1)  # ends at (2, 1.2)
    wp = np.stack([straight, veer])  # (2, N, 3)
    goal = np.array([2.0, 0.0, 0.0, 8.0])
    end = S.score("goal", S.ScoreInputs(waypoints=wp, goal_estimate=goal))
    path = S.score("goal", S.ScoreInputs(waypoints=wp, goal_estimate=goal, goal_measure="path"))
    assert int(np.argmax(end)) == 1 and int(np.argmax(path)) == 0 and path[0] == pytest.approx(-S.PATH_END_WEIGHT * 2.0)
    behind = np.array([-1.0, 0.0, 0.0, 4.0])  # nearest both paths at their start: the ends break the tie
    tie = S.score("goal", S.ScoreInputs(waypoints=wp, goal_estimate=behind, goal_measure="path"))
    assert int(np.argmax(tie)) == int(np.argmax(S.score("goal", S.ScoreInputs(waypoints=wp, goal_estimate=behind)))) == 1
    # the veer runs along y = 0.6 x: its closest approach to (2, 0) is the distance to that line
    np.testing.assert_allclose(S.closest_approach(wp[..., :2], np.array([2.0, 0.0])), [0.0, 1.2 / np.sqrt(1.36)], atol=1e-9)
    assert S.closest_approach(np.array([[[2.0, 0.0]]]), np.array([1.0, 1.0]))[0] == pytest.approx(1.0)  # the segment from the start
    far = np.array([40.0, -1.0, 0.0, 50.0])  # beyond reach: the pulled-in target and the ends, whatever the measure
    np.testing.assert_array_equal(S.score("goal", S.ScoreInputs(waypoints=wp, goal_estimate=far, goal_measure="path")),
                                  S.score("goal", S.ScoreInputs(waypoints=wp, goal_estimate=far)))  # fmt: skip
    with pytest.raises(S.ScorerError, match="goal_measure"):
        S.score("goal", S.ScoreInputs(waypoints=wp, goal_estimate=goal, goal_measure="middle"))
    with pytest.raises(ValueError, match="goal_measure"):
        P.PlannerConfig(goal_measure="middle")


def test_foresight_goal_term_older_weight_files_and_its_grid(tmp_path):
    """The foresight score's goal term (issue 14): added with its weight; a weights file written before
    the term existed loads with goal 0; the grid search finds the goal weight where the goal scorer
    is what tells the true path."""
    import json

    wp = np.zeros((3, 4, 3))
    wp[:, -1, :2] = [(4.0, 0.0), (3.0, 2.0), (3.0, -2.0)]
    inp = dict(waypoints=wp, goal_estimate=np.array([3.0, 2.2, 0.0, 5.0]), probs=np.array([0.6, 0.3, 0.1]))
    w0 = S.ForesightWeights(progress=0.0, safety=0.0, intent=1.0, chosen_on={"split": "fixture"})
    assert int(np.argmax(S.score("foresight", S.ScoreInputs(weights=w0, **inp)))) == 0  # the prior alone
    wg = S.ForesightWeights(progress=0.0, safety=0.0, intent=1.0, goal=1.0, chosen_on={"split": "fixture"})
    np.testing.assert_allclose(S.score("foresight", S.ScoreInputs(weights=wg, **inp)), np.log(inp["probs"]) + S.score("goal", S.ScoreInputs(**inp)))
    with pytest.raises(S.ScorerError, match="goal_estimate"):
        S.score("foresight", S.ScoreInputs(weights=wg, waypoints=wp, probs=inp["probs"]))
    old = tmp_path / "old.json"
    wg.save(old)
    d = json.loads(old.read_text())
    del d["weights"]["goal"]
    old.write_text(json.dumps(d))
    assert S.ForesightWeights.load(old).goal == 0.0
    d["weights"]["speed"] = 1.0
    old.write_text(json.dumps(d))
    with pytest.raises(S.ScorerError, match="weights must name"):
        S.ForesightWeights.load(old)
    assert S.ForesightWeights.load(wg.save(tmp_path / "new.json")).goal == 1.0

    from navwm.eval.choose_weights import grid_search

    s = 30  # the prior prefers candidate 0; the goal term points at the true candidate 1
    gt = np.zeros((s, 4, 3))
    off = np.full((s, 4, 3), 2.0)
    wps = np.stack([off, gt], 1)  # (S, 2, N, 3)
    terms = {"progress": np.zeros((s, 2)), "safety": np.zeros((s, 2)), "intent": np.log(np.tile([[0.7, 0.3]], (s, 1))),
             "goal": np.tile([[-3.0, 0.0]], (s, 1))}  # fmt: skip
    res = grid_search(terms, wps, gt, np.exp(terms["intent"]))
    assert res["best"]["goal"] > 0 and res["best"]["ate"] == 0.0 < res["intent_only"]["ate"]


def test_frames_read_names_what_each_score_reads():
    """navwm.explore imagines only these before choosing (issue 15); for the foresight weights it
    follows score_foresight's own rule (progress counts within the trust radius)."""
    assert {n: S.frames_read(n) for n in ("latent", "latent_intent", "ssim", "psnr", "progress", "intent", "safety", "goal")} == {
        "latent": "last", "latent_intent": "last", "ssim": "last", "psnr": "last", "progress": "all",
        "intent": "none", "safety": "none", "goal": "none"}  # fmt: skip
    w = S.ForesightWeights(progress=1.0, safety=0.0, intent=1.0, trust_steps=10.0, chosen_on={"split": "x"})
    assert S.frames_read("foresight", w, 5.0) == "all" and S.frames_read("foresight", w, 15.0) == "none"
    assert S.frames_read("foresight", w, None) == "none"  # unknown distance: score_foresight leaves progress out too
    assert S.frames_read("foresight", S.ForesightWeights(progress=0.0, chosen_on={"split": "x"}), 1.0) == "none"
    assert S.frames_read("foresight", S.ForesightWeights(progress=1.0, chosen_on={"split": "x"}), None) == "all"  # no trust radius
    with pytest.raises(S.ScorerError, match="depends on its weights"):
        S.frames_read("foresight")
    # A foresight score beyond the trust radius reads no imagined latents at all.
    g, o = torch.randn(C, H, H, generator=torch.Generator().manual_seed(1)), torch.zeros(C, H, H)
    d0 = float(DistanceCritic().route_distance(o[None], g[None])[0])
    far = S.ForesightWeights(progress=1.0, safety=0.0, intent=1.0, trust_steps=0.5 * d0, chosen_on={"split": "x"})
    probs = np.array([0.5, 0.3, 0.2])
    s = S.score("foresight", S.ScoreInputs(latents=None, goal_latent=g, obs_latent=o, critic=DistanceCritic(), probs=probs, weights=far))
    np.testing.assert_allclose(s, np.log(probs))


def test_closed_loop_goal_sweep_choice_and_refusals():
    """navwm-choose-weights step 4: the goal weight with the most closed-loop successes wins, ties go
    to fewer contacts a step, then to the offline weight; test episodes and bad weight lists are refused."""
    from types import SimpleNamespace

    from navwm.eval import choose_weights as CW

    outcomes = {0.5: [(True, 4, 20), (False, 2, 30)], 1.0: [(True, 1, 20), (True, 9, 30)], 2.0: [(True, 0, 20), (True, 2, 30)]}
    asked = []

    def run(w):
        asked.append(w)
        return [{"success": s, "collisions": c, "steps": n} for s, c, n in outcomes[w]]

    res = CW.closed_loop_sweep(run, (0.5, 1.0, 2.0), offline_goal=0.5)
    assert asked == [0.5, 1.0, 2.0] and res["chosen"] == 2.0  # 2/2 each for 1.0 and 2.0: fewer contacts wins
    assert [r["successes"] for r in res["compared"]] == [1, 2, 2] and res["compared"][2]["contacts_per_step"] == 2 / 50
    outcomes[4.0] = outcomes[2.0]
    assert CW.closed_loop_sweep(run, (4.0, 2.0), offline_goal=1.0)["chosen"] == 2.0  # a full tie: nearest the offline weight
    assert CW.parse_goal_weights("0.5, 1,2") == (0.5, 1.0, 2.0)
    for bad in ("", "1,x", "1,-1", "1,1", "nan"):
        with pytest.raises(ValueError, match="--closed-loop-goal"):
            CW.parse_goal_weights(bad)
    carve = SimpleNamespace(val={"navwm_office": ["office_a", "office_b"]})
    ep = lambda i, ds, t: SimpleNamespace(id=i, dataset=ds, traj=t)  # noqa: E731
    CW.check_validation_episodes([ep("v0", "navwm_office", "office_a"), ep("v1", "navwm_office", "office_b")], carve)
    with pytest.raises(ValueError, match=r"1 of 2 episodes .*\(e.g. t0\)"):
        CW.check_validation_episodes([ep("v0", "navwm_office", "office_a"), ep("t0", "navwm_office", "office_test")], carve)
    with pytest.raises(ValueError, match="e.g. u0"):
        CW.check_validation_episodes([ep("u0", "navwm_forest", "office_a")], carve)


def test_goal_trust_steps_gates_the_goal_term_by_the_critics_distance(tmp_path):
    """ForesightWeights.goal_trust_steps: the goal term counts only while the critic's D(z_obs, g) is at
    most that many steps; the file keeps it (and a file without it loads as inf, as before)."""
    g, o = torch.randn(C, H, H, generator=torch.Generator().manual_seed(1)), torch.zeros(C, H, H)
    probs = np.array([0.6, 0.25, 0.15])
    wp = np.array([[[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], [[1.0, 0.5, 0.0], [1.8, 1.0, 0.0]], [[1.0, -0.5, 0.0], [1.8, -1.0, 0.0]]])
    d0 = float(DistanceCritic().route_distance(o[None], g[None])[0])
    base = dict(goal_latent=g, obs_latent=o, critic=DistanceCritic(), probs=probs, waypoints=wp, goal_estimate=np.array([2.0, 1.0, 0.0, 5.0]))
    goal_part = 2.0 * S.score_goal(S.ScoreInputs(**base))
    for trust, counts in ((2.0 * d0, True), (0.5 * d0, False), (math.inf, True)):
        w = S.ForesightWeights(progress=0.0, safety=0.0, intent=1.0, goal=2.0, goal_trust_steps=trust, chosen_on={"split": "x"})
        s = S.score("foresight", S.ScoreInputs(**base, weights=w))
        np.testing.assert_allclose(s, np.log(probs) + (goal_part if counts else 0.0), rtol=1e-12)
    w = S.ForesightWeights(goal=1.0, goal_trust_steps=40.0, chosen_on={"split": "val"})
    assert S.ForesightWeights.load(w.save(tmp_path / "w.json")) == w
    plain = S.ForesightWeights(goal=1.0, chosen_on={"split": "val"})
    assert "goal_trust_steps" not in json.loads(plain.save(tmp_path / "p.json").read_text())
    assert math.isinf(S.ForesightWeights.load(tmp_path / "p.json").goal_trust_steps)
    for bad in (0.0, -3.0, True):
        with pytest.raises(S.ScorerError, match="goal_trust_steps"):
            S.ForesightWeights(goal=1.0, goal_trust_steps=bad, chosen_on={"split": "x"})
