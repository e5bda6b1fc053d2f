"""The committed checkpoint loads strictly and predicts (what the app and evaluation rely on)."""

import json
from pathlib import Path

import numpy as np

from navwm.inference import Predictor

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "navwm"


def test_shipped_checkpoint_loads_and_plans():
    p = Predictor.from_pretrained(SHIPPED)
    cfg = p.cfg
    s, m = cfg.frames.image_size, cfg.frames.context
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (m + 2, s, s, 3), dtype=np.uint8)
    pred = p.predict(frames[:m], frames[m], frames[m + 1], steps=1)
    k, n = cfg.trajectory.num_anchors, cfg.frames.horizon
    assert pred.waypoints.shape == (k, n, 3) and pred.frames.shape == (k, n, s, s, 3)
    assert np.isclose(pred.probs.sum(), 1.0, atol=1e-5) and np.isfinite(pred.waypoints).all()
    assert pred.depth.shape[:2] == (k, n) and (pred.depth > 0).all()


# Every shipped folder: what it must contain, and what its config says it is.
EXPECTED = {
    "navwm": {"head": "anchor", "reasoning": True, "world_model": True},
    "navwm_no_reasoning": {"head": "anchor", "reasoning": False, "world_model": True},
    "vint": {"head": "regression", "reasoning": False, "world_model": False},
    "nomad": {"head": "diffusion", "reasoning": False, "world_model": False},
    "gmm_head": {"head": "gmm", "reasoning": True, "world_model": False},
    "diffusion_head": {"head": "diffusion", "reasoning": True, "world_model": False},
}


def test_every_shipped_checkpoint_is_what_its_name_says_and_small():
    root = SHIPPED.parent
    names = sorted(p.name for p in root.iterdir() if p.is_dir())
    assert names == sorted(EXPECTED), f"checkpoints/ holds {names}, the report ships {sorted(EXPECTED)}"
    for name in names:
        folder = root / name
        size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
        assert size < 30 * 2**20, f"{folder}: {size / 2**20:.1f} MiB (aim: under 30)"
        p = Predictor.from_pretrained(folder)
        info = json.loads((folder / "normalization.json").read_text())
        assert info.get("git_commit") and info.get("final_losses"), f"{folder}: no training record"
        want = EXPECTED[name]
        m = p.model
        assert p.cfg.trajectory.head == want["head"], name
        assert (m.reasoning is not None) == want["reasoning"], name
        assert (m.world_model is not None) == want["world_model"], name
        s, c = p.cfg.frames.image_size, p.cfg.frames.context
        frames = np.random.default_rng(1).integers(0, 255, (c + 2, s, s, 3), dtype=np.uint8)
        pred = p.predict(frames[:c], frames[c], frames[c + 1], steps=1, imagine=False, reason=False)
        assert np.isfinite(pred.waypoints).all() and pred.waypoints.shape[1:] == (p.cfg.frames.horizon, 3), name


def test_shipped_navwm_imagines_through_its_geometric_prior():
    """Issue 13: the shipped world model warps the current frame by world reasoning's depth."""
    p = Predictor.from_pretrained(SHIPPED)
    cfg = p.cfg
    assert p.model.has_prior and cfg.reasoning.current_frame and cfg.world_model.prior == "pixel"
    s, m = cfg.frames.image_size, cfg.frames.context
    frames = np.random.default_rng(2).integers(0, 255, (m + 2, s, s, 3), dtype=np.uint8)
    pred = p.predict(frames[:m], frames[m], frames[m + 1])
    k, n = cfg.trajectory.num_anchors, cfg.frames.horizon
    assert pred.prior_frames.shape == (k, n, s, s, 3) and pred.prior_visible.shape == (k, n, s, s)
    assert pred.prior_visible.dtype == bool and pred.generated.shape == pred.frames.shape
    # The shown frames pass the frame refiner (nineteenth stop): the latents are as without it.
    assert p.frame_refiner is not None and p.frame_refiner.config.mode == "residual_smooth"
    ref = p.frame_refiner
    p.attach_frame_refiner(None)
    plain = p.predict(frames[:m], frames[m], frames[m + 1])
    p.attach_frame_refiner(ref)
    assert np.array_equal(plain.latents.numpy(), pred.latents.numpy()) and not np.array_equal(plain.frames, pred.frames)


def test_shipped_navwm_goal_verifier_is_opt_in():
    """Twentieth stop: checkpoints/navwm/goal_verifier/ loads with the folder, and the goal estimate uses it
    only when asked (PlannerConfig.verify_goal / navwm-eval --goal-verifier)."""
    p = Predictor.from_pretrained(SHIPPED)
    assert p.goal_verifier is not None and p.goal_verifier.config.image_size == p.cfg.frames.image_size
    s, m = p.cfg.frames.image_size, p.cfg.frames.context
    frames = np.random.default_rng(3).integers(0, 255, (m + 2, s, s, 3), dtype=np.uint8)
    enc = p.encode(frames[:m], frames[m], frames[m + 1])
    critic = p.critic_goal_estimate(enc.obs_latent, enc.goal_latent)
    np.testing.assert_array_equal(p.estimate_goal(enc, frames[m + 1]), critic)
    est = p.estimate_goal(enc, frames[m + 1], verify=True)
    assert est.shape == (4,) and np.isfinite(est).all() and est[3] == critic[3]
