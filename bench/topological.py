"""Closed loop, single-goal mode against the topological mode (navwm.eval.topological) on the same
episodes of the committed list: SR, final distance to the goal, contacts per step.

    python bench/topological.py --ckpt checkpoints/navwm --data data/benchmark --episodes 5 --policy intent

The topological mode needs the checkpoint's critic (critic/). Per-episode results go to --out as
JSON lines. A small run for the mechanism; the report's closed-loop tables come from navwm-eval.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    import numpy as np
    import torch

    from navwm.eval.episodes import load_episodes
    from navwm.eval.planner import PlannerConfig
    from navwm.eval.rollout import RolloutConfig, load_episode_data, run_rollout
    from navwm.eval.topological import TopoConfig, topological_rollout
    from navwm.inference import Predictor

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--episodes", type=int, default=5, help="per group")
    p.add_argument("--groups", default="seen,unseen")
    p.add_argument("--policy", default="intent", help="navwm.eval.planner.POLICIES")
    p.add_argument("--scorer", default=None, help="foresight scorer (policy foresight)")
    p.add_argument("--every", type=int, default=TopoConfig.every)
    p.add_argument("--out", default="runs/bench_topological.jsonl")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    pred = Predictor.from_pretrained(a.ckpt)
    planner = PlannerConfig(scorer=a.scorer) if a.scorer else PlannerConfig()
    rc = RolloutConfig(mode="closed_loop", policy=a.policy, planner=planner)
    eps = load_episodes(groups=tuple(a.groups.split(",")), limit=a.episodes)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    res: dict[tuple[str, str], list[dict]] = {}
    with open(a.out, "w") as f:
        for ep in eps:
            data = load_episode_data(ep, a.data, pred.cfg.frames.context)
            for mode in ("single", "topological"):
                t0 = time.perf_counter()
                r = run_rollout(data, pred, rc) if mode == "single" else topological_rollout(data, pred, rc, TopoConfig(every=a.every))
                r.update(goal_mode=mode, seconds=time.perf_counter() - t0)
                r.pop("path"), r.pop("gt")
                f.write(json.dumps(r) + "\n")
                f.flush()
                res.setdefault((ep.group, mode), []).append(r)
                print(f"{ep.id:40s} {mode:12s} success {r['success']!s:5s} final {r['final_distance_m']:.2f} m  steps {r['steps']}/{r['budget']}  "
                      f"contacts {r['collisions']}  ({r['seconds']:.0f} s)", flush=True)  # fmt: skip
    print(f"\npolicy {a.policy}{' / ' + planner.scorer if a.policy == 'foresight' else ''}, closed loop, {a.episodes} episodes per group")
    for (group, mode), rows in sorted(res.items()):
        sr = np.mean([r["success"] for r in rows])
        contact = sum(r["collisions"] for r in rows) / max(1, sum(r["steps"] for r in rows))
        print(f"  {group:7s} {mode:12s} SR {sr:.2f} ({len(rows)} episodes)  final distance {np.mean([r['final_distance_m'] for r in rows]):.2f} m  "
              f"contacts / step {contact:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
