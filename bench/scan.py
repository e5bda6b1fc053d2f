"""Time the selective scan (reference vs chunked SSD) and the BiMamba encoder, forward + backward.

Scan shapes are those of one Mamba-2 layer of width d_model 512: expand 2 -> 1024 inner channels,
headdim 64 -> 16 heads, d_state 16, one B/C group, batch 16, 400 tokens. The encoder is the
default preset size: d_model 256, 4 bidirectional layers, headdim 32, batch 16, 400 tokens.
Each figure is the median over a few repeats after one warm-up; the reference scan is a Python
loop over 400 steps, so it gets fewer repeats and no warm-up. The machine's other load shows
up directly in these numbers; `--threads 1` is steadier on a shared 2-core machine.

    python bench/scan.py [--threads N] [--ref-repeats 3] [--repeats 5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

# Run as a plain script from a checkout: make the repository root importable.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchutil import median_time  # noqa: E402
from navwm.model.mamba import BiMambaEncoder, MambaConfig  # noqa: E402
from navwm.model.ssm import ssd_scan_chunked, ssd_scan_ref  # noqa: E402


def scan_inputs(b: int, length: int, h: int, p: int, n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return {
        "x": torch.randn(b, length, h, p, generator=gen),
        "dt": F.softplus(torch.randn(b, length, h, generator=gen) - 3.0),
        "A": -torch.empty(h).uniform_(1.0, 16.0, generator=gen),
        "B": torch.randn(b, length, 1, n, generator=gen),
        "C": torch.randn(b, length, 1, n, generator=gen),
        "D": torch.ones(h),
    }


def bench_scan(fn, inputs: dict[str, torch.Tensor], repeats: int, warmup: int = 1, **kwargs) -> float:
    leaves = {k: v.clone().requires_grad_(True) for k, v in inputs.items()}

    def step() -> None:
        for v in leaves.values():
            v.grad = None
        fn(**leaves, **kwargs).sum().backward()

    return median_time(step, repeats, warmup)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--ref-repeats", type=int, default=3)
    parser.add_argument("--chunk-size", type=int, default=64)
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, CPU")

    b, length, h, p, n = 16, 400, 16, 64, 16
    inputs = scan_inputs(b, length, h, p, n)
    print(f"scan fwd+bwd: B={b} L={length} heads={h} headdim={p} (d_model 512, expand 2) d_state={n}")
    t_chunk = bench_scan(ssd_scan_chunked, inputs, args.repeats, chunk_size=args.chunk_size)
    print(f"  chunked (chunk {args.chunk_size}): {t_chunk * 1e3:8.1f} ms  (median of {args.repeats})")
    t_ref = bench_scan(ssd_scan_ref, inputs, args.ref_repeats, warmup=0)  # loop-bound: no warm-up needed
    print(f"  reference loop  : {t_ref * 1e3:8.1f} ms  (median of {args.ref_repeats})")
    print(f"  speed-up        : {t_ref / t_chunk:8.1f}x")

    cfg = MambaConfig(d_model=256, scan_impl="chunked", chunk_size=args.chunk_size)
    enc = BiMambaEncoder(cfg, n_layers=4)
    x = torch.randn(16, 400, cfg.d_model)
    n_params = sum(p.numel() for p in enc.parameters())

    def enc_step() -> None:
        enc.zero_grad(set_to_none=True)
        enc(x).pow(2).mean().backward()

    t_enc = median_time(enc_step, args.repeats)
    print(
        f"BiMambaEncoder fwd+bwd: d_model 256, 4 layers, headdim {cfg.headdim}, d_state {cfg.d_state}, "
        f"B=16 L=400, {n_params / 1e6:.2f} M params: {t_enc * 1e3:.1f} ms  (median of {args.repeats})"
    )


if __name__ == "__main__":
    main()
