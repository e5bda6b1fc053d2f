"""Speed of the NavWM default preset on this machine (issue 3 targets: plan < 1 s, teleop frame < 80 ms).

    python bench/model.py [--preset default] [--checkpoint DIR] [--threads 2] [--repeats 7] [--precision bfloat16]

Prints medians of: training samples/s (stage 1, batch 32, cached-latent batches), the time to plan
one observation (K candidates x N imagined frames, all decoded to RGB, plus depth/semantics), one
teleop frame, and the chunked vs reference selective scan at the backbone's own shape. Weights are
random unless a checkpoint is given: speed does not depend on them. `--precision bfloat16` runs the
networks under a bfloat16 autocast (bench/precision.py compares both settings interleaved, part by part).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from benchutil import median_time
from navwm.inference import Predictor
from navwm.model.config import preset
from navwm.model.navwm import NavWM, count_parameters
from navwm.model.ssm import ssd_scan_chunked, ssd_scan_ref
from navwm.train.data import SyntheticLatentSource


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="default")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--precision", default="float32", choices=("float32", "bfloat16"))
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = NavWM.from_pretrained(a.checkpoint) if a.checkpoint else NavWM(preset(a.preset))
    cfg = model.config
    print(f"preset {cfg.name}: parameters " + ", ".join(f"{k} {v / 1e6:.2f}M" for k, v in count_parameters(model).items()))
    print(f"torch {torch.__version__}, {a.threads} threads, {a.precision}, median of {a.repeats}")

    # Training throughput (stage 1, all tasks, AdamW step included).
    src = SyntheticLatentSource(cfg, 4 * a.batch, seed=0)
    opt = torch.optim.AdamW([q for q in model.parameters() if q.requires_grad], lr=1e-4)
    batches = [src.batch(np.arange(i * a.batch, (i + 1) * a.batch), 0) for i in range(4)]
    it = iter(range(10**9))

    def train_step():
        b = batches[next(it) % 4]
        model.train()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=a.precision == "bfloat16"):
            loss, _ = model(b, stage=1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t = median_time(train_step, a.repeats, warmup=2)
    print(f"train step (batch {a.batch}): {t * 1e3:.0f} ms -> {a.batch / t:.1f} samples/s")

    # Planning one observation: encode, propose K, imagine K x N frames (one batch), decode, reason.
    model.eval()
    pred = Predictor(model, precision=a.precision)
    s, m = cfg.frames.image_size, cfg.frames.context
    rng = np.random.default_rng(0)
    ctx = rng.integers(0, 255, (m, s, s, 3), dtype=np.uint8)
    obs = rng.integers(0, 255, (s, s, 3), dtype=np.uint8)
    goal = rng.integers(0, 255, (s, s, 3), dtype=np.uint8)
    out = {}

    def plan():
        out["p"] = pred.predict(ctx, obs, goal)

    t = median_time(plan, a.repeats)
    k, n = out["p"].waypoints.shape[:2]
    parts = ", ".join(f"{key} {v:.0f} ms" for key, v in out["p"].timings_ms.items())
    print(f"plan one observation (K={k}, N={n}, {cfg.world_model.sample_steps} Euler steps, {k * n} frames decoded): {t * 1e3:.0f} ms  [{parts}]")

    session = pred.teleop(ctx, obs)
    t = median_time(lambda: session.imagine((1.0, 0.0, 0.1)), a.repeats)
    print(f"teleop frame ({cfg.world_model.sample_steps} Euler steps + decode): {t * 1e3:.1f} ms -> {1 / t:.1f} frames/s")

    # Selective scan at the backbone's shape (one mixer direction, forward + backward).
    bc = cfg.backbone
    L = bc.num_world_tokens + (m + 2) * (cfg.latent_size // bc.patch_size) ** 2
    h = bc.mamba.d_inner // bc.mamba.headdim
    g = torch.Generator().manual_seed(0)
    shapes = dict(x=(a.batch, L, h, bc.mamba.headdim), dt=(a.batch, L, h), B=(a.batch, L, 1, bc.mamba.d_state), C=(a.batch, L, 1, bc.mamba.d_state))
    x, dt, B, C = (torch.randn(*shapes[k], generator=g, requires_grad=True) for k in ("x", "dt", "B", "C"))
    A = -torch.rand(h, generator=g) - 0.5

    def scan(fn):
        y = fn(x, torch.nn.functional.softplus(dt), A, B, C)
        y.sum().backward()

    tc = median_time(lambda: scan(lambda *z: ssd_scan_chunked(*z, chunk_size=bc.mamba.chunk_size)), a.repeats)
    tr = median_time(lambda: scan(ssd_scan_ref), max(1, a.repeats // 3))
    print(f"selective scan fwd+bwd (B={a.batch}, L={L}, {h} heads x {bc.mamba.headdim}, N={bc.mamba.d_state}): chunked {tc * 1e3:.0f} ms, reference {tr * 1e3:.0f} ms, speed-up {tr / tc:.1f}x")


if __name__ == "__main__":
    main()
