"""How much would a better goal reader win in the closed loop? (issue 14)

    python bench/goal_oracle.py --ckpt checkpoints/navwm --reading model true true:3 --group seen [--max-episodes 40]

The foresight planner steers by the goal estimate (the critic's pose head reading the goal image
against the current frame; navwm.inference.Predictor.estimate_goal). This probe replaces that reading,
in the closed loop on the committed test episodes, by

    model        the checkpoint's own reading (the report's run)
    reader=DIR   a goal reader folder (navwm-train-goal-reader) attached in place of the checkpoint's
    true         the goal's true pose in the robot frame (privileged: what a perfect goal reader gives)
    true:S       the true pose with Gaussian bearing noise of S degrees and range noise of S % per
                 decision (a reader of that accuracy)
    bearing      the checkpoint's bearing at the true range, and
    range        the true bearing at the checkpoint's range: which of the two parts of the reading
                 costs the episodes
    gain:G       the checkpoint's reading with its bearing multiplied by G (clipped to +-180 degrees):
                 the pose head shrinks off-axis bearings toward the heading, does a stretch help
    floor:M      the checkpoint's reading with its range raised to at least M metres (bearing kept):
                 does a short range reading (the unseen forest's goals read at a third of their
                 range) cost the episodes
    near=DIR:M   the checkpoint's reading, replaced by the pose head of the critic in DIR (e.g. one
                 trained on approach views) whenever the checkpoint's own range reads below M metres:
                 a near-goal reader beside the far one
    inview       the true pose while the goal is in view (inside the field of view, the straight line
                 free: navwm.eval.episodes.goal_visibility from the decision's pose), the checkpoint's
                 reading otherwise: what a reader perfect on what one frame shows would win
    outview      the reverse: the checkpoint's reading while the goal is in view, the true pose
                 otherwise (what a memory or a search that always knew an unseen goal would win)

and prints SR (95 % Wilson), goals in view / not reached, contact steps, and how far the reading was
off along the rollouts (median bearing error to goals >= 1 m away, median range ratio read / true), so
the ceiling of the goal term and the accuracy a goal reader needs are measured before one is trained. Everything else is the
report's closed loop (execute 2, slide contacts, 1.5 x budget, `imagine="scored"`). Options --memory,
--steer, --primitives, --near-goal, --seek-goal, --approach-radius and --goal-measure as in navwm-eval. One process; run one group per core.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--episodes", default=None, help="episode list (default: the committed one)")
    p.add_argument("--group", default="seen", choices=("seen", "unseen"))
    p.add_argument("--max-episodes", type=int, default=40, help="evenly spaced episodes of the group (the report's 40)")
    p.add_argument("--reading", nargs="+", default=["model", "true"])
    p.add_argument("--memory", default=None, help="e.g. bumps,escape (navwm-eval --memory)")
    p.add_argument("--steer", default="", help="e.g. 4,8 (navwm-eval --steer)")
    p.add_argument("--primitives", default="", help="e.g. 0:0.6,0:-0.6 (navwm-eval --primitives: forward step, turn rad per step)")
    p.add_argument("--near-goal", type=float, default=0.0, help="metres (navwm-eval --near-goal: no intent term within this radius of the goal estimate)")
    p.add_argument("--near-progress", type=float, default=None, help="with --near-goal: the progress weight within it (PlannerConfig.near_progress)")
    p.add_argument("--goal-weight", type=float, default=None, help="the foresight weights' goal weight (default: the checkpoint's)")
    p.add_argument("--safety-weight", type=float, default=None, help="the foresight weights' safety weight (default: the checkpoint's)")
    p.add_argument("--goal-trust", type=float, default=None, help="ForesightWeights.goal_trust_steps: the goal term only while the critic's steps are at most this")
    p.add_argument("--seek-goal", type=float, default=0.0, help="metres (navwm-eval --seek-goal: an arc to the goal estimate within it)")
    p.add_argument("--approach-radius", type=float, default=0.0, help="metres (navwm-eval --approach-radius: one waypoint a decision within it)")
    p.add_argument("--goal-measure", default="end", choices=("end", "path"), help="navwm-eval --goal-measure")
    p.add_argument("--goal-verifier", action="store_true", help="navwm-eval --goal-verifier: near goals read with the checkpoint's goal_verifier/ too")
    p.add_argument("--verifier-gate", type=float, default=None, metavar="P",
                   help="with --goal-verifier: GoalVerifierConfig.confidence_gate (the coarse softmax peak below which the goal is read as beyond the grid)")
    p.add_argument("--verifier-near", type=float, default=None, metavar="M",
                   help="with --goal-verifier: GoalVerifierConfig.near_m (the verifier is consulted while the critic reads the goal within M metres)")
    p.add_argument("--execute", type=int, default=2)
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None, help="write the per-episode outcomes here")
    p.add_argument("--progress", action="store_true", help="print each episode's outcome as it ends")
    p.add_argument("--record-states", default=None, metavar="NPZ",
                   help="save every decision's state (episode's dataset / trajectory / goal frame, the robot's world pose) of the first "
                        "--reading here: training states for the critic (navwm-train-critic --loop-states), from episodes of the "
                        "training scenes (navwm-episodes --carve-train), never of test")
    a = p.parse_args()

    import torch

    from navwm.data.gnm import GNMRoot
    from navwm.eval import metrics
    from navwm.eval.episodes import DEFAULT_EPISODES, goal_visibility, load_episodes
    from navwm.eval.memory import MemoryConfig
    from navwm.eval.planner import PlannerConfig
    from navwm.eval.rollout import RolloutConfig, load_episode_data, start_rollout, step, summarize
    from navwm.geometry import to_local, wrap_angle
    from navwm.inference import Predictor, default_precision

    torch.set_num_threads(a.threads)
    from navwm.model.goal_reader import GoalReader

    readers = {}  # reading -> (kind, noise, reader or None); checked before anything runs
    try:
        for reading in a.reading:
            kind, _, noise = reading.partition(":")
            if kind.startswith("reader="):
                readers[reading] = ("model", 0.0, GoalReader.from_pretrained(kind.split("=", 1)[1]))
            elif kind.startswith("near=") and noise.replace(".", "", 1).isdigit() and float(noise) > 0:
                from navwm.model.critic import GoalDistanceCritic

                readers[reading] = ("near", float(noise), GoalDistanceCritic.from_pretrained(kind.split("=", 1)[1]).eval())
            elif kind in ("model", "bearing", "range", "inview", "outview") and not noise or kind == "true" and (not noise or noise.replace(".", "", 1).isdigit()) \
                    or kind in ("gain", "floor") and noise.replace(".", "", 1).isdigit() and float(noise) > 0:  # fmt: skip
                readers[reading] = (kind, float(noise or 0.0), None)
            else:
                raise ValueError(f"--reading {reading!r}: model, reader=DIR, true, true:S, bearing, range, inview, outview, gain:G (G > 0), floor:M (M > 0) or near=DIR:M (M > 0)")
        pr = Predictor.from_pretrained(a.ckpt, precision=a.precision or default_precision())
        shipped_reader = pr.goal_reader
        if a.verifier_gate is not None or a.verifier_near is not None:
            import dataclasses

            if pr.goal_verifier is None or not a.goal_verifier:
                raise ValueError(f"--verifier-gate / --verifier-near need --goal-verifier and a checkpoint with a goal_verifier/ ({a.ckpt})")
            over = {k: v for k, v in (("confidence_gate", a.verifier_gate), ("near_m", a.verifier_near)) if v is not None}
            pr.goal_verifier.config = dataclasses.replace(pr.goal_verifier.config, **over)  # validated by the config
        for kind, _, reader in readers.values():  # a reader for frames of another size is refused here
            if reader is not None and kind != "near":
                pr.attach_goal_reader(reader)
        pr.attach_goal_reader(shipped_reader)
        gnm = GNMRoot(a.data)
        eps = load_episodes(a.episodes or DEFAULT_EPISODES, groups=(a.group,), limit=a.max_episodes)  # evenly spaced, as navwm-eval
        data = [load_episode_data(e, gnm, pr.cfg.frames.context, with_scene=True) for e in eps]
        steer = tuple(float(x) for x in a.steer.split(",") if x)
        steer = tuple(-d for d in reversed(steer)) + steer
        try:
            prims = tuple(tuple(float(v) for v in item.split(":")) for item in a.primitives.split(",") if item)
        except ValueError:
            raise ValueError(f"--primitives {a.primitives!r}: V:W,... (forward step, turn rad per step)") from None
        planner = PlannerConfig(scorer="foresight", imagine="scored", steer=steer, primitives=prims, near_goal=a.near_goal, near_progress=a.near_progress,
                                approach_radius=a.approach_radius, goal_measure=a.goal_measure, verify_goal=a.goal_verifier,
                                seek_goal=a.seek_goal)  # fmt: skip
        memory = MemoryConfig.from_parts(a.memory) if a.memory else None
        if a.goal_weight is not None or a.goal_trust is not None or a.safety_weight is not None:
            import dataclasses

            w = pr.foresight_weights
            if w is None:
                raise ValueError(f"--goal-weight / --goal-trust / --safety-weight: {a.ckpt} has no foresight_weights.json to change")
            over = {k: v for k, v in (("goal", a.goal_weight), ("goal_trust_steps", a.goal_trust), ("safety", a.safety_weight)) if v is not None}
            planner = dataclasses.replace(planner, weights=dataclasses.replace(w, **over))  # validated by ForesightWeights
        rc = RolloutConfig(mode="closed_loop", policy="foresight", execute=a.execute, planner=planner, memory=memory)
    except (ValueError, OSError, RuntimeError) as e:  # a bad flag, checkpoint, reader or episode list: one line
        raise SystemExit(f"bench/goal_oracle.py: error: {e}") from None
    model_estimate = pr.estimate_goal
    out = {}
    states: list[tuple] = []
    for reading in a.reading:
        record = states if a.record_states and reading == a.reading[0] else None
        kind, sigma, reader = readers[reading]
        pr.attach_goal_reader(reader if reader is not None and kind != "near" else shipped_reader)
        errors = []  # per decision: bearing error deg, range read / true, true range m, true bearing deg, step
        rng = np.random.default_rng(0)
        res = []
        t0 = time.perf_counter()
        for ep, d in zip(eps, data):
            state = {}

            def truth(d, st):
                pose = st.pose
                xy, yaw = to_local(d.goal_pose[None, :2], np.array([d.goal_pose[2]]), pose[:2], float(pose[2]))
                return xy[0], float(wrap_angle(yaw[0]))

            def logged(enc, goal, spacing=None, verify=False, d=d, state=state, ep=ep):
                if record is not None:
                    record.append((ep.dataset, ep.traj, ep.goal, *map(float, state["st"].pose)))
                est = state["read"](enc, goal, spacing=spacing, verify=verify)  # the checkpoint's reading (with a near reader, near=DIR:M)
                xy, _ = truth(d, state["st"])
                r = float(np.hypot(*xy))
                if r >= 1.0:
                    db = np.arctan2(est[1], est[0]) - np.arctan2(xy[1], xy[0])
                    errors.append((abs(np.degrees(np.arctan2(np.sin(db), np.cos(db)))), float(np.hypot(*est[:2])) * d.spacing / r,
                                   r, float(np.degrees(np.arctan2(xy[1], xy[0]))), state["st"].steps))  # fmt: skip
                return est

            def true_estimate(enc, goal, spacing=None, verify=False, d=d, state=state):
                xy, yaw = truth(d, state["st"])
                r, b = float(np.hypot(*xy)), float(np.arctan2(xy[1], xy[0]))
                if sigma:
                    r *= max(0.05, 1.0 + rng.normal(0.0, sigma / 100.0))
                    b += np.deg2rad(rng.normal(0.0, sigma))
                x, y = r * np.cos(b) / d.spacing, r * np.sin(b) / d.spacing
                return np.array([x, y, yaw, r / d.spacing])

            def provider(st, obs, d=d, state=state):
                state["st"] = st
                return d.goal_frame

            def mixed(enc, goal, spacing=None, verify=False, d=d, state=state, keep=kind):
                est = logged(enc, goal, spacing=spacing, verify=verify)  # logged: the model's own reading's errors
                xy, yaw = truth(d, state["st"])
                r_true, b_true = float(np.hypot(*xy)) / d.spacing, float(np.arctan2(xy[1], xy[0]))
                r_est, b_est = float(np.hypot(*est[:2])), float(np.arctan2(est[1], est[0]))
                if keep == "bearing":
                    return _polar(est, r_true, b_est)
                if keep == "range":
                    return _polar(est, r_est, b_true)
                if keep == "floor":
                    return _polar(est, max(r_est, sigma / d.spacing), b_est)
                return _polar(est, r_est, float(np.clip(sigma * b_est, -np.pi, np.pi)))  # gain:G

            def near(enc, goal, spacing=None, verify=False, d=d, reader=reader, radius=sigma, base=model_estimate):
                est = base(enc, goal, spacing=spacing, verify=verify)
                if float(np.hypot(*est[:2])) * d.spacing < radius:
                    z = torch.as_tensor(enc.obs_latent).float()
                    g = torch.as_tensor(enc.goal_latent if enc.goal_latent is not None else pr.encode_images(goal)).float()
                    with torch.no_grad():
                        out = reader(z, g)
                    est = np.array([*map(float, out["pose"][0][:3]), est[3]])
                return est

            def by_view(enc, goal, spacing=None, verify=False, d=d, state=state, keep=kind):
                est = logged(enc, goal, spacing=spacing, verify=verify)  # logged: the model's own reading's errors
                seen = goal_visibility(state["st"].pose, d.goal_pose, d.scene.occupancy, d.intrinsics.hfov_deg) == "in_view"
                return true_estimate(enc, goal) if seen == (keep == "inview") else est

            state["read"] = near if kind == "near" else model_estimate
            pr.estimate_goal = logged if kind in ("model", "near") else mixed if kind in ("bearing", "range", "gain", "floor") \
                else by_view if kind in ("inview", "outview") else true_estimate  # fmt: skip
            st = start_rollout(d, pr, rc, goal_provider=provider)
            while not st.done:
                step(st)
            res.append(summarize(st))
            if a.progress:
                print(f"  [{reading}] {len(res)}/{len(data)} {d.id}: {'success' if res[-1]['success'] else res[-1]['reason']} "
                      f"after {res[-1]['steps']} steps ({time.perf_counter() - t0:.0f} s)", flush=True)
        pr.estimate_goal = model_estimate
        pr.attach_goal_reader(shipped_reader)
        ok = [r["success"] for r in res]
        sr = metrics.success_rate(ok)
        lo, hi = metrics.wilson_interval(int(sum(ok)), len(ok))
        views = [r.get("goal_at_start") for r in res]
        inv = sum(1 for s, v in zip(ok, views) if s and v == "in_view"), views.count("in_view")
        other = sum(1 for s, v in zip(ok, views) if s and v != "in_view"), len(views) - views.count("in_view")
        contact = float(np.mean([r["collisions"] / r["steps"] if r["steps"] else 0.0 for r in res]))
        err = np.asarray(errors).reshape(-1, 5)  # bearing error deg, range ratio, true range m, true bearing deg, step
        out[reading] = {"episodes": [{"id": e.id, "success": bool(r["success"]), "goal_at_start": r.get("goal_at_start"),
                                      "seek_picks": r.get("seek_picks", 0)} for e, r in zip(eps, res)],
                        "readings": err.tolist()}  # fmt: skip
        off = f"  reading off by {np.median(err[:, 0]):.1f} deg, range x{np.median(err[:, 1]):.2f} ({len(err)} decisions)" if len(err) else ""
        print(f"{reading:10s} SR {sr:.2f} [{lo:.2f}, {hi:.2f}]  in view {inv[0]}/{inv[1]}  other {other[0]}/{other[1]}  "
              f"contact steps {100 * contact:.1f} %{off}  seek picks {sum(r.get('seek_picks', 0) for r in res)}  ({time.perf_counter() - t0:.0f} s)", flush=True)
    if a.record_states:
        _save_states(a.record_states, states)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"ckpt": a.ckpt, "group": a.group, "memory": a.memory, "steer": a.steer, "runs": out}, f, indent=1)


def _save_states(path: str, states: list[tuple]) -> None:
    """The recorded decisions as an npz (written, then renamed): dataset, traj (str), goal (frame index),
    pose (world x, y metres, yaw)."""
    from pathlib import Path

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez(tmp, dataset=np.array([s[0] for s in states]), traj=np.array([s[1] for s in states]),
             goal=np.array([s[2] for s in states], np.int64), pose=np.array([s[3:6] for s in states], np.float64).reshape(-1, 3))  # fmt: skip
    tmp.replace(path)
    print(f"bench/goal_oracle.py: {len(states)} decision states -> {path}", flush=True)


def _polar(est: np.ndarray, r: float, b: float) -> np.ndarray:
    """The goal estimate `est` (x, y, yaw, steps) with its position replaced by range r (spacing units) at bearing b (rad)."""
    return np.array([r * np.cos(b), r * np.sin(b), est[2], est[3]])


if __name__ == "__main__":
    main()
