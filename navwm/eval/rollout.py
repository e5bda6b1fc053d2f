"""Image-goal navigation rollouts (paper section 4.3, Table 2; Fig. 5 for the K sweep).

Three modes (MODES):

    imagined     the paper's protocol (after UniWM): the agent only ever sees its own imagined
                 observations. After each decision the chosen plan's imagined frames of the executed
                 steps become the newest history, i.e. the next context and current frame. The pose
                 the agent really reaches is integrated from the executed waypoints, and success is
                 measured on it.
    closed_loop  in the simulator: after each executed waypoint the next observation is rendered
                 from the 3D scene at the new pose (the scene is rebuilt from the trajectory's meta
                 with `navwm.scenes.build_scene` and rendered with the stored intrinsics). A step
                 whose straight segment leaves free space (the scene's occupancy grid, inflated by
                 the robot radius) is a contact: counted, and the robot slides along the obstacle
                 (`navwm.eval.contact.ContactModel`: it stops at the obstacle and keeps the
                 tangential part of the rest of the step; it takes the step's new heading; it never
                 enters the inflated grid), or the episode stops as a failure (`on_collision="stop"`).
    replay       the recorded path, step by step with the recorded frames: the oracle that checks
                 the bookkeeping (its SR is 1 and its ATE 0) and what the app shows beside a rollout.

Policies: those of `navwm.eval.planner.POLICIES`, and `expert` (closed loop only): the privileged
expert of `navwm.robot.expert` (A* with the map, clean pure pursuit), which needs no predictor and
sees no image (no frame is rendered for it): the ceiling of the closed loop on the same episodes.

An episode stops at success (within `success_radius` = 0.5 m of the goal position, checked after
every executed waypoint) or when its step budget, ceil(budget_factor x episode length), is spent.

`execute` waypoints of each plan are executed before replanning. Default 1: the model is
re-asked at every 4 Hz step (receding horizon), so a bad plan costs one step and the world model
is only ever trusted one step ahead, where its foresight is best; `execute = N` runs open loop
through the whole horizon (N times fewer decisions).

Stepping API (what the app drives): `start_rollout(data, predictor, config) -> RolloutState`,
`step(state)` performs one decision (and its executed waypoints), `summarize(state)` gives the
metrics; `run_rollout` does all three. Interactive use (the explorer): `user_step(state, action)`
moves one waypoint the user commands instead of the policy, and `switch_mode(state, mode)` goes on
in imagination or in the simulator from the pose reached (DIAMOND's play mode has both switches). Rollout ATE / RPE (navwm.eval.metrics) compare executed
position i with recorded position start + i (held at the goal past its end), in the start frame,
in waypoint-spacing units.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from navwm.data.gnm import GNMRoot, read_frame
from navwm.eval import metrics
from navwm.eval.contact import CONTACT_MODEL
from navwm.eval.episodes import Episode, check_episode, goal_visibility
from navwm.eval.memory import MemoryConfig, NavMemory
from navwm.eval.planner import POLICIES, CEMConfig, PlannerConfig, PlanResult, make_plan
from navwm.geometry import to_local, to_world

MODES = ("imagined", "closed_loop", "replay")
SWITCHABLE = ("imagined", "closed_loop")  # the modes `switch_mode` moves between (replay follows its recording)
COLLISION_POLICIES = ("count", "stop")
EXPERT = "expert"  # the privileged expert's policy name (navwm.robot.expert)
ROLLOUT_POLICIES = (*POLICIES, EXPERT)


@dataclass
class RolloutConfig:
    mode: str = "closed_loop"
    policy: str = "foresight"  # navwm.eval.planner.POLICIES
    execute: int = 1  # waypoints executed per decision (1..N)
    budget_factor: float = 1.5  # step budget = ceil(budget_factor * episode length)
    success_radius: float = metrics.SUCCESS_RADIUS_M  # metres
    on_collision: str = "count"
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    cem: CEMConfig = field(default_factory=CEMConfig)
    seed: int = 0  # policy sampling and world-model noise
    # What the robot remembers between decisions (navwm.eval.memory: odometry-fused goal tracking,
    # contact memory, escape turn); None: every decision from the images alone.
    memory: MemoryConfig | None = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"RolloutConfig.mode must be one of {MODES}, got {self.mode!r}")
        if self.policy not in ROLLOUT_POLICIES:
            raise ValueError(f"RolloutConfig.policy must be one of {ROLLOUT_POLICIES}, got {self.policy!r}")
        if self.policy == EXPERT and self.mode != "closed_loop":
            raise ValueError(f"RolloutConfig: the {EXPERT} policy drives in the simulator only (mode 'closed_loop'), got mode {self.mode!r}")
        if self.execute < 1:
            raise ValueError(f"RolloutConfig.execute must be >= 1, got {self.execute}")
        if self.budget_factor < 1.0 or self.success_radius <= 0:
            raise ValueError(f"RolloutConfig needs budget_factor >= 1 and success_radius > 0, got {self.budget_factor}, {self.success_radius}")
        if self.on_collision not in COLLISION_POLICIES:
            raise ValueError(f"RolloutConfig.on_collision must be one of {COLLISION_POLICIES}, got {self.on_collision!r}")


@dataclass
class EpisodeData:
    """An episode resolved into arrays (from disk by `load_episode_data`, or built by hand)."""

    id: str
    group: str
    start_pose: np.ndarray  # (3,) world x, y metres, yaw
    goal_pose: np.ndarray  # (3,)
    context: np.ndarray  # (M', H, W, 3) uint8 recorded frames before the start, oldest first
    obs: np.ndarray  # (H, W, 3) uint8 frame at the start
    goal_frame: np.ndarray  # (H, W, 3) uint8
    spacing: float  # metres per waypoint unit
    gt_poses: np.ndarray  # (L + 1, 3) recorded poses start..goal
    recorded_frames: np.ndarray | None = None  # (L + 1, H, W, 3) for replay
    scene: object | None = None  # navwm.scenes.Scene, for closed loop and plots
    intrinsics: object | None = None  # navwm.render.CameraIntrinsics of the recorded frames
    camera_height: float | None = None

    @property
    def length(self) -> int:
        return len(self.gt_poses) - 1


@functools.lru_cache(maxsize=4)
def scene_and_renderer(family: str, seed: int):
    """(Scene, Renderer) of a benchmark scene; cached because rebuilding costs ~0.2 s per episode."""
    from navwm.render import Renderer
    from navwm.scenes import build_scene

    scene = build_scene(family, seed)
    return scene, Renderer(scene)


def load_episode_data(ep: Episode, gnm: GNMRoot | str | os.PathLike, context: int, with_scene: bool = True,
                      with_recorded: bool = True) -> EpisodeData:  # fmt: skip
    """Read an episode's frames and poses (and rebuild its scene) from a GNM root."""
    gnm = gnm if isinstance(gnm, GNMRoot) else GNMRoot(gnm)
    tr = gnm.load_trajectory(ep.dataset, ep.traj)
    check_episode(ep, tr)
    s, g = ep.start, ep.goal
    first = max(0, s - context)
    ctx = [read_frame(tr.frames[i]) for i in range(first, s)]
    while len(ctx) < context:  # too little history recorded: repeat the oldest frame
        ctx.insert(0, ctx[0] if ctx else read_frame(tr.frames[s]))
    poses = np.concatenate([tr.position[s : g + 1], tr.yaw[s : g + 1, None]], 1)  # (L+1, 3)
    recorded = np.stack([read_frame(tr.frames[i]) for i in range(s, g + 1)]) if with_recorded else None
    scene = intr = cam_h = None
    if with_scene:
        meta = tr.meta or {}
        if "scene" not in meta or "camera" not in meta:
            raise ValueError(f"{tr.directory}: meta.json has no scene / camera, so no closed-loop rollout is possible")
        from navwm.render import CameraIntrinsics

        scene, _ = scene_and_renderer(str(meta["scene"]["family"]), int(meta["scene"]["seed"]))
        intr = CameraIntrinsics.from_dict(meta["camera"])
        cam_h = float(meta.get("camera_height", scene.camera_height))
    obs = recorded[0] if recorded is not None else read_frame(tr.frames[s])
    goal = recorded[-1] if recorded is not None else read_frame(tr.frames[g])
    return EpisodeData(ep.id, ep.group, poses[0].copy(), poses[-1].copy(), np.stack(ctx) if ctx else np.zeros((0, *obs.shape), np.uint8),
                       obs, goal, ep.spacing, poses, recorded, scene, intr, cam_h)  # fmt: skip


@dataclass
class RolloutState:
    """Where a rollout stands; `step` advances it by one decision."""

    data: EpisodeData
    config: RolloutConfig
    predictor: object | None
    pose: np.ndarray  # (3,) world pose now
    history: list[np.ndarray]  # observations the agent has seen (recorded context, then its own), newest last
    path: list[np.ndarray]  # executed poses, the start first
    budget: int
    rng: np.random.Generator
    renderer: object | None = None
    contact: object | None = None  # navwm.eval.contact.ContactModel of the scene (closed loop)
    expert: object | None = None  # navwm.robot.expert.PrivilegedExpert (policy "expert")
    steps: int = 0  # executed waypoints
    decisions: int = 0
    collisions: int = 0  # executed steps that touched an obstacle (contacts)
    done: bool = False
    success: bool = False
    reason: str = ""
    last_plan: PlanResult | None = None
    decisions_log: list[dict] = field(default_factory=list)  # per decision: pose, chosen world path, explanation, cost
    wall_s: float = 0.0
    # Goal source hook: (state, observation (S, S, 3)) -> the goal image of this decision. None: the
    # episode's goal frame (single-goal mode); navwm.eval.topological gives the subgoal of a route graph.
    goal_provider: object | None = None
    switches: list[tuple[int, str]] = field(default_factory=list)  # (steps, mode) of each `switch_mode`
    memory: NavMemory | None = None  # config.memory's state (closed loop and imagined)

    @property
    def goal_distance(self) -> float:
        """Metres from the current position to the goal position."""
        return float(np.hypot(*(self.pose[:2] - self.data.goal_pose[:2])))


def start_rollout(data: EpisodeData, predictor=None, config: RolloutConfig | None = None, goal_provider=None) -> RolloutState:
    """`goal_provider`: see RolloutState.goal_provider (None: the episode's goal frame)."""
    cfg = config or RolloutConfig()
    if cfg.mode != "replay" and predictor is None and cfg.policy != EXPERT:
        raise ValueError(f"a {cfg.mode} rollout needs a predictor")
    if cfg.mode == "imagined" and not predictor.has_world_model:
        raise ValueError("an imagined rollout needs a checkpoint with a world model (world_model.enabled = false here)")
    renderer = contact = expert = None
    if cfg.mode == "closed_loop":
        if data.scene is None or (data.intrinsics is None and cfg.policy != EXPERT):
            raise ValueError(f"episode {data.id}: closed loop needs the scene and camera intrinsics")
        contact = _contact_model(data)
        if cfg.policy == EXPERT:
            from navwm.robot.expert import PrivilegedExpert

            expert = PrivilegedExpert(data.scene.occupancy, data.start_pose[:2], data.goal_pose[:2])
        else:
            renderer = _renderer(data)
    if cfg.mode == "replay" and data.recorded_frames is None:
        raise ValueError(f"episode {data.id}: replay needs the recorded frames")
    budget = data.length if cfg.mode == "replay" else int(math.ceil(cfg.budget_factor * data.length))
    st = RolloutState(data=data, config=cfg, predictor=predictor, pose=np.asarray(data.start_pose, np.float64).copy(),
                      history=[*list(data.context), data.obs], path=[np.asarray(data.start_pose, np.float64).copy()],
                      budget=budget, rng=np.random.default_rng(cfg.seed), renderer=renderer, contact=contact, expert=expert,
                      goal_provider=goal_provider,
                      memory=NavMemory(data.spacing, cfg.memory) if cfg.memory is not None and cfg.mode != "replay" else None)  # fmt: skip
    _check_success(st)
    return st


def _contact_model(data: EpisodeData):
    from navwm.eval.contact import ContactModel

    return ContactModel(data.scene.occupancy)


def _renderer(data: EpisodeData):
    from navwm.render import Renderer

    return Renderer(data.scene)


def _check_success(st: RolloutState) -> None:
    if st.goal_distance < st.config.success_radius:
        st.done, st.success, st.reason = True, True, "success"
    elif st.steps >= st.budget:
        st.done, st.reason = True, "budget"


def _model_inputs(st: RolloutState) -> tuple[np.ndarray, np.ndarray]:
    m = st.predictor.cfg.frames.context
    past = st.history[:-1][-m:] if m else []
    while len(past) < m:
        past.insert(0, past[0] if past else st.history[-1])
    # Recorded / rendered frames and imagined ones may differ in size (imagined frames come at the
    # model's size): bring all to the model size so they stack.
    s = st.predictor.cfg.frames.image_size
    fit = [f if f.shape[:2] == (s, s) else cv2.resize(f, (s, s), interpolation=cv2.INTER_AREA) for f in (*past, st.history[-1])]
    return np.stack(fit[:-1]), fit[-1]


def _render(st: RolloutState, pose: np.ndarray) -> np.ndarray:
    d = st.data
    return st.renderer.render(pose[None], d.intrinsics, d.camera_height).rgb[0]


def step(state: RolloutState) -> RolloutState:
    """One decision: plan from what the agent sees, execute `config.execute` waypoints of it."""
    st, cfg, d = state, state.config, state.data
    if st.done:
        return st
    t0 = time.perf_counter()
    if cfg.mode == "replay":
        i = st.steps + 1
        st.pose = d.gt_poses[i].copy()
        st.path.append(st.pose.copy())
        st.history.append(d.recorded_frames[i])
        st.steps, st.decisions = i, st.decisions + 1
        _check_success(st)
        st.wall_s += time.perf_counter() - t0
        return st

    if cfg.policy == EXPERT:
        _expert_step(st)
        st.wall_s += time.perf_counter() - t0
        return st
    ctx, obs = _model_inputs(st)
    goal = d.goal_frame if st.goal_provider is None else st.goal_provider(st, obs)
    s = st.predictor.cfg.frames.image_size
    if goal is not None and goal.shape[:2] != obs.shape[:2]:  # a recorded goal at another size than the model's observation
        goal = cv2.resize(goal, (s, s), interpolation=cv2.INTER_AREA)
    if st.memory is not None:
        st.memory.move(st.pose)
    p = make_plan(st.predictor, ctx, obs, goal, cfg.policy, d.spacing, cfg.planner, cfg.cem, st.rng, memory=st.memory)
    st.last_plan = p
    st.decisions += 1
    k = min(cfg.execute, len(p.waypoints), p.stop_after or len(p.waypoints))
    wp = np.asarray(p.waypoints[:k], np.float64)  # (k, 3) spacing units, current robot frame
    xy, yaw = to_world(wp[:, :2] * d.spacing, wp[:, 2], st.pose[:2], float(st.pose[2]))  # (k, 2), (k,)
    full_xy, _ = to_world(np.asarray(p.waypoints, np.float64)[:, :2] * d.spacing, np.asarray(p.waypoints)[:, 2], st.pose[:2], float(st.pose[2]))
    imagined = None
    if cfg.mode == "imagined":
        if p.frames is not None and p.frames.shape[1] >= k and p.planner == "foresight" and p.override is None:
            imagined = p.frames[p.index, :k]  # (k, H, W, 3) what the planner already imagined
        else:  # CEM imagined only end frames, the raw policies nothing: imagine the executed steps
            imagined = st.predictor.imagine_poses(p.encoded, wp, d.spacing, steps=cfg.planner.steps, seed=cfg.seed + st.decisions)
    st.decisions_log.append({"pose": st.pose.tolist(), "plan_world_xy": full_xy.tolist(), "index": p.index,
                             "proposals": len(p.candidates) - (_extra_count(st.config.planner) + (p.seek_index is not None) if p.planner == "foresight" else 0),
                             "seek": p.seek_index if p.planner == "foresight" else None,
                             "steered": len(st.config.planner.steer) if p.planner == "foresight" else 0,
                             "explanation": p.explanation, "cost": p.cost.as_dict(), "escape": p.override is not None})  # fmt: skip
    for j in range(k):
        new = np.array([xy[j, 0], xy[j, 1], yaw[j]])
        if cfg.mode == "closed_loop":
            new = _contact_step(st, new)
            if new is None:
                break
            st.history.append(_render(st, new))
        else:
            st.history.append(imagined[j])
        _advance(st, new)
        if st.done:
            break
    st.wall_s += time.perf_counter() - t0
    return st


def _contact_step(st: RolloutState, new: np.ndarray) -> np.ndarray | None:
    """The pose (3,) the commanded pose `new` really leads to under the contact model (counting a
    contact), or None when the contact ends the episode (`on_collision="stop"`)."""
    res = st.contact.move(st.pose[:2], new[:2])
    if res.contact:
        st.collisions += 1
        if st.memory is not None:  # the robot feels the contact (odometry against command), never the map
            st.memory.add_contact(st.pose[:2], new[:2], res.position)
        if st.config.on_collision == "stop":
            st.steps += 1
            st.done, st.reason = True, "collision"
            return None
    return np.array([res.position[0], res.position[1], new[2]])  # the commanded heading: it turns against a wall


def _advance(st: RolloutState, new: np.ndarray) -> None:
    st.pose = new
    st.path.append(new.copy())
    st.steps += 1
    _check_success(st)


def user_step(state: RolloutState, action, seed: int | None = None) -> RolloutState:
    """Advance by one waypoint the user commands instead of the policy: `action` (3,) = (dx, dy,
    dyaw) in spacing units / radians in the robot's current frame. Closed loop renders the new view
    from the scene (under the contact model, as `step` does); an imagined rollout has the world
    model imagine it from what the agent saw last (`seed`: its noise, default config.seed + steps).
    It counts as a decision without a plan (`last_plan` None). A replay follows its recording only:
    refused (ValueError), as are the expert's rollouts (it drives itself)."""
    st, d = state, state.data
    if st.done:
        return st
    if st.config.mode == "replay":
        raise ValueError("a replay follows its recording: switch to user control in an imagined or closed-loop rollout")
    if st.config.policy == EXPERT:
        raise ValueError("the privileged expert drives itself: no user control in its rollouts")
    a = np.asarray(action, np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"a user action is (dx, dy, dyaw) with finite values, got {action!r}")
    t0 = time.perf_counter()
    xy, yaw = to_world(a[None, :2] * d.spacing, a[2:3], st.pose[:2], float(st.pose[2]))  # (1, 2), (1,)
    new = np.array([xy[0, 0], xy[0, 1], yaw[0]])
    st.last_plan = None
    st.decisions += 1
    if st.config.mode == "closed_loop":
        new = _contact_step(st, new)
        if new is None:
            st.wall_s += time.perf_counter() - t0
            return st
        st.history.append(_render(st, new))
    else:
        ctx, obs = _model_inputs(st)
        enc = st.predictor.encode(ctx, obs)
        rel = a[None].copy()  # (1, 3) the commanded pose in the current robot frame, spacing units
        seed = st.config.seed + st.steps if seed is None else seed
        st.history.append(st.predictor.imagine_poses(enc, rel, d.spacing, steps=st.config.planner.steps, seed=seed)[0])
    _advance(st, new)
    st.wall_s += time.perf_counter() - t0
    return st


def switch_mode(state: RolloutState, mode: str) -> RolloutState:
    """Go on in `mode` ("imagined" or "closed_loop", SWITCHABLE) from the pose the rollout has
    reached: DIAMOND's play-mode switch between the world model and the real environment.

    To closed loop: the agent's newest observation becomes what the scene shows at the current pose
    (the frames before it stay its context), and the contact model applies from there on; a pose an
    imagined rollout drifted into an obstacle slides out of it at the next step or counts a contact.
    To imagined: the world model imagines on from the frames seen so far (the newest real ones).
    Path, step budget, metrics and contacts carry on; `state.switches` records (steps, mode). The
    same mode is a no-op. Needs the scene and intrinsics (closed loop) or a world model (imagined)."""
    st, d = state, state.data
    if mode not in SWITCHABLE:
        raise ValueError(f"switch_mode: mode must be one of {SWITCHABLE}, got {mode!r}")
    if st.config.mode not in SWITCHABLE:
        raise ValueError(f"a {st.config.mode} rollout cannot switch (it follows its recording)")
    if mode == st.config.mode or st.done:
        return st
    if mode == "closed_loop":
        if d.scene is None or d.intrinsics is None:
            raise ValueError(f"episode {d.id}: reality needs the scene and camera intrinsics (real robot data has none)")
        st.contact = st.contact or _contact_model(d)
        st.renderer = st.renderer or _renderer(d)
    elif st.predictor is None or not st.predictor.has_world_model:
        raise ValueError("imagination needs a checkpoint with a world model (world_model.enabled = false here)")
    st.config = dataclasses.replace(st.config, mode=mode)
    if mode == "closed_loop":
        st.history[-1] = _render(st, st.pose)  # the same pose, seen for real
    st.switches.append((st.steps, mode))
    return st


def _expert_step(st: RolloutState) -> None:
    """One decision of the privileged expert: `execute` poses of its plan under the contact model."""
    from navwm.robot.expert import EXPLANATION

    t0 = time.perf_counter()
    world = st.expert.plan(st.pose, st.config.execute)  # (k, 3)
    st.decisions += 1
    cost = {"encoder_calls": 0, "cdit_calls": 0, "cdit_frames": 0, "frames_imagined": 0, "wall_ms": 1e3 * (time.perf_counter() - t0)}
    st.decisions_log.append({"pose": st.pose.tolist(), "plan_world_xy": world[:, :2].tolist(), "index": 0, "explanation": EXPLANATION, "cost": cost})
    if len(world) == 0:
        st.done, st.reason = True, "no_path"
        return
    for new in world:
        new = _contact_step(st, new)
        if new is None:
            return
        _advance(st, new)
        if st.done:
            return


def rollout_errors(path: np.ndarray, gt_poses: np.ndarray, spacing: float) -> tuple[float, float]:
    """(ATE, RPE) of executed poses path (T+1, 3) against recorded gt_poses (L+1, 3), both starting
    at the start pose: position i vs recorded position min(i, L), in the start frame, spacing units."""
    path, gt = np.asarray(path, np.float64), np.asarray(gt_poses, np.float64)
    t = len(path) - 1
    if t < 1:
        return float("nan"), float("nan")
    ref = gt[np.minimum(np.arange(1, t + 1), len(gt) - 1)]  # (T, 3)
    p_loc, _ = to_local(path[1:, :2], path[1:, 2], gt[0, :2], float(gt[0, 2]))
    g_loc, _ = to_local(ref[:, :2], ref[:, 2], gt[0, :2], float(gt[0, 2]))
    a = float(metrics.ate(p_loc / spacing, g_loc / spacing))
    r = float(metrics.rpe(p_loc / spacing, g_loc / spacing)) if t >= 2 else float("nan")
    return a, r


def summarize(st: RolloutState) -> dict:
    """JSON-ready result of a (finished) rollout."""
    path = np.stack(st.path)
    a, r = rollout_errors(path, st.data.gt_poses, st.data.spacing)
    costs = [dl["cost"] for dl in st.decisions_log]
    return {
        "id": st.data.id, "group": st.data.group, "mode": st.config.mode, "policy": st.config.policy,
        "scorer": _scorer_name(st.config),
        "top_k": st.config.planner.top_k, "execute": st.config.execute, "budget_factor": st.config.budget_factor,
        "contact_model": CONTACT_MODEL if st.config.mode == "closed_loop" else None,
        "success": bool(st.success), "reason": st.reason or ("running" if not st.done else ""),
        "final_distance_m": st.goal_distance, "steps": st.steps, "decisions": st.decisions, "budget": st.budget,
        "length": st.data.length, "collisions": st.collisions, "ate": a, "rpe": r,
        "path": path.tolist(), "gt": np.asarray(st.data.gt_poses).tolist(),
        "wall_s": st.wall_s, "mean_decision_ms": float(np.mean([c["wall_ms"] for c in costs])) if costs else 0.0,
        "mean_cdit_frames": float(np.mean([c["cdit_frames"] for c in costs])) if costs else 0.0,
        "memory": st.config.memory.describe() if st.config.memory is not None else None,
        "escapes": int(sum(bool(dl.get("escape")) for dl in st.decisions_log)),
        # Decisions won by the planner's steered copies of the most probable proposal, and by its motion
        # primitives (the candidates past the proposals' K: steered first, then primitives).
        "steer_picks": int(sum(_extra_kind(dl) == "steer" for dl in st.decisions_log)),
        "primitive_picks": int(sum(_extra_kind(dl) == "primitive" for dl in st.decisions_log)),
        "seek_picks": int(sum(_extra_kind(dl) == "seek" for dl in st.decisions_log)),
        # in_view / beside / hidden (navwm.eval.episodes.goal_visibility); None without the scene.
        "goal_at_start": _goal_at_start(st.data),
    }  # fmt: skip


def _goal_at_start(data: EpisodeData) -> str | None:
    if data.scene is None or data.intrinsics is None:
        return None
    try:
        return goal_visibility(data.start_pose, data.goal_pose, data.scene.occupancy, data.intrinsics.hfov_deg)
    except ValueError:  # a hand-built episode with a non-finite pose: the summary still goes out, without this
        return None


def _extra_count(planner: PlannerConfig) -> int:
    return len(planner.steer) + len(planner.primitives)


def _extra_kind(dl: dict) -> str | None:
    """"steer" / "primitive" / "seek" for a decision won by one of the planner's own candidates, else None."""
    k = dl.get("proposals")
    if k is None or dl["index"] < k or dl.get("escape"):
        return None
    if dl.get("seek") is not None and dl["index"] == dl["seek"]:
        return "seek"
    return "steer" if dl["index"] < k + dl.get("steered", 0) else "primitive"


def _scorer_name(cfg: RolloutConfig) -> str:
    return {"foresight": cfg.planner.scorer, "cem": cfg.cem.scorer, EXPERT: "map"}.get(cfg.policy, "intent")


def run_rollout(data: EpisodeData, predictor=None, config: RolloutConfig | None = None) -> dict:
    """Run an episode to its end (success, collision stop or budget) -> `summarize` result."""
    st = start_rollout(data, predictor, config)
    while not st.done:
        step(st)
    return summarize(st)
