"""`navwm-train-critic`: train the goal-progress critic (navwm.model.critic) on the latent cache.

    navwm-train-critic --data data/benchmark --cache cache/latents --out runs/critic --steps 3000
    navwm-train-critic --data data/benchmark --cache cache/latents --evaluate runs/critic/final --split test

Data: the TRAIN split minus a validation split of whole training scenes (navwm.data.validation);
the test split is only ever read by `--evaluate ... --split test`. Pairs (`sample_pairs`), half of
each batch same-route and half "far":

    same route   offset o ~ U{0..max_offset} first (so every offset is equally represented, long
                 ones included), then a trajectory longer than o (chance proportional to the number
                 of frames t it offers) and t ~ U{0..T-1-o}: frame t, goal t + o, label o steps.
                 Trajectories shorter than max_offset + 1 frames only offer the offsets they have.
    far          with chance 1 - reverse_share a frame and a goal from trajectories of two different
                 scenes; else the same trajectory with the goal `reverse_min`..max_offset steps BEHIND
                 the frame (the route has passed it): both labelled far.
    imagined     with --imagine CKPT, a share `imagined_share` of every batch takes its frame from
                 the world model's imagination instead (`imagine_bank`): the checkpoint encodes a
                 training sample (context, frame t, a goal N..20 ahead) from the cache and imagines
                 frames t+1..t+N at the recorded poses; an imagined frame t+n is paired like a real
                 one (goal o steps after t+n, or far). The planner reads IMAGINED frames, whose
                 latents the VAE never made: on imagined frames of the validation scenes 1-3 steps
                 apart, the critic trained on real latents alone ordered 63 % of the pairs right,
                 the one trained with imagined pairs 72 % (the shipped checkpoints/navwm/critic).

    pose         with --pose-head (CriticConfig.pose_head), `pose_batch` more same-route pairs per
                 step, offsets U{1..pose_max_offset} (`sample_pose_pairs`), labelled with the goal
                 frame's pose in the frame's robot frame (`LatentRoutes.relative_pose`, spacing units);
                 mirrored pairs get y and yaw negated. Early stopping then reads the pose error.
    views        with --views N, N off-route views of every trajectory (navwm.train.views: a pose
                 beside route frame t, any heading half of the time), rendered once from the scene and
                 encoded by the cache's own VAE (--views-vae, checked against the cache manifest's
                 sha256); a share `view_share` of the pose batch then pairs such a view with route
                 frame t + U{0..pose_max_offset} of its trajectory, labelled with that frame's pose
                 seen from the view. Route pairs alone only ever show goals ahead, and along the
                 rollouts the pose head read a goal 15-45 degrees off the heading 22 degrees wrong
                 (it answers "ahead"; docs/history.md, thirteenth stop). Early stopping then reads
                 the mean of the route and the view pairs' pose errors (both of the validation carve).

Training: AdamW, linear warm-up then cosine, batch 256, Gaussian noise (std `noise`) on the frame
latent so imagined (blurrier) latents are not off-distribution, and each pair mirrored left-right
(frame and goal latents together) with chance 1/2: the critic overfits the 227 training routes
otherwise (validation MAE rose from 19 to 26 steps between steps 500 and 2300 of a first run while
the training loss kept falling). Every `val_every` steps the validation split is scored; the
weights with the best validation ranking accuracy so far are kept in `out/best/`, and `out/final/`
is that critic (early stopping on the carved training scenes, never on test; metrics.json names
the step). Resumable: `out/last/` holds the weights, optimizer, step and torch RNG, written to a temporary
folder and renamed; the metrics CSV is cut back to the checkpoint on resume. One torch thread by
default (`--threads`).

Metrics (`evaluate_critic`, on pairs drawn from the split with a fixed seed):
    mae_steps        mean |distance(z, g) - o| over same-route pairs, steps (also per offset bucket)
    route_mae_steps  the same for route_distance (the same-route head alone); constant_mae_steps: a
                     constant guess (the median offset) for scale
    far_accuracy     share of pairs whose p_far > 0.5 agrees with the label (same-route and far pairs)
    rank_accuracy    over triples (t1 < t2 <= g on one route, g - t1 <= max_offset): share with
                     distance(t2, g) < distance(t1, g), i.e. the closer frame is judged closer;
                     route_rank_accuracy_gap4: route_distance with t2 = t1 + U{1..4} (one decision's span)
    pose             with a pose head (`evaluate_pose`): R^2 of x / y / yaw, the mean position error
                     beside the mean-position guess's, and the bearing error to goals >= 2 units away
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from navwm.data.validation import carve_validation, scene_key
from navwm.io import atomic_directory
from navwm.geometry import to_local, to_local_rows
from navwm.model.critic import CriticConfig, GoalDistanceCritic, critic_loss, pose_loss

MANIFEST = "manifest.json"  # of the latent cache (navwm.train.latents.MANIFEST; not imported: that pulls the data stack)
METRIC_COLUMNS = ("step", "lr", "loss", "dist", "far", "pose", "val_mae_steps", "val_far_accuracy", "val_rank_accuracy", "val_imagined_rank",
                  "val_pose_xy_error")  # fmt: skip
OFFSET_BUCKETS = ((0, 4), (5, 20), (21, 40), (41, 60), (61, 10**9))


@dataclass
class CriticTrainConfig:
    steps: int = 3000
    batch: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    noise: float = 0.1  # std of the Gaussian noise on frame latents (scaled latents have std ~1)
    mirror: bool = True  # mirror frame and goal latents left-right together with chance 1/2
    reverse_share: float = 0.25  # of the far pairs: goal behind on the same route
    reverse_min: int = 8  # steps behind, at least (a goal one step behind looks like the frame itself)
    val_every: int = 500
    ckpt_every: int = 250
    seed: int = 0
    val_scenes: int = 2  # per dataset, carved from the training scenes
    stop_after: int | None = None  # stop (with a checkpoint, without the final export) once this many steps are done
    imagined_share: float = 0.5  # of each batch, pairs whose frame is imagined (only with an ImaginedBank)
    pose_batch: int = 128  # near same-route pairs per step for the pose head (only with CriticConfig.pose_head)
    view_share: float = 0.5  # of the pose batch, off-route view pairs (only with views)
    approach_share: float = 0.0  # of the pose batch, approach view pairs (only with approach views; taken before view_share's)
    bearing_weight: float = 0.0  # the pose loss's bearing term (navwm.model.critic.pose_loss); 0: off

    def __post_init__(self):
        for n in ("steps", "batch", "val_every", "ckpt_every", "reverse_min", "val_scenes", "pose_batch"):
            if getattr(self, n) < 1:
                raise ValueError(f"CriticTrainConfig.{n} must be >= 1, got {getattr(self, n)}")
        if not (math.isfinite(self.bearing_weight) and self.bearing_weight >= 0):
            raise ValueError(f"CriticTrainConfig.bearing_weight must be a finite number >= 0, got {self.bearing_weight}")
        if not 0.0 <= self.view_share <= 1.0:
            raise ValueError(f"CriticTrainConfig.view_share must lie in [0, 1], got {self.view_share}")
        if not 0.0 <= self.approach_share <= 1.0 or self.view_share + self.approach_share > 1.0:
            raise ValueError(f"CriticTrainConfig: need approach_share in [0, 1] and view_share + approach_share <= 1, "
                             f"got {self.approach_share} + {self.view_share}")  # fmt: skip
        if not 0.0 <= self.reverse_share <= 1.0 or self.noise < 0 or self.lr <= 0:
            raise ValueError(f"CriticTrainConfig: need reverse_share in [0, 1], noise >= 0, lr > 0; got {self.reverse_share}, {self.noise}, {self.lr}")


# --------------------------------------------------------------------------- pairs
@dataclass
class Pairs:
    """Index arrays (B,) of one batch: frame (traj_z, t_z), goal (traj_g, t_g), offset label, far flag."""

    traj_z: np.ndarray
    t_z: np.ndarray
    traj_g: np.ndarray
    t_g: np.ndarray
    offset: np.ndarray  # steps t_g - t_z for same-route pairs; -1 for far pairs
    far: np.ndarray  # bool


def sample_pairs(lengths: np.ndarray, scenes: list[str], n: int, rng: np.random.Generator, max_offset: int,
                 reverse_share: float = 0.25, reverse_min: int = 8) -> Pairs:  # fmt: skip
    """n pairs over trajectories of `lengths` (J,) frames and scene keys `scenes` (J,); see the module docstring."""
    lengths = np.asarray(lengths, np.int64)
    if len(lengths) == 0 or lengths.max() < 1:
        raise ValueError("sample_pairs: no trajectory to draw from")
    if len(scenes) != len(lengths):
        raise ValueError(f"sample_pairs: {len(scenes)} scene keys for {len(lengths)} trajectories")
    scene_id = np.unique(np.asarray(scenes), return_inverse=True)[1]
    n_pos = n - n // 2
    tz, ttz, tg, ttg, off, far = [], [], [], [], [], []
    # Same route: the offset first, uniform over those some trajectory has.
    longest = int(lengths.max()) - 1
    o = rng.integers(0, min(max_offset, longest) + 1, n_pos)
    for oi in o:
        w = np.maximum(lengths - oi, 0).astype(np.float64)
        j = int(rng.choice(len(lengths), p=w / w.sum()))
        t = int(rng.integers(0, lengths[j] - oi))
        tz.append(j), ttz.append(t), tg.append(j), ttg.append(t + int(oi)), off.append(int(oi)), far.append(False)
    # Far: another scene, or the goal behind on the same route.
    p_len = lengths / lengths.sum()
    can_reverse = lengths > reverse_min
    several_scenes = scene_id.max() > 0
    for _ in range(n // 2):
        reverse = (not several_scenes or rng.random() < reverse_share) and can_reverse.any()
        if reverse:
            w = np.where(can_reverse, lengths - reverse_min, 0).astype(np.float64)
            j = int(rng.choice(len(lengths), p=w / w.sum()))
            back = int(rng.integers(reverse_min, min(max_offset, lengths[j] - 1) + 1))
            t = int(rng.integers(back, lengths[j]))
            tz.append(j), ttz.append(t), tg.append(j), ttg.append(t - back)
        else:
            if not several_scenes:
                raise ValueError("sample_pairs: far pairs need two scenes or a trajectory longer than reverse_min")
            a = int(rng.choice(len(lengths), p=p_len))
            others = scene_id != scene_id[a]
            q = np.where(others, lengths, 0).astype(np.float64)
            b = int(rng.choice(len(lengths), p=q / q.sum()))
            tz.append(a), ttz.append(int(rng.integers(lengths[a]))), tg.append(b), ttg.append(int(rng.integers(lengths[b])))
        off.append(-1), far.append(True)
    arr = lambda x, dt=np.int64: np.asarray(x, dt)  # noqa: E731
    return Pairs(arr(tz), arr(ttz), arr(tg), arr(ttg), arr(off), arr(far, bool))


@dataclass
class ImaginedBank:
    """Imagined latents of route frames: frame `frame[e]` of trajectory `traj[e]` (LatentRoutes order)."""

    traj: np.ndarray  # (E,)
    frame: np.ndarray  # (E,)
    latents: np.ndarray  # (E, C, h, h) float16


@torch.no_grad()
def imagine_bank(model, data, cache, names: dict[str, list[str]], routes: "LatentRoutes", anchors: int, seed: int = 0,
                 batch: int = 32) -> ImaginedBank:  # fmt: skip
    """Imagine frames t+1..t+N of `anchors` training samples (drawn with `seed`) of the trajectories
    `names` with the NavWM `model` (teacher-forced on the recorded poses, its default Euler steps)."""
    from navwm.train.latents import LatentNavDataset

    datasets = sorted(names)
    src = LatentNavDataset(data, cache, "train", model.config, seed=seed, datasets=datasets, goal_mask_prob=0.0)
    keep = {(d, n) for d in datasets for n in names[d]}
    row = {rid: i for i, rid in enumerate(routes.ids)}
    pool = np.array([i for i in range(len(src)) if src.samples.entry(i)[:2] in keep], np.int64)
    if len(pool) == 0:
        raise ValueError("imagine_bank: no training sample on the selected trajectories")
    rng = np.random.default_rng((seed, 7))
    pick = np.sort(rng.choice(pool, min(anchors, len(pool)), replace=False))
    n = model.config.frames.horizon
    tj, fr, lat = [], [], []
    gen = torch.Generator().manual_seed(seed)
    model.eval()
    for i in tqdm(range(0, len(pick), batch), desc="imagining", dynamic_ncols=True):
        idx = pick[i : i + batch]
        b = src.batch(idx, 0)
        enc = model.encode(b["context"], b["obs"], b["goal"], b["goal_mask"], obs_image=b["obs_image"])
        z = model.imagine(enc, b["waypoints"][:, None], b["spacing"], generator=gen)[:, 0]  # (B, N, C, h, h)
        for k, j in enumerate(idx):
            d, name, t = src.samples.entry(int(j))
            r = row[f"{d}/{name}"]
            tj += [r] * n
            fr += list(range(t + 1, t + 1 + n))
            lat.append(z[k].numpy().astype(np.float16))
    return ImaginedBank(np.asarray(tj, np.int64), np.asarray(fr, np.int64), np.concatenate(lat))


def sample_bank_pairs(bank: ImaginedBank, lengths: np.ndarray, scenes: list[str], n: int, rng: np.random.Generator, max_offset: int,
                      reverse_share: float = 0.25, reverse_min: int = 8) -> tuple[Pairs, np.ndarray]:  # fmt: skip
    """n pairs whose frame is an imagined latent (the bank rows (B,) are returned beside): half same
    route (goal o ~ U{0..min(max_offset, T-1-f)} steps after the imagined frame f), half far (another
    scene's frame, or a goal reverse_min.. steps behind)."""
    scene_id = np.unique(np.asarray(scenes), return_inverse=True)[1]
    e = rng.integers(0, len(bank.traj), n)
    tj, f = bank.traj[e], bank.frame[e]
    gj, gt, off = tj.copy(), np.zeros(n, np.int64), np.full(n, -1, np.int64)
    far = np.zeros(n, bool)
    far[n - n // 2 :] = True
    for i in range(n):
        j, fi = int(tj[i]), int(f[i])
        if not far[i]:
            o = int(rng.integers(0, min(max_offset, lengths[j] - 1 - fi) + 1))
            gt[i], off[i] = fi + o, o
        elif fi >= reverse_min and (rng.random() < reverse_share or scene_id.max() == 0):
            gt[i] = fi - int(rng.integers(reverse_min, min(max_offset, fi) + 1))
        else:
            q = np.where(scene_id != scene_id[j], lengths, 0).astype(np.float64)
            if q.sum() == 0:
                raise ValueError("sample_bank_pairs: far pairs need two scenes or frames past reverse_min")
            gj[i] = int(rng.choice(len(lengths), p=q / q.sum()))
            gt[i] = int(rng.integers(lengths[gj[i]]))
    return Pairs(tj, f, gj, gt, off, far), e


class LatentRoutes:
    """The cached latents (J trajectories of (T, C, h, h) float16) of some trajectories, with their scenes."""

    def __init__(self, data, cache, names: dict[str, list[str]]):
        from navwm.data.gnm import GNMRoot

        gnm = data if isinstance(data, GNMRoot) else GNMRoot(data)
        cache = Path(cache)
        if not (cache / MANIFEST).is_file():
            raise FileNotFoundError(f"{cache}: no latent cache here (run navwm-cache-latents first)")
        from navwm.data.gnm import read_traj_data

        self.latents, self.scenes, self.ids, self.poses = [], [], [], []
        for ds in sorted(names):
            spacing = gnm.spacing(ds)
            for name in names[ds]:
                f = cache / ds / f"{name}.npz"
                if not f.is_file():
                    raise FileNotFoundError(f"{f}: trajectory missing from the latent cache (rerun navwm-cache-latents)")
                with np.load(f, allow_pickle=False) as z:
                    self.latents.append(z["latents"])
                td = read_traj_data(gnm.traj_dir(ds, name))
                if len(td) != len(self.latents[-1]):
                    raise ValueError(f"{f}: {len(self.latents[-1])} latents for {len(td)} poses in {ds}/{name} (rerun navwm-cache-latents)")
                self.poses.append((np.asarray(td.position, np.float64) / spacing, np.asarray(td.yaw, np.float64).reshape(-1)))
                self.scenes.append(scene_key(gnm, ds, name))
                self.ids.append(f"{ds}/{name}")
        if not self.latents:
            raise ValueError(f"{cache}: no trajectory selected")
        self.lengths = np.array([len(a) for a in self.latents])
        self.gnm, self.cache = gnm, cache

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return tuple(self.latents[0].shape[1:])

    def gather(self, traj: np.ndarray, t: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.stack([self.latents[j][i] for j, i in zip(traj, t)]).astype(np.float32))  # (B, C, h, h)

    def relative_pose(self, traj: np.ndarray, t: np.ndarray, g: np.ndarray) -> torch.Tensor:
        """(B, 3) frame g's pose in the robot frame of frame t of the same trajectories: x, y spacing units, yaw rad."""
        out = np.empty((len(traj), 3))
        for r, (j, a, b) in enumerate(zip(traj, t, g)):
            pos, yaw = self.poses[j]
            xy, dyaw = to_local(pos[b : b + 1], yaw[b : b + 1], pos[a], float(yaw[a]))
            out[r] = xy[0, 0], xy[0, 1], dyaw[0]
        return torch.from_numpy(out.astype(np.float32))


@dataclass
class LatentViews:
    """Off-route views (navwm.train.views) of the trajectories of one LatentRoutes, as latents: view v
    is latents[v], seen from pose[v] (x, y spacing units of its trajectory, yaw rad), made beside
    frame t[v] of trajectory traj[v]."""

    latents: np.ndarray  # (V, C, h, h) float16, scaled like the cache
    pose: np.ndarray  # (V, 3)
    traj: np.ndarray  # (V,) int64
    t: np.ndarray  # (V,) int64

    def __len__(self) -> int:
        return len(self.t)


def encode_views(routes: LatentRoutes, vae_dir, per_traj: int, rng: np.random.Generator, lateral_m: float = 0.6,
                 batch: int = 256, kind: str = "off_route") -> LatentViews:  # fmt: skip
    """Render `per_traj` off-route views (kind "off_route", navwm.train.views.render_off_route) or
    approach views ("approach", render_approach: pair them with offset 0) of every trajectory of
    `routes` and encode them with the VAE in `vae_dir`, which must be the one that made the latent
    cache (its sha256 against the manifest's): the critic reads view latents beside cached ones."""
    from navwm.train.views import render_approach, render_off_route

    if kind not in ("off_route", "approach"):
        raise ValueError(f"encode_views: kind must be 'off_route' or 'approach', got {kind!r}")
    vae, size = _cache_vae(routes, vae_dir)
    trajs = [routes.gnm.load_trajectory(*rid.split("/", 1)) for rid in routes.ids]
    if kind == "approach":
        v = render_approach(trajs, per_traj, rng, size, progress="navwm-train-critic")
    else:
        v = render_off_route(trajs, per_traj, rng, size, lateral_m, "navwm-train-critic")
    return _encode(routes, vae, v, batch)


def encode_loop_states(routes: LatentRoutes, vae_dir, files: list, batch: int = 256) -> LatentViews:
    """The closed-loop states recorded by `bench/goal_oracle.py --record-states` (npz files: dataset,
    traj, goal frame, world pose per decision) of the trajectories of `routes`, rendered from their
    poses and encoded with the cache's VAE (checked as in `encode_views`): views paired with their
    episode's goal frame (offset 0, like approach views). A state of a trajectory outside `routes` (e.g.
    of the validation carve) is refused by name: training on validation states would choose on them."""
    from navwm.train.views import render_at

    index = {rid: i for i, rid in enumerate(routes.ids)}
    traj, goal, pose = [], [], []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            for ds, name, g, p in zip(z["dataset"], z["traj"], z["goal"], z["pose"]):
                rid = f"{ds}/{name}"
                if rid not in index:
                    raise ValueError(f"{f}: a state of trajectory {rid}, which is not among the training routes (a validation or test "
                                     f"trajectory?); record states on navwm-episodes --carve-train episodes")  # fmt: skip
                traj.append(index[rid]), goal.append(int(g)), pose.append(p)
    if not traj:
        raise ValueError(f"{', '.join(map(str, files))}: no recorded states")
    vae, size = _cache_vae(routes, vae_dir)
    used = set(traj)
    trajs = [routes.gnm.load_trajectory(*rid.split("/", 1)) if j in used else None for j, rid in enumerate(routes.ids)]
    return _encode(routes, vae, render_at(trajs, np.array(traj), np.array(goal), np.array(pose), size, "navwm-train-critic"), batch)


def _cache_vae(routes: LatentRoutes, vae_dir):
    """(the VAE in `vae_dir`, the cache's image size), refused unless it is the VAE that made the cache."""
    from navwm.train.latents import file_digest
    from navwm.train.vae import check_calibrated, load_vae

    vae_dir = Path(vae_dir)
    manifest = json.loads((routes.cache / MANIFEST).read_text())
    weights = vae_dir / "model.safetensors"
    if not weights.is_file():
        raise FileNotFoundError(f"--views-vae {vae_dir}: no model.safetensors here (a VAE folder, e.g. navwm-train-vae's final/)")
    if file_digest(weights) != manifest.get("vae_sha256"):
        raise ValueError(f"--views-vae {vae_dir}: not the VAE that made the latent cache {routes.cache} (sha256 differs from its "
                         f"{MANIFEST}); views must be encoded like the cached frames")  # fmt: skip
    check_calibrated(vae_dir)
    return load_vae(vae_dir), int(manifest["image_size"])


def _encode(routes: LatentRoutes, vae, v, batch: int) -> LatentViews:
    """Rendered views (navwm.train.views.OffRouteViews) -> their latents, poses in spacing units."""
    x = torch.from_numpy(v.frames).permute(0, 3, 1, 2).float() / 255.0
    with torch.no_grad():
        lat = torch.cat([vae.encode_scaled(x[i : i + batch]) for i in range(0, len(x), batch)]).numpy().astype(np.float16)
    spacing = np.array([float(routes.gnm.spacing(rid.split("/", 1)[0])) for rid in routes.ids])[v.traj]
    pose = np.concatenate([v.pose[:, :2] / spacing[:, None], v.pose[:, 2:]], 1)
    return LatentViews(lat, pose.astype(np.float64), v.traj, v.t)


def sample_view_pose_pairs(views: LatentViews, lengths: np.ndarray, n: int, rng: np.random.Generator,
                           max_offset: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """n (view, traj, g) index triples (B,): view v and route frame g = t_v + U{0..max_offset} of its
    trajectory (clipped to the route's end)."""
    if not len(views):
        raise ValueError("sample_view_pose_pairs: no views")
    v = rng.integers(len(views), size=n)
    j = views.traj[v]
    g = np.minimum(views.t[v] + rng.integers(0, max_offset + 1, n), np.asarray(lengths)[j] - 1)
    return v.astype(np.int64), j.astype(np.int64), g.astype(np.int64)


def view_relative_pose(routes: LatentRoutes, views: LatentViews, v: np.ndarray, g: np.ndarray) -> torch.Tensor:
    """(B, 3) route frame g of view v's trajectory, in the robot frame of the view's pose (spacing units, rad)."""
    j = views.traj[v]
    xy = np.stack([routes.poses[a][0][b] for a, b in zip(j, g)]).reshape(-1, 2)
    yaw = np.array([routes.poses[a][1][b] for a, b in zip(j, g)], np.float64)
    return torch.from_numpy(to_local_rows(xy, yaw, views.pose[v, :2], views.pose[v, 2]))


def sample_pose_pairs(lengths: np.ndarray, n: int, rng: np.random.Generator, max_offset: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n same-route (traj, t, g) index triples (B,) with g - t ~ U{1..max_offset} (where a trajectory
    has it; drawn like `sample_pairs`' same-route pairs): the pose head's training pairs."""
    lengths = np.asarray(lengths, np.int64)
    if len(lengths) == 0 or lengths.max() < 2:
        raise ValueError("sample_pose_pairs: no trajectory with two frames")
    o = rng.integers(1, min(max_offset, int(lengths.max()) - 1) + 1, n)
    traj, t = np.empty(n, np.int64), np.empty(n, np.int64)
    for i, oi in enumerate(o):
        w = np.maximum(lengths - oi, 0).astype(np.float64)
        traj[i] = rng.choice(len(lengths), p=w / w.sum())
        t[i] = rng.integers(0, lengths[traj[i]] - oi)
    return traj, t, t + o


# --------------------------------------------------------------------------- metrics
@torch.no_grad()
def evaluate_critic(critic: GoalDistanceCritic, routes: LatentRoutes, pairs: int = 4096, triples: int = 2048, seed: int = 1234,
                    batch: int = 512) -> dict:  # fmt: skip
    """Validation / test metrics on pairs drawn from `routes` with a fixed seed (module docstring)."""
    critic.eval()
    mo = critic.config.max_offset
    rng = np.random.default_rng(seed)
    p = sample_pairs(routes.lengths, routes.scenes, pairs, rng, mo)

    def dist(tj, tz, gj, gz, route=False):
        fn = critic.route_distance if route else critic.distance
        out = []
        for i in range(0, len(tj), batch):
            s = slice(i, i + batch)
            out.append(fn(routes.gather(tj[s], tz[s]), routes.gather(gj[s], gz[s])))
        return torch.cat(out).numpy()

    def far_prob(tj, tz, gj, gz):
        return np.concatenate([torch.sigmoid(critic(routes.gather(tj[i : i + batch], tz[i : i + batch]),
                                                    routes.gather(gj[i : i + batch], gz[i : i + batch]))["far_logit"]).numpy()
                               for i in range(0, len(tj), batch)])  # fmt: skip

    d = dist(p.traj_z, p.t_z, p.traj_g, p.t_g)
    pf = far_prob(p.traj_z, p.t_z, p.traj_g, p.t_g)
    pos = ~p.far
    err = np.abs(d[pos] - p.offset[pos])
    near = dist(p.traj_z[pos], p.t_z[pos], p.traj_g[pos], p.t_g[pos], route=True)
    res = {"pairs": int(pairs), "mae_steps": float(err.mean()), "route_mae_steps": float(np.abs(near - p.offset[pos]).mean()),
           "constant_mae_steps": float(np.abs(p.offset[pos] - np.median(p.offset[pos])).mean()),
           "far_accuracy": float(((pf > 0.5) == p.far).mean()),
           "mae_by_offset": {f"{lo}-{hi if hi < 10**9 else 'max'}": float(err[(p.offset[pos] >= lo) & (p.offset[pos] <= hi)].mean())
                             for lo, hi in OFFSET_BUCKETS if ((p.offset[pos] >= lo) & (p.offset[pos] <= hi)).any()},
           "max_offset": mo}  # fmt: skip
    # Ranking: two frames on one route before the same goal; the closer one must be judged closer.
    ok = routes.lengths >= 3
    if ok.any():
        w = np.where(ok, routes.lengths, 0).astype(np.float64)
        j = rng.choice(len(routes.lengths), triples, p=w / w.sum())
        g = np.array([rng.integers(2, routes.lengths[k]) for k in j])
        t1 = np.array([rng.integers(max(0, gg - mo), gg - 1) for gg in g])
        t2 = np.array([rng.integers(a + 1, gg + 1) for a, gg in zip(t1, g)])
        d1, d2 = dist(j, t1, j, g), dist(j, t2, j, g)
        res["rank_accuracy"] = float((d2 < d1).mean())
        res["triples"] = int(triples)
        # What planning needs: frames 1..4 steps apart (one decision's candidates), by the same-route head.
        t3 = np.minimum(t1 + rng.integers(1, 5, len(t1)), g)
        res["route_rank_accuracy_gap4"] = float((dist(j, t3, j, g, route=True) < dist(j, t1, j, g, route=True)).mean())
    if critic.config.pose_head:
        res["pose"] = evaluate_pose(critic, routes, pairs, seed=seed + 1, batch=batch)
    return res


@torch.no_grad()
def evaluate_pose(critic: GoalDistanceCritic, routes: LatentRoutes, pairs: int = 4096, seed: int = 1235, batch: int = 512) -> dict:
    """The pose head on same-route pairs 1..pose_max_offset steps apart (`sample_pose_pairs`, fixed seed):
    r2_x / r2_y / r2_yaw = 1 - MSE / variance of the truth (yaw wrapped), xy_error = mean |p^ - p| (spacing
    units) beside zero_xy_error, the error of always answering the mean position; bearing_error_deg = mean
    angle between the predicted and the true direction to the goal, over goals at least 2 units away."""
    critic.eval()
    traj, t, g = sample_pose_pairs(routes.lengths, pairs, np.random.default_rng(seed), critic.config.pose_max_offset)
    pred = torch.cat([critic.goal_pose(routes.gather(traj[i : i + batch], t[i : i + batch]), routes.gather(traj[i : i + batch], g[i : i + batch]))
                      for i in range(0, len(traj), batch)]).numpy().astype(np.float64)  # fmt: skip
    return _pose_figures(pred, routes.relative_pose(traj, t, g).numpy().astype(np.float64), critic.config.pose_max_offset)


@torch.no_grad()
def evaluate_view_pose(critic: GoalDistanceCritic, routes: LatentRoutes, views: LatentViews, pairs: int = 4096, seed: int = 1236,
                       batch: int = 512, max_offset: int | None = None) -> dict:  # fmt: skip
    """`evaluate_pose`'s figures on off-route view pairs (`sample_view_pose_pairs`, fixed seed): the
    frame a rendered view off the route, the goal a route frame 0..max_offset (default pose_max_offset)
    steps on; approach views are scored with max_offset 0 (their own goal frame)."""
    critic.eval()
    mo = critic.config.pose_max_offset if max_offset is None else max_offset
    v, j, g = sample_view_pose_pairs(views, routes.lengths, pairs, np.random.default_rng(seed), mo)
    z = torch.from_numpy(views.latents.astype(np.float32))
    pred = torch.cat([critic.goal_pose(z[v[i : i + batch]], routes.gather(j[i : i + batch], g[i : i + batch]))
                      for i in range(0, len(v), batch)]).numpy().astype(np.float64)  # fmt: skip
    return _pose_figures(pred, view_relative_pose(routes, views, v, g).numpy().astype(np.float64), critic.config.pose_max_offset)


def _pose_figures(pred: np.ndarray, true: np.ndarray, max_offset: int) -> dict:
    pairs = len(pred)
    d = pred - true
    d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
    r2 = 1.0 - (d**2).mean(0) / np.maximum(true.var(0), 1e-12)
    far = np.linalg.norm(true[:, :2], axis=1) >= 2.0
    bearing = np.arctan2(pred[:, 1], pred[:, 0]) - np.arctan2(true[:, 1], true[:, 0])
    bearing = np.degrees(np.abs(np.arctan2(np.sin(bearing), np.cos(bearing))))
    return {"pairs": int(pairs), "max_offset": int(max_offset), "r2_x": float(r2[0]), "r2_y": float(r2[1]), "r2_yaw": float(r2[2]),
            "xy_error": float(np.linalg.norm(d[:, :2], axis=1).mean()),
            "zero_xy_error": float(np.linalg.norm(true[:, :2] - true[:, :2].mean(0), axis=1).mean()),
            "bearing_error_deg": float(bearing[far].mean()) if far.any() else float("nan")}  # fmt: skip


# --------------------------------------------------------------------------- training
def _lr(step: int, cfg: CriticTrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    prog = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, prog)))


@torch.no_grad()
def evaluate_imagined(critic: GoalDistanceCritic, routes: LatentRoutes, bank: ImaginedBank, horizon: int, triples: int = 2048,
                      seed: int = 4321) -> dict:  # fmt: skip
    """On imagined frames of held-out routes: route_rank_accuracy = share of (a < b) pairs of one
    sample's imagined frames t+1+a, t+1+b, with a goal G >= t+N ahead (G - t - N ~ U{0..20}), whose
    route_distance puts t+1+b closer; route_mae_steps = mean |route_distance - (G - frame)|."""
    critic.eval()
    rng = np.random.default_rng(seed)
    anchors = len(bank.traj) // horizon
    k = rng.integers(0, anchors, triples)
    a = rng.integers(0, horizon - 1, triples)
    b = np.array([rng.integers(x + 1, horizon) for x in a])
    ea, eb = k * horizon + a, k * horizon + b
    tj = bank.traj[ea]
    last = bank.frame[k * horizon + horizon - 1]
    g = np.minimum(last + rng.integers(0, 21, triples), routes.lengths[tj] - 1)
    goal = routes.gather(tj, g)
    za, zb = (torch.from_numpy(bank.latents[e].astype(np.float32)) for e in (ea, eb))
    da, db = critic.route_distance(za, goal).numpy(), critic.route_distance(zb, goal).numpy()
    err = np.abs(np.concatenate([da - (g - bank.frame[ea]), db - (g - bank.frame[eb])]))
    return {"route_rank_accuracy": float((db < da).mean()), "route_mae_steps": float(err.mean()), "triples": int(triples)}


def train_critic(train: LatentRoutes, val: LatentRoutes | None, out: str | Path, cfg: CriticTrainConfig,
                 critic_cfg: CriticConfig, record: dict | None = None, bank: ImaginedBank | None = None,
                 val_bank: ImaginedBank | None = None, horizon: int = 4, views: LatentViews | None = None,
                 val_views: LatentViews | None = None, approach: LatentViews | None = None,
                 val_approach: LatentViews | None = None, init: str | Path | None = None) -> Path | None:  # fmt: skip
    """Train (resuming from out/last) and export out/final; returns the final folder (None when
    `stop_after` stopped it first). With `bank`, a share of each batch pairs imagined frames; with
    `val_bank` the early stopping reads the imagined validation frames' ranking (what planning uses).
    With `views` (and a pose head) a share of the pose batch pairs off-route views; `val_views` are
    scored beside the validation route pairs. `approach` / `val_approach` likewise, with approach views
    (`approach_share` of the pose batch, each paired with its own goal frame). `init`: a critic folder
    (of this config) whose weights a fresh run starts from (fine-tuning; a resumed run reads out/last)."""
    out = Path(out)
    c, h = train.latent_shape[0], train.latent_shape[1]
    if (c, h) != (critic_cfg.latent_channels, critic_cfg.latent_size):
        raise ValueError(f"the latent cache holds {c}x{h}x{h} latents, the critic config expects "
                         f"{critic_cfg.latent_channels}x{critic_cfg.latent_size}x{critic_cfg.latent_size}")  # fmt: skip
    torch.manual_seed(cfg.seed)
    critic = GoalDistanceCritic(critic_cfg)
    if init is not None:
        critic.load_state_dict(load_init(init, critic_cfg).state_dict(), strict=True)
    opt = torch.optim.AdamW(critic.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step = 0
    last = out / "last"
    metrics_csv = out / "metrics.csv"
    if (last / "state.pt").is_file():
        saved = CriticConfig.from_dict(json.loads((last / "config.json").read_text()), source=str(last / "config.json"))
        if saved != critic_cfg:
            raise ValueError(f"{last}: a run with another critic config ({saved}); choose another --out")
        critic.load_state_dict(load_file(str(last / "model.safetensors")), strict=True)
        state = torch.load(last / "state.pt", weights_only=True)
        opt.load_state_dict(state["optimizer"])
        step = int(state["step"])
        torch.set_rng_state(state["torch_rng"])  # dropout draws continue where they stopped
        if metrics_csv.is_file():  # logged after the checkpoint by a killed run: drop
            with metrics_csv.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
            _write_rows(metrics_csv, rows, "w")
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_config.json").write_text(json.dumps({"train": asdict(cfg), "critic": json.loads(critic_cfg.to_json()), **(record or {})}, indent=1))

    def save_last() -> None:
        def write(tmp: Path) -> None:
            save_file({k: v.contiguous() for k, v in critic.state_dict().items()}, str(tmp / "model.safetensors"))
            torch.save({"optimizer": opt.state_dict(), "step": step, "torch_rng": torch.get_rng_state()}, tmp / "state.pt")
            (tmp / "config.json").write_text(critic_cfg.to_json())

        atomic_directory(last, write)

    pending: list[dict] = []
    best_rank = -1.0
    if (out / "best" / "metrics.json").is_file():
        q = json.loads((out / "best" / "metrics.json").read_text())["validation_quick"]
        best_rank = _criterion(q, val_bank is not None, critic_cfg.pose_head)
    n_view = int(round(cfg.pose_batch * cfg.view_share)) if views is not None and critic_cfg.pose_head else 0
    n_appr = int(round(cfg.pose_batch * cfg.approach_share)) if approach is not None and critic_cfg.pose_head else 0
    bar = tqdm(total=cfg.steps, initial=step, desc="critic", dynamic_ncols=True)
    t0 = time.perf_counter()
    val_res: dict = {}
    end = cfg.steps if cfg.stop_after is None else min(cfg.steps, cfg.stop_after)
    while step < end:
        rng = np.random.default_rng((cfg.seed, step))  # the batch is a function of (seed, step): resume-exact
        n_im = int(round(cfg.batch * cfg.imagined_share)) if bank is not None else 0
        p = sample_pairs(train.lengths, train.scenes, cfg.batch - n_im, rng, critic_cfg.max_offset, cfg.reverse_share, cfg.reverse_min)
        z, g = train.gather(p.traj_z, p.t_z), train.gather(p.traj_g, p.t_g)
        if cfg.noise > 0:
            z = z + cfg.noise * torch.from_numpy(rng.standard_normal(z.shape).astype(np.float32))
        if n_im:
            q, rows = sample_bank_pairs(bank, train.lengths, train.scenes, n_im, rng, critic_cfg.max_offset, cfg.reverse_share, cfg.reverse_min)
            z = torch.cat([z, torch.from_numpy(bank.latents[rows].astype(np.float32))])
            g = torch.cat([g, train.gather(q.traj_g, q.t_g)])
            p = Pairs(*(np.concatenate([getattr(p, f), getattr(q, f)]) for f in ("traj_z", "t_z", "traj_g", "t_g", "offset", "far")))
        if cfg.mirror:
            flip = torch.from_numpy(rng.random(len(z)) < 0.5)[:, None, None, None]  # (B, 1, 1, 1)
            z, g = torch.where(flip, z.flip(-1), z), torch.where(flip, g.flip(-1), g)
        lr = _lr(step, cfg)
        for gr in opt.param_groups:
            gr["lr"] = lr
        critic.train()
        loss, logs = critic_loss(critic(z, g), torch.from_numpy(p.offset), torch.from_numpy(p.far))
        if critic_cfg.pose_head:
            pj, pt, pg = sample_pose_pairs(train.lengths, cfg.pose_batch - n_view - n_appr, rng, critic_cfg.pose_max_offset)
            pz, pgl, target = train.gather(pj, pt), train.gather(pj, pg), train.relative_pose(pj, pt, pg)
            for vs, n, mo in ((views, n_view, critic_cfg.pose_max_offset), (approach, n_appr, 0)):  # approach views: their own goal frame
                if n:
                    v, vj, vg = sample_view_pose_pairs(vs, train.lengths, n, rng, mo)
                    pz = torch.cat([pz, torch.from_numpy(vs.latents[v].astype(np.float32))])
                    pgl = torch.cat([pgl, train.gather(vj, vg)])
                    target = torch.cat([target, view_relative_pose(train, vs, v, vg)])
            if cfg.noise > 0:
                pz = pz + cfg.noise * torch.from_numpy(rng.standard_normal(pz.shape).astype(np.float32))
            if cfg.mirror:  # the mirrored pair's goal lies on the other side, turned the other way
                flip = torch.from_numpy(rng.random(len(pz)) < 0.5)
                f4 = flip[:, None, None, None]
                pz, pgl = torch.where(f4, pz.flip(-1), pz), torch.where(f4, pgl.flip(-1), pgl)
                target = target * torch.where(flip[:, None], torch.tensor([1.0, -1.0, -1.0]), torch.ones(3))
            l_pose = pose_loss(critic(pz, pgl)["pose"], target, critic_cfg.pose_scale, cfg.bearing_weight)
            loss = loss + l_pose
            logs["pose"] = float(l_pose.detach())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(critic.parameters(), 1.0)
        opt.step()
        step += 1
        bar.update(1)
        row = {"step": step, "lr": lr, "loss": float(loss.detach()), **logs}
        if val is not None and (step % cfg.val_every == 0 or step == cfg.steps):
            val_res = evaluate_critic(critic, val, pairs=2048, triples=1024)
            if val_bank is not None:
                val_res["imagined"] = evaluate_imagined(critic, val, val_bank, horizon, triples=1024)
            if val_views is not None and critic_cfg.pose_head:
                val_res["pose_views"] = evaluate_view_pose(critic, val, val_views, pairs=2048)
            if val_approach is not None and critic_cfg.pose_head:
                val_res["pose_approach"] = evaluate_view_pose(critic, val, val_approach, pairs=2048, max_offset=0)
            crit = _criterion(val_res, val_bank is not None, critic_cfg.pose_head)
            row.update(val_mae_steps=val_res["mae_steps"], val_far_accuracy=val_res["far_accuracy"], val_rank_accuracy=val_res.get("rank_accuracy"),
                       val_imagined_rank=val_res.get("imagined", {}).get("route_rank_accuracy"),
                       val_pose_xy_error=val_res.get("pose", {}).get("xy_error"))  # fmt: skip
            if crit > best_rank:
                best_rank = crit
                critic.save_pretrained(out / "best", metrics={"step": step, "validation_quick": val_res})
            bar.set_postfix(val_mae=f"{val_res['mae_steps']:.1f}", rank=f"{val_res.get('rank_accuracy', float('nan')):.2f}")
        if step % 10 == 0 or "val_mae_steps" in row:
            pending.append(row)
        if step % cfg.ckpt_every == 0 or step == end:
            _write_rows(metrics_csv, pending, "a")
            pending = []
            save_last()
    bar.close()
    if step < cfg.steps:
        return None
    chosen_step = step
    if val is not None and (out / "best").is_dir():  # early stopping: the best validation ranking
        best = GoalDistanceCritic.from_pretrained(out / "best")
        critic.load_state_dict(best.state_dict(), strict=True)
        chosen_step = int(json.loads((out / "best" / "metrics.json").read_text())["step"])
    final_val = evaluate_critic(critic, val) if val is not None else {}
    if val_bank is not None:
        final_val["imagined"] = evaluate_imagined(critic, val, val_bank, horizon)
    if val_views is not None and critic_cfg.pose_head:
        final_val["pose_views"] = evaluate_view_pose(critic, val, val_views)
    if val_approach is not None and critic_cfg.pose_head:
        final_val["pose_approach"] = evaluate_view_pose(critic, val, val_approach, max_offset=0)
    chosen_by = "last step" if val is None else ("validation pose xy_error" + (" (route and view pairs)" if val_views is not None else "")
                                                 + (" (with approach pairs)" if val_approach is not None else "")
                                                 if critic_cfg.pose_head else
                                                 "validation imagined route_rank_accuracy" if val_bank is not None else "validation rank_accuracy")
    metrics = {"validation": final_val, "steps": step, "chosen_step": chosen_step, "chosen_by": chosen_by,
               "train_seconds_this_segment": time.perf_counter() - t0, **(record or {})}  # fmt: skip
    return critic.save_pretrained(out / "final", metrics=metrics)


def load_init(init: str | Path, critic_cfg: CriticConfig) -> GoalDistanceCritic:
    """The critic folder a fine-tuning starts from; ValueError (naming it) unless it is one critic of
    `critic_cfg` (an ensemble has no weights of its own to start from)."""
    from navwm.model.critic import CriticEnsemble, CriticError

    try:
        start = GoalDistanceCritic.from_pretrained(init)
    except (CriticError, OSError) as e:
        raise ValueError(f"--init {init}: not a critic folder ({e})") from e
    if isinstance(start, CriticEnsemble):
        raise ValueError(f"--init {init}: a critic ensemble; fine-tune from one of its members")
    if start.config != critic_cfg:
        raise ValueError(f"--init {init}: a critic of another config ({start.config}); fine-tuning needs the run's own ({critic_cfg})")
    return start


def _criterion(val_res: dict, imagined: bool, pose: bool) -> float:
    """Early stopping's figure, larger is better: with a pose head its validation position error
    (what steering reads; the mean of the route, the off-route view and the approach view pairs' where
    those are scored),
    else the (imagined) ranking accuracy (what goal progress reads)."""
    if pose:
        errors = [float(val_res[k]["xy_error"]) for k in ("pose", "pose_views", "pose_approach") if k in val_res]
        return -float(np.mean(errors))
    return float(val_res["imagined"]["route_rank_accuracy"] if imagined else val_res.get("rank_accuracy", -1.0))


def _write_rows(path: Path, rows: list[dict], mode: str) -> None:
    new = mode == "w" or not path.is_file()
    with path.open(mode, newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerows(rows)


def _banks(a, carve, train: LatentRoutes, val: LatentRoutes) -> tuple[ImaginedBank, ImaginedBank, int]:
    """The imagined banks of the train and validation carves, cached in OUT/imagined_{train,val}.npz
    (a resumed run reuses them; they are a function of the checkpoint, the carve, --anchors and --seed)."""
    from navwm.model.navwm import NavWM

    model = NavWM.from_pretrained(a.imagine)
    out = {}
    for part, names, routes, anchors in (("train", carve.train, train, a.anchors), ("val", carve.val, val, max(200, a.anchors // 6))):
        f = Path(a.out) / f"imagined_{part}.npz"
        if f.is_file():
            with np.load(f, allow_pickle=False) as z:
                out[part] = ImaginedBank(z["traj"], z["frame"], z["latents"])
            continue
        bank = imagine_bank(model, a.data, a.cache, names, routes, anchors, seed=a.seed)
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_name(f".{f.stem}.tmp.npz")
        np.savez(tmp, traj=bank.traj, frame=bank.frame, latents=bank.latents)
        tmp.replace(f)
        out[part] = bank
    return out["train"], out["val"], model.config.frames.horizon


def _views(a, train: LatentRoutes, val: LatentRoutes, kind: str = "off_route") -> tuple[LatentViews, LatentViews]:
    """The off-route (or approach) views of the train and validation carves, cached in
    OUT/views_{train,val}.npz (OUT/approach_{train,val}.npz); a resumed run reuses them. They are a
    function of the carve, --views (--approach-views) and --seed, which the file records: a cache made
    with other settings is refused, not reused."""
    out = {}
    n, stem, flag, salts = (a.views, "views", "--views", (31, 32)) if kind == "off_route" else (a.approach_views, "approach", "--approach-views", (33, 34))
    for part, routes, per_traj, salt in (("train", train, n, salts[0]), ("val", val, max(4, n // 3), salts[1])):
        f = Path(a.out) / f"{stem}_{part}.npz"
        made_with = np.array([per_traj, a.seed, len(routes.ids)], np.int64)
        if f.is_file():
            with np.load(f, allow_pickle=False) as z:
                if "made_with" not in z or not np.array_equal(z["made_with"], made_with):
                    raise ValueError(f"{f}: views made with other settings than {flag} {n} --seed {a.seed}; choose another --out")
                out[part] = LatentViews(z["latents"], z["pose"], z["traj"], z["t"])
            continue
        out[part] = _save_views(f, encode_views(routes, a.views_vae, per_traj, np.random.default_rng((a.seed, salt)), kind=kind),
                                made_with=made_with)  # fmt: skip
    return out["train"], out["val"]


def _loop_states(a, train: LatentRoutes) -> LatentViews:
    """--loop-states, encoded once into OUT/loop_states.npz (reused by a resumed run when made from the
    same files: their names and sizes are recorded)."""
    f = Path(a.out) / "loop_states.npz"
    made_from = np.array([f"{Path(x).resolve()}:{Path(x).stat().st_size}" for x in a.loop_states])
    if f.is_file():
        with np.load(f, allow_pickle=False) as z:
            if "made_from" not in z or list(z["made_from"]) != list(made_from):
                raise ValueError(f"{f}: made from other --loop-states files; choose another --out")
            return LatentViews(z["latents"], z["pose"], z["traj"], z["t"])
    return _save_views(f, encode_loop_states(train, a.views_vae, a.loop_states), made_from=made_from)


def _save_views(f: Path, views: LatentViews, **record) -> LatentViews:
    """Write `views` (and what made them) to the npz `f`, whole, then rename; returns them."""
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_name(f".{f.stem}.tmp.npz")
    np.savez(tmp, latents=views.latents, pose=views.pose, traj=views.traj, t=views.t, **record)
    tmp.replace(f)
    return views


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="navwm-train-critic", description="Train (or evaluate) the goal-progress critic on the latent cache.")
    p.add_argument("--data", required=True, help="GNM root (its splits and scene meta)")
    p.add_argument("--cache", required=True, help="latent cache of that root (navwm-cache-latents)")
    p.add_argument("--out", help="run folder (resumable; the critic is written to OUT/final)")
    p.add_argument("--evaluate", metavar="CRITIC", help="only evaluate this critic folder on --split")
    p.add_argument("--split", default="val", choices=("val", "test"), help="with --evaluate: the carved validation split or test")
    p.add_argument("--steps", type=int, default=CriticTrainConfig.steps)
    p.add_argument("--batch", type=int, default=CriticTrainConfig.batch)
    p.add_argument("--lr", type=float, default=CriticTrainConfig.lr)
    p.add_argument("--max-offset", type=int, default=CriticConfig.max_offset)
    p.add_argument("--val-scenes", type=int, default=CriticTrainConfig.val_scenes, help="training scenes per dataset held out for validation")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stop-after", type=int, default=None, help="stop with a checkpoint after this many steps (resume later)")
    p.add_argument("--imagine", metavar="CKPT", default=None, help="NavWM checkpoint whose imagined frames join the training pairs")
    p.add_argument("--anchors", type=int, default=3000, help="with --imagine: training samples imagined (N frames each)")
    p.add_argument("--imagined-share", type=float, default=CriticTrainConfig.imagined_share)
    p.add_argument("--pose-head", action="store_true", help="also train the goal-pose head (the goal scorer's estimate, navwm.model.critic)")
    p.add_argument("--pose-max-offset", type=int, default=CriticConfig.pose_max_offset)
    p.add_argument("--pose-batch", type=int, default=CriticTrainConfig.pose_batch)
    p.add_argument("--correlation", type=int, default=CriticConfig.correlation,
                   help="channels of the matching branch (navwm.model.critic: goal-against-frame feature correlation); 0: none")
    p.add_argument("--channels", default=",".join(map(str, CriticConfig.channels)),
                   help="conv stages of the critic's trunk, comma-separated (strides 1, 2, 2, ...)")
    p.add_argument("--hidden", type=int, default=CriticConfig.hidden, help="the critic's MLP width")
    p.add_argument("--match-scales", type=int, default=CriticConfig.match_scales,
                   help="with --correlation: goal scales the matching branch correlates (1: the frame's; 2 adds the goal shrunk 2x, 3 also 4x)")
    p.add_argument("--views", type=int, default=0, help="with --pose-head: off-route views rendered per training trajectory (0: none)")
    p.add_argument("--view-share", type=float, default=CriticTrainConfig.view_share, help="share of the pose batch that pairs a view")
    p.add_argument("--approach-views", type=int, default=0,
                   help="with --pose-head: approach views (navwm.train.views.render_approach) rendered per training trajectory (0: none)")
    p.add_argument("--approach-share", type=float, default=0.25,
                   help="with --approach-views / --loop-states: share of the pose batch that pairs one")
    p.add_argument("--loop-states", nargs="+", default=None, metavar="NPZ",
                   help="with --pose-head: closed-loop states of training-scene episodes (bench/goal_oracle.py --record-states), rendered, "
                        "encoded and paired with their goal frame beside (or instead of) the approach views")
    p.add_argument("--views-vae", metavar="VAE", help="with --views: the VAE folder that made the latent cache (encodes the views)")
    p.add_argument("--bearing-weight", type=float, default=CriticTrainConfig.bearing_weight,
                   help="with --pose-head: weight of the pose loss's bearing term (navwm.model.critic.pose_loss); 0: off")
    p.add_argument("--init", metavar="CRITIC", default=None, help="start from this critic folder's weights (fine-tuning; same config)")
    p.add_argument("--warmup", type=int, default=CriticTrainConfig.warmup)
    p.add_argument("--threads", type=int, default=1, help="torch threads (one per process on a shared CPU)")
    a = p.parse_args(argv)
    torch.set_num_threads(max(1, a.threads))
    if (a.out is None) == (a.evaluate is None):
        p.error("give --out to train or --evaluate CRITIC to evaluate")
    if a.correlation < 0:
        p.error(f"--correlation must be >= 0 (0: no matching branch), got {a.correlation}")
    if a.match_scales < 1 or a.match_scales > 1 and not a.correlation:
        p.error(f"--match-scales must be >= 1, and above 1 needs --correlation K > 0, got {a.match_scales} with --correlation {a.correlation}")
    if a.views < 0 or a.views and not (a.pose_head and a.views_vae):
        p.error("--views N needs N >= 0, --pose-head and --views-vae VAE (the VAE that made the cache)")
    if a.approach_views < 0 or a.approach_views and not (a.pose_head and a.views_vae):
        p.error("--approach-views N needs N >= 0, --pose-head and --views-vae VAE (the VAE that made the cache)")
    if a.loop_states and not (a.pose_head and a.views_vae):
        p.error("--loop-states needs --pose-head and --views-vae VAE (the VAE that made the cache)")
    for what, path in (("--data", a.data), ("--cache", a.cache)):
        if not Path(path).is_dir():
            print(f"navwm-train-critic: {what} {path} is not a folder", file=sys.stderr)
            return 2
    try:
        channels = tuple(int(c) for c in a.channels.split(","))
    except ValueError:
        p.error(f"--channels must be comma-separated integers, e.g. 32,64,64; got {a.channels!r}")
    carve = carve_validation(a.data, a.val_scenes, a.seed)
    if a.evaluate:
        critic = GoalDistanceCritic.from_pretrained(a.evaluate)
        if a.split == "val":
            names = carve.val
        else:
            from navwm.data.gnm import GNMRoot

            gnm = GNMRoot(a.data)
            names = {ds: gnm.traj_names(ds, "test") for ds in gnm.datasets if (gnm.splits_dir / ds / "test" / "traj_names.txt").is_file()}
        res = evaluate_critic(critic, LatentRoutes(a.data, a.cache, names))
        print(json.dumps({"critic": a.evaluate, "split": a.split, **res}, indent=1))
        return 0
    train = LatentRoutes(a.data, a.cache, carve.train)
    val = LatentRoutes(a.data, a.cache, carve.val)
    try:  # checked before the banks and views, which take minutes
        cfg = CriticTrainConfig(steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed, val_scenes=a.val_scenes, stop_after=a.stop_after,
                                imagined_share=a.imagined_share, pose_batch=a.pose_batch, view_share=a.view_share,
                                bearing_weight=a.bearing_weight, approach_share=a.approach_share if a.approach_views or a.loop_states else 0.0,
                                warmup=a.warmup)  # fmt: skip
        ccfg = CriticConfig(latent_channels=train.latent_shape[0], latent_size=train.latent_shape[1], max_offset=a.max_offset,
                            channels=channels, hidden=a.hidden,
                            far_distance=max(CriticConfig.far_distance, 1.5 * a.max_offset), pose_head=a.pose_head,
                            pose_max_offset=a.pose_max_offset, correlation=a.correlation, match_scales=a.match_scales)  # fmt: skip
        if a.init:
            load_init(a.init, ccfg)
    except ValueError as e:
        print(f"navwm-train-critic: {e}", file=sys.stderr)
        return 2
    bank = val_bank = None
    horizon = 4
    if a.imagine:
        bank, val_bank, horizon = _banks(a, carve, train, val)
    views = val_views = approach = val_approach = None
    try:
        if a.views:
            views, val_views = _views(a, train, val)
        if a.approach_views:
            approach, val_approach = _views(a, train, val, "approach")
        if a.loop_states:
            loop = _loop_states(a, train)
            approach = loop if approach is None else LatentViews(*(np.concatenate([getattr(approach, f), getattr(loop, f)])
                                                                   for f in ("latents", "pose", "traj", "t")))  # fmt: skip
    except (ValueError, FileNotFoundError) as e:
        print(f"navwm-train-critic: {e}", file=sys.stderr)
        return 2
    from navwm.train.trainer import git_commit

    record = {"split": carve.describe(), "data": str(a.data), "cache": str(a.cache), "git_commit": git_commit(),
              "trajectories_shorter_than_max_offset": int((train.lengths <= a.max_offset).sum()),
              "train_trajectories": len(train.lengths), "imagined_by": a.imagine,
              "imagined_frames": 0 if bank is None else int(len(bank.traj)), "off_route_views": 0 if views is None else len(views),
              "approach_views": 0 if approach is None else len(approach), "loop_states": a.loop_states,
              "views_vae": a.views_vae if views is not None or approach is not None else None, "init": a.init}  # fmt: skip
    final = train_critic(train, val, a.out, cfg, ccfg, record, bank, val_bank, horizon, views, val_views, approach, val_approach, a.init)
    print(f"navwm-train-critic: {final or f'stopped after {a.stop_after} steps; rerun to resume'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
