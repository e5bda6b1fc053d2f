"""NavWM model configuration: one validated dataclass per component, composed into `NavWMConfig`.

The whole config travels inside every checkpoint as `config.json` (with a `type` tag and a
`version`), and `NavWM.from_pretrained` rebuilds the model from it. Presets:

    tiny     tests: trains in seconds
    default  the shipped CPU model: 64x64 frames, 16x16x4 latents, a few million parameters
    paper    256x256 frames, ~1.5B parameters (builds on the meta device; see bench/params.py)
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from navwm.constants import GOAL_OFFSET_MAX, LEGACY_GOAL_OFFSET_MAX, NUM_SEMANTIC_CLASSES
from navwm.model.cdit import CDiTConfig
from navwm.model.mamba import MambaConfig
from navwm.model.vae import VAEConfig

CONFIG_TYPE = "navwm"
CONFIG_VERSION = 1

# Trajectory proposal heads (navwm.model.heads / navwm.model.proposals). "anchor" is the paper's
# (3.4); the others are the Table 1/4 baselines, trained through the same loop and data.
PROPOSAL_HEADS = ("anchor", "gmm", "diffusion", "regression")
TRAJECTORY_TARGETS = ("executed", "expert")  # TrajectoryConfig.targets


@dataclass
class FrameConfig:
    """Observation geometry the model was trained for (used to build the camera ray field)."""

    image_size: int = 64
    hfov_deg: float = 90.0
    camera_height: float = 0.5  # metres
    context: int = 4  # M past frames
    horizon: int = 4  # N future frames
    spacing: float = 0.25  # default metric_waypoint_spacing, metres per waypoint unit
    # Training goals lie g - t in [goal_offset_min, goal_offset_max] frames ahead (0 for the minimum:
    # the horizon N), clipped to the trajectory's end; the maximum covers the rollout episodes.
    goal_offset_min: int = 0
    goal_offset_max: int = GOAL_OFFSET_MAX
    # Near goals (issue 14): this share of training goals is drawn from [min, goal_near_max] instead: with
    # the goal inside the horizon the waypoints are fixed by it, which teaches goal-relative control.
    goal_near_share: float = 0.0
    goal_near_max: int = 12

    @property
    def goal_offset(self) -> tuple[int, int]:
        """(lo, hi) inclusive range of training goal offsets g - t, in frames."""
        return (self.goal_offset_min or self.horizon, self.goal_offset_max)

    def __post_init__(self):
        if self.image_size <= 0 or self.image_size % 8:
            raise ValueError(f"image_size must be a positive multiple of 8, got {self.image_size}")
        if not 0 < self.hfov_deg < 180:
            raise ValueError(f"hfov_deg must lie in (0, 180), got {self.hfov_deg}")
        if self.context < 1 or self.horizon < 1:
            raise ValueError(f"context and horizon must be >= 1, got {self.context}, {self.horizon}")
        if self.spacing <= 0:
            raise ValueError(f"spacing must be positive, got {self.spacing}")
        if not 0.0 <= self.goal_near_share <= 1.0 or self.goal_near_max < 1:
            raise ValueError(f"goal_near_share must be in [0, 1] and goal_near_max >= 1, got {self.goal_near_share}, {self.goal_near_max}")
        lo, hi = self.goal_offset
        if self.goal_offset_min < 0 or hi < lo:
            raise ValueError(f"goal offsets need 0 <= goal_offset_min and goal_offset_max >= the minimum ({lo}: "
                             f"goal_offset_min, 0 meaning the horizon), got {self.goal_offset_min}, {self.goal_offset_max}")


GOAL_FUSIONS = ("late", "early")


@dataclass
class BackboneConfig:
    """Latent world tokens + frame tokens -> bidirectional Mamba -> attentional pooling (paper 3.2)."""

    d_model: int = 256
    n_layers: int = 4
    patch_size: int = 4  # on the VAE latent grid: 16x16 latents / 4 -> 16 tokens per frame
    num_world_tokens: int = 16
    num_pool_tokens: int = 16  # H in the paper
    pool_heads: int = 4
    mamba: MambaConfig = field(default_factory=lambda: MambaConfig(d_model=256))
    # How the goal frame enters the sequence (issue 14). "late": its own patch tokens, like every other
    # frame (the paper's layout); "early": ViNT's early fusion, the goal's tokens come from a small
    # CNN over the current and goal latents stacked channel-wise, so every goal token compares the two
    # frames at its place. Measured with "late": the proposals did not read the goal at all (the same
    # top-1 candidate under another sample's goal on 100 % of samples). "late" keeps older checkpoints loadable.
    goal_fusion: str = "late"
    goal_fusion_channels: int = 64

    def __post_init__(self):
        if isinstance(self.mamba, dict):
            self.mamba = MambaConfig(**self.mamba)
        if self.goal_fusion not in GOAL_FUSIONS:
            raise ValueError(f"backbone goal_fusion must be one of {GOAL_FUSIONS}, got {self.goal_fusion!r}")
        if self.mamba.d_model != self.d_model:
            raise ValueError(f"backbone d_model {self.d_model} != mamba d_model {self.mamba.d_model}")
        for name in ("n_layers", "patch_size", "num_world_tokens", "num_pool_tokens", "pool_heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"backbone {name} must be >= 1, got {getattr(self, name)}")


@dataclass
class ReasoningConfig:
    """Latent world reasoning (paper 3.3): depth (eq. 1) + semantics for frames t+1..t+N."""

    enabled: bool = True
    channels: int = 64
    num_upsamples: int = 3  # 4x4 world-token grid -> 32x32 maps
    semantic_mode: str = "classes"  # "classes" (exact benchmark labels, CE) | "features" (SAM-like, MSE)
    semantic_channels: int = NUM_SEMANTIC_CLASSES
    si_lambda: float = 0.5
    lambda_depth: float = 1.0
    lambda_sem: float = 1.0
    # Also predict the depth / semantics of the CURRENT frame t (one more decoder slot, pose 0): the
    # world model's geometric prior warps the current frame by this depth at inference and in stage 2
    # (issue 13). False keeps checkpoints written before this field loadable; the presets turn it on.
    current_frame: bool = False

    def __post_init__(self):
        if self.semantic_mode not in ("classes", "features"):
            raise ValueError(f"semantic_mode must be 'classes' or 'features', got {self.semantic_mode!r}")
        if not 0.0 <= self.si_lambda <= 1.0:
            raise ValueError(f"si_lambda must lie in [0, 1], got {self.si_lambda}")


@dataclass
class TrajectoryConfig:
    """Trajectory proposal (paper 3.4) and the baseline heads it is compared against (Tables 1, 4).

    head         "anchor"      the paper's anchor codebook + intent / control / target-conditioned MLP
                               (eqs. 3-6); the only head with an anchor codebook
                 "gmm"         K-component Gaussian mixture over the whole trajectory, NLL-trained
                               (Table 4 "GMM"); candidates = component means, probs = weights
                 "diffusion"   NoMaD-like conditional flow-matching denoiser; K candidates sampled
                               with `diffusion_steps` Euler steps; probs uniform (Table 4 "Diffusion")
                 "regression"  GNM/ViNT-like single deterministic trajectory, Huber loss; K must be 1
    num_anchors  K: anchors (anchor), mixture components (gmm), sampled candidates (diffusion), 1
                 (regression). The name stays for checkpoint compatibility.

    The paper's baselines are this config plus module ablations (see `navwm-train --baseline`):
    ViNT-like = regression head without world reasoning and world model; NoMaD-like = diffusion
    head without world reasoning and world model; GMM = gmm head inside the full NavWM, so Table 4
    can compare it with and without world-model planning. Fields after `huber_delta` were added
    with the baseline heads; their defaults keep older config.json files loading unchanged.
    """

    enabled: bool = True
    head: str = "anchor"
    num_anchors: int = 8  # K
    hidden: int = 256
    lambda_traj: float = 1.0
    huber_delta: float = 1.0
    gmm_min_std: float = 0.05  # std clamp of every mixture dimension (spacing units for x, y)
    gmm_max_std: float = 10.0
    diffusion_steps: int = 10  # Euler steps when sampling candidates (NoMaD samples with 10 too)
    diffusion_layers: int = 3  # FiLM residual blocks of the denoiser
    # Anchor head: add a learned embedding per anchor to the scene summary. Without it the anchor
    # reaches the intent MLP only as 2 coordinates beside `hidden` scene features, and the intent
    # head could not even learn the prior over anchors (measured: CE stayed at ln K). False keeps
    # checkpoints written before this field loadable; the presets turn it on.
    anchor_embedding: bool = False
    # Goal head (issue 14), ViNT's temporal-distance head widened to the goal's relative pose: from the
    # pooled scene tokens, predict where the goal frame lies (x, y in the robot frame, its heading) and
    # how many steps ahead it is. Without it the proposals ignored the goal image (measured: with
    # another sample's goal the top-1 candidate was the same on 100 % of samples, ATE unchanged), because
    # 4 future waypoints are mostly predictable from the current view alone. False keeps older checkpoints loadable.
    goal_head: bool = False
    # What the proposal heads learn to predict (issue 14). "executed": the recorded poses t+1..t+N, what
    # the noisy driver did (heading noise, a drifting bias, speed jitter: a 4-step future the inputs
    # barely determine; measured: every shipped policy collapsed onto the mean trajectory). "expert":
    # the privileged expert's next N poses from pose t along the drive's planned path (the
    # generator's expert.npz, navwm.robot.expert.relabel_poses), DAgger-style relabelling. The world
    # model and world reasoning keep the recorded poses either way: the recorded future frames are
    # what they render. "executed" keeps older checkpoints loadable.
    targets: str = "executed"

    def __post_init__(self):
        if self.targets not in TRAJECTORY_TARGETS:
            raise ValueError(f"trajectory targets must be one of {TRAJECTORY_TARGETS}, got {self.targets!r}")
        if self.head not in PROPOSAL_HEADS:
            raise ValueError(f"trajectory head must be one of {PROPOSAL_HEADS}, got {self.head!r}")
        if self.num_anchors < 1:
            raise ValueError(f"num_anchors must be >= 1, got {self.num_anchors}")
        if self.head == "regression" and self.num_anchors != 1:
            raise ValueError(f"the regression head predicts one trajectory: num_anchors must be 1, got {self.num_anchors}")
        if self.hidden < 1:
            raise ValueError(f"trajectory hidden must be >= 1, got {self.hidden}")
        if self.huber_delta <= 0 or self.lambda_traj < 0:
            raise ValueError(f"need huber_delta > 0 and lambda_traj >= 0, got {self.huber_delta}, {self.lambda_traj}")
        if not 0 < self.gmm_min_std < self.gmm_max_std:
            raise ValueError(f"need 0 < gmm_min_std < gmm_max_std, got {self.gmm_min_std}, {self.gmm_max_std}")
        if self.diffusion_steps < 1 or self.diffusion_layers < 1:
            raise ValueError(f"diffusion_steps and diffusion_layers must be >= 1, got {self.diffusion_steps}, {self.diffusion_layers}")


WORLD_MODEL_PRIORS = ("none", "pixel")
WARP_RESAMPLE = ("bicubic", "lanczos", "bicubic_depth", "lanczos_depth")  # navwm.model.warp.backward_sample modes


def prior_cond_channels(prior: str, latent_channels: int) -> int:
    """Pixel-aligned conditioning channels of the CDiT for a geometric prior (navwm.model.navwm.NavWM.prior):
    "none": the current frame's latent (C); "pixel": that, the latent of the current frame warped to
    the target pose (C), the visible share of each latent cell (1) and the backward flow (2)."""
    if prior not in WORLD_MODEL_PRIORS:
        raise ValueError(f"world_model.prior must be one of {WORLD_MODEL_PRIORS}, got {prior!r}")
    return latent_channels if prior == "none" else 2 * latent_channels + 3


@dataclass
class WorldModelConfig:
    """CDiT world model trained by rectified flow matching (paper 3.5, eq. 7).

    prior      "none": the CDiT sees the current frame's latent and the pooled ray field only.
               "pixel": the geometric prior of issue 13: the current frame, forward-warped in pixel
               space by its depth (recorded in stage 1, predicted by world reasoning otherwise) to
               each target pose, re-encoded by the VAE, with its visibility mask and flow field,
               pixel-aligned with z_tau (navwm.model.warp). Warping the latent instead was measured
               3 dB worse at t+4 before any learning (docs/results.md, "geometric prior").
    composite  the imagined RGB frame keeps the warped current frame where it is visible and the
               decoded CDiT latent in the holes (feathered): the VAE decoder of this CPU model
               blurs what the warp keeps sharp. Only with prior "pixel".
    resample   how the prior's warp samples the current frame's colours (navwm.model.warp
               `backward_sample` modes): "bicubic" (the first issue-13 models), "lanczos", or the
               depth-aware "bicubic_depth" / "lanczos_depth", whose taps count only where their depth
               agrees with the sampled point's within `resample_tolerance` (relative), so a silhouette
               is not blended with what lies behind it. An inference-time choice: the CDiT sees the
               re-encoded warp, and the frames a user sees keep the warp where it is visible.
    guided_depth  up-sample world reasoning's coarse depth to the frame by joint bilateral filtering
               guided by the frame's colours (navwm.model.warp.guided_upsample_depth), so its
               silhouettes sit on the frame's edges, instead of nearest up-sampling.
               The shipped checkpoints keep "bicubic" and no guide: measured in docs/history.md, eighteenth
               stop (with the coarse depth the depth-aware taps sharpen like an unsharp mask; with the depth
               refiner's depth they sharpen the right edges but cost ~4 ms a frame, over issue 15's plan budget).
    Fields after `sample_steps` were added with issue 13; their defaults load older checkpoints.
    """

    enabled: bool = True
    cdit: CDiTConfig = field(default_factory=lambda: CDiTConfig(cond_channels=4))
    sample_steps: int = 4  # Euler steps at inference
    prior: str = "none"
    composite: bool = False
    resample: str = "bicubic"
    resample_tolerance: float = 0.1
    guided_depth: bool = False

    def __post_init__(self):
        if isinstance(self.cdit, dict):
            self.cdit = CDiTConfig(**self.cdit)
        if self.sample_steps < 1:
            raise ValueError(f"sample_steps must be >= 1, got {self.sample_steps}")
        if self.prior not in WORLD_MODEL_PRIORS:
            raise ValueError(f"world_model.prior must be one of {WORLD_MODEL_PRIORS}, got {self.prior!r}")
        if self.resample not in WARP_RESAMPLE:
            raise ValueError(f"world_model.resample must be one of {WARP_RESAMPLE}, got {self.resample!r}")
        if not (0.0 < float(self.resample_tolerance) < 1.0):
            raise ValueError(f"world_model.resample_tolerance must lie in (0, 1), got {self.resample_tolerance!r}")
        if self.composite and self.prior == "none":
            raise ValueError("world_model.composite needs a geometric prior (prior 'pixel') to composite with")


@dataclass
class NavWMConfig:
    frames: FrameConfig = field(default_factory=FrameConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    reasoning: ReasoningConfig = field(default_factory=ReasoningConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    name: str = "default"

    def __post_init__(self):
        for f, cls in (("frames", FrameConfig), ("vae", VAEConfig), ("backbone", BackboneConfig), ("reasoning", ReasoningConfig), ("trajectory", TrajectoryConfig), ("world_model", WorldModelConfig)):
            v = getattr(self, f)
            if isinstance(v, dict):
                setattr(self, f, cls(**v))
        down = self.vae.downsample_factor
        lat = self.frames.image_size // down
        if lat % self.backbone.patch_size:
            raise ValueError(f"latent size {lat} is not divisible by backbone patch_size {self.backbone.patch_size}")
        cd = self.world_model.cdit
        if cd.latent_size != lat or cd.latent_channels != self.vae.latent_channels:
            raise ValueError(
                f"CDiT expects {cd.latent_channels}x{cd.latent_size}^2 latents but the VAE makes "
                f"{self.vae.latent_channels}x{lat}^2 at image_size {self.frames.image_size}"
            )
        wm = self.world_model
        if wm.prior == "none" and cd.cond_channels not in (0, self.vae.latent_channels):
            raise ValueError(f"CDiT cond_channels must be 0 or the latent channels {self.vae.latent_channels}, got {cd.cond_channels}")
        if wm.enabled and wm.prior != "none":
            want = prior_cond_channels(wm.prior, self.vae.latent_channels)
            if cd.cond_channels != want:
                raise ValueError(f"world_model.prior {wm.prior!r} needs CDiT cond_channels {want}, got {cd.cond_channels}")
            if not (self.reasoning.enabled and self.reasoning.current_frame):
                raise ValueError(f"world_model.prior {wm.prior!r} warps by the current frame's predicted depth: it needs "
                                 "reasoning.enabled and reasoning.current_frame")
        if cd.context_dim != self.backbone.d_model:
            raise ValueError(f"CDiT context_dim {cd.context_dim} must equal backbone d_model {self.backbone.d_model}")
        if not (self.trajectory.enabled or self.world_model.enabled or self.reasoning.enabled):
            raise ValueError("at least one of reasoning / trajectory / world_model must be enabled")

    @property
    def latent_size(self) -> int:
        return self.frames.image_size // self.vae.downsample_factor

    @property
    def reasoning_size(self) -> int:
        """Side r of the depth / semantic maps world reasoning predicts (and is trained on): the
        sqrt(W) x sqrt(W) world-token grid upsampled `reasoning.num_upsamples` times by 2."""
        return int(round(self.backbone.num_world_tokens**0.5)) * 2**self.reasoning.num_upsamples

    def to_dict(self) -> dict[str, Any]:
        return {"type": CONFIG_TYPE, "version": CONFIG_VERSION, **dataclasses.asdict(self)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config") -> "NavWMConfig":
        d = dict(d)
        if d.pop("type", None) != CONFIG_TYPE:
            raise ValueError(f"{source}: not a NavWM config (type tag must be {CONFIG_TYPE!r})")
        version = d.pop("version", None)
        if version != CONFIG_VERSION:
            raise ValueError(f"{source}: config version {version} is not supported (expected {CONFIG_VERSION})")
        if isinstance(d.get("frames"), dict) and "goal_offset_max" not in d["frames"]:
            # Written before the field existed: that checkpoint was trained with the old goal range.
            d["frames"] = {**d["frames"], "goal_offset_max": LEGACY_GOAL_OFFSET_MAX}
        try:
            return cls(**d)
        except TypeError as e:
            raise ValueError(f"{source}: {e}") from e


def preset(name: str, **overrides: Any) -> NavWMConfig:
    """Named model sizes. `overrides` replace top-level sub-configs (e.g. reasoning=ReasoningConfig(enabled=False))."""
    if name == "tiny":
        cfg = NavWMConfig(
            name="tiny",
            frames=FrameConfig(image_size=32, context=2, horizon=2),
            vae=VAEConfig(base_channels=8, channel_mults=(1, 2), latent_channels=4),
            backbone=BackboneConfig(d_model=32, n_layers=1, patch_size=4, num_world_tokens=4, num_pool_tokens=4, pool_heads=2, mamba=MambaConfig(d_model=32, d_state=8, headdim=16, chunk_size=16)),
            reasoning=ReasoningConfig(channels=16, num_upsamples=2, current_frame=True),
            trajectory=TrajectoryConfig(num_anchors=4, hidden=32, anchor_embedding=True),
            world_model=WorldModelConfig(cdit=CDiTConfig(latent_channels=4, latent_size=8, patch_size=2, d_model=32, depth=1, num_heads=2, context_dim=32, ray_grid=4, time_freq_dim=32,
                                                         cond_channels=prior_cond_channels("pixel", 4)), sample_steps=2, prior="pixel", composite=True),
        )
    elif name == "default":
        cfg = NavWMConfig(name="default", reasoning=ReasoningConfig(current_frame=True), trajectory=TrajectoryConfig(anchor_embedding=True),
                          world_model=WorldModelConfig(cdit=CDiTConfig(cond_channels=prior_cond_channels("pixel", 4)), prior="pixel", composite=True,
                                                       sample_steps=1))
    elif name == "paper":
        cfg = NavWMConfig(
            name="paper",
            frames=FrameConfig(image_size=256),
            vae=VAEConfig(base_channels=128, channel_mults=(1, 2, 4), latent_channels=4),
            backbone=BackboneConfig(d_model=1024, n_layers=24, patch_size=2, num_world_tokens=64, num_pool_tokens=64, pool_heads=16, mamba=MambaConfig(d_model=1024, d_state=64, headdim=64)),
            reasoning=ReasoningConfig(channels=256, num_upsamples=4, current_frame=True),
            trajectory=TrajectoryConfig(hidden=1024, anchor_embedding=True),
            world_model=WorldModelConfig(cdit=CDiTConfig(latent_channels=4, latent_size=32, patch_size=2, d_model=1152, depth=28, num_heads=16, mlp_ratio=4.0, context_dim=1024, ray_grid=16,
                                                         time_freq_dim=256, cond_channels=prior_cond_channels("pixel", 4)), prior="pixel", composite=True),
        )
    else:
        raise ValueError(f"unknown preset {name!r}; choose from tiny, default, paper")
    if overrides:
        if "world_model" not in overrides:
            r = overrides.get("reasoning", cfg.reasoning)
            if not (r.enabled and r.current_frame):  # nothing predicts the depth the prior warps by
                overrides = {**overrides, "world_model": without_prior(cfg.world_model, cfg.vae.latent_channels)}
        cfg = dataclasses.replace(cfg, **overrides)
    return cfg


def without_prior(wm: WorldModelConfig, latent_channels: int) -> WorldModelConfig:
    """The world model without the geometric prior (what a model without world reasoning can have:
    nothing predicts the depth to warp by); the CDiT keeps the current frame's latent."""
    return dataclasses.replace(wm, prior="none", composite=False, cdit=dataclasses.replace(wm.cdit, cond_channels=latent_channels))
