"""Stage-1 training step of the default preset, one variant per fresh process (issue 15).

    python bench/train_step.py [--checkpoint checkpoints/navwm] [--threads 2] [--repeats 5]

Variants: float32 / bfloat16 autocast, each with the default and the fused AdamW. Each runs in its own
process, one after another, because running bfloat16 (AMX) kernels beside float32 ones in one process
was measured to slow the float32 step by ~50 % (3.35 s interleaved against 2.19 s alone), which would
flatter the bfloat16 ratio. Prints the median step time of each and its speed-up over float32.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

VARIANTS = [("float32", False), ("bfloat16", False), ("float32", True), ("bfloat16", True)]


def one(args) -> None:
    import numpy as np
    import torch

    from benchutil import median_time
    from navwm.model.config import preset
    from navwm.model.navwm import NavWM
    from navwm.train.data import SyntheticLatentSource

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = (NavWM.from_pretrained(args.checkpoint) if args.checkpoint else NavWM(preset("default"))).train()
    src = SyntheticLatentSource(model.config, 4 * args.batch, seed=0)
    batches = [src.batch(np.arange(i * args.batch, (i + 1) * args.batch), 0) for i in range(4)]
    opt = torch.optim.AdamW([q for q in model.parameters() if q.requires_grad], lr=1e-4, fused=True if args.fused else None)
    it = iter(range(10**9))

    def step():
        b = batches[next(it) % 4]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.precision == "bfloat16"):
            loss, _ = model(b, stage=1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    print(json.dumps({"ms": 1e3 * median_time(step, args.repeats, warmup=2)}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--precision", default=None, help=argparse.SUPPRESS)  # child process
    p.add_argument("--fused", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.precision:
        return one(a)
    base = [sys.executable, __file__, "--threads", str(a.threads), "--repeats", str(a.repeats), "--batch", str(a.batch)]
    base += ["--checkpoint", a.checkpoint] if a.checkpoint else []
    res = {}
    for prec, fused in VARIANTS:
        out = subprocess.run(base + ["--precision", prec] + (["--fused"] if fused else []), check=True, capture_output=True, text=True).stdout
        res[(prec, fused)] = json.loads(out.strip().splitlines()[-1])["ms"]
    ref = res[("float32", False)]
    print(f"stage-1 train step, batch {a.batch}, {a.threads} threads, median of {a.repeats}, one process per variant")
    for (prec, fused), ms in res.items():
        print(f"{prec:9s} {'fused AdamW' if fused else 'AdamW':12s} {ms:8.0f} ms  {ref / ms:5.2f}x")


if __name__ == "__main__":
    main()
