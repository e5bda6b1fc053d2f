"""Every metric of navwm.eval.metrics on a hand-computed case (DESIGN.md section 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navwm.eval import metrics as M


def close(a, b, tol=1e-9):
    torch.testing.assert_close(torch.as_tensor(np.asarray(a, np.float64)), torch.as_tensor(np.asarray(b, np.float64)), atol=tol, rtol=0)


GT = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0], [4.0, 0.0, 0.0]])  # (N, 3) straight ahead


def test_ate_rpe_of_a_known_offset():
    pred = GT.copy()
    pred[:, :2] += [0.3, 0.4]  # constant offset of length 0.5
    close(M.ate(pred, GT), 0.5)
    close(M.rpe(pred, GT), 0.0)  # relative motion is identical
    # One waypoint off by 1 unit in y: ATE = sqrt(1/4); RPE deltas (0,1), (0,-1), (0,0) -> sqrt(2/3).
    p2 = GT.copy()
    p2[1, 1] = 1.0
    close(M.ate(p2, GT), 0.5)
    close(M.rpe(p2, GT), math.sqrt(2.0 / 3.0))
    # Batched: per-sample values.
    close(M.ate(np.stack([pred, p2, GT]), np.stack([GT, GT, GT])), [0.5, 0.5, 0.0])


def test_aoe_of_a_known_rotation():
    th = np.radians(30.0)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    pred = GT.copy()
    pred[:, :2] = GT[:, :2] @ rot.T  # every waypoint rotated by 30 degrees about the robot
    close(M.aoe(pred, GT), np.full(4, 30.0), tol=1e-9)
    close(M.angle_deg([1.0, 0.0], [-1.0, 0.0]), 180.0)
    close(M.angle_deg([0.0, 0.0], [1.0, 0.0]), 0.0)  # a zero vector has no measurable orientation


def test_maoe_exclusion_rule():
    th = np.radians(45.0)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    short_gt = GT * 0.2  # last waypoint 0.8 spacing units
    far = GT.copy()
    pred_far = far.copy()
    pred_far[-1, :2] = far[-1, :2] @ rot.T  # only the last waypoint is 45 degrees off
    pred_short = short_gt.copy()
    pred_short[:, :2] = short_gt[:, :2] @ rot.T @ rot.T  # 90 degrees off, but too short to count
    gt = np.stack([far, short_gt])
    pred = np.stack([pred_far, pred_short])
    # spacing 0.5 m: the far sample ends 2 m away (kept), the short one 0.4 m away (left out).
    close(M.maoe(pred, gt, 0.5), 45.0)
    assert M.maoe_mask(gt, 0.5).tolist() == [True, False]
    # In metres (spacing 1.0) the short sample still ends 0.8 m away: left out; spacing 2.0 keeps it.
    close(M.maoe(pred, gt, 1.0), 45.0)
    close(M.maoe(pred, gt, 2.0), (45.0 + 90.0) / 2)
    # Per-sample spacing, and nothing kept -> NaN.
    close(M.maoe(pred, gt, np.array([0.5, 2.0])), (45.0 + 90.0) / 2)
    assert math.isnan(M.maoe(pred[1:], gt[1:], 0.1))
    with pytest.raises(ValueError, match="spacing_m"):
        M.maoe(pred, gt, 0.0)


def test_apd():
    cands = np.stack([GT, GT, GT])  # (K, N, 3) identical
    close(M.apd(cands), 0.0)
    c2 = np.stack([GT, GT + [0.0, 1.0, 0.0], GT + [0.0, -1.0, 0.0]])  # pairwise distances 1, 1, 2
    close(M.apd(c2), 4.0 / 3.0)
    close(M.apd(np.stack([cands, c2])), [0.0, 4.0 / 3.0])  # batched over samples
    close(M.apd(GT[None]), 0.0)  # one candidate: no pairs


def test_psnr_ssim():
    rng = np.random.default_rng(0)
    img = rng.random((2, 24, 24, 3))
    assert np.all(np.isinf(M.psnr(img, img)))
    close(M.ssim(img, img), [1.0, 1.0], tol=1e-12)
    # A constant error of 0.1 everywhere: MSE 0.01 -> 20 dB.
    a = np.full((16, 16, 3), 0.5)
    close(M.psnr(a, a + 0.1), 20.0, tol=1e-9)
    # uint8 frames are read as /255.
    u = (img[0] * 255).astype(np.uint8)
    close(M.psnr(u, u.astype(np.float64) / 255.0), np.inf)
    # Flat frames of different brightness: only the luminance term is left,
    # (2 m1 m2 + C1) / (m1^2 + m2^2 + C1).
    c1 = 0.01**2
    close(M.ssim(np.full((16, 16, 3), 0.2), np.full((16, 16, 3), 0.6)), (2 * 0.2 * 0.6 + c1) / (0.2**2 + 0.6**2 + c1), tol=1e-9)
    noisy = np.clip(img[0] + rng.normal(0, 0.2, img[0].shape), 0, 1)
    assert M.ssim(noisy, img[0]) < 0.9
    with pytest.raises(ValueError, match="at least 11x11"):
        M.ssim(np.zeros((8, 8, 3)), np.zeros((8, 8, 3)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        M.psnr(np.full((12, 12, 3), 2.0), np.zeros((12, 12, 3)))


def test_success():
    assert M.success([0.3, 0.3], [0.0, 0.0]).item()  # 0.42 m
    assert not M.success([0.5, 0.0], [0.0, 0.0]).item()  # exactly 0.5 m is not "within"
    assert M.success_rate([True, False, True, True]) == 0.75
    assert math.isnan(M.success_rate([]))


def test_perceptual_metrics_are_never_faked(tmp_path):
    assert M.load_perceptual_metric("lpips", None) is None
    assert M.load_perceptual_metric("dreamsim", None) is None
    with pytest.raises(ValueError, match="does not exist"):
        M.load_perceptual_metric("lpips", tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="one of"):
        M.load_perceptual_metric("fid", None)

    # A user-supplied TorchScript module is used as given (here an L1 distance).
    class L1(torch.nn.Module):
        def forward(self, x, y):
            return (x - y).abs().mean(dim=(1, 2, 3))

    path = tmp_path / "l1.pt"
    torch.jit.script(L1()).save(str(path))
    fn = M.load_perceptual_metric("lpips", path)
    a = np.zeros((2, 12, 12, 3))
    close(fn(a, a + 0.25), [0.5, 0.5], tol=1e-6)  # [0, 1] -> [-1, 1] doubles the distance


def test_gradient_energy_and_sharpness_ratio():
    from navwm.eval.metrics import gradient_energy, sharpness_ratio

    flat = np.full((2, 8, 8, 3), 0.5)
    assert np.allclose(gradient_energy(flat), 0.0)
    ramp = np.tile((np.arange(8) / 8.0)[None, :, None], (8, 1, 3))  # +1/8 per column, none per row
    assert np.isclose(gradient_energy(ramp), (1 / 8) ** 2)
    rng = np.random.default_rng(0)
    sharp = rng.random((4, 16, 16, 3))
    blurred = (sharp + np.roll(sharp, 1, -2) + np.roll(sharp, 1, -3) + np.roll(np.roll(sharp, 1, -2), 1, -3)) / 4
    assert sharpness_ratio(sharp, sharp) == 1.0
    assert sharpness_ratio(blurred, sharp) < 0.5
    assert np.isnan(sharpness_ratio(sharp, flat))


def test_wilson_interval_known_values():
    # Textbook values (0 of 10: upper bound z^2 / (n + z^2)), then scipy's independent implementation.
    from scipy.stats import binomtest

    for (x, n), (lo, hi) in {(5, 10): (0.2366, 0.7634), (0, 10): (0.0, 0.2775), (10, 10): (0.7225, 1.0)}.items():
        got = M.wilson_interval(x, n)
        torch.testing.assert_close(torch.tensor(got, dtype=torch.float64), torch.tensor((lo, hi), dtype=torch.float64), atol=1e-4, rtol=0)
    for x, n in ((8, 40), (24, 40), (1, 3), (39, 40), (17, 73)):
        ref = binomtest(x, n).proportion_ci(confidence_level=0.95, method="wilson")
        torch.testing.assert_close(torch.tensor(M.wilson_interval(x, n), dtype=torch.float64),
                                   torch.tensor((ref.low, ref.high), dtype=torch.float64), atol=1e-9, rtol=0)  # fmt: skip
    assert all(np.isnan(M.wilson_interval(0, 0)))
    # It narrows with more episodes at the same SR, and always contains the SR.
    w = [np.subtract(*M.wilson_interval(n // 2, n)[::-1]) for n in (10, 40, 160)]
    assert w[0] > w[1] > w[2]
    with pytest.raises(ValueError, match="successes"):
        M.wilson_interval(5, 4)
