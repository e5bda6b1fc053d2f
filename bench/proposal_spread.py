"""Do the proposals depend on what the policy sees? (issue 14)

    python bench/proposal_spread.py --ckpt NAME=FOLDER [NAME=FOLDER ...] [--samples 64] [--split val|test]

On evenly spaced nominal samples of the validation carve of the TRAINING scenes (default; `--split
test`: the seen test split), goal offsets 4-20: the spread (std, spacing units) of the top-1
candidate's endpoint across samples beside the real endpoints' spread, its endpoint error beside
that of always answering the mean real endpoint, and how often each candidate index is the top-1.
A policy that reads its inputs spreads its endpoints like the real ones and beats the mean endpoint;
the shipped checkpoints of December 2026 did neither (docs/results.md). "Real" is the recorded
future (the noisy driver's) and, where the data hold expert labels, the expert's future from the
same frame (what `navwm-train --targets expert` trains on), each against its own mean endpoint.
Then the candidate set: the intent prior's mean top probability and entropy (a peaked prior leaves a
weighted foresight score little to decide), the K endpoints' spread within one sample, and the best
of the K candidates' endpoint error (what a perfect chooser would get).
"""

from __future__ import annotations

import numpy as np

from benchutil import expert_future, named_folders, policy_probe_parser, policy_samples


def main() -> None:
    a = policy_probe_parser(__doc__).parse_args()
    import torch

    from navwm.eval.offline import _u8
    from navwm.inference import Predictor, default_precision

    torch.set_num_threads(a.threads)
    ds, idx = policy_samples(a.data, a.split, (4, 20), a.samples)
    items = [ds[i] for i in idx]
    futures = {"recorded": np.stack([it["waypoints"].numpy()[-1, :2] for it in items])}
    experts = [expert_future(ds, i, items[0]["waypoints"].shape[0]) for i in idx]
    if all(x is not None for x in experts):
        futures["expert"] = np.stack([x[-1, :2] for x in experts])
    for kind, real in futures.items():
        mean_err = np.linalg.norm(real - real.mean(0), axis=1).mean()
        print(f"{a.split}: {len(items)} samples; {kind} endpoint spread x {real[:, 0].std():.3f} y {real[:, 1].std():.3f}; the mean endpoint's error {mean_err:.3f}")
    for name, folder in named_folders(a.ckpt, "bench/proposal_spread.py"):
        pr = Predictor.from_pretrained(folder, precision=default_precision())
        ends, tops, all_ends, probs = [], [], [], []
        for it in items:
            pred = pr.predict(_u8(it["context"]), _u8(it["obs"]), _u8(it["goal"]), spacing=float(it["spacing"]), imagine=False, reason=False, seed=0)
            t = int(np.argmax(pred.probs))
            tops.append(t)
            ends.append(pred.waypoints[t, -1, :2])
            all_ends.append(pred.waypoints[:, -1, :2])
            probs.append(np.asarray(pred.probs, np.float64))
        e, ek, pk = np.array(ends), np.array(all_ends), np.array(probs)  # (S, 2), (S, K, 2), (S, K)
        k = pk.shape[1]
        errs = "; ".join(f"endpoint error vs {kind} {np.linalg.norm(e - real, axis=1).mean():.3f}" for kind, real in futures.items())
        print(f"{name}: top-1 endpoint spread x {e[:, 0].std():.3f} y {e[:, 1].std():.3f}; {errs}; "
              f"top-1 index counts {np.bincount(tops, minlength=k).tolist()}", flush=True)  # fmt: skip
        # The candidate set and its prior: how peaked the intent is, how far the K endpoints spread within
        # one sample, and the best candidate in hindsight (what a perfect chooser would get).
        best = "; ".join(f"vs {kind} {np.linalg.norm(ek - real[:, None], axis=2).min(1).mean():.3f}" for kind, real in futures.items())
        entropy = -(pk * np.log(np.clip(pk, 1e-12, None))).sum(1).mean()
        print(f"{name}: intent max probability {pk.max(1).mean():.3f}, entropy {entropy:.3f} nats (uniform {np.log(k):.3f}); "
              f"candidates' endpoint std within a sample {ek.std(1).mean():.3f}; best-of-{k} endpoint error {best}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
