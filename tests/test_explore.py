"""navwm.explore (issue 16 item 5, issue 15): the explorer's staged decision agrees with the
planner it stages (navwm.eval.planner.plan decodes every frame before choosing: the oracle), hands
the chosen candidate over before the others are decoded, and encodes each frame once."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from app.testing import make_tiny_checkpoint
from navwm.eval import planner as planning
from navwm.explore import Settings, decide, encode_decision
from navwm.inference import Predictor


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    return Predictor.from_pretrained(make_tiny_checkpoint(tmp_path_factory.mktemp("explore") / "ckpt"))


def images(p: Predictor, seed: int = 0):
    rng = np.random.default_rng(seed)
    s = p.cfg.frames.image_size
    ctx = rng.integers(0, 256, (p.cfg.frames.context, s, s, 3), dtype=np.uint8)
    obs = rng.integers(0, 256, (s, s, 3), dtype=np.uint8)
    goal = rng.integers(0, 256, (s, s, 3), dtype=np.uint8)
    return ctx, obs, goal


def test_batched_encode_matches_the_predictors(predictor):
    ctx, obs, goal = images(predictor)
    enc, g = encode_decision(predictor, ctx, obs, goal)
    ref = predictor.encode(ctx, obs, goal)
    for name in ("world", "pooled", "context", "obs_latent"):
        torch.testing.assert_close(getattr(enc, name), getattr(ref, name), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(g, predictor.encode_images(goal)[0], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("scorer", ["latent", "latent_intent", "ssim", "intent"])
def test_staged_foresight_agrees_with_the_planner(predictor, scorer):
    ctx, obs, goal = images(predictor, 1)
    st = Settings(policy="foresight", scorer=scorer, top_k=6, steps=2, seed=3)
    seen = []

    def on_chosen(d):  # the chosen candidate is decoded, the others not yet
        seen.append((d.chosen, d.ready.copy(), d.frames[d.chosen].copy()))

    d = decide(predictor, ctx, obs, goal, st, on_chosen=on_chosen)
    enc = predictor.encode(ctx, obs, goal)
    ref = planning.plan(predictor, ctx, obs, goal, None, planning.PlannerConfig(scorer=scorer, top_k=6, steps=2, seed=3), encoded=enc)
    assert d.chosen == ref.index and d.planner == "foresight"
    np.testing.assert_allclose(d.scores, ref.scores, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(d.candidates, ref.candidates, atol=1e-6)
    if ref.frames is not None:  # the intent scorer imagines nothing to choose; the explorer still imagines for display
        assert np.abs(d.frames.astype(int) - ref.frames.astype(int)).max() <= 1  # uint8 rounding of equal floats
    (chosen, ready, first), = seen
    assert chosen == d.chosen and ready.sum() == 1 and ready[chosen]
    np.testing.assert_array_equal(first, d.frames[chosen])
    assert d.ready.all() and d.depth is not None and d.depth.shape[:2] == d.candidates.shape[:2]
    assert {"encode", "propose", "imagine", "decode_chosen", "decode_rest"} <= set(d.timings_ms)


def test_goal_free_and_policies(predictor):
    ctx, obs, goal = images(predictor, 2)
    d = decide(predictor, ctx, obs, None, Settings(steps=1))
    assert d.planner == "none" and d.chosen is None and d.ready.all() and "no goal image" in d.explanation
    for policy in ("intent", "sample"):
        d = decide(predictor, ctx, obs, goal, Settings(policy=policy, steps=1))
        assert d.planner == policy and d.chosen is not None and d.frames is not None and d.ready.all()
    d = decide(predictor, ctx, obs, goal, Settings(policy="cem", scorer="latent", steps=1))
    assert d.planner == "cem" and d.frames.shape[1] == 1


def test_settings_are_validated():
    with pytest.raises(ValueError, match="policy"):
        Settings(policy="teleport")
    with pytest.raises(ValueError, match="top_k"):
        Settings(top_k=0)


def _same(a, b) -> None:
    """Two decisions are the same, bit for bit (choice, scores, candidates, frames, reasoning, prior)."""
    assert (a.planner, a.chosen, a.explanation) == (b.planner, b.chosen, b.explanation)
    for name in ("candidates", "probs", "scores", "frames", "ready", "depth", "semantic", "prior_frames", "prior_visible", "unrefined_frames"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.mark.parametrize("policy,goal_free", [("foresight", False), ("intent", False), ("foresight", True)])
def test_handed_in_encoding_and_late_reasoning_change_nothing(predictor, policy, goal_free):
    """The explorer's fast path (issue 15: the observation encoded once when selected, reasoning after
    the chosen candidate is out) gives the very decision of the plain call; on_chosen then sees the
    chosen frames without depth / semantics, which arrive with the others."""
    ctx, obs, goal = images(predictor, 4)
    goal = None if goal_free else goal
    st = Settings(policy=policy, scorer="latent_intent", top_k=5, steps=2, seed=7)
    ref = decide(predictor, ctx, obs, goal, st)
    seen = []
    enc = encode_decision(predictor, ctx, obs, goal)
    fast = decide(predictor, ctx, obs, goal, st, encoded=enc, late_reasoning=True, on_chosen=lambda d: seen.append(d.depth))
    _same(fast, ref)
    assert seen == [None] and fast.depth is not None and "reason" in fast.timings_ms
    again = decide(predictor, ctx, obs, goal, st, encoded=enc)  # the handed-in state is not changed by a decision
    _same(again, ref)


def test_handed_in_encoding_must_match_the_goal(predictor):
    ctx, obs, goal = images(predictor, 5)
    with pytest.raises(ValueError, match="encode_decision of the same images"):
        decide(predictor, ctx, obs, goal, Settings(steps=1), encoded=encode_decision(predictor, ctx, obs, None))


def test_late_reasoning_is_kept_when_the_scorer_reads_it(predictor):
    """A scorer that reads depth / semantics gets them before choosing, late_reasoning or not."""
    from navwm.eval import scorers as scoring

    name = next((n for n in scoring.SCORERS if scoring.get(n).needs_reasoning and not scoring.missing_needs(
        n, world_model=predictor.has_world_model, intent=True, critic=predictor.critic is not None,
        reasoning=predictor.has_reasoning) and n != "foresight"), None)  # fmt: skip
    assert name is not None, "the tiny checkpoint has world reasoning: its safety scorer must run"
    ctx, obs, goal = images(predictor, 6)
    seen = []
    d = decide(predictor, ctx, obs, goal, Settings(scorer=name, steps=1), late_reasoning=True, on_chosen=lambda d: seen.append(d.depth))
    assert seen[0] is not None and d.planner == "foresight"


def _counting(predictor, monkeypatch):
    """Record the number of frames of each imagine_latents call."""
    calls = []
    real = predictor.imagine_latents

    def counted(enc, waypoints, *a, **kw):
        calls.append(int(np.prod(waypoints.shape[:3])))
        return real(enc, waypoints, *a, **kw)

    monkeypatch.setattr(predictor, "imagine_latents", counted)
    return calls


@pytest.mark.parametrize("scorer,before", [("latent_intent", "last"), ("intent", "none"), ("safety", "none")])
def test_only_what_the_scorer_reads_is_imagined_before_the_choice(predictor, monkeypatch, scorer, before):
    """Issue 15: the frames a scorer reads are imagined before the choice, the chosen candidate's
    other frames next, the rest after on_chosen; the frames are those of one batch of all K x N."""
    ctx, obs, goal = images(predictor, 8)
    st = Settings(policy="foresight", scorer=scorer, top_k=None, steps=1, seed=5)
    ref = decide(predictor, ctx, obs, goal, st)
    calls = _counting(predictor, monkeypatch)
    at_choice = []
    d = decide(predictor, ctx, obs, goal, st, on_chosen=lambda d: at_choice.append(list(calls)))
    k, n = d.candidates.shape[:2]
    # "last": each candidate's last frame and the most probable one's others in one batch (then the
    # chosen candidate's others, unless it is the most probable one); "none": the chosen one's N.
    top = int(np.argmax(d.probs))
    first = {"last": [k + n - 1] + ([] if d.chosen == top else [n - 1]), "none": [n]}[before]
    rest = (k - 1) * n if before == "none" else (k - 1) * (n - 1) - (0 if d.chosen == top else n - 1)
    assert at_choice == [first] and calls == first + [rest]
    _same(d, ref)  # what was imagined first changes no frame
    # One batch of all K x N frames from the decision's seed: the frames of the staged decision.
    enc = predictor.encode(ctx, obs, goal)
    gen = torch.Generator().manual_seed(5)
    lat, prior = predictor.imagine_latents(enc, torch.as_tensor(d.candidates, dtype=torch.float32)[None], d.spacing, 1, gen)
    shown = predictor.render_imagined(lat[0].flatten(0, 1), prior)[0].reshape(d.frames.shape)
    assert np.abs(shown.astype(int) - d.frames.astype(int)).max() <= 1  # uint8 rounding of equal floats


def test_the_shipped_foresight_weights_imagine_only_within_the_critics_trust(monkeypatch):
    """The shipped weights count goal progress only while the critic puts the goal within their trust
    radius: beyond it nothing is imagined before the choice, within it every frame; the staged choice
    equals the planner's (navwm.eval.planner.plan imagines everything) either way."""
    from pathlib import Path

    from navwm.eval import scorers as scoring

    p = Predictor.from_pretrained(Path(__file__).resolve().parents[1] / "checkpoints" / "navwm")
    w = p.foresight_weights
    assert w.progress > 0 and np.isfinite(w.trust_steps)
    ctx, obs, goal = images(p, 9)
    st = Settings(policy="foresight", scorer="foresight", steps=1, seed=2)
    enc = p.encode(ctx, obs, goal)
    d0 = scoring.current_distance(p.critic, enc.obs_latent[0], enc.goal_latent[0])
    for trust in (0.5 * d0, 2.0 * d0):
        monkeypatch.setattr(p, "foresight_weights", scoring.ForesightWeights(**{**w.__dict__, "trust_steps": trust}))
        calls = _counting(p, monkeypatch)
        at_choice = []
        d = decide(p, ctx, obs, goal, st, on_chosen=lambda d: at_choice.append(list(calls)))
        k, n = d.candidates.shape[:2]
        assert at_choice == ([[n]] if trust < d0 else [[k * n]])
        ref = planning.plan(p, ctx, obs, goal, None, planning.PlannerConfig(scorer="foresight", steps=1, seed=2), encoded=enc)
        assert d.chosen == ref.index
        np.testing.assert_allclose(d.scores, ref.scores, rtol=1e-4, atol=1e-4)
        # The closed loop's planner (imagine "scored") imagines as little and picks the same.
        lazy = planning.plan(p, ctx, obs, goal, None, planning.PlannerConfig(scorer="foresight", steps=1, seed=2, imagine="scored"), encoded=enc)
        assert lazy.index == ref.index and lazy.cost.cdit_frames == (0 if trust < d0 else k * n)
        np.testing.assert_allclose(lazy.scores, ref.scores, rtol=1e-4, atol=1e-4)
        monkeypatch.undo()


def test_imagine_refuses_noise_of_the_wrong_shape(predictor):
    ctx, obs, goal = images(predictor, 10)
    enc = predictor.encode(ctx, obs, goal)
    wp = torch.zeros(1, 1, 3, 3)
    with pytest.raises(ValueError, match=r"noise must be \(3, "):
        predictor.imagine_latents(enc, wp, 0.25, noise=predictor.imagine_noise(2))


def test_the_explanation_says_where_the_goal_is_read_and_whether_the_critic_recognises_it(monkeypatch):
    """With a scorer that steers by the goal estimate (the shipped foresight weights' goal term), the
    explanation ends with the reading (range, bearing) and the critic's p_far, recognised or not; a
    scorer that does not read the estimate says nothing of it."""
    from pathlib import Path

    p = Predictor.from_pretrained(Path(__file__).resolve().parents[1] / "checkpoints" / "navwm")
    assert p.foresight_weights.goal > 0 and p.critic is not None
    ctx, obs, goal = images(p, 4)
    d = decide(p, ctx, obs, goal, Settings(policy="foresight", scorer="foresight", steps=1, seed=0))
    enc = p.encode(ctx, obs, goal)
    p_far = p.critic_far_probability(enc.obs_latent, enc.goal_latent)
    assert f"goal read {np.hypot(*d_estimate(p, enc)[:2]) * p.cfg.frames.spacing:.2f} m away" in d.explanation
    assert f"(p_far {p_far:.2f})" in d.explanation
    assert ("recognises the goal" in d.explanation) == (p_far <= planning.RECOGNISED_P_FAR)
    plain = decide(p, ctx, obs, goal, Settings(policy="foresight", scorer="latent", steps=1, seed=0))
    assert "goal read" not in plain.explanation
    assert planning.goal_reading_note(np.array([3.0, 0.0, 0.0, 5.0]), 0.5, 0.6).endswith("out of view, and the reading a guess")
    assert planning.goal_reading_note(np.array([0.0, 2.0, 0.0, 5.0]), 0.5, None) == "goal read 1.00 m away at bearing +90 deg"


def d_estimate(p: Predictor, enc) -> np.ndarray:
    return p.critic_goal_estimate(enc.obs_latent, enc.goal_latent)
