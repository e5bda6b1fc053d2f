"""The committed checkpoint loads strictly and predicts (what the app and evaluation rely on)."""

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
