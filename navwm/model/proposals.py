"""Baseline trajectory proposal heads (paper Tables 1 and 4) and the head factory.

Each head maps the pooled scene features H (B, Q, D) to the contract of
`navwm.model.heads.ProposalHead` (waypoints (B, K, N, 3), probs (B, K), targets (B, K, 2)) and
owns its loss, so every baseline is a `TrajectoryConfig.head` of the same NavWM, trained by the
same loop on the same data:

    GMMTrajectoryHead         "gmm": K mixture components over the flattened trajectory features
                              (B, K, F), F = 4N; diagonal std clamped to [gmm_min_std,
                              gmm_max_std]; NLL of the ground truth (logsumexp, `gmm_nll`).
                              Candidates = component means, probs = mixture weights.
    DiffusionTrajectoryHead   "diffusion", NoMaD-like: a conditional denoiser (FiLM residual MLP)
                              over the flattened features, conditioned on a summary of H and the
                              flow time. Trained by RECTIFIED FLOW MATCHING (the probability path
                              and Euler sampler of the world model's eq. 7, navwm.model.flow)
                              rather than NoMaD's DDPM noise prediction: one path and one sampler
                              in the code base, and few steps without a noise schedule. The
                              network predicts the clean trajectory x1 (x-prediction); the ODE
                              velocity is v = (x1_hat - z_tau) / (1 - tau) and the loss
                              ||x1_hat - x1||^2 = (1 - tau)^2 ||v_hat - v||^2. Measured on the
                              bimodal toy of tests/test_proposals.py, x-prediction separates the
                              modes in ~30 steps where velocity regression needed ~150: most
                              feature dimensions are nearly deterministic, a constant for x1_hat
                              but a z-dependent function for v. K candidates are integrated from
                              K noise draws in `diffusion_steps` Euler steps; probs uniform (1/K).
    RegressionTrajectoryHead  "regression", GNM/ViNT-like: one deterministic trajectory (K = 1,
                              probs = [1]), Huber loss on the features.
    build_proposal_head       TrajectoryConfig -> the head (the anchor head of the paper included).

Features are `waypoint_features` (x, y, cos yaw - 1, sin yaw); GMM and regression keep x, y in
spacing units, the diffusion head divides them by the horizon N so the data sits on the O(1)
scale of its unit Gaussian noise. Letters: B batch, Q pooled tokens, D width, K candidates,
N horizon, F = 4N features, Hd hidden width.
"""

from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

from navwm.model.cdit import TimestepEmbedder
from navwm.model.config import TrajectoryConfig
from navwm.model.flow import euler_sample, interpolate
from navwm.model.heads import AnchorTrajectoryHead, ProposalHead, _mlp, features_to_waypoints, waypoint_features
from navwm.model.losses import closest_candidate, gmm_nll

Out = dict[str, torch.Tensor]
LossOut = tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]


def _summary(num_pool_tokens: int, d_model: int, hidden: int) -> nn.Sequential:
    """H (B, Q, D) flattened -> (B, Hd); the same summary the anchor head uses."""
    return nn.Sequential(nn.LayerNorm(num_pool_tokens * d_model), nn.Linear(num_pool_tokens * d_model, hidden), nn.GELU())


class GMMTrajectoryHead(ProposalHead):
    """H (B, Q, D) -> a K-component diagonal Gaussian mixture over the trajectory features (B, K, F).

    Extra outputs: mixture_logits (B, K), mean (B, K, F) and log_std (B, K, F) (clamped).
    """

    def __init__(self, d_model: int, num_pool_tokens: int, num_components: int, horizon: int, hidden: int = 256,
                 min_std: float = 0.05, max_std: float = 10.0):
        super().__init__(num_components, horizon)
        self.f = 4 * horizon
        self.log_std_range = (math.log(min_std), math.log(max_std))
        self.summary = _summary(num_pool_tokens, d_model, hidden)
        self.mixture = _mlp(hidden, hidden, num_components)
        self.params = _mlp(hidden, hidden, num_components * 2 * self.f, layers=3)

    def forward(self, pooled: torch.Tensor, generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> Out:
        b = pooled.shape[0]
        h = self.summary(pooled.flatten(1))  # (B, Hd)
        logits = self.mixture(h)  # (B, K)
        mean, log_std = self.params(h).view(b, self.k, 2, self.f).unbind(2)  # (B, K, F) each
        log_std = log_std.clamp(*self.log_std_range)  # bounds the NLL from below (no collapse to a point)
        waypoints = features_to_waypoints(mean.view(b, self.k, self.horizon, 4))  # (B, K, N, 3)
        return {"mixture_logits": logits, "probs": logits.softmax(-1), "mean": mean, "log_std": log_std,
                "waypoints": waypoints, "targets": waypoints[..., -1, :2]}

    def loss(self, out: Out, gt: torch.Tensor, noise: torch.Tensor | None = None, tau: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> LossOut:
        """Per-dimension NLL minus its floor: (NLL / F) - (log min_std + 0.5 log 2 pi) >= 0.

        The shift is a constant, so the gradient is the NLL's; it keeps the loss non-negative, which
        the uncertainty weighting of eq. 8 needs (a negative task loss would drive its weight to
        infinity).
        """
        target = waypoint_features(gt).flatten(1)  # (B, F)
        nll = gmm_nll(out["mixture_logits"], out["mean"], out["log_std"], target)  # (B,)
        floor = self.log_std_range[0] + 0.5 * math.log(2 * math.pi)
        loss = nll.mean() / self.f - floor
        logs = {"traj": loss.detach(), "gmm_nll": nll.mean().detach()}
        return loss, logs, closest_candidate(out["waypoints"].detach(), gt)


class _FiLMBlock(nn.Module):
    """Residual MLP block whose LayerNorm output is scaled and shifted by the conditioning c."""

    def __init__(self, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False)
        self.film = nn.Linear(hidden, 2 * hidden)
        self.mlp = nn.Sequential(nn.Linear(hidden, 2 * hidden), nn.GELU(), nn.Linear(2 * hidden, hidden))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.film(c).chunk(2, dim=-1)  # (B', Hd) each
        return x + self.mlp(self.norm(x) * (1.0 + scale) + shift)  # (B', Hd)


class DiffusionTrajectoryHead(ProposalHead):
    """NoMaD-like sampled proposals: a conditional flow-matching denoiser over (B, F) features.

    forward samples K candidates (without gradient: the training signal is the flow-matching loss
    on the ground truth, as in diffusion policies) from `noise` (B, K, F) if given, else from
    `generator`, else from a generator seeded 0, so proposals are reproducible by default.
    Extra output: cond (B, Hd), the summary of H the loss reuses.
    """

    stochastic = True

    def __init__(self, d_model: int, num_pool_tokens: int, num_candidates: int, horizon: int, hidden: int = 256,
                 steps: int = 10, layers: int = 3, freq_dim: int = 64):
        super().__init__(num_candidates, horizon)
        self.f, self.steps = 4 * horizon, int(steps)
        self.scale = float(horizon)  # positions / N: the features' scale matches the unit noise
        self.summary = _summary(num_pool_tokens, d_model, hidden)
        self.time = TimestepEmbedder(hidden, freq_dim)
        self.inp = nn.Linear(self.f, hidden)
        self.blocks = nn.ModuleList(_FiLMBlock(hidden) for _ in range(layers))
        self.out_norm = nn.LayerNorm(hidden)
        self.out = nn.Linear(hidden, self.f)

    def denoise(self, z: torch.Tensor, tau: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """z (B', F) at flow time tau (B',), cond (B', Hd) -> predicted clean features x1_hat (B', F)."""
        c = cond + self.time(tau)  # (B', Hd)
        x = self.inp(z)  # (B', Hd)
        for blk in self.blocks:
            x = blk(x, c)
        return self.out(self.out_norm(x))  # (B', F)

    def velocity(self, z: torch.Tensor, tau: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Rectified-flow velocity (B', F) implied by x1_hat: (x1_hat - z) / (1 - tau).

        The Euler sampler never evaluates tau = 1 (its last time is 1 - 1/steps); the clamp only
        guards direct calls."""
        return (self.denoise(z, tau, cond) - z) / (1.0 - tau)[:, None].clamp_min(1e-2)

    def forward(self, pooled: torch.Tensor, generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> Out:
        b = pooled.shape[0]
        cond = self.summary(pooled.flatten(1))  # (B, Hd)
        if noise is None:
            gen = generator if generator is not None else torch.Generator(device=pooled.device).manual_seed(0)
            noise = torch.randn(b, self.k, self.f, generator=gen, device=pooled.device, dtype=pooled.dtype)  # (B, K, F)
        elif noise.shape != (b, self.k, self.f):
            raise ValueError(f"diffusion head: noise must be ({b}, {self.k}, {self.f}), got {tuple(noise.shape)}")
        ck = cond.detach().repeat_interleave(self.k, 0)  # (B*K, Hd)
        with torch.no_grad():
            z1 = euler_sample(lambda z, tau: self.velocity(z, tau, ck), noise.flatten(0, 1), self.steps)  # (B*K, F)
        waypoints = features_to_waypoints(z1.view(b, self.k, self.horizon, 4), self.scale)  # (B, K, N, 3)
        probs = torch.full((b, self.k), 1.0 / self.k, device=pooled.device, dtype=pooled.dtype)
        return {"cond": cond, "probs": probs, "waypoints": waypoints, "targets": waypoints[..., -1, :2]}

    def loss(self, out: Out, gt: torch.Tensor, noise: torch.Tensor | None = None, tau: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> LossOut:
        """Flow matching in x-prediction form: E || x1_hat(z_tau, tau | H) - x1 ||^2, x1 = gt features (B, F),
        z_tau = tau x1 + (1 - tau) z0. Mean over samples and features.

        noise z0 (B, F) and tau (B,) come from the caller (NavWM draws them per sample) or are
        drawn from `generator`.
        """
        z1 = waypoint_features(gt, self.scale).flatten(1)  # (B, F)
        b = z1.shape[0]
        z0 = noise if noise is not None else torch.randn(z1.shape, generator=generator, device=z1.device, dtype=z1.dtype)  # (B, F)
        tau = tau if tau is not None else torch.rand(b, generator=generator, device=z1.device, dtype=z1.dtype)  # (B,)
        if z0.shape != z1.shape or tau.shape != (b,):
            raise ValueError(f"diffusion head: noise must be {tuple(z1.shape)} and tau ({b},), got {tuple(z0.shape)}, {tuple(tau.shape)}")
        loss = (self.denoise(interpolate(z0, z1, tau), tau, out["cond"]) - z1).pow(2).mean()
        return loss, {"traj": loss.detach()}, closest_candidate(out["waypoints"], gt)

    def draws(self, seeds: list[int], device: torch.device | str) -> dict[str, torch.Tensor]:
        """Per-sample draws from `seeds` (B ints): sample_noise (B, K, F), train_noise (B, F), train_tau (B,)."""
        sample, train, tau = [], [], []
        for s in seeds:
            g = torch.Generator().manual_seed(int(s))
            sample.append(torch.randn(self.k, self.f, generator=g))
            train.append(torch.randn(self.f, generator=g))
            tau.append(torch.rand((), generator=g))
        return {"sample_noise": torch.stack(sample).to(device), "train_noise": torch.stack(train).to(device), "train_tau": torch.stack(tau).to(device)}


class RegressionTrajectoryHead(ProposalHead):
    """GNM/ViNT-like: H (B, Q, D) -> one trajectory (B, 1, N, 3), probs (B, 1) = 1. Extra: raw (B, 1, N, 4)."""

    def __init__(self, d_model: int, num_pool_tokens: int, horizon: int, hidden: int = 256, huber_delta: float = 1.0):
        super().__init__(1, horizon)
        self.huber_delta = float(huber_delta)
        self.summary = _summary(num_pool_tokens, d_model, hidden)
        self.traj = _mlp(hidden, hidden, horizon * 4, layers=3)

    def forward(self, pooled: torch.Tensor, generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> Out:
        b = pooled.shape[0]
        raw = self.traj(self.summary(pooled.flatten(1))).view(b, 1, self.horizon, 4)  # (B, 1, N, 4)
        waypoints = features_to_waypoints(raw)  # (B, 1, N, 3)
        return {"raw": raw, "probs": raw.new_ones(b, 1), "waypoints": waypoints, "targets": waypoints[..., -1, :2]}

    def loss(self, out: Out, gt: torch.Tensor, noise: torch.Tensor | None = None, tau: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> LossOut:
        loss = F.huber_loss(out["raw"][:, 0], waypoint_features(gt), delta=self.huber_delta)
        return loss, {"traj": loss.detach()}, torch.zeros(gt.shape[0], dtype=torch.long, device=gt.device)


def build_proposal_head(tc: TrajectoryConfig, d_model: int, num_pool_tokens: int, horizon: int) -> ProposalHead:
    """The proposal head `tc.head` names, sized for a backbone of width d_model with Q pooled tokens."""
    if tc.head == "anchor":
        return AnchorTrajectoryHead(d_model, num_pool_tokens, tc.num_anchors, horizon, tc.hidden, anchor_scale=float(horizon),
                                    huber_delta=tc.huber_delta, lambda_traj=tc.lambda_traj, anchor_embedding=tc.anchor_embedding)
    if tc.head == "gmm":
        return GMMTrajectoryHead(d_model, num_pool_tokens, tc.num_anchors, horizon, tc.hidden, tc.gmm_min_std, tc.gmm_max_std)
    if tc.head == "diffusion":
        return DiffusionTrajectoryHead(d_model, num_pool_tokens, tc.num_anchors, horizon, tc.hidden, tc.diffusion_steps, tc.diffusion_layers)
    if tc.head == "regression":
        return RegressionTrajectoryHead(d_model, num_pool_tokens, horizon, tc.hidden, tc.huber_delta)
    # TrajectoryConfig validates the name; this guards a PROPOSAL_HEADS entry without a builder.
    raise ValueError(f"trajectory head {tc.head!r} has no builder in navwm.model.proposals")
