"""Offline evaluation over the seen test split (paper section 4.2, Tables 1, 3 and 4; Fig. 5 offline).

Two halves, so metrics can be recomputed without the model:

    predict_offline(predictor, root, out_npz, config)   runs the model on a fixed sample subset of
        the test split and writes everything to one npz:
            waypoints (S, K, N, 3), probs (S, K)      the K candidates and intent probabilities
            gt (S, N, 3), spacing (S,)                the recorded future (spacing units), metres/unit
            scores_<scorer> (S, K)                    every registry scorer's score (navwm.eval.scorers) of every
                                                      candidate, for the scorers the checkpoint can run
            critic_obs_distance (S,)                  with a critic: its steps from the current frame to the goal
            sampled (S,)                              a candidate drawn by intent probability
            foresight (S, N, h, w, 3) uint8           imagined frames of the candidate that follows the
                                                      recorded path (the CDiT conditioned on gt)
            future (S, N, h, w, 3), obs (S, h, w, 3)  the real future frames and the current frame
            plus entries / flags (has_trajectory, has_world_model, head, K, ...)
    score_offline(npz) -> dict                          navigation metrics of the sampled candidate
        and of the planner-chosen one (for every scorer and every top-k), how often each scorer's
        pick leaves the most probable candidate, APD, and foresight PSNR / SSIM per horizon step with
        the copy-the-current-frame baseline beside them.

Samples: NavSampleDataset over the test split of the seen (or unseen) datasets with the goal always
shown (goal_mask_prob 0), an evenly spaced subset of `max_samples`; `split="val"` takes them from
the validation split carved from the TRAINING scenes instead (navwm.data.validation), which is what
chooses the foresight scorer's weights (navwm.eval.choose_weights). Frames are compared at the
model's image size, in [0, 1].
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from navwm.eval import metrics
from navwm.eval import scorers as scoring
from navwm.eval.planner import DEFAULT_SCORER, _as_model_frame, score_inputs

OFFLINE_VERSION = 1
SPLITS = ("test", "val")


@dataclass
class OfflineConfig:
    max_samples: int = 64
    datasets: tuple[str, ...] | None = None  # None: every dataset of the seen families with a test split
    goal_offset: tuple[int, int] | None = None  # None: the checkpoint's training range (FrameConfig.goal_offset)
    steps: int | None = None  # Euler steps (None: checkpoint default)
    seed: int = 0
    planner_scorer: str = DEFAULT_SCORER  # the scorer whose choice is "planner-chosen" in the tables
    group: str = "seen"  # which families' test split when `datasets` is None: "seen" or "unseen"
    planner_world_model: str | None = None  # label of the shared world model (see predict_offline's imaginer)
    split: str = "test"  # "val": the validation split carved from the training scenes (group is then ignored)
    val_scenes: int = 2  # per dataset, for split "val" (navwm.data.validation.carve_validation)

    def __post_init__(self):
        if self.max_samples < 1:
            raise ValueError(f"OfflineConfig.max_samples must be >= 1, got {self.max_samples}")
        if self.planner_scorer not in scoring.SCORERS:
            raise ValueError(f"OfflineConfig.planner_scorer {self.planner_scorer!r} is not a scorer (choose from {scoring.SCORERS})")
        if self.split not in SPLITS:
            raise ValueError(f"OfflineConfig.split must be one of {SPLITS}, got {self.split!r}")
        if self.group not in ("seen", "unseen"):
            raise ValueError(f"OfflineConfig.group must be 'seen' or 'unseen', got {self.group!r}")


def group_datasets(root, group: str = "seen") -> list[str]:
    """Datasets of a GNM root whose test trajectories come from `group` families ("seen": also
    datasets without scene meta, i.e. real robot data; "unseen": the held-out families)."""
    from navwm.data.gnm import GNMRoot
    from navwm.eval.episodes import family_group

    if group not in ("seen", "unseen"):
        raise ValueError(f"offline group must be 'seen' or 'unseen', got {group!r}")
    gnm = GNMRoot(root)
    out = []
    for ds in gnm.datasets:
        f = gnm.splits_dir / ds / "test" / "traj_names.txt"
        if not f.is_file():
            continue
        names = gnm.traj_names(ds, "test")
        if names and family_group(ds, gnm.load_trajectory(ds, names[0]))[0] == group:
            out.append(ds)
    return out


def seen_datasets(root) -> list[str]:
    """Datasets of a GNM root whose test trajectories come from seen families (or have no scene meta)."""
    return group_datasets(root, "seen")


def _u8(x: torch.Tensor) -> np.ndarray:
    """(..., 3, H, W) float [0, 1] -> (..., H, W, 3) uint8."""
    return (x.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).movedim(-3, -1).cpu().numpy()


@torch.no_grad()
def predict_offline(predictor, root: str | os.PathLike, out: str | os.PathLike, config: OfflineConfig | None = None,
                    imaginer=None) -> Path:
    """Run the model on the sample subset and write the predictions npz (see the module docstring).

    `imaginer`: another Predictor whose world model imagines and scores the candidates of a
    `predictor` that has proposals but no world model of its own (Table 4's heads under one shared
    foresight scorer). It encodes the same context, observation and goal itself.
    """
    from navwm.data.dataset import NavSampleDataset

    cfg = config or OfflineConfig()
    mc = predictor.cfg
    m, n, size = mc.frames.context, mc.frames.horizon, mc.frames.image_size
    carve = None
    if cfg.split == "val":
        from navwm.data.validation import carve_validation

        carve = carve_validation(root, cfg.val_scenes, cfg.seed)
        ds_names = sorted(carve.val) if cfg.datasets is None else [d for d in cfg.datasets if d in carve.val]
    else:
        ds_names = list(cfg.datasets) if cfg.datasets is not None else group_datasets(root, cfg.group)
    if not ds_names:
        raise ValueError(f"{root}: no {cfg.group if cfg.split == 'test' else 'validation'} dataset to evaluate on")
    ds = NavSampleDataset(root, "test" if cfg.split == "test" else "train", datasets=ds_names, context=m, horizon=n,
                          goal_offset=cfg.goal_offset if cfg.goal_offset is not None else mc.frames.goal_offset, goal_mask_prob=0.0, image_size=size, seed=cfg.seed)  # fmt: skip
    pool = np.arange(len(ds))
    if carve is not None:  # only samples of the held-out training scenes
        held = {(d, t) for d, names in carve.val.items() for t in names}
        pool = np.array([i for i in pool if ds.entry(int(i))[:2] in held], np.int64)
    if len(pool) == 0:
        raise ValueError(f"{root}: the {cfg.split} split of {ds_names} has no sample with {m} context and {n} future frames")
    idx = pool[np.unique(np.linspace(0, len(pool) - 1, min(cfg.max_samples, len(pool))).round().astype(int))]
    has_traj = predictor.has_trajectory
    has_wm = predictor.has_world_model
    shared = None  # the predictor that imagines the candidates (self, a shared world model, or none)
    if has_traj and has_wm:
        shared = predictor
    elif has_traj and imaginer is not None:
        ic = imaginer.cfg
        if not imaginer.has_world_model:
            raise ValueError("predict_offline: the imaginer has no world model")
        if (ic.frames.context, ic.frames.horizon, ic.frames.image_size) != (m, n, size):
            raise ValueError(f"predict_offline: the imaginer's frames (context {ic.frames.context}, horizon {ic.frames.horizon}, "
                             f"size {ic.frames.image_size}) differ from the model's ({m}, {n}, {size})")  # fmt: skip
        shared = imaginer
    plans = shared is not None
    rng = np.random.default_rng(cfg.seed)
    rec: dict[str, list] = {k: [] for k in ("gt", "spacing", "future", "obs", "entries")}
    # Scorers this checkpoint (with its imaginer) can run: the intent prior always; the imagining ones
    # with a world model; progress / foresight with a critic (and foresight with its weights);
    # safety with world reasoning (the proposer's own, else the imaginer's).
    reasoner = predictor if predictor.has_reasoning else (shared if shared is not None and shared.has_reasoning else None)
    weights = shared.foresight_weights if shared is not None else None
    # Where the goal is (the goal scorer's input, and the foresight score's goal term): the proposer's own
    # estimate (goal head or critic pose head), else the lent imaginer's critic reading the same frames.
    goal_source = predictor if getattr(predictor, "has_goal_estimate", False) else (
        shared if shared is not None and getattr(shared, "has_goal_estimate", False) else None)
    run_scorers = [s for s in scoring.SCORERS
                   if not scoring.missing_needs(s, world_model=plans, intent=has_traj, critic=plans and shared.critic is not None, reasoning=reasoner is not None,
                                                goal_head=goal_source is not None)
                   # foresight needs its weights, and the goal estimate when its goal term has a weight (score_foresight)
                   and (s != "foresight" or (weights is not None and (weights.goal == 0 or goal_source is not None)))]  # fmt: skip
    needs_goal = "goal" in run_scorers or ("foresight" in run_scorers and weights.goal != 0)
    needs_reason = any(scoring.REGISTRY[s].needs_reasoning for s in run_scorers)
    if plans and cfg.planner_scorer not in run_scorers:
        raise ValueError(f"predict_offline: this checkpoint cannot run the planner scorer {cfg.planner_scorer!r} "
                         f"(it can: {run_scorers}; progress / foresight need a critic/, foresight a foresight_weights.json and, with a goal weight, "
                         "a goal estimate: a goal head or a critic with a pose head)")  # fmt: skip
    if has_traj:
        rec.update(waypoints=[], probs=[], sampled=[])
        rec.update({f"scores_{s}": [] for s in run_scorers})
        if "progress" in run_scorers:
            rec["critic_obs_distance"] = []
    if has_wm:
        rec["foresight"] = []
    for i in idx:
        item = ds[int(i)]
        sp = float(item["spacing"])
        goal_u8 = _u8(item["goal"])
        enc = predictor.encode(item["context"], item["obs"], item["goal"])
        rec["gt"].append(item["waypoints"].numpy())
        rec["spacing"].append(sp)
        rec["future"].append(_u8(item["future"]))
        rec["obs"].append(_u8(item["obs"]))
        d, tn, t = ds.entry(int(i))
        rec["entries"].append(f"{d}/{tn}/{t}")
        if has_traj:
            pred = predictor.predict(None, None, spacing=sp, imagine=has_wm, reason=False, steps=cfg.steps, seed=cfg.seed + int(i), encoded=enc)
            rec["waypoints"].append(pred.waypoints)
            rec["probs"].append(pred.probs)
            rec["sampled"].append(int(rng.choice(len(pred.probs), p=pred.probs / pred.probs.sum())))
            enc_s = enc
            if plans and shared is not predictor:
                enc_s = shared.encode(item["context"], item["obs"], item["goal"])
                wp = torch.as_tensor(pred.waypoints, dtype=torch.float32, device=shared.device)[None]
                gen = torch.Generator(device=shared.device).manual_seed(cfg.seed + int(i))
                pred.latents, pred.frames = shared.imagine_frames(enc_s, wp, sp, steps=cfg.steps, generator=gen)
            if needs_goal:
                pred.goal_estimate = goal_source.estimate_goal(enc if goal_source is predictor else enc_s, item["goal"], spacing=sp)
            if needs_reason:
                pred.depth, pred.semantic = reasoner.reason_candidates(enc if reasoner is predictor else enc_s, pred.waypoints)
            goal_lat = shared.encode_images(item["goal"])[0] if plans else None
            goal_frame = _as_model_frame(goal_u8, size)
            inputs = score_inputs(shared or predictor, pred, goal_lat, goal_frame, enc_s if plans else None, weights)
            for s in run_scorers:
                rec[f"scores_{s}"].append(scoring.score(s, inputs))
            if "progress" in run_scorers:  # the critic's steps from the current frame to the goal (its trust radius)
                rec["critic_obs_distance"].append(scoring.critic_distances(shared.critic, pred.latents[:, :1], goal_lat, inputs.obs_latent)[1])
        if has_wm:
            gt_wp = item["waypoints"].to(predictor.device)[None, None]  # (1, 1, N, 3)
            gen = torch.Generator(device=predictor.device).manual_seed(cfg.seed + int(i))
            rec["foresight"].append(predictor.imagine_frames(enc, gt_wp, sp, steps=cfg.steps, generator=gen)[1][0])  # (N, S, S, 3)
    arrays = {k: np.asarray(v) for k, v in rec.items() if k != "entries"}
    meta = {"version": OFFLINE_VERSION, "has_trajectory": has_traj, "has_world_model": has_wm,
            "has_reasoning": predictor.has_reasoning, "head": getattr(mc.trajectory, "head", "anchor"),
            "num_candidates": int(arrays["waypoints"].shape[1]) if has_traj else 0, "horizon": n, "image_size": size,
            "planner_scorer": cfg.planner_scorer if plans else "intent", "datasets": ds_names, "root": str(root),
            "group": cfg.group if cfg.split == "test" else "val", "split": cfg.split, "planned": plans,
            "validation_split": carve.describe() if carve is not None else None, "goal_offset": list(ds.cfg.goal_offset),
            "foresight_weights": None if weights is None else {t: getattr(weights, t) for t in scoring.WEIGHT_TERMS}, "planner_world_model": None if shared is predictor else cfg.planner_world_model}  # fmt: skip
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp.npz")
    np.savez_compressed(tmp, entries=np.asarray(rec["entries"]), meta=np.asarray(json.dumps(meta)), **arrays)
    os.replace(tmp, out)
    return out


def load_predictions(path: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, arrays) of a predictions npz; raises ValueError naming the file when it is not one."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable predictions npz ({e})") from e
    if "meta" not in arrays:
        raise ValueError(f"{path}: predictions npz without meta")
    meta = json.loads(str(arrays.pop("meta")))
    if meta.get("version") != OFFLINE_VERSION:
        raise ValueError(f"{path}: predictions version {meta.get('version')} != {OFFLINE_VERSION}")
    return meta, arrays


def nav_metrics(pred: np.ndarray, gt: np.ndarray, spacing: np.ndarray) -> dict[str, float]:
    """Mean ATE, RPE, AOE, MAOE of chosen trajectories pred (S, N, 3) against gt (S, N, 3)."""
    return {"ate": float(metrics.ate(pred, gt).mean()), "rpe": float(metrics.rpe(pred, gt).mean()) if gt.shape[1] >= 2 else float("nan"),
            "aoe": float(metrics.aoe(pred, gt).mean()), "maoe": metrics.maoe(pred, gt, spacing),
            "maoe_samples": int(metrics.maoe_mask(gt, spacing).sum())}  # fmt: skip


def _pick(waypoints: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return waypoints[np.arange(len(idx)), idx]  # (S, N, 3)


def planner_choice(scores: np.ndarray, probs: np.ndarray, top_k: int | None = None) -> np.ndarray:
    """(S,) the candidate the foresight planner picks from saved scores (S, K), among the top_k by probs."""
    s = scores.astype(np.float64).copy()
    if top_k is not None and top_k < s.shape[1]:
        order = np.argsort(-probs, axis=1, kind="stable")
        mask = np.ones_like(s, bool)
        np.put_along_axis(mask, order[:, :top_k], False, axis=1)
        s[mask] = -np.inf
    return np.argmax(np.where(np.isnan(s), -np.inf, s), axis=1)


def score_offline(path: str | os.PathLike) -> dict:
    """All offline metrics from a predictions npz (no model needed)."""
    meta, a = load_predictions(path)
    res: dict = {"meta": meta, "samples": int(len(a["gt"]))}
    gt, sp = a["gt"], a["spacing"]
    if meta["has_trajectory"]:
        wp, probs = a["waypoints"], a["probs"]
        res["apd"] = float(metrics.apd(wp).mean())
        res["sampled"] = nav_metrics(_pick(wp, a["sampled"]), gt, sp)
        res["chosen"] = {}
        res["leaves_top1"] = {}  # share of samples whose pick is not the most probable candidate
        top1 = np.argmax(probs, axis=1)
        for key in sorted(k for k in a if k.startswith("scores_")):
            pick = planner_choice(a[key], probs)
            res["chosen"][key.removeprefix("scores_")] = nav_metrics(_pick(wp, pick), gt, sp)
            res["leaves_top1"][key.removeprefix("scores_")] = float((pick != top1).mean())
        res["planner"] = res["chosen"][meta["planner_scorer"]]
        # K sweep (Fig. 5, offline): the planner choosing among the k most probable candidates.
        key = f"scores_{meta['planner_scorer']}"
        res["k_sweep"] = {int(k): nav_metrics(_pick(wp, planner_choice(a[key], probs, k)), gt, sp) for k in range(1, wp.shape[1] + 1)}
        # The best candidate in hindsight bounds what any planner can reach.
        best = np.argmin(metrics.ate(wp, np.broadcast_to(gt[:, None], wp.shape)), axis=1)
        res["oracle"] = nav_metrics(_pick(wp, best), gt, sp)
    if meta["has_world_model"]:
        fut, fs = a["future"], a["foresight"]
        copy = np.broadcast_to(a["obs"][:, None], fut.shape)
        res["foresight"] = {
            "psnr_per_step": [metrics.finite_mean(metrics.psnr(fs[:, k], fut[:, k])) for k in range(fut.shape[1])],
            "ssim_per_step": [float(metrics.ssim(fs[:, k], fut[:, k]).mean()) for k in range(fut.shape[1])],
            "copy_psnr_per_step": [metrics.finite_mean(metrics.psnr(copy[:, k], fut[:, k])) for k in range(fut.shape[1])],
            "copy_ssim_per_step": [float(metrics.ssim(copy[:, k], fut[:, k]).mean()) for k in range(fut.shape[1])],
        }
        f = res["foresight"]
        f["psnr"] = float(np.mean(f["psnr_per_step"]))
        f["ssim"] = float(np.mean(f["ssim_per_step"]))
        f["copy_psnr"] = float(np.mean(f["copy_psnr_per_step"]))
        f["copy_ssim"] = float(np.mean(f["copy_ssim_per_step"]))
    return res
