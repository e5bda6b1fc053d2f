"""How closed-loop episodes end (issue 14): each rollout episode sorted into one outcome, from its
recorded path alone, so that a planner change can be read by what it fixes.

    reached    the success criterion (within the success radius of the goal at some step);
    near miss  not reached, but the path came within `near_m` (1 m) of the goal: the robot passed
               it, aimed a little off (the pose head's range error at 1-2 m is about 1 m);
    wall       not reached nor near, and at least `wall_share` (30 %) of the executed steps touched
               an obstacle: it pushed against something;
    lost       the rest: it ended somewhere else without coming near.

Beside the outcome, per episode: the closest approach to the goal (m), the final distance (m), how
far the robot overshot the route's end (m from the goal, past it along the route's last direction;
0 when it stopped short), the share of contact steps, and the progress along the recorded route
(the index of the route pose nearest to the end position, as a fraction of the route).

Inputs are the episode dicts of a rollout file (navwm.eval.rollout.summarize): `path` and `gt` are
(T, 3) world poses (x, y metres, yaw); the goal is the route's last pose.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from navwm.eval import metrics

OUTCOMES = ("reached", "near miss", "wall", "lost")


def episode_outcome(ep: dict, near_m: float = 1.0, wall_share: float = 0.3) -> dict:
    """One episode's outcome and figures (module docstring). ValueError names the episode whose
    path or route is missing or not (T, >= 2) finite poses."""
    name = ep.get("id", "?")
    try:
        path = np.asarray(ep["path"], np.float64)[:, :2]
        route = np.asarray(ep["gt"], np.float64)[:, :2]
    except (KeyError, IndexError, TypeError, ValueError):
        raise ValueError(f"episode {name}: needs 'path' and 'gt' as (T, >= 2) poses") from None
    if len(path) == 0 or len(route) == 0 or not (np.isfinite(path).all() and np.isfinite(route).all()):
        raise ValueError(f"episode {name}: 'path' / 'gt' empty or not finite")
    goal = route[-1]
    dist = np.linalg.norm(path - goal, axis=1)
    direction = route[-1] - route[-2] if len(route) >= 2 else np.zeros(2)
    norm = float(np.linalg.norm(direction))
    overshoot = max(0.0, float((path[-1] - goal) @ (direction / norm))) if norm > 1e-9 else 0.0
    steps = int(ep.get("steps", len(path) - 1))
    contact = float(ep.get("collisions", 0)) / steps if steps else 0.0
    nearest = int(np.argmin(np.linalg.norm(route - path[-1], axis=1)))
    progress = nearest / (len(route) - 1) if len(route) > 1 else 1.0
    if ep.get("success"):
        outcome = "reached"
    elif dist.min() <= near_m:
        outcome = "near miss"
    elif contact >= wall_share:
        outcome = "wall"
    else:
        outcome = "lost"
    return {"id": name, "group": ep.get("group"), "goal_at_start": ep.get("goal_at_start"), "outcome": outcome,
            "closest_m": float(dist.min()), "final_m": float(dist[-1]), "overshoot_m": overshoot,
            "contact_share": contact, "route_progress": float(progress)}  # fmt: skip


def summarize_outcomes(episodes: list[dict], **kw) -> dict:
    """Counts of each outcome, overall and per start-view class of the goal (in_view / beside /
    hidden, or "?" where the rollout did not record it), and the near misses' median closest approach."""
    rows = [episode_outcome(e, **kw) for e in episodes]
    out: dict = {}
    for view in ["all"] + sorted({str(r["goal_at_start"] or "?") for r in rows}):
        mine = [r for r in rows if view == "all" or str(r["goal_at_start"] or "?") == view]
        near = [r["closest_m"] for r in mine if r["outcome"] == "near miss"]
        out[view] = {"n": len(mine), **{o: sum(r["outcome"] == o for r in mine) for o in OUTCOMES},
                     "near_miss_closest_m": float(np.median(near)) if near else float("nan"),
                     "overshoot_m": metrics.finite_mean([r["overshoot_m"] for r in mine if r["outcome"] != "reached"])}  # fmt: skip
    return out


def load_rollout_files(paths: list[str | os.PathLike]) -> list[tuple[str, dict]]:
    """(name, rollout file) for each JSON file, or each `rollouts/*.json` of an evaluation folder."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted((p / "rollouts").glob("*.json")) if (p / "rollouts").is_dir() else sorted(p.glob("*.json"))
            if not found:
                raise FileNotFoundError(f"{p}: no rollout files (rollouts/*.json)")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such rollout file or folder")
    out = []
    for f in files:
        try:
            run = json.loads(f.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{f}: not a rollout file ({e})") from None
        if not isinstance(run, dict) or "episodes" not in run:
            raise ValueError(f"{f}: not a rollout file (no 'episodes')")
        out.append((f.stem, run))
    return out
