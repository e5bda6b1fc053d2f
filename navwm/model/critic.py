"""Goal-progress critic: a temporal-distance head in NavWM's latent space (issue 14).

In the spirit of ViNT / NoMaD's distance head (Shah et al. 2023, Sridhar et al. 2024), but on the
frozen VAE's scaled latents, so it reads imagined frames (the CDiT's output latents) as well as
real ones. For a frame latent z and a goal latent g it predicts

    log_dist  log(1 + d), d = how many recorded steps (frames, 4 Hz) separate the frame from the
              goal further along the same route, trained on pairs 0 <= d <= max_offset
    far_logit logit of "the goal is not ahead on this route": a frame of another scene, or the goal
              lies behind (the route passed it), trained against the positives

and `distance(z, g)` = (1 - p_far) * clamp(expm1(log_dist), 0, max_offset) + p_far * far_distance,
in steps: what the topological graph localises by (navwm.eval.topological); `route_distance(z, g)`
= clamp(expm1(log_dist), 0, max_offset), the same-route head alone: what goal progress reads along
each candidate's imagined frames (navwm.eval.scorers).

With `pose_head` it also predicts where the goal stands, seen from the frame:

    pose      (x, y, yaw) of the goal's pose in the frame's robot frame (GNM: x forward, y left;
              x, y in waypoint-spacing units, output scaled by `pose_scale`; yaw radians), trained
              on same-route pairs 1 <= d <= pose_max_offset steps apart (near goals and subgoals:
              what steering needs; beyond that the relation is weak, issue 14's probes)

`goal_pose(z, g)` is what the `goal` scorer steers by when the NavWM checkpoint has no goal head of
its own (navwm.inference.Predictor.estimate_goal). A relative pose is read from both images, so it
generalises to new scenes only with many scenes: a probe net of about this size (3 convs + MLP on
[z ; g ; z - g]) reached R^2 x / y / yaw 0.60 / 0.33 / 0.38 on held-out scenes trained on 11 scenes
per family and 0.61 / 0.41 / 0.46 on 31 (issue 14's notes), which is why the benchmark has 31
training scenes per family.

The network: [z ; g ; z - g] (3C, h, h) -> three 3x3 conv stages (stride 1, 2, 2, GroupNorm, SiLU)
-> flatten -> MLP (dropout before the last layer) -> 2 outputs (5 with the pose head).

With `correlation` = K > 0 a matching branch joins before the MLP: one siamese encoder (two 3x3 convs,
the second stride 2) maps z and g to unit feature vectors on an (h/2, h/2) grid each; their dot
products, every goal cell against every frame cell, form a volume (B, (h/2)^2, h/2, h/2) laid out
on the FRAME's grid (channel = goal cell), which two convs (K channels, stride 1 then 2) read down to
the trunk's grid. Why: the trunk fuses z and g cell by cell, so a goal whose content stands off the
frame's centre is only found through the receptive field, and along rendered off-route views the pose
head read goals 30-45 degrees off the heading as 5-8 degrees off (the forest: 0), i.e. "ahead"
(docs/history.md, fourteenth stop). A match of the goal's content in the left of the frame is a goal
to the left, in any scene: the volume says where, the convs read it. With `match_scales` S > 1 the
goal latent is also average-pooled 2x, ..., 2^(S-1)x, encoded by the same siamese net and its cells
added to the volume's channels: a goal further ahead shows its content smaller in the frame (a forest
goal at 5 m is a quarter of the frame), where a same-scale match finds only look-alike trunks. Saved as `config.json` (type tag "navwm-critic") + `model.safetensors`
(+ `metrics.json` of its training) in one folder; `from_pretrained` rebuilds and loads strictly.

Letters: B batch, C latent channels, h latent size.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from navwm.model.folder import load_folder, save_folder, tagged_config_from_dict, tagged_config_json

CRITIC_TYPE = "navwm-critic"
CRITIC_VERSION = 1


class CriticError(RuntimeError):
    """A critic folder is missing, malformed, or does not match its config."""


@dataclass
class CriticConfig:
    latent_channels: int = 4
    latent_size: int = 16
    channels: tuple[int, ...] = (32, 64, 64)  # conv stages, strides 1, 2, 2, ...
    hidden: int = 128
    max_offset: int = 80  # largest same-route offset trained on (steps); covers the 20-60 step episode goals
    far_distance: float = 120.0  # the distance (steps) a "far / unrelated" goal stands for
    dropout: float = 0.1  # before the last layer: 227 training routes are few for this many weights
    pose_head: bool = False  # also predict the goal's relative pose (module docstring); False keeps older critics loadable
    pose_max_offset: int = 24  # same-route offsets (steps) the pose head is trained on: 1..pose_max_offset
    pose_scale: float = 4.0  # spacing units per unit of the pose output (about a metre on the benchmark)
    correlation: int = 0  # channels of the matching branch (module docstring); 0: none (older critics)
    # Goal scales the matching branch correlates (module docstring): 1 = the goal at the frame's scale
    # only; 2 adds the goal shrunk 2x, 3 also 4x (a goal ahead shows its content smaller in the frame).
    match_scales: int = 1

    def __post_init__(self):
        self.channels = tuple(int(c) for c in self.channels)
        if self.latent_channels < 1 or self.latent_size < 4:
            raise ValueError(f"CriticConfig: latent_channels >= 1 and latent_size >= 4 needed, got {self.latent_channels}, {self.latent_size}")
        if not self.channels or min(self.channels) < 1 or self.hidden < 1:
            raise ValueError(f"CriticConfig: channels and hidden must be positive, got {self.channels}, {self.hidden}")
        if self.latent_size % (2 ** (len(self.channels) - 1)):
            raise ValueError(f"CriticConfig: latent_size {self.latent_size} is not divisible by 2^{len(self.channels) - 1} (stride-2 stages)")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"CriticConfig: dropout must lie in [0, 1), got {self.dropout}")
        if self.pose_max_offset < 1 or not self.pose_scale > 0:
            raise ValueError(f"CriticConfig: need pose_max_offset >= 1 and pose_scale > 0, got {self.pose_max_offset}, {self.pose_scale}")
        if self.correlation < 0 or self.correlation and (self.latent_size % 2 or len(self.channels) < 2):
            raise ValueError(f"CriticConfig: correlation must be >= 0 (0: off) and needs an even latent_size and >= 2 conv stages, "
                             f"got {self.correlation}, {self.latent_size}, {self.channels}")  # fmt: skip
        if self.match_scales < 1 or self.match_scales > 1 and (not self.correlation or self.latent_size % 2 ** (self.match_scales + 1)):
            raise ValueError(f"CriticConfig: match_scales must be >= 1, and above 1 needs correlation > 0 and latent_size divisible by "
                             f"2^(match_scales + 1), got {self.match_scales}, {self.correlation}, {self.latent_size}")  # fmt: skip
        if self.max_offset < 1 or self.far_distance < self.max_offset:
            raise ValueError(f"CriticConfig: need max_offset >= 1 and far_distance >= max_offset, got {self.max_offset}, {self.far_distance}")

    def to_json(self) -> str:
        return tagged_config_json(self, CRITIC_TYPE, CRITIC_VERSION)

    @classmethod
    def from_dict(cls, d: dict, source: str = "critic config") -> "CriticConfig":
        return tagged_config_from_dict(cls, d, CRITIC_TYPE, CRITIC_VERSION, "critic", source)


class GoalDistanceCritic(nn.Module):
    def __init__(self, config: CriticConfig):
        super().__init__()
        self.config = config
        c = config.latent_channels
        layers, prev = [], 3 * c
        for i, ch in enumerate(config.channels):
            layers += [nn.Conv2d(prev, ch, 3, stride=1 if i == 0 else 2, padding=1), nn.GroupNorm(min(8, ch), ch), nn.SiLU()]
            prev = ch
        self.convs = nn.Sequential(*layers)
        side = config.latent_size // 2 ** (len(config.channels) - 1)
        k = config.correlation
        if k:
            f = config.channels[min(1, len(config.channels) - 1)]
            self.match = nn.Sequential(nn.Conv2d(c, f, 3, padding=1), nn.GroupNorm(min(8, f), f), nn.SiLU(), nn.Conv2d(f, f, 3, stride=2, padding=1))
            cells = sum((config.latent_size // 2 ** (1 + i)) ** 2 for i in range(config.match_scales))
            stages = [nn.Conv2d(cells, k, 3, padding=1), nn.GroupNorm(min(8, k), k), nn.SiLU()]
            for _ in range(len(config.channels) - 2):  # down to the trunk's grid
                stages += [nn.Conv2d(k, k, 3, stride=2, padding=1), nn.GroupNorm(min(8, k), k), nn.SiLU()]
            self.match_read = nn.Sequential(*stages)
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear((prev + k) * side * side, config.hidden), nn.SiLU(), nn.Dropout(config.dropout),
                                 nn.Linear(config.hidden, 2 + 3 * config.pose_head))  # fmt: skip
        # Start at "an unrelated goal, half the offset range away": a neutral prior, not 0 steps; the
        # pose at the frame itself.
        with torch.no_grad():
            self.mlp[-1].weight.mul_(0.1)
            self.mlp[-1].bias.zero_()
            self.mlp[-1].bias[0] = float(torch.log1p(torch.tensor(config.max_offset / 2.0)))

    def _check(self, z: torch.Tensor, name: str) -> None:
        c, h = self.config.latent_channels, self.config.latent_size
        if z.ndim != 4 or tuple(z.shape[1:]) != (c, h, h):
            raise ValueError(f"GoalDistanceCritic: {name} must be (B, {c}, {h}, {h}) latents, got shape {tuple(z.shape)}")

    def forward(self, z: torch.Tensor, goal: torch.Tensor) -> dict[str, torch.Tensor]:
        """z (B, C, h, h), goal (B, C, h, h) or (1, C, h, h) -> log_dist (B,), far_logit (B,) and, with
        the pose head, pose (B, 3): x, y spacing units, yaw radians."""
        self._check(z, "frame latents")
        self._check(goal, "goal latents")
        one_goal = goal  # (1 or B, C, h, h): the matching features of a shared goal are computed once
        goal = goal.expand_as(z)
        x = torch.cat([z, goal, z - goal], 1)  # (B, 3C, h, h)
        feats = self.convs(x)  # (B, F, s, s)
        if self.config.correlation:
            mz = F.normalize(self.match(z), dim=1)  # (B, F', h/2, h/2) unit vectors
            goals = [F.normalize(self.match(F.avg_pool2d(one_goal, 2**i) if i else one_goal), dim=1).flatten(2)
                     for i in range(self.config.match_scales)]  # (1 or B, F', (h/2^(i+1))^2): the goal's cells, shrunk 2^i x  # fmt: skip
            gcells = torch.cat(goals, 2).expand(z.shape[0], -1, -1)  # (B, F', cells)
            vol = torch.einsum("bfij,bfk->bkij", mz, gcells)  # (B, cells, h/2, h/2): goal cell k against frame cell (i, j)
            feats = torch.cat([feats, self.match_read(vol)], 1)
        out = self.mlp(feats)  # (B, 2) or (B, 5)
        res = {"log_dist": out[:, 0], "far_logit": out[:, 1]}
        if self.config.pose_head:
            res["pose"] = torch.cat([out[:, 2:4] * self.config.pose_scale, out[:, 4:5]], 1)  # (B, 3)
        return res

    def goal_pose(self, z: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """(B, 3) the goal's pose seen from each frame: x, y (spacing units, robot frame), yaw (rad)."""
        if not self.config.pose_head:
            raise CriticError("this critic has no pose head (train it with navwm-train-critic --pose-head)")
        return self(z, goal)["pose"]

    def distance(self, z: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Expected steps (B,) from frame to goal: the same-route estimate blended with far_distance by
        p_far. For goals that may lie behind or elsewhere (the topological graph's localisation)."""
        o = self(z, goal)
        near = torch.expm1(o["log_dist"]).clamp(0.0, float(self.config.max_offset))
        p_far = torch.sigmoid(o["far_logit"])
        return (1.0 - p_far) * near + p_far * self.config.far_distance

    def route_distance(self, z: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Steps (B,) from frame to goal assuming the goal lies ahead on the route (the same-route head
        alone). What goal progress reads: candidates of one decision share the route, and on the
        validation split this head ranks two frames 1-8 steps apart better than the blend (p_far
        fires on a fifth of the same-route pairs beyond 20 steps and adds its noise)."""
        return torch.expm1(self(z, goal)["log_dist"]).clamp(0.0, float(self.config.max_offset))

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, path: str | os.PathLike, metrics: dict | None = None, dtype: torch.dtype | None = None) -> Path:
        """Write `path/` = config.json, model.safetensors (optionally `dtype`, e.g. float16: a shipped
        copy), metrics.json, atomically (navwm.model.folder). Loading casts the weights back to float32."""
        return save_folder(path, self, self.config.to_json(), CRITIC_TYPE, metrics, dtype)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str = "cpu") -> "GoalDistanceCritic":
        """A critic folder, or an ensemble's (`ensemble.json` + member folders, `CriticEnsemble`)."""
        if (Path(path) / ENSEMBLE_NAME).is_file():
            return CriticEnsemble.from_pretrained(path, map_location)
        return _load_critic(path, map_location)


def _load_critic(path: str | os.PathLike, map_location: str) -> GoalDistanceCritic:
    """One critic folder (config.json + model.safetensors), strictly."""
    return load_folder(path, "critic", CriticError, lambda d, src: CriticConfig.from_dict(d, source=src), GoalDistanceCritic, map_location)


ENSEMBLE_NAME = "ensemble.json"
ENSEMBLE_TYPE = "navwm-critic-ensemble"


class CriticEnsemble(GoalDistanceCritic):
    """Several critics trained apart (other data, seeds or branches), read as one: the mean of their
    log_dist and far_logit, the mean of their pose positions and the circular mean of their yaws. Why:
    three critics with about the same validation error (the fifteenth stop's C, D, E) disagree most where
    each is wrong, in the goal's bearing on scenes unlike their training ones; their mean has less
    variance than any one of them. Members must read the same latents and share the head ranges
    (max_offset, far_distance, pose_head), so `config` (the first member's) holds for all.

    Saved as a folder: `ensemble.json` (type tag, version, member folder names) + one critic folder per
    member; `GoalDistanceCritic.from_pretrained` loads either kind."""

    def __init__(self, members: list[GoalDistanceCritic]):
        nn.Module.__init__(self)
        if len(members) < 2:
            raise CriticError(f"CriticEnsemble needs at least 2 critics, got {len(members)}")
        c0 = members[0].config
        for i, m in enumerate(members[1:], 1):
            c = m.config
            if (c.latent_channels, c.latent_size, c.max_offset, c.far_distance, c.pose_head, c.pose_scale) != \
                    (c0.latent_channels, c0.latent_size, c0.max_offset, c0.far_distance, c0.pose_head, c0.pose_scale):  # fmt: skip
                raise CriticError(f"CriticEnsemble: member {i} reads other latents or has other head ranges than member 0 "
                                  f"({c.latent_channels}x{c.latent_size}, max_offset {c.max_offset}, pose_head {c.pose_head} against "
                                  f"{c0.latent_channels}x{c0.latent_size}, {c0.max_offset}, {c0.pose_head})")  # fmt: skip
        self.config = c0
        self.members = nn.ModuleList(members)

    def forward(self, z: torch.Tensor, goal: torch.Tensor) -> dict[str, torch.Tensor]:
        outs = [m(z, goal) for m in self.members]
        res = {k: torch.stack([o[k] for o in outs]).mean(0) for k in ("log_dist", "far_logit")}
        if self.config.pose_head:
            poses = torch.stack([o["pose"] for o in outs])  # (M, B, 3)
            yaw = torch.atan2(torch.sin(poses[..., 2]).mean(0), torch.cos(poses[..., 2]).mean(0))
            res["pose"] = torch.cat([poses[..., :2].mean(0), yaw[:, None]], 1)
        return res

    def save_pretrained(self, path: str | os.PathLike, metrics: dict | None = None, dtype: torch.dtype | None = None) -> Path:
        from navwm.io import atomic_directory

        def write(tmp: Path) -> None:
            names = [str(i) for i in range(len(self.members))]
            for n, m in zip(names, self.members):
                GoalDistanceCritic.save_pretrained(m, tmp / n, dtype=dtype)
            (tmp / ENSEMBLE_NAME).write_text(json.dumps({"type": ENSEMBLE_TYPE, "version": CRITIC_VERSION, "members": names,
                                                         **({"metrics": metrics} if metrics else {})}, indent=1))  # fmt: skip

        return atomic_directory(path, write)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str = "cpu") -> "CriticEnsemble":
        path = Path(path)
        f = path / ENSEMBLE_NAME
        try:
            d = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise CriticError(f"{f}: not a readable critic ensemble file ({e})") from e
        if not isinstance(d, dict) or d.get("type") != ENSEMBLE_TYPE or d.get("version") != CRITIC_VERSION:
            raise CriticError(f"{f}: not a critic ensemble (type tag {ENSEMBLE_TYPE!r}, version {CRITIC_VERSION})")
        names = d.get("members")
        if not isinstance(names, list) or not all(isinstance(n, str) and n and "/" not in n and n not in (".", "..") for n in names):
            raise CriticError(f"{f}: 'members' must list the member folder names, got {names!r}")
        return cls([_load_critic(path / n, map_location) for n in names]).eval()


BEARING_MIN_RANGE = 1.0  # spacing units: nearer goals have no bearing worth the name (the bearing term skips them)


def pose_loss(pose: torch.Tensor, target: torch.Tensor, scale: float, bearing_weight: float = 0.0) -> torch.Tensor:
    """pose, target (B, 3) (x, y spacing units, yaw rad) -> Huber on the position in units of `scale`
    plus Huber on the wrapped yaw difference, both summed over components and averaged over B; with
    `bearing_weight` w > 0, plus w x Huber on the angle (rad) between the predicted and the true goal
    direction, over the goals at least BEARING_MIN_RANGE away. Why: the position's error grows with the
    range, so a goal 1-4 m away read "ahead" when it stands 20-40 degrees aside costs the position term
    little, and the closed loop passes it (docs/history.md, fifteenth stop); the angle weighs every
    range alike."""
    l_xy = F.smooth_l1_loss(pose[:, :2] / scale, target[:, :2] / scale, reduction="none").sum(1)
    dyaw = torch.atan2(torch.sin(pose[:, 2] - target[:, 2]), torch.cos(pose[:, 2] - target[:, 2]))
    loss = l_xy + F.smooth_l1_loss(dyaw, torch.zeros_like(dyaw), reduction="none")
    if bearing_weight > 0:
        p, t = pose[:, :2], target[:, :2]
        ang = torch.atan2(p[:, 0] * t[:, 1] - p[:, 1] * t[:, 0], (p * t).sum(1))  # signed angle from p to t, (-pi, pi]
        far = (t.norm(dim=1) >= BEARING_MIN_RANGE).float()
        loss = loss + bearing_weight * far * F.smooth_l1_loss(ang, torch.zeros_like(ang), reduction="none", beta=0.1)
    return loss.mean()


def critic_loss(out: dict[str, torch.Tensor], offset: torch.Tensor, far: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """out of `GoalDistanceCritic.forward`, offset (B,) steps (ignored where far), far (B,) bool ->
    Huber on log(1 + offset) over same-route pairs + binary cross-entropy of far_logit over all."""
    pos = ~far
    l_far = F.binary_cross_entropy_with_logits(out["far_logit"], far.float())
    l_dist = F.smooth_l1_loss(out["log_dist"][pos], torch.log1p(offset[pos].float()), beta=0.5) if bool(pos.any()) else out["log_dist"].sum() * 0.0
    return l_dist + l_far, {"dist": float(l_dist.detach()), "far": float(l_far.detach())}
