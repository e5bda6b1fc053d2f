"""How the depth warp resamples the current frame, and where the sharpness it buys goes (issue 13).

    python bench/warp_resample.py [--ckpt checkpoints/navwm] [--groups val,seen,unseen] [--samples 64] [--out F.json]

For evenly spaced samples of each group ("val": the validation carve of the TRAINING scenes, where
a choice is made; "seen" / "unseen": the test split), the current frame is warped to the recorded
t+1..t+4 poses, holes pull-push filled, by the recorded depth ("rec:"), by the depth the
checkpoint's world reasoning predicts ("pred:") and, with a depth refiner in the checkpoint's folder,
by its refined depth ("ref:"), with each resampling of navwm.model.warp:

    bicubic            torch's bicubic (the shipped world model's)
    lanczos            Lanczos-3
    bicubic_depth      bicubic with depth-aware taps (tolerance 0.1); "+g": world reasoning's coarse
    lanczos_depth      depth up-sampled by the frame's colours first (guided_upsample_depth)
    unsharp            bicubic, then an unsharp mask (sigma 0.7 px, amount 0.3): a sharpening
                       filter, the reference for "gradient energy added where the real frame has none"

Printed per row at t+4: PSNR (t+1..t+4), SSIM, the sharpness ratio (navwm.eval.metrics), the
correlation of gradient magnitudes with the real frame's (mean over frames: are the edges where the
real ones are?), and the gradient energy the row adds over its bicubic baseline on the real frame's
edge pixels (its top 20 % of gradient magnitude) and off them, as shares of the real frames' energy.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROWS = [("bicubic", "bicubic", False), ("lanczos", "lanczos", False), ("bicubic_depth", "bicubic_depth", False),
        ("bicubic_depth+g", "bicubic_depth", True), ("lanczos_depth+g", "lanczos_depth", True), ("unsharp", "bicubic", False)]


def _grad2(frames: np.ndarray) -> np.ndarray:
    g = frames.astype(np.float64).mean(-1) / 255.0
    gy, gx = np.gradient(g, axis=(-2, -1))
    return gx**2 + gy**2


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--groups", default="val,seen,unseen")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--out", default=None)
    a = p.parse_args()
    import cv2
    import torch

    from navwm.data.dataset import NavSampleDataset
    from navwm.eval import metrics
    from navwm.eval.offline import OfflineConfig, _u8, group_datasets
    from navwm.inference import Predictor
    from navwm.model.warp import depth_with_sky, warp_image

    from benchutil import held_out

    torch.set_num_threads(1)
    pr = Predictor.from_pretrained(a.ckpt, precision="float32")
    m, n, size = pr.cfg.frames.context, pr.cfg.frames.horizon, pr.cfg.frames.image_size
    kw = dict(context=m, horizon=n, goal_offset=OfflineConfig().goal_offset, goal_mask_prob=0.0, image_size=size, seed=0)
    results = {}
    for group in a.groups.split(","):
        if group == "val":
            held = held_out(a.data)
            ds = NavSampleDataset(a.data, "train", datasets=sorted({d for d, _ in held}), **kw)
            pool = np.array([k for k in range(len(ds)) if ds.entry(k)[:2] in held])
        elif group in ("seen", "unseen"):
            ds = NavSampleDataset(a.data, "test", datasets=group_datasets(a.data, group), **kw)
            pool = np.arange(len(ds))
        else:
            raise SystemExit(f"bench/warp_resample.py: group must be val, seen or unseen, got {group!r}")
        if len(pool) == 0:
            raise SystemExit(f"bench/warp_resample.py: {a.data} has no {group} sample")
        idx = pool[np.unique(np.linspace(0, len(pool) - 1, min(a.samples, len(pool))).round().astype(int))]
        frames: dict[str, list] = {}
        real = []
        for i in idx:
            item = ds[int(i)]
            real.append(_u8(item["future"]))
            sp = float(item["spacing"])
            rel = item["waypoints"] * torch.tensor([sp, sp, 1.0])  # (N, 3) metres
            obs = item["obs"][None].expand(n, -1, -1, -1)
            with torch.no_grad():
                enc = pr.encode(item["context"], item["obs"], item["goal"])
                pred = enc.prior_depth if enc.prior_depth is not None else pr.model.predicted_prior_depth(enc.world).float()
            depths = {"pred": pred.expand(n, -1, -1)}
            if enc.warp_depth is not None:  # the checkpoint's depth refiner (depth_refiner/)
                depths["ref"] = enc.warp_depth.float().expand(n, -1, -1)
            if bool(item["has_depth"]):
                depths["rec"] = depth_with_sky(item["obs_depth"][None], no_hit_is_sky=True).expand(n, -1, -1)
            for dname, d in depths.items():
                for tag, mode, guided in ROWS:
                    if guided and dname != "pred":
                        continue  # the recorded and refined depths are at the frame's resolution
                    f = _u8(warp_image(obs, d, rel, pr.model.intrinsics, mode=mode, guided=guided).warped)  # (N, H, W, 3)
                    if tag == "unsharp":
                        ff = f.astype(np.float32)
                        blur = np.stack([cv2.GaussianBlur(x, (0, 0), 0.7) for x in ff])
                        f = np.clip(ff + 0.3 * (ff - blur), 0, 255).round().astype(np.uint8)
                    frames.setdefault(f"{dname}:{tag}", []).append(f)
        r = np.stack(real)  # (S, N, H, W, 3)
        e_real = _grad2(r[:, -1])
        edge = e_real > np.quantile(e_real, 0.8, axis=(1, 2), keepdims=True)
        out = {}
        for key, fl in frames.items():
            f = np.stack(fl)
            if len(f) != len(r):
                continue
            e = _grad2(f[:, -1])
            base = _grad2(np.stack(frames[key.split(":")[0] + ":bicubic"])[:, -1])
            corr = [np.corrcoef(np.sqrt(x).ravel(), np.sqrt(y).ravel())[0, 1] for x, y in zip(e, e_real)]
            out[key] = {
                "psnr": [float(np.mean(metrics.psnr(f[:, k], r[:, k]))) for k in range(n)],
                "ssim4": float(np.mean(metrics.ssim(f[:, -1], r[:, -1]))),
                "sharpness4": metrics.sharpness_ratio(f[:, -1], r[:, -1]),
                "gradient_correlation4": float(np.nanmean(corr)),
                "added_on_edges": float(((e - base) * edge).sum() / e_real.sum()),
                "added_off_edges": float(((e - base) * ~edge).sum() / e_real.sum()),
            }
        results[group] = {"samples": int(len(idx)), "rows": out}
        print(f"\n{group}: {len(idx)} samples, t+{n} (PSNR t+1..t+{n})")
        print(f"{'':22s} {'PSNR':>27s} {'SSIM':>6s} {'sharp':>6s} {'gcorr':>6s} {'+on':>7s} {'+off':>7s}")
        for key, v in out.items():
            print(f"{key:22s} " + " ".join(f"{x:6.2f}" for x in v["psnr"]) + f" {v['ssim4']:6.3f} {v['sharpness4']:6.3f} "
                  f"{v['gradient_correlation4']:6.3f} {v['added_on_edges']:+7.3f} {v['added_off_edges']:+7.3f}", flush=True)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(a.out).with_suffix(".tmp")
        tmp.write_text(json.dumps(results, indent=1))
        tmp.replace(a.out)
        print(f"\nbench/warp_resample.py: -> {a.out}")


if __name__ == "__main__":
    main()
