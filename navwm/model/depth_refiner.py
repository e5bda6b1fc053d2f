"""Depth refiner: world reasoning's current-frame depth at the frame's own resolution (issue 13).

The world model's geometric prior warps the current frame by the depth world reasoning predicts for
it (navwm.model.warp). That depth comes from the world tokens (the VAE's 16 x 16 latents) at the
reasoning maps' 32 x 32, and it is where the prior loses most against the recorded depth: at t+4 the
warp by the recorded depth is 22.5 dB on seen test scenes, by the predicted one 20.6 (docs/results.md).
On the unseen forest the coarse map is a generic blob, without the trunks or the sky between them.
The refiner reads the current frame's pixels beside the coarse map and predicts the inverse depth at
64 x 64:

    q_c  = 1 / depth_coarse        (B, r, r), 0 at the sky (and where invalid)
    x    = [frame ; up(q_c) ; up(sky_c)]   (B, 5, H, W)  bilinear / nearest up-sampling
    q, s = q_up + delta, sky logit  = CNN(x)  (dilated residual blocks, full resolution)
    depth = 1 / q, +inf where s > 0 or q <= 0

Inverse depth because a plane's is affine in the image (the floor, walls at grazing angles), the
sky is its 0, and near surfaces (the ones a motion moves most) weigh most in an L1 on it. The
output layer starts at zero, so an untrained refiner returns the up-sampled coarse map.

Trained (navwm.train.depth_refiner, `navwm-train-depth-refiner`) on the recorded depth of training
scenes outside the validation carve, with the shipped NavWM frozen (the coarse map is its own
prediction, as at inference). Saved as `config.json` (type tag "navwm-depth-refiner") +
`model.safetensors` (+ `metrics.json`) in a checkpoint's `depth_refiner/` folder; `Predictor`
attaches it when present (`NavWM.encode` then gives `Encoded.warp_depth`).

Letters: B batch, H x W frame, r coarse side, C channels.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from navwm.model.folder import load_folder, save_folder, tagged_config_from_dict, tagged_config_json
from navwm.model.warp import inverse_depth

REFINER_TYPE = "navwm-depth-refiner"
REFINER_VERSION = 1


class DepthRefinerError(RuntimeError):
    """A depth-refiner folder is missing, malformed, or does not match its config."""


@dataclass
class DepthRefinerConfig:
    image_size: int = 64
    coarse_size: int = 32  # world reasoning's map side (reasoning_size)
    channels: int = 32
    blocks: int = 4  # residual blocks, dilations cycling 1, 2, 4, 1, ...

    def __post_init__(self):
        if self.channels < 1 or self.blocks < 1:
            raise ValueError(f"DepthRefinerConfig: channels and blocks must be positive, got {self.channels}, {self.blocks}")
        if self.coarse_size < 1 or self.image_size % self.coarse_size:
            raise ValueError(f"DepthRefinerConfig: image_size {self.image_size} must be a whole multiple of coarse_size {self.coarse_size}")

    def to_json(self) -> str:
        return tagged_config_json(self, REFINER_TYPE, REFINER_VERSION)

    @classmethod
    def from_dict(cls, d: dict, source: str = "depth refiner config") -> "DepthRefinerConfig":
        return tagged_config_from_dict(cls, d, REFINER_TYPE, REFINER_VERSION, "depth-refiner", source)


DILATIONS = (1, 2, 4, 1)


def dilated_blocks(channels: int, count: int) -> nn.ModuleList:
    """`count` residual blocks (GELU, 3 x 3 conv dilated by DILATIONS in turn, GELU, 3 x 3 conv) at
    full resolution, applied as x = x + block(x): the trunk of the depth and frame refiners."""
    c = channels
    return nn.ModuleList(
        nn.Sequential(nn.GELU(), nn.Conv2d(c, c, 3, padding=d, dilation=d), nn.GELU(), nn.Conv2d(c, c, 3, padding=1))
        for d in (DILATIONS[i % len(DILATIONS)] for i in range(count))
    )


def upsample_coarse(coarse_q: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """A coarse inverse-depth map (B, r, r), 0 = sky, at `size`: (bilinear inverse depth (B, 1, H, W),
    nearest sky mask (B, 1, H, W) float): the refiner's input, and the baseline it is scored against."""
    q_up = F.interpolate(coarse_q[:, None].float(), size=size, mode="bilinear", align_corners=False)
    sky = F.interpolate((coarse_q == 0).float()[:, None], size=size, mode="nearest")
    return q_up, sky


class DepthRefiner(nn.Module):
    def __init__(self, config: DepthRefinerConfig):
        super().__init__()
        self.config = config
        c = config.channels
        self.inp = nn.Conv2d(5, c, 3, padding=1)
        self.blocks = dilated_blocks(c, config.blocks)
        self.out = nn.Conv2d(c, 2, 3, padding=1)
        nn.init.zeros_(self.out.weight)  # untrained: the up-sampled coarse map itself
        nn.init.zeros_(self.out.bias)

    def forward(self, image: torch.Tensor, coarse_q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """image (B, 3, H, W) in [0, 1], coarse inverse depth (B, r', r') (0 = sky) -> inverse depth
        (B, H, W) >= 0 and sky logits (B, H, W). Any size whose frame is a whole multiple of the coarse
        map (training crops included)."""
        if image.ndim != 4 or image.shape[1] != 3 or coarse_q.ndim != 3 or coarse_q.shape[0] != image.shape[0]:
            raise ValueError(f"DepthRefiner: need image (B, 3, H, W) and coarse inverse depth (B, r, r), got {tuple(image.shape)}, {tuple(coarse_q.shape)}")
        size = image.shape[-2:]
        if size[0] % coarse_q.shape[-2] or size[1] % coarse_q.shape[-1]:
            raise ValueError(f"DepthRefiner: frame {tuple(size)} is not a whole multiple of the coarse map {tuple(coarse_q.shape[-2:])}")
        q_up, sky_c = upsample_coarse(coarse_q, size)
        x = self.inp(torch.cat([image.to(q_up.dtype) * 2.0 - 1.0, q_up, sky_c], 1))
        for b in self.blocks:
            x = x + b(x)
        o = self.out(F.gelu(x))
        q = (q_up + o[:, :1]).clamp_min(0.0)[:, 0]
        sky_logit = o[:, 1] + 6.0 * (sky_c[:, 0] - 0.5)  # starts at the coarse map's sky
        return q, sky_logit

    @torch.no_grad()
    def refine(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """image (B, 3, H, W) in [0, 1], world reasoning's depth (B, r, r) metres (+inf = sky; NaN / <= 0
        are read as sky-like 0 inverse depth) -> depth (B, H, W) metres, +inf at the sky, every value
        finite > 0 or +inf (never NaN)."""
        s, r = self.config.image_size, self.config.coarse_size
        if tuple(image.shape[1:]) != (3, s, s) or tuple(depth.shape[1:]) != (r, r) or depth.shape[0] != image.shape[0]:
            raise ValueError(f"DepthRefiner.refine: need image (B, 3, {s}, {s}) and depth (B, {r}, {r}), got {tuple(image.shape)}, {tuple(depth.shape)}")
        q, sky = self(image.float(), inverse_depth(depth))
        q, sky = q.float(), sky.float()
        return torch.where((sky > 0) | (q <= 0), torch.full_like(q, float("inf")), 1.0 / q.clamp_min(1e-6))

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, path: str | os.PathLike, metrics: dict | None = None, dtype: torch.dtype | None = None) -> Path:
        """Write `path/` = config.json, model.safetensors, metrics.json, atomically (navwm.model.folder)."""
        return save_folder(path, self, self.config.to_json(), REFINER_TYPE, metrics, dtype)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str = "cpu") -> "DepthRefiner":
        return load_folder(path, "depth refiner", DepthRefinerError, lambda d, src: DepthRefinerConfig.from_dict(d, source=src), cls, map_location)


def refiner_loss(q: torch.Tensor, sky_logit: torch.Tensor, target_q: torch.Tensor, sky_weight: float = 0.1) -> tuple[torch.Tensor, dict[str, float]]:
    """q, sky_logit (B, H, W) from the refiner, target_q (B, H, W) the recorded inverse depth (0 = sky /
    no hit) -> L1 on q where the target has a surface + L1 on q's horizontal and vertical differences
    between surface pixels (keeps silhouettes and planes' slopes) + `sky_weight` x BCE of the sky."""
    fin = (target_q > 0).float()
    l_q = ((q - target_q).abs() * fin).sum() / fin.sum().clamp_min(1.0)
    mx, my = fin[..., 1:] * fin[..., :-1], fin[..., 1:, :] * fin[..., :-1, :]
    dxq, dxt = q[..., 1:] - q[..., :-1], target_q[..., 1:] - target_q[..., :-1]
    dyq, dyt = q[..., 1:, :] - q[..., :-1, :], target_q[..., 1:, :] - target_q[..., :-1, :]
    l_g = ((dxq - dxt).abs() * mx).sum() / mx.sum().clamp_min(1.0) + ((dyq - dyt).abs() * my).sum() / my.sum().clamp_min(1.0)
    l_s = F.binary_cross_entropy_with_logits(sky_logit, 1.0 - fin)
    loss = l_q + l_g + sky_weight * l_s
    return loss, {"inv_l1": float(l_q.detach()), "grad_l1": float(l_g.detach()), "sky_bce": float(l_s.detach())}
