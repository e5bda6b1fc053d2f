"""What one browser tab knows: the observation, the goal, the last plan (issue 6; issue 16 item 5).

Frames: world z-up metres (the benchmark scene's frame, or the trajectory's odometry frame for
upstream GNM folders); model waypoints are in spacing units in the current robot frame and go to
the world with `navwm.geometry.to_world`. Letters: C candidates, N horizon, M context frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.resources import World
from navwm.data.gnm import Trajectory
from navwm.explore import Decision
from navwm.geometry import to_world

PATH_Z = 0.06  # curves float a little above the floor so they are not z-fighting with it
GROUND_RGB = (150, 140, 122)  # the ground plane drawn under real robot data (no scene mesh)
CHOSEN_RGB = (255, 80, 40)
ROBOT_RGB = (255, 200, 0)
GOAL_RGB = (230, 40, 200)


@dataclass
class Observation:
    """What the model sees at timestep t of a trajectory (M context frames + current frame)."""

    traj: Trajectory
    t: int
    context: np.ndarray  # (M, H, W, 3) uint8 frames t-M..t-1 (the first frame repeats near the start)
    obs: np.ndarray  # (H, W, 3)
    spacing: float  # metres per waypoint unit of this dataset
    pose: np.ndarray  # (3,) world (x, y, yaw)
    world: World | None  # the benchmark scene, None for upstream GNM data
    note: str = ""  # e.g. "no data_config spacing: using the model's"


@dataclass
class Goal:
    image: np.ndarray | None  # (H, W, 3) or None (no goal)
    pose: np.ndarray | None  # (3,) world pose when known
    label: str
    index: int | None = None  # frame index when the goal is a frame of the observation's trajectory


@dataclass
class PlanView:
    """A `navwm.explore.Decision` placed in the world of its observation, plus what the scene shows."""

    obs: Observation
    goal: Goal | None
    planner: str
    candidates: np.ndarray  # (C, N, 3) spacing units, robot frame at t
    probs: np.ndarray | None  # (C,)
    anchors: np.ndarray | None  # (K, 2)
    world_xy: np.ndarray  # (C, N, 2) candidate positions in the world
    world_yaw: np.ndarray  # (C, N)
    frames: np.ndarray | None = None  # (C, F, H, W, 3) imagined frames
    ready: np.ndarray | None = None  # (C,) bool: frames decoded
    depth: np.ndarray | None = None  # (C, N, r, r)
    semantic: np.ndarray | None = None  # (C, N, r, r) class ids or (C, N, S, r, r) features
    chosen: int | None = None
    scores: np.ndarray | None = None  # (C,) higher is better; -inf = did not compete
    scorer: str = ""
    explanation: str = ""
    sim_frames: np.ndarray | None = None  # (C, N, H, W, 3) what the scene shows at each candidate pose
    prior_frames: np.ndarray | None = None  # (C, N, H, W, 3) the current frame warped by predicted depth
    prior_visible: np.ndarray | None = None  # (C, N, H, W) bool
    unrefined_frames: np.ndarray | None = None  # (C, N, H, W, 3) the imagined frames before the frame refiner
    checkpoint: str = ""
    timings: dict = field(default_factory=dict)

    @classmethod
    def of(cls, d: Decision, obs: Observation, goal: Goal | None, checkpoint: str = "") -> "PlanView":
        c, n = d.candidates.shape[:2]
        xy, yaw = to_world((d.candidates[..., :2] * obs.spacing).reshape(-1, 2), d.candidates[..., 2].reshape(-1),
                           obs.pose[:2], float(obs.pose[2]))  # fmt: skip
        return cls(obs=obs, goal=goal, planner=d.planner, candidates=d.candidates, probs=d.probs, anchors=d.anchors,
                   world_xy=xy.reshape(c, n, 2), world_yaw=yaw.reshape(c, n), frames=d.frames, ready=d.ready, depth=d.depth,
                   semantic=d.semantic, chosen=d.chosen, scores=d.scores, scorer=d.scorer, explanation=d.explanation,
                   prior_frames=d.prior_frames, prior_visible=d.prior_visible, unrefined_frames=d.unrefined_frames, checkpoint=checkpoint,
                   timings=dict(d.timings_ms))  # fmt: skip

    @property
    def rank_key(self) -> np.ndarray:
        """(C,) what orders candidates for display: planner scores, else intent probabilities."""
        if self.planner == "cem" and self.scores is not None:
            return np.where(np.isfinite(self.scores), self.scores, -1e30)
        return self.probs if self.probs is not None else np.zeros(len(self.candidates))

    def label(self, k: int) -> str:
        s = f"c{k}"
        if self.probs is not None:
            s += f" p={self.probs[k]:.2f}"
        if self.scores is not None and np.isfinite(self.scores[k]):
            s += f" s={self.scores[k]:.3g}"
        return ("* " if k == self.chosen else "") + s


def missing_labels(tr: Trajectory) -> list[str]:
    """Which ground-truth label kinds a trajectory lacks: "depth", "semantics" (class ids or
    navwm-label feature maps both count as semantics)."""
    out = []
    if tr.depth is None:
        out.append("depth")
    if tr.semantic is None and tr.semantic_features is None:
        out.append("semantics")
    return out


def ground_plane(position: np.ndarray, margin: float = 5.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A square ground quad at z = 0 under a recorded path (T, 2) metres, `margin` metres (at least
    20 % of the path's extent) beyond it -> vertices (4, 3) float32, faces (2, 3), centre (2,), side."""
    pos = np.asarray(position, np.float64)
    lo, hi = pos.min(0), pos.max(0)
    extent = float(max(hi - lo))
    size = extent + 2.0 * max(margin, 0.2 * extent)
    c = (lo + hi) / 2.0
    h = size / 2.0
    verts = np.array([[c[0] - h, c[1] - h, 0.0], [c[0] + h, c[1] - h, 0.0], [c[0] + h, c[1] + h, 0.0], [c[0] - h, c[1] + h, 0.0]], np.float32)
    return verts, np.array([[0, 1, 2], [0, 2, 3]], np.uint32), c, size
