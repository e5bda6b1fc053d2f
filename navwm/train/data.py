"""Training batches of cached VAE latents for `NavWM.loss`.

A batch is a dict of tensors (B batch, M context, N horizon, C latent channels, h latent size,
r reasoning-map size):

    context (B, M, C, h, h)   obs, goal (B, C, h, h)   goal_mask (B,) bool
    future (B, N, C, h, h)    waypoints (B, N, 3)      spacing (B,)
    future_depth (B, N, r, r) metres, 0 = invalid      future_semantic (B, N, r, r) int64
    obs_depth (B, r, r), obs_semantic (B, r, r)        the same labels of the current frame t
    obs_image (B, 3, S, S) float in [0, 1]             the current frame (the world model's prior warps it)
    has_depth, has_semantic (B,) bool
    fm_frame (B,) int64, fm_tau (B,), fm_noise (B, C, h, h)   flow-matching draws (eq. 7)

Every random draw of a sample comes from `np.random.default_rng((seed, epoch, index))`, so a
sample is the same whichever rank or batch it lands in (what makes DDP equal to one process).
"""

from __future__ import annotations

import numpy as np
import torch

from navwm.constants import NUM_SEMANTIC_CLASSES
from navwm.model.config import NavWMConfig


def flow_matching_draws(rng: np.random.Generator, horizon: int, c: int, h: int) -> tuple[int, float, np.ndarray]:
    """(target future frame index, tau ~ U(0, 1), z0 ~ N(0, I) (c, h, h)) for one sample."""
    return int(rng.integers(horizon)), float(rng.random()), rng.standard_normal((c, h, h)).astype(np.float32)


def collate(items: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}


class SyntheticLatentSource:
    """Random but fixed latent samples of the right shapes: for tests and speed benchmarks."""

    def __init__(self, config: NavWMConfig, size: int = 64, seed: int = 0):
        self.cfg, self.size, self.seed = config, size, seed

    def __len__(self) -> int:
        return self.size

    def item(self, index: int, epoch: int) -> dict[str, np.ndarray]:
        cfg = self.cfg
        m, n = cfg.frames.context, cfg.frames.horizon
        c, h = cfg.vae.latent_channels, cfg.latent_size
        r = cfg.reasoning_size
        base = np.random.default_rng((self.seed, index))  # the sample's content: epoch-independent
        lat = base.standard_normal((m + 2 + n, c, h, h)).astype(np.float32)
        steps = np.abs(base.normal(1.0, 0.2, n)).astype(np.float32)
        yaw = np.cumsum(base.normal(0.0, 0.2, n)).astype(np.float32)
        xy = np.cumsum(np.stack([steps * np.cos(yaw), steps * np.sin(yaw)], -1), 0)
        rng = np.random.default_rng((self.seed, epoch, index))  # the sample's per-epoch draws
        frame, tau, noise = flow_matching_draws(rng, n, c, h)
        return {
            "context": lat[:m], "obs": lat[m], "goal": lat[m + 1],
            "goal_mask": np.bool_(rng.random() < 0.15),
            "future": lat[m + 2 :],
            "goal_pose": np.array([*(xy[-1] + base.normal(0.0, 2.0, 2)), yaw[-1]], np.float32), "goal_steps": np.int64(n + base.integers(0, 20)),
            "waypoints": np.concatenate([xy, yaw[:, None]], -1).astype(np.float32),
            "spacing": np.float32(0.25),
            "future_depth": base.uniform(0.5, 10.0, (n, r, r)).astype(np.float32),
            "future_semantic": base.integers(0, NUM_SEMANTIC_CLASSES, (n, r, r)).astype(np.int64),
            "obs_depth": base.uniform(0.5, 10.0, (r, r)).astype(np.float32),
            "obs_semantic": base.integers(0, NUM_SEMANTIC_CLASSES, (r, r)).astype(np.int64),
            "obs_image": base.random((3, cfg.frames.image_size, cfg.frames.image_size)).astype(np.float32),
            "has_depth": np.bool_(True), "has_semantic": np.bool_(True),
            "fm_frame": np.int64(frame), "fm_tau": np.float32(tau), "fm_noise": noise,
        }

    def batch(self, indices: np.ndarray, epoch: int) -> dict[str, torch.Tensor]:
        return collate([self.item(int(i), epoch) for i in indices])

    def anchor_targets(self) -> np.ndarray:
        return np.stack([self.item(i, 0)["waypoints"][-1, :2] for i in range(self.size)])
