"""NavWM task heads on top of the shared backbone.

    WorldReasoningHead      paper 3.3: a CNN decoder from the encoded latent world tokens to the
                            depth and semantics of frames t+1..t+N. Each future frame's decoder is
                            FiLM-conditioned on that frame's pose (teacher-forced in training), so
                            every trajectory candidate gets its own depth/semantic forecast; the
                            paper leaves this conditioning implicit.
    AnchorTrajectoryHead    paper 3.4, eqs. 3-6: anchor codebook A (K, 2), intent head
                            pi = softmax(MLP([H || A])), control head dA = MLP([H || A]), targets
                            A~ = A + dA, and a target-conditioned MLP regressing every candidate's
                            full waypoint sequence in one shot.
    build_anchor_codebook   K-Means over ground-truth targets, then farthest point sampling.

Letters: B batch, W world tokens, Q pooled tokens, D model width, K anchors, N horizon,
C semantic channels, h, w output map size. Waypoints are (x, y, yaw) in spacing units.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F


def build_anchor_codebook(targets: np.ndarray, k: int, seed: int = 0, oversample: int = 4, iters: int = 50) -> np.ndarray:
    """Anchor codebook (k, 2) from ground-truth targets (M, 2).

    K-Means with `oversample * k` clusters summarises the target distribution (dense modes get
    many centres); farthest point sampling then keeps k centres that cover it, starting from the
    centre of the largest cluster, so rare but distinct targets (sharp turns) keep an anchor.
    """
    targets = np.asarray(targets, dtype=np.float64)
    if targets.ndim != 2 or targets.shape[1] != 2:
        raise ValueError(f"anchor targets must be (M, 2), got {targets.shape}")
    if k < 1 or len(targets) < k:
        raise ValueError(f"need at least k={k} targets to build anchors, got {len(targets)}")
    rng = np.random.default_rng(seed)
    m = min(len(targets), oversample * k)
    centres = targets[rng.choice(len(targets), m, replace=False)].copy()
    for _ in range(iters):
        assign = ((targets[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        for j in range(m):
            sel = targets[assign == j]
            if len(sel):
                centres[j] = sel.mean(0)
    assign = ((targets[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
    sizes = np.bincount(assign, minlength=m)
    chosen = [int(sizes.argmax())]
    dist = ((centres - centres[chosen[0]]) ** 2).sum(-1)
    for _ in range(k - 1):
        nxt = int(dist.argmax())
        chosen.append(nxt)
        dist = np.minimum(dist, ((centres - centres[nxt]) ** 2).sum(-1))
    return centres[chosen].astype(np.float32)


def _mlp(d_in: int, d_hidden: int, d_out: int, layers: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = d_in
    for _ in range(layers - 1):
        mods += [nn.Linear(d, d_hidden), nn.GELU()]
        d = d_hidden
    mods.append(nn.Linear(d, d_out))
    return nn.Sequential(*mods)


class PoseEmbedding(nn.Module):
    """(..., 3) pose (x, y, yaw) in spacing units -> (..., D) features (yaw as cos/sin)."""

    def __init__(self, dim: int):
        super().__init__()
        self.net = _mlp(4, dim, dim)

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        feats = torch.stack([pose[..., 0], pose[..., 1], torch.cos(pose[..., 2]), torch.sin(pose[..., 2])], -1)
        return self.net(feats)


class WorldReasoningHead(nn.Module):
    """World tokens (B, W, D) + future poses (B, N, 3) -> depth (B, N, h, w) metres, semantics (B, N, C, h, w).

    W must be a square g*g; the token grid is upsampled by `num_upsamples` x2 stages to
    h = w = g * 2**num_upsamples. Depth is predicted as log-depth (exp keeps it positive).
    """

    def __init__(self, d_model: int, num_world_tokens: int, horizon: int, semantic_channels: int, channels: int = 64, num_upsamples: int = 3):
        super().__init__()
        g = int(round(math.sqrt(num_world_tokens)))
        if g * g != num_world_tokens:
            raise ValueError(f"world reasoning needs a square number of world tokens, got {num_world_tokens}")
        self.grid, self.horizon, self.semantic_channels = g, horizon, semantic_channels
        self.inp = nn.Conv2d(d_model, channels, 1)
        self.pose = PoseEmbedding(2 * channels)
        self.frame = nn.Embedding(horizon, 2 * channels)
        ups: list[nn.Module] = []
        for _ in range(num_upsamples):
            ups += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(channels, channels, 3, padding=1), nn.GroupNorm(8, channels), nn.SiLU()]
        self.up = nn.Sequential(*ups)
        self.out = nn.Conv2d(channels, 1 + semantic_channels, 3, padding=1)
        self.out_size = g * 2**num_upsamples

    def forward(self, world: torch.Tensor, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, w_tok, d = world.shape
        n = poses.shape[1]
        x = world.transpose(1, 2).reshape(b, d, self.grid, self.grid)  # (B, D, g, g)
        x = self.inp(x)  # (B, c, g, g)
        film = self.pose(poses) + self.frame.weight[:n]  # (B, N, 2c)
        scale, shift = film.chunk(2, dim=-1)  # (B, N, c) each
        x = x[:, None] * (1 + scale[..., None, None]) + shift[..., None, None]  # (B, N, c, g, g)
        x = self.up(x.flatten(0, 1))  # (B*N, c, h, w)
        y = self.out(x).unflatten(0, (b, n))  # (B, N, 1 + C, h, w)
        depth = torch.exp(y[:, :, 0].clamp(-7.0, 5.0))  # (B, N, h, w) metres, bounded for stability
        return depth, y[:, :, 1:]


class AnchorTrajectoryHead(nn.Module):
    """Pooled scene features H (B, Q, D) -> K candidate trajectories (paper 3.4).

    Returns a dict: intent_logits (B, K), offsets (B, K, 2), targets (B, K, 2) = A + dA,
    waypoints (B, K, N, 3). `anchors` is a buffer (K, 2) in spacing units, saved with the model.
    """

    def __init__(self, d_model: int, num_pool_tokens: int, num_anchors: int, horizon: int, hidden: int = 256, anchor_scale: float = 1.0):
        super().__init__()
        self.k, self.horizon = num_anchors, horizon
        self.register_buffer("anchors", torch.zeros(num_anchors, 2))
        # Anchors are O(horizon) spacing units; dividing keeps MLP inputs O(1).
        self.anchor_scale = float(anchor_scale)
        self.summary = nn.Sequential(nn.LayerNorm(num_pool_tokens * d_model), nn.Linear(num_pool_tokens * d_model, hidden), nn.GELU())
        self.intent = _mlp(hidden + 2, hidden, 1)
        self.control = _mlp(hidden + 2, hidden, 2)
        self.traj = _mlp(hidden + 2, hidden, horizon * 4, layers=3)

    def forward(self, pooled: torch.Tensor) -> dict[str, torch.Tensor]:
        b = pooled.shape[0]
        h = self.summary(pooled.flatten(1))  # (B, hidden)
        a = (self.anchors / self.anchor_scale)[None].expand(b, -1, -1)  # (B, K, 2)
        hk = h[:, None].expand(-1, self.k, -1)  # (B, K, hidden)
        logits = self.intent(torch.cat([hk, a], -1)).squeeze(-1)  # (B, K)
        offsets = self.control(torch.cat([hk, a], -1))  # (B, K, 2) spacing units
        targets = self.anchors[None] + offsets  # (B, K, 2)
        raw = self.traj(torch.cat([hk, targets / self.anchor_scale], -1)).view(b, self.k, self.horizon, 4)  # (B, K, N, 4)
        yaw = torch.atan2(raw[..., 3], raw[..., 2] + 1.0)  # (B, K, N); +1 makes "straight ahead" the zero-init default
        waypoints = torch.cat([raw[..., :2], yaw[..., None]], -1)  # (B, K, N, 3)
        return {"intent_logits": logits, "offsets": offsets, "targets": targets, "waypoints": waypoints, "raw": raw}

    @staticmethod
    def waypoint_regression_target(waypoints: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) (x, y, yaw) -> (B, N, 4) (x, y, cos-1, sin) matching `raw`'s parametrisation."""
        return torch.stack([waypoints[..., 0], waypoints[..., 1], torch.cos(waypoints[..., 2]) - 1.0, torch.sin(waypoints[..., 2])], -1)
