"""The VAE's reconstruction quality on the frames the foresight tables score: the ceiling any
imagined frame can reach (the world model imagines latents; the VAE decodes them).

    python bench/vae_ceiling.py --ckpt checkpoints/navwm --predictions runs/eval_report/predictions/navwm.npz [...more npz]

Reads the real future frames of `navwm-eval` prediction files, encodes and decodes them with the
checkpoint's VAE, and prints PSNR / SSIM of the reconstruction against the real frames.
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", default="checkpoints/navwm")
    p.add_argument("--predictions", nargs="+", required=True, help="predictions npz files written by navwm-eval")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    import torch

    from navwm.eval import metrics
    from navwm.eval.offline import load_predictions
    from navwm.inference import Predictor

    torch.set_num_threads(a.threads)
    pred = Predictor.from_pretrained(a.ckpt)
    for f in a.predictions:
        meta, arr = load_predictions(f)
        fut = arr["future"]
        flat = fut.reshape(-1, *fut.shape[2:])
        rec = np.concatenate([pred.decode_latents(pred.encode_images(flat[i : i + 64])) for i in range(0, len(flat), 64)])
        print(f"{f} ({meta.get('group', 'seen')}, {len(flat)} frames): VAE reconstruction PSNR "
              f"{metrics.finite_mean(metrics.psnr(rec, flat)):.2f} dB, SSIM {float(np.mean(metrics.ssim(rec, flat))):.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
