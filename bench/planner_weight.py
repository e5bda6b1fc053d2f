"""How much the imagination moves the foresight planner's choice: the intent weight w of the
`latent_intent` score (-d / median_K(d) + w log p) swept over saved offline predictions.

    python bench/planner_weight.py --predictions runs/eval_report/predictions/navwm.npz \
        runs/eval_report/predictions/navwm__unseen.npz [--weights 0 0.1 0.3 1 3 10]

No model is loaded: the latent term is recovered from the saved `scores_latent_intent` (w = 1) and
`probs`, so every w is rescored exactly as the planner would have scored it. For each w the script
prints the ATE / RPE of the pick, how often the pick differs from the most probable candidate
(intent alone, w -> inf), and how often it lies outside the two most probable ones.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def sweep(path: Path, weights: list[float]) -> list[dict]:
    from navwm.eval.offline import _pick, load_predictions, nav_metrics, planner_choice

    meta, a = load_predictions(path)
    if "scores_latent_intent" not in a:
        raise SystemExit(f"planner_weight: {path} has no scores_latent_intent (a checkpoint without a world model "
                         "scored offline without --planner-wm?)")  # fmt: skip
    probs = a["probs"].astype(np.float64)
    logp = np.log(np.maximum(probs, 1e-12))
    latent = a["scores_latent_intent"] - logp  # -d / median_K(d): the imagination's part of the score
    wp, gt, sp = a["waypoints"], a["gt"], a["spacing"]
    intent = np.argmax(probs, axis=1)
    top2 = np.argsort(-probs, axis=1, kind="stable")[:, :2]
    rows = []
    for w in weights:
        idx = planner_choice(latent + w * logp, probs)
        m = nav_metrics(_pick(wp, idx), gt, sp)
        rows.append({"w": w, "ate": m["ate"], "rpe": m["rpe"], "differs": float(np.mean(idx != intent)),
                     "outside_top2": float(np.mean(~(top2 == idx[:, None]).any(1)))})  # fmt: skip
    m = nav_metrics(_pick(wp, intent), gt, sp)
    rows.append({"w": float("inf"), "ate": m["ate"], "rpe": m["rpe"], "differs": 0.0, "outside_top2": 0.0})
    spread = latent.max(1) - latent.min(1)
    lspread = logp.max(1) - logp.min(1)
    print(f"{path} ({meta.get('group', 'seen')}, {len(gt)} samples): latent-term spread across candidates "
          f"median {np.median(spread):.2f}, log p spread median {np.median(lspread):.2f}")  # fmt: skip
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--predictions", nargs="+", required=True, help="navwm-eval predictions/<ckpt>[__unseen].npz")
    p.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.1, 0.3, 1.0, 3.0, 10.0])
    a = p.parse_args()
    for f in a.predictions:
        rows = sweep(Path(f), a.weights)
        print("| w | ATE | RPE | pick differs from intent | pick outside the top 2 |")
        print("|---:|---:|---:|---:|---:|")
        for r in rows:
            w = "inf (intent)" if np.isinf(r["w"]) else f"{r['w']:g}"
            print(f"| {w} | {r['ate']:.3f} | {r['rpe']:.3f} | {100 * r['differs']:.0f} % | {100 * r['outside_top2']:.0f} % |")
        print()


if __name__ == "__main__":
    main()
