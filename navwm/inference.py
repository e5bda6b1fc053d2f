"""Image-level inference API shared by evaluation and the web app (nothing else holds model logic).

    Predictor.from_pretrained(path)          a trained NavWM checkpoint folder
    Predictor.predict(context, obs, goal)    K candidate trajectories + their probabilities (any
                                             proposal head: anchor, gmm, diffusion, regression), and on
                                             request the imagined frames, depth and semantics of
                                             every candidate (all K x N frames in one batch)
    Predictor.teleop(context, obs)           a TeleopSession: imagine(action) renders the next frame
                                             of a hand-driven robot, reusing the encoded context

Precision: `Predictor(model, precision="bfloat16")` runs the networks under a bfloat16 autocast (the
matrix units of CPUs with AMX / AVX-512 BF16); the geometry (the depth warp) and every output stay
float32. `bench/precision.py` measures both settings for speed and quality. A thread that calls the
networks again and again (the app's model worker) runs inside `kept_casts()`, so the weights are
cast to bfloat16 once, not at every call.

Images at this API are uint8 (H, W, 3) RGB arrays (what the GNM reader returns) or float tensors
in [0, 1] (3, H, W); waypoints are (x, y, yaw) in spacing units in the current robot frame.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from navwm.geometry import to_local, to_world
from navwm.model.navwm import Encoded, NavWM
from navwm.model.warp import Warp, composite


@dataclass
class Prediction:
    waypoints: np.ndarray  # (K, N, 3) spacing units, current robot frame
    probs: np.ndarray  # (K,) candidate probabilities (intent, mixture weights, or uniform for sampled heads)
    targets: np.ndarray  # (K, 2) refined anchor targets; the last waypoint for heads without anchors
    anchors: np.ndarray | None  # (K, 2) the codebook; None for heads without one (gmm, diffusion, regression)
    spacing: float
    frames: np.ndarray | None = None  # (K, N, H, W, 3) uint8 imagined RGB
    latents: torch.Tensor | None = None  # (K, N, C, h, w) imagined latents
    depth: np.ndarray | None = None  # (K, N, r, r) metres
    semantic: np.ndarray | None = None  # (K, N, r, r) class ids ("classes") or (K, N, S, r, r) features
    # The world model's geometric prior (world_model.prior "pixel"): the current frame warped by the
    # predicted depth to every candidate pose, holes pull-push filled, and where it was visible.
    prior_frames: np.ndarray | None = None  # (K, N, H, W, 3) uint8
    prior_visible: np.ndarray | None = None  # (K, N, H, W) bool
    generated: np.ndarray | None = None  # (K, N, H, W, 3) uint8 the decoded CDiT latents (= frames unless composited)
    unrefined: np.ndarray | None = None  # (K, N, H, W, 3) uint8 the frames before the frame refiner (None without one)
    goal_estimate: np.ndarray | None = None  # (4,) the goal head's, goal reader's or critic pose head's (x, y spacing units, yaw rad, steps ahead); None without one
    goal_measurement: np.ndarray | None = None  # (4,) this frame's own estimate when a planner's memory replaced goal_estimate by the fused one
    timings_ms: dict[str, float] = field(default_factory=dict)


PRECISIONS = ("float32", "bfloat16")


def default_precision(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> str:
    """"bfloat16" when the CPU lists bfloat16 matrix units (amx_bf16 or avx512_bf16 in its flags), else
    "float32": the default of the app, `scripts/train-recipe` and `scripts/eval-report`
    (`python -m navwm.inference --default-precision` prints it for the scripts).

    Without those units torch emulates bfloat16 and it is the slower one (docs/history.md, fifth stop)."""
    try:
        flags = Path(cpuinfo).read_text(errors="replace")
    except OSError:
        return "float32"
    return "bfloat16" if ("amx_bf16" in flags or "avx512_bf16" in flags) else "float32"


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is not one of {', '.join(PRECISIONS)}")
    return precision


@contextlib.contextmanager
def kept_casts():
    """Keep the bfloat16 copies of the weights that autocast makes on this thread until the block ends.

    torch.autocast caches its cast of each weight (a leaf tensor that requires grad) only until the
    thread's outermost autocast region exits, and a Predictor opens one per network call: at batch 1
    every teleop frame cast all 5.5 M CDiT weights again (`copy_` was a fifth of a frame's op time).
    A disabled autocast around the block holds the nesting open, so the inner regions reuse the
    copies. The kernels get the same bfloat16 values, so outputs are bit for bit those without it
    (tests/test_precision.py). The copies (2 bytes a weight) stay until the block ends or
    `forget_casts()`; weights changed in place inside the block would be read stale. Float32 code and
    other threads are unaffected (the cache and the nesting are per thread)."""
    with torch.autocast("cpu", enabled=False):
        yield


def forget_casts() -> None:
    """Drop the weight copies `kept_casts` holds on this thread (e.g. once its model is replaced)."""
    torch.clear_autocast_cache()


def _f32(x: torch.Tensor) -> torch.Tensor:
    return x.float() if x.is_floating_point() else x


class Predictor:
    def __init__(self, model: NavWM, device: str | torch.device = "cpu", precision: str = "float32"):
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.cfg = model.config
        self.precision = check_precision(precision)

    @classmethod
    def from_pretrained(cls, path, device: str = "cpu", precision: str = "float32") -> "Predictor":
        return cls(NavWM.from_pretrained(path, map_location=device), device, precision).attach_planning(path)

    def autocast(self):
        """Context of every network call: a bfloat16 autocast for precision "bfloat16", else nothing."""
        if self.precision == "bfloat16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # ------------------------------------------------------------------ images <-> latents
    def to_tensor(self, images) -> torch.Tensor:
        """(F, H, W, 3) uint8 / (H, W, 3) uint8 / float tensors -> (F, 3, S, S) float in [0, 1] at the model size."""
        s = self.cfg.frames.image_size
        if isinstance(images, torch.Tensor):
            x = images.float()
            x = x[None] if x.ndim == 3 else x
        else:
            arr = np.asarray(images)
            arr = arr[None] if arr.ndim == 3 else arr
            if arr.ndim != 4 or arr.shape[-1] != 3:
                raise ValueError(f"images must be (H, W, 3) or (F, H, W, 3) RGB, got shape {arr.shape}")
            if arr.shape[1:3] != (s, s):
                arr = np.stack([cv2.resize(a, (s, s), interpolation=cv2.INTER_AREA) for a in arr])
            x = torch.from_numpy(np.ascontiguousarray(arr)).permute(0, 3, 1, 2).float() / 255.0
        if x.shape[-2:] != (s, s):
            x = torch.nn.functional.interpolate(x, size=(s, s), mode="area")
        return x.to(self.device)

    @torch.no_grad()
    def encode_images(self, images) -> torch.Tensor:
        with self.autocast():
            return _f32(self.model.vae.encode_scaled(self.to_tensor(images)))  # (F, C, h, w)

    @torch.no_grad()
    def decode_latents(self, z: torch.Tensor) -> np.ndarray:
        """(..., C, h, w) latents -> (..., S, S, 3) uint8 RGB."""
        lead = z.shape[:-3]
        with self.autocast():
            x = _f32(self.model.vae.decode_scaled(z.reshape(-1, *z.shape[-3:])))  # (F, 3, S, S)
        img = (x.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
        return img.reshape(*lead, *img.shape[1:])

    @torch.no_grad()
    def encode(self, context, obs, goal=None) -> Encoded:
        """context (M, H, W, 3), obs (H, W, 3), goal (H, W, 3) or None -> the encoded state (batch 1)."""
        m = self.cfg.frames.context
        ctx = self.encode_images(context)
        if len(ctx) != m:
            raise ValueError(f"the model needs {m} context frames, got {len(ctx)}")
        x = self.to_tensor(obs)  # (1, 3, S, S)
        o = self.encode_images(x)
        g = self.encode_images(goal) if goal is not None else None
        with self.autocast():
            enc = self.model.encode(ctx[None], o, g, None, obs_image=x)
        enc.goal_latent = g
        if enc.obs_image is None:  # kept for the goal reader where no geometric prior keeps it
            enc.obs_image = x
        return enc.float()

    @torch.no_grad()
    def render_imagined(self, latents: torch.Tensor, prior: Warp | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Imagined latents (P, C, h, w) (+ their prior, fields (P, ...)) -> (frames (P, S, S, 3) uint8
        as shown: composited with the warp where world_model.composite, then frame-refined where a frame
        refiner is attached; the decoded latents alone; the prior's frames)."""
        return self.render_imagined_parts(latents, prior)[:3]

    @torch.no_grad()
    def render_imagined_parts(self, latents: torch.Tensor, prior: Warp | None):
        """`render_imagined`'s three, and the shown frames before the frame refiner (P, S, S, 3) uint8,
        or None without one: what the refiner added is the difference."""
        with self.autocast():
            x = _f32(self.model.vae.decode_scaled(latents)).clamp(0, 1)  # (P, 3, S, S)
        to_u8 = lambda t: (t.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()  # noqa: E731
        gen = to_u8(x)
        if prior is None:
            return gen, gen, None, None
        if not self.cfg.world_model.composite:
            return gen, gen, to_u8(prior.warped), None
        shown = composite(x, prior.warped.float(), prior.visible.float())
        if self.frame_refiner is None:
            return to_u8(shown), gen, to_u8(prior.warped), None
        with self.autocast():  # navwm.model.frame_refiner: the detail the warp and the decoder lose
            refined = self.frame_refiner.refine(shown, prior.visible.float(), prior.depth.float())
        return to_u8(refined), gen, to_u8(prior.warped), to_u8(shown)

    # ------------------------------------------------------------------ model calls at the set precision
    @torch.no_grad()
    def propose(self, enc: Encoded, seed: int = 0) -> dict[str, torch.Tensor]:
        """The proposal head on an encoded state -> float32 outputs (see `NavWM.propose`).

        Sampled heads (diffusion) draw their candidates from `seed` on a generator of their own, which
        leaves the imagination's noise stream exactly as it is for deterministic heads."""
        with self.autocast():
            out = self.model.propose(enc, generator=torch.Generator(device=self.device).manual_seed(int(seed)))
        return {k: _f32(v) if isinstance(v, torch.Tensor) else v for k, v in out.items()}

    @torch.no_grad()
    def imagine_latents(self, enc: Encoded, waypoints: torch.Tensor, spacing, steps: int | None = None,
                        generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, Warp | None]:
        """waypoints (B, K, N, 3) spacing units -> imagined latents (B, K, N, C, h, w) float32 and their
        geometric prior (None without one): `NavWM.imagine` at the set precision (`noise`: its z_0)."""
        with self.autocast():
            lat, prior = self.model.imagine(enc, waypoints, spacing, steps=steps, generator=generator, return_prior=True, noise=noise)
        return _f32(lat), prior

    def imagine_noise(self, frames: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """The z_0 (frames, C, h, w) float32 that `imagine_latents` draws from `generator` for a batch of
        `frames` frames: pass rows of it as `noise` to imagine a subset with the frames of the batch."""
        return self.model.imagine_noise(frames, generator, self.device, torch.float32)

    # ------------------------------------------------------------------ predictions
    @torch.no_grad()
    def goal_estimate(self, enc: Encoded) -> np.ndarray:
        """(4,) where the goal head puts the goal: x, y (spacing units, robot frame), yaw (rad), steps ahead
        (the inverse of navwm.model.navwm.goal_targets)."""
        from navwm.model.navwm import GOAL_LOG_SCALE

        with self.autocast():
            out = self.model.goal_head(enc.pooled).float()[0]  # (5,)
        xy = torch.sign(out[:2]) * GOAL_LOG_SCALE * torch.expm1(out[:2].abs())
        return np.array([float(xy[0]), float(xy[1]), float(torch.atan2(out[3], out[2])), float(torch.expm1(out[4].clamp_min(0)))])

    def estimate_goal(self, enc: Encoded, goal, spacing: float | None = None, verify: bool = False) -> np.ndarray:
        """(4,) the goal estimate of `goal_estimate` from the model's goal head, else from the attached
        goal reader (navwm.model.goal_reader: the goal image `goal` (H, W, 3) read against the current
        frame, both RGB), else from the critic's pose head reading the two frames' latents. `verify`: the
        critic's reading of a near goal is combined with the attached goal verifier's
        (`verified_goal_estimate`; PlannerConfig.verify_goal), `spacing` metres per waypoint unit."""
        if self.has_goal_head:
            return self.goal_estimate(enc)
        if self.goal_reader is not None and enc.obs_image is not None:
            return self.reader_goal_estimate(enc.obs_image, goal)
        g = enc.goal_latent if enc.goal_latent is not None else self.encode_images(goal)  # encoded once per decision
        if not verify:
            return self.critic_goal_estimate(enc.obs_latent, g)
        if self.goal_verifier is None:
            raise ValueError("verify: no goal verifier attached (a checkpoint folder's goal_verifier/, navwm-train-goal-verifier)")
        est, p_far = self.critic_goal_reading(enc.obs_latent, g)
        return self.verified_goal_estimate(enc, goal, est, spacing, p_far)

    def verified_goal_estimate(self, enc: Encoded, goal, critic_estimate: np.ndarray, spacing: float | None = None,
                               p_far: float | None = None) -> np.ndarray:  # fmt: skip
        """The critic's reading `critic_estimate` (4,) combined with the goal verifier's (navwm.model.goal_verifier)
        while the critic puts the goal within the verifier's `near_m` metres and its p_far (`p_far`: "the goal is
        not on the route ahead of this frame") is at most the verifier's `far_gate`; otherwise the critic's as it
        is; and where the verifier's confidence is below its `confidence_gate`, the critic's with its range raised to
        `near_m`. The verifier warps the current frame by the depth the prior warps by (the depth refiner's where attached)."""
        from navwm.model.goal_verifier import beyond_verifier, combine_readings

        v = self.goal_verifier
        sp = float(spacing if spacing is not None else self.cfg.frames.spacing)
        if float(np.hypot(*critic_estimate[:2])) * sp >= v.config.near_m:
            return critic_estimate
        if v.config.far_gate < 1.0 and (p_far is None or p_far > v.config.far_gate):
            return critic_estimate
        depth = enc.warp_depth if enc.warp_depth is not None else enc.prior_depth
        if depth is None or enc.obs_image is None:
            raise ValueError("the goal verifier needs the current frame and the current frame's predicted depth (a model with world reasoning's current-frame depth)")
        reading, confidence = v.reading(enc.obs_image[:1].float(), self.to_tensor(goal)[:1], depth[:1].float(), self.model.intrinsics)
        if confidence < v.config.confidence_gate:  # not placed on the grid: read as beyond it
            return beyond_verifier(critic_estimate, v.config.near_m, sp)
        return combine_readings(critic_estimate, reading, sp, v.config.combine)

    @torch.no_grad()
    def reader_goal_estimate(self, obs_image: torch.Tensor, goal) -> np.ndarray:
        """(4,) where the goal reader puts the goal, seen from the current frame `obs_image` (1, 3, S, S)
        in [0, 1], given the goal image `goal` (H, W, 3) uint8: x, y (spacing units), yaw (rad), steps."""
        if self.goal_reader is None:
            raise ValueError("no goal reader attached (a checkpoint folder's goal_reader/, navwm-train-goal-reader)")
        return self.goal_reader.estimate(obs_image.float(), self.to_tensor(goal))[0].cpu().numpy().astype(np.float64)  # to_tensor: the model's size

    def critic_goal_estimate(self, obs_latent: torch.Tensor, goal_latent: torch.Tensor) -> np.ndarray:
        """(4,) where the critic's pose head puts the goal, seen from the frame of `obs_latent` (1, C, h, w)
        given `goal_latent` (1, C, h, w): x, y (spacing units, robot frame), yaw (rad), and its
        same-route steps ahead; the same layout as `goal_estimate`."""
        return self.critic_goal_reading(obs_latent, goal_latent)[0]

    def critic_far_probability(self, obs_latent: torch.Tensor, goal_latent: torch.Tensor) -> float:
        """The critic's p_far for the goal `goal_latent` (1, C, h, w) seen from the frame of `obs_latent`
        (1, C, h, w): the probability that the goal is not on the route ahead of this frame
        (navwm.model.critic). Along closed-loop rollouts it tells a goal the frame shows from one out of
        view (navwm.eval.memory.MemoryConfig.far_gate)."""
        if self.critic is None:
            raise ValueError("no critic attached (navwm-train-critic)")
        return float(torch.sigmoid(self._critic(obs_latent, goal_latent)["far_logit"][0]))

    def critic_goal_reading(self, obs_latent: torch.Tensor, goal_latent: torch.Tensor) -> tuple[np.ndarray, float]:
        """`critic_goal_estimate` and `critic_far_probability` of one critic pass: (estimate (4,), p_far)."""
        if self.critic is None or not self.critic.config.pose_head:
            raise ValueError("no critic with a pose head attached (navwm-train-critic --pose-head)")
        out = self._critic(obs_latent, goal_latent)
        pose = out["pose"][0]
        steps = torch.expm1(out["log_dist"][0]).clamp(0.0, float(self.critic.config.max_offset))
        return np.array([float(pose[0]), float(pose[1]), float(pose[2]), float(steps)]), float(torch.sigmoid(out["far_logit"][0]))

    @torch.no_grad()
    def _critic(self, obs_latent: torch.Tensor, goal_latent: torch.Tensor) -> dict[str, torch.Tensor]:
        z = torch.as_tensor(obs_latent, dtype=torch.float32, device=self.device)
        g = torch.as_tensor(goal_latent, dtype=torch.float32, device=self.device)
        return self.critic(z, g)

    @torch.no_grad()
    def predict(self, context, obs, goal=None, spacing: float | None = None, imagine: bool = True, reason: bool = True,
                steps: int | None = None, seed: int = 0, encoded: Encoded | None = None, extra_waypoints: np.ndarray | Callable | None = None,
                verify_goal: bool = False) -> Prediction:
        """One decision's proposals, imagined frames and reasoning maps (see `Prediction`).

        `extra_waypoints` (P, N, 3) spacing units: candidates of the caller's own (the planner's motion
        primitives) appended after the K proposals, imagined and reasoned about like them. They have no
        intent probability of their own; each gets the smallest of the K proposals' (the intent term
        then never favours them), so `probs` no longer sums to 1; `targets` holds their last waypoint, and
        `anchors` keeps the K codebook rows only. Or a function of the proposals, (waypoints (K, N, 3),
        probs (K,), goal_estimate= (4,) or None) -> (extra (P, N, 3), extra_probs (P,) or None), for
        candidates made from them and from this decision's goal estimate (the planner's steered copies of
        the most probable one, which keep its probability; its arc to a near goal); None probs: the
        smallest, as above. P may be 0. `verify_goal`: the goal estimate of a near goal is the critic's combined with
        the goal verifier's (`estimate_goal`)."""
        sp = float(spacing if spacing is not None else self.cfg.frames.spacing)
        t0 = time.perf_counter()
        enc = encoded if encoded is not None else self.encode(context, obs, goal)
        t1 = time.perf_counter()
        prop = self.propose(enc, seed)
        wp = prop["waypoints"]  # (1, K, N, 3)
        probs, targets = prop["probs"][0].cpu().numpy(), prop["targets"][0].cpu().numpy()
        goal_estimate = self.estimate_goal(enc, goal, spacing=sp, verify=verify_goal) if goal is not None and self.has_goal_estimate else None
        if extra_waypoints is not None:
            extra, extra_p = (extra_waypoints(wp[0].cpu().numpy(), probs, goal_estimate=goal_estimate) if callable(extra_waypoints)
                              else (extra_waypoints, None))  # fmt: skip
            extra = np.asarray(extra, np.float32)
            if extra.ndim != 3 or extra.shape[1:] != tuple(wp.shape[2:]) or not np.isfinite(extra).all():
                raise ValueError(f"extra_waypoints must be finite (P, {wp.shape[2]}, {wp.shape[3]}) spacing units, got shape {extra.shape}")
            if extra_p is None:
                extra_p = np.full(len(extra), probs.min(), probs.dtype)
            extra_p = np.asarray(extra_p, probs.dtype).reshape(-1)
            if len(extra_p) != len(extra) or not (np.isfinite(extra_p).all() and (extra_p >= 0).all()):
                raise ValueError(f"extra_waypoints: the extra candidates' probabilities must be {len(extra)} finite values >= 0, got {extra_p!r}")
            wp = torch.cat([wp, torch.as_tensor(extra, dtype=wp.dtype, device=wp.device)[None]], 1)  # (1, K + P, N, 3)
            probs = np.concatenate([probs, extra_p])
            targets = np.concatenate([targets, extra[:, -1, :2].astype(targets.dtype)])
        anchors = self.model.trajectory.anchors
        pred = Prediction(
            waypoints=wp[0].cpu().numpy(), probs=probs, targets=targets,
            anchors=anchors.cpu().numpy() if anchors is not None else None, spacing=sp,
        )
        pred.goal_estimate = goal_estimate
        t2 = time.perf_counter()
        if imagine and self.model.world_model is not None:
            gen = torch.Generator(device=self.device).manual_seed(int(seed))
            lat, prior = self.imagine_latents(enc, wp, sp, steps, gen)
            lat = lat[0]  # (K, N, C, h, w)
            pred.latents = lat
            t3 = time.perf_counter()
            k, n = lat.shape[:2]
            shown, generated, warped, unrefined = self.render_imagined_parts(lat.flatten(0, 1), prior)
            pred.frames = shown.reshape(k, n, *shown.shape[1:])
            if unrefined is not None:
                pred.unrefined = unrefined.reshape(k, n, *unrefined.shape[1:])
            pred.generated = generated.reshape(k, n, *generated.shape[1:])
            if prior is not None:
                pred.prior_frames = warped.reshape(k, n, *warped.shape[1:])
                pred.prior_visible = prior.visible[:, 0].bool().cpu().numpy().reshape(k, n, *warped.shape[1:3])
            pred.timings_ms["decode"] = 1e3 * (time.perf_counter() - t3)
            pred.timings_ms["imagine"] = 1e3 * (t3 - t2)
        if reason and self.model.reasoning is not None:
            k = wp.shape[1]
            with self.autocast():
                depth, sem = self.model.reason(enc.select(torch.zeros(k, dtype=torch.long, device=self.device)), wp[0])
            depth, sem = depth.float(), sem.float()
            pred.depth = depth.cpu().numpy()
            pred.semantic = sem.argmax(2).to(torch.uint8).cpu().numpy() if self.cfg.reasoning.semantic_mode == "classes" else sem.cpu().numpy()
        pred.timings_ms.update(encode=1e3 * (t1 - t0), propose=1e3 * (t2 - t1), total=1e3 * (time.perf_counter() - t0))
        return pred

    @torch.no_grad()
    def imagine_frames(self, enc: Encoded, waypoints: torch.Tensor, spacing: float, steps: int | None = None,
                       generator: torch.Generator | None = None) -> tuple[torch.Tensor, np.ndarray]:
        """waypoints (1, K, N, 3) spacing units -> (imagined latents (K, N, C, h, w), frames (K, N, S, S, 3)
        uint8 as the user sees them: composited with the geometric prior where world_model.composite)."""
        lat, prior = self.imagine_latents(enc, waypoints, spacing, steps, generator)
        lat = lat[0]
        k, n = lat.shape[:2]
        shown = self.render_imagined(lat.flatten(0, 1), prior)[0]
        return lat, shown.reshape(k, n, *shown.shape[1:])

    @torch.no_grad()
    def imagine_poses(self, enc: Encoded, poses: np.ndarray, spacing: float | None = None, steps: int | None = None, seed: int = 0) -> np.ndarray:
        """Imagined frames (P, H, W, 3) uint8 at arbitrary poses (P, 3) of the current frame (spacing units)."""
        sp = float(spacing if spacing is not None else self.cfg.frames.spacing)
        wp = torch.as_tensor(np.asarray(poses, dtype=np.float32), device=self.device)[None, None]  # (1, 1, P, 3)
        gen = torch.Generator(device=self.device).manual_seed(int(seed))
        lat, prior = self.imagine_latents(enc, wp, sp, steps, gen)
        return self.render_imagined(lat[0, 0], prior)[0]  # (P, S, S, 3)

    # ------------------------------------------------------------------ capabilities, encoded-state calls, planning extras (issue 14)
    # The planner and the offline evaluation ask these, never `predictor.model`.
    critic = None  # navwm.model.critic.GoalDistanceCritic, from <checkpoint>/critic/ (attach_planning)
    goal_reader = None  # navwm.model.goal_reader.GoalReader, from <checkpoint>/goal_reader/ (attach_planning)
    foresight_weights = None  # navwm.eval.scorers.ForesightWeights, from <checkpoint>/foresight_weights.json
    frame_refiner = None  # navwm.model.frame_refiner.FrameRefiner, from <checkpoint>/frame_refiner/ (attach_planning)
    goal_verifier = None  # navwm.model.goal_verifier.GoalVerifier, from <checkpoint>/goal_verifier/ (attach_planning)

    @property
    def has_trajectory(self) -> bool:
        return self.model.trajectory is not None

    @property
    def has_world_model(self) -> bool:
        return self.model.world_model is not None

    @property
    def has_reasoning(self) -> bool:
        return self.model.reasoning is not None

    @property
    def has_goal_head(self) -> bool:
        return getattr(self.model, "goal_head", None) is not None

    @property
    def has_goal_estimate(self) -> bool:
        """Whether `predict` estimates where the goal is (the `goal` scorer's input): from the model's
        goal head, else from an attached goal reader or critic pose head."""
        return self.has_goal_head or self.goal_reader is not None or (self.critic is not None and bool(getattr(self.critic.config, "pose_head", False)))

    @property
    def has_foresight_scorer(self) -> bool:
        """Whether the shipped planner's `foresight` scorer can run: an attached critic and foresight weights
        (a checkpoint folder's critic/ and foresight_weights.json)."""
        return self.critic is not None and self.foresight_weights is not None

    def network_modules(self) -> dict[str, torch.nn.Module]:
        """The networks whose forward calls a decision's cost counts: "backbone" and, if present, "world_model" (the CDiT)."""
        return {k: m for k, m in (("backbone", self.model.backbone), ("world_model", self.model.world_model)) if m is not None}

    def attach_planning(self, folder) -> "Predictor":
        """Load the planning extras a checkpoint folder may hold beside the model: the goal-progress
        critic (`critic/`), the goal reader (`goal_reader/`), the foresight scorer's weights
        (`foresight_weights.json`), the depth refiner (`depth_refiner/`, navwm.model.depth_refiner:
        the prior then warps by its depth) and the frame refiner (`frame_refiner/`,
        navwm.model.frame_refiner: the shown frames' detail) and the goal verifier (`goal_verifier/`,
        navwm.model.goal_verifier: near goals' pose). Absent files leave them None; present but broken ones raise,
        naming the file."""
        from pathlib import Path

        from navwm.eval.scorers import WEIGHTS_NAME, ForesightWeights
        from navwm.model.critic import GoalDistanceCritic
        from navwm.model.goal_reader import GoalReader

        folder = Path(folder)
        if (folder / "critic").is_dir():
            self.attach_critic(GoalDistanceCritic.from_pretrained(folder / "critic", map_location=str(self.device)))
        if (folder / "goal_reader").is_dir():
            self.attach_goal_reader(GoalReader.from_pretrained(folder / "goal_reader", map_location=str(self.device)))
        if (folder / WEIGHTS_NAME).is_file():
            self.foresight_weights = ForesightWeights.load(folder / WEIGHTS_NAME)
        if (folder / "depth_refiner").is_dir():
            from navwm.model.depth_refiner import DepthRefiner

            self.model.attach_depth_refiner(DepthRefiner.from_pretrained(folder / "depth_refiner", map_location=str(self.device)))
        if (folder / "frame_refiner").is_dir():
            from navwm.model.frame_refiner import FrameRefiner

            try:
                self.attach_frame_refiner(FrameRefiner.from_pretrained(folder / "frame_refiner", map_location=str(self.device)))
            except ValueError as e:
                raise ValueError(f"{folder / 'frame_refiner'}: {e}") from e
        if (folder / "goal_verifier").is_dir():
            from navwm.model.goal_verifier import GoalVerifier

            try:
                self.attach_goal_verifier(GoalVerifier.from_pretrained(folder / "goal_verifier", map_location=str(self.device)))
            except ValueError as e:
                raise ValueError(f"{folder / 'goal_verifier'}: {e}") from e
        return self

    def attach_goal_verifier(self, verifier) -> "Predictor":
        """Combine the critic's goal reading with `verifier` (navwm.model.goal_verifier) for goals the critic
        reads near, or None for the critic's reading alone."""
        if verifier is not None:
            s = self.cfg.frames.image_size
            if verifier.config.image_size != s:
                raise ValueError(f"the goal verifier reads {verifier.config.image_size} x {verifier.config.image_size} frames, this model {s} x {s}")
            verifier = verifier.to(self.device).eval()
            verifier.precision = self.precision  # its CNN runs at the predictor's precision
        self.goal_verifier = verifier
        return self

    def attach_frame_refiner(self, refiner) -> "Predictor":
        """Refine every composited frame the user sees with `refiner` (navwm.model.frame_refiner), or
        None to show the composite itself. Only pixels change: latents, the prior and scores by latents
        are as without it."""
        if refiner is not None:
            s = self.cfg.frames.image_size
            if refiner.config.image_size != s:
                raise ValueError(f"the frame refiner is for {refiner.config.image_size} x {refiner.config.image_size} frames, this model shows {s} x {s}")
            if not self.cfg.world_model.composite:
                raise ValueError("a frame refiner refines composited frames; this model's world_model.composite is off")
            refiner = refiner.to(self.device).eval()
        self.frame_refiner = refiner
        return self

    def attach_critic(self, critic) -> "Predictor":
        """Use `critic` (a GoalDistanceCritic on this model's latents) for goal progress."""
        c, h = self.cfg.vae.latent_channels, self.cfg.latent_size
        if (critic.config.latent_channels, critic.config.latent_size) != (c, h):
            raise ValueError(f"the critic reads {critic.config.latent_channels}x{critic.config.latent_size}^2 latents, "
                             f"this model makes {c}x{h}^2")  # fmt: skip
        self.critic = critic.to(self.device).eval()
        return self

    def attach_goal_reader(self, reader) -> "Predictor":
        """Use `reader` (a GoalReader on frames of this model's size) for the goal estimate; None detaches."""
        if reader is not None and reader.config.image_size != self.cfg.frames.image_size:
            raise ValueError(f"the goal reader reads {reader.config.image_size}^2 frames, this model {self.cfg.frames.image_size}^2")
        self.goal_reader = reader.to(self.device).eval() if reader is not None else None
        return self

    @torch.no_grad()
    def reason_candidates(self, enc: Encoded, waypoints) -> tuple[np.ndarray, np.ndarray]:
        """World reasoning at every candidate's future poses: waypoints (K, N, 3) spacing units ->
        depth (K, N, r, r) metres, semantics (K, N, r, r) class ids ("classes") or (K, N, S, r, r) features."""
        if not self.has_reasoning:
            raise ValueError("this checkpoint has no world reasoning (reasoning.enabled = false)")
        wp = torch.as_tensor(np.asarray(waypoints, np.float32), device=self.device)
        k = wp.shape[0]
        depth, sem = self.model.reason(enc.select(torch.zeros(k, dtype=torch.long, device=self.device)), wp)
        depth, sem = depth.float(), sem.float()
        semantic = sem.argmax(2).to(torch.uint8).cpu().numpy() if self.cfg.reasoning.semantic_mode == "classes" else sem.cpu().numpy()
        return depth.cpu().numpy(), semantic

    @torch.no_grad()
    def reason_current(self, enc: Encoded) -> tuple[np.ndarray, np.ndarray | None] | None:
        """World reasoning's current-frame maps of an encoded state (batch 1): depth (r, r) metres (+inf
        where the semantics say sky) and class ids (r, r) (None in feature mode); None without
        reasoning.current_frame."""
        if not self.has_reasoning or not self.cfg.reasoning.current_frame:
            return None
        with self.autocast():
            depth, sem = self.model.reason_current(enc)
        depth = enc.prior_depth if enc.prior_depth is not None else depth  # the prior's map marks the sky
        cls = sem.float().argmax(1)[0].to(torch.uint8).cpu().numpy() if self.cfg.reasoning.semantic_mode == "classes" else None
        return depth[0].float().cpu().numpy(), cls

    @torch.no_grad()
    def goal_distance(self, latents: torch.Tensor, goal_latents: torch.Tensor) -> np.ndarray:
        """The critic's steps from frames to goals: latents (P, C, h, w), goal_latents (C, h, w) (one goal
        for all) or (P, C, h, w) (one per frame) -> (P,)."""
        if self.critic is None:
            raise ValueError("no goal-progress critic attached (a checkpoint folder's critic/, or attach_critic)")
        g = torch.as_tensor(goal_latents, dtype=torch.float32, device=self.device)
        g = g[None] if g.ndim == 3 else g
        return self.critic.distance(torch.as_tensor(latents, dtype=torch.float32, device=self.device), g).cpu().numpy()

    def teleop(self, context, obs, spacing: float | None = None, steps: int | None = None) -> "TeleopSession":
        return TeleopSession(self, context, obs, spacing, steps)


class TeleopSession:
    """Drive inside the model's imagination, one action at a time.

    The encoded context of the last *anchor* frame is reused: each action moves the imagined robot
    and the world model renders the frame at the accumulated pose relative to the anchor, in one
    sampler call. Once the robot has moved `horizon` steps from its anchor (the range the world model
    was trained for), the newest imagined frames become the new context and current frame
    (re-encoding once), as in the paper's imagined rollouts.
    """

    def __init__(self, predictor: Predictor, context, obs, spacing: float | None, steps: int | None):
        self.p = predictor
        self.spacing = float(spacing if spacing is not None else predictor.cfg.frames.spacing)
        self.steps = steps
        self.history = [np.asarray(f) for f in context] + [np.asarray(obs)]  # frames seen or imagined, newest last
        self.pose = np.zeros(3)  # robot pose in the START frame (x, y in spacing units, yaw)
        self.path = [self.pose.copy()]
        self._anchor()

    def _anchor(self) -> None:
        m = self.p.cfg.frames.context
        frames = self.history[-(m + 1) :]
        while len(frames) < m + 1:
            frames = [frames[0]] + frames
        self.enc = self.p.encode(np.stack(frames[:-1]), frames[-1])
        self.anchor_pose = self.pose.copy()
        self.since_anchor = 0

    def pose_after(self, action) -> np.ndarray:
        """The pose (x, y, yaw) in the start frame that `imagine(action)` will move the robot to."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise ValueError(f"a teleop action is (dx, dy, dyaw) with finite values, got {action!r}")
        xy, yaw = to_world(a[None, :2], np.array([a[2]]), self.pose[:2], float(self.pose[2]))
        return np.array([xy[0, 0], xy[0, 1], yaw[0]])

    @property
    def anchor_due(self) -> bool:
        """The next `imagine` re-anchors first (the robot is `horizon` steps from its anchor)."""
        return self.since_anchor >= self.p.cfg.frames.horizon

    def prepare(self) -> bool:
        """Re-anchor now if the next `imagine` would (the work it does first, done ahead, e.g. while
        the caller shows the last frame); True when it did. The frames imagined are the same."""
        if self.anchor_due:
            self._anchor()
            return True
        return False

    @torch.no_grad()
    def imagine(self, action, seed: int = 0) -> np.ndarray:
        """Apply action (dx, dy, dyaw) in the robot's current frame (spacing units) -> imagined frame (H, W, 3)."""
        pose = self.pose_after(action)
        self.prepare()
        self.pose = pose
        self.path.append(self.pose.copy())
        rel_xy, rel_yaw = to_local(self.pose[None, :2], np.array([self.pose[2]]), self.anchor_pose[:2], float(self.anchor_pose[2]))
        rel = np.array([[rel_xy[0, 0], rel_xy[0, 1], rel_yaw[0]]])
        frame = self.p.imagine_poses(self.enc, rel, self.spacing, self.steps, seed)[0]
        self.history.append(frame)
        self.since_anchor += 1
        return frame


if __name__ == "__main__":
    import sys

    if sys.argv[1:] != ["--default-precision"]:
        raise SystemExit("usage: python -m navwm.inference --default-precision")
    print(default_precision())
