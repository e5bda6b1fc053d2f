"""Goal verifier: where a goal in view stands, read by warping the current frame to candidate goal poses (issue 14).

The critic's pose head (navwm.model.critic) reads the goal's pose from the two frames' 16 x 16 latents.
Along the closed loop it reads a goal inside the field of view but 15-45 degrees off the heading as nearly
"ahead" (validation rollouts: its signed error is minus the whole bearing), and within 2 m it is off by
15-34 degrees (docs/history.md, twentieth stop). Far content looks the same from the goal and from the
robot, so a reader that matches appearance finds the goal image "ahead"; where the goal stands shows only
in the parallax of near content. This module makes the parallax explicit: for a hypothesised goal-camera
pose h = (x, y, yaw) in the robot frame it warps the current frame by its predicted depth to h
(navwm.model.warp.forward_warp, the geometric prior's warp), and a small CNN scores how well the warp
matches the goal image:

    x_h   = [warp_h * vis_h ; vis_h ; goal ; |warp_h - goal| * vis_h]   (10, H, W)
    s_h   = CNN(x_h)                                                      four stride-2 blocks, an MLP
    read  = argmax_h s_h over a polar grid (range, bearing, goal yaw - bearing), then a finer grid around it

Trained (navwm.train.goal_verifier, `navwm-train-goal-verifier`) with a softmax over the true pose and
negatives around it (perturbed, the bearing pulled towards "ahead", anywhere on the grid) on approach views
of training scenes outside the validation carve: frames rendered 0.3-5 m from a route frame with that frame's
goal at a bearing within +-60 degrees (navwm.train.views.render_approach), the depth the shipped NavWM
predicts for them. It is a reader for goals in view and near: `Predictor.estimate_goal` combines it with the
critic's reading only while the critic puts the goal within `near_m` metres (`combine`: the circular mean of
the two bearings at the mean range, or the verifier's reading alone), and only while the verifier is sure of its
reading (`confidence_gate`: the peak of the softmax over its coarse grid); an unsure reading says the goal lies
beyond the grid, and the critic's bearing is kept at `near_m` (`beyond_verifier`).

Saved as `config.json` (type tag "navwm-goal-verifier") + `model.safetensors` (+ `metrics.json`) in a
checkpoint's `goal_verifier/` folder.

Letters: P hypotheses (or pairs), H x W frame.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from navwm.model.folder import load_folder, save_folder, tagged_config_from_dict, tagged_config_json
from navwm.model.warp import forward_warp, forward_warp_poses

GOAL_VERIFIER_TYPE = "navwm-goal-verifier"
GOAL_VERIFIER_VERSION = 1
IN_CHANNELS = 10
COMBINES = ("mean", "replace")


class GoalVerifierError(RuntimeError):
    """A goal-verifier folder is missing, malformed, or does not match its config."""


@dataclass
class GoalVerifierConfig:
    image_size: int = 64
    channels: int = 32
    # The coarse grid the reading searches: goal range (m), bearing (deg), and the goal camera's yaw
    # minus its bearing (deg; an approach from the route's side sees the goal camera facing away).
    ranges_m: tuple = (0.3, 0.5, 0.75, 1.0, 1.4, 1.9, 2.6, 3.5, 4.7)
    bearings_deg: tuple = tuple(float(b) for b in range(-60, 61, 10))
    yaw_offsets_deg: tuple = (-60.0, -30.0, 0.0, 30.0, 60.0)
    # The finer grid around the coarse best: range x exp(+-step), bearing and yaw steps (deg).
    refine_range: float = 0.15
    refine_bearing_deg: tuple = (-5.0, -2.5, 0.0, 2.5, 5.0)
    refine_yaw_deg: tuple = (-15.0, 0.0, 15.0)
    near_m: float = 3.0  # Predictor.estimate_goal: combined with the critic's reading while the critic reads the goal within this
    combine: str = "mean"  # COMBINES: "mean" (circular mean of the bearings, mean range) or "replace"
    # Only while the critic's p_far (its "the goal is not on the route ahead of this frame") is at most this
    # (1: always): a goal hidden behind something is no goal the warp can find.
    far_gate: float = 1.0
    # Only while the coarse pass's softmax peak (`GoalVerifier.reading`'s confidence) is at least this
    # (0: always): below it the goal is taken to lie beyond the grid, and the critic's bearing is kept with
    # its range raised to near_m (`beyond_verifier`). Along fresh validation routes the critic reads 78 % of
    # goals 8 m or more away within 3 m; the peak tells goals within 3 m from those 5 m or more away with
    # AUC 0.91 (docs/history.md, twenty-second stop).
    confidence_gate: float = 0.0
    chunk: int = 512  # hypotheses per forward pass of a reading

    def __post_init__(self):
        self.ranges_m, self.bearings_deg, self.yaw_offsets_deg = (tuple(float(v) for v in t) for t in (self.ranges_m, self.bearings_deg, self.yaw_offsets_deg))
        self.refine_bearing_deg, self.refine_yaw_deg = tuple(float(v) for v in self.refine_bearing_deg), tuple(float(v) for v in self.refine_yaw_deg)
        if self.image_size < 16 or self.image_size % 16 or self.channels < 8 or self.channels % 8:
            raise ValueError(f"GoalVerifierConfig: image_size must be a multiple of 16 and channels of 8, got {self.image_size}, {self.channels}")
        if not self.ranges_m or min(self.ranges_m) <= 0 or not self.bearings_deg or not self.yaw_offsets_deg:
            raise ValueError(f"GoalVerifierConfig: the grid needs positive ranges and at least one bearing and yaw offset, got "
                             f"{self.ranges_m}, {self.bearings_deg}, {self.yaw_offsets_deg}")  # fmt: skip
        if not (self.near_m > 0 and math.isfinite(self.near_m)) or self.refine_range < 0 or self.chunk < 1:
            raise ValueError(f"GoalVerifierConfig: near_m must be a positive number of metres, refine_range >= 0, chunk >= 1; got "
                             f"{self.near_m}, {self.refine_range}, {self.chunk}")  # fmt: skip
        if not 0.0 <= self.far_gate <= 1.0:
            raise ValueError(f"GoalVerifierConfig: far_gate must be a probability in [0, 1] (1: always), got {self.far_gate!r}")
        if not 0.0 <= self.confidence_gate < 1.0:
            raise ValueError(f"GoalVerifierConfig: confidence_gate must be a probability in [0, 1) (0: off), got {self.confidence_gate!r}")
        if self.combine not in COMBINES:
            raise ValueError(f"GoalVerifierConfig: combine must be one of {COMBINES}, got {self.combine!r}")

    def to_json(self) -> str:
        return tagged_config_json(self, GOAL_VERIFIER_TYPE, GOAL_VERIFIER_VERSION)

    @classmethod
    def from_dict(cls, d: dict, source: str = "goal verifier config") -> "GoalVerifierConfig":
        return tagged_config_from_dict(cls, d, GOAL_VERIFIER_TYPE, GOAL_VERIFIER_VERSION, "goal-verifier", source)


def polar_poses(r: torch.Tensor, b: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Goal-camera poses (..., 3) = (x, y metres, yaw rad) at range r (m) and bearing b (rad) in the robot frame."""
    return torch.stack([r * torch.cos(b), r * torch.sin(b), yaw], -1)


@torch.no_grad()
def verifier_inputs(frame: torch.Tensor, goal: torch.Tensor, depth: torch.Tensor, poses: torch.Tensor, intrinsics) -> torch.Tensor:
    """frame, goal (P, 3, H, W) in [0, 1], depth (P, H, W) the frame's z-depth (m, inf = sky), poses (P, 3)
    hypothesised goal-camera poses (m, rad) -> the verifier's input (P, 10, H, W)."""
    w = forward_warp(frame.float(), depth.float().contiguous(), poses.float(), intrinsics, supersample=1)
    return _stack_inputs(w.warped * w.visible, w.visible, goal.float())


def _stack_inputs(warped: torch.Tensor, vis: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """[warped; vis; goal; |warped - goal| * vis] (P, 10, H, W) from the masked warp (P, 3, H, W), its visibility
    (P, 1, H, W) and the goal (P or 1, 3, H, W): the verifier's input layout, in one place."""
    return torch.cat([warped, vis, goal.expand(len(warped), -1, -1, -1), (warped - goal).abs() * vis], 1)


class GoalVerifier(nn.Module):
    def __init__(self, config: GoalVerifierConfig, precision: str | None = None):
        super().__init__()
        self.config = config
        # The CNN's precision in `scores` on the CPU: "bfloat16" (autocast) or "float32". None: bfloat16
        # only where the CPU has bfloat16 matrix units (navwm.inference.default_precision); without
        # them torch emulates it, and a reading cost 56-58 s against 1.1-1.5 s for a float32 plan
        # (a 2-core EPYC without AVX-512, docs/history.md, twenty-second stop). A Predictor sets its own.
        from navwm.inference import PRECISIONS, default_precision

        if precision is None:
            precision = default_precision()
        if precision not in PRECISIONS:
            raise ValueError(f"GoalVerifier: precision must be 'float32' or 'bfloat16', got {precision!r}")
        self.precision = precision
        c = config.channels

        def block(i: int, o: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(i, o, 3, 2, 1), nn.GroupNorm(8, o), nn.SiLU(), nn.Conv2d(o, o, 3, 1, 1), nn.GroupNorm(8, o), nn.SiLU())

        self.net = nn.Sequential(block(IN_CHANNELS, c), block(c, 2 * c), block(2 * c, 2 * c), block(2 * c, 2 * c))  # H -> H / 16
        side = config.image_size // 16
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(2 * c * side * side, 128), nn.SiLU(), nn.Linear(128, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (P, 10, H, W) from `verifier_inputs` -> scores (P,): higher, the better the warp matches the goal."""
        s = self.config.image_size
        if x.ndim != 4 or tuple(x.shape[1:]) != (IN_CHANNELS, s, s):
            raise ValueError(f"GoalVerifier: need inputs (P, {IN_CHANNELS}, {s}, {s}) (verifier_inputs), got {tuple(x.shape)}")
        return self.head(self.net(x))[:, 0]

    def coarse_grid(self) -> torch.Tensor:
        """(G, 3) the hypotheses of a reading's first pass (m, rad)."""
        c = self.config
        r, b, o = torch.meshgrid(torch.tensor(c.ranges_m), torch.deg2rad(torch.tensor(c.bearings_deg)), torch.deg2rad(torch.tensor(c.yaw_offsets_deg)), indexing="ij")
        return polar_poses(r.flatten(), b.flatten(), b.flatten() + o.flatten())

    def fine_grid(self, best: torch.Tensor) -> torch.Tensor:
        """(G', 3) the hypotheses of the second pass around the first pass's best pose `best` (3,)."""
        c = self.config
        r0, b0 = float(torch.hypot(best[0], best[1])), float(torch.atan2(best[1], best[0]))
        rr = r0 * torch.exp(torch.tensor([-c.refine_range, 0.0, c.refine_range]))
        r, b, y = torch.meshgrid(rr, b0 + torch.deg2rad(torch.tensor(c.refine_bearing_deg)), float(best[2]) + torch.deg2rad(torch.tensor(c.refine_yaw_deg)), indexing="ij")
        return polar_poses(r.flatten(), b.flatten(), y.flatten())

    @torch.no_grad()
    def scores(self, frame: torch.Tensor, goal: torch.Tensor, depth: torch.Tensor, poses: torch.Tensor, intrinsics) -> torch.Tensor:
        """One frame (1, 3, H, W), its goal (1, 3, H, W), its depth (1, H, W) against poses (G, 3) -> scores (G,)."""
        warped, vis = forward_warp_poses(frame.float(), depth.float(), poses.float(), intrinsics)  # the points back-projected once
        g = goal.float()
        out = []
        for idx in torch.split(torch.arange(len(poses)), self.config.chunk):
            x = _stack_inputs(warped[idx] * vis[idx], vis[idx], g)  # verifier_inputs, one source frame for every hypothesis
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=x.device.type == "cpu" and self.precision == "bfloat16"):
                out.append(self(x).float())
        return torch.cat(out)

    @torch.no_grad()
    def read(self, frame: torch.Tensor, goal: torch.Tensor, depth: torch.Tensor, intrinsics) -> np.ndarray:
        """Where the goal camera stands: frame, goal (1, 3, H, W) in [0, 1], depth (1, H, W) metres -> (3,)
        x, y (m, robot frame), yaw (rad). Inputs of another size or with NaN are refused by name."""
        return self.reading(frame, goal, depth, intrinsics)[0]

    @torch.no_grad()
    def reading(self, frame: torch.Tensor, goal: torch.Tensor, depth: torch.Tensor, intrinsics) -> tuple[np.ndarray, float]:
        """`read`'s pose (3,) and its confidence: the peak of the softmax of the coarse pass's scores, how
        sure the verifier is that the goal stands at one pose of its grid (1 / G where every pose scores alike)."""
        s = self.config.image_size
        if tuple(frame.shape) != (1, 3, s, s) or tuple(goal.shape) != (1, 3, s, s) or tuple(depth.shape) != (1, s, s):
            raise ValueError(f"GoalVerifier.read: need frame and goal (1, 3, {s}, {s}) and depth (1, {s}, {s}), got "
                             f"{tuple(frame.shape)}, {tuple(goal.shape)}, {tuple(depth.shape)}")  # fmt: skip
        if not bool(torch.isfinite(frame).all() and torch.isfinite(goal).all()) or bool(torch.isnan(depth).any()):
            raise ValueError("GoalVerifier.read: the frame, goal or depth has NaN (or infinite pixel) values")
        grid = self.coarse_grid().to(frame.device)
        coarse = self.scores(frame, goal, depth, grid, intrinsics)
        best = grid[int(coarse.argmax())]
        fine = self.fine_grid(best).to(frame.device)
        pose = fine[int(self.scores(frame, goal, depth, fine, intrinsics).argmax())].cpu().numpy().astype(np.float64)
        return pose, float(torch.softmax(coarse.double(), 0).max())

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, path: str | os.PathLike, metrics: dict | None = None, dtype: torch.dtype | None = None) -> Path:
        """Write `path/` = config.json, model.safetensors, metrics.json, atomically (navwm.model.folder)."""
        return save_folder(path, self, self.config.to_json(), GOAL_VERIFIER_TYPE, metrics, dtype)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str = "cpu") -> "GoalVerifier":
        return load_folder(path, "goal verifier", GoalVerifierError, lambda d, src: GoalVerifierConfig.from_dict(d, source=src), cls, map_location)


def beyond_verifier(critic: np.ndarray, near_m: float, spacing: float) -> np.ndarray:
    """The critic's reading `critic` (4,) (x, y spacing units, yaw, steps) with its range raised to at least
    `near_m` metres, the bearing, yaw and steps kept: a goal the verifier could not place on its grid."""
    c = np.asarray(critic, np.float64).reshape(-1).copy()
    if c.shape != (4,) or not np.isfinite(c).all() or not (spacing > 0 and near_m > 0):
        raise ValueError(f"beyond_verifier: need a finite critic reading (4,), near_m > 0 and spacing > 0, got {c}, {near_m}, {spacing}")
    r, floor = math.hypot(c[0], c[1]), near_m / spacing
    if r < floor:
        c[:2] = (c[:2] * (floor / r)) if r > 1e-9 else (floor, 0.0)
    return c


def combine_readings(critic: np.ndarray, verifier: np.ndarray, spacing: float, mode: str = "mean") -> np.ndarray:
    """The goal estimate (4,) = (x, y spacing units, yaw, steps) from the critic's reading `critic` (4,) and
    the verifier's `verifier` (3,) = (x, y metres, yaw): "mean" puts the goal at the circular mean of the
    two bearings and the mean of the two ranges, "replace" takes the verifier's; yaw is the verifier's,
    the steps the critic's."""
    if mode not in COMBINES:
        raise ValueError(f"combine_readings: mode must be one of {COMBINES}, got {mode!r}")
    c, v = np.asarray(critic, np.float64).reshape(-1), np.asarray(verifier, np.float64).reshape(-1)
    if c.shape != (4,) or v.shape != (3,) or not (np.isfinite(c).all() and np.isfinite(v).all()) or not spacing > 0:
        raise ValueError(f"combine_readings: need a finite critic reading (4,), verifier reading (3,) and spacing > 0, got {c}, {v}, {spacing}")
    vx, vy = v[0] / spacing, v[1] / spacing
    if mode == "replace":
        return np.array([vx, vy, v[2], c[3]])
    b = float(np.angle(np.exp(1j * math.atan2(vy, vx)) + np.exp(1j * math.atan2(c[1], c[0]))))
    r = 0.5 * (math.hypot(vx, vy) + math.hypot(c[0], c[1]))
    return np.array([r * math.cos(b), r * math.sin(b), v[2], c[3]])
