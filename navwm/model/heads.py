"""NavWM task heads on top of the shared backbone.

    WorldReasoningHead      paper 3.3: a CNN decoder from the encoded latent world tokens to the
                            depth and semantics of frames t+1..t+N. Each future frame's decoder is
                            FiLM-conditioned on that frame's pose (teacher-forced in training), so
                            every trajectory candidate gets its own depth/semantic forecast; the
                            paper leaves this conditioning implicit.
    ProposalHead            the contract every trajectory proposal head keeps (this anchor head
                            and the baselines in navwm.model.proposals): H -> K candidates + probs,
                            and one `loss` that also names the candidate closest to the ground truth.
    AnchorTrajectoryHead    paper 3.4, eqs. 3-6: anchor codebook A (K, 2), intent head
                            pi = softmax(MLP([H || A])), control head dA = MLP([H || A]), targets
                            A~ = A + dA, and a target-conditioned MLP regressing every candidate's
                            full waypoint sequence in one shot; its `loss` is eqs. 3-6.
    build_anchor_codebook   K-Means over ground-truth targets, then farthest point sampling.
    waypoint_features       (x, y, yaw) -> (x, y, cos yaw - 1, sin yaw), the wrap-free form every
                            head regresses; features_to_waypoints inverts it.

Letters: B batch, W world tokens, Q pooled tokens, D model width, K anchors / candidates, N horizon,
C semantic channels, h, w output map size. Waypoints are (x, y, yaw) in spacing units.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from navwm.model.losses import anchor_loss, closest_candidate, trajectory_loss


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

    def __init__(self, d_model: int, num_world_tokens: int, horizon: int, semantic_channels: int, channels: int = 64, num_upsamples: int = 3,
                 current_frame: bool = False):
        super().__init__()
        self.current_frame = bool(current_frame)
        g = int(round(math.sqrt(num_world_tokens)))
        if g * g != num_world_tokens:
            raise ValueError(f"world reasoning needs a square number of world tokens, got {num_world_tokens}")
        self.grid, self.horizon, self.semantic_channels = g, horizon, semantic_channels
        self.inp = nn.Conv2d(d_model, channels, 1)
        self.pose = PoseEmbedding(2 * channels)
        # One slot per future frame, plus (current_frame) one for frame t itself, decoded at pose 0.
        self.frame = nn.Embedding(horizon + int(self.current_frame), 2 * channels)
        ups: list[nn.Module] = []
        for _ in range(num_upsamples):
            ups += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(channels, channels, 3, padding=1), nn.GroupNorm(8, channels), nn.SiLU()]
        self.up = nn.Sequential(*ups)
        self.out = nn.Conv2d(channels, 1 + semantic_channels, 3, padding=1)
        self.out_size = g * 2**num_upsamples

    def forward(self, world: torch.Tensor, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._decode(world, poses, self.frame.weight[: poses.shape[1]])

    def current(self, world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth (B, h, w) metres and semantics (B, C, h, w) of the current frame t (its own slot, pose 0)."""
        if not self.current_frame:
            raise RuntimeError("this world-reasoning head has no current-frame slot (reasoning.current_frame = false)")
        poses = world.new_zeros(world.shape[0], 1, 3)
        depth, sem = self._decode(world, poses, self.frame.weight[self.horizon : self.horizon + 1])
        return depth[:, 0], sem[:, 0]

    def _decode(self, world: torch.Tensor, poses: torch.Tensor, slots: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, w_tok, d = world.shape
        n = poses.shape[1]
        x = world.transpose(1, 2).reshape(b, d, self.grid, self.grid)  # (B, D, g, g)
        x = self.inp(x)  # (B, c, g, g)
        film = self.pose(poses) + slots  # (B, N, 2c)
        scale, shift = film.chunk(2, dim=-1)  # (B, N, c) each
        x = x[:, None] * (1 + scale[..., None, None]) + shift[..., None, None]  # (B, N, c, g, g)
        x = self.up(x.flatten(0, 1))  # (B*N, c, h, w)
        y = self.out(x).unflatten(0, (b, n))  # (B, N, 1 + C, h, w)
        depth = torch.exp(y[:, :, 0].clamp(-7.0, 5.0))  # (B, N, h, w) metres, bounded for stability
        return depth, y[:, :, 1:]


def waypoint_features(waypoints: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """(..., N, 3) (x, y, yaw) -> (..., N, 4) (x / scale, y / scale, cos yaw - 1, sin yaw).

    cos/sin avoid the yaw wrap at +-pi; the -1 makes "straight ahead" the all-zero feature, so a
    regressor that outputs zeros (near initialisation) points forward. `scale` brings positions to O(1) where a head needs it.
    """
    return torch.stack([waypoints[..., 0] / scale, waypoints[..., 1] / scale, torch.cos(waypoints[..., 2]) - 1.0, torch.sin(waypoints[..., 2])], -1)


def features_to_waypoints(feats: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """(..., N, 4) features (see `waypoint_features`) -> (..., N, 3) (x, y, yaw); yaw = atan2(s, c)."""
    yaw = torch.atan2(feats[..., 3], feats[..., 2] + 1.0)  # (..., N)
    return torch.stack([feats[..., 0] * scale, feats[..., 1] * scale, yaw], -1)


class ProposalHead(nn.Module):
    """What NavWM needs from a trajectory proposal head (paper 3.4 and the Table 1/4 baselines).

    forward(pooled H (B, Q, D), generator=None, noise=None) -> dict with at least
        waypoints (B, K, N, 3) spacing units (x, y, yaw), probs (B, K) summing to 1,
        targets (B, K, 2) each candidate's goal point (refined anchors, or the last waypoint).
    loss(out, gt (B, N, 3), noise=None, tau=None, generator=None) -> (loss scalar >= 0,
        logs {name: detached scalar}, matched (B,) the candidate closest to gt, see
        `closest_candidate`).
    `generator` / `noise` / `tau` only matter to stochastic heads (`stochastic = True`), which
    also implement `draws(seeds, device)`: per-sample random inputs from integer seeds, so a
    training sample gets the same draws on any rank. `anchors` is the (K, 2) codebook buffer of
    the anchor head and None for every other head.
    """

    stochastic = False

    def __init__(self, num_candidates: int, horizon: int):
        super().__init__()
        self.k, self.horizon = num_candidates, horizon
        # A None buffer: not in the state dict; the anchor head replaces it with its codebook.
        self.register_buffer("anchors", None)

    def loss(self, out: dict[str, torch.Tensor], gt: torch.Tensor, noise: torch.Tensor | None = None, tau: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        raise NotImplementedError(f"{type(self).__name__} does not define its training loss")

    def draws(self, seeds: list[int], device: torch.device | str) -> dict[str, torch.Tensor]:
        """Per-sample random inputs of a stochastic head (none for deterministic heads)."""
        return {}


class AnchorTrajectoryHead(ProposalHead):
    """Pooled scene features H (B, Q, D) -> K candidate trajectories (paper 3.4).

    Returns a dict: intent_logits (B, K), probs (B, K) = softmax, offsets (B, K, 2), targets
    (B, K, 2) = A + dA, waypoints (B, K, N, 3), raw (B, K, N, 4) the regressed features.
    `anchors` is a buffer (K, 2) in spacing units, saved with the model.
    """

    def __init__(self, d_model: int, num_pool_tokens: int, num_anchors: int, horizon: int, hidden: int = 256, anchor_scale: float = 1.0,
                 huber_delta: float = 1.0, lambda_traj: float = 1.0, anchor_embedding: bool = False):
        super().__init__(num_anchors, horizon)
        self.register_buffer("anchors", torch.zeros(num_anchors, 2))
        # Per-anchor learned embedding added to the scene summary (see TrajectoryConfig.anchor_embedding).
        self.anchor_embed = nn.Embedding(num_anchors, hidden) if anchor_embedding else None
        if self.anchor_embed is not None:
            nn.init.normal_(self.anchor_embed.weight, std=0.5)
        # Anchors are O(horizon) spacing units; dividing keeps MLP inputs O(1).
        self.anchor_scale = float(anchor_scale)
        self.huber_delta, self.lambda_traj = float(huber_delta), float(lambda_traj)
        self.summary = nn.Sequential(nn.LayerNorm(num_pool_tokens * d_model), nn.Linear(num_pool_tokens * d_model, hidden), nn.GELU())
        self.intent = _mlp(hidden + 2, hidden, 1)
        self.control = _mlp(hidden + 2, hidden, 2)
        self.traj = _mlp(hidden + 2, hidden, horizon * 4, layers=3)

    def forward(self, pooled: torch.Tensor, generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        b = pooled.shape[0]
        h = self.summary(pooled.flatten(1))  # (B, hidden)
        a = (self.anchors / self.anchor_scale)[None].expand(b, -1, -1)  # (B, K, 2)
        hk = h[:, None].expand(-1, self.k, -1)  # (B, K, hidden)
        if self.anchor_embed is not None:
            hk = hk + self.anchor_embed.weight[None]  # (B, K, hidden)
        logits = self.intent(torch.cat([hk, a], -1)).squeeze(-1)  # (B, K)
        offsets = self.control(torch.cat([hk, a], -1))  # (B, K, 2) spacing units
        targets = self.anchors[None] + offsets  # (B, K, 2)
        raw = self.traj(torch.cat([hk, targets / self.anchor_scale], -1)).view(b, self.k, self.horizon, 4)  # (B, K, N, 4)
        waypoints = features_to_waypoints(raw)  # (B, K, N, 3)
        return {"intent_logits": logits, "probs": logits.softmax(-1), "offsets": offsets, "targets": targets, "waypoints": waypoints, "raw": raw}

    def loss(self, out: dict[str, torch.Tensor], gt: torch.Tensor, noise: torch.Tensor | None = None, tau: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        """Eq. 6: L_action = L_anchor (eqs. 3-4, anchor k* nearest the gt target) + lambda_traj L_traj (eq. 5)."""
        l_anchor, k_star = anchor_loss(out["intent_logits"], out["offsets"], self.anchors, gt[:, -1, :2], self.huber_delta)
        l_traj = trajectory_loss(out["raw"], waypoint_features(gt), k_star, self.huber_delta)
        logs = {"anchor": l_anchor.detach(), "traj": l_traj.detach()}
        return l_anchor + self.lambda_traj * l_traj, logs, closest_candidate(out["waypoints"].detach(), gt)
