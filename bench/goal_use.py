"""Does the policy read the goal image? (issue 14)

    python bench/goal_use.py --ckpt NAME=FOLDER [NAME=FOLDER ...] [--split val|test] [--samples 64]

On evenly spaced samples of the validation carve of the TRAINING scenes (default; `--split test`: the
seen test split), for goal offsets 4-8, 9-20 and 21-64 frames: the top-1 candidate's ATE (spacing units)
with the sample's own goal, with the goal masked, and with another sample's goal, and how often the
top-1 candidate stays the same under the wrong goal. A policy that reads the goal is worse with the
wrong goal than with its own, and changes its pick. The proposals only (no imagination), at the CPU's
default precision. The ATE is against the recorded future and, where the data hold expert labels,
against the expert's future from the same frame (what `navwm-train --targets expert` trains on).
"""

from __future__ import annotations

import numpy as np

from benchutil import expert_future, named_folders, policy_probe_parser, policy_samples


def main() -> None:
    a = policy_probe_parser(__doc__).parse_args()
    import torch

    from navwm.eval import metrics
    from navwm.eval.offline import _u8
    from navwm.inference import Predictor, default_precision

    torch.set_num_threads(a.threads)
    for name, folder in named_folders(a.ckpt, "bench/goal_use.py"):
        pr = Predictor.from_pretrained(folder, precision=default_precision())
        fc = pr.cfg.frames
        for lo, hi in ((fc.horizon, 8), (9, 20), (21, 64)):
            ds, idx = policy_samples(a.data, a.split, (lo, hi), a.samples, fc.context, fc.horizon, fc.image_size)
            ate = {"own": [], "masked": [], "wrong": []}
            ate_x = {"own": [], "masked": [], "wrong": []}  # against the expert's future
            same = []
            for j, i in enumerate(idx):
                it = ds[int(i)]
                ctx, obs = _u8(it["context"]), _u8(it["obs"])
                wrong = _u8(ds[int(idx[(j + len(idx) // 2) % len(idx)])]["goal"])
                gt = it["waypoints"].numpy()[None]
                ex = expert_future(ds, int(i), fc.horizon)
                tops = {}
                for key, g in (("own", _u8(it["goal"])), ("masked", None), ("wrong", wrong)):
                    pred = pr.predict(ctx, obs, g, spacing=float(it["spacing"]), imagine=False, reason=False, seed=0)
                    tops[key] = int(np.argmax(pred.probs))
                    top_wp = pred.waypoints[tops[key]][None]
                    ate[key].append(float(metrics.ate(top_wp, gt)[0]))
                    if ex is not None:
                        ate_x[key].append(float(metrics.ate(top_wp, ex[None])[0]))
                same.append(tops["own"] == tops["wrong"])
            vs_x = (f" (vs the expert's future: {np.mean(ate_x['own']):.3f} / {np.mean(ate_x['masked']):.3f} / {np.mean(ate_x['wrong']):.3f})"
                    if len(ate_x["own"]) == len(idx) else "")  # fmt: skip
            print(f"{name} ({a.split}, {len(idx)} samples, goal offset {lo}-{hi}): top-1 ATE own goal {np.mean(ate['own']):.3f}, "
                  f"masked {np.mean(ate['masked']):.3f}, another sample's goal {np.mean(ate['wrong']):.3f}{vs_x}; "
                  f"same top-1 under the wrong goal {np.mean(same):.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
