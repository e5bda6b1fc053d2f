"""How many samples does it take to read the goal? A direct CNN on the policy's own inputs (issue 14)

    python bench/target_learnability.py --config checkpoints/navwm [--targets expert] [--steps 2000] [--batch 64]

NavWM's proposals come out close to the mean endpoint after a 400-step design schedule, and read the
goal barely at all (bench/goal_use.py, bench/proposal_spread.py). Is that NavWM's heads, or the
signal? This trains a small CNN (4 strided 3x3 convolutions and an MLP, ~1M weights) to regress the
next N waypoints (x, y) straight from the stacked current + goal latents of the latent cache, with
nothing else to learn, and prints as it goes, on evenly spaced nominal samples of the validation
carve of the TRAINING scenes (left out of its training):
  - the endpoint error (spacing units) with the sample's own goal,
  - with another sample's goal (a model that reads the goal gets worse),
  - and that of always answering the training targets' mean endpoint.
The samples, goal offsets and targets are those navwm-train draws for the config (`--config`: a
checkpoint folder whose config.json gives the frames, the goal-offset range and the VAE the cache
must match; `--targets` overrides its trajectory targets). One thread; ~0.1 s a step at batch 64 here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="checkpoint folder (its config.json)")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--cache", default="cache/latents")
    p.add_argument("--targets", choices=("executed", "expert"), default=None, help="default: the config's")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--samples", type=int, default=512, help="validation samples")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    if a.steps < 1 or a.batch < 1 or a.eval_every < 1 or a.samples < 2:
        raise SystemExit("bench/target_learnability.py: --steps, --batch, --eval-every must be >= 1 and --samples >= 2")
    cfg_file = Path(a.config) / "config.json"
    if not cfg_file.is_file():
        raise SystemExit(f"bench/target_learnability.py: {cfg_file} not found")

    import numpy as np
    import torch
    import torch.nn as nn

    from benchutil import held_out
    from navwm.model.config import NavWMConfig
    from navwm.train.latents import CacheError, LatentNavDataset

    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    cfg = NavWMConfig.from_dict(json.loads(cfg_file.read_text()), source=str(cfg_file))
    if a.targets is not None:
        cfg = dataclasses.replace(cfg, trajectory=dataclasses.replace(cfg.trajectory, targets=a.targets))
    targets = cfg.trajectory.targets
    key = "target_waypoints" if targets == "expert" else "waypoints"
    try:
        ds = LatentNavDataset(a.data, a.cache, "train", cfg, seed=a.seed, goal_mask_prob=0.0)
    except (CacheError, FileNotFoundError, ValueError) as e:
        raise SystemExit(f"bench/target_learnability.py: {e}") from e
    held = held_out(a.data)
    entries = ds.samples.entries
    train = [i for i, e in enumerate(entries) if e[:2] not in held]
    val = [i for i, e in enumerate(entries) if e[:2] in held and "_rec" not in e[1]]
    if not train or not val:
        raise SystemExit(f"bench/target_learnability.py: {a.data}: no training ({len(train)}) or validation ({len(val)}) samples")
    val = [val[j] for j in np.unique(np.linspace(0, len(val) - 1, min(a.samples, len(val))).round().astype(int))]
    n = cfg.frames.horizon

    def batch(indices, epoch):
        items = [ds.item(int(i), epoch) for i in indices]
        x = torch.from_numpy(np.stack([np.concatenate([it["obs"], it["goal"]], 0) for it in items]))
        y = torch.from_numpy(np.stack([it[key][:n, :2].reshape(-1) for it in items]))
        return x, y

    c = 2 * cfg.vae.latent_channels
    net = nn.Sequential(nn.Conv2d(c, 64, 3, padding=1), nn.GELU(), nn.Conv2d(64, 96, 3, 2, 1), nn.GELU(),
                        nn.Conv2d(96, 128, 3, 2, 1), nn.GELU(), nn.Conv2d(128, 128, 3, 2, 1), nn.GELU(),
                        nn.Flatten(1), nn.LazyLinear(256), nn.GELU(), nn.Linear(256, 2 * n))  # fmt: skip
    xv, yv = batch(val, 0)
    net(xv[:2])  # materialise the lazy layer before the optimiser sees the weights
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    rng = np.random.default_rng(a.seed)
    mean = batch(rng.choice(train, min(2048, len(train)), replace=False), 0)[1].mean(0)
    half = c // 2
    other = torch.roll(torch.arange(len(xv)), 7)  # another validation sample's goal

    def endpoint_error(pred):
        return (pred[:, -2:] - yv[:, -2:]).norm(dim=1).mean().item()

    print(f"target_learnability: targets {targets}, {len(train)} training / {len(val)} validation samples, goal offsets "
          f"{cfg.frames.goal_offset}, batch {a.batch}; mean endpoint's error {endpoint_error(mean.expand_as(yv)):.3f}", flush=True)  # fmt: skip
    t0 = time.perf_counter()
    for step in range(1, a.steps + 1):
        x, y = batch(rng.choice(train, a.batch), step)
        loss = nn.functional.smooth_l1_loss(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % a.eval_every == 0 or step == a.steps:
            net.eval()
            with torch.no_grad():
                own = endpoint_error(net(xv))
                wrong = endpoint_error(net(torch.cat([xv[:, :half], xv[other, half:]], 1)))
            net.train()
            print(f"step {step} ({step * a.batch} samples, {time.perf_counter() - t0:.0f} s): endpoint error own goal {own:.3f}, "
                  f"another sample's goal {wrong:.3f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
