"""Does the critic know when its goal reading is any good? (issue 14)

    python bench/goal_oracle.py --ckpt checkpoints/navwm --reading model --record-states S.npz ...
    python bench/goal_recognition.py S.npz [S2.npz ...] [--ckpt checkpoints/navwm] [--json F]

Reads the decision states a closed loop visited (`bench/goal_oracle.py --record-states`: dataset,
trajectory, goal frame and world pose per decision), renders each state's frame again, and reads the
goal against it with the checkpoint's critic, beside the goal's true relation to the robot. Per file,
over the decisions whose goal is at least 1 m away, it prints

    by where the goal truly stands (navwm.eval.episodes.goal_visibility from the state's pose):
        in_view (inside the field of view, the straight line free), beside (free but outside the
        view), hidden (behind something): the median bearing error of the pose head, the median
        p_far (the critic's probability that the goal is not on the route ahead of the frame), the
        read / true range;
    AUC of -p_far for "in view": how well the critic's own p_far tells the readings that can be
        right from those that cannot;
    for p_far below each threshold (what `MemoryConfig.far_gate` would fuse): the share of decisions
        kept, the share of them in view, their median bearing error and the share off by > 45 degrees;
    for the recognised readings (p_far < 0.1) by their read range: the median true / read range and
        bearing error.

Measured on 2026-12-24 (docs/history.md, seventeenth stop), the shipped critic on its own validation and
test loops (`--near-goal 2`): AUC 0.82 / 0.82 / 0.74 (validation / test seen / the unseen forest); the
readings with p_far < 0.1 off by 7.0 / 14.6 / 29.1 degrees against 17.2 / 29.2 / 38.6 for all; goals read
within 1 m off by 67 / 74 / 58 degrees.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

THRESHOLDS = (0.1, 0.2, 0.3, 0.5)
RANGE_BINS = ((0, 1), (1, 2), (2, 3), (3, 4), (4, 6), (6, 99))  # read range, metres
CLASSES = ("in_view", "beside", "hidden")


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of `score` for the boolean labels `positive` (ties get the mean rank);
    nan when one class is empty."""
    score = np.asarray(score, np.float64)
    positive = np.asarray(positive, bool)
    n1, n0 = int(positive.sum()), int((~positive).sum())
    if not n1 or not n0:
        return float("nan")
    order = np.argsort(score, kind="stable")
    ranks = np.empty(len(score))
    ranks[order] = np.arange(1, len(score) + 1)
    for v in np.unique(score):  # ties: mean rank
        m = score == v
        ranks[m] = ranks[m].mean()
    return float((ranks[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def read_states(path: str, pr, gnm) -> dict[str, np.ndarray]:
    """The critic's reading of every recorded state of `path` and the truth beside it (module docstring)."""
    import torch

    from navwm.camera import CameraIntrinsics
    from navwm.data.gnm import read_frame
    from navwm.eval.episodes import goal_visibility
    from navwm.eval.rollout import scene_and_renderer
    from navwm.geometry import to_local
    from navwm.train.views import render_at

    with np.load(path, allow_pickle=False) as z:
        ds, names, goal, pose = (z[k] for k in ("dataset", "traj", "goal", "pose"))
    if not len(goal):
        raise ValueError(f"{path}: no recorded states")
    keys = sorted(set(zip(ds.tolist(), names.tolist())))
    index = {k: i for i, k in enumerate(keys)}
    trajs = [gnm.load_trajectory(d, n) for d, n in keys]
    ti = np.array([index[(d, n)] for d, n in zip(ds.tolist(), names.tolist())])
    size = pr.cfg.frames.image_size
    frames = render_at(trajs, ti, goal, pose, size).frames
    goals = np.stack([read_frame(trajs[j].frames[k]) for j, k in zip(ti, goal)])
    with torch.no_grad():
        z_obs = torch.cat([pr.encode_images(frames[i : i + 128]) for i in range(0, len(frames), 128)]).float()
        z_goal = torch.cat([pr.encode_images(goals[i : i + 128]) for i in range(0, len(goals), 128)]).float()
        out = pr.critic(z_obs, z_goal)
    p = out["pose"].numpy().astype(np.float64)
    p_far = torch.sigmoid(out["far_logit"]).numpy().astype(np.float64)
    spacing = np.array([float(gnm.spacing(d)) for d, _ in keys])[ti]
    scenes = {}
    vis, true_b, true_r = [], [], []
    for v, j in enumerate(ti):
        tr = trajs[j]
        if j not in scenes:
            scene, _ = scene_and_renderer(str(tr.meta["scene"]["family"]), int(tr.meta["scene"]["seed"]))
            scenes[j] = (scene, CameraIntrinsics.from_dict(tr.meta["camera"]))
        scene, intr = scenes[j]
        g = np.array([tr.position[goal[v], 0], tr.position[goal[v], 1], tr.yaw[goal[v]]])
        xy, _ = to_local(g[None, :2], g[None, 2], pose[v, :2], float(pose[v, 2]))
        true_b.append(math.degrees(math.atan2(xy[0, 1], xy[0, 0])))
        true_r.append(float(np.hypot(*xy[0])))
        vis.append(goal_visibility(pose[v], g, scene.occupancy, intr.hfov_deg))
    read_b = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    true_b = np.array(true_b)
    return {"visibility": np.array(vis), "true_bearing": true_b, "true_range": np.array(true_r), "read_bearing": read_b,
            "read_range": np.hypot(p[:, 0], p[:, 1]) * spacing, "p_far": p_far,
            "bearing_error": np.abs((read_b - true_b + 180.0) % 360.0 - 180.0)}  # fmt: skip


def summarize(r: dict[str, np.ndarray]) -> dict:
    """The module docstring's figures of one file's readings (goals at least 1 m away)."""
    m = r["true_range"] >= 1.0
    err, pf, vis = r["bearing_error"][m], r["p_far"][m], r["visibility"][m]
    ratio = r["true_range"][m] / np.maximum(r["read_range"][m], 1e-6)
    out = {"decisions": int(m.sum()), "median_error": float(np.median(err)) if m.any() else float("nan"), "classes": {},
           "auc_in_view": auc(-pf, vis == "in_view"), "gates": [], "recognised_by_range": []}  # fmt: skip
    for c in CLASSES:
        k = vis == c
        if k.any():
            out["classes"][c] = {"n": int(k.sum()), "error": float(np.median(err[k])), "p_far": float(np.median(pf[k])),
                                 "true_over_read": float(np.median(ratio[k]))}  # fmt: skip
    for t in THRESHOLDS:
        k = pf < t
        if k.any():
            out["gates"].append({"p_far_below": t, "kept": float(k.mean()), "in_view": float(np.mean(vis[k] == "in_view")),
                                 "error": float(np.median(err[k])), "off_45": float(np.mean(err[k] > 45))})  # fmt: skip
    rec = pf < THRESHOLDS[0]
    rr = r["read_range"][m]
    for lo, hi in RANGE_BINS:
        k = rec & (rr >= lo) & (rr < hi)
        if k.any():
            out["recognised_by_range"].append({"read_m": [lo, hi], "n": int(k.sum()), "true_over_read": float(np.median(ratio[k])),
                                               "error": float(np.median(err[k]))})  # fmt: skip
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("states", nargs="+", help="npz files of bench/goal_oracle.py --record-states")
    p.add_argument("--ckpt", default="checkpoints/navwm", help="a checkpoint folder with a critic (its VAE encodes the frames)")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"))
    p.add_argument("--json", default=None, help="write the figures here")
    a = p.parse_args()

    import torch

    from navwm.data.gnm import GNMRoot
    from navwm.inference import Predictor, default_precision

    torch.set_num_threads(1)
    try:
        pr = Predictor.from_pretrained(a.ckpt, precision=a.precision or default_precision())
        if pr.critic is None or not pr.critic.config.pose_head:
            raise ValueError(f"{a.ckpt}: no critic with a pose head (navwm-train-critic --pose-head)")
        gnm = GNMRoot(a.data)
        results = {path: summarize(read_states(path, pr, gnm)) for path in a.states}
    except (ValueError, OSError, KeyError) as e:
        raise SystemExit(f"bench/goal_recognition.py: error: {e}") from None
    for path, s in results.items():
        print(f"{path}: {s['decisions']} decisions with the goal >= 1 m away, bearing error {s['median_error']:.1f} deg (median); "
              f"AUC of -p_far for 'in view' {s['auc_in_view']:.3f}")  # fmt: skip
        for c, v in s["classes"].items():
            print(f"  {c:8s} n {v['n']:4d}  error {v['error']:6.1f} deg  p_far {v['p_far']:.2f}  true / read range {v['true_over_read']:.2f}")
        for g in s["gates"]:
            print(f"  p_far < {g['p_far_below']:.1f}: keeps {g['kept']:.2f} of the decisions, {g['in_view']:.2f} of them in view, "
                  f"error {g['error']:.1f} deg, {g['off_45']:.2f} off by > 45")  # fmt: skip
        for b in s["recognised_by_range"]:
            print(f"  recognised, read {b['read_m'][0]}-{b['read_m'][1]} m: n {b['n']:4d}  true / read range {b['true_over_read']:.2f}  "
                  f"error {b['error']:.1f} deg")  # fmt: skip
    if a.json:
        from pathlib import Path

        from navwm.data.gnm import atomic_write_text

        atomic_write_text(Path(a.json), json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
