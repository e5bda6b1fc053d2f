"""Planners over the NavWM world model (paper section 3.5 "visual foresight"; 4.3-4.4, Table 4, Fig. 5).

    plan        the visual-foresight planner: the model proposes K candidate trajectories, the world
                model imagines every candidate's N future frames in one batch, a scorer measures how
                well each candidate's foresight matches the goal image, the best one wins
    cem_plan    the NWM-style comparison point (Bar et al. 2025, "standalone planning"): sample
                straight-line action sequences (constant speed and turn rate), imagine their end
                frames, score them against the goal, refit a Gaussian to the elites, iterate
    sample / intent policies (`policy_plan`): no world model, a candidate drawn by intent probability
                or the most probable one (the "raw sampling" rows of Tables 1, 3 and 4)

Scorers: the registry of navwm.eval.scorers (name, what each needs, its formula); `SCORERS` are its
names. The foresight planner asks world reasoning for the candidates' future depth / semantics only
when its scorer needs them (safety, foresight) and the critic only when it reads goal progress.
Which scorer is the default, and how each one fares, is measured in docs/results.md, not here.

Cost: `count_network_evals` hooks the backbone and the CDiT (`Predictor.network_modules`) and counts their forward calls and
the frames they processed (one CDiT "frame evaluation" = one latent frame through the CDiT at one
Euler step); `PlanResult.cost` carries that and the wall time of the decision.

Letters: K candidates, S CEM samples, N horizon, C latent channels, h latent size, H x W pixels.
Waypoints are (x, y, yaw) in spacing units in the current robot frame (navwm.geometry).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

import cv2
import numpy as np
import torch
from torch import nn

from navwm.eval import metrics
from navwm.eval import scorers as scoring
from navwm.eval.memory import goal_key
from navwm.eval.scorers import REGISTRY, SCORERS, ForesightWeights, ScoreInputs
from navwm.robot.kinematics import KinematicsConfig, integrate

IMAGINING_SCORERS = tuple(n for n in SCORERS if REGISTRY[n].needs_world_model)
# Scorers a CEM sample can take: it has no intent probability and no world-reasoning query of its own.
CEM_SCORERS = tuple(n for n in IMAGINING_SCORERS if not REGISTRY[n].needs_intent and not REGISTRY[n].needs_reasoning)
DEFAULT_SCORER = "latent_intent"
DEFAULT_CEM_SCORER = "ssim"
POLICIES = ("foresight", "cem", "sample", "intent")


class PlannerError(ValueError):
    """A planner was asked for something the checkpoint cannot do (e.g. foresight without a world model)."""


@dataclass(frozen=True)
class ArrivalRule:
    """The goal-approach rule of the foresight planner (issue 14).

    Image-goal episodes fail at the end: the robot follows the route but arrives 0.5-1.5 m beside
    the goal and drives past it. The rule looks for the goal among the imagined frames: s_kn =
    SSIM(frame_kn, goal) over the competing candidates k and their imagined steps n, s_0 =
    SSIM(current frame, goal). When max s_kn >= `min_ssim` and exceeds s_0 by `min_gain` (the goal is
    in reach of the horizon), the candidate k* holding the best match is chosen, whatever the score
    said, and only its first n* waypoints are executed (it stops where it imagines the goal).
    """

    min_ssim: float = 0.45
    min_gain: float = 0.1

    def __post_init__(self):
        if not (-1.0 <= self.min_ssim <= 1.0 and 0.0 <= self.min_gain <= 2.0):
            raise ValueError(f"ArrivalRule needs min_ssim in [-1, 1] and min_gain in [0, 2], got {self.min_ssim}, {self.min_gain}")


def apply_arrival(rule: ArrivalRule, frames: np.ndarray, goal_frame: np.ndarray, obs_frame: np.ndarray,
                  scores: np.ndarray) -> tuple[int, int] | None:  # fmt: skip
    """(k*, n* = waypoints to execute) when `rule` fires on imagined frames (K, N, H, W, 3) uint8 against
    the goal and current frames (H, W, 3) uint8 at the model size; None otherwise. Candidates whose
    score is -inf (outside top_k) do not compete."""
    k, n = frames.shape[:2]
    sim = np.asarray(metrics.ssim(frames.reshape(k * n, *frames.shape[2:]), np.broadcast_to(goal_frame, (k * n, *goal_frame.shape))),
                     np.float64).reshape(k, n)  # fmt: skip
    sim[~np.isfinite(np.asarray(scores, np.float64))] = -np.inf
    best = float(sim.max())
    if best < rule.min_ssim or best - float(metrics.ssim(obs_frame, goal_frame)) < rule.min_gain:
        return None
    kk, nn = np.unravel_index(int(np.argmax(sim)), sim.shape)
    return int(kk), int(nn) + 1


@dataclass
class PlannerConfig:
    """The visual-foresight planner."""

    scorer: str = DEFAULT_SCORER
    top_k: int | None = None  # only the k most probable candidates compete (the K sweep, Fig. 5)
    intent_weight: float = 1.0  # w of latent_intent
    steps: int | None = None  # Euler steps of the world model (None: the checkpoint's default)
    seed: int = 0  # noise of the world-model sampler
    weights: ForesightWeights | None = None  # the foresight scorer's (None: the checkpoint's foresight_weights.json)
    arrival: "ArrivalRule | None" = None  # the goal-approach rule (None: off)
    # Motion primitives (forward step spacing units, turn rad per step), held for the N steps, that
    # compete beside the K proposals: the proposals all drive 0.5-1.4 m forward within +-45 degrees,
    # so a goal beside or behind the robot, or a wall ahead, leaves no candidate that turns. () = off.
    primitives: tuple[tuple[float, float], ...] = ()
    # Steered copies of the most probable proposal (degrees, each nonzero, |d| <= 45), appended after the
    # proposals and before the primitives: the proposal's path rotated about the robot by d (each
    # waypoint's position and yaw), keeping its intent probability, so the goal and safety terms can
    # correct its heading at no cost to the intent term. Why: with expert targets the K proposals
    # collapse onto one path (docs/history.md, eighth stop), and a goal 6-10 degrees off its heading at
    # 4-5 m is passed 0.6 m to the side, the closed loop's near misses (eleventh stop). () = off.
    steer: tuple[float, ...] = ()
    # "all": every candidate's N frames imagined and decoded (the pictures, the imagined-mode rollouts
    # and the arrival rule show or read them); "scored": only the frames the scorer reads
    # (navwm.eval.scorers.frames_read: each candidate's last frame for the latent / pixel scorers,
    # none beyond the foresight weights' trust radius), decoded only for the pixel scorers. The same
    # choice, sooner: closed-loop rollouts use it (navwm-eval), where nothing looks at the frames.
    imagine: str = "all"
    # How the goal term measures a candidate (navwm.eval.scorers, goal): "end" (its last waypoint) or
    # "path" (its closest approach, while the goal lies within the candidates' reach).
    goal_measure: str = "end"
    # Metres (0: off): while the goal estimate lies within this radius, only the pick's first waypoint is
    # executed (PlanResult.stop_after = 1), so the robot replans at every step on its final approach
    # instead of every `execute` steps: a goal passed 0.65 m to the side at 0.25 m a step is a goal missed.
    approach_radius: float = 0.0
    # Metres (0: off): while the goal estimate lies within this radius, the foresight scorer's intent term
    # is dropped and the goal term picks the approach. Why: with the true goal pose, 8 of 18 seen failures
    # drove past a goal 0.6-3.4 m beside the path, the most probable (straight) candidate kept by an
    # intent log-probability gap (0.8 against 0.02) that the goal term's metre or two cannot outbid
    # (docs/history.md, fourteenth stop). Near the goal the intent prior, trained on routes that pass
    # through the goal frame rather than turn to it, has nothing left to say.
    near_goal: float = 0.0
    # With near_goal: the foresight scorer's progress weight within that radius (None: unchanged), so
    # the critic's steps to the goal along each candidate's imagined frames, not the goal estimate,
    # pick the last metres (the pose head's readings within 1 m are off by a median 67 degrees along
    # the validation rollouts, docs/history.md, seventeenth stop). Measured at 2 with near_goal 2: 26/50
    # validation episodes against 23/50, and in the report's loop 0.45 / 0.12 against 0.42 / 0.23 (the
    # forest loses: its critic distances are as unsure as its range), so unset by default.
    near_progress: float | None = None
    # Read a near goal with the goal verifier too (navwm.model.goal_verifier: the current frame warped by
    # its predicted depth to candidate goal poses, a learned match against the goal image; the checkpoint's
    # goal_verifier/): while the critic puts the goal within the verifier's near_m, the estimate combines
    # both readings. The critic reads a goal in view 15-45 degrees aside as nearly "ahead"; with the
    # verifier (circular mean within 3 m) the validation closed loop reached 35/50 against 23/50, the seen
    # test 15/40 against 17/40, the unseen 13/40 against 6/40 (docs/history.md, twentieth stop).
    # Off by default: a reading costs 0.6-0.9 s at one thread (a 630-pose grid).
    verify_goal: bool = False
    # Metres (0: off): while this decision's goal reading lies within this radius, one more candidate
    # competes after the steered copies and the primitives: the unicycle arc from the robot, tangent to
    # its heading, through the goal estimate (`goal_seek_waypoints`), at most a recorded step long and
    # within the robot's turn rate a step, with the most probable proposal's probability. Why: near the
    # goal the K proposals end 0.5-1.4 m ahead within +-45 degrees, so the candidate ending nearest a
    # goal 1 m away 30 degrees aside still ends 0.3-0.5 m from it; the robot passes it at 0.54-0.74 m
    # (success is 0.5 m) and the goal slides out of view (docs/history.md, twenty-first stop). Along the
    # arc the goal's bearing halves, so it stays in view. It reads the decision's own reading (before a
    # memory's fusion).
    seek_goal: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.seek_goal) and self.seek_goal >= 0):
            raise ValueError(f"PlannerConfig.seek_goal must be a finite number of metres >= 0 (0: off), got {self.seek_goal!r}")
        if self.near_progress is not None and not (math.isfinite(self.near_progress) and self.near_progress >= 0):
            raise ValueError(f"PlannerConfig.near_progress must be a finite weight >= 0 (None: unchanged), got {self.near_progress!r}")
        if not (math.isfinite(self.near_goal) and self.near_goal >= 0):
            raise ValueError(f"PlannerConfig.near_goal must be a finite number of metres >= 0 (0: off), got {self.near_goal!r}")
        if not (math.isfinite(self.approach_radius) and self.approach_radius >= 0):
            raise ValueError(f"PlannerConfig.approach_radius must be a finite number of metres >= 0 (0: off), got {self.approach_radius!r}")
        if self.goal_measure not in scoring.GOAL_MEASURES:
            raise ValueError(f"PlannerConfig.goal_measure must be one of {scoring.GOAL_MEASURES}, got {self.goal_measure!r}")
        if self.imagine not in ("all", "scored"):
            raise ValueError(f"PlannerConfig.imagine must be 'all' or 'scored', got {self.imagine!r}")
        self.primitives = tuple((float(v), float(w)) for v, w in self.primitives)
        for v, w in self.primitives:
            if not (np.isfinite(v) and np.isfinite(w) and 0.0 <= v <= 2.0 and abs(w) <= 1.0):
                raise ValueError(f"PlannerConfig.primitives: each is (forward step in [0, 2] spacing units, turn in [-1, 1] rad per step), got {(v, w)}")
        self.steer = tuple(float(d) for d in self.steer)
        for d in self.steer:
            if not (math.isfinite(d) and 0.0 < abs(d) <= 45.0):
                raise ValueError(f"PlannerConfig.steer: each is a nonzero rotation of at most 45 degrees either way, got {d!r}")
        if self.scorer not in SCORERS:
            raise ValueError(f"PlannerConfig.scorer must be one of {SCORERS}, got {self.scorer!r}")
        if self.top_k is not None and self.top_k < 1:
            raise ValueError(f"PlannerConfig.top_k must be >= 1 or None, got {self.top_k}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"PlannerConfig.steps must be >= 1 or None, got {self.steps}")
        if self.intent_weight < 0:
            raise ValueError(f"PlannerConfig.intent_weight must be >= 0, got {self.intent_weight}")


# The closed loop's chosen approach settings (issue 14): the near-goal mode, the gated goal verifier and the arc to a
# near goal; and the chosen episode memory (navwm.eval.memory) for the rows that cut contacts: felt contacts and the
# escape turn, without the map (its geodesic goal term lost fresh forest episodes, 10 against 13 of 48). Chosen on the
# fresh validation sets (scenes/fresh_validation.json, fresh_validation_unseen.json: scenes no part of NavWM trained
# on), never on test; docs/history.md, twenty-second and twenty-third stops, has the measurements. `navwm-eval
# --chosen-loop` / `--memory chosen`, scripts/eval-report and the explorer's rollout tab read them from here.
CHOSEN_LOOP = {"near_goal": 2.0, "verify_goal": True, "seek_goal": 2.0}
CHOSEN_MEMORY = "bumps,escape"


def chosen_loop(config: PlannerConfig, predictor=None) -> PlannerConfig:
    """`config` with CHOSEN_LOOP's settings. With a `predictor` that has no goal verifier (a checkpoint without
    goal_verifier/), the verifier is left off and the rest applies."""
    settings = dict(CHOSEN_LOOP)
    if predictor is not None and getattr(predictor, "goal_verifier", None) is None:
        settings["verify_goal"] = False
    return dataclasses.replace(config, **settings)


@dataclass
class CEMConfig:
    """The NWM-style cross-entropy-method planner over constant (speed, turn rate) action sequences."""

    samples: int = 32  # S sequences per iteration
    iterations: int = 3
    elites: int = 6  # kept per iteration; they also survive into the next population
    horizon: int | None = None  # steps of constant action (None: the model horizon N)
    init_speed: float = 1.0  # mean forward step, spacing units per step (1 = a recorded step)
    init_speed_std: float = 0.5
    init_turn_std: float = 0.25  # rad per step
    max_speed: float = 2.0  # spacing units per step; speeds are clipped to [0, max_speed]
    max_turn: float = 0.6  # rad per step; turn rates are clipped to [-max_turn, max_turn]
    min_std: float = 0.02  # floor of the refitted stds, so the search never collapses to a point
    scorer: str = DEFAULT_CEM_SCORER
    steps: int | None = None
    seed: int = 0

    def __post_init__(self):
        if self.samples < 2 or not 1 <= self.elites < self.samples:
            raise ValueError(f"CEMConfig needs samples >= 2 and 1 <= elites < samples, got {self.samples}, {self.elites}")
        if self.iterations < 1:
            raise ValueError(f"CEMConfig.iterations must be >= 1, got {self.iterations}")
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"CEMConfig.horizon must be >= 1 or None, got {self.horizon}")
        if self.scorer not in CEM_SCORERS:
            raise ValueError(f"CEMConfig.scorer must be one of {CEM_SCORERS} (CEM samples have no intent prior or reasoning query), got {self.scorer!r}")
        if min(self.max_speed, self.max_turn, self.min_std) <= 0 or min(self.init_speed_std, self.init_turn_std) < 0:
            raise ValueError("CEMConfig: max_speed, max_turn and min_std must be positive and the initial stds >= 0")


@dataclass
class PlanCost:
    """Network evaluations and wall time of one decision."""

    encoder_calls: int = 0  # backbone forward calls (batch rows summed in encoder_rows)
    encoder_rows: int = 0
    cdit_calls: int = 0  # batched CDiT forward calls (one per Euler step per imagine call)
    cdit_frames: int = 0  # latent frames through the CDiT, summed over calls (frames x Euler steps)
    frames_imagined: int = 0  # distinct imagined frames
    wall_ms: float = 0.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class PlanResult:
    """One decision of a planner.

    candidates (C, N, 3) are the trajectories that competed (the K proposals, or the CEM samples
    of its last iteration); `index` is the winner's row; scores (C,) higher is better, -inf for
    candidates that did not compete (outside top_k).
    """

    planner: str  # "foresight" | "cem" | "sample" | "intent"
    scorer: str
    index: int
    scores: np.ndarray  # (C,)
    candidates: np.ndarray  # (C, N, 3) spacing units
    explanation: str
    probs: np.ndarray | None = None  # (C,) intent probabilities (proposal-based planners)
    frames: np.ndarray | None = None  # (C, F, H, W, 3) uint8 imagined frames (F = N, or 1 for CEM end frames)
    latents: torch.Tensor | None = None  # (C, F, C, h, w)
    cost: PlanCost = field(default_factory=PlanCost)
    encoded: object | None = field(default=None, repr=False)  # navwm.model.navwm.Encoded, reused by rollouts
    prediction: object | None = field(default=None, repr=False)  # navwm.inference.Prediction
    stop_after: int | None = None  # waypoints to execute at most (the arrival rule's n*, 1 on the final approach); None: the caller's choice
    # The memory's escape turn (navwm.eval.memory) replaced the chosen candidate: (N, 3) spacing units.
    override: np.ndarray | None = None
    # The row of the goal-seeking arc among the candidates (PlannerConfig.seek_goal), None when this
    # decision had none.
    seek_index: int | None = None

    @property
    def waypoints(self) -> np.ndarray:
        """(N, 3) the trajectory executed: the chosen candidate, or the escape turn that replaced it."""
        return self.override if self.override is not None else self.candidates[self.index]


# ---------------------------------------------------------------------------------------------
# Counting network evaluations


@contextlib.contextmanager
def count_network_evals(predictor) -> Iterator[PlanCost]:
    """Count backbone / CDiT forward calls of `predictor.network_modules()` inside the block; times the block."""
    cost = PlanCost()
    hooks = []

    def on_cdit(_m, inputs, _out):
        cost.cdit_calls += 1
        cost.cdit_frames += int(inputs[0].shape[0])

    def on_encoder(_m, inputs, _out):
        cost.encoder_calls += 1
        cost.encoder_rows += int(inputs[0].shape[0])

    mods = predictor.network_modules()
    for name, fn in (("world_model", on_cdit), ("backbone", on_encoder)):
        mod = mods.get(name)
        if isinstance(mod, nn.Module):
            hooks.append(mod.register_forward_hook(fn))
    t0 = time.perf_counter()
    try:
        yield cost
    finally:
        cost.wall_ms = 1e3 * (time.perf_counter() - t0)
        for h in hooks:
            h.remove()


# ---------------------------------------------------------------------------------------------
# Scoring


def _as_model_frame(img, size: int) -> np.ndarray:
    """A goal image (H, W, 3) uint8 or float [0, 1], or (3, H, W) float tensor -> (size, size, 3) uint8."""
    if isinstance(img, torch.Tensor):
        a = img.detach().cpu().float()
        a = a.permute(1, 2, 0) if a.ndim == 3 and a.shape[0] == 3 else a
        img = (a.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"a goal image must be (H, W, 3), got shape {a.shape}")
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255.0 + 0.5).astype(np.uint8)
    if a.shape[:2] != (size, size):
        a = cv2.resize(a, (size, size), interpolation=cv2.INTER_AREA)
    return a


def check_goal_image(goal, obs, size: int) -> None:
    """A goal image must come at the observation's size or the model's (size x size): anything else is
    another camera or a mistake, and resizing it silently would score against a distorted goal."""
    g = np.asarray(goal.detach().cpu() if isinstance(goal, torch.Tensor) else goal)
    if isinstance(goal, torch.Tensor) and g.ndim == 3 and g.shape[0] == 3:
        g = g.transpose(1, 2, 0)
    if g.ndim != 3 or g.shape[-1] != 3:
        raise PlannerError(f"a goal image must be (H, W, 3) RGB, got shape {g.shape}")
    allowed = {(size, size)}
    if obs is not None:
        o = np.asarray(obs.detach().cpu() if isinstance(obs, torch.Tensor) else obs)
        if isinstance(obs, torch.Tensor) and o.ndim == 3 and o.shape[0] == 3:
            o = o.transpose(1, 2, 0)
        allowed.add(tuple(o.shape[:2]))
    if tuple(g.shape[:2]) not in allowed:
        raise PlannerError(f"goal image of size {g.shape[1]}x{g.shape[0]} (W x H): it must match the observation or the model's {size}x{size}")


def choose(scores: np.ndarray, probs: np.ndarray | None = None, top_k: int | None = None) -> tuple[int, np.ndarray]:
    """(winner index, masked scores): only the top_k most probable candidates compete."""
    s = np.asarray(scores, np.float64).copy()
    if top_k is not None and probs is not None and top_k < len(s):
        keep = np.argsort(-np.asarray(probs), kind="stable")[:top_k]
        mask = np.ones(len(s), bool)
        mask[keep] = False
        s[mask] = -np.inf
    s = np.where(np.isnan(s), -np.inf, s)
    return int(np.argmax(s)), s


def explain(planner: str, scorer: str, index: int, scores: np.ndarray, candidates: np.ndarray, spacing: float,
            probs: np.ndarray | None = None) -> str:  # fmt: skip
    """Why the winner won: its score against the runner-up, its intent probability, where it goes."""
    s = np.asarray(scores, np.float64)
    competing = np.isfinite(s)
    parts = [f"{planner}: candidate {index} of {int(competing.sum())} competing wins on '{scorer}' with score {s[index]:.4g}"]
    others = np.where(competing & (np.arange(len(s)) != index))[0]
    if len(others):
        ru = int(others[np.argmax(s[others])])
        parts.append(f"runner-up {ru} scores {s[ru]:.4g} (margin {s[index] - s[ru]:.4g})")
    if probs is not None:
        p = np.asarray(probs, np.float64)
        rank = int((p > p[index]).sum()) + 1
        parts.append(f"intent probability {p[index]:.3f} (rank {rank} of {len(p)})")
    end = np.asarray(candidates)[index, -1]
    dist_m = float(np.hypot(end[0], end[1]) * spacing)
    bearing = float(np.degrees(np.arctan2(end[1], end[0])))
    parts.append(f"it ends {dist_m:.2f} m away at bearing {bearing:+.0f} deg, heading {np.degrees(end[2]):+.0f} deg")
    return "; ".join(parts)


RECOGNISED_P_FAR = 0.1  # goal_reading_note: the far gate's measured threshold (navwm.eval.memory.MemoryConfig.far_gate)


def goal_reading_note(estimate: np.ndarray, spacing: float, p_far: float | None) -> str:
    """Where the goal is read (the critic's pose head: range, bearing) and whether the critic recognises
    it in this frame (its p_far, `Predictor.critic_far_probability`, at most RECOGNISED_P_FAR): what a
    user needs to judge the goal term. Along the closed loop a reading the critic does not recognise is
    mostly of a goal out of view (docs/history.md, seventeenth stop: bench/goal_recognition.py)."""
    e = np.asarray(estimate, np.float64)
    text = f"goal read {float(np.hypot(e[0], e[1])) * spacing:.2f} m away at bearing {float(np.degrees(np.arctan2(e[1], e[0]))):+.0f} deg"
    if p_far is None:
        return text
    if p_far <= RECOGNISED_P_FAR:
        return text + f", and the critic recognises the goal in this frame (p_far {p_far:.2f})"
    return text + f", but the critic does not recognise the goal in this frame (p_far {p_far:.2f}): it may be out of view, and the reading a guess"


# ---------------------------------------------------------------------------------------------
# Proposal-based planners


def _spacing(predictor, spacing) -> float:
    return float(spacing if spacing is not None else predictor.cfg.frames.spacing)


def _require(predictor, what: str, planner: str) -> None:
    if what == "trajectory" and not predictor.has_trajectory:
        raise PlannerError(f"{planner} needs candidate trajectories but this checkpoint has no action prediction (trajectory.enabled = false); use the CEM planner")
    if what == "world_model" and not predictor.has_world_model:
        raise PlannerError(f"{planner} needs imagination but this checkpoint has no world model (world_model.enabled = false); use the 'sample' or 'intent' policy")


def _require_scorer(predictor, name: str, weights) -> None:
    """PlannerError naming what the checkpoint lacks for scorer `name`."""
    if name == "foresight" and weights is None:
        raise PlannerError("scorer 'foresight' needs weights: a foresight_weights.json beside the checkpoint (navwm-choose-weights) or PlannerConfig.weights")
    missing = scoring.missing_needs(name, world_model=predictor.has_world_model, intent=predictor.has_trajectory,
                                    critic=predictor.critic is not None, reasoning=predictor.has_reasoning,
                                    goal_head=bool(getattr(predictor, "has_goal_estimate", False)))  # fmt: skip
    if missing:
        hint = " (a critic/ folder beside the model: navwm-train-critic)" if "critic" in missing else ""
        raise PlannerError(f"scorer {name!r} needs {', '.join(missing)}, which this checkpoint lacks{hint}")


def score_inputs(predictor, pred, goal_latent, goal_frame, enc=None, weights=None, intent_weight: float = 1.0, memory=None) -> ScoreInputs:
    """The `ScoreInputs` of one decision from a `Prediction` (its imagined latents / frames, depth and
    semantics when predicted) and the encoded goal; `enc` gives the current frame's latent, `memory`
    (navwm.eval.memory.NavMemory) the remembered obstacles."""
    sem = pred.semantic if pred.semantic is not None and pred.semantic.ndim == 4 else None  # feature mode: height decides alone
    fc = predictor.cfg.frames
    geo = scoring.FootprintGeometry(hfov_deg=fc.hfov_deg, camera_height=fc.camera_height)
    current = predictor.reason_current(enc) if enc is not None else None  # ((r, r), (r, r)) or None
    return ScoreInputs(latents=pred.latents, frames=pred.frames, goal_latent=goal_latent, goal_frame=goal_frame, probs=pred.probs,
                       obs_latent=enc.obs_latent[0] if enc is not None else None, depth=pred.depth, semantic=sem, spacing=pred.spacing,
                       critic=predictor.critic, weights=weights, intent_weight=intent_weight, geometry=geo,
                       current_depth=current[0] if current else None, current_semantic=current[1] if current else None,
                       waypoints=pred.waypoints, goal_estimate=pred.goal_estimate,
                       extra_obstacles=memory.obstacles() if memory is not None and memory.config.bumps else None)  # fmt: skip


def _imagine_scored(predictor, enc, pred, goal_latent, cfg: PlannerConfig, weights, sp: float) -> None:
    """PlannerConfig.imagine "scored": imagine into `pred` only the frames the scorer reads, each with
    its row of the z_0 that `Predictor.predict` draws for all of them from cfg.seed (NavWM.imagine:
    a frame depends on its pose and z_0 alone), so the scores are those of imagining everything."""
    reads = frames_to_imagine(predictor, cfg.scorer, weights, enc, goal_latent)
    if reads == "none":
        return
    wp = torch.as_tensor(np.asarray(pred.waypoints, np.float32), device=predictor.device)  # (K, N, 3)
    k, n = wp.shape[:2]
    gen = torch.Generator(device=predictor.device).manual_seed(int(cfg.seed))
    noise = predictor.imagine_noise(k * n, gen)  # predict's draw
    rows = torch.arange(k * n) if reads == "all" else torch.arange(k) * n + (n - 1)
    lat, prior = predictor.imagine_latents(enc, wp.reshape(-1, 3)[rows][None, None], sp, cfg.steps, noise=noise[rows])
    pred.latents = lat[0, 0].reshape(k, -1, *lat.shape[-3:])  # (K, F, C, h, w): F = N, or 1 (the last frames)
    if cfg.scorer in ("ssim", "psnr"):  # the pixel scorers read the last frames ("last": what was imagined), as shown
        pred.frames = predictor.render_imagined(lat[0, 0], prior)[0][:, None]  # (K, 1, S, S, 3)


def frames_to_imagine(predictor, scorer: str, weights, enc, goal_latent) -> str:
    """`navwm.eval.scorers.frames_read` for one decision: "last", "all" or "none"; for the foresight
    weights it asks the critic how far the goal is from the current frame (their trust radius)."""
    d0 = None
    if scorer == "foresight" and weights.progress > 0 and predictor.critic is not None and not math.isinf(weights.trust_steps):
        d0 = scoring.current_distance(predictor.critic, enc.obs_latent[0], goal_latent)
    return scoring.frames_read(scorer, weights, d0)


def warp_rows(prior, idx: torch.Tensor):
    """The geometric prior (a navwm.model.warp.Warp, fields (P, ...)) at rows idx (None stays None)."""
    if prior is None:
        return None
    return dataclasses.replace(prior, **{f.name: getattr(prior, f.name)[idx] for f in dataclasses.fields(prior)})


def plan(predictor, context, obs, goal, spacing: float | None = None, config: PlannerConfig | None = None, encoded=None,
         memory=None) -> PlanResult:  # fmt: skip
    """The visual-foresight planner: one decision for (context (M, H, W, 3), obs, goal) images.

    With scorer "intent" nothing is imagined (the no-world-model fallback). `encoded` reuses an
    already encoded observation (then the encoder cost is not counted again). `memory` (a
    navwm.eval.memory.NavMemory at this decision's pose) fuses the goal estimate over the episode,
    adds the remembered contacts to the safety term and may replace the pick by its escape turn.
    """
    cfg = config or PlannerConfig()
    _require(predictor, "trajectory", "the foresight planner")
    sc = scoring.get(cfg.scorer)
    if sc.needs_world_model:
        _require(predictor, "world_model", f"scorer {cfg.scorer!r}")
    if goal is None:
        raise PlannerError("image-goal planning needs a goal image")
    size = predictor.cfg.frames.image_size
    check_goal_image(goal, obs, size)
    weights = cfg.weights if cfg.weights is not None else predictor.foresight_weights
    _require_scorer(predictor, cfg.scorer, weights)
    if cfg.verify_goal and getattr(predictor, "goal_verifier", None) is None:
        raise PlannerError("verify_goal: this checkpoint has no goal verifier (its folder's goal_verifier/, navwm-train-goal-verifier)")
    sp = _spacing(predictor, spacing)
    with count_network_evals(predictor) as cost:
        enc = encoded if encoded is not None else predictor.encode(context, obs, goal)
        extra = {}
        if cfg.steer or cfg.primitives or cfg.seek_goal > 0:
            extra["extra_waypoints"] = functools.partial(_extra_candidates, cfg, predictor.cfg.frames.horizon, sp)
        if cfg.verify_goal:
            extra["verify_goal"] = True
        scored = cfg.imagine == "scored" and cfg.arrival is None  # the arrival rule reads every frame
        pred = predictor.predict(context, obs, goal, spacing=sp, imagine=sc.needs_world_model and not scored, reason=sc.needs_reasoning,
                                 steps=cfg.steps, seed=cfg.seed, encoded=enc, **extra)  # fmt: skip
        seek = len(pred.waypoints) - 1 if seeks_goal(cfg, pred.goal_estimate, sp) else None  # read before a memory's fusion
        goal_latent = None
        if sc.needs_world_model:  # (C, h, w), encoded once per decision
            g = getattr(enc, "goal_latent", None)
            goal_latent = g[0] if g is not None else predictor.encode_images(goal)[0]
        goal_frame = _as_model_frame(goal, size)
        if memory is not None and pred.goal_estimate is not None:
            pred.goal_measurement = pred.goal_estimate
            p_far = None
            if memory.config.far_gate > 0:  # the recognition gate reads the critic's p_far of this reading
                if predictor.critic is None:
                    raise PlannerError("memory far_gate needs a checkpoint with a critic (its p_far gates the goal readings)")
                p_far = predictor.critic_far_probability(enc.obs_latent, goal_latent[None] if goal_latent is not None else predictor.encode_images(goal))
            pred.goal_estimate = memory.goal_estimate(goal_key(goal), pred.goal_estimate, p_far=p_far)
        goal_m = float(np.hypot(*pred.goal_estimate[:2])) * sp if pred.goal_estimate is not None else None  # metres
        near = cfg.near_goal > 0 and cfg.scorer == "foresight" and goal_m is not None and goal_m < cfg.near_goal
        used = weights
        if near:
            used = dataclasses.replace(weights, intent=0.0, **({"progress": cfg.near_progress} if cfg.near_progress is not None else {}))
        if sc.needs_world_model and scored:  # after the goal estimate: near the goal the weights (so the frames read) differ
            _imagine_scored(predictor, enc, pred, goal_latent, cfg, used, sp)
        inputs = score_inputs(predictor, pred, goal_latent, goal_frame, enc, used, cfg.intent_weight, memory)
        inputs.goal_measure = cfg.goal_measure
        if memory is not None and memory.config.map:
            if inputs.current_depth is not None:
                memory.add_view(scoring.obstacle_points(inputs.current_depth, inputs.current_semantic, inputs.geometry))
            inputs.goal_field = memory.goal_field
        raw = scoring.score(cfg.scorer, inputs)
        if memory is not None and memory.config.explore:
            raw = raw + memory.explore_scores(np.asarray(pred.waypoints, np.float64)[:, -1, :2] * sp)
    if pred.latents is not None:
        cost.frames_imagined = int(np.prod(pred.latents.shape[:2]))
    idx, scores = choose(raw, pred.probs, cfg.top_k)
    stop, why = None, explain("foresight", cfg.scorer, idx, scores, pred.waypoints, sp, pred.probs)
    if near:
        why = f"near the goal (estimated within {cfg.near_goal:g} m): the intent term is dropped; " + why
    override = None
    if memory is not None and memory.config.escape and memory.last_contact:
        geo = inputs.geometry  # score_inputs always sets it
        pts = scoring.known_obstacles(inputs, geo)
        clear = scoring.path_clearance(pts, np.asarray(pred.waypoints, np.float64)[..., :2] * sp, geo)  # (K,) metres
        if float(clear.max()) < geo.radius:
            goal_xy = pred.goal_estimate[:2] if pred.goal_estimate is not None else None
            override, why = memory.escape_waypoints(lambda probes: scoring.path_clearance(pts, probes, geo), pred.waypoints.shape[1], goal_xy)
    if cfg.approach_radius > 0 and goal_m is not None and override is None and goal_m < cfg.approach_radius:
        stop = 1
        why = f"final approach: the goal is estimated {goal_m:.2f} m away, one waypoint before replanning; " + why
    if cfg.arrival is not None and pred.frames is not None:
        hit = apply_arrival(cfg.arrival, pred.frames, goal_frame, _as_model_frame(obs, size), scores)
        if hit is not None:
            idx, stop = hit
            why = f"goal in reach: candidate {idx} imagines it {stop} step(s) ahead (arrival rule); " + why
    return PlanResult(
        planner="foresight", scorer=cfg.scorer, index=idx, scores=scores, candidates=pred.waypoints, probs=pred.probs,
        frames=pred.frames, latents=pred.latents, cost=cost, encoded=enc, prediction=pred, explanation=why, stop_after=stop,
        override=override, seek_index=seek,
    )  # fmt: skip


def policy_plan(predictor, context, obs, goal, policy: str, spacing: float | None = None, rng: np.random.Generator | None = None,
                top_k: int | None = None, encoded=None) -> PlanResult:  # fmt: skip
    """The raw-sampling policies without imagination: "sample" draws a candidate with probability
    p_k (renormalised over the top_k), "intent" takes the most probable one."""
    if policy not in ("sample", "intent"):
        raise ValueError(f"policy_plan: policy must be 'sample' or 'intent', got {policy!r}")
    _require(predictor, "trajectory", f"policy {policy!r}")
    sp = _spacing(predictor, spacing)
    with count_network_evals(predictor) as cost:
        enc = encoded if encoded is not None else predictor.encode(context, obs, goal)
        pred = predictor.predict(context, obs, goal, spacing=sp, imagine=False, reason=False, encoded=enc)
    p = np.asarray(pred.probs, np.float64)
    _, masked = choose(np.log(np.maximum(p, 1e-12)), p, top_k)
    if policy == "intent":
        idx = int(np.argmax(masked))
        why = f"intent: the most probable candidate {idx} (p = {p[idx]:.3f})"
    else:
        q = np.where(np.isfinite(masked), p, 0.0)
        q = q / q.sum() if q.sum() > 0 else np.isfinite(masked) / np.isfinite(masked).sum()
        idx = int((rng or np.random.default_rng(0)).choice(len(q), p=q))
        why = f"sample: candidate {idx} drawn with probability {q[idx]:.3f}"
    return PlanResult(planner=policy, scorer="intent", index=idx, scores=masked, candidates=pred.waypoints, probs=pred.probs,
                      explanation=why, cost=cost, encoded=enc, prediction=pred)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# CEM


def _extra_candidates(cfg: PlannerConfig, n: int, spacing: float, waypoints: np.ndarray, probs: np.ndarray,
                      goal_estimate: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The planner's own candidates after the K proposals (`Predictor.predict`'s extra_waypoints):
    `cfg.steer`'s rotated copies of the most probable proposal, with its probability, then
    `cfg.primitives`, with the smallest proposal probability, then (`cfg.seek_goal`, while the goal
    estimate (4,) lies within it) the arc to the goal, with the most probable proposal's probability."""
    top = int(np.argmax(probs))
    parts, p = [], []
    if cfg.steer:
        parts.append(rotate_waypoints(waypoints[top], np.radians(cfg.steer)))
        p.append(np.full(len(cfg.steer), probs[top]))
    if cfg.primitives:
        v, w = np.array(cfg.primitives).T
        parts.append(straight_line_waypoints(v, w, n))
        p.append(np.full(len(cfg.primitives), probs.min()))
    if seeks_goal(cfg, goal_estimate, spacing):
        parts.append(goal_seek_waypoints(goal_estimate[:2], n, spacing))
        p.append(probs[top : top + 1])
    if not parts:
        return np.zeros((0, n, 3), np.float32), np.zeros(0, probs.dtype)
    return np.concatenate(parts).astype(np.float32), np.concatenate(p)


def seeks_goal(cfg: PlannerConfig, goal_estimate: np.ndarray | None, spacing: float) -> bool:
    """Whether this decision adds the goal-seeking arc (PlannerConfig.seek_goal)."""
    if cfg.seek_goal <= 0 or goal_estimate is None:
        return False
    return float(np.hypot(goal_estimate[0], goal_estimate[1])) * spacing < cfg.seek_goal


def goal_seek_waypoints(goal_xy, n: int, spacing: float, kinematics: KinematicsConfig | None = None) -> np.ndarray:
    """(1, n, 3) waypoints (spacing units, robot frame) of n equal steps along the unicycle arc from the
    robot, tangent to its heading, through the point `goal_xy` (2,) spacing units: constant curvature
    kappa = 2 y / (x^2 + y^2), the arc's length |2 atan2(y, x) / kappa| (x for a goal straight ahead).
    Each step is at most the robot's longest step (`kinematics.max_step`, metres) and turns at most its
    `max_dyaw` (the robot slows on a tight arc): a goal farther than n such steps is approached along
    the arc's start. A goal behind the robot (bearing beyond 90 degrees) is turned to on the spot."""
    kin = kinematics or KinematicsConfig()
    x, y = (float(v) for v in np.asarray(goal_xy, np.float64).reshape(-1)[:2])
    d2 = x * x + y * y
    if not (math.isfinite(d2) and spacing > 0) or n < 1:
        raise ValueError(f"goal_seek_waypoints needs a finite goal point, spacing > 0 and n >= 1, got {goal_xy!r}, {spacing!r}, {n!r}")
    if d2 < 1e-12:
        return np.zeros((1, n, 3))
    bearing = math.atan2(y, x)
    if abs(bearing) > math.pi / 2:  # behind: the arc through it loops away first, so turn on the spot towards it
        return straight_line_waypoints([0.0], [math.copysign(kin.max_dyaw, bearing)], n)
    kappa = 2.0 * y / d2  # per spacing unit
    length = abs(2.0 * bearing / kappa) if abs(kappa) > 1e-9 else x  # spacing units
    step = min(length / n, kin.max_step / spacing, kin.max_dyaw / abs(kappa) if abs(kappa) > 1e-9 else math.inf)
    return straight_line_waypoints([step], [kappa * step], n)


def rotate_waypoints(waypoints: np.ndarray, angles) -> np.ndarray:
    """(A, N, 3) copies of the path `waypoints` (N, 3) (x forward, y left, yaw; robot frame) rotated
    about the robot by each of `angles` (A,) radians: positions rotated, yaw + angle."""
    wp = np.asarray(waypoints, np.float64)
    a = np.asarray(angles, np.float64).reshape(-1, 1)  # (A, 1)
    c, s = np.cos(a), np.sin(a)
    x, y = wp[None, :, 0], wp[None, :, 1]
    yaw = np.mod(wp[None, :, 2] + a + math.pi, 2 * math.pi) - math.pi
    return np.stack([c * x - s * y, s * x + c * y, yaw], -1)


def straight_line_waypoints(speed, turn, n: int) -> np.ndarray:
    """Waypoints (S, n, 3) of n steps of constant forward step `speed` (S,) (spacing units) and
    turn `turn` (S,) (rad per step) from the origin, integrated as exact unicycle arcs."""
    v = np.asarray(speed, np.float64).reshape(-1)
    w = np.asarray(turn, np.float64).reshape(-1)
    pose = np.zeros((len(v), 3))
    out = []
    for _ in range(n):
        pose = integrate(pose, v, w, 1.0)
        out.append(pose)
    return np.stack(out, 1)  # (S, n, 3)


@dataclass
class CEMTrace:
    """What `cem_optimize` did: per-iteration Gaussian parameters and the last population."""

    means: list[np.ndarray]  # per iteration (2,) (speed, turn) before sampling
    stds: list[np.ndarray]
    population: np.ndarray  # (S, 2) the last iteration's (speed, turn)
    scores: np.ndarray  # (S,)
    waypoints: np.ndarray  # (S, n, 3)
    best: int  # row of the best sequence of the last population (best overall, elites survive)
    evaluated: int  # sequences scored in total


def cem_optimize(score_fn: Callable[[np.ndarray], np.ndarray], n: int, config: CEMConfig | None = None) -> CEMTrace:
    """CEM over (speed, turn) of straight-line action sequences.

    score_fn: waypoints (S', n, 3) -> scores (S',), higher is better. Each iteration draws new
    sequences from N(mean, std) (clipped to the limits), keeps the previous elites with their
    scores (so the best sequence found never gets lost and is not re-imagined), and refits mean and
    std to the `elites` best.
    """
    cfg = config or CEMConfig()
    rng = np.random.default_rng(cfg.seed)
    mean = np.array([cfg.init_speed, 0.0])
    std = np.array([cfg.init_speed_std, cfg.init_turn_std])
    lo, hi = np.array([0.0, -cfg.max_turn]), np.array([cfg.max_speed, cfg.max_turn])
    means, stds = [], []
    pop = np.zeros((0, 2))
    scores = np.zeros(0)
    evaluated = 0
    for _ in range(cfg.iterations):
        means.append(mean.copy())
        stds.append(std.copy())
        new = np.clip(mean + std * rng.standard_normal((cfg.samples - len(pop), 2)), lo, hi)  # (S - E, 2)
        new_scores = np.asarray(score_fn(straight_line_waypoints(new[:, 0], new[:, 1], n)), np.float64)
        if new_scores.shape != (len(new),):
            raise ValueError(f"cem_optimize: score_fn returned shape {new_scores.shape} for {len(new)} sequences")
        evaluated += len(new)
        pop = np.concatenate([pop, new])
        scores = np.concatenate([scores, np.where(np.isnan(new_scores), -np.inf, new_scores)])
        order = np.argsort(-scores, kind="stable")
        elite = order[: cfg.elites]
        mean = pop[elite].mean(0)
        std = np.maximum(pop[elite].std(0), cfg.min_std)
        last_pop, last_scores = pop, scores
        pop, scores = pop[elite], scores[elite]
    return CEMTrace(means, stds, last_pop, last_scores, straight_line_waypoints(last_pop[:, 0], last_pop[:, 1], n),
                    int(np.argmax(last_scores)), evaluated)  # fmt: skip


def cem_plan(predictor, context, obs, goal, spacing: float | None = None, config: CEMConfig | None = None, encoded=None) -> PlanResult:
    """The NWM-style CEM planner on our world model: one decision.

    Every sampled sequence is scored by imagining only its end frame (its pose after n steps), all
    sequences of an iteration in one batched world-model call.
    """
    cfg = config or CEMConfig()
    _require(predictor, "world_model", "the CEM planner")
    if goal is None:
        raise PlannerError("image-goal planning needs a goal image")
    check_goal_image(goal, obs, predictor.cfg.frames.image_size)
    _require_scorer(predictor, cfg.scorer, None)
    sp = _spacing(predictor, spacing)
    n = cfg.horizon or predictor.cfg.frames.horizon
    frames_seen: dict[int, tuple] = {}
    with count_network_evals(predictor) as cost:
        enc = encoded if encoded is not None else predictor.encode(context, obs, goal)
        goal_latent = predictor.encode_images(goal)[0]
        goal_frame = _as_model_frame(goal, predictor.cfg.frames.image_size)
        gen = torch.Generator(device=predictor.device).manual_seed(int(cfg.seed))

        def score_fn(wp: np.ndarray) -> np.ndarray:
            end = torch.as_tensor(wp[:, -1:, :], dtype=torch.float32, device=predictor.device)[None]  # (1, S', 1, 3)
            lat, shown = predictor.imagine_frames(enc, end, sp, steps=cfg.steps, generator=gen)  # (S', 1, C, h, w), (S', 1, H, W, 3)
            cost.frames_imagined += len(wp)
            inp = ScoreInputs(latents=lat, frames=shown, goal_latent=goal_latent, goal_frame=goal_frame, obs_latent=enc.obs_latent[0],
                              critic=predictor.critic, spacing=sp)  # fmt: skip
            s = scoring.score(cfg.scorer, inp)
            for row, key in enumerate(map(_key, wp[:, -1])):
                frames_seen[key] = (lat[row], shown[row])  # (1, C, h, w), (1, H, W, 3) as the user sees it (composited with the prior's warp)
            return s

        trace = cem_optimize(score_fn, n, cfg)
    seen = [frames_seen[_key(e)] for e in trace.waypoints[:, -1]]
    lat = torch.stack([z for z, _ in seen])  # (S, 1, C, h, w)
    frames = np.stack([f for _, f in seen])  # (S, 1, H, W, 3), decoded when imagined
    idx = trace.best
    v, w = trace.population[idx]
    why = explain("cem", cfg.scorer, idx, trace.scores, trace.waypoints, sp) + (
        f"; speed {v:.2f} units/step, turn {np.degrees(w):+.1f} deg/step after {cfg.iterations} iterations, {trace.evaluated} sequences imagined"
    )
    return PlanResult(planner="cem", scorer=cfg.scorer, index=idx, scores=trace.scores, candidates=trace.waypoints,
                      explanation=why, frames=frames, latents=lat, cost=cost, encoded=enc)  # fmt: skip


def _key(end_pose: np.ndarray) -> int:
    # Elites survive between iterations with their imagined frames: identify a sequence by its end pose.
    return hash(np.asarray(end_pose, np.float64).round(12).tobytes())


def make_plan(predictor, context, obs, goal, policy: str, spacing: float | None = None, planner: PlannerConfig | None = None,
              cem: CEMConfig | None = None, rng: np.random.Generator | None = None, encoded=None, memory=None) -> PlanResult:  # fmt: skip
    """One decision of `policy` in POLICIES (what rollouts and the app call); `memory` serves the
    foresight planner only (the other policies ignore it)."""
    if policy == "foresight":
        return plan(predictor, context, obs, goal, spacing, planner, encoded, memory)
    if policy == "cem":
        return cem_plan(predictor, context, obs, goal, spacing, cem, encoded)
    if policy in ("sample", "intent"):
        return policy_plan(predictor, context, obs, goal, policy, spacing, rng, planner.top_k if planner else None, encoded)
    raise ValueError(f"unknown policy {policy!r}; choose from {POLICIES}")
