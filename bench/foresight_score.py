"""Offline ATE of every registry scorer (navwm.eval.scorers) the checkpoint can run, on test samples of
the seen and unseen families, beside the most probable candidate and the best in hindsight; and how
often each pick leaves the most probable (top-1 intent) candidate.

    python bench/foresight_score.py --ckpt checkpoints/navwm --data data/benchmark --max-samples 48 \
        [--goal-offset 20 60] [--out runs/bench_foresight]

The checkpoint's critic/ and foresight_weights.json are used as shipped (the weights were chosen on
the validation split of the training scenes, which the printed header repeats). Predictions are
saved per group in --out (navwm.eval.offline format) and reused when they exist, so rescoring costs
nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _weights_digest(folder) -> str:
    """A digest of the checkpoint's policy and critic weights: saved predictions are reused only for
    the same weights (a folder whose critic was replaced predicts other goal estimates)."""
    import hashlib

    h = hashlib.blake2b(digest_size=6)
    for name in ("model.safetensors", "critic/model.safetensors"):
        f = Path(folder) / name
        h.update(name.encode() + (f.read_bytes() if f.is_file() else b"-"))
    return h.hexdigest()


def main() -> None:
    import torch

    from navwm.eval.offline import OfflineConfig, predict_offline, score_offline
    from navwm.inference import Predictor

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--max-samples", type=int, default=48)
    p.add_argument("--goal-offset", type=int, nargs=2, default=None, metavar=("LO", "HI"))
    p.add_argument("--groups", default="seen,unseen")
    p.add_argument("--out", default="runs/bench_foresight")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    pred = Predictor.from_pretrained(a.ckpt)
    w = pred.foresight_weights
    if w is not None:
        print(f"foresight weights: progress {w.progress}, safety {w.safety}, intent {w.intent}, goal {w.goal}; chosen on split "
              f"'{w.chosen_on.get('split')}' ({w.chosen_on.get('samples')} samples of held-out training scenes)")  # fmt: skip
    tag = f"g{a.goal_offset[0]}-{a.goal_offset[1]}" if a.goal_offset else "gdefault"
    digest = _weights_digest(a.ckpt)
    for group in a.groups.split(","):
        npz = Path(a.out) / f"{Path(a.ckpt).name}-{digest}__{group}__{tag}__n{a.max_samples}.npz"
        if not npz.is_file():
            cfg = OfflineConfig(max_samples=a.max_samples, group=group, goal_offset=tuple(a.goal_offset) if a.goal_offset else None,
                                planner_scorer="foresight" if w is not None and pred.critic is not None else "latent_intent")  # fmt: skip
            predict_offline(pred, a.data, npz, cfg)
        r = score_offline(npz)
        print(f"\n{group}: {r['samples']} samples, goal offsets {r['meta'].get('goal_offset')}")
        print(f"  {'scorer':<14} {'ATE':>6} {'leaves top-1':>13}")
        for name, m in sorted(r["chosen"].items(), key=lambda kv: kv[1]["ate"]):
            print(f"  {name:<14} {m['ate']:6.3f} {100 * r['leaves_top1'][name]:12.0f} %")
        print(f"  {'sampled':<14} {r['sampled']['ate']:6.3f}\n  {'oracle':<14} {r['oracle']['ate']:6.3f}   (the best candidate in hindsight)")


if __name__ == "__main__":
    main()
