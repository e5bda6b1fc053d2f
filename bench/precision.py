"""float32 against bfloat16 (CPU matrix units: AMX / AVX-512 BF16) for every part of NavWM (issue 15).

    python bench/precision.py [--checkpoint checkpoints/navwm] [--threads 2] [--repeats 7] [--batch 32]

Both settings run interleaved in one process (float32, bfloat16, float32, ...), so a noisy machine
slows both alike; medians and the ratio float32 / bfloat16 are printed for:

    vae encode     the 6 frames of one decision (context, current, goal)
    encode         tokenizer + bidirectional Mamba backbone + pooling + current-frame reasoning
    imagine        the geometric prior and the CDiT for K x N frames (the checkpoint's Euler steps)
    decode         the VAE decoding of K x N imagined latents
    plan           Predictor.predict: all of the above + proposals + depth / semantics
    teleop         one hand-driven imagined frame
    train step     stage 1, batch --batch, forward + backward + AdamW (bfloat16 = autocast; weights stay float32)
    train, fused AdamW     the same with AdamW(fused=True)
    train, compiled        the same through torch.compile (--compile)

Quality is measured by the same code paths elsewhere, at each setting:
`bench/foresight_prior.py --ckpt f32=checkpoints/navwm bf16=checkpoints/navwm@bfloat16` (PSNR / SSIM) and
`navwm-eval ... --precision bfloat16` (planner ATE).
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from navwm.inference import PRECISIONS, Predictor
from navwm.model.config import preset
from navwm.model.navwm import NavWM
from navwm.train.data import SyntheticLatentSource


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="NavWM folder (default: random weights of --preset)")
    p.add_argument("--preset", default="default")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--no-train", action="store_true", help="skip the training step")
    p.add_argument("--compile", action="store_true", help="also time a torch.compile'd training step (compiles first: minutes)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    base = NavWM.from_pretrained(a.checkpoint) if a.checkpoint else NavWM(preset(a.preset))
    cfg = base.config
    preds = {pr: Predictor(copy.deepcopy(base), precision=pr) for pr in PRECISIONS}
    s, m = cfg.frames.image_size, cfg.frames.context
    rng = np.random.default_rng(0)
    ctx = rng.integers(0, 255, (m, s, s, 3), dtype=np.uint8)
    obs = rng.integers(0, 255, (s, s, 3), dtype=np.uint8)
    goal = rng.integers(0, 255, (s, s, 3), dtype=np.uint8)
    frames6 = np.concatenate([ctx, obs[None], goal[None]])

    fixed = {}
    for pr, pd in preds.items():
        enc = pd.encode(ctx, obs, goal)
        wp = pd.propose(enc)["waypoints"]  # (1, K, N, 3)
        lat, _ = pd.imagine_latents(enc, wp, cfg.frames.spacing)
        fixed[pr] = (enc, wp, lat[0].flatten(0, 1))
    lat_in = fixed["float32"][2]  # the same latents decode in both settings

    def parts(pr):
        pd = preds[pr]
        enc, wp, _ = fixed[pr]
        session = pd.teleop(ctx, obs)
        return {
            "vae encode": lambda: pd.encode_images(frames6),
            "encode": lambda: pd.encode(ctx, obs, goal),
            "imagine": lambda: pd.imagine_latents(enc, wp, cfg.frames.spacing),
            "decode": lambda: pd.render_imagined(lat_in, None),
            "plan": lambda: pd.predict(ctx, obs, goal),
            "teleop": lambda: session.imagine((1.0, 0.0, 0.1)),
        }

    fns = {pr: parts(pr) for pr in PRECISIONS}
    if not a.no_train:
        src = SyntheticLatentSource(cfg, 4 * a.batch, seed=0)
        batches = [src.batch(np.arange(i * a.batch, (i + 1) * a.batch), 0) for i in range(4)]
        variants = {"train step": {}, "train, fused AdamW": {"fused": True}}
        if a.compile:
            variants["train, compiled"] = {"compile": True}
        for label, opts in variants.items():
            for pr in PRECISIONS:
                model = copy.deepcopy(base).train()
                net = torch.compile(model) if opts.get("compile") else model
                opt = torch.optim.AdamW([q for q in model.parameters() if q.requires_grad], lr=1e-4, fused=opts.get("fused", None))
                counter = iter(range(10**9))

                def train_step(net=net, model=model, opt=opt, counter=counter, pr=pr):
                    b = batches[next(counter) % 4]
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=pr == "bfloat16"):
                        loss, _ = net(b, stage=1)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()

                fns[pr][label] = train_step

    times = {pr: {k: [] for k in fns[pr]} for pr in PRECISIONS}
    with torch.no_grad():
        for pr in PRECISIONS:  # warm-up: oneDNN picks and caches its kernels per shape
            for k, f in fns[pr].items():
                if not k.startswith("train"):
                    f()
    for pr in PRECISIONS:
        for k, f in fns[pr].items():
            if k.startswith("train"):
                f()
    for _ in range(a.repeats):
        for k in fns["float32"]:
            for pr in PRECISIONS:
                ctxm = torch.enable_grad() if k.startswith("train") else torch.no_grad()
                with ctxm:
                    t0 = time.perf_counter()
                    fns[pr][k]()
                    times[pr][k].append(time.perf_counter() - t0)
    k_, n_ = fixed["float32"][1].shape[1:3]
    print(f"{cfg.name}: K={k_} x N={n_} frames, {cfg.world_model.sample_steps} Euler steps, torch {torch.__version__}, "
          f"{a.threads} threads, median of {a.repeats}, interleaved")  # fmt: skip
    print(f"{'part':20s} {'float32 ms':>11s} {'bfloat16 ms':>12s} {'speed-up':>9s}")
    t32 = float(np.median(times["float32"]["train step"])) * 1e3 if "train step" in times["float32"] else None
    for k in fns["float32"]:
        f32, bf = (float(np.median(times[pr][k])) * 1e3 for pr in PRECISIONS)
        extra = f"   (vs float32 train step: {t32 / bf:.2f}x)" if k.startswith("train") and k != "train step" and t32 else ""
        print(f"{k:20s} {f32:11.1f} {bf:12.1f} {f32 / bf:8.2f}x{extra}")


if __name__ == "__main__":
    main()
