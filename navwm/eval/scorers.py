"""Every foresight scorer in one registry (issue 14): what the planner, the offline evaluation, the
explorer and bench/ choose from. Higher scores are better; each scorer maps one decision's
`ScoreInputs` to scores (K,) over the K candidates.

    name           needs                         formula (k: candidate, n = 1..N its imagined frames)
    latent         world model                   -mean((z_kN - z_goal)^2), the VAE-latent distance of the last imagined frame
    latent_intent  world model, intent           -d_k / median_k(d_k) + w log p_k, d_k the latent distance above
    ssim           world model                   SSIM(frame_kN, goal) (navwm.eval.metrics.ssim)
    psnr           world model                   PSNR(frame_kN, goal) dB
    intent         intent                        log p_k: no imagination at all
    progress       world model, critic           D(z_obs, g) - mean_n D(z_kn, g): steps of goal progress the critic
                                                 (navwm.model.critic route_distance, steps) reads along the imagined frames
    safety         reasoning                     -max(0, d_safe - c_k) / d_safe, d_safe = radius + one step: c_k the
                                                 clearance (m) of candidate k's swept path from the obstacles of
                                                 world reasoning's CURRENT-frame depth / semantics lifted to 3D
                                                 and the remembered contacts (navwm.eval.memory)
                                                 (`path_clearance`); without those, the smallest forward
                                                 clearance of its future-pose maps (`footprint_clearance`)
    goal           goal estimate                 -||end_k - T||, T the goal position the goal head (or the critic's pose head) estimates (issue 14), pulled in
                                                 to the candidates' reach: steer towards where the goal is believed to be;
                                                 with `goal_measure` "path" and T within reach, -(min_s ||path_k(s) - T|| + 0.1 ||end_k - T||)
                                                 instead: the closest approach of the candidate's polyline (the robot's start, then its
                                                 waypoints), as success is checked along the path, so a candidate driving through the
                                                 goal beats one ending beside it (the end's share breaks the tie of a goal behind,
                                                 nearest every path at its start); with the memory's map (`goal_field`), -G(end_k) / spacing,
                                                 G the geodesic distance to T around the obstacles seen so far (navwm.eval.memory)
    foresight      world model, reasoning,       w_p [D(z_obs, g) <= R] progress_k + w_s safety_k + w_i log p_k + w_g goal_k,
                   intent, critic                the weights and the critic's trust radius R (steps) from a
                   (goal estimate if w_g > 0)    `ForesightWeights` file chosen on the validation split carved
                                                 from the TRAINING scenes (navwm-choose-weights)

`Scorer` records the needs, so callers check a checkpoint can run a scorer before imagining
anything (`missing_needs`). `score(name, inputs)` runs one and checks the result's shape.

Letters: K candidates, N horizon (F imagined frames per candidate, F = N or 1 for CEM end frames),
C latent channels, h latent size, r reasoning-map size, H x W pixels.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from navwm.constants import CLASS_ID
from navwm.eval import metrics


GOAL_MEASURES = ("end", "path")  # ScoreInputs.goal_measure: how the goal term measures a candidate (the goal row above)
PATH_END_WEIGHT = 0.1  # "path": the end distance's share, the tie-break of a goal behind the robot


class ScorerError(ValueError):
    """A scorer was asked for something its inputs or the checkpoint cannot give."""


# --------------------------------------------------------------------------- inputs
@dataclass
class ScoreInputs:
    """What one decision offers to the scorers; a scorer that needs a missing field raises ScorerError."""

    latents: torch.Tensor | np.ndarray | None = None  # (K, F, C, h, w) imagined latents
    frames: np.ndarray | None = None  # (K, F, H, W, 3) uint8 imagined frames as shown
    goal_latent: torch.Tensor | np.ndarray | None = None  # (C, h, w)
    goal_frame: np.ndarray | None = None  # (H, W, 3) uint8 at the model size
    probs: np.ndarray | None = None  # (K,) intent probabilities
    obs_latent: torch.Tensor | np.ndarray | None = None  # (C, h, w) the current frame's latent
    depth: np.ndarray | None = None  # (K, N, r, r) metres, world reasoning at the candidate's future poses
    semantic: np.ndarray | None = None  # (K, N, r, r) class ids (None in feature mode: height alone decides)
    spacing: float | None = None  # metres per waypoint unit
    critic: object | None = None  # navwm.model.critic.GoalDistanceCritic
    weights: "ForesightWeights | None" = None
    intent_weight: float = 1.0  # w of latent_intent
    geometry: "FootprintGeometry | None" = None
    # World reasoning's current-frame maps (the depth the geometric prior warps by) and the candidates:
    # the safety term sweeps each candidate's path through the obstacles they show.
    current_depth: np.ndarray | None = None  # (r, r) metres, z-depth; inf = sky, <= 0 invalid
    current_semantic: np.ndarray | None = None  # (r, r) class ids
    waypoints: np.ndarray | None = None  # (K, N, 3) spacing units, current robot frame
    goal_estimate: np.ndarray | None = None  # (4,) the goal head's, goal reader's or critic pose head's (x, y spacing units, yaw rad, steps ahead)
    goal_measure: str = "end"  # the goal term's distance: "end" (each candidate's last waypoint) or "path" (its closest approach)
    # Obstacles the robot remembers touching (navwm.eval.memory), robot frame: the safety term reads
    # them beside those of the current frame.
    extra_obstacles: np.ndarray | None = None  # (M, 2) metres (forward, left)
    # The memory's geodesic distance field (NavMemory.goal_field): target (2,) metres robot frame ->
    # a function (K, 2) metres -> (K,) metres; when set, the goal term measures its candidates' ends
    # with it instead of the straight line (the same target, pulled in to their reach).
    goal_field: "Callable[[np.ndarray], Callable[[np.ndarray], np.ndarray]] | None" = None


# --------------------------------------------------------------------------- safety geometry
WALKABLE_CLASSES = ("sky", "floor", "ceiling", "road", "sidewalk", "terrain")  # never an obstacle in the footprint


@dataclass(frozen=True)
class FootprintGeometry:
    """The robot and camera the clearance is measured for (the benchmark robot by default)."""

    hfov_deg: float = 90.0
    camera_height: float = 0.5  # metres above the floor
    radius: float = 0.3  # metres: half the footprint corridor's width, and the body in front of the camera
    min_height: float = 0.05  # metres: lower points are floor, whatever their class
    max_height: float = 1.0  # metres: higher points pass over the robot
    max_range: float = 5.0  # metres: the clearance of a free corridor

    def __post_init__(self):
        if not 0 < self.hfov_deg < 180 or min(self.camera_height, self.radius, self.max_range) <= 0 or self.max_height <= self.min_height:
            raise ValueError(f"FootprintGeometry: invalid values {self}")


def footprint_clearance(depth: np.ndarray, semantic: np.ndarray | None, geo: FootprintGeometry) -> np.ndarray:
    """Forward clearance (...,) metres of depth maps (..., r, r) (z-depth, metres; <= 0 invalid).

    Each pixel is lifted to the camera frame (x right = (u - r/2) z / f, height = camera_height -
    (v - r/2) z / f, f = r / (2 tan(hfov / 2))); an obstacle point lies in the footprint corridor
    |x| <= radius, at a height in (min_height, max_height), and (with semantics) is not of a
    WALKABLE class. The clearance is the smallest z of those points, max_range when there is none.
    """
    d = np.asarray(depth, np.float64)
    if d.ndim < 2 or d.shape[-1] != d.shape[-2]:
        raise ScorerError(f"footprint_clearance: depth must be (..., r, r) square maps, got shape {d.shape}")
    r = d.shape[-1]
    f = r / (2.0 * math.tan(math.radians(geo.hfov_deg) / 2.0))
    c = (np.arange(r) + 0.5 - r / 2.0) / f  # (r,) normalised image coordinate
    x = c[None, :] * d  # (..., r, r) right of the optical axis
    height = geo.camera_height - c[:, None] * d  # image rows grow downwards
    obstacle = (d > 0) & np.isfinite(d) & (np.abs(x) <= geo.radius) & (height > geo.min_height) & (height < geo.max_height)
    if semantic is not None:
        s = np.asarray(semantic)
        if s.shape != d.shape:
            raise ScorerError(f"footprint_clearance: semantic {s.shape} must match depth {d.shape}")
        walk = np.isin(s, [CLASS_ID[n] for n in WALKABLE_CLASSES])
        obstacle &= ~walk
    z = np.where(obstacle, d, np.inf).reshape(*d.shape[:-2], -1).min(-1)
    return np.minimum(z, geo.max_range)


def obstacle_points(depth: np.ndarray, semantic: np.ndarray | None, geo: FootprintGeometry) -> np.ndarray:
    """Obstacles of one depth map (r, r) (z-depth metres, inf = sky, <= 0 invalid) in the robot frame:
    (M, 2) (forward, left) metres of the pixels at a height in (min_height, max_height), within
    max_range, and (with semantics (r, r)) not of a WALKABLE class."""
    d = np.asarray(depth, np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise ScorerError(f"obstacle_points: depth must be one square (r, r) map, got shape {d.shape}")
    r = d.shape[-1]
    f = r / (2.0 * math.tan(math.radians(geo.hfov_deg) / 2.0))
    c = (np.arange(r) + 0.5 - r / 2.0) / f  # (r,) normalised image coordinate
    ok = np.isfinite(d) & (d > 0) & (d <= geo.max_range)
    dz = np.where(ok, d, 0.0)
    right = c[None, :] * dz  # (r, r)
    height = geo.camera_height - c[:, None] * dz  # image rows grow downwards
    ok &= (height > geo.min_height) & (height < geo.max_height)
    if semantic is not None:
        sem = np.asarray(semantic)
        if sem.shape != d.shape:
            raise ScorerError(f"obstacle_points: semantic {sem.shape} must match depth {d.shape}")
        ok &= ~np.isin(sem, [CLASS_ID[n] for n in WALKABLE_CLASSES])
    return np.stack([dz[ok], -right[ok]], -1)  # (M, 2): forward = z, left = -right


def path_clearance(points: np.ndarray, waypoints_m: np.ndarray, geo: FootprintGeometry, samples_per_step: int = 4) -> np.ndarray:
    """Clearance (K,) metres of candidate paths from obstacle points (M, 2) (forward, left).

    waypoints_m (K, N, 2) metres in the current robot frame; each path starts at the origin and is
    sampled `samples_per_step` times per segment; the clearance is the smallest distance from a sample
    to a point, max_range without points. Obstacles outside the camera's view are unknown, so a path
    that turns out of view is only checked against what the current frame shows."""
    wp = np.asarray(waypoints_m, np.float64)
    if wp.ndim != 3 or wp.shape[-1] != 2:
        raise ScorerError(f"path_clearance: waypoints must be (K, N, 2) metres, got shape {wp.shape}")
    k = wp.shape[0]
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return np.full(k, geo.max_range)
    path = np.concatenate([np.zeros((k, 1, 2)), wp], 1)  # (K, N+1, 2)
    t = (np.arange(samples_per_step) + 1.0) / samples_per_step  # (S,) along each segment, the start excluded
    seg = path[:, :-1, None] + (path[:, 1:, None] - path[:, :-1, None]) * t[None, None, :, None]  # (K, N, S, 2)
    seg = seg.reshape(k, -1, 2)  # (K, N*S, 2)
    dist = np.sqrt(((seg[:, :, None, :] - pts[None, None]) ** 2).sum(-1))  # (K, N*S, M)
    return np.minimum(dist.min(axis=(1, 2)), geo.max_range)


# --------------------------------------------------------------------------- weights file
WEIGHTS_TYPE = "navwm-scorer-weights"
WEIGHTS_NAME = "foresight_weights.json"
WEIGHT_TERMS = ("progress", "safety", "intent", "goal")
OPTIONAL_TERMS = ("goal",)  # weights files written before the term existed leave it out: 0


@dataclass
class ForesightWeights:
    """Weights of the foresight scorer and where they came from (`chosen_on` must name the split)."""

    progress: float = 1.0  # per step of predicted goal progress
    safety: float = 1.0  # per unit of the safety term (in [-1, 0])
    intent: float = 1.0  # per nat of intent log-probability
    goal: float = 0.0  # per spacing unit of the goal scorer (the candidate's end from the estimated goal); 0: not used
    # Goal progress counts only while the critic puts the goal within this many steps of the current
    # frame: it ranks frames well near the goal and barely above chance 30+ steps away.
    trust_steps: float = math.inf
    # The goal term counts only while the critic puts the goal within this many steps (inf: always):
    # a goal far along the route is read in its straight-line direction, which the next steps of the
    # route need not take (docs/history.md, seventeenth stop: measured offline and in the loop).
    goal_trust_steps: float = math.inf
    scorer: str = "foresight"
    chosen_on: dict = field(default_factory=dict)  # the split record (navwm.data.validation.Carve.describe) and the objective

    def __post_init__(self):
        for t in WEIGHT_TERMS:
            v = getattr(self, t)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ScorerError(f"ForesightWeights.{t} must be a finite number >= 0, got {v!r}")
        for name in ("trust_steps", "goal_trust_steps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0):
                raise ScorerError(f"ForesightWeights.{name} must be a positive number of steps (inf: always), got {v!r}")
        if self.scorer != "foresight":
            raise ScorerError(f"ForesightWeights are the 'foresight' scorer's, got scorer {self.scorer!r}")

    def save(self, path: str | os.PathLike) -> Path:
        from navwm.data.gnm import atomic_write_text

        d = {"type": WEIGHTS_TYPE, "scorer": self.scorer, "weights": {t: float(getattr(self, t)) for t in WEIGHT_TERMS},
             "trust_steps": None if math.isinf(self.trust_steps) else float(self.trust_steps), "chosen_on": self.chosen_on}  # fmt: skip
        if not math.isinf(self.goal_trust_steps):  # written only when set: files of the default stay as they were
            d["goal_trust_steps"] = float(self.goal_trust_steps)
        atomic_write_text(Path(path), json.dumps(d, indent=1, sort_keys=True))
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ForesightWeights":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ScorerError(f"{path}: not a readable weights file ({e})") from e
        if not isinstance(d, dict) or d.get("type") != WEIGHTS_TYPE:
            raise ScorerError(f"{path}: not a scorer weights file (type tag must be {WEIGHTS_TYPE!r})")
        if d.get("scorer") != "foresight":
            raise ScorerError(f"{path}: weights for scorer {d.get('scorer')!r}, not for 'foresight'")
        w = d.get("weights")
        if not isinstance(w, dict) or not set(WEIGHT_TERMS) - set(OPTIONAL_TERMS) <= set(w) <= set(WEIGHT_TERMS):
            raise ScorerError(f"{path}: weights must name {WEIGHT_TERMS} ({OPTIONAL_TERMS} may be left out), got {sorted(w) if isinstance(w, dict) else w!r}")
        w = {t: 0.0 for t in OPTIONAL_TERMS} | w
        if not (d.get("chosen_on") or {}).get("split"):
            raise ScorerError(f"{path}: the file does not say which split chose the weights ('chosen_on.split')")
        trust = d.get("trust_steps")
        goal_trust = d.get("goal_trust_steps")
        return cls(**{t: w[t] for t in WEIGHT_TERMS}, trust_steps=math.inf if trust is None else trust,
                   goal_trust_steps=math.inf if goal_trust is None else goal_trust, chosen_on=d["chosen_on"])  # fmt: skip


# --------------------------------------------------------------------------- the scorers
def _need(inp: ScoreInputs, scorer: str, *names: str):
    missing = [n for n in names if getattr(inp, n) is None]
    if missing:
        raise ScorerError(f"scorer {scorer!r} needs {', '.join(missing)}")
    return [getattr(inp, n) for n in names]


def _logp(probs) -> np.ndarray:
    return np.log(np.maximum(np.asarray(probs, np.float64), 1e-12))


def _latent_distance(inp: ScoreInputs, scorer: str) -> np.ndarray:
    lat, goal = _need(inp, scorer, "latents", "goal_latent")
    z = torch.as_tensor(lat).float()[:, -1]  # (K, C, h, w)
    g = torch.as_tensor(goal).float().to(z.device)
    if g.shape != z.shape[1:]:
        raise ScorerError(f"scorer {scorer!r}: goal latent of shape {tuple(g.shape)}, the imagined latents are {tuple(z.shape[1:])}")
    return ((z - g) ** 2).flatten(1).mean(1).cpu().double().numpy()  # (K,)


def score_latent(inp: ScoreInputs) -> np.ndarray:
    return -_latent_distance(inp, "latent")


def score_latent_intent(inp: ScoreInputs) -> np.ndarray:
    d = _latent_distance(inp, "latent_intent")
    (probs,) = _need(inp, "latent_intent", "probs")
    return -d / max(float(np.median(d)), 1e-12) + inp.intent_weight * _logp(probs)


def _last_and_goal(inp: ScoreInputs, scorer: str) -> tuple[np.ndarray, np.ndarray]:
    frames, goal = _need(inp, scorer, "frames", "goal_frame")
    last = np.asarray(frames)[:, -1]  # (K, H, W, 3)
    goal = np.asarray(goal)
    if goal.shape != last.shape[1:]:
        raise ScorerError(f"scorer {scorer!r}: goal frame of shape {goal.shape}, the imagined frames are {last.shape[1:]}")
    return last, np.broadcast_to(goal, last.shape)


def score_ssim(inp: ScoreInputs) -> np.ndarray:
    return metrics.ssim(*_last_and_goal(inp, "ssim"))


def score_psnr(inp: ScoreInputs) -> np.ndarray:
    return metrics.psnr(*_last_and_goal(inp, "psnr"))


def score_intent(inp: ScoreInputs) -> np.ndarray:
    (probs,) = _need(inp, "intent", "probs")
    return _logp(probs)


@torch.no_grad()
def critic_distances(critic, latents, goal_latent, obs_latent=None) -> tuple[np.ndarray, float | None]:
    """(D(z_kn, g) (K, F) steps, D(z_obs, g) or None) by the critic's same-route head
    (GoalDistanceCritic.route_distance), one batch."""
    z = torch.as_tensor(latents).float()  # (K, F, C, h, w)
    g = torch.as_tensor(goal_latent).float()
    c, h = critic.config.latent_channels, critic.config.latent_size
    if tuple(g.shape) != (c, h, h):
        raise ScorerError(f"the critic needs a goal latent of shape {(c, h, h)}, got {tuple(g.shape)} (a goal image of the wrong size?)")
    if z.ndim != 5 or tuple(z.shape[2:]) != (c, h, h):
        raise ScorerError(f"the critic needs imagined latents (K, F, {c}, {h}, {h}), got {tuple(z.shape)}")
    d = critic.route_distance(z.flatten(0, 1), g[None]).view(z.shape[0], z.shape[1]).double().numpy()
    d0 = None
    if obs_latent is not None:
        d0 = float(critic.route_distance(torch.as_tensor(obs_latent).float()[None], g[None])[0])
    return d, d0


def score_progress(inp: ScoreInputs) -> np.ndarray:
    lat, goal, critic = _need(inp, "progress", "latents", "goal_latent", "critic")
    d, d0 = critic_distances(critic, lat, goal, inp.obs_latent)
    # Without the current frame every candidate shares the unknown D(z_obs, g): the ranking is the same.
    return (d0 if d0 is not None else 0.0) - d.mean(1)


def score_safety(inp: ScoreInputs) -> np.ndarray:
    geo = inp.geometry or FootprintGeometry()
    spacing = inp.spacing if inp.spacing is not None else 0.25
    d_safe = geo.radius + spacing  # the body ahead of the camera plus one more step
    if (inp.current_depth is not None or inp.extra_obstacles is not None) and inp.waypoints is not None:
        # The current frame's predicted depth swept along each path: measured on 24 test samples it is
        # within 4 cm (seen) / 7 cm (unseen) of the recorded depth below 2 m, while the maps world
        # reasoning predicts AT future poses put walls 0.8 m away at 2.5-5 m (the term never fired).
        wp = np.asarray(inp.waypoints, np.float64)[..., :2] * spacing  # (K, N, 2) metres
        c = path_clearance(known_obstacles(inp, geo), wp, geo)  # (K,)
        # Clearance from the path's centre line: the body's radius is inside it already.
        return -np.maximum(0.0, d_safe - c) / d_safe
    (depth,) = _need(inp, "safety", "depth")
    c = footprint_clearance(depth, inp.semantic, geo)  # (K, N) metres
    return -np.maximum(0.0, d_safe - c.min(1)) / d_safe


def known_obstacles(inp: ScoreInputs, geo: FootprintGeometry) -> np.ndarray:
    """(M, 2) metres (forward, left): the obstacles of the current frame's predicted depth and the
    remembered ones (`extra_obstacles`)."""
    pts = [obstacle_points(inp.current_depth, inp.current_semantic, geo)] if inp.current_depth is not None else []
    if inp.extra_obstacles is not None:
        pts.append(np.asarray(inp.extra_obstacles, np.float64).reshape(-1, 2))
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def progress_counts(w: ForesightWeights, d0: float | None) -> bool:
    """Whether the foresight score's progress term counts, given the critic's steps D(z_obs, g) from
    the current frame to the goal (None: unknown)."""
    return w.progress > 0 and (math.isinf(w.trust_steps) or (d0 is not None and d0 <= w.trust_steps))


@torch.no_grad()
def current_distance(critic, obs_latent, goal_latent) -> float:
    """D(z_obs, g): the critic's steps from the current frame's latent (C, h, w) to the goal's."""
    c, h = critic.config.latent_channels, critic.config.latent_size
    for what, z in (("goal", goal_latent), ("current frame", obs_latent)):
        if tuple(torch.as_tensor(z).shape) != (c, h, h):
            raise ScorerError(f"the critic needs a {what} latent of shape {(c, h, h)}, got {tuple(torch.as_tensor(z).shape)} (an image of the wrong size?)")
    return float(critic.route_distance(torch.as_tensor(obs_latent).float()[None], torch.as_tensor(goal_latent).float()[None])[0])


def score_foresight(inp: ScoreInputs) -> np.ndarray:
    (w,) = _need(inp, "foresight", "weights")
    total = w.intent * score_intent(inp)
    d0 = None
    if w.progress > 0 or (w.goal > 0 and not math.isinf(w.goal_trust_steps)):
        goal, critic = _need(inp, "foresight", "goal_latent", "critic")
        d0 = current_distance(critic, inp.obs_latent, goal) if inp.obs_latent is not None else None
    if w.progress > 0 and progress_counts(w, d0):  # only then are the imagined frames read (frames_read)
        (lat,) = _need(inp, "foresight", "latents")
        d, _ = critic_distances(critic, lat, goal)
        total = total + w.progress * ((d0 if d0 is not None else 0.0) - d.mean(1))
    if w.safety > 0:
        total = total + w.safety * score_safety(inp)
    if w.goal > 0 and (math.isinf(w.goal_trust_steps) or (d0 is not None and d0 <= w.goal_trust_steps)):
        total = total + w.goal * score_goal(inp)
    return total


def score_goal(inp: ScoreInputs) -> np.ndarray:
    (wp, est) = _need(inp, "goal", "waypoints", "goal_estimate")
    ends = np.asarray(wp, np.float64)[:, -1, :2]  # (K, 2)
    target = np.asarray(est, np.float64)[:2]
    reach = float(np.linalg.norm(ends, axis=1).max())
    norm = float(np.linalg.norm(target))
    if norm > reach > 0:  # a goal beyond the horizon: head for the point of its direction within reach
        target = target * (reach / norm)
    if inp.goal_measure not in GOAL_MEASURES:
        raise ScorerError(f"goal_measure must be one of {GOAL_MEASURES}, got {inp.goal_measure!r}")
    if inp.goal_field is not None:  # round the mapped obstacles (navwm.eval.memory, map), in metres
        (sp,) = _need(inp, "goal", "spacing")
        return -np.asarray(inp.goal_field(target * sp)(ends * sp), np.float64) / sp
    if inp.goal_measure == "path" and norm <= reach:
        # + a tenth of the end's distance: a goal behind the robot is nearest every path at its start, and
        # the ends then break the tie as the "end" measure would
        return -(closest_approach(np.asarray(wp, np.float64)[..., :2], target) + PATH_END_WEIGHT * np.linalg.norm(ends - target, axis=1))
    return -np.linalg.norm(ends - target, axis=1)


def closest_approach(paths: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(K,) the distance from `point` (2,) to each polyline of `paths` (K, N, 2) that starts at the
    origin (the robot) and runs through its N waypoints: min over its segments of the point-segment
    distance (same units as the inputs)."""
    p = np.asarray(paths, np.float64)
    q = np.asarray(point, np.float64).reshape(1, 1, 2)
    a = np.concatenate([np.zeros((len(p), 1, 2)), p[:, :-1]], 1)  # (K, N, 2) segment starts
    d = p - a  # (K, N, 2)
    t = np.clip(((q - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)  # (K, N)
    return np.linalg.norm(a + t[..., None] * d - q, axis=-1).min(1)


@dataclass(frozen=True)
class Scorer:
    name: str
    fn: Callable[[ScoreInputs], np.ndarray]
    needs_world_model: bool = False
    needs_intent: bool = False
    needs_critic: bool = False
    needs_reasoning: bool = False
    needs_goal_head: bool = False
    # The imagined frames the score reads: "last" (each candidate's frame N), "all", "none", or
    # "weights" (foresight: all of them while its progress term counts, else none; `frames_read`).
    reads: str = "none"

    @property
    def imagines(self) -> bool:
        return self.needs_world_model

    @property
    def description(self) -> str:
        """Its row of the module docstring's table (needs, then the formula's first line)."""
        return next(ln.split(maxsplit=1)[1].strip() for ln in __doc__.splitlines() if ln.strip().startswith(self.name + " "))


REGISTRY: dict[str, Scorer] = {s.name: s for s in (
    Scorer("latent", score_latent, needs_world_model=True, reads="last"),
    Scorer("latent_intent", score_latent_intent, needs_world_model=True, needs_intent=True, reads="last"),
    Scorer("ssim", score_ssim, needs_world_model=True, reads="last"),
    Scorer("psnr", score_psnr, needs_world_model=True, reads="last"),
    Scorer("intent", score_intent, needs_intent=True),
    Scorer("progress", score_progress, needs_world_model=True, needs_critic=True, reads="all"),
    Scorer("safety", score_safety, needs_reasoning=True),
    Scorer("goal", score_goal, needs_goal_head=True),
    Scorer("foresight", score_foresight, needs_world_model=True, needs_intent=True, needs_critic=True, needs_reasoning=True, reads="weights"),
)}  # fmt: skip
SCORERS = tuple(REGISTRY)


def get(name: str) -> Scorer:
    if name not in REGISTRY:
        raise ScorerError(f"unknown scorer {name!r}; choose from {SCORERS}")
    return REGISTRY[name]


def frames_read(name: str, weights: ForesightWeights | None = None, d0: float | None = None) -> str:
    """Which imagined frames scorer `name` reads for one decision: "last", "all" or "none" (for
    "foresight", from its `weights` and the critic's D(z_obs, g) = `d0`, as `score_foresight` decides).
    A planner that imagines only these before it chooses (navwm.explore) picks what imagining every
    frame would pick."""
    s = get(name)
    if s.reads != "weights":
        return s.reads
    if weights is None:
        raise ScorerError(f"scorer {name!r}: which frames it reads depends on its weights, none given")
    return "all" if progress_counts(weights, d0) else "none"


def missing_needs(name: str, *, world_model: bool, intent: bool, critic: bool, reasoning: bool, goal_head: bool = False) -> list[str]:
    """What a checkpoint lacks to run scorer `name` (empty: it can). A caller that does not say
    whether the checkpoint has a goal estimate (a goal head, or a critic with a pose head) is taken not to have one."""
    s = get(name)
    have = {"world model": world_model, "intent probabilities": intent, "critic": critic, "world reasoning": reasoning, "goal estimate": goal_head}
    need = {"world model": s.needs_world_model, "intent probabilities": s.needs_intent, "critic": s.needs_critic, "world reasoning": s.needs_reasoning,
            "goal estimate": s.needs_goal_head}  # fmt: skip
    return [k for k in need if need[k] and not have[k]]


def score(name: str, inputs: ScoreInputs) -> np.ndarray:
    """Scores (K,) float64 of scorer `name`; NaN never wins (the planner maps it to -inf)."""
    out = np.asarray(get(name).fn(inputs), np.float64)
    if out.ndim != 1:
        raise ScorerError(f"scorer {name!r} returned shape {out.shape}, expected (K,)")
    return out
