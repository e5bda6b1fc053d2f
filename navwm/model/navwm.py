"""The NavWM network (paper section 3) and its checkpoint format.

    encode     VAE latents of context, current and goal frames -> patch tokens, prepended with the
               learnable latent world tokens; goal tokens replaced by a learned "goal masked" token
               when there is no goal; bidirectional Mamba (3.2); attentional pooling to H (3.2).
    reason     world tokens -> depth / semantics of frames t+1..t+N (3.3, eq. 1-2)
    propose    H -> K candidate trajectories with probabilities: the paper's anchor head (3.4, eq. 3-6)
               or a baseline head (GMM, NoMaD-like diffusion, ViNT-like regression; Tables 1, 4),
               chosen by `TrajectoryConfig.head` (navwm.model.proposals)
    prior      the geometric prior of each target pose (issue 13, navwm.model.warp): the current frame
               forward-warped by its depth (recorded in stage 1, world reasoning's prediction in stage 2
               and at inference), re-encoded, with its visibility and flow, pixel-aligned with z_tau
    velocity   CDiT flow-matching velocity for a target frame given its relative pose (ray field, pooled
               into AdaLN), the flow time, the context [H ; encoded current-frame tokens] (3.5, eq. 7)
               and the pixel-aligned conditioning [current latent ; prior]
    imagine    Euler-integrate the flow for every (candidate, future step) in one batch
    loss       stage 1 (joint, teacher forcing, uncertainty-weighted eq. 8; the action term is the
               proposal head's own loss) and stage 2 (CDiT only, conditioned on predicted trajectories)

The bare network maps tensors to tensors in VAE-latent space; `navwm.inference.Predictor` wraps it
for images. Letters: B batch, M context frames, N horizon, K candidates, C latent channels,
h = w latent size, T tokens per frame, W world tokens, Q pooled tokens, D width.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from safetensors.torch import load_file, save_file

from navwm.io import atomic_directory
from navwm.model.cdit import CDiT
from navwm.model.config import NavWMConfig
from navwm.model.flow import euler_sample
from navwm.model.heads import WorldReasoningHead
from navwm.model.losses import UncertaintyWeighting, closest_candidate, scale_invariant_log_loss, semantic_loss
from navwm.model.mamba import BiMambaEncoder
from navwm.model.pooling import AttentionalPooling
from navwm.model.proposals import build_proposal_head
from navwm.constants import CLASS_ID
from navwm.camera import CameraIntrinsics
from navwm.model.rays import plucker_ray_field
from navwm.model.vae import KLAutoencoder
from navwm.model.warp import Warp, depth_with_sky, warp_image

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
ANCHORS_NAME = "anchors.json"
STATS_NAME = "normalization.json"

TASKS = ("visual", "action", "reason")


class CheckpointError(RuntimeError):
    """A checkpoint folder is missing, malformed or does not match the model config."""


@dataclass
class Encoded:
    """What `encode` returns and every head reuses (teleoperation reuses it across frames)."""

    world: torch.Tensor  # (B, W, D) encoded latent world tokens
    pooled: torch.Tensor  # (B, Q, D) H, attentional pooling of all encoded tokens
    context: torch.Tensor  # (B, Q + T, D) CDiT cross-attention memory: [H ; current-frame tokens]
    obs_latent: torch.Tensor  # (B, C, h, w) current frame latent
    # With a geometric prior (world_model.prior != "none"): the current frame in [0, 1] and the depth
    # it is warped by (world reasoning's prediction, +inf at the sky), both computed once per encode.
    # navwm.inference.Predictor.encode keeps the current frame without a prior too (the goal reader reads it).
    obs_image: torch.Tensor | None = None  # (B, 3, H, W)
    prior_depth: torch.Tensor | None = None  # (B, r, r) metres
    # The depth the prior warps by at the frame's resolution when a depth refiner is attached
    # (navwm.model.depth_refiner: world reasoning's map refined by the frame's pixels); None: prior_depth.
    warp_depth: torch.Tensor | None = None  # (B, H, W) metres
    goal_latent: torch.Tensor | None = None  # (B, C, h, w) the goal frame's latent when a goal was encoded (scorers and the critic reuse it)

    def float(self) -> "Encoded":
        """Every tensor in float32 (what a bfloat16 autocast leaves behind is cast back)."""
        return dataclasses.replace(self, **{f.name: v.float() for f in dataclasses.fields(self)
                                            if isinstance(v := getattr(self, f.name), torch.Tensor) and v.is_floating_point()})

    def select(self, idx: torch.Tensor) -> "Encoded":
        """Rows `idx` (B',) of every field, e.g. to repeat an observation per candidate."""
        pick = lambda t: None if t is None else t[idx]  # noqa: E731
        return Encoded(self.world[idx], self.pooled[idx], self.context[idx], self.obs_latent[idx], pick(self.obs_image), pick(self.prior_depth),
                       warp_depth=pick(self.warp_depth))


class FrameTokenizer(nn.Module):
    """Latents (B, F, C, h, w) -> tokens (B, F, T, D) with spatial and frame-slot embeddings."""

    def __init__(self, latent_channels: int, latent_size: int, patch: int, d_model: int, num_slots: int):
        super().__init__()
        self.proj = nn.Conv2d(latent_channels, d_model, patch, stride=patch)
        self.tokens_per_frame = (latent_size // patch) ** 2
        self.pos = nn.Parameter(torch.randn(self.tokens_per_frame, d_model) * 0.02)
        self.slot = nn.Parameter(torch.randn(num_slots, d_model) * 0.02)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        b, f = latents.shape[:2]
        x = self.proj(latents.flatten(0, 1))  # (B*F, D, h/p, w/p)
        x = x.flatten(2).transpose(1, 2).unflatten(0, (b, f))  # (B, F, T, D)
        return x + self.pos + self.slot[:f, None]


GOAL_OUTPUTS = 5  # the goal head's targets: slog(x), slog(y), cos(yaw), sin(yaw), log1p(steps)
GOAL_LOG_SCALE = 4.0  # spacing units: slog(v) = sign(v) log1p(|v| / 4), so goals 1-64 steps away share one scale


def goal_targets(goal_pose: torch.Tensor, goal_steps: torch.Tensor) -> torch.Tensor:
    """The goal head's targets (B, 5) from the goal's pose in the robot frame (B, 3) (x, y spacing
    units, yaw rad) and its temporal distance (B,) steps."""
    xy = goal_pose[:, :2]
    slog = torch.sign(xy) * torch.log1p(xy.abs() / GOAL_LOG_SCALE)
    yaw = goal_pose[:, 2]
    return torch.cat([slog, torch.cos(yaw)[:, None], torch.sin(yaw)[:, None], torch.log1p(goal_steps.float().clamp_min(0))[:, None]], 1)


class GoalFuser(nn.Module):
    """ViNT-style early fusion of the goal (issue 14): current and goal latents (B, C, h, w) each,
    stacked channel-wise -> two 3x3 convolutions -> patch embedding -> goal tokens (B, T, D), T as
    the frame tokenizer's. Each token sees an 5 x 5 latent neighbourhood of both frames before its
    patch, so it can tell how the goal view is displaced from the current one."""

    def __init__(self, latent_channels: int, channels: int, patch: int, d_model: int):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(2 * latent_channels, channels, 3, padding=1), nn.GELU(), nn.Conv2d(channels, channels, 3, padding=1),
                                 nn.GELU(), nn.Conv2d(channels, d_model, patch, stride=patch))  # fmt: skip

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, goal], 1)).flatten(2).transpose(1, 2)  # (B, T, D)


class GoalHead(nn.Module):
    """Where the goal is (issue 14): pooled tokens (B, Q, D) -> (B, 5) `goal_targets`. A training
    signal that makes the encoder compare the goal with the observation; the planner does not read it."""

    def __init__(self, d_model: int, num_pool_tokens: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Flatten(1), nn.Linear(d_model * num_pool_tokens, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                 nn.Linear(hidden, GOAL_OUTPUTS))  # fmt: skip

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.net(pooled)


class NavWM(nn.Module):
    def __init__(self, config: NavWMConfig):
        super().__init__()
        self.config = config
        fc, bc = config.frames, config.backbone
        c, h = config.vae.latent_channels, config.latent_size
        self.vae = KLAutoencoder(config.vae)
        self.vae.requires_grad_(False)  # trained separately (navwm-train-vae); frozen here as in the paper
        self.tokenizer = FrameTokenizer(c, h, bc.patch_size, bc.d_model, fc.context + 2)
        self.world_tokens = nn.Parameter(torch.randn(bc.num_world_tokens, bc.d_model) * 0.02)
        self.goal_mask_token = nn.Parameter(torch.randn(bc.d_model) * 0.02)
        self.goal_fuser = GoalFuser(c, bc.goal_fusion_channels, bc.patch_size, bc.d_model) if bc.goal_fusion == "early" else None
        self.backbone = BiMambaEncoder(bc.mamba, bc.n_layers)
        self.pool = AttentionalPooling(bc.d_model, bc.num_pool_tokens, bc.pool_heads)
        rc, tc = config.reasoning, config.trajectory
        self.reasoning = (
            WorldReasoningHead(bc.d_model, bc.num_world_tokens, fc.horizon, rc.semantic_channels, rc.channels, rc.num_upsamples, rc.current_frame)
            if rc.enabled
            else None
        )
        self.trajectory = build_proposal_head(tc, bc.d_model, bc.num_pool_tokens, fc.horizon) if tc.enabled else None
        self.world_model = CDiT(config.world_model.cdit) if config.world_model.enabled else None
        self.goal_head = GoalHead(bc.d_model, bc.num_pool_tokens, tc.hidden) if tc.enabled and tc.goal_head else None
        self.uncertainty = UncertaintyWeighting(TASKS + (("goal",) if self.goal_head is not None else ()))
        f = fc.image_size / (2.0 * math.tan(math.radians(fc.hfov_deg) / 2.0))
        self.intrinsics = CameraIntrinsics(width=fc.image_size, height=fc.image_size, fx=f, fy=f, cx=fc.image_size / 2, cy=fc.image_size / 2)

    # ------------------------------------------------------------------ encoding
    @property
    def has_prior(self) -> bool:
        """The world model is conditioned on the geometric prior (world_model.prior != "none")."""
        return self.world_model is not None and self.config.world_model.prior != "none"

    def encode(self, context: torch.Tensor, obs: torch.Tensor, goal: torch.Tensor | None, goal_mask: torch.Tensor | None = None,
               obs_image: torch.Tensor | None = None) -> Encoded:
        """context (B, M, C, h, w), obs (B, C, h, w), goal (B, C, h, w) or None, goal_mask (B,) bool (True = no goal).

        obs_image (B, 3, H, W) in [0, 1]: the current frame itself, which the geometric prior warps;
        without it (a caller holding latents only) the prior warps the VAE decoding of `obs`."""
        b = obs.shape[0]
        if goal is None:
            goal = torch.zeros_like(obs)
            goal_mask = torch.ones(b, dtype=torch.bool, device=obs.device)
        elif goal_mask is None:
            goal_mask = torch.zeros(b, dtype=torch.bool, device=obs.device)
        frames = torch.cat([context, obs[:, None], goal[:, None]], 1)  # (B, M+2, C, h, w)
        tok = self.tokenizer(frames)  # (B, M+2, T, D)
        masked_goal = self.goal_mask_token + self.tokenizer.pos + self.tokenizer.slot[-1]  # (T, D)
        goal_tok = tok[:, -1]  # (B, T, D)
        if self.goal_fuser is not None:  # early fusion: the goal's tokens compare it with the current frame
            goal_tok = self.goal_fuser(obs, goal) + self.tokenizer.pos + self.tokenizer.slot[-1]
        goal_tok = torch.where(goal_mask[:, None, None], masked_goal, goal_tok)  # (B, T, D)
        tok = torch.cat([tok[:, :-1], goal_tok[:, None]], 1)  # (B, M+2, T, D)
        w = self.world_tokens.shape[0]
        seq = torch.cat([self.world_tokens.expand(b, -1, -1), tok.flatten(1, 2)], 1)  # (B, W + (M+2)T, D)
        out = self.backbone(seq)  # (B, L, D)
        pooled = self.pool(out)  # (B, Q, D)
        t = self.tokenizer.tokens_per_frame
        m = self.config.frames.context
        current = out[:, w + m * t : w + (m + 1) * t]  # (B, T, D)
        enc = Encoded(world=out[:, :w], pooled=pooled, context=torch.cat([pooled, current], 1), obs_latent=obs)
        if self.has_prior:
            with torch.no_grad():
                enc.obs_image = obs_image if obs_image is not None else self.vae.decode_scaled(obs).clamp(0.0, 1.0)
                enc.prior_depth = self.predicted_prior_depth(enc.world.detach())
                if self.depth_refiner is not None:
                    enc.warp_depth = self.depth_refiner.refine(enc.obs_image.float(), enc.prior_depth.float())
        return enc

    @property
    def depth_refiner(self):
        """The attached navwm.model.depth_refiner.DepthRefiner, or None (`attach_depth_refiner`)."""
        return self.__dict__.get("_depth_refiner")

    def attach_depth_refiner(self, refiner) -> None:
        """Warp the prior by `refiner`'s depth (world reasoning's map refined at the frame's resolution);
        None detaches. Kept outside the module tree on purpose: the refiner is a checkpoint's
        `depth_refiner/` folder of its own, not part of model.safetensors, so saving, loading and
        training the NavWM never see it. Training (stage 2 warps by `prior_depth`) does not use it."""
        if refiner is not None:
            c = refiner.config
            if (c.image_size, c.coarse_size) != (self.config.frames.image_size, self.config.reasoning_size):
                raise ValueError(f"the depth refiner maps {c.coarse_size}^2 depth to {c.image_size}^2 frames, this model has "
                                 f"{self.config.reasoning_size}^2 maps and {self.config.frames.image_size}^2 frames")  # fmt: skip
            if not self.has_prior:
                raise ValueError("a depth refiner needs a world model with a geometric prior (world_model.prior 'pixel')")
        self.__dict__["_depth_refiner"] = refiner

    # ------------------------------------------------------------------ heads
    def reason(self, enc: Encoded, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """poses (B, N, 3) spacing units -> depth (B, N, r, r) metres, semantics (B, N, S, r, r)."""
        if self.reasoning is None:
            raise RuntimeError("this NavWM was built without world reasoning (reasoning.enabled = false)")
        return self.reasoning(enc.world, poses)

    def reason_current(self, enc: Encoded) -> tuple[torch.Tensor, torch.Tensor]:
        """The current frame's depth (B, r, r) metres and semantics (B, S, r, r) (reasoning.current_frame)."""
        if self.reasoning is None:
            raise RuntimeError("this NavWM was built without world reasoning (reasoning.enabled = false)")
        return self.reasoning.current(enc.world)

    def predicted_prior_depth(self, world: torch.Tensor) -> torch.Tensor:
        """Depth (B, r, r) the prior warps by at inference: world reasoning's current-frame depth, +inf
        where its semantics say sky (class mode; in feature mode nothing is marked, and relative
        pseudo-label depth must have been given a metric scale, see navwm.model.warp.estimate_depth_scale)."""
        depth, sem = self.reasoning.current(world)
        sky = sem.argmax(1) == CLASS_ID["sky"] if self.config.reasoning.semantic_mode == "classes" else None
        return depth_with_sky(depth.float(), sky)

    def prior(self, obs_image: torch.Tensor, depth: torch.Tensor, rel_pose_m: torch.Tensor) -> tuple[torch.Tensor, Warp]:
        """Geometric prior of target poses: obs_image (B, 3, H, W) in [0, 1], depth (B, r, r) metres of
        the current frame (+inf = sky), rel_pose_m (B, 3) metres / rad -> (conditioning (B, C + 3, h, w):
        [latent of the warped frame ; visible share of each latent cell ; backward flow / image size],
        and the pixel-space `Warp` with its holes pull-push filled).

        Pixel space, then re-encoded, not a warp of the latent: before any learning the pixel warp
        decoded back through the VAE was 21.5 dB at t+4 on seen test samples, the latent warp 18.4
        (copying 16.6). The VAE is frozen, so the encoder is not trained through this path."""
        # Geometry stays float32 under a bfloat16 autocast: an 8-bit mantissa would move pixels by up to
        # ~0.4 % of their coordinates. Only the VAE re-encoding below may run in low precision.
        with torch.autocast(device_type=obs_image.device.type, enabled=False):
            wmc = self.config.world_model
            wp = warp_image(obs_image.float(), depth.float(), rel_pose_m.float(), self.intrinsics, mode=wmc.resample,
                            depth_tolerance=wmc.resample_tolerance, guided=wmc.guided_depth)
        h = self.config.latent_size
        f = obs_image.shape[-1] // h
        with torch.no_grad():
            z = self.vae.encode_scaled(wp.warped)  # (B, C, h, w)
        vis = F.avg_pool2d(wp.visible, f)  # (B, 1, h, w) share of each latent cell that is visible
        size = torch.tensor([obs_image.shape[-1], obs_image.shape[-2]], dtype=torch.float32, device=obs_image.device)
        flow = F.avg_pool2d(wp.flow, f) / size[None, :, None, None]  # (B, 2, h, w) in image widths
        return torch.cat([z.to(obs_image.dtype), vis.to(obs_image.dtype), flow.to(obs_image.dtype)], 1), wp

    def propose(self, enc: Encoded, generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """-> waypoints (B, K, N, 3) spacing units, probs (B, K), targets (B, K, 2), plus the head's own
        outputs (anchor head: intent_logits, offsets, raw). `generator` / `noise` feed sampled heads
        (diffusion); without them a sampled head is seeded 0, so proposals are reproducible."""
        if self.trajectory is None:
            raise RuntimeError("this NavWM was built without action prediction (trajectory.enabled = false)")
        return self.trajectory(enc.pooled, generator=generator, noise=noise)

    def velocity(self, z: torch.Tensor, tau: torch.Tensor, rel_pose_m: torch.Tensor, context: torch.Tensor, obs_latent: torch.Tensor,
                 prior: torch.Tensor | None = None, rays: torch.Tensor | None = None) -> torch.Tensor:
        """z (B, C, h, w) at flow time tau (B,), target pose (B, 3) metres/rad in the current frame,
        context (B, S, D), current latent (B, C, h, w), prior (B, C + 3, h, w) from `prior` when the
        world model has one -> velocity (B, C, h, w). `rays`: the pose's ray field, if already made."""
        if self.world_model is None:
            raise RuntimeError("this NavWM was built without a world model (world_model.enabled = false)")
        if (prior is None) == self.has_prior:
            raise ValueError(f"velocity: this world model {'needs' if self.has_prior else 'takes no'} a geometric prior")
        if rays is None:
            rays = self.ray_field(rel_pose_m)
        cond = obs_latent if self.config.world_model.cdit.cond_channels else None
        if prior is not None:
            cond = torch.cat([obs_latent, prior], 1)  # (B, 2C + 3, h, w)
        return self.world_model(z, tau, rays, context, cond=cond)

    def ray_field(self, rel_pose_m: torch.Tensor) -> torch.Tensor:
        """Plücker ray field (B, 6, g, g) of target poses (B, 3) metres / rad: the pooled action of AdaLN."""
        g = self.config.world_model.cdit.ray_grid
        return plucker_ray_field(rel_pose_m, self.intrinsics, (g, g), camera_height=self.config.frames.camera_height)

    def imagine_noise(self, frames: int, generator: torch.Generator | None = None, device=None, dtype=torch.float32) -> torch.Tensor:
        """The flow's starting points z_0 (frames, C, h, w) that `imagine` draws for a batch of `frames`."""
        c, h = self.config.vae.latent_channels, self.config.latent_size
        return torch.randn(frames, c, h, h, generator=generator, device=device, dtype=dtype)

    @torch.no_grad()
    def imagine(self, enc: Encoded, waypoints: torch.Tensor, spacing: torch.Tensor | float, steps: int | None = None, generator: torch.Generator | None = None,
                return_prior: bool = False, noise: torch.Tensor | None = None) -> torch.Tensor | tuple[torch.Tensor, Warp | None]:
        """Imagine the latents of every candidate's future frames in one batch.

        waypoints (B, K, N, 3) spacing units in the current frame; spacing (B,) or float metres.
        Returns (B, K, N, C, h, w) scaled VAE latents; with `return_prior` also the geometric prior's
        pixel-space `Warp` of every frame (fields (B*K*N, ...)), or None without a prior. The prior and
        the ray field are made once per frame, not once per Euler step.

        `noise` (B*K*N, C, h, w), if given, is the flow's starting point z_0 instead of a draw from
        `generator`. Every frame depends on its own pose and z_0 alone (the encoded state is shared), so
        imagining a subset of a batch's frames with the matching rows of that batch's z_0 gives the
        frames the whole batch gives (navwm.explore imagines what the scorer reads first).
        """
        b, k, n, _ = waypoints.shape
        steps = steps or self.config.world_model.sample_steps
        sp = torch.as_tensor(spacing, dtype=waypoints.dtype, device=waypoints.device).reshape(-1).expand(b)
        rel = waypoints * torch.stack([sp, sp, torch.ones_like(sp)], -1)[:, None, None]  # (B, K, N, 3) metres
        idx = torch.arange(b, device=waypoints.device).repeat_interleave(k * n)  # (B*K*N,)
        ctx = enc.context[idx]  # (B*K*N, S, D)
        obs = enc.obs_latent[idx]  # (B*K*N, C, h, w)
        c, h = self.config.vae.latent_channels, self.config.latent_size
        if noise is None:
            z0 = self.imagine_noise(b * k * n, generator, waypoints.device, waypoints.dtype)
        elif tuple(noise.shape) != (b * k * n, c, h, h):
            raise ValueError(f"imagine: noise must be ({b * k * n}, {c}, {h}, {h}) for waypoints {tuple(waypoints.shape)}, got {tuple(noise.shape)}")
        else:
            z0 = noise.to(device=waypoints.device, dtype=waypoints.dtype)
        rel = rel.reshape(b * k * n, 3)
        prior, wp = None, None
        if self.has_prior:
            if enc.obs_image is None or enc.prior_depth is None:
                raise ValueError("imagine: this world model has a geometric prior; encode the observation with NavWM.encode first")
            depth = enc.warp_depth if enc.warp_depth is not None else enc.prior_depth
            prior, wp = self.prior(enc.obs_image[idx], depth[idx], rel)
        rays = self.ray_field(rel)
        z1 = euler_sample(lambda z, tau: self.velocity(z, tau, rel, ctx, obs, prior, rays), z0, steps)
        lat = z1.view(b, k, n, c, h, h)
        return (lat, wp) if return_prior else lat

    # ------------------------------------------------------------------ training
    def forward(self, batch: dict[str, torch.Tensor], stage: int = 1) -> tuple[torch.Tensor, dict[str, float]]:
        """The training loss (so DistributedDataParallel can wrap the model)."""
        return self.loss(batch, stage)

    def loss(self, batch: dict[str, torch.Tensor], stage: int = 1) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss for one batch of cached latents (see navwm.train.data for the keys).

        Stage 1: all enabled tasks jointly, the CDiT teacher-forced with ground-truth poses; the
        "action" term is the proposal head's own loss (anchor eqs. 3-6, GMM NLL, flow matching of
        the diffusion head, Huber of the regressor).
        Stage 2: the CDiT alone (the backbone and trajectory heads are frozen by the trainer),
        conditioned on the waypoints of the predicted candidate closest to the ground truth
        (`closest_candidate`), so it learns to render from imperfect, model-made trajectories
        (exposure bias, paper 3.6). Without a trajectory head it keeps the ground-truth poses.
        """
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage}")
        cfg = self.config
        wp = batch["waypoints"]  # (B, N, 3)
        b = wp.shape[0]
        with torch.set_grad_enabled(stage == 1 and torch.is_grad_enabled()):
            enc = self.encode(batch["context"], batch["obs"], batch["goal"], batch["goal_mask"], obs_image=batch.get("obs_image"))
        losses: dict[str, torch.Tensor] = {}
        logs: dict[str, float] = {}
        prop, matched = None, None
        unused = None
        if self.trajectory is not None:
            head = self.trajectory
            # Sampled heads get per-sample draws seeded by the sample's own data draws, so DDP
            # ranks and resumed runs see exactly what one uninterrupted process would.
            draws = head.draws(sample_seeds(batch), wp.device) if head.stochastic else {}
            with torch.set_grad_enabled(stage == 1 and torch.is_grad_enabled()):
                prop = self.propose(enc, noise=draws.get("sample_noise"))
            if stage == 1:
                # The heads learn TrajectoryConfig.targets: the expert's poses where the batch has them
                # ("target_waypoints"), else the recorded ones; the world model below keeps the recorded.
                target = batch.get("target_waypoints", wp)
                l_action, head_logs, matched = head.loss(prop, target, noise=draws.get("train_noise"), tau=draws.get("train_tau"))
                losses["action"] = l_action
                logs.update({k: float(v) for k, v in head_logs.items()})
            else:
                matched = closest_candidate(prop["waypoints"].detach(), wp)
        if self.goal_head is not None and stage == 1:
            if "goal_pose" not in batch:
                raise KeyError("NavWM.loss: the goal head needs batch['goal_pose'] and batch['goal_steps'] (a cache sampler older than issue 14?)")
            seen = ~batch["goal_mask"]
            out = self.goal_head(enc.pooled)  # (B, 5)
            if bool(seen.any()):
                tgt = goal_targets(batch["goal_pose"][seen].float(), batch["goal_steps"][seen])
                losses["goal"] = F.smooth_l1_loss(out[seen].float(), tgt, beta=0.5)
            else:  # every goal of the batch masked: no loss, the head stays in the graph (DDP)
                unused = out.sum() * 0.0
        if self.reasoning is not None and stage == 1:
            depth, sem = self.reason(enc, wp)  # (B, N, r, r), (B, N, S, r, r)
            depth_gt, sem_gt = batch["future_depth"], batch["future_semantic"]
            if cfg.reasoning.current_frame:  # frame t's own slot joins the same losses
                d0, s0 = self.reason_current(enc)
                depth, sem = torch.cat([depth, d0[:, None]], 1), torch.cat([sem, s0[:, None]], 1)
                depth_gt = torch.cat([depth_gt, batch["obs_depth"][:, None]], 1)
                sem_gt = torch.cat([sem_gt, batch["obs_semantic"][:, None]], 1)
            l_reason = wp.new_zeros(())
            hd, hs = batch["has_depth"], batch["has_semantic"]
            if bool(hd.any()):
                l_si = scale_invariant_log_loss(depth[hd], depth_gt[hd], lam=cfg.reasoning.si_lambda)
                l_reason = l_reason + cfg.reasoning.lambda_depth * l_si
                logs["depth_si"] = float(l_si.detach())
            if bool(hs.any()):
                l_sem = semantic_loss(sem[hs], sem_gt[hs], cfg.reasoning.semantic_mode)
                l_reason = l_reason + cfg.reasoning.lambda_sem * l_sem
                logs["semantic"] = float(l_sem.detach())
            if bool(hd.any()) or bool(hs.any()):
                losses["reason"] = l_reason
            else:
                # No sample of this batch has labels (e.g. an unlabelled robot dataset): no loss, so
                # a zero gradient for the head, but the head stays in the graph so that DDP ranks
                # with and without labelled samples reduce the same parameters.
                unused = (depth.sum() + sem.sum()) * 0.0 + (unused if unused is not None else 0.0)
        if self.world_model is not None:
            n_idx = batch["fm_frame"]  # (B,) which future frame each sample learns (one per sample)
            ar = torch.arange(b, device=wp.device)
            z1 = batch["future"][ar, n_idx]  # (B, C, h, w)
            pose = wp[ar, n_idx]  # (B, 3) teacher forcing
            if stage == 2 and prop is not None:
                pose = prop["waypoints"].detach()[ar, matched, n_idx]  # (B, 3) the predicted candidate closest to gt
            sp = batch["spacing"]
            rel = pose * torch.stack([sp, sp, torch.ones_like(sp)], -1)  # (B, 3) metres
            z0, tau = batch["fm_noise"], batch["fm_tau"]  # (B, C, h, w), (B,)
            z_tau = tau[:, None, None, None] * z1 + (1 - tau[:, None, None, None]) * z0
            ctx = enc.context if stage == 1 else enc.context.detach()
            prior = None
            if self.has_prior:
                # Stage 1 warps by the recorded depth of frame t (teacher forcing; 0 = no hit = sky);
                # stage 2, like inference, by world reasoning's prediction (exposure bias, paper 3.6).
                # Samples without recorded depth use the prediction in stage 1 too.
                with torch.no_grad():
                    pred_d = enc.prior_depth  # (B, r, r) world reasoning's, made by encode
                    if stage == 1:
                        rec_d = depth_with_sky(batch["obs_depth"].float(), no_hit_is_sky=True)
                        pred_d = torch.where(batch["has_depth"][:, None, None], rec_d, pred_d)
                prior, _ = self.prior(batch["obs_image"], pred_d, rel)
            v = self.velocity(z_tau, tau, rel, ctx, batch["obs"], prior)
            losses["visual"] = ((v - (z1 - z0)) ** 2).mean()
        total = self.uncertainty(losses)
        if unused is not None:
            total = total + unused
        logs.update({k: float(v.detach()) for k, v in losses.items()})
        logs.update(self.uncertainty.as_dict())
        logs["total"] = float(total.detach())
        return total, logs

    # ------------------------------------------------------------------ checkpoints
    def set_anchors(self, anchors: np.ndarray | torch.Tensor) -> None:
        """Install the anchor codebook (K, 2) spacing units; a no-op for models without one
        (no trajectory head, or a baseline head: gmm, diffusion, regression)."""
        if self.trajectory is None or self.trajectory.anchors is None:
            return
        a = torch.as_tensor(np.asarray(anchors), dtype=torch.float32)
        if a.shape != self.trajectory.anchors.shape:
            raise ValueError(f"anchor codebook must be {tuple(self.trajectory.anchors.shape)}, got {tuple(a.shape)}")
        self.trajectory.anchors.copy_(a)

    def save_pretrained(self, path: str | os.PathLike, extra: dict | None = None, dtype: torch.dtype | None = None) -> Path:
        """Write `path/` = config.json, model.safetensors, anchors.json, normalization.json (atomically).

        `dtype=torch.float16` stores floating weights in half precision (a shipped checkpoint at half
        the size); `from_pretrained` casts them back into the float32 model.
        """

        def write(tmp: Path) -> None:
            (tmp / CONFIG_NAME).write_text(self.config.to_json())
            state = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
            if dtype is not None:
                state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
            save_file(state, str(tmp / WEIGHTS_NAME), metadata={"format": "pt", "type": "navwm"})
            anchors = self.trajectory.anchors.tolist() if self.trajectory is not None and self.trajectory.anchors is not None else None
            (tmp / ANCHORS_NAME).write_text(json.dumps({"anchors_spacing_units": anchors}, indent=1))
            stats = {"latent_scaling_factor": self.config.vae.scaling_factor, "metric_waypoint_spacing": self.config.frames.spacing, **(extra or {})}
            (tmp / STATS_NAME).write_text(json.dumps(stats, indent=1, sort_keys=True))

        return atomic_directory(path, write)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str = "cpu") -> "NavWM":
        """Rebuild from `config.json` and load `model.safetensors` strictly (nothing is unpickled)."""
        path = Path(path)
        if not path.is_dir():
            raise CheckpointError(f"checkpoint folder {path} does not exist")
        cfg_file, w_file = path / CONFIG_NAME, path / WEIGHTS_NAME
        for f in (cfg_file, w_file):
            if not f.is_file():
                raise CheckpointError(f"checkpoint {path} lacks {f.name}")
        try:
            cfg = NavWMConfig.from_dict(json.loads(cfg_file.read_text()), source=str(cfg_file))
        except (ValueError, json.JSONDecodeError) as e:
            raise CheckpointError(f"{cfg_file}: {e}") from e
        model = cls(cfg)
        try:
            state = load_file(str(w_file), device=map_location)
        except Exception as e:  # safetensors raises its own error types for corrupt files
            raise CheckpointError(f"{w_file}: cannot read weights ({e})") from e
        own = model.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        wrong = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
        if missing or unexpected or wrong:
            parts = []
            if missing:
                parts.append(f"missing keys {missing[:5]}{' ...' if len(missing) > 5 else ''}")
            if unexpected:
                parts.append(f"unexpected keys {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
            if wrong:
                parts.append("wrong shapes " + ", ".join(f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}" for k in wrong[:5]))
            raise CheckpointError(f"{w_file} does not match {cfg_file}: " + "; ".join(parts))
        model.load_state_dict(state, strict=True)
        return model.eval()


def sample_seeds(batch: dict[str, torch.Tensor]) -> list[int]:
    """One 63-bit seed per sample (B ints), a hash of the sample's own flow-matching draws.

    The data sources draw `fm_noise` / `fm_tau` from (seed, epoch, index), so the hash is a function
    of the sample, never of the rank, the batch it lands in or the process's RNG state.
    """
    for key in ("fm_noise", "fm_tau"):
        if key not in batch:
            raise ValueError(f"a sampled proposal head needs the batch key {key!r} (see navwm.train.data) to seed its draws")
    noise = batch["fm_noise"].detach().float().cpu().flatten(1).numpy()
    tau = batch["fm_tau"].detach().float().cpu().numpy()
    return [int.from_bytes(hashlib.blake2b(n.tobytes() + t.tobytes(), digest_size=8).digest(), "little") >> 1 for n, t in zip(noise, tau)]


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Parameter counts per top-level part (and total)."""
    out = {name: sum(p.numel() for p in child.parameters()) for name, child in model.named_children()}
    out["total"] = sum(p.numel() for p in model.parameters())
    return out
