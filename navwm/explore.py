"""One decision of the explorer on a NavWM checkpoint, staged so the chosen candidate is ready first
(issue 16 item 5: the app holds no model logic; issue 15: encode once, decode only what is shown).

    decide(predictor, context, obs, goal, settings, spacing, on_chosen=None, encoded=None, late_reasoning=False) -> Decision

A decision is the visual-foresight planner of paper section 3.5 (navwm.eval.planner.plan), one of
the raw policies (sample / intent, `policy_plan`), the CEM comparison point (`cem_plan`), or, without
a goal image, the model's goal-free proposals. Around the planner it adds what a person looks at:
every candidate's imagined frames (also for the policies that imagine nothing to choose), world
reasoning's depth / semantics and the geometric prior of every candidate.

Order of work for the proposal-based planners, each network part run once per decision:

    encode        context, current frame and goal through the VAE in one batch, the goal latent kept
                  for scoring (`Predictor.encode` + the planner's own goal encode did it twice)
    propose       the trajectory head: K candidates + intent probabilities
    reason        depth / semantics of every candidate's future poses (`reason_candidates`)
    imagine       the CDiT: the frames the scorer reads (`navwm.eval.scorers.frames_read`), in one
                  batch: each candidate's last frame for the latent and pixel scorers, all K x N for
                  progress, none for intent / safety / goal or the foresight weights while their
                  progress term does not count
    score         the scorer registry (navwm.eval.scorers) on the latents; pixel scorers (ssim, psnr)
                  get the decoded last frame of every candidate only
    decode        the chosen candidate's N frames (its frames not imagined yet imagined first), then
                  `on_chosen(decision)`, then the other candidates' frames (imagined, then decoded)

Every frame is imagined with its own row of the z_0 that one batch of all K x N frames draws from
the decision's seed (`_Imagined`), so the order changes no frame: only how soon the chosen candidate
is on screen.

Two options for a caller that shows the decision as it arrives (the explorer), neither of which
changes a number: `encoded` hands in `encode_decision`'s result for these very images (the app
encodes an observation when it is selected, and re-plans of it with other settings skip the VAE),
and `late_reasoning` runs world reasoning after `on_chosen` when the scorer does not read it (the
depth / semantics then arrive with the other candidates' frames).

`foresight_plan` is that pipeline for the foresight planner; `navwm.eval.planner.plan` (which
decodes every frame before it chooses) is its oracle: tests/test_explore.py asserts equal choice,
scores and frames.

Letters: K candidates, N horizon, M context frames, C latent channels, h latent size, S image size.
Waypoints are (x, y, yaw) in spacing units in the current robot frame.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
import torch

from navwm.eval import planner as planning
from navwm.eval import scorers as scoring
from navwm.inference import Prediction, Predictor
from navwm.model.navwm import Encoded

GOAL_FREE = "none"  # Decision.planner without a goal image (or when the chosen planner cannot run)


@dataclass(frozen=True)
class Settings:
    """What the user chose for one decision; validated on construction."""

    policy: str = "foresight"  # one of navwm.eval.planner.POLICIES
    scorer: str = planning.DEFAULT_SCORER
    top_k: int | None = None
    steps: int | None = None  # Euler steps (None: the checkpoint's)
    seed: int = 0

    def __post_init__(self):
        if self.policy not in planning.POLICIES:
            raise ValueError(f"Settings.policy {self.policy!r} is not one of {planning.POLICIES}")
        if self.scorer not in scoring.SCORERS:
            raise ValueError(f"Settings.scorer {self.scorer!r} is not one of {scoring.SCORERS}")
        for name in ("top_k", "steps"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ValueError(f"Settings.{name} must be an integer >= 1 or None, got {v!r}")

    @property
    def cem_scorer(self) -> str:
        """The scorer CEM runs with: the chosen one when a CEM sample can take it, else the CEM default."""
        return self.scorer if self.scorer in planning.CEM_SCORERS else planning.DEFAULT_CEM_SCORER


@dataclass
class Decision:
    """One decision: C candidates (the K proposals, or CEM's last population) and what was imagined.

    `ready` marks the candidates whose imagined frames are decoded: only the chosen one when
    `on_chosen` sees the decision, all of them when `decide` returns.
    """

    planner: str  # "foresight" | "cem" | "sample" | "intent" | GOAL_FREE
    candidates: np.ndarray  # (C, N, 3) spacing units
    probs: np.ndarray | None  # (C,) intent probabilities (None for CEM samples)
    anchors: np.ndarray | None  # (K, 2) the anchor codebook; None for heads without one
    spacing: float
    chosen: int | None = None  # the planner's pick; None goal-free
    scores: np.ndarray | None = None  # (C,) higher is better; -inf = did not compete
    scorer: str = ""
    explanation: str = ""
    frames: np.ndarray | None = None  # (C, F, S, S, 3) uint8 imagined frames as shown (F = N, or 1 for CEM end frames)
    ready: np.ndarray | None = None  # (C,) bool: frames[c] decoded
    depth: np.ndarray | None = None  # (C, N, r, r) metres (proposals only)
    semantic: np.ndarray | None = None  # (C, N, r, r) class ids or (C, N, S', r, r) features
    prior_frames: np.ndarray | None = None  # (C, N, S, S, 3) the current frame warped to each pose
    prior_visible: np.ndarray | None = None  # (C, N, S, S) bool
    unrefined_frames: np.ndarray | None = None  # (C, N, S, S, 3) the frames before the frame refiner (None without one)
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def first(self) -> int:
        """The candidate shown first: the planner's choice, else the most probable."""
        if self.chosen is not None:
            return self.chosen
        return int(np.argmax(self.probs)) if self.probs is not None else 0


class _Clock:
    def __init__(self):
        self.t = time.perf_counter()
        self.ms: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + 1e3 * (now - self.t)
        self.t = now


def encode_decision(predictor: Predictor, context, obs, goal=None) -> tuple[Encoded, torch.Tensor | None]:
    """context (M, H, W, 3), obs (H, W, 3), goal (H, W, 3) or None -> (the encoded state (batch 1),
    the goal latent (C, h, w) or None): every frame through the VAE in one batch, as `Predictor.encode`
    does frame group by frame group."""
    m = predictor.cfg.frames.context
    ctx = predictor.to_tensor(context)  # (M, 3, S, S)
    if len(ctx) != m:
        raise ValueError(f"the model needs {m} context frames, got {len(ctx)}")
    x = predictor.to_tensor(obs)  # (1, 3, S, S)
    parts = [ctx, x] + ([predictor.to_tensor(goal)] if goal is not None else [])
    z = predictor.encode_images(torch.cat(parts))  # (M + 1 [+ 1], C, h, w)
    g = z[m + 1 : m + 2] if goal is not None else None
    with torch.no_grad(), predictor.autocast():
        enc = predictor.model.encode(z[None, :m], z[m : m + 1], g, None, obs_image=x)
    return enc.float(), (g[0] if g is not None else None)


def _goal_frame(goal, size: int) -> np.ndarray:
    g = np.asarray(goal)
    return g if g.shape[:2] == (size, size) else cv2.resize(g, (size, size), interpolation=cv2.INTER_AREA)


class _Imagined:
    """The K x N imagined frames of one decision, imagined on demand: the rows a caller asks for
    (`ensure`) run through the world model in one batch, each with its own row of the z_0 that one
    batch of all K x N frames would draw from the decision's seed, so the frames do not depend on
    what was imagined first (NavWM.imagine: each frame depends on its pose and z_0 alone). Decodes
    candidates on demand into `d`. Rows are k * N + n."""

    def __init__(self, predictor: Predictor, d: Decision, enc: Encoded, waypoints: torch.Tensor, spacing: float,
                 steps: int | None, seed: int, clock: _Clock | None = None):  # fmt: skip
        self.p, self.d, self.enc, self.spacing, self.steps, self.clock = predictor, d, enc, spacing, steps, clock
        self.wp = waypoints  # (K, N, 3) spacing units
        k, n = waypoints.shape[:2]
        gen = torch.Generator(device=predictor.device).manual_seed(int(seed))
        self.noise = predictor.imagine_noise(k * n, gen)  # one batch's z_0
        self.lat = torch.zeros(k, n, *self.noise.shape[1:], device=predictor.device)  # (K, N, C, h, w), valid where `done`
        self.done = torch.zeros(k * n, dtype=torch.bool)
        self.prior = None  # navwm.model.warp.Warp with fields (K*N, ...), valid where `done`
        s = predictor.cfg.frames.image_size
        d.frames = np.zeros((k, n, s, s, 3), np.uint8)
        d.ready = np.zeros(k, bool)
        if predictor.model.has_prior:
            d.prior_frames = np.zeros((k, n, s, s, 3), np.uint8)
            d.prior_visible = np.zeros((k, n, s, s), bool)
            if predictor.frame_refiner is not None:
                d.unrefined_frames = np.zeros((k, n, s, s, 3), np.uint8)

    def rows_of(self, cands) -> torch.Tensor:
        n = self.wp.shape[1]
        c = torch.as_tensor([int(x) for x in cands], dtype=torch.long)
        return (c[:, None] * n + torch.arange(n)[None]).reshape(-1)

    def last_rows(self) -> torch.Tensor:
        k, n = self.wp.shape[:2]
        return torch.arange(k) * n + (n - 1)

    def ensure(self, rows, lap: str = "imagine") -> None:
        """Imagine the rows (flat indices k * N + n) not imagined yet, in one batch."""
        rows = torch.as_tensor(rows, dtype=torch.long).reshape(-1)
        todo = rows[~self.done[rows]].unique()
        if len(todo) == 0:
            return
        n = self.wp.shape[1]
        poses = self.wp.reshape(-1, 3)[todo][None, None]  # (1, 1, P, 3)
        lat, prior = self.p.imagine_latents(self.enc, poses, self.spacing, self.steps, noise=self.noise[todo])
        self.lat.view(-1, *self.lat.shape[2:])[todo] = lat[0, 0]
        if prior is not None:
            if self.prior is None:
                total = self.lat.shape[0] * n
                self.prior = dataclasses.replace(prior, **{f.name: getattr(prior, f.name).new_zeros((total, *getattr(prior, f.name).shape[1:]))
                                                           for f in dataclasses.fields(prior)})  # fmt: skip
            for f in dataclasses.fields(prior):
                getattr(self.prior, f.name)[todo] = getattr(prior, f.name)
        self.done[todo] = True
        if self.clock is not None:
            self.clock.lap(lap)

    def latents(self, which: str) -> torch.Tensor | None:
        """What a scorer reads (navwm.eval.scorers.frames_read): "all" (K, N, C, h, w), "last"
        (K, 1, C, h, w), "none" None; imagined first where missing."""
        if which == "none":
            return None
        if which == "last":
            self.ensure(self.last_rows())
            return self.lat[:, -1:]
        self.ensure(torch.arange(len(self.done)))
        return self.lat

    def decode(self, cands, lap: str = "imagine") -> None:
        cands = [int(c) for c in cands if not self.d.ready[c]]
        if not cands:
            return
        n = self.wp.shape[1]
        rows = self.rows_of(cands)  # (len(cands) * N,)
        self.ensure(rows, lap)
        sub = planning.warp_rows(self.prior, rows)
        c = torch.as_tensor(cands)
        shown, _, warped, unrefined = self.p.render_imagined_parts(self.lat[c].flatten(0, 1), sub)
        self.d.frames[cands] = shown.reshape(len(cands), n, *shown.shape[1:])
        if unrefined is not None and self.d.unrefined_frames is not None:
            self.d.unrefined_frames[cands] = unrefined.reshape(len(cands), n, *unrefined.shape[1:])
        if sub is not None:
            self.d.prior_frames[cands] = warped.reshape(len(cands), n, *warped.shape[1:])
            self.d.prior_visible[cands] = sub.visible[:, 0].bool().cpu().numpy().reshape(len(cands), n, *warped.shape[1:3])
        self.d.ready[cands] = True

    def last_frames(self) -> np.ndarray:
        """(K, 1, S, S, 3) the last imagined frame of every candidate as shown (pixel scorers read only these)."""
        rows = self.last_rows()
        self.ensure(rows)
        return self.p.render_imagined(self.lat[:, -1], planning.warp_rows(self.prior, rows))[0][:, None]


def foresight_plan(predictor: Predictor, enc: Encoded, goal_latent, goal, obs, settings: Settings, spacing: float,
                   on_chosen: Callable[[Decision], None] | None = None, reason: bool = True, clock: _Clock | None = None,
                   late_reasoning: bool = False, imagine_all_first: bool = False) -> Decision:  # fmt: skip
    """The visual-foresight planner on an encoded state, chosen candidate decoded first (see the module
    docstring); raises navwm.eval.planner.PlannerError for what the checkpoint cannot run. With
    `late_reasoning`, reasoning the scorer does not read runs after `on_chosen`; `imagine_all_first`
    imagines all K x N frames before choosing whatever the scorer reads (the order before issue 15's
    staging, kept for bench/decision.py: the same decision, later)."""
    clock = clock or _Clock()
    sc = scoring.get(settings.scorer)
    if not predictor.has_trajectory:
        raise planning.PlannerError("the foresight planner needs candidate trajectories but this checkpoint has no action prediction")
    if sc.needs_world_model and not predictor.has_world_model:
        raise planning.PlannerError(f"scorer {settings.scorer!r} needs imagination but this checkpoint has no world model")
    size = predictor.cfg.frames.image_size
    planning.check_goal_image(goal, obs, size)
    weights = predictor.foresight_weights
    if settings.scorer == "foresight" and weights is None:
        raise planning.PlannerError("scorer 'foresight' needs weights: a foresight_weights.json beside the checkpoint (navwm-choose-weights)")
    missing = scoring.missing_needs(settings.scorer, world_model=predictor.has_world_model, intent=True,
                                    critic=predictor.critic is not None, reasoning=predictor.has_reasoning)  # fmt: skip
    if missing:
        raise planning.PlannerError(f"scorer {settings.scorer!r} needs {', '.join(missing)}, which this checkpoint lacks")
    late = late_reasoning and reason and not sc.needs_reasoning
    d, imagined = _proposals(predictor, enc, settings, spacing, (reason or sc.needs_reasoning) and not late, clock)
    # Imagine what the scorer reads before the choice (the last frame of each candidate for the
    # latent / pixel scorers, none for the foresight weights without their progress term), the
    # chosen candidate's other frames next and the rest after `on_chosen` (_finish).
    reads = "all" if imagine_all_first else planning.frames_to_imagine(predictor, settings.scorer, weights, enc, goal_latent)
    if reads == "last" and imagined is not None:
        # With the last frames, the most probable candidate's others in the same batch: the latent
        # scorers keep it on most decisions, and then nothing is left to imagine before it is shown.
        imagined.ensure(torch.cat([imagined.last_rows(), imagined.rows_of([int(np.argmax(d.probs))])]))
    pred = Prediction(waypoints=d.candidates, probs=d.probs, targets=d.candidates[:, -1, :2], anchors=d.anchors, spacing=spacing,
                      latents=imagined.latents(reads) if imagined is not None else None, depth=d.depth, semantic=d.semantic)  # fmt: skip
    p_far = None  # the critic's p_far of its own goal reading (goal_reading_note)
    if predictor.has_goal_estimate:  # the goal term of the foresight weights (and the goal scorer) steer by it
        if predictor.has_goal_head:
            pred.goal_estimate = predictor.goal_estimate(enc)
        else:
            pred.goal_estimate, p_far = predictor.critic_goal_reading(enc.obs_latent, goal_latent[None])
    if sc.needs_world_model:
        if settings.scorer in ("ssim", "psnr"):  # pixel scorers: the last frame of each candidate is all they read
            pred.frames = imagined.last_frames()
        raw = scoring.score(settings.scorer, planning.score_inputs(predictor, pred, goal_latent, _goal_frame(goal, size), enc, weights))
    else:
        raw = scoring.score(settings.scorer, planning.score_inputs(predictor, pred, None, None, enc, weights))
    d.chosen, d.scores = planning.choose(raw, d.probs, settings.top_k)
    d.planner, d.scorer = "foresight", settings.scorer
    d.explanation = planning.explain("foresight", settings.scorer, d.chosen, d.scores, d.candidates, spacing, d.probs)
    steers_by_goal = settings.scorer == "goal" or (settings.scorer == "foresight" and weights.goal > 0)
    if pred.goal_estimate is not None and steers_by_goal:  # what the goal term steered by, and how far to trust it
        d.explanation += "; " + planning.goal_reading_note(pred.goal_estimate, spacing, p_far)
    clock.lap("score")
    _finish(d, imagined, on_chosen, clock, (predictor, enc) if late else None)
    return d


def _proposals(predictor: Predictor, enc: Encoded, settings: Settings, spacing: float, reason: bool,
               clock: _Clock, candidates: np.ndarray | None = None, probs: np.ndarray | None = None) -> tuple[Decision, "_Imagined | None"]:  # fmt: skip
    """Propose (unless `candidates` (K, N, 3) are given), imagine every candidate when there is a world
    model, and reason about their future poses -> (a Decision without a choice, the imagination)."""
    anchors = predictor.model.trajectory.anchors
    if candidates is None:
        prop = predictor.propose(enc, settings.seed)
        candidates, probs = prop["waypoints"][0].cpu().numpy(), prop["probs"][0].cpu().numpy()
        clock.lap("propose")
    d = Decision(planner=GOAL_FREE, candidates=candidates, probs=probs, spacing=spacing,
                 anchors=anchors.cpu().numpy() if anchors is not None else None)  # fmt: skip
    wp = torch.as_tensor(np.asarray(candidates, np.float32), device=predictor.device)
    imagined = None
    if predictor.has_world_model:  # nothing imagined yet: each caller asks for the frames it needs first
        imagined = _Imagined(predictor, d, enc, wp, spacing, settings.steps, settings.seed, clock)
    if reason:
        _reason(predictor, enc, d, clock)
    return d, imagined


def _reason(predictor: Predictor, enc: Encoded, d: Decision, clock: _Clock) -> None:
    """World reasoning's depth / semantics at every candidate's future poses, into `d`."""
    if predictor.has_reasoning:
        wp = torch.as_tensor(np.asarray(d.candidates, np.float32), device=predictor.device)
        with predictor.autocast():
            d.depth, d.semantic = predictor.reason_candidates(enc, wp)
        clock.lap("reason")


def _finish(d: Decision, imagined: "_Imagined | None", on_chosen, clock: _Clock, late_reason: tuple | None = None) -> None:
    """Decode the first candidate, hand the decision to `on_chosen`, then decode the others (and
    reason about them, when `late_reason` = (predictor, encoded state) says that is still to do)."""
    if imagined is not None:
        imagined.decode([d.first])
        clock.lap("decode_chosen")
    if on_chosen is not None:
        d.timings_ms = dict(clock.ms)
        on_chosen(d)
        clock.t = time.perf_counter()  # the caller's drawing is not the model's time
    if imagined is not None:
        imagined.decode(range(len(d.candidates)), lap="imagine_rest")
        clock.lap("decode_rest")
    if late_reason is not None:
        _reason(*late_reason, d, clock)
    d.timings_ms = dict(clock.ms)


def decide(predictor: Predictor, context, obs, goal, settings: Settings, spacing: float | None = None,
           on_chosen: Callable[[Decision], None] | None = None, rng: np.random.Generator | None = None,
           encoded: tuple[Encoded, torch.Tensor | None] | None = None, late_reasoning: bool = False,
           imagine_all_first: bool = False) -> Decision:  # fmt: skip
    """One decision for (context (M, H, W, 3), obs (H, W, 3), goal (H, W, 3) or None) images.

    `encoded`: `encode_decision(predictor, context, obs, goal)` of these very images, if the caller
    has it (the VAE is then skipped; nothing else changes). `late_reasoning`: the candidates' depth /
    semantics are made after `on_chosen` unless the scorer reads them (see the module docstring).
    `imagine_all_first`: the foresight planner imagines every frame before it chooses (see
    `foresight_plan`; nothing else changes).
    A planner the checkpoint cannot run (PlannerError) falls back to the goal-free proposals, the
    explanation says why; a checkpoint without a trajectory head then raises ValueError.
    """
    sp = float(spacing if spacing is not None else predictor.cfg.frames.spacing)
    clock = _Clock()
    if encoded is not None:
        enc, goal_latent = encoded
        if (goal_latent is None) != (goal is None):
            raise ValueError("decide: `encoded` must be encode_decision of the same images (a goal latent exactly when there is a goal)")
    else:
        enc, goal_latent = encode_decision(predictor, context, obs, goal)
    clock.lap("encode")
    why_not = "no goal image: the planner needs one, so these are the model's goal-free proposals ranked by intent"
    if goal is not None:
        try:
            if settings.policy == "foresight":
                return foresight_plan(predictor, enc, goal_latent, goal, obs, settings, sp, on_chosen, clock=clock, late_reasoning=late_reasoning,
                                      imagine_all_first=imagine_all_first)  # fmt: skip
            if settings.policy == "cem":
                cfg = planning.CEMConfig(scorer=settings.cem_scorer, steps=settings.steps, seed=settings.seed)
                res = planning.cem_plan(predictor, context, obs, goal, sp, cfg, encoded=enc)
                clock.lap("cem")
                d = Decision(planner="cem", candidates=res.candidates, probs=None, anchors=None, spacing=sp, chosen=res.index,
                             scores=res.scores, scorer=res.scorer, explanation=res.explanation, frames=res.frames,
                             ready=np.ones(len(res.candidates), bool))  # fmt: skip
                _finish(d, None, on_chosen, clock)
                return d
            res = planning.policy_plan(predictor, context, obs, goal, settings.policy, sp, rng or np.random.default_rng(settings.seed),
                                       settings.top_k, encoded=enc)  # fmt: skip
            clock.lap("propose")
            d, imagined = _proposals(predictor, enc, settings, sp, not late_reasoning, clock, res.candidates, res.probs)
            d.planner, d.chosen, d.scores, d.scorer, d.explanation = res.planner, res.index, res.scores, res.scorer, res.explanation
            _finish(d, imagined, on_chosen, clock, (predictor, enc) if late_reasoning else None)
            return d
        except planning.PlannerError as e:
            why_not = f"{settings.policy} planner cannot run on this checkpoint: {e}"
    if not predictor.has_trajectory:
        raise ValueError(f"nothing to show: {why_not}; this checkpoint has no trajectory head, so there are no goal-free proposals")
    d, imagined = _proposals(predictor, enc, settings, sp, not late_reasoning, clock)
    d.explanation = why_not
    _finish(d, imagined, on_chosen, clock, (predictor, enc) if late_reasoning else None)
    return d
