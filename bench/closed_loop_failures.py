"""How closed-loop episodes end, per rollout run and start-view class of the goal (issue 14).

    python bench/closed_loop_failures.py runs/eval_new [runs/recipe/cl_new_0 runs/recipe/cl_new_1 ...]

Reads rollout files (an evaluation folder's rollouts/*.json, or the files themselves); a run of the
same file name in folders NAME_0, NAME_1, ... (the halves of an episode list, one process each) is
merged into one. Each episode
is reached, a near miss (came within 1 m), wall (>= 30 % contact steps) or lost
(navwm.eval.failures). Nothing is run: it reads what navwm-eval wrote.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from navwm.eval.failures import OUTCOMES, load_rollout_files, summarize_outcomes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("paths", nargs="+", help="evaluation folders or rollout JSON files")
    p.add_argument("--near", type=float, default=1.0, help="metres: a failure that came this close is a near miss")
    p.add_argument("--wall", type=float, default=0.3, help="share of contact steps that makes a failure 'wall'")
    a = p.parse_args()
    runs: dict[str, list[dict]] = {}
    try:
        for path in a.paths:
            folder = re.sub(r"_\d+$", "", Path(path).name) if Path(path).is_dir() else ""
            for name, run in load_rollout_files([path]):
                runs.setdefault(f"{folder}: {name}" if folder else name, []).extend(run["episodes"])
        summaries = {name: summarize_outcomes(eps, near_m=a.near, wall_share=a.wall) for name, eps in runs.items()}
    except (OSError, ValueError) as e:
        raise SystemExit(f"bench/closed_loop_failures.py: error: {e}") from None
    print(f"{'folder: run':60s} {'goal':8s} {'n':>4s} " + " ".join(f"{o:>9s}" for o in OUTCOMES) + "  near-miss closest  overshoot")
    for name, summary in summaries.items():
        for view, s in summary.items():
            print(f"{name[:60]:60s} {view:8s} {s['n']:4d} " + " ".join(f"{s[o]:9d}" for o in OUTCOMES)
                  + f"  {s['near_miss_closest_m']:17.2f}  {s['overshoot_m']:9.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
