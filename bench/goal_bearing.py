"""Does a goal reading know where the goal is, or does it say "ahead"? (issue 14)

    python bench/goal_bearing.py --ckpt checkpoints/navwm [runs/other_ckpt ...] [--reader DIR] [--pairs 400]

The closed loop steers by the bearing of the goal estimate (bench/goal_oracle.py: the true bearing
at the model's range reaches the true pose's SR, the model's bearing at the true range the model's),
and along the rollouts most goals stand off the heading. Route pairs (frame t, goal t + o on one
recorded route) mostly have the goal straight ahead, so a reading that always answers "ahead" scores
well on them. This probe measures the reading where the loop needs it: the frame is rendered from a
pose beside route frame t of a TEST trajectory (navwm.train.views: position N(0, 0.6 m), heading the
route's plus N(0, 30 deg) or any), the goal is route frame t + o (o ~ U{4..60}, the episodes' band), and
per band of the goal's true bearing b (degrees off the heading; goals at least 1 m away) it prints

    median |error|    of the read bearing, degrees
    toward            median of the read bearing signed toward the truth (sign(b) * read): a reading
                      that knows the goal's side and size reads about |b|; "ahead" reads 0
    wrong side        share of readings on the other side of the heading
    slope             least squares of read on true bearing over |b| < 45 degrees: 1 = calibrated,
                      0 = "ahead" whatever the goal

for the seen families' and the unseen forest's test trajectories, the same pairs for every reading.
Readings: each --ckpt's Predictor.estimate_goal path (its critic's pose head, or its goal_reader/),
and --reader DIR (a goal reader attached to the first checkpoint).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

BANDS = ((0, 15), (15, 30), (30, 45), (45, 90), (90, 181))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", nargs="+", default=["checkpoints/navwm"])
    p.add_argument("--reader", default=None, help="a goal-reader folder, read beside the checkpoints (attached to the first)")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--pairs", type=int, default=400, help="view pairs per group (seen, unseen)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"))
    a = p.parse_args()

    import torch

    from navwm.data.gnm import GNMRoot, read_frame
    from navwm.geometry import to_local
    from navwm.inference import Predictor, default_precision
    from navwm.model.goal_reader import GoalReader
    from navwm.train.views import render_off_route

    torch.set_num_threads(1)
    try:
        gnm = GNMRoot(a.data)
        preds = {c: Predictor.from_pretrained(c, precision=a.precision or default_precision()) for c in a.ckpt}
        reader = GoalReader.from_pretrained(a.reader) if a.reader else None
    except (ValueError, OSError, RuntimeError) as e:
        raise SystemExit(f"bench/goal_bearing.py: error: {e}") from None
    for name, pr in preds.items():
        if not pr.has_goal_estimate:
            raise SystemExit(f"bench/goal_bearing.py: error: {name} has no goal estimate (no goal head, goal reader or critic pose head)")
    rng = np.random.default_rng(a.seed)
    for group in ("seen", "unseen"):
        t0 = time.perf_counter()
        trajs = []
        for ds in gnm.datasets:
            if (group == "unseen") != ("forest" in ds) or not (gnm.splits_dir / ds / "test" / "traj_names.txt").is_file():
                continue
            trajs += [gnm.load_trajectory(ds, n) for n in gnm.traj_names(ds, "test")]
        trajs = [tr for tr in trajs if len(tr) > 8]
        if not trajs:
            print(f"{group}: no test trajectory")
            continue
        per = max(1, int(math.ceil(a.pairs / len(trajs))))
        views = render_off_route(trajs, per, rng, next(iter(preds.values())).cfg.frames.image_size)
        pick = rng.permutation(len(views))[: a.pairs]
        true_b, goals, frames = [], [], []
        for v in pick:
            tr = trajs[views.traj[v]]
            t = int(views.t[v])
            g = min(len(tr) - 1, t + int(rng.integers(4, 61)))
            xy, _ = to_local(tr.position[g][None], tr.yaw[g][None], views.pose[v, :2], float(views.pose[v, 2]))
            if np.hypot(*xy[0]) < 1.0:
                continue
            true_b.append(math.degrees(math.atan2(xy[0, 1], xy[0, 0])))
            goals.append(read_frame(tr.frames[g]))
            frames.append(views.frames[v])
        true_b = np.array(true_b)
        readings = {}
        for name, pr in preds.items():
            readings[name] = _read(pr, frames, goals, None)
        if reader is not None:
            first = next(iter(preds.values()))
            readings[f"reader={a.reader}"] = _read(first, frames, goals, reader)
        print(f"{group}: {len(true_b)} view pairs from {len(trajs)} test trajectories ({time.perf_counter() - t0:.0f} s)")
        for name, read in readings.items():
            err = np.abs((read - true_b + 180.0) % 360.0 - 180.0)
            near = np.abs(true_b) < 45
            slope = float(np.sum(read[near] * true_b[near]) / max(np.sum(true_b[near] ** 2), 1e-9))
            cells = []
            for lo, hi in BANDS:
                m = (np.abs(true_b) >= lo) & (np.abs(true_b) < hi)
                if m.any():
                    toward = np.sign(true_b[m]) * read[m]
                    cells.append(f"{lo}-{hi}: {np.median(err[m]):4.0f} / {np.median(toward):+4.0f} / {np.mean(toward < 0):.2f} (n {m.sum()})")
            print(f"  {name}: slope {slope:+.2f}  | " + " | ".join(cells))
        print("  (per band of |true bearing|, degrees: median |error| / median reading toward the truth / wrong side)")


def _read(pr, frames, goals, reader) -> np.ndarray:
    """Read bearing (degrees) of each pair through the predictor's goal estimate (or `reader` attached)."""
    kept = pr.goal_reader
    if reader is not None:
        pr.attach_goal_reader(reader)
    try:
        out = []
        for f, g in zip(frames, goals):
            m = pr.cfg.frames.context
            enc = pr.encode(np.stack([f] * m) if m else np.zeros((0, *f.shape), np.uint8), f, g)
            est = pr.estimate_goal(enc, g)
            out.append(math.degrees(math.atan2(est[1], est[0])))
        return np.array(out)
    finally:
        pr.attach_goal_reader(kept)


if __name__ == "__main__":
    main()
