"""`navwm-train-goal-reader`: train the RGB goal reader (navwm.model.goal_reader) on the benchmark frames.

    navwm-train-goal-reader --data data/benchmark --out runs/goal_reader --steps 4000
    navwm-train-goal-reader --data data/benchmark --evaluate runs/goal_reader/final [--split test] [--compare-critic checkpoints/navwm]

Data: the TRAIN split minus the validation carve of whole training scenes (navwm.data.validation, the
critic's carve); the test split is read only by `--evaluate ... --split test`. All frames of the
selected trajectories are read once into memory (uint8, ~12 KB a frame). Pairs (`sample_pairs`):

    route   offset o ~ U{1..max_offset} first (every offset equally represented, the episodes'
            20-60 included), then a trajectory longer than o and t ~ U{0..T-1-o}: frame t, goal
            t + o, labelled with the goal frame's pose in frame t's robot frame and o steps
    scene   with chance `scene_share`: frame t of one trajectory, the goal a frame of another
            trajectory of the same scene whose position lies within `max_range_m` (rejection
            sampling): views of the goal from off its route, as the closed loop has them once the
            robot strays; labelled with the pose, steps unknown

    view    with chance `view_share`: the frame is a rendered view from a pose perturbed off a
            route frame t (`render_views`: position N(0, view_lateral_m) per axis, in free space;
            heading the route's plus N(0, 30 deg) or, with chance 1/2, any heading), the goal a
            route frame t + o, o ~ U{0..max_offset}: what the closed loop shows once the robot
            leaves the route or turns (measured along rollouts, a reader trained on route pairs
            alone is off by 5 degrees for goals ahead, by 60-110 beside or behind); labelled with
            the pose, steps unknown

Augmentation: both frames mirrored left-right with chance 1/2 (y and yaw negated), and a brightness /
contrast jitter drawn per frame. AdamW, linear warm-up then cosine, bfloat16 autocast where the CPU
has bfloat16 units. Every `val_every` steps the validation pairs are scored; the weights with the
lowest validation bearing error so far go to `out/best/`, and `out/final/` is that reader (early
stopping on the carved training scenes, never on test; metrics.json names the step). Resumable:
`out/last/` holds weights, optimizer, step and RNG, written to a temporary folder and renamed.

Metrics (`evaluate_reader`, on fixed-seed route pairs of the split; the episodes' band 20-60 steps
and all offsets 1..max_offset): median position error (m), median bearing error (degrees) to goals at
least 1 m away, share of pairs within 0.5 m, median yaw error (degrees).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from navwm.data.gnm import GNMRoot, read_frame
from navwm.data.validation import carve_validation, scene_key
from navwm.geometry import to_local_rows
from navwm.io import atomic_directory
from navwm.model.goal_reader import GoalReader, GoalReaderConfig, GoalReaderError, reader_loss

METRIC_COLUMNS = ("step", "lr", "loss", "xy", "bearing", "yaw", "steps", "val_pos_m", "val_bearing_deg", "val_within_05", "val_yaw_deg", "seconds")
BANDS = {"episodes_20_60": (20, 60), "all": (1, None)}


@dataclass
class ReaderTrainConfig:
    steps: int = 4000
    batch: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    scene_share: float = 0.3
    view_share: float = 0.0
    views_per_traj: int = 24
    view_lateral_m: float = 0.6
    max_range_m: float = 12.0
    jitter: float = 0.15  # brightness / contrast jitter amplitude
    val_every: int = 500
    ckpt_every: int = 250
    val_pairs: int = 1024
    seed: int = 0
    val_scenes: int = 2

    def __post_init__(self):
        for n in ("steps", "batch", "val_every", "ckpt_every", "val_pairs", "val_scenes"):
            if getattr(self, n) < 1:
                raise ValueError(f"ReaderTrainConfig.{n} must be >= 1, got {getattr(self, n)}")
        if not (0.0 <= self.scene_share <= 1.0 and 0.0 <= self.view_share <= 1.0 and self.scene_share + self.view_share <= 1.0):
            raise ValueError(f"ReaderTrainConfig: scene_share and view_share must lie in [0, 1] and sum to at most 1, got {self.scene_share}, {self.view_share}")
        if self.views_per_traj < 0 or self.view_lateral_m < 0:
            raise ValueError(f"ReaderTrainConfig: views_per_traj and view_lateral_m must be >= 0, got {self.views_per_traj}, {self.view_lateral_m}")
        if self.lr <= 0 or self.max_range_m <= 0 or self.jitter < 0:
            raise ValueError(f"ReaderTrainConfig: need scene_share in [0, 1], lr > 0, max_range_m > 0, jitter >= 0; got "
                             f"{self.scene_share}, {self.lr}, {self.max_range_m}, {self.jitter}")  # fmt: skip


# --------------------------------------------------------------------------- frames in memory
@dataclass
class Routes:
    """Every frame of a set of trajectories, flat: frames[start[j] + t] is frame t of trajectory j."""

    ids: list[tuple[str, str]]  # (dataset, name) per trajectory
    scenes: np.ndarray  # (J,) scene index
    start: np.ndarray  # (J,) first row of each trajectory
    lengths: np.ndarray  # (J,)
    position: np.ndarray  # (R, 2) metres (the scene's world frame)
    yaw: np.ndarray  # (R,)
    spacing: np.ndarray  # (J,) metres per spacing unit
    frames: np.ndarray  # (R, S, S, 3) uint8
    # Rendered off-route views (render_views), V of them: frame view_frames[v] seen from view_pose[v]
    # (world x, y, yaw), made beside frame view_t[v] of trajectory view_traj[v].
    view_frames: np.ndarray | None = None  # (V, S, S, 3) uint8
    view_pose: np.ndarray | None = None  # (V, 3)
    view_traj: np.ndarray | None = None  # (V,)
    view_t: np.ndarray | None = None  # (V,)

    def relative_pose(self, rz: np.ndarray, rg: np.ndarray, spacing: np.ndarray) -> np.ndarray:
        """(B, 3) pose of rows rg in the robot frame of rows rz: x, y spacing units, yaw rad."""
        return to_local_rows(self.position[rg], self.yaw[rg], self.position[rz], self.yaw[rz], spacing)


def load_routes(data: str | GNMRoot, names: dict[str, list[str]], image_size: int, progress: bool = True) -> Routes:
    """Read every frame and pose of the trajectories `names` ({dataset: [names]})."""
    import cv2

    gnm = data if isinstance(data, GNMRoot) else GNMRoot(data)
    ids, scene_keys, lengths, pos, yaw, spacing, frames = [], [], [], [], [], [], []
    t0 = time.perf_counter()
    for ds in sorted(names):
        sp = gnm.spacing(ds)
        for name in names[ds]:
            tr = gnm.load_trajectory(ds, name)
            imgs = [read_frame(p) for p in tr.frames]
            if imgs and imgs[0].shape[:2] != (image_size, image_size):
                imgs = [cv2.resize(im, (image_size, image_size), interpolation=cv2.INTER_AREA) for im in imgs]
            ids.append((ds, name)), scene_keys.append(f"{ds}:{scene_key(gnm, ds, name)}"), lengths.append(len(tr))
            pos.append(tr.position), yaw.append(tr.yaw), spacing.append(sp), frames.append(np.stack(imgs))
    if not ids:
        raise ValueError(f"{gnm.root}: no trajectory to read for the goal reader")
    if progress:
        print(f"navwm-train-goal-reader: {sum(lengths)} frames of {len(ids)} trajectories read in {time.perf_counter() - t0:.0f} s", flush=True)
    lengths = np.asarray(lengths, np.int64)
    return Routes(ids=ids, scenes=np.unique(scene_keys, return_inverse=True)[1], start=np.concatenate([[0], np.cumsum(lengths)[:-1]]),
                  lengths=lengths, position=np.concatenate(pos), yaw=np.concatenate(yaw), spacing=np.asarray(spacing, np.float64),
                  frames=np.concatenate(frames))  # fmt: skip


def render_views(data: str | GNMRoot, routes: Routes, per_traj: int, rng: np.random.Generator, lateral_m: float = 0.6,
                 progress: bool = True) -> Routes:  # fmt: skip
    """`routes` with `per_traj` rendered off-route views of each trajectory (module docstring, "view";
    navwm.train.views.render_off_route)."""
    from navwm.train.views import render_off_route

    gnm = data if isinstance(data, GNMRoot) else GNMRoot(data)
    v = render_off_route([gnm.load_trajectory(*rid) for rid in routes.ids], per_traj, rng, routes.frames.shape[1], lateral_m,
                         "navwm-train-goal-reader" if progress else None)  # fmt: skip
    return replace(routes, view_frames=v.frames, view_pose=v.pose, view_traj=v.traj, view_t=v.t)


# --------------------------------------------------------------------------- pairs
@dataclass
class Pairs:
    rz: np.ndarray  # (B,) frame rows (of Routes.view_frames where `view`)
    rg: np.ndarray  # (B,) goal rows
    pose: np.ndarray  # (B, 3) goal pose in the frame's robot frame (spacing units, rad)
    steps: np.ndarray  # (B,) route steps, -1 for scene and view pairs
    view: np.ndarray | None = None  # (B,) bool: the frame is a rendered view (None given: none is)

    def __post_init__(self):
        if self.view is None:
            self.view = np.zeros(len(self.rz), bool)

    def __getitem__(self, sl) -> "Pairs":
        return Pairs(self.rz[sl], self.rg[sl], self.pose[sl], self.steps[sl], self.view[sl])


def sample_view_pairs(routes: Routes, n: int, rng: np.random.Generator, max_offset: int) -> Pairs:
    """n view pairs (module docstring): a rendered view v and the route frame t_v + o of its trajectory."""
    if routes.view_frames is None or not len(routes.view_frames):
        raise ValueError("sample_view_pairs: the routes have no rendered views (render_views)")
    v = rng.integers(len(routes.view_frames), size=n)
    j, t = routes.view_traj[v], routes.view_t[v]
    g = routes.start[j] + np.minimum(t + rng.integers(0, max_offset + 1, n), routes.lengths[j] - 1)  # (n,)
    pose = to_local_rows(routes.position[g], routes.yaw[g], routes.view_pose[v, :2], routes.view_pose[v, 2], routes.spacing[j])
    return Pairs(v.astype(np.int64), g.astype(np.int64), pose, np.full(n, -1, np.int64), np.ones(n, bool))


def _concat(a: Pairs, b: Pairs) -> Pairs:
    return Pairs(*(np.concatenate([x, y]) for x, y in ((a.rz, b.rz), (a.rg, b.rg), (a.pose, b.pose), (a.steps, b.steps), (a.view, b.view))))


def sample_pairs(routes: Routes, n: int, rng: np.random.Generator, max_offset: int, scene_share: float = 0.0,
                 max_range_m: float = 12.0, offsets: tuple[int, int] | None = None, view_share: float = 0.0) -> Pairs:  # fmt: skip
    """n pairs (module docstring); `offsets` (lo, hi) narrows the route offsets (evaluation bands)."""
    if view_share > 0:
        n_view = int(rng.binomial(n, view_share))
        rest = sample_pairs(routes, n - n_view, rng, max_offset, scene_share / max(1e-9, 1.0 - view_share), max_range_m, offsets)
        return _concat(rest, sample_view_pairs(routes, n_view, rng, max_offset))
    lengths = routes.lengths
    if lengths.max() < 2:
        raise ValueError("sample_pairs: every trajectory is shorter than 2 frames")
    lo, hi = offsets or (1, max_offset)
    hi = min(hi or max_offset, int(lengths.max()) - 1)
    if lo > hi:
        raise ValueError(f"sample_pairs: no trajectory offers offsets {lo}..{hi}")
    rz, rg, steps, sp = [], [], [], []
    n_scene = int(rng.binomial(n, scene_share)) if scene_share > 0 else 0
    for o in rng.integers(lo, hi + 1, n - n_scene):
        w = np.maximum(lengths - o, 0).astype(np.float64)
        j = int(rng.choice(len(lengths), p=w / w.sum()))
        t = int(rng.integers(0, lengths[j] - o))
        rz.append(routes.start[j] + t), rg.append(routes.start[j] + t + int(o)), steps.append(int(o)), sp.append(routes.spacing[j])
    p_len = lengths / lengths.sum()
    for _ in range(n_scene):
        for _tries in range(50):
            a = int(rng.choice(len(lengths), p=p_len))
            mates = np.flatnonzero(routes.scenes == routes.scenes[a])
            b = int(rng.choice(mates))
            ra = routes.start[a] + int(rng.integers(lengths[a]))
            cand = routes.start[b] + np.arange(lengths[b])
            d = np.hypot(*(routes.position[cand] - routes.position[ra]).T)
            ok = cand[(d <= max_range_m) & (d > 0.05)]
            if len(ok):
                break
        else:
            raise ValueError("sample_pairs: no same-scene goal within range after 50 draws")
        rz.append(ra), rg.append(int(rng.choice(ok))), steps.append(-1), sp.append(routes.spacing[a])
    rz, rg = np.asarray(rz, np.int64), np.asarray(rg, np.int64)
    return Pairs(rz, rg, routes.relative_pose(rz, rg, np.asarray(sp)), np.asarray(steps, np.int64))


def batch_tensors(routes: Routes, pairs: Pairs, rng: np.random.Generator | None = None, jitter: float = 0.0):
    """-> obs (B, 3, S, S), goal (B, 3, S, S) float in [0, 1], pose (B, 3), steps (B,); with `rng`,
    mirrored with chance 1/2 (y, yaw negated) and jittered."""
    src = np.empty((len(pairs.rz), *routes.frames.shape[1:]), np.uint8)
    src[~pairs.view] = routes.frames[pairs.rz[~pairs.view]]
    if pairs.view.any():
        src[pairs.view] = routes.view_frames[pairs.rz[pairs.view]]
    obs = torch.from_numpy(src).permute(0, 3, 1, 2).float() / 255.0
    goal = torch.from_numpy(routes.frames[pairs.rg]).permute(0, 3, 1, 2).float() / 255.0
    pose = torch.from_numpy(pairs.pose.copy())
    if rng is not None:
        flip = torch.from_numpy(rng.random(len(pose)) < 0.5)
        obs[flip], goal[flip] = obs[flip].flip(-1), goal[flip].flip(-1)
        pose[flip, 1:] = -pose[flip, 1:]
        if jitter > 0:
            for x in (obs, goal):
                gain = torch.from_numpy(rng.uniform(1 - jitter, 1 + jitter, (len(x), 1, 1, 1))).float()
                bias = torch.from_numpy(rng.uniform(-jitter / 2, jitter / 2, (len(x), 1, 1, 1))).float()
                mean = x.mean((1, 2, 3), keepdim=True)
                x.copy_(((x - mean) * gain + mean + bias).clamp(0.0, 1.0))
    return obs, goal, pose, torch.from_numpy(pairs.steps)


# --------------------------------------------------------------------------- metrics
def pose_errors(est: np.ndarray, true: np.ndarray, spacing: np.ndarray) -> dict[str, np.ndarray]:
    """est (B, >=3), true (B, 3) spacing units / rad -> per pair: position error (m), bearing error
    (deg), yaw error (deg), true range (m)."""
    e = (est[:, :2] - true[:, :2]) * spacing[:, None]
    b = np.arctan2(est[:, 1], est[:, 0]) - np.arctan2(true[:, 1], true[:, 0])
    y = est[:, 2] - true[:, 2]
    wrap = lambda a: np.abs(np.degrees(np.arctan2(np.sin(a), np.cos(a))))  # noqa: E731
    return {"pos_m": np.hypot(*e.T), "bearing_deg": wrap(b), "yaw_deg": wrap(y), "range_m": np.hypot(*true[:, :2].T) * spacing}


def summarize_errors(err: dict[str, np.ndarray]) -> dict[str, float]:
    far = err["range_m"] >= 1.0
    return {"pairs": int(len(err["pos_m"])), "pos_m": float(np.median(err["pos_m"])), "within_05": float(np.mean(err["pos_m"] <= 0.5)),
            "bearing_deg": float(np.median(err["bearing_deg"][far])) if far.any() else float("nan"),
            "yaw_deg": float(np.median(err["yaw_deg"])), "range_m": float(np.median(err["range_m"]))}  # fmt: skip


def eval_pairs(routes: Routes, count: int, max_offset: int, seed: int) -> dict[str, Pairs]:
    """Fixed-seed route pairs of each band in BANDS."""
    out = {}
    for i, (band, (lo, hi)) in enumerate(BANDS.items()):
        out[band] = sample_pairs(routes, count, np.random.default_rng((seed, 11, i)), max_offset, offsets=(lo, hi or max_offset))
    if routes.view_frames is not None and len(routes.view_frames):
        out["views"] = sample_view_pairs(routes, count, np.random.default_rng((seed, 11, len(BANDS))), max_offset)
    return out


@torch.no_grad()
def estimates(read, routes: Routes, pairs: Pairs, batch: int = 256) -> np.ndarray:
    """`read(obs, goal)` ((B, 3, S, S) float images in [0, 1] -> (B, >=3) x, y spacing units, yaw) over
    `pairs` in batches -> (P, >=3)."""
    outs = []
    for i in range(0, len(pairs.rz), batch):
        obs, goal, _, _ = batch_tensors(routes, pairs[i : i + batch])
        outs.append(np.asarray(read(obs, goal)))
    return np.concatenate(outs)


def evaluate_estimates(read, routes: Routes, pairs: dict[str, Pairs]) -> dict[str, dict]:
    """`summarize_errors` per band of `pairs` for the estimates of `read` (see `estimates`)."""
    res = {}
    for band, p in pairs.items():
        sp = routes.spacing[np.searchsorted(routes.start, p.rg, side="right") - 1]  # the goal's route sets the spacing
        res[band] = summarize_errors(pose_errors(estimates(read, routes, p), p.pose, sp))
    return res


def evaluate_reader(reader: GoalReader, routes: Routes, pairs: dict[str, Pairs]) -> dict[str, dict]:
    reader.eval()
    return evaluate_estimates(lambda obs, goal: reader.estimate(obs, goal).numpy(), routes, pairs)


def critic_reader(checkpoint: str):
    """The estimates of `checkpoint`'s critic pose head (its VAE encodes the frames), for `estimates`."""
    from navwm.inference import Predictor

    pr = Predictor.from_pretrained(checkpoint, precision="float32")
    return lambda obs, goal: pr.critic.goal_pose(pr.encode_images(obs), pr.encode_images(goal)).numpy()


# --------------------------------------------------------------------------- training
def _lr(step: int, cfg: ReaderTrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, p)))


def _save_last(out: Path, reader: GoalReader, opt, step: int, rng: np.random.Generator, best: float) -> None:
    def write(tmp: Path) -> None:
        reader.save_pretrained(tmp / "reader")
        torch.save({"optimizer": opt.state_dict(), "step": step, "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                    "best": best}, tmp / "state.pt")  # fmt: skip

    atomic_directory(out / "last", write)


def train(data: str, out: str | Path, cfg: ReaderTrainConfig, rcfg: GoalReaderConfig, precision: str = "float32",
          stop_after: int | None = None, init: str | None = None) -> Path | None:  # fmt: skip
    """Train on the carve of `data`'s training scenes (module docstring) -> out/final, or None when
    stopped by `stop_after` (rerun to resume)."""
    gnm = GNMRoot(data)
    carve = carve_validation(gnm, cfg.val_scenes, cfg.seed)
    train_routes = load_routes(gnm, carve.train, rcfg.image_size)
    val_routes = load_routes(gnm, carve.val, rcfg.image_size)
    if cfg.view_share > 0:
        train_routes = render_views(gnm, train_routes, cfg.views_per_traj, np.random.default_rng((cfg.seed, 21)), cfg.view_lateral_m)
        val_routes = render_views(gnm, val_routes, cfg.views_per_traj, np.random.default_rng((cfg.seed, 22)), cfg.view_lateral_m)
    return train_reader(train_routes, val_routes, out, cfg, rcfg, precision, stop_after, {"data": str(data), "split": carve.describe(), "init": init},
                        init=init)  # fmt: skip


def train_reader(train_routes: Routes, val_routes: Routes, out: str | Path, cfg: ReaderTrainConfig, rcfg: GoalReaderConfig,
                 precision: str = "float32", stop_after: int | None = None, record: dict | None = None, init: str | None = None) -> Path | None:  # fmt: skip
    """The training loop on routes in memory; `record` (data, split) goes into config.json and metrics.json;
    `init`: a goal-reader folder to start from (fine-tuning; its config replaces `rcfg`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    record = dict(record or {})
    vpairs = eval_pairs(val_routes, cfg.val_pairs, rcfg.max_offset, cfg.seed)
    torch.manual_seed(cfg.seed)
    if init is not None:
        reader = GoalReader.from_pretrained(init)
        rcfg = reader.config
    else:
        reader = GoalReader(rcfg)
    opt = torch.optim.AdamW(reader.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng((cfg.seed, 5))
    step, best = 0, float("inf")
    metrics_file = out / "metrics.csv"
    if (out / "last" / "state.pt").is_file():
        st = torch.load(out / "last" / "state.pt", weights_only=False)
        reader.load_state_dict(GoalReader.from_pretrained(out / "last" / "reader").state_dict())
        opt.load_state_dict(st["optimizer"])
        step, best = int(st["step"]), float(st["best"])
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        if metrics_file.is_file():  # cut the CSV back to the checkpoint
            rows = list(csv.DictReader(metrics_file.open()))
            with metrics_file.open("w", newline="") as f:
                w = csv.DictWriter(f, METRIC_COLUMNS)
                w.writeheader()
                w.writerows(r for r in rows if int(r["step"]) <= step)
        print(f"navwm-train-goal-reader: resumed at step {step}", flush=True)
    if not metrics_file.is_file():
        with metrics_file.open("w", newline="") as f:
            csv.DictWriter(f, METRIC_COLUMNS).writeheader()
    (out / "config.json").write_text(json.dumps({"train": asdict(cfg), "reader": json.loads(rcfg.to_json()), **record, "precision": precision}, indent=1))
    dtype = torch.bfloat16 if precision == "bfloat16" else None
    t0, seg = time.perf_counter(), 0
    acc: dict[str, list[float]] = {}
    while step < cfg.steps:
        reader.train()
        pairs = sample_pairs(train_routes, cfg.batch, rng, rcfg.max_offset, cfg.scene_share, cfg.max_range_m, view_share=cfg.view_share)
        obs, goal, pose, steps = batch_tensors(train_routes, pairs, rng, cfg.jitter)
        for g in opt.param_groups:
            g["lr"] = _lr(step, cfg)
        with torch.autocast("cpu", dtype=dtype, enabled=dtype is not None):
            raw = reader(obs, goal)
        loss, parts = reader_loss(raw.float(), pose, rcfg.pose_scale, steps)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(reader.parameters(), 1.0)
        opt.step()
        step, seg = step + 1, seg + 1
        for k, v in {"loss": float(loss.detach()), **parts}.items():
            acc.setdefault(k, []).append(v)
        row = None
        if step % cfg.val_every == 0 or step == cfg.steps:
            ev = evaluate_reader(reader, val_routes, vpairs)
            e = ev["episodes_20_60"]
            # With rendered views, the views' bearing counts as much as the route band's (what the closed loop sees).
            score = e["bearing_deg"] + (ev["views"]["bearing_deg"] if "views" in ev else 0.0)
            row = {"val_pos_m": e["pos_m"], "val_bearing_deg": e["bearing_deg"], "val_within_05": e["within_05"], "val_yaw_deg": e["yaw_deg"]}
            print(f"navwm-train-goal-reader: step {step} loss {np.mean(acc['loss']):.4f} val (20-60 steps) pos {e['pos_m']:.2f} m, "
                  f"bearing {e['bearing_deg']:.1f} deg, within 0.5 m {e['within_05']:.2f}; all offsets {ev['all']['pos_m']:.2f} m, "
                  f"{ev['all']['bearing_deg']:.1f} deg" + (f"; off-route views {ev['views']['pos_m']:.2f} m, {ev['views']['bearing_deg']:.1f} deg"
                  if "views" in ev else "") + f" ({(time.perf_counter() - t0) / seg:.2f} s/step)", flush=True)  # fmt: skip
            if score < best:
                best = score
                reader.save_pretrained(out / "best", metrics={"step": step, "validation": ev})
        if row is not None or step % 50 == 0:
            with metrics_file.open("a", newline="") as f:
                csv.DictWriter(f, METRIC_COLUMNS).writerow({"step": step, "lr": _lr(step - 1, cfg), "seconds": time.perf_counter() - t0,
                                                            **{k: float(np.mean(v)) for k, v in acc.items()}, **(row or {})})  # fmt: skip
            acc = {}
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            _save_last(out, reader, opt, step, rng, best)
        if stop_after is not None and seg >= stop_after and step < cfg.steps:
            _save_last(out, reader, opt, step, rng, best)
            return None
    best_reader = GoalReader.from_pretrained(out / "best")
    m = json.loads((out / "best" / "metrics.json").read_text())
    m.update({"chosen_by": "validation bearing error, goals 20-60 steps ahead" + (" + off-route views" if cfg.view_share > 0 else ""), "steps": cfg.steps, **record, "precision": precision,
              "train_frames": int(len(train_routes.frames))})  # fmt: skip
    return best_reader.save_pretrained(out / "final", metrics=m)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="GNM root (its splits and scene meta); needed but for --export")
    p.add_argument("--out", help="run folder (resumable; the reader is written to OUT/final)")
    p.add_argument("--evaluate", metavar="READER", help="only evaluate this goal-reader folder on --split")
    p.add_argument("--split", default="val", choices=("val", "test"), help="with --evaluate: the carved validation split or the seen test split")
    p.add_argument("--compare-critic", metavar="CKPT", default=None, help="with --evaluate: also score CKPT's critic pose head on the same pairs")
    p.add_argument("--steps", type=int, default=ReaderTrainConfig.steps)
    p.add_argument("--batch", type=int, default=ReaderTrainConfig.batch)
    p.add_argument("--lr", type=float, default=ReaderTrainConfig.lr)
    p.add_argument("--scene-share", type=float, default=ReaderTrainConfig.scene_share)
    p.add_argument("--view-share", type=float, default=ReaderTrainConfig.view_share, help="share of pairs whose frame is a rendered off-route view")
    p.add_argument("--views-per-traj", type=int, default=ReaderTrainConfig.views_per_traj)
    p.add_argument("--init", default=None, help="a goal-reader folder to start from (fine-tuning)")
    p.add_argument("--val-every", type=int, default=ReaderTrainConfig.val_every)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stop-after", type=int, default=None, help="stop with a checkpoint after this many steps (resume later)")
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"), help="default: bfloat16 where the CPU has bfloat16 units")
    p.add_argument("--threads", type=int, default=1, help="torch threads (one per process on a shared CPU)")
    p.add_argument("--export", nargs=2, metavar=("READER", "DEST"), help="only copy READER to DEST with float16 weights (the shipped copy)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    try:
        return _run(p, a)
    except (GoalReaderError, ValueError, OSError) as e:  # a bad folder, data root or setting: one line, naming it
        p.exit(2, f"navwm-train-goal-reader: error: {e}\n")


def _run(p: argparse.ArgumentParser, a) -> None:
    if a.export:
        src = Path(a.export[0])
        metrics = json.loads((src / "metrics.json").read_text()) if (src / "metrics.json").is_file() else {}
        print(GoalReader.from_pretrained(src).save_pretrained(a.export[1], metrics={**metrics, "exported_from": str(src), "weights": "float16"},
                                                               dtype=torch.float16))  # fmt: skip
        return None
    if not a.data:
        p.error("--data is required (but for --export)")
    if a.evaluate:
        return _evaluate_main(a)
    if not a.out:
        p.error("--out is required to train")
    from navwm.inference import default_precision

    cfg = ReaderTrainConfig(steps=a.steps, batch=a.batch, lr=a.lr, scene_share=a.scene_share, view_share=a.view_share, views_per_traj=a.views_per_traj,
                            val_every=a.val_every, seed=a.seed)  # fmt: skip
    final = train(a.data, a.out, cfg, GoalReaderConfig(), precision=a.precision or default_precision(), stop_after=a.stop_after, init=a.init)
    print(f"navwm-train-goal-reader: {final or f'stopped after {a.stop_after} steps; rerun to resume'}")


def _evaluate_main(a) -> None:
    from navwm.eval.offline import group_datasets

    reader = GoalReader.from_pretrained(a.evaluate)
    gnm = GNMRoot(a.data)
    if a.split == "val":
        groups = {"all": carve_validation(gnm, ReaderTrainConfig.val_scenes, a.seed).val}
    else:
        groups = {g: {ds: gnm.traj_names(ds, "test") for ds in group_datasets(a.data, g)} for g in ("seen", "unseen")}
    critic = critic_reader(a.compare_critic) if a.compare_critic else None
    res = {}
    for g, nm in groups.items():
        routes = load_routes(gnm, nm, reader.config.image_size, progress=False)
        routes = render_views(gnm, routes, ReaderTrainConfig.views_per_traj, np.random.default_rng((a.seed, 23)), progress=False)
        pairs = eval_pairs(routes, 1024, reader.config.max_offset, a.seed)
        res[g] = {"reader": evaluate_reader(reader, routes, pairs)}
        if critic is not None:
            res[g]["critic"] = evaluate_estimates(critic, routes, pairs)
        for who, bands in res[g].items():
            for band, s in bands.items():
                print(f"{a.split} {g:6s} {who:7s} {band:15s} pos {s['pos_m']:.2f} m  within 0.5 m {s['within_05']:.2f}  "
                      f"bearing {s['bearing_deg']:.1f} deg  yaw {s['yaw_deg']:.1f} deg  (range {s['range_m']:.1f} m, {s['pairs']} pairs)")  # fmt: skip
    print(json.dumps(res))


if __name__ == "__main__":
    main()
