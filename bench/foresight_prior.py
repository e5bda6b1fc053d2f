"""Foresight against the geometry (issue 13): what the world model adds to a depth warp.

    python bench/foresight_prior.py --ckpt navwm=checkpoints/navwm navwm_no_reasoning=checkpoints/navwm_no_reasoning \
        [--samples 64] [--euler 1 2 4] [--out runs/bench/foresight_prior.json]

On the seen and unseen test samples of navwm-eval (same samples, same seeds: evenly spaced, goal
shown), for t+1..t+N, PSNR / SSIM against the real future frame and the sharpness ratio (image-
gradient energy of the predictions / of the real frames, navwm.eval.metrics.sharpness_ratio) of:

    copy              the current frame, unchanged
    warp_recorded     the current frame forward-warped by its RECORDED depth (full resolution) to the
                      recorded future pose, holes pull-push filled: the geometry's ceiling
    warp_pred:<name>  the same warp by the depth <name>'s world reasoning predicts for the current
                      frame (its reasoning map, up-sampled), no learning
    warp_refined:<name>  with a depth refiner in <name>'s folder (depth_refiner/): the warp by its
                      depth (world reasoning's map refined at the frame's resolution), the prior's
    <name>            the world model of <name> conditioned on the recorded path: the frames a user
                      sees (composited with the warp where the checkpoint's world_model.composite)
    <name>:decoded    the decoded CDiT latents alone (equal to <name> without compositing)
    <name>:unrefined  with a frame refiner in <name>'s folder (frame_refiner/): the composite before it

`--euler` sweeps the sampler's Euler steps of every checkpoint (rows <name>@<steps>).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchutil import named_folders


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", nargs="+", required=True,
                   help="NAME=FOLDER checkpoints; NAME=FOLDER@bfloat16 runs that one at bfloat16 (Predictor precision)")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--groups", default="seen,unseen")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--euler", type=int, nargs="*", default=[], help="Euler step counts (default: each checkpoint's own)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    a = p.parse_args()
    import torch

    from navwm.data.dataset import NavSampleDataset
    from navwm.eval import metrics
    from navwm.eval.offline import OfflineConfig, _u8, group_datasets
    from navwm.inference import PRECISIONS, Predictor
    from navwm.model.warp import depth_with_sky, warp_image

    torch.set_num_threads(a.threads)
    preds = {}
    for name, folder in named_folders(a.ckpt, "bench/foresight_prior.py"):
        precision = "float32"
        if "@" in folder and folder.rsplit("@", 1)[1] in PRECISIONS:
            folder, precision = folder.rsplit("@", 1)
        preds[name] = Predictor.from_pretrained(folder, precision=precision)
    first = next(iter(preds.values())).cfg
    m, n, size = first.frames.context, first.frames.horizon, first.frames.image_size
    results: dict = {}
    for group in a.groups.split(","):
        names = group_datasets(a.data, group)
        if not names:
            raise SystemExit(f"bench/foresight_prior.py: {a.data} has no {group} dataset with a test split")
        ds = NavSampleDataset(a.data, "test", datasets=names, context=m, horizon=n, goal_offset=OfflineConfig().goal_offset,
                              goal_mask_prob=0.0, image_size=size, seed=a.seed)  # fmt: skip
        idx = np.unique(np.linspace(0, len(ds) - 1, min(a.samples, len(ds))).round().astype(int))
        rows: dict[str, list] = {}
        real = []
        t0 = time.perf_counter()
        for i in idx:
            item = ds[int(i)]
            fut, obs = _u8(item["future"]), _u8(item["obs"])  # (N, S, S, 3), (S, S, 3)
            real.append(fut)
            sp = float(item["spacing"])
            rel = item["waypoints"] * torch.tensor([sp, sp, 1.0])  # (N, 3) metres
            obs_t = item["obs"][None].expand(n, -1, -1, -1)
            rows.setdefault("copy", []).append(np.broadcast_to(obs, fut.shape))
            if bool(item["has_depth"]):
                d = depth_with_sky(item["obs_depth"][None], no_hit_is_sky=True).expand(n, -1, -1)
                rows.setdefault("warp_recorded", []).append(_u8(warp_image(obs_t, d, rel, next(iter(preds.values())).model.intrinsics).warped))
            for name, pr in preds.items():
                model = pr.model
                with torch.no_grad():
                    enc = pr.encode(item["context"], item["obs"], item["goal"])
                    if model.reasoning is not None and model.config.reasoning.current_frame:
                        if enc.prior_depth is not None:
                            d = enc.prior_depth
                        else:
                            with pr.autocast():
                                d = model.predicted_prior_depth(enc.world).float()
                        rows.setdefault(f"warp_pred:{name}", []).append(_u8(warp_image(obs_t, d.expand(n, -1, -1), rel, model.intrinsics).warped))
                        if enc.warp_depth is not None:  # a depth refiner is attached: the depth the prior warps by
                            rows.setdefault(f"warp_refined:{name}", []).append(
                                _u8(warp_image(obs_t, enc.warp_depth.float().expand(n, -1, -1), rel, model.intrinsics).warped))
                    if model.world_model is None:
                        continue
                    wp = item["waypoints"][None, None]  # (1, 1, N, 3)
                    for steps in a.euler or [model.config.world_model.sample_steps]:
                        tag = name if not a.euler else f"{name}@{steps}"
                        gen = torch.Generator().manual_seed(a.seed + int(i))  # navwm-eval's seeds
                        lat, prior = pr.imagine_latents(enc, wp, sp, steps=steps, generator=gen)
                        shown, decoded, _, unrefined = pr.render_imagined_parts(lat[0, 0], prior)
                        rows.setdefault(tag, []).append(shown)
                        if unrefined is not None:  # the composite before the frame refiner
                            rows.setdefault(f"{tag}:unrefined", []).append(unrefined)
                        if model.config.world_model.composite:
                            rows.setdefault(f"{tag}:decoded", []).append(decoded)
        real_a = np.stack(real)  # (S, N, H, W, 3)
        out = {}
        for key, frames in rows.items():
            f = np.stack(frames)
            r = real_a if len(f) == len(real_a) else None
            if r is None:
                continue
            out[key] = {
                "psnr": [float(np.mean(metrics.psnr(f[:, k], r[:, k]))) for k in range(n)],
                "ssim": [float(np.mean(metrics.ssim(f[:, k], r[:, k]))) for k in range(n)],
                "sharpness": [metrics.sharpness_ratio(f[:, k], r[:, k]) for k in range(n)],
            }
        results[group] = {"samples": int(len(idx)), "rows": out, "seconds": time.perf_counter() - t0}
        print(f"\n{group} test samples: {len(idx)} ({', '.join(names)})")
        print(f"{'':28s} " + "  ".join(f"{'PSNR t+' + str(k + 1):>10s}" for k in range(n)) + "  " +
              "  ".join(f"{'SSIM t+' + str(k + 1):>10s}" for k in range(n)) + f"  {'sharp t+' + str(n):>10s}")  # fmt: skip
        for key, v in out.items():
            print(f"{key:28s} " + "  ".join(f"{x:10.2f}" for x in v["psnr"]) + "  " + "  ".join(f"{x:10.3f}" for x in v["ssim"])
                  + f"  {v['sharpness'][-1]:10.2f}")  # fmt: skip
        copy4 = out["copy"]["psnr"][-1]
        for key, v in out.items():
            if key != "copy":
                print(f"  {key}: t+{n} PSNR {v['psnr'][-1] - copy4:+.2f} dB over copying")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(results, indent=1))
        print(f"\nbench/foresight_prior.py: -> {a.out}")


if __name__ == "__main__":
    main()
