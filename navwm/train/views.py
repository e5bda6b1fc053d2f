"""Off-route views: frames rendered from poses beside the recorded routes (issue 14).

The recorded trajectories only ever look along their route, so a goal reader trained on them learns
"the goal is ahead". In the closed loop the robot strays and turns, and along the rollouts the goal
readers were off by 5 degrees for goals ahead and by 20-130 degrees for goals beside or behind
(docs/history.md, thirteenth stop). `render_off_route` renders what such states look like, from the
trajectory's own scene (meta.json family / seed, rebuilt by navwm.scenes) with its own camera:

    position  the route frame t's position plus N(0, lateral_m) per axis, kept only in free space
              (the scene's occupancy; up to 4 draws a view)
    heading   the route's heading at t plus, with chance 1/2, a uniform angle (any heading: goals
              beside and behind), else N(0, 30 degrees) (goals a little off the heading)

Each view remembers its trajectory and t, so a trainer pairs it with route frames t + o of the same
trajectory and labels the pair with the goal frame's pose seen from the view's pose. Used by the RGB
goal reader (navwm.train.goal_reader, on pixels) and the critic's pose head (navwm.train.critic, on
the VAE latents of the views).

`render_approach` renders the states a closed loop ends in: the last metres before a goal, with the
goal off to one side. Along the validation rollouts the critic read goals 15-45 degrees aside as 15-22
degrees nearer "ahead" than they were, and the in-view failures were goals passed at 1-2 m as they slid
aside (docs/history.md, fifteenth stop); an off-route view stands next to a route frame t and is paired
with goals t + o ahead of it, so few of its pairs are such states. An approach view is drawn around
its goal frame t instead:

    position  0.3-3 m from frame t's position (uniform), on the side the route comes from: the
              direction back along the route's heading at t, spread by N(0, 45 degrees)
    heading   turned so that the goal lies at a bearing uniform in +-60 degrees

and it is paired with frame t itself. Measured (sixteenth stop): with half the pose batch such pairs,
the critic halves its error on validation approach views 1-2 m away, 15-45 degrees aside (16.5 -> 7.7
degrees), but the closed loop on test does not follow; not in the shipped recipe.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

import numpy as np

from navwm.geometry import wrap_angle

HEADING_SIGMA = math.radians(30.0)  # the heading offset's spread when it is not uniform
APPROACH_RANGE_M = (0.3, 3.0)  # approach views: the view's distance to the goal frame
APPROACH_BEARING_DEG = 60.0  # approach views: the goal's bearing from the view, uniform in +-this
APPROACH_SPREAD = math.radians(45.0)  # approach views: the spread of the side the view stands on


@dataclass
class OffRouteViews:
    """V rendered views: frames[v] seen from pose[v] (world x, y metres, yaw), made beside frame t[v]
    of trajectory traj[v] (an index into the list of trajectories given to `render_off_route`)."""

    frames: np.ndarray  # (V, S, S, 3) uint8
    pose: np.ndarray  # (V, 3)
    traj: np.ndarray  # (V,) int64
    t: np.ndarray  # (V,) int64

    def __len__(self) -> int:
        return len(self.t)


def render_off_route(trajectories: list, per_traj: int, rng: np.random.Generator, image_size: int, lateral_m: float = 0.6,
                     progress: str | None = None) -> OffRouteViews:  # fmt: skip
    """`per_traj` views of each loaded trajectory (navwm.data.gnm.Trajectory) that names its scene and
    camera in meta.json (the others, upstream data, are skipped), resized to image_size with INTER_AREA
    like the recorded frames. `progress`: a program name to print the count and time under."""
    if per_traj < 1 or image_size < 1 or lateral_m < 0:
        raise ValueError(f"render_off_route: need per_traj >= 1, image_size >= 1, lateral_m >= 0; got {per_traj}, {image_size}, {lateral_m}")

    def pick(tr, free) -> tuple[int, np.ndarray] | None:
        t = int(rng.integers(len(tr)))
        xy = tr.position[t] + rng.normal(0.0, lateral_m, 2)
        if not free(xy):
            return None
        dyaw = rng.uniform(-math.pi, math.pi) if rng.random() < 0.5 else rng.normal(0.0, HEADING_SIGMA)
        return t, np.array([xy[0], xy[1], _wrap(tr.yaw[t] + dyaw)])

    return _render(trajectories, per_traj, image_size, pick, "render_off_route", progress, "off-route")


def render_approach(trajectories: list, per_traj: int, rng: np.random.Generator, image_size: int, min_range_m: float = APPROACH_RANGE_M[0],
                    max_range_m: float = APPROACH_RANGE_M[1], bearing_deg: float = APPROACH_BEARING_DEG,
                    progress: str | None = None, range_law: str = "uniform", line_of_sight: bool = False) -> OffRouteViews:  # fmt: skip
    """`per_traj` approach views of each trajectory (the goal frame's neighbourhood, module docstring):
    view v stands `min_range_m`..`max_range_m` from route frame t[v]'s position (uniform in metres, or in
    log metres with `range_law="log"`), on the side the route comes from (its direction back from the goal
    spread by APPROACH_SPREAD), turned so that the goal lies at a bearing uniform in +-`bearing_deg`. With
    `line_of_sight` the straight segment from the view to the goal stays in free space (the occupancy grid,
    inflated by the robot: a far view does not look at the goal through a wall). A trainer pairs it with
    route frame t[v] itself (offset 0)."""
    if per_traj < 1 or image_size < 1 or not 0 < min_range_m <= max_range_m or not 0 <= bearing_deg <= 180 or range_law not in ("uniform", "log"):
        raise ValueError(f"render_approach: need per_traj >= 1, image_size >= 1, 0 < min_range_m <= max_range_m, 0 <= bearing_deg <= 180, "
                         f"range_law uniform or log; got {per_traj}, {image_size}, {min_range_m}, {max_range_m}, {bearing_deg}, {range_law!r}")  # fmt: skip

    def pick(tr, free) -> tuple[int, np.ndarray] | None:
        t = int(rng.integers(len(tr)))
        r = rng.uniform(min_range_m, max_range_m) if range_law == "uniform" else math.exp(rng.uniform(math.log(min_range_m), math.log(max_range_m)))
        back = tr.yaw[t] + math.pi + rng.normal(0.0, APPROACH_SPREAD)  # from the goal towards the view
        xy = tr.position[t] + r * np.array([math.cos(back), math.sin(back)])
        if not free(xy):
            return None
        if line_of_sight and not free(xy[None] + np.linspace(0.0, 1.0, max(2, int(math.ceil(r / 0.05)) + 1))[:, None] * (tr.position[t] - xy)[None]):
            return None
        beta = math.radians(rng.uniform(-bearing_deg, bearing_deg))  # the goal's bearing seen from the view
        return t, np.array([xy[0], xy[1], _wrap(back + math.pi - beta)])

    return _render(trajectories, per_traj, image_size, pick, "render_approach", progress, "approach")


def render_at(trajectories: list, traj: np.ndarray, t: np.ndarray, pose: np.ndarray, image_size: int,
              progress: str | None = None) -> OffRouteViews:  # fmt: skip
    """Views from given poses: view v is trajectory traj[v]'s scene seen from pose[v] (world x, y metres,
    yaw) with its camera, remembered beside frame t[v] (e.g. the states a closed loop visited, with
    their episode's goal frame: bench/goal_oracle.py --record-states)."""
    traj, t = np.asarray(traj, np.int64).reshape(-1), np.asarray(t, np.int64).reshape(-1)
    pose = np.asarray(pose, np.float64).reshape(-1, 3)
    if not len(traj) == len(t) == len(pose) or not len(traj) or image_size < 1:
        raise ValueError(f"render_at: need V >= 1 trajectories, frames and poses of one length and image_size >= 1, got "
                         f"{len(traj)}, {len(t)}, {len(pose)}, {image_size}")  # fmt: skip
    if not np.isfinite(pose).all() or traj.min() < 0 or traj.max() >= len(trajectories):
        raise ValueError(f"render_at: poses must be finite and trajectory indices within 0..{len(trajectories) - 1}")
    frames = np.zeros((len(traj), image_size, image_size, 3), np.uint8)
    t0 = time.perf_counter()
    for j in np.unique(traj):
        tr = trajectories[j]
        cam = _camera(tr)
        if cam is None:
            raise ValueError(f"render_at: trajectory {getattr(tr, 'directory', j)} names no scene / camera in its meta.json")
        if t[traj == j].max() >= len(tr):
            raise ValueError(f"render_at: frame {int(t[traj == j].max())} beyond trajectory {getattr(tr, 'directory', j)} ({len(tr)} frames)")
        rows = np.flatnonzero(traj == j)
        frames[rows] = _shoot(cam, pose[rows], image_size)
    if progress:
        print(f"{progress}: {len(traj)} views rendered at given poses in {time.perf_counter() - t0:.0f} s", flush=True)
    return OffRouteViews(frames, pose.copy(), traj, t)


def _wrap(a: float) -> float:
    return float(wrap_angle(a))


def _camera(tr):
    """(scene, renderer, intrinsics, camera height) of a trajectory whose meta.json names its scene and
    camera; None for the others (upstream data)."""
    from navwm.eval.rollout import scene_and_renderer
    from navwm.render import CameraIntrinsics

    meta = tr.meta or {}
    if "scene" not in meta or "camera" not in meta:
        return None
    scene, renderer = scene_and_renderer(str(meta["scene"]["family"]), int(meta["scene"]["seed"]))
    return scene, renderer, CameraIntrinsics.from_dict(meta["camera"]), float(meta.get("camera_height", scene.camera_height))


def _shoot(cam, pose: np.ndarray, image_size: int) -> np.ndarray:
    """(P, S, S, 3) uint8 frames of `cam` (`_camera`) from poses (P, 3), resized with INTER_AREA like the recorded frames."""
    import cv2

    _, renderer, intr, cam_h = cam
    rgb = renderer.render(pose, intr, cam_h).rgb  # (P, H, W, 3)
    if rgb.shape[1:3] != (image_size, image_size):
        rgb = np.stack([cv2.resize(im, (image_size, image_size), interpolation=cv2.INTER_AREA) for im in rgb])
    return rgb


def _render(trajectories: list, per_traj: int, image_size: int, pick, who: str, progress: str | None, kind: str) -> OffRouteViews:
    """Draw up to `per_traj` poses per trajectory with pick(trajectory, is_free) -> (t, pose) or None
    (4 draws a view at most) and render them, scene by scene."""
    frames, poses, trajs, ts = [], [], [], []
    t0 = time.perf_counter()
    # Scene by scene, so the renderer cache (scene_and_renderer) builds each scene once.
    order = sorted(range(len(trajectories)), key=lambda j: json.dumps((trajectories[j].meta or {}).get("scene", {}), sort_keys=True))
    for j in order:
        tr = trajectories[j]
        cam = _camera(tr)
        if cam is None:
            continue
        scene = cam[0]
        picked = []
        for _ in range(per_traj * 4):
            if len(picked) == per_traj:
                break
            got = pick(tr, lambda xy: bool(np.all(scene.occupancy.is_free(xy))))  # a point, or every point of a segment
            if got is not None:
                picked.append(got)
        if not picked:
            continue
        pose = np.stack([p for _, p in picked])
        frames.append(_shoot(cam, pose, image_size)), poses.append(pose)
        trajs += [j] * len(picked)
        ts += [t for t, _ in picked]
    if not frames:
        raise ValueError(f"{who}: no trajectory names a scene and camera in its meta.json to render views from")
    if progress:
        print(f"{progress}: {len(ts)} {kind} views rendered in {time.perf_counter() - t0:.0f} s", flush=True)
    return OffRouteViews(np.concatenate(frames), np.concatenate(poses), np.asarray(trajs, np.int64), np.asarray(ts, np.int64))
