"""Stage-1 training step of the default preset, one variant per fresh process (issue 15).

    python bench/train_step.py [--checkpoint checkpoints/navwm] [--threads 2] [--repeats 5]

Variants: float32 / bfloat16 autocast, each with the default and the fused AdamW, and bfloat16 + fused
AdamW + `torch.compile` of the model's forward (inductor's C++ kernels; its compile time is left out
of the median, it is printed apart). Each runs in its own
process, one after another, because running bfloat16 (AMX) kernels beside float32 ones in one process
was measured to slow the float32 step by ~50 % (3.35 s interleaved against 2.19 s alone), which would
flatter the bfloat16 ratio. Prints the median step time of each and its speed-up over float32.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

VARIANTS = [("float32", False, False), ("bfloat16", False, False), ("float32", True, False), ("bfloat16", True, False), ("bfloat16", True, True)]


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
    fwd = torch.compile(model) if args.compile else model

    def step():
        b = batches[next(it) % 4]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.precision == "bfloat16"):
            loss, _ = fwd(b, stage=1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    t0 = time.perf_counter()
    first = step()  # the compile happens here
    warm_s = time.perf_counter() - t0
    print(json.dumps({"ms": 1e3 * median_time(step, args.repeats, warmup=2), "first_step_s": warm_s, "first_loss": first}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--precision", default=None, help=argparse.SUPPRESS)  # child process
    p.add_argument("--fused", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--compile", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--variants", default=None, help="comma-separated indices into the variant list (default: all)")
    a = p.parse_args()
    if a.precision:
        return one(a)
    base = [sys.executable, __file__, "--threads", str(a.threads), "--repeats", str(a.repeats), "--batch", str(a.batch)]
    base += ["--checkpoint", a.checkpoint] if a.checkpoint else []
    res = {}
    chosen = [VARIANTS[int(i)] for i in a.variants.split(",")] if a.variants else VARIANTS
    if VARIANTS[0] not in chosen:
        chosen = [VARIANTS[0], *chosen]  # the float32 reference is always measured in the same run
    for prec, fused, comp in chosen:
        out = subprocess.run(base + ["--precision", prec] + (["--fused"] if fused else []) + (["--compile"] if comp else []),
                             check=True, capture_output=True, text=True).stdout  # fmt: skip
        res[(prec, fused, comp)] = json.loads(out.strip().splitlines()[-1])
    ref = res[VARIANTS[0]]["ms"]
    print(f"stage-1 train step, batch {a.batch}, {a.threads} threads, median of {a.repeats}, one process per variant")
    for (prec, fused, comp), r in res.items():
        name = ("fused AdamW" if fused else "AdamW") + (" + compile" if comp else "")
        print(f"{prec:9s} {name:22s} {r['ms']:8.0f} ms  {ref / r['ms']:5.2f}x   (first step {r['first_step_s']:.1f} s, loss {r['first_loss']:.4f})")


if __name__ == "__main__":
    main()
