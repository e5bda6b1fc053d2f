"""What the robot remembers between decisions of one episode (issue 14): odometry-fused goal
tracking, a contact memory, and the escape turn.

NavWM plans each decision from the images alone. Three failures of the closed loop come from
forgetting what the robot already knew one decision before (`docs/history.md`, second to fourth stops):

* **passing the goal.** The critic's pose head reads where the goal stands from each new frame.
  Its bearing is good (median error 5-11 degrees at every range on the validation carve) but its
  range is not: it saturates near 17 spacing units (goals beyond 24 steps were not trained on)
  and is off by 1-1.5 m at 1-2 m (mean error: the third stop's critic on 6000 same-route
  validation pairs 1-63 steps apart, docs/history.md; for goals 0.5-2 m ahead on the route, the
  pairs a near miss comes from, `bench/goal_align.py` measured 0.35 m median position error with
  the shipped checkpoints/navwm: other pairs, another statistic). Each decision's estimate is used
  alone, so a robot 1 m from the goal aims at a point off the goal and drives past.
* **pushing into a wall.** Facing a wall at 0.3 m, world reasoning puts it 1.5-2 m away (the
  training data never stands that close to one), so the safety term sees a free corridor and
  every decision drives into the same wall again.
* **no way out.** All K proposals move forward 0.5-1.4 m within +-45 degrees; facing a wall, every
  one of them is blocked.

What this module adds, each part a switch of `MemoryConfig`:

goal     The goal's position in the odometry frame, fused over the decisions from the pose-head
         measurements: each one is a point M_i = P_i + r_i u_i (taken at position P_i, world
         bearing u_i, unit, n_i its normal, range r_i) with an error s_r(r_i) = a + b r_i along the
         bearing and s_l(r_i) = s_b r_i + l_0 across it, and the fused goal G minimises

             sum_i  rho( n_i . (G - M_i) / s_l(r_i) ) + rho( u_i . (G - M_i) / s_r(r_i) ),

         rho the Cauchy loss (scale c = 1.5: the head's bearing errors are heavy-tailed, median
         5-11 degrees but mean 15-30): iteratively reweighted least squares on the 2x2 normal
         equations (a static Kalman fusion with robust weights), started at the nearest-range
         measurement. A range above `range_saturation`
         is a lower bound in truth (the head saturates), so its s_r is multiplied by
         `saturated_scale`. Near ranges, which the head reads best, dominate as they come. The
         across-bearing scale grows with the measured range, not with |G - P_i|: with the latter,
         two bearings from one place pull G onto the robot (measured: the fused goal collapsed
         to the robot after a turn against a wall). A measurement taken right after a contact is
         left out: facing a wall at 0.3 m the head answers "straight ahead" whatever the heading.
         The fused point goes back into the robot's frame as the decision's goal estimate (x, y),
         the latest measurement's yaw and steps kept. One track per goal image (the topological
         mode's subgoals each get their own).
bumps    Where the robot touched something. A contact is known without a map: the commanded step
         was not achieved (odometry against command, or a bumper). The obstacle lies one body
         radius beyond the reached position in the commanded direction; a short segment of points
         across that direction stands for its surface. The safety term reads these points beside
         the obstacles seen in the current frame's predicted depth (navwm.eval.scorers).
explore  Where the robot has been: the odometry positions of its past decisions. A candidate whose
         end lies near a place visited before (all but the last `explore_skip` decisions) loses
         `explore_weight` x exp(-d^2 / (2 explore_radius^2)), d its end's distance to the nearest
         such place: when the goal is not in view and its estimate is a guess, this keeps the robot
         from returning to a dead end it already tried. Off by default.
map      Where the robot has seen obstacles: the points of each decision's current-frame depth
         (world reasoning, the safety term's `obstacle_points`) and the bumps, kept in the odometry
         frame for the newest `map_views` decisions. The goal term then measures each candidate's
         end by its *geodesic* distance to the goal estimate around those obstacles (grown by
         `map_inflate`) on a `map_cell` grid of half-width `map_extent` around the robot (Dijkstra,
         8-connected; unseen cells are free, so the field is optimistic), instead of the straight
         line: a goal behind a wall that was seen is approached around the wall's end, the way a
         bug algorithm follows an obstacle. The goal is pulled in to the candidates' reach along
         its bearing first, as the straight-line term does, so the two agree where nothing is in
         the way (routed to the full estimate, the term rewarded the longest candidates and lost 7
         of 23 validation successes). Off by default.
escape   When every candidate would touch a known obstacle (clearance below the body radius) and
         the last decision ended in contact, turn in place instead: `escape_turn` radians over the
         plan's N waypoints, towards the side whose straight probe path keeps more clearance (the
         goal's side on a tie).

Odometry here is the executed pose of the simulator, without noise: a wheeled robot's odometry
drifts by a few per cent of the distance, small against the pose head's errors over one episode.

Units: positions in metres (world / odometry frame), robot frame x forward, y left; goal estimates
in waypoint-spacing units as everywhere in the planner.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from navwm.geometry import to_local, to_world, wrap_angle

PARTS = ("goal", "bumps", "escape", "explore", "map")
SETTINGS = ("goal_reset", "view_gate", "range_gate", "near_gate", "far_gate", "explore_weight", "explore_radius", "escape_turn", "map_inflate")  # settable as NAME=VALUE (from_parts)


@dataclass
class MemoryConfig:
    goal: bool = True
    bumps: bool = True
    escape: bool = True
    explore: bool = False
    bearing_sigma: float = 0.2  # rad: the pose head's bearing error (validation: median 0.1-0.2, heavy tail)
    range_sigma: tuple[float, float] = (0.5, 0.5)  # a, b of s_r(r) = a + b r, spacing units (validation: error ~ 0.5 r)
    range_saturation: float = 12.0  # spacing units: above it the head's range is a lower bound
    saturated_scale: float = 4.0  # s_r multiplied by this above the saturation
    lateral_floor: float = 1.0  # spacing units: l_0 of s_l
    robust_scale: float = 1.5  # c of the Cauchy loss, in units of each residual's own scale
    max_measurements: int = 64  # per track, the newest kept
    # Innovation reset (off at 0): a new measurement whose point lies more than this many of its own
    # error scales from the fused goal (sqrt(z_l^2 + z_r^2), the scales s_l, s_r of the docstring)
    # restarts the track from it. For a goal in view the pose head's readings agree and the fusion
    # steadies them; for a goal out of view they wander as the robot moves, and a fused guess is a
    # steady wrong target (docs/history.md, third stop): the reset lets the newest reading lead there.
    goal_reset: float = 0.0
    # View gate (off at 0), degrees: a reading is fused only while the track's goal lies within this
    # angle of the heading. A goal out of the camera's view cannot be read from the frame: measured
    # along closed-loop rollouts (bench/goal_oracle.py, the RGB goal reader), the bearing error is
    # 5 degrees for goals within 15 degrees of the heading, 20 at 15-45, 60 at 45-90 and 112 behind:
    # the reader answers "ahead" for a goal it cannot see. Gated, the track carries such a goal by
    # odometry until it is back in view.
    view_gate: float = 0.0
    # Range gate (off at 0), metres: a reading is fused only when its own range is at most this. Along
    # the validation rollouts the critic's range holds within 1-4 m of a goal ahead (read / true 0.84-1.0,
    # quartiles within +-30 %) and falls to 0.56 at 6-9 m and 0.24 beyond (docs/history.md, sixteenth
    # stop): far readings place the goal short. Until a reading within the gate comes, the decision
    # uses its own reading as it is (the track stays empty). Measured with the shipped critic and
    # --near-goal 2: 18/50 validation episodes against 23/50 without the track, so off by default.
    range_gate: float = 0.0
    # Recognition gate (off at 0), a probability: a reading is fused only when the critic's own
    # p_far (sigmoid of its far_logit: "this goal is not on the route ahead of this frame") is at most
    # this; the others are carried by odometry from the readings fused before. The pose head answers
    # "ahead" for a goal it cannot see, and what it cannot see it says: along the closed loop on the
    # validation carve (runs of the shipped critic C, docs/history.md, seventeenth stop) p_far tells a
    # goal in the field of view with a free line of sight from one that is not at AUC 0.82, and the
    # readings with p_far < 0.1 (40 % of the decisions) are off by a median 7.0 degrees against 17.2
    # for all. Until one reading passes, the decision uses its own reading as it is (the track stays
    # empty). Needs the p_far of each reading (`goal_estimate(..., p_far=)`): the planner passes the
    # critic's where the checkpoint has one. Measured with --near-goal 2: 25/50 validation episodes at 0.1
    # (+5 / -3 against no track), 22/50 at 0.2, so within chance and off by default.
    far_gate: float = 0.0
    # Near gate (off at 0), metres: a reading whose own range is below this is not fused; the goal is
    # carried by odometry from the farther readings. Along the validation rollouts of the shipped
    # critic (seventeenth stop) its recognised readings (p_far < 0.1) read at 2-6 m are off by 5-8 degrees, those
    # read within 1 m by 67 (their true range 2.2x the read one): the robot that drove at a goal
    # passing it 0.3 m aside turned away in the last metre on the near readings. Measured at 1.5 m:
    # 21/50 validation episodes against 23/50 without the track, so off by default.
    near_gate: float = 0.0
    body_radius: float = 0.3  # metres: the bumped surface lies this far beyond the reached position
    bump_width: float = 0.6  # metres: the remembered surface segment across the commanded direction
    bump_points: int = 5
    max_bumps: int = 24  # contacts remembered, the newest kept
    escape_turn: float = math.pi / 2  # rad over the plan's N waypoints (execute 2 of 4: 45 degrees a decision)
    probe_length: float = 1.0  # metres: the straight probe paths that choose the escape side
    probe_angle: float = math.pi / 3  # rad either side of forward
    explore_weight: float = 2.0  # foresight-score units (the goal term moves by ~2 per spacing unit with the shipped weights)
    explore_radius: float = 0.5  # metres
    explore_skip: int = 2  # the newest decisions' places are not "visited before" (the robot is still there)
    map: bool = False
    map_cell: float = 0.1  # metres: the geodesic field's grid
    map_extent: float = 6.0  # metres: the field covers the square of this half-width around the robot
    map_inflate: float = 0.3  # metres: obstacles grow by this (the body radius) before the field is computed
    map_views: int = 40  # decisions whose obstacle points are kept, the newest

    def __post_init__(self):
        a, b = self.range_sigma
        if not (self.bearing_sigma > 0 and a > 0 and b >= 0 and self.range_saturation > 0 and self.saturated_scale >= 1 and self.robust_scale > 0
                and self.lateral_floor > 0):
            raise ValueError(f"MemoryConfig: invalid goal-tracking noise model {self}")
        if not self.goal_reset >= 0:
            raise ValueError(f"MemoryConfig: goal_reset must be >= 0 (0: off), got {self.goal_reset}")
        if not 0 <= self.view_gate <= 180:
            raise ValueError(f"MemoryConfig: view_gate must lie in [0, 180] degrees (0: off), got {self.view_gate}")
        if not (math.isfinite(self.range_gate) and self.range_gate >= 0):
            raise ValueError(f"MemoryConfig: range_gate must be a finite number of metres >= 0 (0: off), got {self.range_gate}")
        if not (math.isfinite(self.near_gate) and self.near_gate >= 0):
            raise ValueError(f"MemoryConfig: near_gate must be a finite number of metres >= 0 (0: off), got {self.near_gate}")
        if not 0 <= self.far_gate < 1:
            raise ValueError(f"MemoryConfig: far_gate must be a probability in [0, 1) (0: off), got {self.far_gate}")
        if self.max_measurements < 1 or self.max_bumps < 0 or self.bump_points < 1 or self.body_radius <= 0 or self.bump_width < 0:
            raise ValueError(f"MemoryConfig: invalid contact-memory settings {self}")
        if not 0 < self.escape_turn <= math.pi or self.probe_length <= 0 or not 0 < self.probe_angle < math.pi:
            raise ValueError(f"MemoryConfig: invalid escape settings {self}")
        if self.explore_weight < 0 or self.explore_radius <= 0 or self.explore_skip < 0:
            raise ValueError(f"MemoryConfig: invalid exploration settings {self}")
        if not (0 < self.map_cell <= self.map_extent / 4 and self.map_inflate >= 0 and self.map_views >= 1):
            raise ValueError(f"MemoryConfig: invalid map settings (map_cell {self.map_cell}, map_extent {self.map_extent}, "
                             f"map_inflate {self.map_inflate}, map_views {self.map_views})")

    @classmethod
    def from_parts(cls, text: str) -> "MemoryConfig | None":
        """'goal,bumps,escape' (any subset, comma-separated) -> a config with those parts on; '' -> None.
        A NAME=VALUE item sets a numeric setting, e.g. 'goal,bumps,escape,goal_reset=3'."""
        items = [p.strip() for p in text.split(",") if p.strip()]
        parts = [p for p in items if "=" not in p]
        bad = [p for p in parts if p not in PARTS]
        if bad:
            raise ValueError(f"memory parts {bad} unknown; choose from {PARTS} (or NAME=VALUE of {SETTINGS})")
        settings = {}
        for item in (p for p in items if "=" in p):
            name, value = (x.strip() for x in item.split("=", 1))
            if name not in SETTINGS:
                raise ValueError(f"memory setting {name!r} in {item!r} unknown; choose from {SETTINGS}")
            try:
                settings[name] = type(getattr(cls(), name))(float(value))
            except ValueError:
                raise ValueError(f"memory setting {item!r}: {value!r} is not a number") from None
        if not parts:
            if settings:
                raise ValueError(f"memory settings {sorted(settings)} given without a part to apply to; add one of {PARTS}")
            return None
        return cls(**{p: p in parts for p in PARTS}, **settings)

    def describe(self) -> str:
        """The parts that are on, then every numeric setting that differs from its default, e.g.
        'goal+bumps+escape+goal_reset=3' (rollout file tags and report rows)."""
        base = MemoryConfig()
        changed = [f"{n}={getattr(self, n):g}" for n in SETTINGS if getattr(self, n) != getattr(base, n)]
        return "+".join([p for p in PARTS if getattr(self, p)] + changed) or "none"


def goal_key(image) -> str:
    """The track key of a goal image (H, W, 3): a digest of its bytes."""
    a = np.ascontiguousarray(np.asarray(image))
    return hashlib.blake2b(a.tobytes() + str(a.shape).encode(), digest_size=8).hexdigest()


def _cauchy_weight(z: np.ndarray, c: float) -> np.ndarray:
    """IRLS weight of the Cauchy loss rho(z) = c^2 / 2 log(1 + (z / c)^2) for normalised residuals z."""
    return 1.0 / (1.0 + (np.asarray(z) / c) ** 2)


def _error_scales(r, cfg: MemoryConfig) -> tuple[np.ndarray, np.ndarray]:
    """The pose head's error scales of readings at ranges `r`: s_r along the bearing (grown past the
    range saturation, where a range is a lower bound) and s_l across it (module docstring)."""
    r = np.asarray(r, np.float64)
    a, b = cfg.range_sigma
    s_r = (a + b * r) * np.where(r > cfg.range_saturation, cfg.saturated_scale, 1.0)
    return s_r, cfg.bearing_sigma * r + cfg.lateral_floor


def fuse_goal(positions: np.ndarray, bearings: np.ndarray, ranges: np.ndarray, cfg: MemoryConfig, iterations: int = 10) -> np.ndarray:
    """The goal point (2,) from measurements taken at `positions` (M, 2) with world bearings (M,) rad
    and ranges (M,), all lengths in one unit (spacing units): the robust least squares of the module
    docstring."""
    p = np.asarray(positions, np.float64).reshape(-1, 2)
    th = np.asarray(bearings, np.float64).reshape(-1)
    r = np.asarray(ranges, np.float64).reshape(-1)
    if not (len(p) == len(th) == len(r)) or len(p) == 0:
        raise ValueError(f"fuse_goal: need M >= 1 positions, bearings and ranges of one length, got {len(p)}, {len(th)}, {len(r)}")
    u = np.stack([np.cos(th), np.sin(th)], 1)  # (M, 2)
    n = np.stack([-u[:, 1], u[:, 0]], 1)
    m = p + u * r[:, None]  # (M, 2) the measured points
    s_r, s_l = _error_scales(r, cfg)  # (M,) along the bearing, across it
    wr, wl = 1.0 / s_r**2, 1.0 / s_l**2
    g = m[np.argmin(s_r)]
    for _ in range(iterations):
        A = np.einsum("m,mi,mj->ij", wl, n, n) + np.einsum("m,mi,mj->ij", wr, u, u)  # (2, 2), positive definite
        rhs = np.einsum("m,mi,m->i", wl, n, (n * m).sum(1)) + np.einsum("m,mi,m->i", wr, u, (u * m).sum(1))
        g = np.linalg.solve(A, rhs)
        zl, zr = ((g - m) * n).sum(1) / s_l, ((g - m) * u).sum(1) / s_r
        wl, wr = _cauchy_weight(zl, cfg.robust_scale) / s_l**2, _cauchy_weight(zr, cfg.robust_scale) / s_r**2
    return g


@dataclass
class _Track:
    positions: list[np.ndarray] = field(default_factory=list)  # (2,) spacing units, odometry frame
    bearings: list[float] = field(default_factory=list)
    ranges: list[float] = field(default_factory=list)


class NavMemory:
    """One episode's memory; `move(pose)` before each decision gives it the odometry pose."""

    def __init__(self, spacing: float, config: MemoryConfig | None = None):
        if not spacing > 0:
            raise ValueError(f"NavMemory: spacing must be > 0 metres, got {spacing}")
        self.spacing = float(spacing)
        self.config = config or MemoryConfig()
        self.pose = np.zeros(3)  # (3,) odometry x, y metres, yaw
        self.visited: list[np.ndarray] = []  # (2,) world metres, the pose of each decision
        self.tracks: dict[str, _Track] = {}
        self.bumps: list[np.ndarray] = []  # (P, 2) world points per contact
        self.views: list[np.ndarray] = []  # (M, 2) world points of the obstacles seen at each decision (map)
        self.contact_since_move = False  # a contact during the steps since the last `move`
        self.last_contact = False  # ... and during the decision before (what the escape rule reads)
        self.log: list[dict] = []

    # ----------------------------------------------------------------- odometry
    def move(self, pose) -> None:
        """The odometry pose (3,) of the next decision."""
        self.pose = np.asarray(pose, np.float64).copy()
        self.last_contact, self.contact_since_move = self.contact_since_move, False
        self.visited.append(self.pose[:2].copy())

    # ----------------------------------------------------------------- exploration
    def explore_scores(self, ends_m) -> np.ndarray:
        """(K,) the exploration term (<= 0) of candidates ending at `ends_m` (K, 2) metres, robot frame."""
        e = np.asarray(ends_m, np.float64).reshape(-1, 2)
        old = self.visited[: len(self.visited) - self.config.explore_skip] if self.config.explore_skip else self.visited
        if not self.config.explore or not old:
            return np.zeros(len(e))
        local, _ = to_local(np.stack(old), np.zeros(len(old)), self.pose[:2], float(self.pose[2]))  # (V, 2)
        d2 = ((e[:, None, :] - local[None]) ** 2).sum(-1).min(1)  # (K,)
        return -self.config.explore_weight * np.exp(-d2 / (2.0 * self.config.explore_radius**2))

    # ----------------------------------------------------------------- goal
    def goal_estimate(self, key: str, measurement, p_far: float | None = None) -> np.ndarray:
        """Add the pose head's `measurement` (4,) = (x, y spacing units robot frame, yaw, steps) of goal
        `key` seen from the current pose -> the fused estimate (4,) in the robot frame (the
        measurement itself with `goal` off). `p_far`: the critic's probability that the goal is not
        on the route ahead of this frame, which `far_gate` reads (required when it is on)."""
        m = np.asarray(measurement, np.float64).reshape(-1)
        if m.shape != (4,) or not np.isfinite(m[:2]).all():
            raise ValueError(f"NavMemory.goal_estimate: measurement must be 4 finite values (x, y, yaw, steps), got {m}")
        if self.config.far_gate > 0 and (p_far is None or not 0.0 <= float(p_far) <= 1.0):
            raise ValueError(f"NavMemory.goal_estimate: far_gate={self.config.far_gate:g} needs the reading's p_far in [0, 1], got {p_far!r}")
        if not self.config.goal:
            return m
        tr = self.tracks.setdefault(key, _Track())
        here = self.pose[:2] / self.spacing
        used = not self.last_contact or not tr.ranges  # after a contact the view is a wall (module docstring)
        read_m = float(np.hypot(m[0], m[1])) * self.spacing
        far = self.config.range_gate > 0 and read_m > self.config.range_gate  # the reading places the goal short (range_gate)
        near = self.config.near_gate > 0 and read_m < self.config.near_gate  # the pose head's worst readings (near_gate)
        unrecognised = self.config.far_gate > 0 and float(p_far) > self.config.far_gate  # the critic does not see the goal (far_gate)
        if far or near or unrecognised:
            used = False
        # The track's goal before this reading: what the view gate and the innovation reset compare with.
        prior = (fuse_goal(np.stack(tr.positions), np.array(tr.bearings), np.array(tr.ranges), self.config)
                 if used and tr.ranges and (self.config.view_gate > 0 or self.config.goal_reset > 0) else None)  # fmt: skip
        gated = False
        if prior is not None and self.config.view_gate > 0:  # the tracked goal out of view: the frame cannot show it
            d = prior - here
            gated = abs(math.degrees(wrap_angle(math.atan2(d[1], d[0]) - float(self.pose[2])))) > self.config.view_gate
            used = not gated
        reset = False
        if used and prior is not None and self.config.goal_reset > 0:
            z = self._innovation(tr, here, m[:2], prior)
            if z > self.config.goal_reset:  # the reading disagrees with the track: restart from it
                tr.positions.clear(), tr.bearings.clear(), tr.ranges.clear()
                reset = True
        if used:
            tr.positions.append(here)
            tr.bearings.append(float(math.atan2(m[1], m[0]) + self.pose[2]))
            tr.ranges.append(float(np.hypot(m[0], m[1])))
            del tr.positions[: -self.config.max_measurements], tr.bearings[: -self.config.max_measurements], tr.ranges[: -self.config.max_measurements]
        if tr.ranges:
            g = fuse_goal(np.stack(tr.positions), np.array(tr.bearings), np.array(tr.ranges), self.config)
            local, _ = to_local(g[None], np.zeros(1), here, float(self.pose[2]))
            out = np.array([local[0, 0], local[0, 1], m[2], m[3]])
        else:  # nothing fused yet (every reading so far beyond the range gate or unrecognised): this reading as it is
            out = m.copy()
        self.log.append({"key": key, "measured": m[:2].round(2).tolist(), "fused": out[:2].round(2).tolist(), "n": len(tr.ranges), "used": used,
                         "reset": reset, "gated": gated, "far": far,
                         "near": near, "unrecognised": unrecognised})  # fmt: skip
        return out

    def _innovation(self, tr: _Track, here: np.ndarray, xy: np.ndarray, fused: np.ndarray | None = None) -> float:
        """How far the reading `xy` (2,) spacing units, robot frame, taken at `here` lies from the
        track's fused goal (`fused`, computed when not given), in units of the reading's own error
        scales (s_l across, s_r along)."""
        cfg = self.config
        g = fuse_goal(np.stack(tr.positions), np.array(tr.bearings), np.array(tr.ranges), cfg) if fused is None else fused
        r = float(np.hypot(xy[0], xy[1]))
        th = float(math.atan2(xy[1], xy[0]) + self.pose[2])
        u = np.array([math.cos(th), math.sin(th)])
        nrm = np.array([-u[1], u[0]])
        d = g - (here + u * r)
        s_r, s_l = (float(v) for v in _error_scales(r, cfg))
        return float(math.hypot(float(d @ nrm) / s_l, float(d @ u) / s_r))

    # ----------------------------------------------------------------- contacts
    def add_contact(self, start_xy, commanded_xy, reached_xy) -> None:
        """A step from `start_xy` commanded to `commanded_xy` stopped at / slid to `reached_xy` (world
        metres): remember the touched surface (module docstring)."""
        self.contact_since_move = True
        if not self.config.bumps or self.config.max_bumps == 0:
            return
        a, c, q = (np.asarray(v, np.float64)[:2] for v in (start_xy, commanded_xy, reached_xy))
        d = c - a
        if np.linalg.norm(d) < 1e-9:
            return
        d = d / np.linalg.norm(d)
        t = np.array([-d[1], d[0]])
        s = np.linspace(-0.5, 0.5, self.config.bump_points)[:, None] * self.config.bump_width
        self.bumps.append(q + d * self.config.body_radius + s * t)  # (P, 2)
        del self.bumps[: -self.config.max_bumps]

    def obstacles(self) -> np.ndarray:
        """(M, 2) remembered obstacle points in the current robot frame, metres (forward, left)."""
        if not self.bumps:
            return np.zeros((0, 2))
        pts = np.concatenate(self.bumps)
        local, _ = to_local(pts, np.zeros(len(pts)), self.pose[:2], float(self.pose[2]))
        return local

    # ----------------------------------------------------------------- map
    def add_view(self, points_m) -> None:
        """The obstacle points (M, 2) metres (forward, left) seen from the current pose (map)."""
        if not self.config.map:
            return
        pts = np.asarray(points_m, np.float64).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(1)]
        world, _ = to_world(pts, np.zeros(len(pts)), self.pose[:2], float(self.pose[2]))
        self.views.append(world)
        del self.views[: -self.config.map_views]

    def map_points(self) -> np.ndarray:
        """(M, 2) the mapped obstacle points (views and bumps) in the current robot frame, metres."""
        pts = self.views + self.bumps
        if not pts:
            return np.zeros((0, 2))
        world = np.concatenate(pts)
        local, _ = to_local(world, np.zeros(len(world)), self.pose[:2], float(self.pose[2]))
        return local

    def goal_field(self, goal_m):
        """The geodesic distance to the goal at `goal_m` (2,) metres, robot frame, around the mapped
        obstacles: a function (K, 2) metres robot frame -> (K,) metres (module docstring, map). The
        goal term (`navwm.eval.scorers.score_goal`) calls it with its target already pulled in to the
        candidates' reach. Points inside an obstacle get the largest finite distance plus their
        straight distance; if the goal cannot be reached on the grid at all, the straight distance."""
        cfg = self.config
        goal = np.asarray(goal_m, np.float64).reshape(2)
        n = int(round(2 * cfg.map_extent / cfg.map_cell))
        blocked = np.zeros((n, n), np.uint8)
        pts = self.map_points()
        if len(pts):
            ij = np.floor((pts + cfg.map_extent) / cfg.map_cell).astype(np.int64)
            ok = ((ij >= 0) & (ij < n)).all(1)
            blocked[ij[ok, 0], ij[ok, 1]] = 1
            r = int(math.ceil(cfg.map_inflate / cfg.map_cell))
            if r > 0:
                blocked = cv2.dilate(blocked, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        free = blocked == 0
        # The goal, or where it leaves the grid: clip along its direction, the rest is a straight line.
        lim = cfg.map_extent - cfg.map_cell
        scale = min(1.0, lim / max(float(np.abs(goal).max()), 1e-9))
        entry = goal * scale
        rest = float(np.linalg.norm(goal - entry))
        gi = np.clip(np.floor((entry + cfg.map_extent) / cfg.map_cell).astype(np.int64), 0, n - 1)
        if not free[gi[0], gi[1]]:  # the goal lies in an obstacle: its nearest free cell
            fi, fj = np.nonzero(free)
            if len(fi) == 0:
                return lambda q: np.linalg.norm(np.asarray(q, np.float64).reshape(-1, 2) - goal, axis=1)
            k = int(np.argmin((fi - gi[0]) ** 2 + (fj - gi[1]) ** 2))
            gi = np.array([fi[k], fj[k]])
        dist = _grid_geodesic(free, (int(gi[0]), int(gi[1])), cfg.map_cell) + rest  # (n, n) metres, inf where blocked / cut off
        finite = np.isfinite(dist)
        worst = float(dist[finite].max()) if finite.any() else 0.0

        def field(q) -> np.ndarray:
            q = np.asarray(q, np.float64).reshape(-1, 2)
            straight = np.linalg.norm(q - goal, axis=1)
            ij = np.floor((q + cfg.map_extent) / cfg.map_cell).astype(np.int64)
            inside = ((ij >= 0) & (ij < n)).all(1)
            out = straight.copy()
            d = np.full(len(q), np.inf)
            d[inside] = dist[ij[inside, 0], ij[inside, 1]]
            out[inside] = np.where(np.isfinite(d[inside]), d[inside], worst + straight[inside])
            return out

        return field

    # ----------------------------------------------------------------- escape
    def escape_waypoints(self, clearance_fn, n: int, goal_xy=None) -> tuple[np.ndarray, str]:
        """The turn in place (N, 3) spacing units of the escape rule and why. `clearance_fn((2, S, 2)
        metres) -> (2,)` measures two straight probe paths, left and right of forward."""
        cfg = self.config
        s = np.linspace(1.0 / n, 1.0, n)[:, None] * cfg.probe_length  # (N, 1)
        dirs = np.array([[math.cos(cfg.probe_angle), math.sin(cfg.probe_angle)], [math.cos(cfg.probe_angle), -math.sin(cfg.probe_angle)]])
        probes = s[None] * dirs[:, None, :]  # (2, N, 2): left, right
        c_left, c_right = (float(v) for v in clearance_fn(probes))
        if abs(c_left - c_right) > 1e-6:
            sign, why = (1.0, "left") if c_left > c_right else (-1.0, "right")
        else:
            sign = 1.0 if goal_xy is None or goal_xy[1] >= 0 else -1.0
            why = "the goal's side"
        yaw = sign * cfg.escape_turn * np.arange(1, n + 1) / n
        wp = np.stack([np.zeros(n), np.zeros(n), wrap_angle(yaw)], 1)
        return wp, f"escape: every candidate touches a known obstacle after a contact, turn in place {math.degrees(cfg.escape_turn):.0f} deg {why} " \
                   f"(probe clearance left {c_left:.2f} m, right {c_right:.2f} m)"  # fmt: skip


def _grid_geodesic(free: np.ndarray, source: tuple[int, int], cell: float) -> np.ndarray:
    """Shortest-path lengths (n, n) metres from cell `source` over the `free` (n, n) bool cells,
    8-connected (a diagonal step costs sqrt(2) cells and needs both side cells free, so paths never
    squeeze between two diagonal obstacle cells); inf where blocked or unreachable."""
    n0, n1 = free.shape
    idx = np.arange(n0 * n1).reshape(n0, n1)
    rows, cols, w = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):  # each undirected neighbour pair once: cell a, cell b = a + (di, dj)
        ra, rb = slice(0, n0 - di), slice(di, n0)  # di >= 0
        ca, cb = slice(max(0, -dj), n1 - max(0, dj)), slice(max(0, dj), n1 - max(0, -dj))
        ok = free[ra, ca] & free[rb, cb]
        if di and dj:  # no corner cutting: both side cells (a + (di, 0), a + (0, dj)) free too
            ok &= free[rb, ca] & free[ra, cb]
        ia, ib = idx[ra, ca][ok], idx[rb, cb][ok]
        rows += [ia, ib]
        cols += [ib, ia]
        w += [np.full(2 * len(ia), cell * (math.sqrt(2.0) if di and dj else 1.0))]
    g = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n0 * n1, n0 * n1)).tocsr()
    d = dijkstra(g, directed=False, indices=source[0] * n1 + source[1])
    d = d.reshape(n0, n1)
    d[~free] = np.inf
    return d
