"""Evaluation metrics of the paper's tables (section 4.1 "Evaluation Metrics"; DESIGN.md section 5).

Pure functions on numpy arrays. Every function states its formula, its units and its reduction.
Letters: S samples (any leading batch shape), K candidates, N waypoints per trajectory,
H x W x C frames (channel-last).

    ate, rpe          Table 1 / 2 / 3 / 4: translation errors, waypoint-spacing units (NWM uses evo
                      APE / RPE translation with delta = 1 frame, no alignment, no scale)
    aoe, maoe         Table 1 / 4: orientation errors in degrees (CityWalker)
    apd               Table 4: diversity of the K candidates
    psnr, ssim        Table 1 / 3: foresight quality on frames in [0, 1]
    success, success_rate
                      Table 2: an episode succeeds when it ends within 0.5 m of the goal position
    wilson_interval   Table 2: the 95 % Wilson score interval of an SR
    load_perceptual_metric
                      LPIPS / DreamSim: only from weights the user supplies; otherwise the metric is
                      reported as "n/a" (never a stand-in under those names)
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

SUCCESS_RADIUS_M = 0.5
MAOE_MIN_LAST_M = 1.0
NOT_AVAILABLE = "n/a"
PERCEPTUAL_METRICS = ("lpips", "dreamsim")


def _xy(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim < 2 or a.shape[-1] < 2:
        raise ValueError(f"{name} must be (..., N, 2) or (..., N, 3) waypoints, got shape {a.shape}")
    return a[..., :2]


def _pair(pred, gt) -> tuple[np.ndarray, np.ndarray]:
    p, g = _xy(pred, "pred"), _xy(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred {p.shape} and gt {g.shape} waypoint shapes differ")
    return p, g


# ---------------------------------------------------------------------------------------------
# Trajectory metrics


def ate(pred, gt) -> np.ndarray:
    """Absolute trajectory error per sample.

    ATE = sqrt(mean_k ||p̂_k - p_k||²) over the N waypoints (x, y only; no alignment, no scale).
    pred, gt (..., N, 2|3) in waypoint-spacing units -> (...,) in the same units. Average over
    samples with `np.mean` (the tables report the mean over samples).
    """
    p, g = _pair(pred, gt)
    return np.sqrt(((p - g) ** 2).sum(-1).mean(-1))


def rpe(pred, gt) -> np.ndarray:
    """Relative pose error (translation, delta = 1 waypoint) per sample.

    RPE = sqrt(mean_k ||(p̂_{k+1} - p̂_k) - (p_{k+1} - p_k)||²), k = 1..N-1 over the given
    waypoints (x, y). pred, gt (..., N, 2|3), N >= 2, spacing units -> (...,) spacing units.
    A constant offset between the two trajectories gives RPE = 0.
    """
    p, g = _pair(pred, gt)
    if p.shape[-2] < 2:
        raise ValueError(f"RPE needs at least 2 waypoints per trajectory, got {p.shape[-2]}")
    d = np.diff(p, axis=-2) - np.diff(g, axis=-2)  # (..., N-1, 2)
    return np.sqrt((d**2).sum(-1).mean(-1))


def angle_deg(a, b) -> np.ndarray:
    """Unsigned angle (degrees, in [0, 180]) between 2D vectors a, b (..., 2).

    atan2(|a x b|, a . b): a zero vector gives 0 (atan2(0, 0) = 0), i.e. no orientation error
    can be measured for it.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = (a * b).sum(-1)
    return np.degrees(np.arctan2(np.abs(cross), dot))


def aoe(pred, gt) -> np.ndarray:
    """Orientation error of every waypoint, degrees.

    AOE_k = angle between the predicted waypoint vector p̂_k and the true one p_k (both from the
    current robot position, x, y). pred, gt (..., N, 2|3) -> (..., N) degrees. The paper's AOE_k
    is the mean over samples of this (`aoe(...).mean(0)`); the single AOE of the tables is the
    mean over samples and waypoints (`aoe(...).mean()`).
    """
    p, g = _pair(pred, gt)
    return angle_deg(p, g)


def maoe_mask(gt, spacing_m, min_last_m: float = MAOE_MIN_LAST_M) -> np.ndarray:
    """(S,) bool: samples kept by MAOE, those whose last true waypoint is >= `min_last_m` metres away.

    gt (S, N, 2|3) in spacing units; spacing_m scalar or (S,) metres per spacing unit (pass
    spacing_m = 1.0 when gt is already in metres).
    """
    g = _xy(gt, "gt")
    sp = np.broadcast_to(np.asarray(spacing_m, np.float64), g.shape[:-2])
    if np.any(~np.isfinite(sp)) or np.any(sp <= 0):
        raise ValueError(f"spacing_m must be positive, got {spacing_m!r}")
    return np.linalg.norm(g[..., -1, :], axis=-1) * sp >= min_last_m


def maoe(pred, gt, spacing_m, min_last_m: float = MAOE_MIN_LAST_M) -> float:
    """Maximum average orientation error, degrees (CityWalker).

    MAOE = mean over kept samples of max_k AOE_k. Samples whose last true waypoint is shorter than
    `min_last_m` (1 m) are left out, because the direction of a nearly-zero displacement is noise.
    pred, gt (S, N, 2|3) spacing units; spacing_m scalar or (S,) metres per unit (1.0 for metres).
    Returns a float; NaN when no sample is kept.
    """
    keep = maoe_mask(gt, spacing_m, min_last_m)
    if not keep.any():
        return float("nan")
    return float(aoe(pred, gt).max(-1)[keep].mean())


def apd(candidates) -> np.ndarray:
    """Average pairwise distance of the K candidate trajectories of each sample (diversity).

    APD = mean over pairs i < j of d(i, j), with d(i, j) = mean_k ||w_ik - w_jk|| the mean
    per-waypoint Euclidean distance (x, y). candidates (..., K, N, 2|3), spacing units ->
    (...,) spacing units. K = 1 has no pairs and gives 0.
    """
    c = _xy(candidates, "candidates")
    if c.ndim < 3:
        raise ValueError(f"candidates must be (..., K, N, 2|3), got shape {np.shape(candidates)}")
    k = c.shape[-3]
    if k < 2:
        return np.zeros(c.shape[:-3])
    i, j = np.triu_indices(k, 1)
    d = np.linalg.norm(c[..., i, :, :] - c[..., j, :, :], axis=-1).mean(-1)  # (..., P)
    return d.mean(-1)


# ---------------------------------------------------------------------------------------------
# Image metrics


def as_unit_frames(x, name: str = "frames") -> np.ndarray:
    """uint8 [0, 255] or float [0, 1] frames (..., H, W, C) -> float64 in [0, 1]."""
    a = np.asarray(x)
    if a.ndim < 3:
        raise ValueError(f"{name} must be (..., H, W, C) channel-last, got shape {a.shape}")
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    a = a.astype(np.float64)
    if a.size and (a.min() < -1e-6 or a.max() > 1 + 1e-6):
        raise ValueError(f"{name}: float frames must lie in [0, 1], got [{a.min():.3g}, {a.max():.3g}]")
    return a


def psnr(pred, target) -> np.ndarray:
    """Peak signal-to-noise ratio per frame, dB.

    PSNR = 10 log10(1 / MSE), MSE over all pixels and channels of one frame, frames in [0, 1]
    (uint8 frames are divided by 255). pred, target (..., H, W, C) -> (...,) dB; +inf for
    identical frames. Average per-frame values over frames (`np.mean`).
    """
    p, t = as_unit_frames(pred, "pred"), as_unit_frames(target, "target")
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and target {t.shape} frame shapes differ")
    mse = ((p - t) ** 2).mean(axis=(-3, -2, -1))
    with np.errstate(divide="ignore"):
        return np.where(mse > 0, 10.0 * np.log10(1.0 / np.maximum(mse, 1e-300)), np.inf)


def _gaussian_window(size: int, sigma: float) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
    g = torch.exp(-(x**2) / (2.0 * sigma**2))
    return g / g.sum()


def ssim(pred, target, window: int = 11, sigma: float = 1.5, k1: float = 0.01, k2: float = 0.03) -> np.ndarray:
    """Structural similarity per frame (Wang et al. 2004), frames in [0, 1].

    SSIM = mean over valid window positions and channels of
        ((2 mu_x mu_y + C1)(2 sigma_xy + C2)) / ((mu_x² + mu_y² + C1)(sigma_x² + sigma_y² + C2))
    with an 11 x 11 Gaussian window (sigma 1.5), C1 = (0.01 L)², C2 = (0.03 L)², L = 1, local
    statistics without the sample-covariance correction, 'valid' filtering (no padding), each
    channel separately. pred, target (..., H, W, C) with H, W >= window -> (...,) in [-1, 1];
    1 for identical frames.
    """
    p, t = as_unit_frames(pred, "pred"), as_unit_frames(target, "target")
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and target {t.shape} frame shapes differ")
    *lead, h, w, c = p.shape
    if h < window or w < window:
        raise ValueError(f"SSIM needs frames of at least {window}x{window} pixels, got {h}x{w}")
    x = torch.from_numpy(np.ascontiguousarray(p.reshape(-1, h, w, c))).permute(0, 3, 1, 2)  # (F, C, H, W)
    y = torch.from_numpy(np.ascontiguousarray(t.reshape(-1, h, w, c))).permute(0, 3, 1, 2)
    g = _gaussian_window(window, sigma)
    gh = g.view(1, 1, 1, window).expand(c, 1, 1, window)
    gv = g.view(1, 1, window, 1).expand(c, 1, window, 1)

    def filt(z: torch.Tensor) -> torch.Tensor:  # separable Gaussian, 'valid': (F, C, H-10, W-10)
        return F.conv2d(F.conv2d(z, gh, groups=c), gv, groups=c)

    c1, c2 = (k1 * 1.0) ** 2, (k2 * 1.0) ** 2
    mx, my = filt(x), filt(y)
    sxx = filt(x * x) - mx * mx
    syy = filt(y * y) - my * my
    sxy = filt(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.mean(dim=(1, 2, 3)).numpy().reshape(lead)


def gradient_energy_map(frames) -> np.ndarray:
    """Per-pixel image-gradient energy: the mean over channels of (I[y, x+1] - I[y, x])² +
    (I[y+1, x] - I[y, x])² (forward differences, the last row / column dropped), frames in [0, 1].
    (..., H, W, C) -> (..., H-1, W-1)."""
    p = as_unit_frames(frames)
    dx = np.diff(p, axis=-2)[..., :-1, :, :]  # (..., H-1, W-1, C)
    dy = np.diff(p, axis=-3)[..., :, :-1, :]
    return (dx**2 + dy**2).mean(axis=-1)


def gradient_energy(frames) -> np.ndarray:
    """Image-gradient energy per frame: the mean of `gradient_energy_map` over pixels.
    (..., H, W, C) -> (...,). A blurred prediction has a fraction of its target's energy.
    """
    return gradient_energy_map(frames).mean(axis=(-2, -1))


def sharpness_ratio(pred, target) -> float:
    """Sharpness of predictions against their targets: sum of `gradient_energy(pred)` over all frames
    / the same sum over the targets (a ratio of means, so near-flat frames do not dominate). 1 = as
    detailed as the real frames, < 1 blurrier, > 1 noisier."""
    e_t = float(gradient_energy(target).sum())
    return float(gradient_energy(pred).sum()) / e_t if e_t > 0 else float("nan")


# ---------------------------------------------------------------------------------------------
# Episodes


def success(final_xy, goal_xy, radius_m: float = SUCCESS_RADIUS_M) -> np.ndarray:
    """(...,) bool: the final position lies within `radius_m` (0.5 m) of the goal position.

    final_xy, goal_xy (..., 2) in metres (world frame).
    """
    f, g = np.asarray(final_xy, np.float64), np.asarray(goal_xy, np.float64)
    if f.shape != g.shape or f.shape[-1] != 2:
        raise ValueError(f"final_xy {f.shape} and goal_xy {g.shape} must both be (..., 2) metres")
    return np.linalg.norm(f - g, axis=-1) < radius_m


def success_rate(successes) -> float:
    """SR = fraction of episodes that succeeded (mean of a bool array); NaN for no episode."""
    s = np.asarray(successes, dtype=np.float64).reshape(-1)
    return float(s.mean()) if s.size else float("nan")


Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile: a two-sided 95 % interval


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a success rate: `successes` of `n` episodes, z = Z_95 for 95 %.

        centre = (p + z^2 / 2n) / (1 + z^2 / n),  half = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n)

    with p = successes / n; returns (centre - half, centre + half), within [0, 1] (unlike the
    normal approximation it stays informative at SR 0 or 1 and for few episodes). (NaN, NaN) for n = 0."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval needs 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# ---------------------------------------------------------------------------------------------
# Perceptual metrics: a hook for user-supplied weights only


def load_perceptual_metric(name: str, weights: str | os.PathLike | None) -> Callable[[np.ndarray, np.ndarray], np.ndarray] | None:
    """LPIPS / DreamSim from a local TorchScript file the user exported, or None ("n/a").

    The networks behind these metrics need pretrained weights that cannot be downloaded here, so
    nothing is computed unless `weights` points to a TorchScript module `m(x, y) -> (B,)` or
    `(B, 1, 1, 1)` distances taking two (B, 3, H, W) float batches in [-1, 1] (the LPIPS
    convention; export e.g. `torch.jit.trace(lpips.LPIPS(net="alex"), (x, y))`). Returns a function
    (pred, target) frames (..., H, W, 3) -> (...,) distances, lower is better.
    """
    if name not in PERCEPTUAL_METRICS:
        raise ValueError(f"perceptual metric must be one of {PERCEPTUAL_METRICS}, got {name!r}")
    if weights is None:
        return None
    path = Path(weights)
    if not path.is_file():
        raise ValueError(f"{name}: weights file {path} does not exist")
    try:
        net = torch.jit.load(str(path), map_location="cpu").eval()
    except Exception as e:  # TorchScript raises several internal error types on bad files
        raise ValueError(f"{name}: {path} is not a TorchScript module ({e})") from e

    @torch.no_grad()
    def metric(pred, target) -> np.ndarray:
        p, t = as_unit_frames(pred, "pred"), as_unit_frames(target, "target")
        lead = p.shape[:-3]
        x = torch.from_numpy(p.reshape(-1, *p.shape[-3:])).permute(0, 3, 1, 2).float() * 2 - 1
        y = torch.from_numpy(t.reshape(-1, *t.shape[-3:])).permute(0, 3, 1, 2).float() * 2 - 1
        return net(x, y).reshape(-1).double().numpy().reshape(lead)

    return metric


def finite_mean(x) -> float:
    """Mean of the finite entries (PSNR of identical frames is +inf); NaN when there are none."""
    a = np.asarray(x, np.float64).reshape(-1)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


def fmt(x, digits: int = 3) -> str:
    """Table cell: a number with `digits` decimals, "–" for None / NaN (not applicable)."""
    if x is None or isinstance(x, str):
        return x if isinstance(x, str) else "–"
    if not math.isfinite(float(x)):
        return "inf" if float(x) > 0 and math.isinf(float(x)) else "–"
    return f"{float(x):.{digits}f}"
