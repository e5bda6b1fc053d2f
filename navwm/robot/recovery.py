"""Recovery recordings: starts off the expert's route, the expert re-planning from there (issue 14).

The nominal drives (`navwm.robot.driver.drive_route`) never leave their route, so a policy
trained on them has never seen itself facing a wall, and in the closed loop it waits there.
DAgger's remedy is to put the learner's states under the expert's labels; here the states are
made directly, relabelling the expert's own route:

1. An expert route is planned as for a nominal drive (`_plan_drive`: start, goal, detour).
2. A point p at arc length s of it is perturbed into a start pose S of one kind
   (`RECOVERY_KINDS`, probabilities `RecoveryConfig.kind_probs`):
       perturbed  a lateral offset from the route and a large heading error;
       wall       facing an obstacle nearly in contact: the clearance straight ahead (scene grid,
                  robot-radius inflated: the gap between the disc and the obstacle) is at most
                  `contact_m` (0.1 m, less than the 0.15 m minimum step, so any forward step of
                  the robot would collide);
       corner     a wall start with a second obstacle within `corner_side_m` at 90 degrees to one side.
   Wall / corner starts are found by casting a ray from p in a random direction to the first
   blocked cell and stopping `gap_range_m` short of it, so the segment p -> S is free.
3. The expert re-plans from S to the route point `drive_m` further along (A* via
   `Planner.plan_via_free`, whose first segment may run inside the planning margin).
4. Recovery phase: while the target is more than `handover_rad` off the heading, or the robot is
   still inside the execution margin of an obstacle, it turns at the maximum yaw rate with a
   `creep_step_m` forward creep (so the GNM filter keeps the steps) or drives at the minimum
   step, every step checked on the scene grid (no margin). Then the noisy nominal driver
   (`_execute`) takes over to the goal.

A drive is kept only if it survives the GNM filter as one piece from S to within
`goal_tolerance_m` of the goal, so every recovery trajectory starts at its perturbed pose and
ends free at its goal.

Shapes: poses (3,) / (T, 3) world x, y metres and yaw radians; paths (P, 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from navwm.geometry import wrap_angle
from navwm.robot.driver import RECOVERY_KINDS, DriverConfig, Route, _execute, _plan_drive, _Sampler, split_by_progress, step_free
from navwm.robot.kinematics import integrate
from navwm.robot.planner import Planner, dilate, path_length, resample, segment_free
from navwm.scenes.scene import OccupancyGrid, Scene

RAY_STEP_M = 0.01


def ray_clearance(grid: OccupancyGrid, xy: np.ndarray, yaw: float, max_m: float, step_m: float = RAY_STEP_M) -> float:
    """Metres from `xy` (2,) along heading `yaw` to the first blocked sample of `grid` (sampled every
    `step_m`), or `max_m` when the ray stays free that far. 0 when `xy` itself is blocked."""
    t = np.arange(0.0, max_m + 1e-9, step_m)  # (S,)
    pts = np.asarray(xy, np.float64)[None] + t[:, None] * np.array([math.cos(yaw), math.sin(yaw)])  # (S, 2)
    free = grid.is_free(pts)
    return float(max_m) if free.all() else float(t[int(np.argmin(free))])


def _at(path: np.ndarray, s: float) -> tuple[np.ndarray, float]:
    """(point (2,), heading) of the polyline `path` (P, 2) at arc length s."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = float(np.clip(s, 0.0, cum[-1]))
    i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
    f = (s - cum[i]) / seg[i] if seg[i] > 0 else 0.0
    p = path[i] + f * (path[i + 1] - path[i])
    d = path[i + 1] - path[i]
    return p, math.atan2(d[1], d[0])


@dataclass
class RecoveryStart:
    pose: np.ndarray  # (3,) the perturbed start
    kind: str  # one of RECOVERY_KINDS
    route_s: float  # arc length of the route point it was perturbed from
    front_clearance_m: float  # clearance straight ahead at the start (ray_clearance, capped at 1 m)


def sample_start(grid: OccupancyGrid, path: np.ndarray, kind: str, rng: np.random.Generator, cfg: DriverConfig) -> RecoveryStart | None:
    """A start of `kind` perturbed from a point of `path` (P, 2) that leaves `drive_m` of it ahead
    when the route is long enough (else its first point); None after `tries` failed samples."""
    rc = cfg.recovery
    total = path_length(path)
    s_max = max(0.0, total - rc.drive_m)
    for _ in range(rc.tries):
        s = float(rng.uniform(0.0, s_max))
        p, heading = _at(path, s)
        if kind == "perturbed":
            side = 1.0 if rng.random() < 0.5 else -1.0
            d = float(rng.uniform(*rc.offset_range_m))
            q = p + side * d * np.array([-math.sin(heading), math.cos(heading)])
            if not segment_free(grid, p, q, RAY_STEP_M):
                continue
            err = float(rng.uniform(*rc.heading_error_rad)) * (1.0 if rng.random() < 0.5 else -1.0)
            yaw = float(wrap_angle(heading + err))
        else:
            theta = float(rng.uniform(-math.pi, math.pi))
            dist = ray_clearance(grid, p, theta, rc.reach_m)
            gap = float(rng.uniform(*rc.gap_range_m))
            if dist >= rc.reach_m or dist <= gap:
                continue
            q = p + (dist - gap) * np.array([math.cos(theta), math.sin(theta)])
            yaw = float(wrap_angle(theta + rng.normal(0.0, rc.face_jitter_rad)))
            front = ray_clearance(grid, q, yaw, 1.0)
            if not (rc.creep_step_m < front <= rc.contact_m):
                continue
            if kind == "corner":
                side = min(ray_clearance(grid, q, yaw + 0.5 * math.pi, 1.0), ray_clearance(grid, q, yaw - 0.5 * math.pi, 1.0))
                if side > rc.corner_side_m:
                    continue
        return RecoveryStart(np.array([q[0], q[1], yaw]), kind, s, ray_clearance(grid, q, yaw, 1.0))
    return None


def escape_command(grid: OccupancyGrid, pose: np.ndarray, alpha: float, chord: float, cfg: DriverConfig) -> tuple[float, float] | None:
    """A control (v, w) whose swept arc is free in `grid`, for a robot whose pursuit target lies
    `alpha` radians off its heading, `chord` metres away: turn towards it at the maximum yaw rate
    with the creep speed while it is more than `handover_rad` off (then the other way round),
    else pure pursuit at the minimum speed, then a fan of yaw rates. None when every arc collides."""
    kin, rc = cfg.kinematics, cfg.recovery
    dt, n = kin.dt, cfg.arc_samples
    creep = rc.creep_step_m / dt
    turn = math.copysign(min(kin.max_yaw_rate, abs(alpha) / dt), alpha) if alpha != 0 else kin.max_yaw_rate
    # Pressed into a corner even the creep's arc may touch: then a slower creep (1/4, 1/16 of it).
    creeps = (creep, 0.25 * creep, 0.0625 * creep)
    if abs(alpha) > rc.handover_rad:
        cands = [(c, t) for c in creeps for t in (turn, -math.copysign(kin.max_yaw_rate, turn))]
    else:
        # Pure pursuit, slower than the nominal minimum where a wall is close (a driver edging out).
        cands = []
        for v in (kin.min_speed, 0.5 * kin.min_speed, 0.25 * kin.min_speed, creep):
            w = float(np.clip(2.0 * math.sin(alpha) / max(chord, 1e-6) * v, -kin.max_yaw_rate, kin.max_yaw_rate))
            cands.append((v, w))
        fan = np.linspace(-kin.max_yaw_rate, kin.max_yaw_rate, 9)
        w = cands[0][1]
        cands += [(kin.min_speed, float(x)) for x in fan[np.argsort(np.abs(fan - w), kind="stable")]]
        cands += [(c, turn) for c in creeps]
    for v, w in cands:
        if step_free(grid, pose, v, w, dt, n):
            return v, w
    return None


class PathFollower:
    """Progress and pursuit target along a reference polyline: the progress is the closest point
    in a 2 m forward window (the nominal driver's rule), the target the point `lookahead_m`
    further, pulled back along the path until the straight line to it is free in `grid` (near a
    wall a chord to a farther point would cut through it)."""

    DS = 0.05

    def __init__(self, path: np.ndarray, grid: OccupancyGrid | None = None, lookahead_m: float = 1.0):
        self.ref = resample(path, self.DS)  # (Q, 2)
        self.grid = grid
        self.idx = 0
        self.look = max(1, int(round(lookahead_m / self.DS)))

    def target(self, pose: np.ndarray) -> tuple[np.ndarray, float, float]:
        """(target (2,), its angle off the heading, its distance) after updating the progress."""
        hi = min(len(self.ref), self.idx + int(2.0 / self.DS))
        self.idx += int(np.argmin(np.linalg.norm(self.ref[self.idx : hi] - pose[:2], axis=1)))
        j = min(len(self.ref) - 1, self.idx + self.look)
        if self.grid is not None:
            while j > self.idx + 1 and not segment_free(self.grid, pose[:2], self.ref[j], RAY_STEP_M):
                j -= 1
        tgt = self.ref[j]
        vec = tgt - pose[:2]
        return tgt, float(wrap_angle(math.atan2(vec[1], vec[0]) - pose[2])), float(np.linalg.norm(vec))

    def rest(self, pose: np.ndarray) -> np.ndarray:
        """(P, 2) the reference from `pose` on: its position, then the points past the progress."""
        return np.concatenate([pose[None, :2], self.ref[self.idx + 1 :]], axis=0) if self.idx + 1 < len(self.ref) else np.stack([pose[:2], self.ref[-1]])


def _recover(grid: OccupancyGrid, exec_grid: OccupancyGrid, follow: PathFollower, pose: np.ndarray, cfg: DriverConfig) -> list[np.ndarray] | None:
    """The recovery phase from `pose`: the poses after it, up to the one where the noisy driver takes
    over (the target within `handover_rad` and the robot outside the execution margin), or None."""
    kin = cfg.kinematics
    poses = []
    for _ in range(cfg.recovery.max_steps):
        _, alpha, chord = follow.target(pose)
        w = float(np.clip(2.0 * math.sin(alpha) / max(chord, 1e-6) * kin.min_speed, -kin.max_yaw_rate, kin.max_yaw_rate))
        # Hand over where the nominal driver can go on: aligned, outside the margin, its slowest step free.
        if abs(alpha) <= cfg.recovery.handover_rad and step_free(exec_grid, pose, kin.min_speed, w, kin.dt, cfg.arc_samples):
            return poses
        cmd = escape_command(grid, pose, alpha, chord, cfg)
        if cmd is None:
            return None
        pose = integrate(pose, cmd[0], cmd[1], cfg.kinematics.dt)
        poses.append(pose)
    return None


@dataclass
class RecoveryRoute(Route):
    """A recovery recording: one GNM piece from the perturbed start to the goal."""

    kind: str = "perturbed"
    goal: np.ndarray | None = None  # (2,) where the re-planned drive ended (within goal_tolerance_m)
    front_clearance_m: float = 0.0  # clearance straight ahead at the start
    recovery_steps: int = 0  # steps of the recovery phase before the nominal driver took over


def drive_recovery(scene: Scene, rng: np.random.Generator, cfg: DriverConfig | None = None,
                   planner: Planner | None = None) -> RecoveryRoute | None:  # fmt: skip
    """One recovery recording in `scene` (module docstring), or None when this attempt found no
    start, no re-plan, no way out, or did not reach its goal as one GNM piece."""
    cfg = cfg or DriverConfig()
    planner = planner or Planner(scene.occupancy, cfg.planner)
    if planner.grid is not scene.occupancy:
        raise ValueError(f"drive_recovery: the planner was built for another grid than scene {scene.name}")
    grid = scene.occupancy
    rc = cfg.recovery
    sampler = _Sampler(planner)
    kind = RECOVERY_KINDS[int(rng.choice(len(RECOVERY_KINDS), p=np.asarray(rc.kind_probs, np.float64)))]
    plan = None
    for _ in range(cfg.max_tries):
        plan = _plan_drive(planner, sampler, rng, cfg)
        if plan is not None:
            break
    if plan is None:
        return None
    route, _ = plan
    start = sample_start(grid, route, kind, rng, cfg)
    if start is None:
        return None
    goal, _ = _at(route, start.route_s + rc.drive_m)
    path = planner.plan_via_free(start.pose[:2], goal, grid)
    if path is None:
        return None
    exec_grid = dilate(grid, cfg.exec_margin_m)
    follow = PathFollower(path, grid)
    head = _recover(grid, exec_grid, follow, start.pose, cfg)
    if head is None:
        return None
    last = head[-1] if head else start.pose
    tail = _execute(exec_grid, follow.rest(last), rng, cfg, start_pose=last, max_steps=cfg.max_steps - len(head))  # (T', 3)
    poses = np.concatenate([start.pose[None], np.asarray(head).reshape(-1, 3), tail[1:]], axis=0)  # (T, 3)
    if split_by_progress(poses[:, :2], poses[:, 2]) != [(0, len(poses))]:
        return None
    if np.linalg.norm(poses[-1, :2] - goal) >= cfg.goal_tolerance_m:
        return None
    return RecoveryRoute(poses[:, :2].copy(), poses[:, 2].copy(), path, False, kind=kind, goal=np.asarray(goal, np.float64),
                         front_clearance_m=start.front_clearance_m, recovery_steps=len(head))  # fmt: skip
