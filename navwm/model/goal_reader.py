"""Goal reader: where the goal of an image-goal episode stands, read from the two RGB frames (issue 14).

The foresight planner's goal term, the contact memory's goal track and the escape turn all steer by
one estimate of the goal's pose in the robot frame (navwm.inference.Predictor.estimate_goal). Before
this module that estimate came from the critic's pose head (navwm.model.critic), which reads the two
frames through the VAE's 4 x 16 x 16 latents and was trained on goals 1-24 steps ahead only, while
the episodes' goals are 20-60 steps ahead. Measured in the closed loop (bench/goal_oracle.py):
the true goal pose in place of that reading lifts SR far more than any planner switch did, so the
reading is the limit. This reader works on the frames themselves, at full resolution:

    f_o = E(obs), f_g = E(goal)                  one shared CNN encoder, (B, F, 8, 8) each
    x   = [f_o ; f_g ; f_o * f_g ; |f_o - f_g|]   (B, 4F, 8, 8): both views and where they agree
    out = MLP(flatten(fuse(x)))                  (B, 5): x, y (pose_scale units), cos yaw, sin yaw, log(1 + steps)

`pose` = (x, y) * pose_scale in waypoint-spacing units (GNM robot frame: x forward, y left) and yaw
= atan2(sin, cos); `steps` = expm1 of the last output, the route steps it takes the goal to be away
(the same layout as `Predictor.estimate_goal`'s 4 values). Trained (navwm.train.goal_reader) on
pairs of the training scenes: same-route pairs 1..max_offset steps apart (the episodes' range) and
same-scene pairs of two trajectories within `max_range_m` (views of the goal from off the route),
mirrored left-right with chance 1/2, with colour jitter; validated on whole held-out training
scenes (navwm.data.validation).

Saved as `config.json` (type tag "navwm-goal-reader") + `model.safetensors` (+ `metrics.json`) in a
checkpoint's `goal_reader/` folder; `from_pretrained` rebuilds and loads strictly.

Letters: B batch, F encoder features, S image side.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from navwm.model.folder import load_folder, save_folder, tagged_config_from_dict, tagged_config_json

READER_TYPE = "navwm-goal-reader"
READER_VERSION = 1


class GoalReaderError(RuntimeError):
    """A goal-reader folder is missing, malformed, or does not match its config."""


@dataclass
class GoalReaderConfig:
    image_size: int = 64
    channels: tuple[int, ...] = (32, 64, 96, 128)  # encoder stages, each stride 2 then one 3x3 conv
    fuse: int = 128  # channels of the fusion convs
    hidden: int = 256
    dropout: float = 0.1
    pose_scale: float = 4.0  # spacing units per unit of the (x, y) output (about a metre on the benchmark)
    max_offset: int = 80  # largest same-route offset (steps) trained on

    def __post_init__(self):
        self.channels = tuple(int(c) for c in self.channels)
        if not self.channels or min(self.channels) < 1 or self.fuse < 1 or self.hidden < 1:
            raise ValueError(f"GoalReaderConfig: channels, fuse and hidden must be positive, got {self.channels}, {self.fuse}, {self.hidden}")
        if self.image_size % 2 ** len(self.channels) or self.image_size // 2 ** len(self.channels) < 1:
            raise ValueError(f"GoalReaderConfig: image_size {self.image_size} is not divisible by 2^{len(self.channels)} (stride-2 stages)")
        if not 0.0 <= self.dropout < 1.0 or not self.pose_scale > 0 or self.max_offset < 1:
            raise ValueError(f"GoalReaderConfig: need dropout in [0, 1), pose_scale > 0, max_offset >= 1; got {self.dropout}, {self.pose_scale}, {self.max_offset}")

    def to_json(self) -> str:
        return tagged_config_json(self, READER_TYPE, READER_VERSION)

    @classmethod
    def from_dict(cls, d: dict, source: str = "goal reader config") -> "GoalReaderConfig":
        return tagged_config_from_dict(cls, d, READER_TYPE, READER_VERSION, "goal-reader", source)


def _block(cin: int, cout: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.GroupNorm(min(8, cout), cout), nn.SiLU()]


class GoalReader(nn.Module):
    def __init__(self, config: GoalReaderConfig):
        super().__init__()
        self.config = config
        layers, prev = [], 3
        for ch in config.channels:
            layers += _block(prev, ch, 2) + _block(ch, ch, 1)
            prev = ch
        self.encoder = nn.Sequential(*layers)
        self.fusion = nn.Sequential(*_block(4 * prev, config.fuse, 1), *_block(config.fuse, config.fuse, 1))
        side = config.image_size // 2 ** len(config.channels)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(config.fuse * side * side, config.hidden), nn.SiLU(), nn.Dropout(config.dropout),
                                  nn.Linear(config.hidden, 5))  # fmt: skip
        with torch.no_grad():  # start at "straight ahead, facing the same way, a few steps away"
            self.head[-1].weight.mul_(0.1)
            self.head[-1].bias.copy_(torch.tensor([1.0, 0.0, 1.0, 0.0, float(torch.log1p(torch.tensor(config.max_offset / 4.0)))]))

    def _check(self, img: torch.Tensor, name: str) -> None:
        s = self.config.image_size
        if img.ndim != 4 or tuple(img.shape[1:]) != (3, s, s):
            raise ValueError(f"GoalReader: {name} must be (B, 3, {s}, {s}) images in [0, 1], got shape {tuple(img.shape)}")

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """obs (B, 3, S, S), goal (B or 1, 3, S, S) float in [0, 1] -> raw outputs (B, 5)."""
        self._check(obs, "obs")
        self._check(goal, "goal")
        b = obs.shape[0]
        f = self.encoder(torch.cat([obs, goal.expand(b, -1, -1, -1)], 0) * 2.0 - 1.0)  # (2B, F, s, s)
        fo, fg = f[:b], f[b:]
        x = torch.cat([fo, fg, fo * fg, (fo - fg).abs()], 1)  # (B, 4F, s, s)
        return self.head(self.fusion(x))  # (B, 5)

    def decode(self, out: torch.Tensor) -> torch.Tensor:
        """Raw outputs (B, 5) -> (B, 4): x, y (spacing units), yaw (rad), steps."""
        xy = out[:, :2] * self.config.pose_scale
        yaw = torch.atan2(out[:, 3], out[:, 2])
        steps = torch.expm1(out[:, 4].clamp(0.0, 10.0)).clamp(max=float(self.config.max_offset))
        return torch.cat([xy, yaw[:, None], steps[:, None]], 1)

    @torch.no_grad()
    def estimate(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """obs, goal images -> (B, 4) x, y (spacing units, robot frame), yaw (rad), steps ahead."""
        return self.decode(self(obs, goal).float())

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, path: str | os.PathLike, metrics: dict | None = None, dtype: torch.dtype | None = None) -> Path:
        """Write `path/` = config.json, model.safetensors (optionally `dtype`, e.g. float16: a shipped
        copy), metrics.json, atomically (navwm.model.folder). Loading casts the weights back to float32."""
        return save_folder(path, self, self.config.to_json(), READER_TYPE, metrics, dtype)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str = "cpu") -> "GoalReader":
        return load_folder(path, "goal reader", GoalReaderError, lambda d, src: GoalReaderConfig.from_dict(d, source=src), cls, map_location)


def reader_loss(out: torch.Tensor, target: torch.Tensor, scale: float, steps: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """out (B, 5) raw, target (B, 3) x, y (spacing units), yaw (rad); steps (B,) route steps or -1
    where unknown (cross-trajectory pairs) -> Huber on the position in units of `scale`, divided by
    1 + range / 2 (so far goals count by their relative error), plus the
    bearing's wrapped error (the part steering reads, weighted where the goal is a metre or more away),
    plus 1 - cos of the yaw error (the cos/sin pair kept near the unit circle), plus Huber on
    log(1 + steps) where known."""
    xy, tgt = out[:, :2], target[:, :2] / scale  # (B, 2)
    rng = tgt.norm(dim=1)
    # Relative to the range beyond a couple of units: a goal 15 m away is steered to by its bearing,
    # not placed to the centimetre, and its error must not drown the near goals' in the sum.
    l_xy = F.smooth_l1_loss(xy / (1.0 + rng[:, None] / 2.0), tgt / (1.0 + rng[:, None] / 2.0), reduction="none").sum(1)
    db = torch.atan2(xy[:, 1], xy[:, 0]) - torch.atan2(tgt[:, 1], tgt[:, 0])
    db = torch.atan2(torch.sin(db), torch.cos(db))
    l_bear = F.smooth_l1_loss(db, torch.zeros_like(db), reduction="none", beta=0.1) * (rng / (rng + 1.0))
    norm = out[:, 2:4].norm(dim=1).clamp_min(1e-6)
    cos_err = (out[:, 2] * torch.cos(target[:, 2]) + out[:, 3] * torch.sin(target[:, 2])) / norm
    l_yaw = (1.0 - cos_err) + 0.1 * (norm - 1.0) ** 2
    loss = (l_xy + l_bear + l_yaw).mean()
    parts = {"xy": float(l_xy.mean().detach()), "bearing": float(l_bear.mean().detach()), "yaw": float(l_yaw.mean().detach())}
    if steps is not None:
        known = steps >= 0
        if bool(known.any()):
            l_steps = F.smooth_l1_loss(out[known, 4], torch.log1p(steps[known].float()), beta=0.5)
            loss = loss + 0.5 * l_steps
            parts["steps"] = float(l_steps.detach())
    return loss, parts
