"""Frame refiner: the detail an imagined frame loses to resampling and to the decoder (issue 13).

A frame the user sees is the current frame warped to the candidate's pose by the refined depth
(navwm.model.warp, bicubic), with the decoded CDiT latents in the warp's holes (`composite`). Two
things take its detail. The warp samples the current frame at sub-pixel positions, and a bicubic
kernel at a fractional phase is a low-pass filter: with the recorded depth the warp keeps 0.63 of
the real future's image-gradient energy. And the holes are the VAE's decoding of a 16 x 16 latent, at
0.07. An unsharp mask puts the energy back everywhere, as much off the future's edges as on them
(docs/history.md, eighteenth stop). The refiner learns where it belongs: it reads the shown frame with
the warp's visibility and depth at the candidate's pose, and adds a residual:

    x    = [shown*2-1 ; visible ; q_t ; hole edge]  (P, 6, H, W)   q_t = 1 / depth at the target pose
                                                                    (0 at the sky and in holes)
    r    = CNN(x)                                    dilated residual blocks at half resolution (each
                                                     2 x 2 pixels folded into channels, unfolded at
                                                     the end), then a binomial 3 x 3: (P, 3, H, W)
    out  = clamp(shown + r, 0, 1)

Trained with L1 on pixels plus L1 between local gradient energies (`frame_refiner_loss`): a pixel or
gradient L1 alone is met by a blur where an edge's place is uncertain, and the energy term asks each
5 x 5 neighbourhood for the real frame's amount of detail wherever in it the edge lies. Four output
heads were compared side by side (`FrameRefinerConfig.mode`; docs/history.md, nineteenth stop):

    residual_smooth  (shipped) the residual above
    residual         without the binomial: it met the sharpness figure by printing a 2 x 2 checkerboard
                     on flat floors (the unfolding's own period)
    sharpen          per-pixel gains in [-1, 2] of the shown frame's own detail bands (shown - G_0.7,
                     G_0.7 - G_1.4; the gains bilinearly up-sampled): it can draw nothing of its own,
                     but it cost 0.2 dB at t+4 and softened the unseen forest's foliage below 0.7
    hybrid           gains in [0, 2] plus a smooth half-resolution residual: its added detail landed
                     1.7x more on the real edges than off them, against 2.2x for residual_smooth

The visibility and the depth tell it where a pixel came from (a bicubic sample of the current frame,
a silhouette, a disocclusion the decoder filled), which an unsharp mask cannot know. The output layer
starts at zero, so an untrained refiner returns the shown frame.

Trained (navwm.train.frame_refiner, `navwm-train-frame-refiner`) on the shipped NavWM's own imagined
frames of training scenes outside the validation carve, conditioned on the recorded path, against the
real future frames, with the model frozen. It runs once per shown frame, after compositing
(`Predictor.render_imagined`); nothing the planner scores by latents reads it. Saved as `config.json`
(type tag "navwm-frame-refiner") + `model.safetensors` (+ `metrics.json`) in a checkpoint's
`frame_refiner/` folder; `Predictor.attach_planning` attaches it when present.

Letters: P frames, H x W frame, C channels.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from navwm.model.depth_refiner import dilated_blocks
from navwm.model.folder import load_folder, save_folder, tagged_config_from_dict, tagged_config_json
from navwm.model.warp import inverse_depth

FRAME_REFINER_TYPE = "navwm-frame-refiner"
FRAME_REFINER_VERSION = 1
IN_CHANNELS = 6
MODES = ("residual_smooth", "residual", "sharpen", "hybrid")
BAND_SIGMAS = (0.7, 1.4)  # pixels: the detail bands "sharpen" / "hybrid" scale, shown - G(0.7) and G(0.7) - G(1.4)
GAIN_RANGE = (-1.0, 2.0)  # a band's gain: -1 removes it, 0 keeps the frame, 2 triples it


class FrameRefinerError(RuntimeError):
    """A frame-refiner folder is missing, malformed, or does not match its config."""


@dataclass
class FrameRefinerConfig:
    image_size: int = 64
    channels: int = 32
    blocks: int = 4  # residual blocks, dilations cycling 1, 2, 4, 1, ...
    scale: int = 2  # the trunk runs at 1 / scale of the frame: pixels folded into channels and back (pixel (un)shuffle)
    mode: str = "residual_smooth"  # the output head (MODES; the module docstring says what each measured)

    def __post_init__(self):
        if self.channels < 1 or self.blocks < 1 or self.image_size < 1 or self.scale < 1:
            raise ValueError(f"FrameRefinerConfig: image_size, channels, blocks and scale must be positive, got "
                             f"{self.image_size}, {self.channels}, {self.blocks}, {self.scale}")  # fmt: skip
        if self.image_size % self.scale:
            raise ValueError(f"FrameRefinerConfig: image_size {self.image_size} must be a whole multiple of scale {self.scale}")
        if self.mode not in MODES:
            raise ValueError(f"FrameRefinerConfig: mode must be one of {MODES}, got {self.mode!r}")

    def to_json(self) -> str:
        return tagged_config_json(self, FRAME_REFINER_TYPE, FRAME_REFINER_VERSION)

    @classmethod
    def from_dict(cls, d: dict, source: str = "frame refiner config") -> "FrameRefinerConfig":
        return tagged_config_from_dict(cls, d, FRAME_REFINER_TYPE, FRAME_REFINER_VERSION, "frame-refiner", source)


def refiner_inputs(shown: torch.Tensor, visible: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """shown (P, 3, H, W) in [0, 1], visible (P, 1, H, W) {0, 1}, depth (P, 1, H, W) metres at the
    target pose (inf = sky, 0 = hole: `Warp.depth`) -> the refiner's input (P, 6, H, W): the frame at
    [-1, 1], the visibility, the inverse depth, and where a hole meets a visible pixel (3 x 3)."""
    v = visible.float()
    edge = F.max_pool2d(v, 3, stride=1, padding=1) - (-F.max_pool2d(-v, 3, stride=1, padding=1))
    return torch.cat([shown.float() * 2.0 - 1.0, v, inverse_depth(depth), edge], 1)


class FrameRefiner(nn.Module):
    def __init__(self, config: FrameRefinerConfig):
        super().__init__()
        self.config = config
        c, f = config.channels, config.scale
        self.inp = nn.Conv2d(IN_CHANNELS * f * f, c, 3, padding=1)
        self.blocks = dilated_blocks(c, config.blocks)
        # "residual(_smooth)": 3 values per pixel, unfolded; "sharpen": one gain per detail band at the
        # trunk's resolution, bilinearly up-sampled (smooth, so the gains cannot draw a pattern of their
        # own); "hybrid": the gains and a smooth residual.
        nb = len(BAND_SIGMAS)
        out_ch = {"sharpen": nb, "hybrid": nb + 3}.get(config.mode, 3 * f * f)
        self.out = nn.Conv2d(c, out_ch, 3, padding=1)
        nn.init.zeros_(self.out.weight)  # untrained: the shown frame itself
        nn.init.zeros_(self.out.bias)
        # Channels-last: oneDNN's convolutions (dilated ones most) run 1.3-1.8x faster so on this CPU
        # (32 frames: 30 against 52 ms at one thread, bfloat16).
        self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (P, 6, H, W) from `refiner_inputs` -> the residual (P, 3, H, W) to add to the shown frame."""
        if x.ndim != 4 or x.shape[1] != IN_CHANNELS:
            raise ValueError(f"FrameRefiner: need inputs (P, {IN_CHANNELS}, H, W) (refiner_inputs), got {tuple(x.shape)}")
        f = self.config.scale
        if x.shape[-2] % f or x.shape[-1] % f:
            raise ValueError(f"FrameRefiner: a frame {tuple(x.shape[-2:])} must be a whole multiple of scale {f}")
        h = self.inp((F.pixel_unshuffle(x, f) if f > 1 else x).contiguous(memory_format=torch.channels_last))
        for b in self.blocks:
            h = h + b(h)
        o = self.out(F.gelu(h))
        mode = self.config.mode
        if mode in ("residual", "residual_smooth"):
            r = (F.pixel_shuffle(o, f) if f > 1 else o).float()
            if mode == "residual_smooth":  # a binomial 3 x 3 after the unfolding: no 2 x 2 checkerboard
                k = torch.tensor([0.25, 0.5, 0.25], device=r.device)
                r = F.conv2d(F.pad(r, (1, 1, 1, 1), mode="replicate"), (k[:, None] * k[None, :]).expand(3, 1, 3, 3).contiguous(), groups=3)
            return r.contiguous()
        nb = len(BAND_SIGMAS)
        lo, hi = GAIN_RANGE if mode == "sharpen" else (0.0, GAIN_RANGE[1])
        o = o.float()
        gain = (hi * torch.tanh(o[:, :nb])).clamp_min(lo)  # 0 at the zero-initialised output
        smooth = o[:, nb:]
        if f > 1:
            gain = F.interpolate(gain, size=x.shape[-2:], mode="bilinear", align_corners=False)
            if mode == "hybrid":
                smooth = F.interpolate(smooth, size=x.shape[-2:], mode="bilinear", align_corners=False)
        bands = detail_bands((x[:, :3].float() + 1.0) * 0.5)  # (P, bands, 3, H, W)
        out = (gain.contiguous()[:, :, None] * bands).sum(1)
        return (out + smooth).contiguous() if mode == "hybrid" else out

    @torch.no_grad()
    def refine(self, shown: torch.Tensor, visible: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """shown (P, 3, H, W) in [0, 1], visible (P, 1, H, W), depth (P, 1, H, W) (`Warp.depth`) -> the
        refined frames (P, 3, H, W) float32 in [0, 1]. Non-finite inputs are refused by name."""
        s = self.config.image_size
        p = shown.shape[0]
        if tuple(shown.shape[1:]) != (3, s, s) or tuple(visible.shape) != (p, 1, s, s) or tuple(depth.shape) != (p, 1, s, s):
            raise ValueError(f"FrameRefiner.refine: need shown (P, 3, {s}, {s}), visible and depth (P, 1, {s}, {s}), got "
                             f"{tuple(shown.shape)}, {tuple(visible.shape)}, {tuple(depth.shape)}")  # fmt: skip
        if not bool(torch.isfinite(shown).all()):
            raise ValueError("FrameRefiner.refine: the shown frames have NaN or infinite values")
        x = refiner_inputs(shown, visible, depth)
        return (shown.float() + self(x).float()).clamp(0.0, 1.0)

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, path: str | os.PathLike, metrics: dict | None = None, dtype: torch.dtype | None = None) -> Path:
        """Write `path/` = config.json, model.safetensors, metrics.json, atomically (navwm.model.folder)."""
        return save_folder(path, self, self.config.to_json(), FRAME_REFINER_TYPE, metrics, dtype)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str = "cpu") -> "FrameRefiner":
        return load_folder(path, "frame refiner", FrameRefinerError, lambda d, src: FrameRefinerConfig.from_dict(d, source=src), cls, map_location)


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """(P, C, H, W) blurred by a separable Gaussian of `sigma` pixels (radius ceil(3 sigma)), edges replicated."""
    r = max(1, math.ceil(3.0 * sigma))
    t = torch.arange(-r, r + 1, dtype=torch.float32, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = (k / k.sum()).to(x.dtype)
    c = x.shape[1]
    y = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(F.pad(y, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)


def detail_bands(frame: torch.Tensor) -> torch.Tensor:
    """(P, 3, H, W) -> (P, len(BAND_SIGMAS), 3, H, W): frame - G(s0), G(s0) - G(s1), ... (a Laplacian
    pyramid's bands at full resolution). Flat regions have none, so gains on them add nothing."""
    levels = [frame] + [gaussian_blur(frame, s) for s in BAND_SIGMAS]
    return torch.stack([levels[i] - levels[i + 1] for i in range(len(BAND_SIGMAS))], 1)


def image_gradients(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward differences of (P, C, H, W) along x and y (the ones navwm.eval.metrics.gradient_energy sums)."""
    return x[..., :, 1:] - x[..., :, :-1], x[..., 1:, :] - x[..., :-1, :]


ENERGY_WINDOW = 5  # pixels: the neighbourhood whose gradient energy the energy term matches


def local_gradient_energy(x: torch.Tensor, window: int = ENERGY_WINDOW) -> torch.Tensor:
    """(P, C, H, W) -> (P, 1, H-1, W-1): the mean over channels and a `window` x `window` neighbourhood of
    the squared forward differences (navwm.eval.metrics.gradient_energy, kept local)."""
    dx, dy = image_gradients(x)
    e = (dx[..., :-1, :] ** 2 + dy[..., :, :-1] ** 2).mean(1, keepdim=True)
    return F.avg_pool2d(F.pad(e, (window // 2,) * 4, mode="replicate"), window, stride=1)


def frame_refiner_loss(pred: torch.Tensor, target: torch.Tensor, grad_weight: float = 0.0, energy_weight: float = 1.0,
                       window: int = ENERGY_WINDOW) -> tuple[torch.Tensor, dict[str, float]]:  # fmt: skip
    """pred, target (P, 3, H, W) in [0, 1] -> L1 on the pixels + `grad_weight` x L1 on their forward
    differences + `energy_weight` x L1 between the square roots of their local gradient energies
    (`window` x `window` neighbourhoods).

    Pixel and gradient L1 are both met by a blur where an edge's place is uncertain (the median of an
    uncertain gradient is 0): trained on them alone the refiner halves the shown frames' sharpness for
    +0.7 dB (docs/history.md, nineteenth stop). The energy term asks only that each neighbourhood have
    the real frame's amount of detail, wherever in it the edge lies."""
    l_px = (pred - target).abs().mean()
    (pdx, pdy), (tdx, tdy) = image_gradients(pred), image_gradients(target)
    l_g = (pdx - tdx).abs().mean() + (pdy - tdy).abs().mean()
    eps = 1e-6
    l_e = ((local_gradient_energy(pred, window) + eps).sqrt() - (local_gradient_energy(target, window) + eps).sqrt()).abs().mean()
    loss = l_px + grad_weight * l_g + energy_weight * l_e
    return loss, {"l1": float(l_px.detach()), "grad_l1": float(l_g.detach()), "energy_l1": float(l_e.detach())}
