"""The fixed image-goal episode list of the rollouts (paper section 4.3, Table 2; DESIGN.md section 5).

An episode is cut from a test trajectory: start frame s (with `context` recorded frames before it)
and goal frame g = s + L, L in [min_len, max_len] steps (20-60; the paper's segments average 43).
Success = ending within 0.5 m of the goal position. Episodes of seen families (their held-out test
scenes) and of the unseen family are kept apart by `group`.

The list is generated deterministically from a GNM root and committed (navwm/eval/episodes.json),
so rollout numbers stay comparable across commits. After the data change, re-cut it (issue 14: at
least 40 episodes per group, so an SR's 95 % interval is about +-0.15 wide or less):

    navwm-episodes --data data/benchmark --out runs/episodes.json [--min-per-group 40]   # = python -m navwm.eval.episodes

`recut_episodes` takes the fewest episodes per trajectory (`per_trajectory`, 1, 2, ...) that give
every group at least `min_per_group`; an existing list is only replaced with `--overwrite`.

Each episode records its start and goal poses; `check_episode` refuses an episode whose data no
longer match (a regenerated benchmark), naming the trajectory.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from navwm.data.gnm import GNMFormatError, GNMRoot, Trajectory, atomic_write_text

EPISODES_VERSION = 1
GROUPS = ("seen", "unseen")
DEFAULT_EPISODES = Path(__file__).with_name("episodes.json")
POSE_TOL = 1e-6
MIN_PER_GROUP = 40  # issue 14: episodes per group of a closed-loop evaluation
MAX_PER_TRAJECTORY = 8  # recut_episodes gives up beyond this many episodes per trajectory


class EpisodeError(ValueError):
    """An episode file is malformed or an episode does not match the data it was cut from."""


@dataclass(frozen=True)
class EpisodeSpec:
    """How episodes are cut (validated)."""

    min_len: int = 20
    max_len: int = 60
    context: int = 4  # recorded frames needed before the start (the largest model context served)
    per_trajectory: int = 1
    seed: int = 0
    # Recovery recordings (issue 14: starts off the route, facing a wall or a corner) are training
    # data; an episode starts on a recorded expert route, as ViNT / NoMaD deployments do, so they are
    # left out unless asked for (a harder protocol that starts every such episode in contact).
    recovery: bool = False

    def __post_init__(self):
        if not 1 <= self.min_len <= self.max_len:
            raise ValueError(f"EpisodeSpec needs 1 <= min_len <= max_len, got {self.min_len}, {self.max_len}")
        if self.context < 0 or self.per_trajectory < 1:
            raise ValueError(f"EpisodeSpec needs context >= 0 and per_trajectory >= 1, got {self.context}, {self.per_trajectory}")


@dataclass(frozen=True)
class Episode:
    id: str
    group: str  # "seen" | "unseen"
    dataset: str
    traj: str
    start: int  # frame index of the first observation
    goal: int  # frame index of the goal image / position
    spacing: float  # metric_waypoint_spacing of the dataset, metres
    start_pose: tuple[float, float, float]  # world (x, y, yaw)
    goal_pose: tuple[float, float, float]
    family: str | None = None  # benchmark scene family and seed (None for upstream GNM data)
    scene_seed: int | None = None

    @property
    def length(self) -> int:
        return self.goal - self.start

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "episodes") -> "Episode":
        try:
            ep = cls(**{**d, "start_pose": tuple(map(float, d["start_pose"])), "goal_pose": tuple(map(float, d["goal_pose"]))})
        except (TypeError, KeyError, ValueError) as e:
            raise EpisodeError(f"{source}: malformed episode {d.get('id', '?') if isinstance(d, dict) else d!r}: {e}") from e
        if ep.group not in GROUPS or ep.goal <= ep.start or ep.start < 0 or ep.spacing <= 0:
            raise EpisodeError(f"{source}: episode {ep.id} has group {ep.group!r}, start {ep.start}, goal {ep.goal}, spacing {ep.spacing}")
        return ep


def family_group(dataset: str, traj: Trajectory, unseen: tuple[str, ...] = ()) -> tuple[str, str | None, int | None]:
    """(group, family, scene seed) of a trajectory: from its meta.json scene when it has one (the
    family's role in navwm.scenes.FAMILIES), else "unseen" only for datasets listed in `unseen`."""
    scene = (traj.meta or {}).get("scene")
    if scene:
        from navwm.scenes import FAMILIES

        fam = str(scene["family"])
        role = getattr(FAMILIES.get(fam), "role", "seen")
        return ("unseen" if role == "unseen" or dataset in unseen else "seen"), fam, int(scene["seed"])
    return ("unseen" if dataset in unseen else "seen"), None, None


def is_recovery(traj: Trajectory) -> bool:
    """Whether a trajectory is a recovery recording of navwm-generate (its meta.json route says so)."""
    route = (traj.meta or {}).get("route")
    return isinstance(route, dict) and bool(route.get("recovery"))


def cut_episodes(traj: Trajectory, spacing: float, group: str, spec: EpisodeSpec, family=None, scene_seed=None) -> list[Episode]:
    """Deterministic episodes of one trajectory (none when it is too short)."""
    t = len(traj)
    first, last_start = spec.context, t - 1 - spec.min_len
    if last_start < first:
        return []
    rng = np.random.default_rng([spec.seed, zlib.crc32(f"{traj.dataset}/{traj.name}".encode())])
    out, cut = [], set()
    for r in range(spec.per_trajectory):
        s = int(rng.integers(first, last_start + 1))
        length = int(rng.integers(spec.min_len, min(spec.max_len, t - 1 - s) + 1))
        g = s + length
        if (s, g) in cut:  # the same piece twice would only weigh it double
            continue
        cut.add((s, g))
        pose = lambda i: (float(traj.position[i, 0]), float(traj.position[i, 1]), float(traj.yaw[i]))  # noqa: E731
        out.append(Episode(f"{traj.dataset}/{traj.name}/{r}", group, traj.dataset, traj.name, s, g, float(spacing), pose(s), pose(g),
                           family, scene_seed))  # fmt: skip
    return out


def make_episodes(root: str | os.PathLike, spec: EpisodeSpec | None = None, split: str = "test", unseen: tuple[str, ...] = (),
                  max_per_group: int | None = None, only: dict[str, list[str]] | None = None) -> list[Episode]:  # fmt: skip
    """Episodes of every trajectory of `split` of every dataset of the GNM root, in a fixed order
    (seen then unseen; datasets sorted, trajectories in split-file order). `max_per_group` keeps an evenly spaced subset;
    `only` ({dataset: trajectory names}) keeps those trajectories alone (the validation carve's)."""
    spec = spec or EpisodeSpec()
    gnm = GNMRoot(root)
    eps: list[Episode] = []
    for ds in gnm.datasets:
        split_file = gnm.splits_dir / ds / split / "traj_names.txt"
        if not split_file.is_file():
            continue
        sp = gnm.spacing(ds)
        for name in gnm.traj_names(ds, split):
            if only is not None and name not in only.get(ds, ()):
                continue
            tr = gnm.load_trajectory(ds, name)
            if not spec.recovery and is_recovery(tr):
                continue
            group, fam, seed = family_group(ds, tr, unseen)
            eps += cut_episodes(tr, sp, group, spec, fam, seed)
    eps = [e for g in GROUPS for e in eps if e.group == g]  # seen first, as load_episodes returns them
    return thin_episodes(eps, max_per_group) if max_per_group is not None else eps


def thin_episodes(eps: list[Episode], max_per_group: int) -> list[Episode]:
    """An evenly spaced subset of at most `max_per_group` episodes of each group (order kept)."""
    kept = []
    for g in GROUPS:
        mine = [e for e in eps if e.group == g]
        if len(mine) > max_per_group:
            mine = [mine[i] for i in np.linspace(0, len(mine) - 1, max_per_group).round().astype(int)]
        kept += mine
    return kept


def recut_episodes(root: str | os.PathLike, spec: EpisodeSpec | None = None, min_per_group: int = MIN_PER_GROUP,
                   unseen: tuple[str, ...] = (), max_per_trajectory: int = MAX_PER_TRAJECTORY, split: str = "test",
                   only: dict[str, list[str]] | None = None) -> tuple[list[Episode], EpisodeSpec]:  # fmt: skip
    """Episodes of the test split of `root` with at least `min_per_group` in every group the data
    have: `spec` with the smallest `per_trajectory` (from spec's own up to `max_per_trajectory`)
    that reaches it. Returns (episodes, the spec used); EpisodeError names the counts when even
    `max_per_trajectory` falls short."""
    spec = spec or EpisodeSpec()
    counts: dict[str, int] = {}
    for p in range(spec.per_trajectory, max(spec.per_trajectory, max_per_trajectory) + 1):
        trial = replace(spec, per_trajectory=p)
        eps = make_episodes(root, trial, split=split, unseen=unseen, only=only)
        counts = {g: sum(e.group == g for e in eps) for g in GROUPS}
        if all(c >= min_per_group for c in counts.values() if c):
            if not eps:
                break
            return eps, trial
    raise EpisodeError(f"{root}: the test split gives {counts} episodes per group with up to {max_per_trajectory} per trajectory "
                       f"(min length {spec.min_len}), fewer than {min_per_group}; more test scenes or routes are needed")


def save_episodes(path: str | os.PathLike, episodes: list[Episode], spec: EpisodeSpec, source: str = "") -> Path:
    head = {"version": EPISODES_VERSION, "source": source, "spec": asdict(spec)}
    # One episode per line: small, diff-friendly, still plain JSON.
    body = ",\n".join("  " + json.dumps(e.to_dict()) for e in episodes)
    atomic_write_text(path, json.dumps(head)[:-1] + ', "episodes": [\n' + body + "\n]}\n")
    return Path(path)


def load_episodes(path: str | os.PathLike = DEFAULT_EPISODES, groups: tuple[str, ...] = GROUPS, limit: int | None = None) -> list[Episode]:
    """Episodes of a file (of `groups`; when `limit` is given, an evenly spaced `limit` of each group,
    so a small evaluation still covers every dataset of the group, not just the first)."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EpisodeError(f"{path}: cannot read episode list ({e})") from e
    if not isinstance(obj, dict) or obj.get("version") != EPISODES_VERSION or not isinstance(obj.get("episodes"), list):
        raise EpisodeError(f"{path}: not an episode list of version {EPISODES_VERSION}")
    eps = [Episode.from_dict(d, str(path)) for d in obj["episodes"]]
    out = []
    for g in groups:
        mine = [e for e in eps if e.group == g]
        if limit is not None and len(mine) > limit:
            mine = [mine[i] for i in np.unique(np.linspace(0, len(mine) - 1, max(limit, 0)).round().astype(int))] if limit > 0 else []
        out += mine
    return out


GOAL_VISIBILITY = ("in_view", "beside", "hidden")


def goal_visibility(start_pose, goal_pose, occupancy, hfov_deg: float, step: float = 0.05) -> str:
    """Where an episode's goal stands as seen from its start (what limits a single-goal policy):

    in_view  inside the camera's horizontal field of view, and the straight segment start -> goal
             stays in free space;
    beside   the segment is free but the goal lies outside the field of view (a turn shows it);
    hidden   the segment crosses an obstacle: no turn on the spot shows the goal, it has to be
             found round something.

    Free space is the scene's occupancy grid, which is inflated by the robot's radius: "free" means
    the robot could drive the straight line, a little stricter than a line of sight (a gap narrower
    than the robot counts as blocked). Poses are world (x, y, yaw) in metres / radians.
    """
    s = np.asarray(start_pose, dtype=np.float64).reshape(-1)
    g = np.asarray(goal_pose, dtype=np.float64).reshape(-1)
    if s.size < 3 or g.size < 2 or not (np.all(np.isfinite(s[:3])) and np.all(np.isfinite(g[:2]))):
        raise ValueError(f"goal_visibility: start pose {s.tolist()} / goal {g.tolist()} must be finite (x, y, yaw) / (x, y)")
    if not (0.0 < float(hfov_deg) < 360.0) or not (step > 0.0):
        raise ValueError(f"goal_visibility: hfov_deg={hfov_deg!r} must lie in (0, 360) and step={step!r} be positive")
    d = g[:2] - s[:2]
    dist = float(np.hypot(*d))
    pts = s[None, :2] + np.linspace(0.0, 1.0, max(2, int(np.ceil(dist / step)) + 1))[:, None] * d
    if not bool(np.all(occupancy.is_free(pts))):
        return "hidden"
    bearing = (np.arctan2(d[1], d[0]) - s[2] + np.pi) % (2 * np.pi) - np.pi
    return "in_view" if abs(np.degrees(bearing)) <= hfov_deg / 2.0 else "beside"


def check_episode(ep: Episode, traj: Trajectory) -> None:
    """Raise EpisodeError unless the trajectory still has the episode's frames and poses."""
    if ep.goal >= len(traj):
        raise EpisodeError(f"episode {ep.id}: goal frame {ep.goal} is past the end of {traj.directory} ({len(traj)} frames)")
    for i, pose in ((ep.start, ep.start_pose), (ep.goal, ep.goal_pose)):
        got = np.array([traj.position[i, 0], traj.position[i, 1], traj.yaw[i]])
        if np.abs(got - np.asarray(pose)).max() > POSE_TOL:
            raise EpisodeError(f"episode {ep.id}: pose of frame {i} in {traj.directory} is {got.tolist()}, the episode list says "
                               f"{list(pose)}; the data changed since the list was made (regenerate it)")  # fmt: skip


def describe_goals(episodes: list[Episode], gnm: GNMRoot | str | os.PathLike) -> list[dict]:
    """Per episode: id, group, family and where its goal stands from the start (`goal_visibility`),
    from the episode's scene (rebuilt from the trajectory's meta) and camera. EpisodeError names an
    episode whose trajectory records no scene or camera."""
    from navwm.camera import CameraIntrinsics
    from navwm.scenes import build_scene

    gnm = gnm if isinstance(gnm, GNMRoot) else GNMRoot(gnm)
    scenes: dict[tuple[str, int], object] = {}
    out = []
    for ep in episodes:
        tr = gnm.load_trajectory(ep.dataset, ep.traj)
        check_episode(ep, tr)
        meta = tr.meta or {}
        if "scene" not in meta or "camera" not in meta:
            raise EpisodeError(f"episode {ep.id}: {tr.directory}/meta.json has no scene / camera, so where its goal stands is unknown")
        key = (str(meta["scene"]["family"]), int(meta["scene"]["seed"]))
        if key not in scenes:
            scenes[key] = build_scene(*key)
        hfov = CameraIntrinsics.from_dict(meta["camera"]).hfov_deg
        row = {"id": ep.id, "group": ep.group, "family": key[0], "goal": goal_visibility(ep.start_pose, ep.goal_pose, scenes[key].occupancy, hfov)}
        out.append(row | route_detour(ep.start_pose, ep.goal_pose, scenes[key].occupancy))
    return out


def route_detour(start_pose, goal_pose, occupancy, lead_m: float = 1.5) -> dict:
    """How far round an obstacle the way to the goal goes: the privileged planner's shortest path
    (A* on the occupancy grid, navwm.robot.planner) from start to goal, as

    detour        its length / the straight distance (1.0: straight there);
    lead_off_deg  the angle between the straight bearing to the goal and the path's direction to its
                  point `lead_m` metres along: how far off the goal's bearing the robot must first
                  drive;
    straight_m    the straight distance.

    None values where the planner finds no path."""
    from navwm.robot.planner import Planner, PlannerConfig

    s = np.asarray(start_pose, np.float64).reshape(-1)[:2]
    g = np.asarray(goal_pose, np.float64).reshape(-1)[:2]
    straight = float(np.hypot(*(g - s)))
    path = Planner(occupancy, PlannerConfig()).plan_via_free(s, g, occupancy)
    if path is None or len(path) < 2 or straight < 1e-9:
        return {"detour": None, "lead_off_deg": None, "straight_m": straight}
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    q = path[min(int(np.searchsorted(cum, min(lead_m, cum[-1]))), len(path) - 1)]
    a_path, a_goal = np.arctan2(*(q - s)[::-1]), np.arctan2(*(g - s)[::-1])
    off = abs((a_path - a_goal + np.pi) % (2 * np.pi) - np.pi)
    return {"detour": float(cum[-1] / straight), "lead_off_deg": float(np.degrees(off)), "straight_m": straight}


def _print_described(rows: list[dict]) -> None:
    for g in GROUPS:
        mine = [r for r in rows if r["group"] == g]
        if not mine:
            continue
        for fam in sorted({r["family"] for r in mine}) + [None]:
            part = [r for r in mine if fam is None or r["family"] == fam]
            n = {v: sum(r["goal"] == v for r in part) for v in GOAL_VISIBILITY}
            name = f"{g} (all)" if fam is None else f"{g} {fam}"
            print(f"{name:20s} {len(part):4d} episodes: goal in view {n['in_view']}, beside {n['beside']}, hidden {n['hidden']}")
        for v in GOAL_VISIBILITY:  # how far round something the way goes, per class (route_detour)
            part = [r for r in mine if r["goal"] == v and r.get("detour") is not None]
            if part:
                det, off = np.array([r["detour"] for r in part]), np.array([r["lead_off_deg"] for r in part])
                print(f"{'':20s} {v:8s} {len(part):3d}: path / straight distance median {np.median(det):.2f} (max {det.max():.2f}); "
                      f"the first 1.5 m off the goal's bearing median {np.median(off):.0f} deg, > 30 deg on {int((off > 30).sum())}, "
                      f"straight distance median {np.median([r['straight_m'] for r in part]):.1f} m")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m navwm.eval.episodes", description="Cut the fixed rollout episode list from a GNM root.")
    p.add_argument("--data", default="data/benchmark", help="GNM root")
    p.add_argument("--out", default=str(DEFAULT_EPISODES))
    p.add_argument("--min-len", type=int, default=20)
    p.add_argument("--max-len", type=int, default=60)
    p.add_argument("--context", type=int, default=4)
    p.add_argument("--per-trajectory", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--unseen", default="", help="comma-separated datasets without scene meta to count as unseen")
    p.add_argument("--recovery", action="store_true", help="also cut episodes from recovery recordings (they start in contact)")
    p.add_argument("--validation", action="store_true",
                   help="cut from the validation carve of the TRAINING scenes (navwm.data.validation; for choosing planner settings), not from test")
    p.add_argument("--carve-train", action="store_true",
                   help="cut from the TRAINING scenes outside the validation carve (for collecting training states, e.g. the critic's "
                        "closed-loop states: bench/goal_oracle.py --record-states), not from test")
    p.add_argument("--val-scenes", type=int, default=2, help="with --validation / --carve-train: held-out training scenes per dataset")
    p.add_argument("--max-per-group", type=int, default=None)
    p.add_argument("--min-per-group", type=int, default=MIN_PER_GROUP,
                   help="raise --per-trajectory until every group has this many episodes (0: take --per-trajectory as given)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing episode list (e.g. the committed one, after the data changed)")
    p.add_argument("--describe", metavar="EPISODES", default=None,
                   help="write nothing: print where the goals of an episode list stand from their starts (in view / beside / "
                        "hidden behind an obstacle), per group and family; --max-per-group takes the evaluation's evenly spaced subset")
    a = p.parse_args(argv)
    if a.validation and a.carve_train:
        p.error("--validation and --carve-train are two halves of one carve: give one")
    if a.describe is not None:
        try:
            _print_described(describe_goals(load_episodes(a.describe, limit=a.max_per_group), a.data))
        except (EpisodeError, GNMFormatError) as e:
            print(f"python -m navwm.eval.episodes: error: {e}", file=sys.stderr)
            return 2
        return 0
    out = Path(a.out)
    if out.exists() and not a.overwrite:
        print(f"python -m navwm.eval.episodes: error: {out} exists; rollout numbers are tied to it (write a new file, or --overwrite "
              "once the data it was cut from changed)", file=sys.stderr)  # fmt: skip
        return 2
    spec = EpisodeSpec(a.min_len, a.max_len, a.context, a.per_trajectory, a.seed, a.recovery)
    unseen = tuple(s for s in a.unseen.split(",") if s)
    try:
        split, only = "test", None
        if a.validation or a.carve_train:
            from navwm.data.validation import carve_validation

            carve = carve_validation(a.data, a.val_scenes, a.seed)
            split, only = "train", carve.val if a.validation else carve.train
        if a.min_per_group > 0:
            eps, spec = recut_episodes(a.data, spec, a.min_per_group, unseen, split=split, only=only)
            if a.max_per_group is not None:
                eps = thin_episodes(eps, a.max_per_group)
        else:
            eps = make_episodes(a.data, spec, split=split, unseen=unseen, max_per_group=a.max_per_group, only=only)
    except (EpisodeError, GNMFormatError) as e:
        print(f"python -m navwm.eval.episodes: error: {e}", file=sys.stderr)
        return 2
    save_episodes(out, eps, spec, source=str(a.data))
    counts = {g: sum(e.group == g for e in eps) for g in GROUPS}
    mean_len = np.mean([e.length for e in eps]) if eps else float("nan")
    print(f"episodes: {len(eps)} ({counts}), {spec.per_trajectory} per trajectory, mean length {mean_len:.1f} steps -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
