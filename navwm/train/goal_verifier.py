"""`navwm-train-goal-verifier`: train the goal verifier (navwm.model.goal_verifier) of a NavWM checkpoint.

    navwm-train-goal-verifier --ckpt checkpoints/navwm --data data/benchmark --out runs/goal_verifier
    navwm-train-goal-verifier --ckpt checkpoints/navwm --data data/benchmark --evaluate runs/goal_verifier/final [--split seen|unseen|val]

Data: approach views (navwm.train.views.render_approach: a frame rendered `--min-range`..`--max-range`
metres from a route frame, on the side the route comes from, turned so that the frame's position lies at a
bearing within +-60 degrees; `--range-law log` spreads the distances in log metres, `--line-of-sight` keeps only
views with a free straight line to the goal), `--views` of the TRAIN split's trajectories outside the validation
carve of whole training scenes and `--val-views` of the carve's (the test splits' for `--evaluate --split
seen|unseen`). `--ranges` sets the reading's grid of goal ranges (metres; the uniform negatives reach 1.25x its
farthest).
For each: the view, its goal (the route frame), the depth the checkpoint predicts for the view (its depth
refiner's where it has one: `Predictor.encode`, the frozen model, as at inference), the goal camera's true
pose in the view's frame, and the critic's reading of the same pair, for comparison. Cached as
`OUT/cache_train.npz` / `cache_val.npz` (written whole, then renamed; a rerun reuses them and refuses a
cache made for other settings).

Training: each step draws `--batch` views; each view's true pose and `--negatives` hypotheses (a third
perturbed around it, a third with the bearing pulled towards "ahead", a third anywhere on the reading's
grid) are warped and scored, and a softmax over them is trained towards the true pose (cross-entropy),
AdamW with a one-cycle schedule, bfloat16 autocast where the CPU has bfloat16 units. At the end the
validation views are read (the grid search of `GoalVerifier.read`) and the median bearing error of the
goals in view (within +-45 degrees) is reported beside the critic's and their combination's. The folder
is written to `OUT/final/` (atomically) with its metrics; the run is minutes long and not resumable.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from navwm.model.goal_verifier import GoalVerifier, GoalVerifierConfig, GoalVerifierError, combine_readings, verifier_inputs
from navwm.model.navwm import CheckpointError
from navwm.train.depth_refiner import _cache

METRIC_COLUMNS = ("step", "lr", "loss", "top1", "seconds")
HALF_FOV_DEG = 45.0  # "in view": the evaluation's goals within the camera's half field of view
# The uniform negatives: range (m, log-uniform), bearing and goal-yaw-minus-bearing (deg, uniform, +-):
# a little beyond the default grid of GoalVerifierConfig (0.3-4.7 m, +-60, +-60).
NEGATIVE_RANGE_M = (0.25, 6.0)
NEGATIVE_BEARING_DEG = 65.0
NEGATIVE_YAW_OFFSET_DEG = 75.0


@dataclass
class GoalVerifierTrainConfig:
    views: int = 6000
    val_views: int = 400
    min_range_m: float = 0.3
    max_range_m: float = 5.0
    range_law: str = "uniform"  # the views' distance to their goal: "uniform" in metres or "log" (render_approach)
    line_of_sight: bool = False  # only views whose straight segment to the goal is free (render_approach)
    steps: int = 2500
    batch: int = 8
    negatives: int = 23
    lr: float = 1e-3
    seed: int = 0
    log_every: int = 100

    def __post_init__(self):
        for name in ("views", "val_views", "steps", "batch", "negatives", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"GoalVerifierTrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.min_range_m <= self.max_range_m or not self.lr > 0 or self.range_law not in ("uniform", "log"):
            raise ValueError(f"GoalVerifierTrainConfig: need 0 < min_range_m <= max_range_m, lr > 0 and range_law uniform or log, got "
                             f"{self.min_range_m}, {self.max_range_m}, {self.lr}, {self.range_law!r}")  # fmt: skip


def view_trajectories(data: str, split: str, seed: int = 0) -> list:
    """The trajectories whose approach views a split reads: "train" (the TRAIN split outside the
    validation carve), "val" (the carve), "seen" / "unseen" (the test split of the seen families / the forest)."""
    from navwm.data.gnm import GNMRoot
    from navwm.data.validation import carve_validation
    from navwm.eval.offline import group_datasets

    gnm = GNMRoot(data)
    if split in ("train", "val"):
        carve = carve_validation(data, 2, seed)
        names = carve.train if split == "train" else carve.val
        trajs = [gnm.load_trajectory(d, n) for d, ns in names.items() for n in ns]  # the carve's order
    elif split in ("seen", "unseen"):
        trajs = [gnm.load_trajectory(d, n) for d in group_datasets(data, split) for n in gnm.traj_names(d, "test")]
    else:
        raise ValueError(f"view_trajectories: split must be train, val, seen or unseen, got {split!r}")
    trajs = [t for t in trajs if len(t) > 8]
    if not trajs:
        raise ValueError(f"{data}: no {split} trajectory longer than 8 frames")
    return trajs


@torch.no_grad()
def build_cache(predictor, data: str, split: str, count: int, cfg: GoalVerifierTrainConfig) -> dict[str, np.ndarray]:
    """`count` approach views of `split` (module docstring): frame, goal (V, S, S, 3) uint8, depth (V, S, S)
    metres, pose (V, 3) the goal camera in the view's frame (m, rad), critic (V, 3) the critic's reading of
    it (m, rad), spacing (V,)."""
    from navwm.data.gnm import GNMRoot, read_frame
    from navwm.geometry import to_local, wrap_angle
    from navwm.train.views import render_approach

    gnm = GNMRoot(data)
    trajs = view_trajectories(data, split, cfg.seed)
    rng = np.random.default_rng(cfg.seed + {"train": 1, "val": 2, "seen": 3, "unseen": 4}[split])
    s = predictor.cfg.frames.image_size
    views = render_approach(trajs, max(1, math.ceil(count / len(trajs))), rng, s, min_range_m=cfg.min_range_m, max_range_m=cfg.max_range_m,
                            range_law=cfg.range_law, line_of_sight=cfg.line_of_sight)  # fmt: skip
    pick = rng.permutation(len(views))[:count]
    rec: dict[str, list] = {k: [] for k in ("frame", "goal", "depth", "pose", "critic", "spacing")}
    for v in pick:
        tr, t = trajs[views.traj[v]], int(views.t[v])
        xy, yaw = to_local(tr.position[t][None], tr.yaw[t][None], views.pose[v, :2], float(views.pose[v, 2]))
        frame, goal = views.frames[v], read_frame(tr.frames[t])
        enc = predictor.encode(np.stack([frame] * predictor.cfg.frames.context), frame, goal)
        depth = enc.warp_depth if enc.warp_depth is not None else enc.prior_depth
        sp = float(gnm.spacing(tr.dataset))
        est = predictor.critic_goal_estimate(enc.obs_latent, enc.goal_latent) if predictor.critic is not None else np.zeros(4)
        rec["frame"].append(frame), rec["goal"].append(goal), rec["depth"].append(depth[0].float().cpu().numpy())
        rec["pose"].append([xy[0, 0], xy[0, 1], float(wrap_angle(yaw[0]))]), rec["critic"].append([est[0] * sp, est[1] * sp, est[2]])
        rec["spacing"].append(sp)
    return {k: np.asarray(v, np.float32) if k == "depth" else np.asarray(v) for k, v in rec.items()}


def negatives(true: np.ndarray, n: int, rng: np.random.Generator, range_m: tuple = NEGATIVE_RANGE_M) -> np.ndarray:
    """(n, 3) hypotheses for one true pose (x, y m, yaw): a third perturbed around it, a third with its
    bearing pulled towards "ahead" (the critic's failure), a third anywhere a little beyond the reading's
    grid (range log-uniform in `range_m`, NEGATIVE_* otherwise)."""
    r0, b0, y0 = math.hypot(true[0], true[1]), math.atan2(true[1], true[0]), float(true[2])
    lo, hi = math.log(range_m[0]), math.log(range_m[1])
    bmax, omax = NEGATIVE_BEARING_DEG, NEGATIVE_YAW_OFFSET_DEG
    out = np.empty((n, 3))
    for i in range(n):
        kind = i % 3
        if kind == 0:
            r, b, y = r0 * math.exp(rng.normal(0, 0.35)), b0 + math.radians(rng.normal(0, 15)), y0 + math.radians(rng.normal(0, 20))
        elif kind == 1:
            f = rng.uniform(0, 0.7)
            r, b, y = r0 * math.exp(rng.normal(0, 0.2)), b0 * f, y0 - b0 * (1 - f) * rng.uniform(0, 1)
        else:
            r, b = math.exp(rng.uniform(lo, hi)), math.radians(rng.uniform(-bmax, bmax))
            y = b + math.radians(rng.uniform(-omax, omax))
        out[i] = (r * math.cos(b), r * math.sin(b), y)
    return out


def negative_range(vcfg: GoalVerifierConfig) -> tuple[float, float]:
    """The uniform negatives' range (m): NEGATIVE_RANGE_M, stretched to 1.25x a grid that reaches farther."""
    return NEGATIVE_RANGE_M[0], max(NEGATIVE_RANGE_M[1], 1.25 * max(vcfg.ranges_m))


def _tensors(cache: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    frame = torch.from_numpy(np.asarray(cache["frame"])).permute(0, 3, 1, 2).float() / 255.0
    goal = torch.from_numpy(np.asarray(cache["goal"])).permute(0, 3, 1, 2).float() / 255.0
    return frame, goal, torch.from_numpy(np.asarray(cache["depth"], np.float32))


def bearing_errors(reading: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """|read bearing - true bearing| degrees, wrapped, for readings and poses (V, >= 2) in one frame."""
    db = np.arctan2(reading[:, 1], reading[:, 0]) - np.arctan2(pose[:, 1], pose[:, 0])
    return np.abs(np.degrees(np.arctan2(np.sin(db), np.cos(db))))


def evaluate_verifier(verifier: GoalVerifier, cache: dict, intrinsics) -> dict:
    """Read every view of `cache` -> the median bearing error (deg) of its goals in view (within the half
    field of view) by the verifier, the critic and their combination, overall and within 2 m, with the
    read / true range of each and the verifier's milliseconds a reading."""
    frame, goal, depth = _tensors(cache)
    pose = np.asarray(cache["pose"], np.float64)
    t0 = time.perf_counter()
    ver = np.stack([verifier.read(frame[i : i + 1], goal[i : i + 1], depth[i : i + 1], intrinsics) for i in range(len(pose))])
    ms = 1000.0 * (time.perf_counter() - t0) / max(1, len(pose))
    critic = np.asarray(cache["critic"], np.float64)
    sp = np.asarray(cache["spacing"], np.float64)
    mode = verifier.config.combine
    both = np.stack([combine_readings([c[0] / s, c[1] / s, c[2], 0.0], v, s, mode)[:3] * [s, s, 1] for c, v, s in zip(critic, ver, sp)])
    tb = np.degrees(np.arctan2(pose[:, 1], pose[:, 0]))
    tr = np.hypot(pose[:, 0], pose[:, 1])
    inview = np.abs(tb) <= HALF_FOV_DEG
    near = inview & (tr < 2.0)
    out = {"views": int(len(pose)), "in_view": int(inview.sum()), "ms_per_reading": ms, "combine": mode}
    for name, r in (("verifier", ver), ("critic", critic), ("combined", both)):
        e = bearing_errors(r, pose)
        out[name] = {"bearing_deg": float(np.median(e[inview])), "bearing_within_2m_deg": float(np.median(e[near])) if near.any() else float("nan"),
                     "over_30_deg": float(np.mean(e[inview] > 30)), "range_ratio": float(np.median(np.hypot(r[inview, 0], r[inview, 1]) / tr[inview]))}  # fmt: skip
    return out


def train_goal_verifier(train: dict, cfg: GoalVerifierTrainConfig, vcfg: GoalVerifierConfig, intrinsics, precision: str = "float32",
                        metrics_path: Path | None = None) -> GoalVerifier:  # fmt: skip
    """Train a GoalVerifier on the cached views `train` (module docstring); a CSV of METRIC_COLUMNS goes to `metrics_path`."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = GoalVerifier(vcfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=max(0.05, 2.0 / cfg.steps))
    frame, goal, depth = _tensors(train)
    pose = np.asarray(train["pose"], np.float64)
    n, k = len(pose), cfg.negatives + 1
    bf16 = precision == "bfloat16"
    span = negative_range(vcfg)
    rows, t0, hist = [], time.perf_counter(), []
    model.train()
    for step in range(1, cfg.steps + 1):
        idx = rng.integers(0, n, cfg.batch)
        hyp = torch.from_numpy(np.concatenate([np.concatenate([pose[i][None], negatives(pose[i], cfg.negatives, rng, span)]) for i in idx])).float()
        rep = torch.from_numpy(np.repeat(idx, k))
        x = verifier_inputs(frame[rep], goal[rep], depth[rep], hyp, intrinsics)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            s = model(x).float().view(cfg.batch, k)
        loss = F.cross_entropy(s, torch.zeros(cfg.batch, dtype=torch.long))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        hist.append((float(loss.detach()), float((s[:, 0] > s[:, 1:].amax(1)).float().mean())))  # strictly first: a tie is no win
        if step % cfg.log_every == 0 or step == cfg.steps:
            h = np.asarray(hist[-cfg.log_every :])
            row = {"step": step, "lr": sched.get_last_lr()[0], "loss": float(h[:, 0].mean()), "top1": float(h[:, 1].mean()), "seconds": time.perf_counter() - t0}
            rows.append(row)
            print(f"navwm-train-goal-verifier: step {step} loss {row['loss']:.3f} top-1 of {k} {row['top1']:.2f} ({row['seconds']:.0f} s)", flush=True)
            if metrics_path is not None:
                with open(metrics_path, "w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
                    w.writeheader()
                    w.writerows(rows)
    return model.eval()


def main(argv: list[str] | None = None) -> None:
    d = GoalVerifierTrainConfig()
    p = argparse.ArgumentParser(prog="navwm-train-goal-verifier", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, help="the NavWM checkpoint folder whose predicted depth the verifier warps by")
    p.add_argument("--data", required=True, help="GNM root")
    p.add_argument("--out", help="run folder: caches, metrics.csv, final/")
    p.add_argument("--evaluate", metavar="VERIFIER", help="only score this goal-verifier folder on --split")
    p.add_argument("--split", default="val", choices=("val", "seen", "unseen"))
    for name in ("views", "val_views", "steps", "batch", "negatives", "seed"):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(d, name))
    for name in ("min_range_m", "max_range_m", "lr"):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(d, name))
    p.add_argument("--range-law", default=d.range_law, choices=("uniform", "log"), help="the views' distance to their goal")
    p.add_argument("--line-of-sight", action="store_true", help="only views whose straight segment to the goal is free")
    p.add_argument("--ranges", default=None, help="the reading's coarse grid of goal ranges, metres, comma-separated (default: GoalVerifierConfig's)")
    p.add_argument("--channels", type=int, default=GoalVerifierConfig.channels)
    p.add_argument("--near", type=float, default=GoalVerifierConfig.near_m, help="metres: combined with the critic's reading within this")
    p.add_argument("--combine", default=GoalVerifierConfig.combine, choices=("mean", "replace"))
    p.add_argument("--confidence-gate", type=float, default=0.1,
                   help="the coarse softmax peak below which a reading counts as beyond the grid (0: off; 0.1 chosen on the fresh "
                        "validation set, docs/history.md, twenty-second stop)")
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"), help="training; default: bfloat16 where the CPU has bfloat16 units")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    try:
        _run(p, a)
    except (CheckpointError, GoalVerifierError, ValueError, OSError) as e:
        p.exit(2, f"{p.prog}: error: {e}\n")


def _run(p: argparse.ArgumentParser, a) -> None:
    from navwm.inference import Predictor, default_precision

    cfg = GoalVerifierTrainConfig(views=a.views, val_views=a.val_views, min_range_m=a.min_range_m, max_range_m=a.max_range_m, steps=a.steps,
                                  batch=a.batch, negatives=a.negatives, lr=a.lr, seed=a.seed, range_law=a.range_law,
                                  line_of_sight=a.line_of_sight)  # fmt: skip
    grid = {}
    if a.ranges is not None:
        try:
            grid["ranges_m"] = tuple(float(v) for v in a.ranges.split(",") if v.strip())
        except ValueError:
            raise ValueError(f"--ranges {a.ranges!r}: metres, comma-separated, e.g. 0.3,0.5,1,2,4") from None
    vcfg = GoalVerifierConfig(channels=a.channels, near_m=a.near, combine=a.combine, confidence_gate=a.confidence_gate, **grid)  # bad values refused before the checkpoint loads
    pred = Predictor.from_pretrained(a.ckpt, precision=a.precision or default_precision())
    pred.attach_goal_verifier(None)  # the critic's own reading is what the cache compares with
    vcfg = dataclasses.replace(vcfg, image_size=pred.cfg.frames.image_size)
    intr = pred.model.intrinsics
    meta = lambda split, count: {"ckpt": str(a.ckpt), "data": str(a.data), "split": split, "count": count, "seed": cfg.seed,  # noqa: E731
                                 "range_m": [cfg.min_range_m, cfg.max_range_m],
                                 **({"range_law": cfg.range_law} if cfg.range_law != "uniform" else {}),
                                 **({"line_of_sight": True} if cfg.line_of_sight else {})}  # fmt: skip
    if a.evaluate:
        ver = GoalVerifier.from_pretrained(a.evaluate)
        count = cfg.val_views
        cache = build_cache(pred, a.data, a.split, count, cfg) if not a.out else _cache(Path(a.out) / f"cache_{a.split}.npz", meta(a.split, count),
                                                                                         lambda: build_cache(pred, a.data, a.split, count, cfg))  # fmt: skip
        print(json.dumps({"split": a.split, **evaluate_verifier(ver, cache, intr)}, indent=1))
        return
    if not a.out:
        p.error("--out is required to train")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train = _cache(out / "cache_train.npz", meta("train", cfg.views), lambda: build_cache(pred, a.data, "train", cfg.views, cfg))
    val = _cache(out / "cache_val.npz", meta("val", cfg.val_views), lambda: build_cache(pred, a.data, "val", cfg.val_views, cfg))
    print(f"navwm-train-goal-verifier: {len(train['pose'])} training / {len(val['pose'])} validation views ({time.perf_counter() - t0:.0f} s)", flush=True)
    precision = a.precision or default_precision()
    model = train_goal_verifier(train, cfg, vcfg, intr, precision, out / "metrics.csv")
    res = evaluate_verifier(model, val, intr)
    print(json.dumps({"split": "val", **res}, indent=1))
    model.save_pretrained(out / "final", metrics={"train": asdict(cfg), "val": res, "precision": precision})
    print(f"navwm-train-goal-verifier: wrote {out / 'final'} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
