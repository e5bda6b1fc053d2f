"""Foresight quality against training steps (or Euler steps): how far more training would go.

    python bench/foresight_steps.py --ckpt runs/recipe/navwm/stage1/step400 runs/recipe/navwm/stage1/step800 \
        runs/recipe/navwm/stage1/final checkpoints/navwm [--group seen] [--samples 64] [--euler 4]

For each checkpoint: the world model imagines the N future frames of evenly spaced test samples
conditioned on the *recorded* trajectory (exactly like navwm-eval's foresight columns: same
samples, same seeds), and the script prints PSNR / SSIM per horizon step next to copying the
current frame. Run on a run's EMA snapshots it shows whether foresight is still improving with
training; `--euler 1 2 4 8` instead sweeps the sampler's step count of one checkpoint.
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", nargs="+", required=True, help="checkpoint folders (navwm-export or a run's step<N> / final)")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--group", default="seen", choices=("seen", "unseen"))
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--euler", type=int, nargs="*", default=[], help="Euler step counts to sweep (default: each checkpoint's own)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    import torch

    from navwm.data.dataset import NavSampleDataset
    from navwm.eval import metrics
    from navwm.eval.offline import OfflineConfig, _u8, group_datasets
    from navwm.inference import Predictor

    torch.set_num_threads(a.threads)
    names = group_datasets(a.data, a.group)
    if not names:
        raise SystemExit(f"bench/foresight_steps.py: {a.data} has no {a.group} dataset with a test split")
    rows = []
    for ck in a.ckpt:
        pred = Predictor.from_pretrained(ck)
        if pred.model.world_model is None:
            raise SystemExit(f"bench/foresight_steps.py: {ck} has no world model")
        mc = pred.cfg
        ds = NavSampleDataset(a.data, "test", datasets=names, context=mc.frames.context, horizon=mc.frames.horizon,
                              goal_offset=OfflineConfig().goal_offset, goal_mask_prob=0.0, image_size=mc.frames.image_size, seed=a.seed)  # fmt: skip
        idx = np.unique(np.linspace(0, len(ds) - 1, min(a.samples, len(ds))).round().astype(int))
        for steps in a.euler or [mc.world_model.sample_steps]:
            psnr, ssim, copy_psnr, copy_ssim = [], [], [], []
            for i in idx:
                item = ds[int(i)]
                with torch.no_grad():
                    enc = pred.encode(item["context"], item["obs"], item["goal"])
                    gen = torch.Generator(device=pred.device).manual_seed(a.seed + int(i))  # navwm-eval's seeds
                    wp = item["waypoints"].to(pred.device)[None, None]  # (1, 1, N, 3)
                    frames = pred.imagine_frames(enc, wp, float(item["spacing"]), steps=steps, generator=gen)[1][0]  # (N, H, W, 3) uint8
                fut, obs = _u8(item["future"]), _u8(item["obs"])
                copy = np.broadcast_to(obs, fut.shape)
                psnr.append(metrics.psnr(frames, fut))
                ssim.append(metrics.ssim(frames, fut))
                copy_psnr.append(metrics.psnr(copy, fut))
                copy_ssim.append(metrics.ssim(copy, fut))
            rows.append((ck, steps, len(idx), *(np.mean(np.stack(v), 0) for v in (psnr, ssim, copy_psnr, copy_ssim))))
    n = len(rows[0][3])
    print(f"foresight on the {a.group} test split of {a.data} (recorded trajectories as actions), PSNR dB / SSIM per step t+1..t+{n}")
    print("| checkpoint | Euler steps | samples | " + " | ".join(f"t+{j + 1}" for j in range(n)) + " | gain over copy at t+" + f"{n} |")
    print("|:---|---:|---:|" + "---:|" * (n + 1))
    for ck, steps, s, ps, ss, cps, css in rows:
        cells = " | ".join(f"{ps[j]:.2f} / {ss[j]:.3f}" for j in range(n))
        print(f"| {ck} | {steps} | {s} | {cells} | {ps[-1] - cps[-1]:+.2f} dB |")
    _, _, s, _, _, cps, css = rows[0]
    print(f"| copy current frame | - | {s} | " + " | ".join(f"{cps[j]:.2f} / {css[j]:.3f}" for j in range(n)) + " | - |")


if __name__ == "__main__":
    main()
