"""The app's selection as the rollout API's input: `episode_from_selection` turns the current
observation and goal into `navwm.eval.rollout.EpisodeData` (start pose, goal, recorded poses and
frames, the scene for closed loop). The rollout itself, and every planner, is navwm's.
"""

from __future__ import annotations

import math

import numpy as np

from navwm.eval import rollout as ro


def episode_from_selection(obs, goal, mode: str):
    """`navwm.eval.rollout.EpisodeData` for a rollout from the app's observation toward its goal.

    obs: app.state.Observation; goal: app.state.Goal; mode in rollout.MODES. The recorded
    reference (gt_poses) is the trajectory from t to the goal frame when the goal is a later frame
    of the same trajectory; for a goal placed by a floor click it is the straight line to the goal
    at the dataset spacing (so the step budget scales with the distance), and ATE / RPE then measure
    the deviation from that line. Raises ValueError with the reason when no rollout is possible.
    """
    if goal is None or goal.image is None:
        raise ValueError("a rollout needs a goal image: choose a later frame or click the floor")
    if goal.pose is None:
        raise ValueError("a rollout needs to know where the goal is: use a later frame of this trajectory or a floor click")
    tr, t = obs.traj, obs.t
    g = goal_index(obs, goal)
    if g is not None:
        idx = np.arange(t, g + 1)
        gt = np.concatenate([tr.position[idx], tr.yaw[idx, None]], 1)  # (L+1, 3)
        from app.resources import Resources

        recorded = np.stack([Resources.frame(tr.frames[i]) for i in idx])
    else:
        if mode == "replay":
            raise ValueError("replay follows the recorded path: the goal must be a later frame of this trajectory")
        d = float(np.hypot(*(goal.pose[:2] - obs.pose[:2])))
        n = max(1, int(math.ceil(d / obs.spacing)))
        a = np.linspace(0.0, 1.0, n + 1)[:, None]
        xy = (1 - a) * obs.pose[None, :2] + a * goal.pose[None, :2]
        yaw = np.full((n + 1, 1), math.atan2(goal.pose[1] - obs.pose[1], goal.pose[0] - obs.pose[0]))
        yaw[0, 0] = obs.pose[2]
        gt = np.concatenate([xy, yaw], 1)
        recorded = None
    if len(gt) < 2:
        raise ValueError("the goal is the current frame: pick a later goal")
    scene = intr = cam_h = None
    if obs.world is not None:
        from app.resources import intrinsics_of

        scene, intr = obs.world.scene, intrinsics_of(tr)
        cam_h = float((tr.meta or {}).get("camera_height", scene.camera_height))
    elif mode == "closed_loop":
        raise ValueError(f"closed loop needs a benchmark scene; {tr.dataset}/{tr.name} has none (meta.json)")
    return ro.EpisodeData(
        id=f"{tr.dataset}/{tr.name}@{t}", group="app", start_pose=obs.pose.copy(), goal_pose=np.asarray(goal.pose, float).copy(),
        context=obs.context, obs=obs.obs, goal_frame=goal.image, spacing=obs.spacing, gt_poses=gt,
        recorded_frames=recorded, scene=scene, intrinsics=intr, camera_height=cam_h,
    )  # fmt: skip


def goal_index(obs, goal) -> int | None:
    """Frame index of the goal on the observation's own trajectory, if it is one of its later frames."""
    return goal.index if goal.index is not None and goal.index > obs.t else None
