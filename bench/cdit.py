"""CPU timings of the world-model pieces at the default sizes (paper section 3.4; DESIGN.md section 4).

Times, as medians over --repeats runs after --warmup runs:
  * one CDiT training step (forward + backward + AdamW step), batch 32;
  * one batched denoising forward of K=8 candidates x N=4 frames = 32 samples (no grad), and the
    planner cost it implies for 5 and 10 Euler steps;
  * one single-sample forward (a teleop frame), and the implied cost for 5 Euler steps;
  * a KL-VAE decode of 32 frames.
It also prints the forward FLOPs and the load average: the 2 cores are shared, so times taken
while other jobs run are inflated.

    python bench/cdit.py [--threads 2] [--context-tokens 80] [--repeats 5]

The default context is 80 tokens: 16 pooled scene tokens H + the 64 tokens of the current frame.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

# Run as a plain script from a checkout: make the repository root importable.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchutil import median_time  # noqa: E402
from navwm.model.cdit import CDiT, CDiTConfig  # noqa: E402
from navwm.model.rays import plucker_ray_field  # noqa: E402
from navwm.model.vae import KLAutoencoder, VAEConfig  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--context-tokens", type=int, default=80)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(args.seed)

    cfg = CDiTConfig()
    model = CDiT(cfg)
    counts = model.num_parameters()
    b, s = args.batch, args.context_tokens
    z = torch.randn(b, cfg.latent_channels, cfg.latent_size, cfg.latent_size, generator=g)  # (B, C, h, w)
    tau = torch.rand(b, generator=g)  # (B,)
    pose = torch.randn(b, 3, generator=g) * torch.tensor([0.5, 0.2, 0.3])  # (B, 3) m, m, rad
    rays = plucker_ray_field(pose, (32.0, 32.0, 32.0, 32.0, 64.0, 64.0), (cfg.ray_grid, cfg.ray_grid))  # (B, 6, g, g)
    ctx = torch.randn(b, s, cfg.context_dim, generator=g)  # (B, S, Dc)
    target = torch.randn_like(z)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def train_step() -> None:
        opt.zero_grad(set_to_none=True)
        loss = (model(z, tau, rays, ctx) - target).pow(2).mean()
        loss.backward()
        opt.step()

    t_train = median_time(train_step, args.repeats, warmup=args.warmup)
    # FLOPs do not depend on how busy the shared cores are, so print them beside the times.
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model(z, tau, rays, ctx)
    gflop_fwd = fc.get_total_flops() / 1e9

    with torch.no_grad():
        t_fwd = median_time(lambda: model(z, tau, rays, ctx), args.repeats, warmup=args.warmup)
        t_one = median_time(lambda: model(z[:1], tau[:1], rays[:1], ctx[:1]), args.repeats, warmup=args.warmup)
        vae = KLAutoencoder(VAEConfig()).eval()
        t_dec = median_time(lambda: vae.decode(z), args.repeats, warmup=args.warmup)

    print(f"threads={args.threads} batch={b} tokens={cfg.num_tokens} context_tokens={s}")
    print(f"CDiT params: total {counts['total'] / 1e6:.2f}M (AdaLN {counts['adaln'] / 1e6:.2f}M, "
          f"rest {counts['other'] / 1e6:.2f}M); VAE params {sum(p.numel() for p in vae.parameters()) / 1e6:.2f}M")
    print(f"CDiT forward FLOPs, {b} samples: {gflop_fwd:.1f} GFLOP; load average {os.getloadavg()[0]:.2f}")
    print(f"CDiT train step (fwd+bwd+AdamW), B={b}: {t_train * 1e3:.1f} ms")
    print(f"CDiT denoising forward, 8x4={b} samples: {t_fwd * 1e3:.1f} ms "
          f"(-> 5 Euler steps {5 * t_fwd * 1e3:.0f} ms, 10 steps {10 * t_fwd * 1e3:.0f} ms)")
    print(f"CDiT single-sample forward: {t_one * 1e3:.1f} ms (-> 5 Euler steps {5 * t_one * 1e3:.0f} ms)")
    print(f"VAE decode of {b} frames: {t_dec * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
