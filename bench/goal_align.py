"""Can the goal's pose be measured from the current frame's depth? (issue 14, near misses)

    python bench/goal_align.py [--ckpt checkpoints/navwm] [--samples 48] [--offsets 2 12] [--split val]

On evenly spaced nominal samples of the validation carve of the TRAINING scenes (default) with the goal
frame `--offsets` steps ahead on the same route, the goal's position in the current robot frame is
estimated three ways and compared with the recorded one (metres):
  pose head      the critic's goal-pose head (what the planner's goal term aims at today);
  align recorded direct alignment (navwm.eval.goal_align) with the recorded depth: the method's ceiling;
  align predicted the same with world reasoning's current-frame depth (what the closed loop has).
Printed per range bucket of the true goal distance: the median error, the share within 0.5 m (the
success radius), the median bearing error (degrees: what steering by the estimate needs), and the
alignment's median time. `--x-max M` widens the alignment's search forward for far goals.

Measured on 2026-12-23 (docs/history.md, tenth stop), shipped checkpoints/navwm, 40 validation samples,
goals 2-6 steps ahead (0.5-2 m), 16 px coarse / 32 px fine search, L1 cost: the pose head's median error
0.35 m (70 % within 0.5 m), alignment with the recorded depth 0.17 m (65 %), with the predicted depth
0.28 m (60 %); beyond 1 m and with the gradient cost the alignment was worse. Not a lever: it stays a
probe here, not a part of the planner. Goals 8-20 steps ahead (1-5 m, `--offsets 8 20 --x-max 6`, the
staged checkpoints-next/navwm, 2026-12-24, eleventh stop): the pose head's median bearing error 3-6 degrees
(position 0.83 m), the alignment's 6-18 degrees beyond 2 m.

The alignment:

The closed loop loses goals that are in view to near misses: the robot passes a median 0.65 m from
the goal (success needs 0.5 m) and drives on (docs/history.md, ninth stop); navwm.eval.memory's notes
put the critic's pose head 1-1.5 m off in range at 1-2 m (6000 same-route validation pairs), this
probe 0.35 m median in position for goals 0.5-2 m ahead on the route. World reasoning already predicts the current
frame's metric depth, and the world model's geometric prior (navwm.model.warp) moves the current frame
to any pose by it. So the goal's pose can be *measured*: the goal image is what the current frame
looks like from the goal pose, and

    T* = argmin_T  L(T),   L(T) = sum_p V_T(p) |W_T(p) - G(p)|_1 / sum_p V_T(p)      (p over pixels)

with W_T the current frame warped to the planar pose T = (dx, dy, dyaw) (robot frame, metres /
radians) by the depth, V_T its visibility (disocclusions and what lay outside the current view are
not compared), and G the goal image: direct image alignment, as direct visual odometry aligns two
frames by photometric error (a pose hypothesis with too little of its view covered, coverage
sum V_T / HW below `min_coverage`, is not a candidate: a pose that sees almost nothing matches
anything).

Search: exhaustive on a coarse grid (`coarse_size` pixels, steps `coarse_step` metres / `yaw_step`
radians over the box `x_range` x `y_range` x `yaw_range`), then a finer grid around the best
`refine_top` coarse poses at `fine_size` pixels. The result carries the photometric cost, the coverage,
and `margin`: how much worse the best pose farther than `margin_radius` metres from T* scores (an
ambiguous view, e.g. a uniform wall, has a small margin). Units: metres and radians, robot frame x
forward, y left, as everywhere in navwm.eval.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from benchutil import policy_samples
from navwm.camera import CameraIntrinsics
from navwm.model.warp import warp_image


@dataclass(frozen=True)
class AlignConfig:
    x_range: tuple[float, float] = (-0.5, 4.0)  # metres forward
    y_range: tuple[float, float] = (-2.0, 2.0)  # metres left
    yaw_range: tuple[float, float] = (-math.pi / 2, math.pi / 2)
    coarse_step: float = 0.25  # metres
    yaw_step: float = math.radians(15.0)
    coarse_size: int = 32  # pixels: the coarse search's image size
    fine_size: int = 32  # pixels: the refinement's image size
    cost: str = "l1"  # "l1": RGB; "grad": RGB plus the image gradients' L1 (edges weigh more than flat walls)
    refine_top: int = 3
    refine_step: float = 0.0625  # metres
    refine_yaw_step: float = math.radians(3.75)
    refine_cells: int = 4  # the fine grid spans +- this many fine steps around each coarse pose
    min_coverage: float = 0.4
    margin_radius: float = 0.75  # metres
    batch: int = 1024  # hypotheses warped at once

    def __post_init__(self):
        for name in ("x_range", "y_range", "yaw_range"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"AlignConfig.{name} must be a finite (low, high) with low < high, got {(lo, hi)}")
        if not (self.coarse_step > 0 and self.yaw_step > 0 and self.refine_step > 0 and self.refine_yaw_step > 0):
            raise ValueError(f"AlignConfig: steps must be > 0, got {self}")
        if self.cost not in ("l1", "grad"):
            raise ValueError(f"AlignConfig.cost must be 'l1' or 'grad', got {self.cost!r}")
        if self.coarse_size < 8 or self.fine_size < 8 or self.refine_top < 1 or self.refine_cells < 1 or self.batch < 1:
            raise ValueError(f"AlignConfig: coarse_size >= 8, refine_top / refine_cells / batch >= 1, got {self}")
        if not 0.0 < self.min_coverage < 1.0 or self.margin_radius <= 0:
            raise ValueError(f"AlignConfig: min_coverage in (0, 1) and margin_radius > 0, got {self.min_coverage}, {self.margin_radius}")


@dataclass
class AlignResult:
    pose: np.ndarray  # (3,) the goal camera's pose (dx, dy metres, dyaw rad) in the current robot frame
    cost: float  # mean |W - G| over visible pixels, RGB in [0, 1]
    coverage: float  # visible fraction of the goal view at that pose
    margin: float  # cost of the best pose farther than margin_radius from `pose`, minus `cost` (inf if none)


def _grid(xs: np.ndarray, ys: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    g = np.stack(np.meshgrid(xs, ys, yaws, indexing="ij"), -1).reshape(-1, 3)  # (P, 3)
    return g.astype(np.float32)


def _span(lo: float, hi: float, step: float) -> np.ndarray:
    n = int(math.floor((hi - lo) / step + 1e-6)) + 1
    return lo + step * np.arange(n)


def _grad(x: torch.Tensor) -> torch.Tensor:
    """(B, 2, H, W) horizontal / vertical differences of the grey image of x (B, 3, H, W), 0 at the last column / row."""
    g = x.mean(1, keepdim=True)
    gx = F.pad(g[..., :, 1:] - g[..., :, :-1], (0, 1, 0, 0))
    gy = F.pad(g[..., 1:, :] - g[..., :-1, :], (0, 0, 0, 1))
    return torch.cat([gx, gy], 1)


def photometric_costs(image: torch.Tensor, depth: torch.Tensor, goal: torch.Tensor, poses: np.ndarray, intr: CameraIntrinsics,
                      batch: int, cost: str = "l1") -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """L(T) and the coverage of each pose (P, 3): image / goal (3, S, S) in [0, 1], depth (S, S) metres
    (+inf = sky, <= 0 or NaN = unknown: never splatted). -> costs (P,), coverage (P,)."""
    costs, cover = [], []
    for i in range(0, len(poses), batch):
        p = torch.as_tensor(poses[i:i + batch])
        b = len(p)
        wp = warp_image(image[None].expand(b, -1, -1, -1), depth[None].expand(b, -1, -1), p, intr, fill=False, mode="bilinear")
        vis = wp.visible  # (b, 1, S, S)
        diff = (wp.warped - goal[None]).abs().mean(1, keepdim=True)  # (b, 1, S, S)
        if cost == "grad":  # both neighbours of a difference must be visible
            v2 = vis * F.pad(vis[..., :, 1:], (0, 1, 0, 0)) * F.pad(vis[..., 1:, :], (0, 0, 0, 1))
            diff = diff + 4.0 * (_grad(wp.warped) - _grad(goal[None])).abs().mean(1, keepdim=True) * v2
        err = (diff * vis).flatten(1).sum(1)  # (b,)
        n = vis.flatten(1).sum(1)
        costs.append((err / n.clamp_min(1.0)).numpy())
        cover.append((n / vis[0].numel()).numpy())
    return np.concatenate(costs), np.concatenate(cover)


def align_goal(obs: np.ndarray, depth: np.ndarray, goal: np.ndarray, hfov_deg: float, config: AlignConfig | None = None) -> AlignResult:
    """The goal image's pose by direct alignment (module docstring). obs / goal (H, W, 3) uint8 of one
    size, depth (r, r) metres of the current frame at any resolution (+inf = sky; 0, NaN or negative
    = unknown)."""
    cfg = config or AlignConfig()
    obs, goal = np.asarray(obs), np.asarray(goal)
    if obs.ndim != 3 or obs.shape[2] != 3 or goal.shape != obs.shape or obs.shape[0] != obs.shape[1]:
        raise ValueError(f"align_goal: obs and goal must be square (S, S, 3) images of one size, got {obs.shape} and {goal.shape}")
    d = np.asarray(depth, np.float32)
    if d.ndim != 2:
        raise ValueError(f"align_goal: depth must be (r, r) metres, got shape {d.shape}")
    d = np.where(np.isnan(d) | (d <= 0), 0.0, d).astype(np.float32)  # unknown -> 0 (not splatted); +inf stays sky
    if not (np.isfinite(d) & (d > 0)).any():
        raise ValueError("align_goal: depth has no finite positive value: nothing to warp by")
    s = obs.shape[0]

    def at(size: int):
        img = torch.as_tensor(obs, dtype=torch.float32).permute(2, 0, 1) / 255.0
        g = torch.as_tensor(goal, dtype=torch.float32).permute(2, 0, 1) / 255.0
        if size != s:
            img = F.interpolate(img[None], size=(size, size), mode="area")[0]
            g = F.interpolate(g[None], size=(size, size), mode="area")[0]
        dd = torch.as_tensor(d)[None, None]
        dd = F.interpolate(dd, size=(size, size), mode="nearest")[0, 0]
        return img, dd, g, CameraIntrinsics.from_fov(size, size, hfov_deg)

    img, dd, g, intr = at(min(cfg.coarse_size, s))
    coarse = _grid(_span(*cfg.x_range, cfg.coarse_step), _span(*cfg.y_range, cfg.coarse_step), _span(*cfg.yaw_range, cfg.yaw_step))
    c_cost, c_cov = photometric_costs(img, dd, g, coarse, intr, cfg.batch, cfg.cost)
    c_cost = np.where(c_cov >= cfg.min_coverage, c_cost, np.inf)
    order = np.argsort(c_cost)[: cfg.refine_top]
    order = order[np.isfinite(c_cost[order])]
    if len(order) == 0:
        return AlignResult(pose=np.full(3, np.nan), cost=math.inf, coverage=0.0, margin=0.0)
    img, dd, g, intr = at(min(cfg.fine_size, s))
    offs = np.arange(-cfg.refine_cells, cfg.refine_cells + 1)
    fine = np.concatenate([_grid(c[0] + offs * cfg.refine_step, c[1] + offs * cfg.refine_step, c[2] + offs * cfg.refine_yaw_step)
                           for c in coarse[order]])  # fmt: skip
    f_cost, f_cov = photometric_costs(img, dd, g, fine, intr, cfg.batch, cfg.cost)
    f_cost = np.where(f_cov >= cfg.min_coverage, f_cost, np.inf)
    best = int(np.argmin(f_cost))
    pose = fine[best].astype(np.float64)
    # The margin on the coarse grid (the fine one only looks near the best few): how much worse the best
    # coarse pose away from T* is, at the coarse size (both costs at one size).
    far = np.hypot(coarse[:, 0] - pose[0], coarse[:, 1] - pose[1]) > cfg.margin_radius
    near_best = c_cost[~far].min() if (~far).any() else math.inf
    margin = float(c_cost[far].min() - near_best) if far.any() and np.isfinite(c_cost[far]).any() else math.inf
    return AlignResult(pose=pose, cost=float(f_cost[best]), coverage=float(f_cov[best]), margin=margin)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--split", default="val", choices=("val", "test"))
    p.add_argument("--samples", type=int, default=48)
    p.add_argument("--offsets", type=int, nargs=2, default=(2, 12), metavar=("MIN", "MAX"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cost", default="l1", choices=("l1", "grad"))
    p.add_argument("--coarse-size", type=int, default=32)
    p.add_argument("--fine-size", type=int, default=32)
    p.add_argument("--show", type=int, default=0, help="print the first N samples' estimates")
    p.add_argument("--x-max", type=float, default=AlignConfig.x_range[1], help="metres: the alignment's search box reaches this far forward")
    a = p.parse_args()
    from navwm.eval.offline import _u8
    from navwm.inference import Predictor, default_precision

    torch.set_num_threads(a.threads)
    ds, idx = policy_samples(a.data, a.split, tuple(a.offsets), a.samples)
    pr = Predictor.from_pretrained(a.ckpt, precision=default_precision()).attach_planning(a.ckpt)
    hfov = pr.cfg.frames.hfov_deg
    cfg = AlignConfig(cost=a.cost, coarse_size=a.coarse_size, fine_size=a.fine_size, x_range=(AlignConfig.x_range[0], a.x_max))
    rows, times = [], []
    for j, i in enumerate(idx):
        it = ds[i]
        sp = float(it["spacing"])
        true = it["goal_pose"].numpy()[:2] * sp  # metres
        ctx, obs, goal = _u8(it["context"]), _u8(it["obs"]), _u8(it["goal"])
        rec = it["obs_depth"].numpy().astype(np.float32)
        rec = np.where(rec == 0, np.inf, rec)  # the benchmark's "no hit": sky / beyond range
        with torch.no_grad():
            enc = pr.encode(ctx, obs, goal)
            head = pr.estimate_goal(enc, goal)[:2] * sp if pr.has_goal_estimate else np.full(2, np.nan)
            cur = pr.reason_current(enc)
        t0 = time.perf_counter()
        r_rec = align_goal(obs, rec, goal, hfov, cfg)
        times.append(time.perf_counter() - t0)
        r_pred = align_goal(obs, cur[0], goal, hfov, cfg) if cur is not None else None
        est = {"pose head": head, "align recorded": r_rec.pose[:2],
               "align predicted": r_pred.pose[:2] if r_pred is not None else np.full(2, np.nan)}  # fmt: skip
        rows.append((float(np.hypot(*true)), {k: (float(np.hypot(*(v - true))), _bearing_error(v, true)) for k, v in est.items()}))
        if j < a.show:
            print(f"sample {i}: true {true.round(2)} | " + " | ".join(f"{k} {np.round(v, 2)}" for k, v in est.items())
                  + f" | margins {r_rec.margin:.3f} / {r_pred.margin if r_pred else float('nan'):.3f}", flush=True)  # fmt: skip
    print(f"{a.split}: {len(rows)} samples, goals {a.offsets[0]}-{a.offsets[1]} steps ahead; {a.ckpt}; "
          f"alignment {statistics.median(times) * 1e3:.0f} ms median ({cfg.coarse_size} px coarse)")  # fmt: skip
    buckets = [(0.0, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 99.0)]
    names = list(rows[0][1])
    print(f"{'true range':>12} {'n':>3} " + " ".join(f"{n + ' (position, bearing)':>35}" for n in names))
    for lo, hi in buckets + [(0.0, 99.0)]:
        sel = [r for r in rows if lo <= r[0] < hi]
        if not sel:
            continue
        cells = []
        for n in names:
            e = np.array([r[1][n][0] for r in sel])
            b = np.array([r[1][n][1] for r in sel])
            cells.append(f"{np.nanmedian(e):5.2f} m, {np.mean(e < 0.5) * 100:3.0f} % < 0.5 m, {np.nanmedian(b):4.1f} deg")
        label = "all" if (lo, hi) == (0.0, 99.0) else f"{lo:.0f}-{hi:.0f} m" if hi < 99 else f">= {lo:.0f} m"
        print(f"{label:>12} {len(sel):3d} " + " ".join(f"{c:>35}" for c in cells))


def _bearing_error(est: np.ndarray, true: np.ndarray) -> float:
    """Degrees between the estimated and the true goal's bearing from the robot (NaN for a NaN estimate)."""
    d = math.atan2(est[1], est[0]) - math.atan2(true[1], true[0])
    return abs(math.degrees((d + math.pi) % (2 * math.pi) - math.pi)) if np.isfinite(est).all() else float("nan")


if __name__ == "__main__":
    main()
