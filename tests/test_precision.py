"""The precision switch (issue 15): float32 and bfloat16 autocast both run and agree within stated
tolerances, for inference (`Predictor(precision=...)`) and training (`navwm-train --precision`)."""

import numpy as np
import pytest
import torch

from navwm.inference import Predictor, forget_casts, kept_casts
from navwm.model.config import preset
from navwm.model.navwm import NavWM
from navwm.train.cli import train_main


@pytest.fixture(scope="module")
def predictors():
    torch.manual_seed(0)
    model = NavWM(preset("tiny")).eval()
    f32 = Predictor(model, precision="float32")
    bf16 = Predictor(NavWM(model.config).eval(), precision="bfloat16")
    bf16.model.load_state_dict(model.state_dict())
    return f32, bf16


def _frames(cfg, seed=0):
    rng = np.random.default_rng(seed)
    s, m = cfg.frames.image_size, cfg.frames.context
    ctx = rng.integers(0, 255, (m, s, s, 3), dtype=np.uint8)
    # smooth images: random pixels make every network's output hinge on rounding
    ctx = np.stack([np.clip(128 + 60 * np.sin(np.arange(s) / 3.0 + i)[None, :, None] + np.zeros((s, 1, 3)), 0, 255).astype(np.uint8)
                    for i in range(m)])
    return ctx, ctx[-1], ctx[0]


def test_predictor_precisions_agree(predictors):
    f32, bf16 = predictors
    ctx, obs, goal = _frames(f32.cfg)
    a = f32.predict(ctx, obs, goal)
    b = bf16.predict(ctx, obs, goal)
    for p in (a, b):  # every output is float32 / uint8, whatever ran inside
        assert p.waypoints.dtype == np.float32 and p.probs.dtype == np.float32 and p.depth.dtype == np.float32
        assert p.latents.dtype == torch.float32 and p.frames.dtype == np.uint8
    # bfloat16 keeps 8 mantissa bits: relative differences of ~1e-2 through a few layers
    np.testing.assert_allclose(b.probs, a.probs, atol=0.03)
    np.testing.assert_allclose(b.waypoints, a.waypoints, atol=0.1 * (1 + np.abs(a.waypoints).max()))
    torch.testing.assert_close(b.latents, a.latents, atol=0.15, rtol=0.05)
    assert np.abs(b.frames.astype(int) - a.frames.astype(int)).mean() < 4.0  # of 255
    assert not np.array_equal(b.waypoints, a.waypoints)  # the switch really switched (the zero-initialised CDiT outputs 0 either way)


def test_kept_casts_give_the_same_bfloat16_outputs_bit_for_bit(predictors):
    """kept_casts (the app's model worker): autocast's weight copies reused from call to call give
    exactly what casting at every call gives, teleop across a re-anchoring and a full prediction."""
    _, bf16 = predictors
    torch.manual_seed(1)
    model = NavWM(bf16.model.config).eval()
    with torch.no_grad():
        for w in model.parameters():
            w.add_(0.05 * torch.randn_like(w))  # no zero-initialised layer: every output depends on every network
    p = Predictor(model, precision="bfloat16")
    ctx, obs, goal = _frames(p.cfg)

    def drive():
        s = p.teleop(ctx, obs, steps=2)
        return np.stack([s.imagine((1.0, 0.0, 0.1 * i), seed=i) for i in range(p.cfg.frames.horizon + 2)])

    plain, pred = drive(), p.predict(ctx, obs, goal, steps=2)
    assert plain.std() > 1.0  # the frames are not flat
    with kept_casts():
        for _ in range(2):  # the first fills the copies, the second reads them
            np.testing.assert_array_equal(drive(), plain)
            kept = p.predict(ctx, obs, goal, steps=2)
            for name in ("waypoints", "probs", "frames", "depth", "semantic"):
                np.testing.assert_array_equal(getattr(kept, name), getattr(pred, name), err_msg=name)
            torch.testing.assert_close(kept.latents, pred.latents, atol=0, rtol=0)


def test_kept_casts_hold_the_copies_until_forgotten():
    """The copies really are reused: a weight changed in place inside the block is read stale until
    forget_casts (and at once without kept_casts)."""
    torch.manual_seed(0)
    lin, x = torch.nn.Linear(8, 8), torch.randn(2, 8)

    def run():
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            return lin(x).float()

    def double():
        with torch.no_grad():
            lin.weight.mul_(2.0)

    a = run()
    double()
    assert not torch.equal(run(), a)  # without kept_casts every region casts again
    with kept_casts():
        b = run()
        double()
        assert torch.equal(run(), b)  # the copy made by the first region
        forget_casts()
        assert not torch.equal(run(), b)


def test_bad_precision_named():
    with pytest.raises(ValueError, match="precision='float16'"):
        Predictor(NavWM(preset("tiny")), precision="float16")


def _losses(run):
    import csv

    with open(run / "stage1" / "metrics_stage1.csv") as f:
        return [float(r["total"]) for r in csv.DictReader(f)]


def test_train_precisions_follow_the_same_loss_curve(tmp_path):
    common = ["--preset", "tiny", "--data", "synthetic:24", "--steps", "6", "--batch", "4", "--log-every", "1", "--threads", "1"]
    assert train_main(common + ["--out", str(tmp_path / "f32")]) == 0
    assert train_main(common + ["--out", str(tmp_path / "bf16"), "--precision", "bfloat16"]) == 0
    a, b = np.array(_losses(tmp_path / "f32")), np.array(_losses(tmp_path / "bf16"))
    assert len(a) == len(b) == 6
    np.testing.assert_allclose(b, a, rtol=0.05, atol=0.05)
    assert not np.array_equal(a, b)


def test_default_precision_follows_the_cpu_flags_and_the_scripts_read_it(tmp_path):
    """bfloat16 only with bfloat16 matrix units; an unreadable cpuinfo means float32. The recipe
    scripts read the same choice from `python -m navwm.inference --default-precision`."""
    import subprocess
    import sys

    from navwm.inference import default_precision

    (tmp_path / "avx512").write_text("flags : fpu sse avx512f avx512_bf16\n")
    (tmp_path / "zen1").write_text("flags : fpu sse avx2 fma sha_ni\n")
    assert default_precision(tmp_path / "avx512") == "bfloat16"
    assert default_precision(tmp_path / "zen1") == "float32"
    assert default_precision(tmp_path / "missing") == "float32"
    out = subprocess.run([sys.executable, "-m", "navwm.inference", "--default-precision"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == default_precision()
    bad = subprocess.run([sys.executable, "-m", "navwm.inference", "--oops"], capture_output=True, text=True)
    assert bad.returncode != 0 and "usage" in bad.stderr
