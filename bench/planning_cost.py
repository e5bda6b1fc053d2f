"""Planning cost of one decision against NWM's own CEM settings (issue 15).

    python bench/planning_cost.py [--checkpoint checkpoints/navwm] [--precision float32 bfloat16] [--threads 2]

On one seen test sample (context, current frame, goal), with the checkpoint's CDiT and Euler steps:

    foresight      NavWM's planner: K proposals x N frames imagined in one batch, scored
    cem            the project's CEM at its own settings (navwm.eval.planner.CEMConfig: S samples x
                   I iterations, end frame only)
    cem@nwm        NWM's planning settings: 120 samples x 3 repeats x 8 imagined steps per sample
                   (every intermediate frame imagined, as NWM's rollouts do), run through the same
                   CDiT and Euler steps; counted rather than run with --count-only

Each row: backbone calls, CDiT calls, CDiT frame evaluations (frames x Euler steps), wall ms
(median of --repeats), and the ratio of frame evaluations and wall time to foresight's.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import torch

NWM_SAMPLES, NWM_REPEATS, NWM_STEPS = 120, 3, 8


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--precision", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--count-only", action="store_true", help="count NWM's settings instead of running them")
    a = p.parse_args()
    torch.set_num_threads(a.threads)

    from navwm.data.dataset import NavSampleDataset
    from navwm.eval.offline import OfflineConfig, _u8, group_datasets
    from navwm.eval.planner import CEMConfig, PlanCost, cem_optimize, cem_plan, count_network_evals, plan
    from navwm.inference import Predictor

    preds = {pr: Predictor.from_pretrained(a.checkpoint, precision=pr) for pr in a.precision}
    cfg = next(iter(preds.values())).cfg
    ds = NavSampleDataset(a.data, "test", datasets=group_datasets(a.data, "seen"), context=cfg.frames.context, horizon=cfg.frames.horizon,
                          goal_offset=OfflineConfig().goal_offset, goal_mask_prob=0.0, image_size=cfg.frames.image_size, seed=0)  # fmt: skip
    item = ds[len(ds) // 2]
    ctx, obs, goal = _u8(item["context"]), _u8(item["obs"]), _u8(item["goal"])
    sp = float(item["spacing"])
    steps = cfg.world_model.sample_steps
    ccfg = CEMConfig()

    def nwm_cem(pd):
        """NWM's settings on our world model: every sample imagines all 8 frames of its rollout."""
        nwm = replace(ccfg, samples=NWM_SAMPLES, iterations=NWM_REPEATS, elites=min(ccfg.elites, NWM_SAMPLES - 1), horizon=NWM_STEPS)
        with count_network_evals(pd) as cost:
            enc = pd.encode(ctx, obs, goal)
            goal_lat = pd.encode_images(goal)[0]
            gen = torch.Generator().manual_seed(0)

            def score_fn(wp: np.ndarray) -> np.ndarray:
                lat, _ = pd.imagine_latents(enc, torch.as_tensor(wp, dtype=torch.float32)[None], sp, generator=gen)  # (1, S, 8, C, h, w)
                cost.frames_imagined += int(np.prod(wp.shape[:2]))
                return -((lat[0, :, -1] - goal_lat) ** 2).flatten(1).mean(1).numpy()  # NWM: distance of the last frame to the goal

            cem_optimize(score_fn, NWM_STEPS, nwm)
        return cost

    rows = {}
    for pr, pd in preds.items():
        runs = {"foresight": lambda pd=pd: plan(pd, ctx, obs, goal, sp).cost,
                "cem": lambda pd=pd: cem_plan(pd, ctx, obs, goal, sp, ccfg).cost}
        if not a.count_only:
            runs["cem@nwm"] = lambda pd=pd: nwm_cem(pd)
        for label, fn in runs.items():
            fn()  # warm-up
            costs = [fn() for _ in range(a.repeats)]
            c = costs[-1]
            c.wall_ms = float(np.median([x.wall_ms for x in costs]))
            rows[(pr, label)] = c
        if a.count_only:
            f = rows[(pr, "foresight")]
            per_frame = f.wall_ms / max(1, f.cdit_frames)  # scaled from foresight's per-frame cost
            frames = NWM_SAMPLES * NWM_REPEATS * NWM_STEPS
            rows[(pr, "cem@nwm (counted)")] = PlanCost(encoder_calls=1, encoder_rows=1, cdit_calls=NWM_REPEATS * steps,
                                                      cdit_frames=frames * steps, frames_imagined=frames, wall_ms=per_frame * frames * steps)  # fmt: skip

    print(f"{a.checkpoint}: {steps} Euler step(s); CEM {ccfg.samples} samples x {ccfg.iterations} iterations (end frame); "
          f"NWM {NWM_SAMPLES} x {NWM_REPEATS} x {NWM_STEPS}; {a.threads} threads; median of {a.repeats}")  # fmt: skip
    print(f"{'precision':9s} {'planner':20s} {'backbone':>8s} {'CDiT calls':>10s} {'CDiT frames':>11s} {'wall ms':>9s} {'frames / foresight':>18s} {'wall / foresight':>16s}")
    for (pr, label), c in rows.items():
        f = rows[(pr, "foresight")]
        print(f"{pr:9s} {label:20s} {c.encoder_calls:8d} {c.cdit_calls:10d} {c.cdit_frames:11d} {c.wall_ms:9.1f} "
              f"{c.cdit_frames / max(1, f.cdit_frames):17.1f}x {c.wall_ms / f.wall_ms:15.1f}x")  # fmt: skip


if __name__ == "__main__":
    main()
