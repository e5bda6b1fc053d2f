"""`navwm-choose-weights`: choose the foresight scorer's weights on the validation split carved from
the TRAINING scenes (navwm.data.validation), never on test.

    navwm-choose-weights --ckpt checkpoints/navwm --data data/benchmark --out checkpoints/navwm/foresight_weights.json

1. `predict_offline(split="val")` runs the checkpoint (with its critic: the checkpoint's critic/ or
   --critic) on up to --max-samples samples of the held-out training scenes and saves every
   candidate's goal progress, safety and intent log-probability (scores_progress / _safety /
   _intent) in --predictions (default: beside --out).
2. `grid_search` scores every (w_p, w_s, w_i, R) of the grid on those saved terms (R: the critic's
   trust radius, from the saved critic_obs_distance): the objective is
   the mean ATE (waypoint-spacing units) of the candidate the foresight score picks; the grid holds
   w_p = w_s = 0 (the intent prior alone), so the choice never does worse than it on validation.
   Ties go to the smaller total weight (the simpler score).
3. The weights file records the split (the carve's held-out scenes), the goal offsets, the sample
   count, the objective of the chosen weights and of the intent prior alone, and the grid.
4. `--closed-loop-goal W,...` (optional) then chooses the goal weight in the closed loop, on
   validation episodes (`navwm-episodes --validation`: the same carve's held-out TRAINING scenes,
   checked episode by episode): the offline choice's other weights are kept, each goal weight drives
   the foresight planner through the episodes (`navwm.eval.rollout`, slide contacts), and the most
   successes win, then the fewest contacts a step, then the offline goal weight. The offline ATE
   (the recorded 4-step path) and the closed loop (reaching the goal) pull the goal weight apart:
   the shipped 2.0 was chosen this way where the ATE chose 0.5. `closed_loop_sweep` does it; the
   weights file records every weight's SR and contacts under `chosen_on["closed_loop"]`.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

from navwm.eval import metrics

PROGRESS_GRID = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)  # per step of predicted progress
SAFETY_GRID = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0)  # per unit of the safety term, in [-1, 0]
INTENT_GRID = (0.0, 1.0)  # the scale is free (argmax): w_i = 1, or no prior at all
TRUST_GRID = (5.0, 10.0, 20.0, 40.0, float("inf"))  # steps: progress counts while the critic puts the goal this near
GOAL_GRID = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0)  # per spacing unit of the goal scorer; searched only where the predictions hold it


def pick_ate(terms: dict[str, np.ndarray], w: tuple[float, ...], waypoints: np.ndarray, gt: np.ndarray) -> tuple[float, np.ndarray]:
    """(mean ATE over samples, picks (S,)) of the foresight score w_p [d0 <= R] progress + w_s safety +
    w_i intent on saved terms (S, K) each (terms["d0"] (S,): the critic's steps to the goal), w =
    (w_p, w_s, w_i[, R[, w_g]]) (w_g: the goal scorer's weight, terms["goal"]); waypoints (S, K, N, 3), gt (S, N, 3) spacing units."""
    trust = w[3] if len(w) > 3 else float("inf")
    gate = (terms["d0"] <= trust)[:, None] if "d0" in terms and np.isfinite(trust) else 1.0
    total = w[0] * gate * terms["progress"] + w[1] * terms["safety"] + w[2] * terms["intent"]
    if len(w) > 4 and w[4] > 0:
        total = total + w[4] * terms["goal"]
    pick = np.argmax(np.where(np.isnan(total), -np.inf, total), axis=1)
    chosen = waypoints[np.arange(len(pick)), pick]
    return float(metrics.ate(chosen, gt).mean()), pick


def grid_search(terms: dict[str, np.ndarray], waypoints: np.ndarray, gt: np.ndarray, probs: np.ndarray) -> dict:
    """Every grid point's ATE and share leaving the top-1 intent candidate; the best first."""
    top1 = np.argmax(probs, axis=1)
    rows = []
    trusts = TRUST_GRID if "d0" in terms else (float("inf"),)
    goals = GOAL_GRID if "goal" in terms else (0.0,)
    for w in itertools.product(PROGRESS_GRID, SAFETY_GRID, INTENT_GRID, trusts, goals):
        if w[0] + w[1] + w[2] + w[4] == 0 or (w[0] == 0 and np.isfinite(w[3])):  # a trust radius without progress is the same score
            continue
        a, pick = pick_ate(terms, w, waypoints, gt)
        rows.append({"progress": w[0], "safety": w[1], "intent": w[2], "trust_steps": w[3], "goal": w[4], "ate": a,
                     "leaves_top1": float((pick != top1).mean())})  # fmt: skip
    # Ties: the smaller total weight, then the larger trust radius (the simpler score).
    rows.sort(key=lambda r: (round(r["ate"], 9), r["progress"] + r["safety"] + r["intent"] + r["goal"], -r["trust_steps"]))
    intent_only = next(r for r in rows if r["progress"] == 0 and r["safety"] == 0 and r["intent"] == 1.0 and r["goal"] == 0)
    return {"best": rows[0], "intent_only": intent_only, "grid": rows}


def parse_goal_weights(text: str) -> tuple[float, ...]:
    """"0.5,1,2" -> (0.5, 1.0, 2.0): finite, >= 0, at least one, no repeats."""
    try:
        ws = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise ValueError(f"--closed-loop-goal takes comma-separated goal weights, e.g. 0.5,1,2,4; got {text!r}") from None
    if not ws or any(not np.isfinite(w) or w < 0 for w in ws) or len(set(ws)) != len(ws):
        raise ValueError(f"--closed-loop-goal takes distinct finite goal weights >= 0, got {text!r}")
    return ws


def check_validation_episodes(episodes, carve) -> None:
    """Refuse episodes outside the carve's held-out training scenes (e.g. the test episodes)."""
    held = {(ds, t) for ds, names in carve.val.items() for t in names}
    outside = [ep.id for ep in episodes if (ep.dataset, ep.traj) not in held]
    if outside:
        raise ValueError(f"{len(outside)} of {len(episodes)} episodes are not on the validation carve's held-out training scenes "
                         f"(e.g. {outside[0]}): cut them with navwm-episodes --validation, never from test")  # fmt: skip


def closed_loop_sweep(run_episodes, goals: tuple[float, ...], offline_goal: float) -> dict:
    """run_episodes(goal weight) -> rollout summaries (dicts with success, collisions, steps), for each
    weight; the most successes win, then the fewest contacts a step, then the weight nearest the
    offline choice. Returns {"chosen": w, "compared": [{goal, successes, episodes, sr, contacts_per_step}]}."""
    rows = []
    for w in goals:
        res = run_episodes(w)
        steps = sum(int(r["steps"]) for r in res)
        rows.append({"goal": float(w), "successes": int(sum(bool(r["success"]) for r in res)), "episodes": len(res),
                     "sr": metrics.success_rate([r["success"] for r in res]) if res else float("nan"),
                     "contacts_per_step": float(sum(int(r["collisions"]) for r in res) / max(steps, 1))})  # fmt: skip
    best = min(rows, key=lambda r: (-r["successes"], round(r["contacts_per_step"], 9), abs(r["goal"] - offline_goal)))
    return {"chosen": best["goal"], "compared": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="navwm-choose-weights", description="Choose the foresight scorer's weights on the validation split of the training scenes.")
    p.add_argument("--ckpt", required=True, help="NavWM checkpoint folder")
    p.add_argument("--data", required=True, help="GNM root (the carve comes from its train split)")
    p.add_argument("--out", required=True, help="weights file to write (e.g. CKPT/foresight_weights.json)")
    p.add_argument("--critic", default=None, help="critic folder (default: CKPT/critic)")
    p.add_argument("--predictions", default=None, help="predictions npz of the validation samples (reused when it exists)")
    p.add_argument("--max-samples", type=int, default=96)
    p.add_argument("--goal-offset", type=int, nargs=2, default=None, metavar=("LO", "HI"), help="goal offsets (default: the training range N..20)")
    p.add_argument("--val-scenes", type=int, default=2)
    p.add_argument("--steps", type=int, default=None, help="Euler steps of the world model")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    g = p.add_argument_group("the goal weight in the closed loop (step 4)")
    g.add_argument("--closed-loop-goal", default=None, metavar="W,...", help="goal weights to compare in the closed loop, e.g. 0.5,1,2,4")
    g.add_argument("--episodes", default=None, help="validation episodes (navwm-episodes --validation); needed with --closed-loop-goal")
    g.add_argument("--max-episodes", type=int, default=12, help="evenly spaced episodes of each group of --episodes")
    g.add_argument("--execute", type=int, default=2, help="waypoints executed per decision")
    g.add_argument("--precision", default="float32", choices=("float32", "bfloat16"))
    a = p.parse_args(argv)
    goals = None
    if a.closed_loop_goal is not None:
        try:
            goals = parse_goal_weights(a.closed_loop_goal)
        except ValueError as e:
            print(f"navwm-choose-weights: {e}", file=sys.stderr)
            return 2
        if not a.episodes or not Path(a.episodes).is_file():
            print(f"navwm-choose-weights: --closed-loop-goal needs --episodes, a validation episodes file (got {a.episodes!r})", file=sys.stderr)
            return 2
        from navwm.data.validation import carve_validation
        from navwm.eval.episodes import load_episodes

        try:  # before any model runs: episodes from test are refused
            episodes = load_episodes(a.episodes, limit=a.max_episodes)
            check_validation_episodes(episodes, carve_validation(a.data, a.val_scenes, a.seed))
        except ValueError as e:
            print(f"navwm-choose-weights: {a.episodes}: {e}", file=sys.stderr)
            return 2
    import torch

    from navwm.eval.offline import OfflineConfig, load_predictions, predict_offline
    from navwm.eval.scorers import ForesightWeights
    from navwm.inference import Predictor
    from navwm.model.critic import GoalDistanceCritic

    torch.set_num_threads(max(1, a.threads))
    for what, path in (("--ckpt", a.ckpt), ("--data", a.data)):
        if not Path(path).is_dir():
            print(f"navwm-choose-weights: {what} {path} is not a folder", file=sys.stderr)
            return 2
    out = Path(a.out)
    npz = Path(a.predictions) if a.predictions else out.with_name(out.stem + "_val_predictions.npz")
    if not npz.is_file():
        pred = Predictor.from_pretrained(a.ckpt)
        if a.critic:
            pred.attach_critic(GoalDistanceCritic.from_pretrained(a.critic))
        if pred.critic is None:
            print(f"navwm-choose-weights: {a.ckpt} has no critic/ folder and no --critic was given", file=sys.stderr)
            return 2
        pred.foresight_weights = None  # the terms are saved one by one; the weights are what this chooses
        cfg = OfflineConfig(max_samples=a.max_samples, split="val", val_scenes=a.val_scenes, seed=a.seed, steps=a.steps,
                            goal_offset=tuple(a.goal_offset) if a.goal_offset else None, planner_scorer="progress")  # fmt: skip
        predict_offline(pred, a.data, npz, cfg)
    meta, arr = load_predictions(npz)
    if meta.get("split") != "val":
        print(f"navwm-choose-weights: {npz} holds {meta.get('split')!r} samples; weights are chosen on the validation split only", file=sys.stderr)
        return 2
    missing = [k for k in ("scores_progress", "scores_safety", "scores_intent") if k not in arr]
    if missing:
        print(f"navwm-choose-weights: {npz} lacks {missing} (a checkpoint without a critic or world reasoning?)", file=sys.stderr)
        return 2
    terms = {k: arr[f"scores_{k}"] for k in ("progress", "safety", "intent")}
    if "scores_goal" in arr:  # a goal estimate (a goal head, or the critic's pose head): its weight is searched too
        terms["goal"] = arr["scores_goal"]
    if "critic_obs_distance" in arr:
        terms["d0"] = arr["critic_obs_distance"]
    res = grid_search(terms, arr["waypoints"], arr["gt"], arr["probs"])
    b = res["best"]
    chosen_on = {"split": "val", "carve": meta["validation_split"], "samples": int(len(arr["gt"])), "goal_offset": meta["goal_offset"],
                 "objective": "mean ATE (spacing units) of the picked candidate", "ate": b["ate"], "leaves_top1": b["leaves_top1"],
                 "intent_only_ate": res["intent_only"]["ate"], "predictions": str(npz), "checkpoint": str(a.ckpt),
                 "grid": {"progress": PROGRESS_GRID, "safety": SAFETY_GRID, "intent": INTENT_GRID, "goal": GOAL_GRID if "goal" in terms else (0.0,)}}  # fmt: skip
    chosen_on["grid"]["trust_steps"] = [None if np.isinf(t) else t for t in (TRUST_GRID if "d0" in terms else (float("inf"),))]
    goal = b["goal"]
    if goals is not None:
        try:
            goal, chosen_on["closed_loop"] = _closed_loop_goal(a, b, chosen_on, goals, episodes)
        except ValueError as e:
            print(f"navwm-choose-weights: {e}", file=sys.stderr)
            return 2
        print(f"navwm-choose-weights: closed loop: " + ", ".join(f"goal {r['goal']:g} {r['successes']}/{r['episodes']}" for r in chosen_on["closed_loop"]["compared"])
              + f" -> goal {goal:g}", flush=True)  # fmt: skip
    ForesightWeights(progress=b["progress"], safety=b["safety"], intent=b["intent"], goal=goal, trust_steps=b["trust_steps"], chosen_on=chosen_on).save(out)
    print(f"navwm-choose-weights: {out}: progress {b['progress']}, safety {b['safety']}, intent {b['intent']}, goal {goal}, trust {b['trust_steps']} steps; "
          f"validation ATE {b['ate']:.3f} "
          f"(intent alone {res['intent_only']['ate']:.3f}), leaves the top-1 intent candidate on {100 * b['leaves_top1']:.0f} % of {len(arr['gt'])} samples")  # fmt: skip
    return 0


def _closed_loop_goal(a, best: dict, chosen_on: dict, goals: tuple[float, ...], episodes) -> tuple[float, dict]:
    """Step 4: the goal weight that drives the foresight planner to the most validation goals."""
    import dataclasses

    from navwm.data.gnm import GNMRoot
    from navwm.eval.planner import PlannerConfig
    from navwm.eval.rollout import RolloutConfig, load_episode_data, run_rollout
    from navwm.eval.scorers import ForesightWeights
    from navwm.inference import Predictor
    from navwm.model.critic import GoalDistanceCritic

    pred = Predictor.from_pretrained(a.ckpt, precision=a.precision)
    if a.critic:
        pred.attach_critic(GoalDistanceCritic.from_pretrained(a.critic))
    if pred.critic is None:
        raise ValueError(f"{a.ckpt} has no critic/ folder and no --critic was given")
    gnm = GNMRoot(a.data)
    data = [load_episode_data(ep, gnm, pred.cfg.frames.context) for ep in episodes]
    rc = RolloutConfig(mode="closed_loop", policy="foresight", execute=a.execute, seed=a.seed,
                       planner=PlannerConfig(scorer="foresight", steps=a.steps, seed=a.seed, imagine="scored"))  # fmt: skip

    def run(w: float) -> list[dict]:
        weights = ForesightWeights(progress=best["progress"], safety=best["safety"], intent=best["intent"], goal=w,
                                   trust_steps=best["trust_steps"], chosen_on=chosen_on)  # fmt: skip
        res = [run_rollout(d, pred, dataclasses.replace(rc, planner=dataclasses.replace(rc.planner, weights=weights))) for d in data]
        print(f"navwm-choose-weights: closed loop, goal {w:g}: {sum(r['success'] for r in res)}/{len(res)}", flush=True)
        return res

    sweep = closed_loop_sweep(run, goals, best["goal"])
    sweep.update(objective="successes (goal within 0.5 m), then contacts per step", offline_goal=best["goal"],
                 episodes=f"{len(episodes)} evenly spaced of {a.episodes}",
                 protocol=f"closed loop, foresight planner, execute {a.execute}, {a.precision}, slide contacts")  # fmt: skip
    return sweep["chosen"], sweep


if __name__ == "__main__":
    sys.exit(main())
