"""What the depth and frame refiners and the depth-aware resampling cost in one plan (issue 13 against issue 15's budget).

    python bench/refiner_cost.py [--checkpoint checkpoints/navwm] [--threads 2] [--precision bfloat16] [--rounds 19]

`Predictor.predict` (K x N imagined frames, decoded, reasoned: bench/model.py's "plan one observation") on one
seen test sample, for four configs alternating in one process: no refiner and bicubic (the config before the
eighteenth stop), the checkpoint's depth refiner with bicubic (the eighteenth stop's), with the frame refiner as
well (shipped since the nineteenth stop, when the folder has one), and the depth refiner with the depth-aware
resampling (world_model.resample "bicubic_depth"). Prints medians (the first 3 rounds dropped) and the ratio to
the first; compare ratios, not milliseconds, on a shared machine.
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--precision", default="bfloat16", choices=("float32", "bfloat16"))
    p.add_argument("--rounds", type=int, default=19)
    a = p.parse_args()
    import torch

    from navwm.data.dataset import NavSampleDataset
    from navwm.eval.offline import OfflineConfig, group_datasets
    from navwm.inference import Predictor

    torch.set_num_threads(a.threads)
    pr = Predictor.from_pretrained(a.checkpoint, precision=a.precision)
    ref, fref = pr.model.depth_refiner, pr.frame_refiner
    if ref is None:
        raise SystemExit(f"bench/refiner_cost.py: {a.checkpoint} has no depth_refiner/ folder")
    wm = pr.model.config.world_model
    fc = pr.cfg.frames
    ds = NavSampleDataset(a.data, "test", datasets=group_datasets(a.data, "seen"), context=fc.context, horizon=fc.horizon,
                          goal_offset=OfflineConfig().goal_offset, goal_mask_prob=0.0, image_size=fc.image_size, seed=0)  # fmt: skip
    item = ds[min(100, len(ds) - 1)]
    cfgs = {"no refiner, bicubic (before)": (None, "bicubic", None), "depth refiner, bicubic": (ref, "bicubic", None),
            "depth refiner, bicubic_depth": (ref, "bicubic_depth", None)}  # fmt: skip
    if fref is not None:
        cfgs["depth + frame refiner (shipped)"] = (ref, "bicubic", fref)
    times: dict[str, list[float]] = {k: [] for k in cfgs}
    for _ in range(a.rounds):
        for k, (r, mode, fr) in cfgs.items():
            pr.model.attach_depth_refiner(r)
            pr.attach_frame_refiner(fr)
            wm.resample = mode
            t0 = time.perf_counter()
            pr.predict(item["context"], item["obs"], item["goal"])
            times[k].append(time.perf_counter() - t0)
    base = statistics.median(times[next(iter(cfgs))][3:])
    print(f"plan one observation, {a.threads} threads, {a.precision}, medians of {a.rounds - 3}:")
    for k, v in times.items():
        m = statistics.median(v[3:])
        print(f"  {k:30s} {m * 1000:6.0f} ms  x{m / base:.3f}")


if __name__ == "__main__":
    main()
