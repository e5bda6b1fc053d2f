"""The frame refiner's picture for docs/results.md (issue 13): real t+4 | shown without it | with it.

    python bench/frame_refiner_picture.py --ckpt checkpoints/navwm --out docs/results/frame_refiner.png [--seen 3 --unseen 2]

Rows are evenly spaced test samples of the seen families, then of the unseen forest (navwm-eval's
samples and seeds, the recorded path); columns: the current frame, the real frame at t+1, the shown frame
at t+1 without the refiner, with it, then the same three at t+4. Upscaled 3x nearest so each model pixel
stays a block.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--out", default="docs/results/frame_refiner.png")
    p.add_argument("--seen", type=int, default=3)
    p.add_argument("--unseen", type=int, default=2)
    p.add_argument("--pool", type=int, default=64, help="pick the rows evenly among this many evenly spaced test samples")
    a = p.parse_args()
    import cv2
    import torch

    from navwm.eval.offline import _u8
    from navwm.inference import Predictor
    from navwm.train.depth_refiner import refiner_samples

    torch.set_num_threads(1)
    pr = Predictor.from_pretrained(a.ckpt, precision="float32")
    if pr.frame_refiner is None:
        raise SystemExit(f"bench/frame_refiner_picture.py: {a.ckpt} has no frame_refiner/ folder")
    rows = []
    for group, count in (("seen", a.seen), ("unseen", a.unseen)):
        ds, pool = refiner_samples(a.data, group, pr.cfg.frames)
        picked = pool[np.unique(np.linspace(0, len(pool) - 1, min(a.pool, len(pool))).round().astype(int))]
        for i in picked[np.linspace(0, len(picked) - 1, count).round().astype(int)]:
            item = ds[int(i)]
            enc = pr.encode(item["context"], item["obs"], item["goal"])
            gen = torch.Generator().manual_seed(int(i))  # navwm-eval's seeds (seed 0 + sample index)
            lat, prior = pr.imagine_latents(enc, item["waypoints"][None, None], float(item["spacing"]), generator=gen)
            with_ref, _, _, without = pr.render_imagined_parts(lat[0, 0], prior)
            real = _u8(item["future"])
            tiles = [_u8(item["obs"]), real[0], without[0], with_ref[0], real[-1], without[-1], with_ref[-1]]
            rows.append(np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=255) for t in tiles], 1))
    img = np.repeat(np.repeat(np.concatenate(rows, 0), 3, 0), 3, 1)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.png")
    cv2.imwrite(str(tmp), img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    tmp.replace(out)
    print(f"bench/frame_refiner_picture.py: {len(rows)} rows -> {out}")


if __name__ == "__main__":
    main()
