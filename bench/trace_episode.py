"""One closed-loop episode, decision by decision: where the goal truly is and where it is read (issue 14)

    python bench/trace_episode.py EPISODE_ID [--episodes runs/val_episodes.json] [--ckpt checkpoints/navwm]
        [--near-goal 2] [--near-progress W] [--memory goal,...] [--group seen] [--goal-verifier] [--seek-goal M]

Runs the report's closed loop (foresight, execute 2, slide contacts, `imagine="scored"`) on one episode
of the list and prints, per decision: the step, the goal's true range (m) and bearing (degrees, robot
frame) before the decision, the goal estimate the planner was given (the critic's reading, or with
--memory the fused one: the measurement is what is printed), the pick, the true range after the
executed steps, and the planner's explanation. Then success and the final distance.

Measured on 2026-12-24 (docs/history.md, seventeenth stop), `office_s0016_r000_p0/0` of the validation
carve, the shipped checkpoint with --near-goal 2: the robot drives straight at a goal in view from
10 m, reads it on the wrong side at 1.3 m, and circles 0.55-1.6 m from it for the 34 steps left.
"""

from __future__ import annotations

import argparse
import math

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("episode", help="an episode id of the list, e.g. navwm_office/office_s0016_r000_p0/0")
    p.add_argument("--episodes", default=None, help="episode list (default: the committed one)")
    p.add_argument("--group", default=None, choices=("seen", "unseen"), help="the episode's group (default: either)")
    p.add_argument("--ckpt", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--near-goal", type=float, default=0.0)
    p.add_argument("--near-progress", type=float, default=None)
    p.add_argument("--memory", default="", help="e.g. goal,far_gate=0.1 (navwm-eval --memory)")
    p.add_argument("--execute", type=int, default=2)
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"))
    p.add_argument("--goal-verifier", action="store_true", help="read near goals with the checkpoint's goal_verifier/ too (PlannerConfig.verify_goal)")
    p.add_argument("--seek-goal", type=float, default=0.0, help="metres (navwm-eval --seek-goal: an arc to the goal estimate within it)")
    a = p.parse_args()

    import torch

    from navwm.data.gnm import GNMRoot
    from navwm.eval.episodes import DEFAULT_EPISODES, load_episodes
    from navwm.eval.memory import MemoryConfig
    from navwm.eval.planner import PlannerConfig
    from navwm.eval.rollout import RolloutConfig, _extra_kind, load_episode_data, start_rollout, step, summarize
    from navwm.geometry import to_local
    from navwm.inference import Predictor, default_precision

    torch.set_num_threads(1)
    try:
        eps = [e for e in load_episodes(a.episodes or DEFAULT_EPISODES, groups=(a.group,) if a.group else ("seen", "unseen")) if e.id == a.episode]
        if not eps:
            raise ValueError(f"episode {a.episode!r} is not in {a.episodes or DEFAULT_EPISODES}" + (f" (group {a.group})" if a.group else ""))
        pr = Predictor.from_pretrained(a.ckpt, precision=a.precision or default_precision())
        d = load_episode_data(eps[0], GNMRoot(a.data), pr.cfg.frames.context, with_scene=True)
        planner = PlannerConfig(scorer="foresight", imagine="scored", near_goal=a.near_goal, near_progress=a.near_progress,
                                verify_goal=a.goal_verifier, seek_goal=a.seek_goal)  # fmt: skip
        rc = RolloutConfig(mode="closed_loop", policy="foresight", execute=a.execute, planner=planner,
                           memory=MemoryConfig.from_parts(a.memory) if a.memory else None)  # fmt: skip
    except (ValueError, OSError, RuntimeError) as e:
        raise SystemExit(f"bench/trace_episode.py: error: {e}") from None
    read = {}
    base = pr.estimate_goal

    def logged(enc, goal, spacing=None, verify=False):
        read["est"] = base(enc, goal, spacing=spacing, verify=verify)
        return read["est"]

    pr.estimate_goal = logged

    def goal_from(pose) -> tuple[float, float]:
        xy, _ = to_local(d.goal_pose[None, :2], np.array([d.goal_pose[2]]), pose[:2], float(pose[2]))
        return float(np.hypot(*xy[0])), math.degrees(math.atan2(xy[0, 1], xy[0, 0]))

    st = start_rollout(d, pr, rc, goal_provider=lambda s, obs: d.goal_frame)
    print(f"{a.episode}: goal at start {goal_from(st.pose)[0]:.2f} m, budget {st.budget} steps")
    while not st.done:
        before = st.pose.copy()
        read.pop("est", None)
        step(st)
        r, b = goal_from(before)
        e = read.get("est")
        est = f"{np.hypot(*e[:2]) * d.spacing:5.2f} m {math.degrees(math.atan2(e[1], e[0])):6.1f}" if e is not None else "      -       "
        dl = st.decisions_log[-1] if st.decisions_log else {}
        kind = (_extra_kind(dl) if dl else None) or dl.get("index", "-")  # the planner's own candidates by name
        print(f"step {st.steps:3d}  true {r:5.2f} m {b:6.1f}  read {est}  pick {kind}  -> {goal_from(st.pose)[0]:5.2f} m  "
              f"{str(dl.get('explanation', ''))[:100]}")  # fmt: skip
    res = summarize(st)
    print(f"success {res['success']}  final distance {res['final_distance_m']:.2f} m  ({res['reason']})")


if __name__ == "__main__":
    main()
