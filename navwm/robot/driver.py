"""Goal-directed, collision-free robot routes for the benchmark (DESIGN.md section 2).

One call of `drive_route` imitates one teleoperated / autonomous recording of the GNM datasets:
a random free start, a goal far away (>= `min_path_m` of planned path), optionally a detour
through a random intermediate waypoint, then a noisy pure-pursuit controller that follows the
smoothed A* path with the unicycle model of `navwm.robot.kinematics` at 4 Hz. The noise
(heading noise with a slowly drifting bias, per-route nominal speed with step-to-step variation,
slow-downs before turns and at random, lookahead jitter) makes the futures of similar
observations genuinely different, which the multimodal trajectory heads (paper section 3.4)
need. Every executed step is checked against the occupancy grid (plus `exec_margin_m`) along
its swept arc, and must leave a way out; when no forward step qualifies (a sharp turn through a
narrow door), the robot rotates in place towards its target, as an operator would.

Finally the upstream GNM filter is applied (paper section 4.1: "we discard trajectories shorter
than three steps and backward movements"): the recording is split wherever the forward progress
of a step is below `MIN_FORWARD_PROGRESS_M` (this removes the in-place rotations too), and
pieces shorter than `MIN_TRAJ_LEN` frames are dropped, so one drive yields a list of `Route`s.

Shapes: T poses, P path points, positions (T, 2) world metres, yaws (T,) radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from navwm.constants import MIN_FORWARD_PROGRESS_M, MIN_TRAJ_LEN
from navwm.geometry import forward_progress, wrap_angle
from navwm.robot.kinematics import KinematicsConfig, arc_points, integrate
from navwm.robot.planner import Planner, PlannerConfig, dilate, path_length, resample
from navwm.scenes.scene import OccupancyGrid, Scene


RECOVERY_KINDS = ("perturbed", "wall", "corner")


@dataclass(frozen=True)
class RecoveryConfig:
    """Recovery recordings (issue 14, `navwm.robot.recovery`): the robot starts off an expert route,
    often facing an obstacle, and the expert re-plans from there. Distances in metres, angles in
    radians; clearances are measured on the scene grid (inflated by the robot radius), along a ray
    from the robot's centre to the first blocked cell, i.e. the gap between the robot's disc and
    the obstacle."""

    kind_probs: tuple[float, float, float] = (0.3, 0.4, 0.3)  # perturbed, wall, corner (RECOVERY_KINDS)
    # A wall / corner start has at most this clearance straight ahead: less than the minimum step
    # (0.15 m), so every forward step of the robot's kinematics would collide; it must turn first.
    contact_m: float = 0.1
    gap_range_m: tuple[float, float] = (0.03, 0.08)  # clearance left in front when a wall start is placed
    corner_side_m: float = 0.4  # a corner start also has an obstacle this close at 90 degrees to one side
    reach_m: float = 3.0  # wall / corner starts lie within this distance of the route
    offset_range_m: tuple[float, float] = (0.3, 1.0)  # perturbed starts: lateral offset from the route
    heading_error_rad: tuple[float, float] = (0.6, 2.6)  # perturbed starts: heading error from the route direction
    face_jitter_rad: float = 0.2  # wall / corner starts: heading noise around the direction to the obstacle
    drive_m: float = 18.0  # the re-planned drive ends at the route point this far along the route past the start
    # Forward motion of a turning step in the recovery phase: small enough to turn away from a wall
    # 3 cm ahead (the arc's radius is creep / 0.4 rad = 2.5 cm), and > 0 so that the GNM filter,
    # which drops steps without forward progress, keeps the turn in the trajectory.
    creep_step_m: float = 0.01
    handover_rad: float = 0.5  # the noisy driver takes over once the target is this close in angle, outside the exec margin
    max_steps: int = 40  # recovery-phase steps before the attempt is given up
    tries: int = 60  # start samples per attempt

    def __post_init__(self) -> None:
        def check(cond: bool, what: str) -> None:
            if not cond:
                raise ValueError(f"RecoveryConfig: {what}")

        check(len(self.kind_probs) == len(RECOVERY_KINDS) and min(self.kind_probs) >= 0 and abs(sum(self.kind_probs) - 1) < 1e-6,
              f"kind_probs must be {len(RECOVERY_KINDS)} non-negative numbers summing to 1 ({RECOVERY_KINDS}), got {self.kind_probs}")
        check(0 < self.gap_range_m[0] <= self.gap_range_m[1] <= self.contact_m,
              f"gap_range_m {self.gap_range_m} must lie in (0, contact_m={self.contact_m}]")
        check(self.creep_step_m > 0, f"creep_step_m must be positive, got {self.creep_step_m}")
        check(0 <= self.offset_range_m[0] <= self.offset_range_m[1], f"bad offset_range_m {self.offset_range_m}")
        check(0 <= self.heading_error_rad[0] <= self.heading_error_rad[1] <= math.pi, f"bad heading_error_rad {self.heading_error_rad}")
        for name in ("contact_m", "corner_side_m", "reach_m", "drive_m", "handover_rad"):
            check(getattr(self, name) > 0, f"{name} must be positive, got {getattr(self, name)}")
        for name in ("max_steps", "tries"):
            check(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        check(self.face_jitter_rad >= 0, f"face_jitter_rad must be >= 0, got {self.face_jitter_rad}")


@dataclass(frozen=True)
class DriverConfig:
    kinematics: KinematicsConfig = field(default_factory=KinematicsConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    # Extra clearance every executed step keeps from the scene grid's blocked cells. The grid
    # marks a cell when its centre is within radius of an obstacle's rasterised footprint, so a
    # point in a free cell can be up to about one cell closer than the radius; this margin
    # makes the robot's disc clear the real (un-inflated) geometry.
    exec_margin_m: float = 0.1
    min_path_m: float = 15.0  # planned path length of an accepted start -> goal pair
    max_steps: int = 320  # recording length cap (80 s at 4 Hz)
    detour_prob: float = 0.35  # probability of routing through a random intermediate waypoint
    detour_min_dist_m: float = 4.0  # the detour waypoint is at least this far from start and goal
    detour_max_turn_rad: float = 2.0  # largest heading change allowed at the detour waypoint
    max_spin_steps: int = 16  # in-place rotation steps allowed to get out of a tight spot
    goal_tolerance_m: float = 0.4  # the drive ends when the goal is this close
    speed_range: tuple[float, float] = (0.24, 0.35)  # per-route nominal step length, metres/step (mean ~0.25 after slow-downs)
    speed_jitter: float = 0.025  # std of the AR(1) step-length variation, metres/step
    slowdown_prob: float = 0.03  # per-step probability that a random slow-down starts
    slowdown_steps: tuple[int, int] = (3, 9)  # duration range of a random slow-down, steps
    turn_slowdown_rad: float = 1.2  # path heading change over the next ~1.5 m at which speed is minimal
    lookahead_range: tuple[float, float] = (0.7, 1.3)  # per-route pure-pursuit lookahead, metres
    lookahead_jitter: float = 0.12  # per-step std of the lookahead, metres
    heading_noise: float = 0.05  # per-step std of the yaw-change noise, radians
    heading_bias: float = 0.03  # std of the innovation of a slowly drifting yaw-change bias, radians
    start_yaw_noise: float = 0.35  # std of the start heading around the path direction, radians
    arc_samples: int = 12  # points per step for the swept-arc collision check
    max_tries: int = 60  # start / goal samples before giving up on a scene
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)  # recovery recordings (navwm.robot.recovery)

    def __post_init__(self) -> None:
        def check(cond: bool, what: str) -> None:
            if not cond:
                raise ValueError(f"DriverConfig: {what}")

        kin = self.kinematics
        check(
            0 <= self.exec_margin_m <= self.planner.margin_m,
            f"exec_margin_m must be in [0, planner.margin_m={self.planner.margin_m}], got {self.exec_margin_m}",
        )
        check(self.min_path_m > 0, f"min_path_m must be positive, got {self.min_path_m}")
        check(self.max_steps >= MIN_TRAJ_LEN, f"max_steps must be >= {MIN_TRAJ_LEN}, got {self.max_steps}")
        check(0.0 <= self.detour_prob <= 1.0, f"detour_prob must be in [0, 1], got {self.detour_prob}")
        lo, hi = self.speed_range
        check(
            kin.min_step <= lo <= hi <= kin.max_step,
            f"speed_range {self.speed_range} must lie inside the kinematic step limits "
            f"[{kin.min_step:.3f}, {kin.max_step:.3f}] m/step",
        )
        check(0 < self.lookahead_range[0] <= self.lookahead_range[1], f"bad lookahead_range {self.lookahead_range}")
        check(1 <= self.slowdown_steps[0] <= self.slowdown_steps[1], f"bad slowdown_steps {self.slowdown_steps}")
        check(self.arc_samples >= 1, f"arc_samples must be >= 1, got {self.arc_samples}")
        check(self.max_spin_steps >= 0, f"max_spin_steps must be >= 0, got {self.max_spin_steps}")
        for name in ("detour_max_turn_rad", "speed_jitter", "slowdown_prob", "lookahead_jitter", "heading_noise", "heading_bias",
                     "start_yaw_noise", "goal_tolerance_m", "detour_min_dist_m", "turn_slowdown_rad"):  # fmt: skip
            check(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def from_dict(cls, d: dict) -> "DriverConfig":
        """Build from JSON-style overrides: nested dicts for `kinematics` / `planner`, lists for
        tuples. Unknown keys raise ValueError naming them."""
        d = dict(d)
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"DriverConfig: unknown field(s) {unknown}")
        try:
            if isinstance(d.get("kinematics"), dict):
                d["kinematics"] = KinematicsConfig(**d["kinematics"])
            if isinstance(d.get("planner"), dict):
                d["planner"] = PlannerConfig(**d["planner"])
            if isinstance(d.get("recovery"), dict):
                d["recovery"] = RecoveryConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d["recovery"].items()})
            return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})
        except TypeError as e:  # unknown nested field
            raise ValueError(f"DriverConfig: {e}") from e


@dataclass
class Route:
    """One filtered, collision-free piece of a drive."""

    positions: np.ndarray  # (T, 2) float64 world metres
    yaws: np.ndarray  # (T,) float64 radians
    path: np.ndarray  # (P, 2) the planned path the controller followed (shared by all pieces)
    detour: bool  # whether the drive went through an intermediate waypoint

    def __post_init__(self) -> None:
        self.positions = np.asarray(self.positions, dtype=np.float64)
        self.yaws = np.asarray(self.yaws, dtype=np.float64)
        if self.positions.ndim != 2 or self.positions.shape[1] != 2 or self.yaws.shape != (len(self.positions),):
            raise ValueError(f"Route: positions {self.positions.shape} / yaws {self.yaws.shape} do not match")

    def __len__(self) -> int:
        return len(self.positions)


def split_by_progress(positions: np.ndarray, yaws: np.ndarray) -> list[tuple[int, int]]:
    """Upstream GNM filter: frame ranges [a, b) that contain no backward / standing step and have
    at least `MIN_TRAJ_LEN` frames. A step i -> i+1 is bad when its forward progress along yaw_i
    is below `MIN_FORWARD_PROGRESS_M`; the trajectory is cut between the two frames."""
    prog = forward_progress(positions, yaws)  # (T-1,)
    pieces, a = [], 0
    for i, p in enumerate(prog):
        if p < MIN_FORWARD_PROGRESS_M:
            pieces.append((a, i + 1))
            a = i + 1
    pieces.append((a, len(positions)))
    return [(a, b) for a, b in pieces if b - a >= MIN_TRAJ_LEN]


def step_free(grid: OccupancyGrid, pose: np.ndarray, v: float, w: float, dt: float, n: int) -> bool:
    """True if the whole swept arc of control (v, w) from `pose` stays in free cells."""
    return bool(np.all(grid.is_free(arc_points(pose, v, w, dt, n))))


def _safe_command(grid: OccupancyGrid, pose: np.ndarray, v: float, w: float, w_clean: float,
                  cfg: DriverConfig) -> tuple[float, float] | None:  # fmt: skip
    """The first collision-free control among: the noisy command, the clean pursuit command, then a
    fan of yaw rates (at the same and at the minimum speed) ordered by closeness to the clean one.

    A candidate is accepted only if its swept arc is free *and* some minimum-speed step is still
    free from where it ends, so the robot does not drive itself into a corner it cannot leave.
    """
    kin = cfg.kinematics
    dt, n = kin.dt, cfg.arc_samples
    fan = np.linspace(-kin.max_yaw_rate, kin.max_yaw_rate, 9)
    order = fan[np.argsort(np.abs(fan - w_clean), kind="stable")]
    cands = [(v, w), (v, w_clean)] + [(v, x) for x in order] + [(kin.min_speed, x) for x in order]
    escape = np.linspace(-kin.max_yaw_rate, kin.max_yaw_rate, 5)
    for cv, cw in cands:
        cw = float(np.clip(cw, -kin.max_yaw_rate, kin.max_yaw_rate))
        if not step_free(grid, pose, cv, cw, dt, n):
            continue
        nxt = integrate(pose, cv, cw, dt)
        if any(step_free(grid, nxt, kin.min_speed, ew, dt, n) for ew in escape):
            return cv, cw
    return None


class _Sampler:
    """Random start / goal / detour points in one connected free region of the coarse plan grid."""

    def __init__(self, planner: Planner):
        self.planner = planner
        self.labels = planner.coarse_components()  # (CY, CX)
        self.free = np.argwhere(self.labels > 0)  # (F, 2) coarse cells

    def point(self, rng: np.random.Generator, cells: np.ndarray) -> np.ndarray:
        """A uniformly random point inside a random one of `cells` (C, 2): (2,) world xy."""
        c = cells[rng.integers(len(cells))]
        jitter = rng.uniform(-0.4, 0.4, size=2) * self.planner.coarse_resolution
        return self.planner.coarse_centres(c[None])[0] + jitter

    def same_region(self, xy: np.ndarray) -> np.ndarray:
        rc = self.planner.coarse_cell(xy)
        return np.argwhere(self.labels == self.labels[rc])


def _heading(path: np.ndarray, s0: float, s1: float) -> float:
    """Direction (rad) of the chord of `path` (P, 2) between arc lengths s0 and s1 (negative values
    count from the end)."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    a, b = (x if x >= 0 else s[-1] + x for x in (s0, s1))
    pa = np.array([np.interp(a, s, path[:, 0]), np.interp(a, s, path[:, 1])])
    pb = np.array([np.interp(b, s, path[:, 0]), np.interp(b, s, path[:, 1])])
    return math.atan2(pb[1] - pa[1], pb[0] - pa[0])


def _plan_drive(planner: Planner, sampler: _Sampler, rng: np.random.Generator, cfg: DriverConfig):
    """Sample start / goal (/ detour) and plan: (path (P, 2), detour) or None when nothing fits."""
    if len(sampler.free) == 0:
        return None
    start = sampler.point(rng, sampler.free)
    region = sampler.same_region(start)
    centres = planner.coarse_centres(region)  # (C, 2)
    dist = np.linalg.norm(centres - start, axis=1)
    # The planned path is at least as long as the straight line; ask for most of min_path_m
    # in a straight line so few candidates fail the path-length test.
    far = region[dist >= 0.7 * cfg.min_path_m]
    if len(far) == 0:
        return None
    goal = sampler.point(rng, far)
    detour = bool(rng.random() < cfg.detour_prob)
    if detour:
        d_goal = np.linalg.norm(centres - goal, axis=1)
        mids = region[(dist >= cfg.detour_min_dist_m) & (d_goal >= cfg.detour_min_dist_m)]
        if len(mids) == 0:
            detour = False
    if detour:
        mid = sampler.point(rng, mids)
        a, b = planner.plan(start, mid), planner.plan(mid, goal)
        if a is None or b is None:
            return None
        # A detour that doubles back on itself asks for a U-turn the robot cannot drive in a
        # corridor; such waypoints are rejected (the caller samples again).
        turn = abs(float(wrap_angle(_heading(b, 0.0, 1.0) - _heading(a, -1.0, 0.0))))
        if turn > cfg.detour_max_turn_rad:
            return None
        path = np.concatenate([a, b[1:]], axis=0)
    else:
        path = planner.plan(start, goal)
        if path is None:
            return None
    if path_length(path) < cfg.min_path_m:
        return None
    return path, detour


def _execute(grid: OccupancyGrid, path: np.ndarray, rng: np.random.Generator, cfg: DriverConfig,
             start_pose: np.ndarray | None = None, max_steps: int | None = None) -> np.ndarray:  # fmt: skip
    """Noisy pure pursuit along `path` (P, 2): recorded poses (T, 3) of collision-free steps.

    The robot starts at path[0] heading along the path (with `start_yaw_noise`), or at
    `start_pose` (3,) when given (a recovery drive hands over here); at most `max_steps` poses
    (default `cfg.max_steps`) are recorded."""
    kin = cfg.kinematics
    dt = kin.dt
    ds = 0.05
    ref = resample(path, ds)  # (Q, 2) dense reference path
    seg = np.diff(ref, axis=0)
    ref_heading = np.arctan2(seg[:, 1], seg[:, 0])  # (Q-1,)
    ref_heading = np.append(ref_heading, ref_heading[-1])  # (Q,)
    q = len(ref)
    window = int(2.0 / ds)  # progress search window: the robot never skips ahead along the path

    # Per-route style: nominal speed, lookahead.
    nominal = rng.uniform(*cfg.speed_range)
    look = rng.uniform(*cfg.lookahead_range)
    if start_pose is None:
        yaw0 = float(wrap_angle(ref_heading[min(q - 1, int(0.5 / ds))] + rng.normal(0.0, cfg.start_yaw_noise)))
        pose = np.array([ref[0, 0], ref[0, 1], yaw0])
    else:
        pose = np.asarray(start_pose, dtype=np.float64).copy()
    poses = [pose]
    idx = 0
    speed_dev = 0.0  # AR(1) deviation of the step length from nominal, metres/step
    bias = 0.0  # AR(1) drifting yaw-change bias, radians/step
    slow_left = 0
    spins = 0  # consecutive in-place rotation steps
    spin_dir = 1.0
    for _ in range((cfg.max_steps if max_steps is None else max_steps) - 1):
        # Progress along the reference: closest point in a forward window.
        hi = min(q, idx + window)
        d = np.linalg.norm(ref[idx:hi] - pose[:2], axis=1)
        idx = idx + int(np.argmin(d))
        if np.linalg.norm(ref[-1] - pose[:2]) < cfg.goal_tolerance_m:
            break
        lookahead = float(np.clip(look + rng.normal(0.0, cfg.lookahead_jitter), 0.4, 2.5))
        # Turn sharpness ahead: shortens the lookahead (pure pursuit cuts corners by about the
        # lookahead) and lowers the speed.
        ahead = ref_heading[min(q - 1, idx + int(1.5 / ds))]
        path_turn = abs(float(wrap_angle(ahead - ref_heading[idx])))
        frac = min(1.0, path_turn / cfg.turn_slowdown_rad) if cfg.turn_slowdown_rad > 0 else 0.0
        lookahead *= 1.0 - 0.5 * frac
        tgt = ref[min(q - 1, idx + max(1, int(round(lookahead / ds))))]
        vec = tgt - pose[:2]
        alpha = float(wrap_angle(math.atan2(vec[1], vec[0]) - pose[2]))
        chord = max(float(np.linalg.norm(vec)), 1e-6)
        frac = max(frac, min(1.0, abs(alpha) / cfg.turn_slowdown_rad) if cfg.turn_slowdown_rad > 0 else 0.0)

        # Step length: nominal + AR(1) variation, capped before turns and during slow-downs.
        speed_dev = 0.8 * speed_dev + rng.normal(0.0, cfg.speed_jitter)
        step = nominal + speed_dev
        step = min(step, kin.max_step - frac * (kin.max_step - kin.min_step))
        if slow_left == 0 and rng.random() < cfg.slowdown_prob:
            slow_left = int(rng.integers(cfg.slowdown_steps[0], cfg.slowdown_steps[1] + 1))
        if slow_left > 0:
            slow_left -= 1
            step = min(step, kin.min_step + 0.02)
        step = float(np.clip(step, kin.min_step, kin.max_step))

        # Pure pursuit: curvature of the arc through the lookahead point, plus heading noise.
        kappa = 2.0 * math.sin(alpha) / chord
        bias = 0.9 * bias + rng.normal(0.0, cfg.heading_bias)
        dyaw_clean = kappa * step
        dyaw = dyaw_clean + bias + rng.normal(0.0, cfg.heading_noise)
        v = step / dt
        cmd = _safe_command(grid, pose, v, dyaw / dt, dyaw_clean / dt, cfg)
        if cmd is None:
            # A tight spot (e.g. a sharp turn through a door): rotate in place towards the
            # target, like a real operator. A disc robot sweeps nothing new when spinning. The
            # standing steps are recorded; the GNM filter later cuts the trajectory there.
            if spins >= cfg.max_spin_steps:
                break  # boxed in: the recording ends here, like an operator stopping the robot
            if spins == 0:
                spin_dir = math.copysign(1.0, alpha)  # one direction per spin, or it dithers
            spins += 1
            cmd = (0.0, spin_dir * kin.max_yaw_rate)
        else:
            spins = 0
        pose = integrate(pose, cmd[0], cmd[1], dt)
        poses.append(pose)
    return np.asarray(poses)


def drive_route(scene: Scene, rng: np.random.Generator, cfg: DriverConfig | None = None,
                planner: Planner | None = None) -> list[Route]:  # fmt: skip
    """Drive one start -> goal recording in `scene`; returns its filtered pieces (may be empty).

    `planner` can be passed to reuse one planner (its grids) for many routes in a scene; it must
    have been built on `scene.occupancy`. Raises ValueError when no start / goal pair with a
    planned path of at least `min_path_m` is found in `max_tries` samples.
    """
    cfg = cfg or DriverConfig()
    planner = planner or Planner(scene.occupancy, cfg.planner)
    if planner.grid is not scene.occupancy:
        raise ValueError(f"drive_route: the planner was built for another grid than scene {scene.name}")
    sampler = _Sampler(planner)
    for _ in range(cfg.max_tries):
        plan = _plan_drive(planner, sampler, rng, cfg)
        if plan is not None:
            break
    else:
        raise ValueError(
            f"drive_route: no start/goal pair with a path >= {cfg.min_path_m} m found in scene "
            f"{scene.name} after {cfg.max_tries} tries"
        )
    path, detour = plan
    poses = _execute(dilate(scene.occupancy, cfg.exec_margin_m), path, rng, cfg)  # (T, 3)
    pieces = split_by_progress(poses[:, :2], poses[:, 2])
    return [Route(poses[a:b, :2].copy(), poses[a:b, 2].copy(), path, detour) for a, b in pieces]
