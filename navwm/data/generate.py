"""`navwm-generate`: render the procedural benchmark into GNM-format datasets (DESIGN.md section 2).

For every family of the spec and every scene seed (train scenes, then held-out test scenes):
build the scene, drive `routes_per_scene` recordings with `navwm.robot.drive_route`, then
`spec.recovery_routes(P)` recovery recordings (P: the nominal trajectories the scene got, so that
`recovery_share` of its trajectories are recovery drives) with
`navwm.robot.recovery.drive_recovery` (starts off the route, facing a wall or a corner or with a
large heading error, the expert re-planning from there; issue 14), render RGB / depth /
semantics along each filtered piece and write it with `navwm.data.gnm`. Then write the splits (a
trajectory's split is its scene's split) and a data_config.yaml whose `metric_waypoint_spacing`
is the measured mean step length of the dataset.

Determinism: route r of scene s of family f draws from
`np.random.default_rng([global_seed, crc32(f), s, r])`, recovery recording k from
`np.random.default_rng([global_seed, crc32(f), s, k, 1])`, independent of worker count and
order, so two runs of one spec give byte-identical files (and the nominal routes do not depend
on the recovery share). Resume: a trajectory folder exists only once complete (atomic rename),
and a per-scene manifest `_manifests/<dataset>/scene_<seed>.json` records a finished scene (and
its recovery share), so an interrupted run continues where it stopped.

Expert labels (issue 14): every trajectory folder also holds `expert.npz`, the privileged expert's
next `EXPERT_HORIZON` poses from each recorded pose along the drive's own planned path
(`navwm.robot.expert.relabel_poses`; "poses" (T, H, 3) float32 world x, y, yaw, "path" (P, 2) the
plan, "step_m"), which `TrajectoryConfig.targets = "expert"` trains the proposal heads on. A scene
whose manifest predates them (no `expert_labels` entry) is driven again without rendering: each
existing trajectory's stored poses must equal the drive's (determinism, else a clear error naming
it), and its missing `expert.npz` is written (atomically).

Trajectory names: `<family>_s<seed>_r<route>_p<piece>` (piece = index after the GNM filter split);
recovery recordings are one piece each, `<family>_s<seed>_rec<k>_p0`; their meta.json `route`
has a `recovery` entry (kind, goal, clearance ahead at the start, recovery-phase steps).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navwm.data.gnm import EXPERT_FILE, atomic_write_text, write_data_config, write_splits, write_trajectory
from navwm.data.spec import BenchmarkSpec, SpecError, load_spec

GENERATOR_VERSION = "navwm-benchmark-1"
MANIFEST_DIR = "_manifests"
RENDER_BATCH = 64
MIN_DRIVE_FRAMES = 12  # a drive whose kept pieces have fewer frames in total is re-driven
MAX_DRIVE_ATTEMPTS = 8
EXPERT_HORIZON = 4  # expert poses stored per frame: the horizon of every preset (a longer one needs a new EXPERT_LABELS_VERSION)
EXPERT_LABELS_VERSION = 1


def route_rng(global_seed: int, family: str, scene_seed: int, route: int) -> np.random.Generator:
    """The generator of one route; crc32 gives a family key that is stable across processes."""
    return np.random.default_rng([int(global_seed), zlib.crc32(family.encode()), int(scene_seed), int(route)])


def recovery_rng(global_seed: int, family: str, scene_seed: int, k: int) -> np.random.Generator:
    """The generator of recovery recording k; a stream apart from the nominal routes'."""
    return np.random.default_rng([int(global_seed), zlib.crc32(family.encode()), int(scene_seed), int(k), 1])


def traj_name(family: str, scene_seed: int, route: int, piece: int) -> str:
    return f"{family}_s{scene_seed:04d}_r{route:03d}_p{piece}"


def recovery_name(family: str, scene_seed: int, k: int) -> str:
    return f"{family}_s{scene_seed:04d}_rec{k:03d}_p0"


@dataclass(frozen=True)
class SceneJob:
    spec: BenchmarkSpec
    family: str
    seed: int
    split: str
    out: str
    force: bool


@dataclass(frozen=True)
class SceneResult:
    family: str
    seed: int
    split: str
    names: tuple[str, ...]
    frames: int
    step_sum: float  # total length of all steps of the scene's trajectories, metres
    steps: int  # number of steps (frames - trajectories)
    rendered: int  # frames rendered by this run (0 when resumed from disk)


def _manifest_path(out: Path, dataset: str, seed: int) -> Path:
    return out / MANIFEST_DIR / dataset / f"scene_{seed:04d}.json"


def _read_manifest(path: Path, out: Path, dataset: str, recovery_share: float = 0.0) -> dict | None:
    """A finished scene's manifest, or None when absent / unreadable / its folders are missing /
    it was made with another recovery share."""
    try:
        m = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if m.get("recovery_share", 0.0) != recovery_share:
        return None
    if m.get("expert_labels") != EXPERT_LABELS_VERSION:
        return None  # drive the scene again to add the expert labels (nothing is rendered again)
    if not all((out / dataset / n / "traj_data.pkl").is_file() and (out / dataset / n / EXPERT_FILE).is_file() for n in m.get("names", [])):
        return None
    return m


def expert_labels(scene, piece, cfg, horizon: int = EXPERT_HORIZON) -> dict[str, np.ndarray]:
    """The content of a trajectory's expert.npz (module docstring) for one recorded piece."""
    from navwm.robot.expert import relabel_poses

    poses = np.concatenate([piece.positions, piece.yaws[:, None]], axis=1)
    steps = np.linalg.norm(np.diff(piece.positions, axis=0), axis=1)
    step_m = float(np.mean(steps)) if len(steps) else float(np.mean(cfg.speed_range))
    out = relabel_poses(scene.occupancy, piece.path, poses, horizon, cfg, step_m=step_m)
    return {"poses": out.astype(np.float32), "path": np.asarray(piece.path, np.float64), "step_m": np.float64(step_m),
            "version": np.int64(EXPERT_LABELS_VERSION)}  # fmt: skip


def write_expert_labels(traj_dir: Path, scene, piece, cfg) -> None:
    """Write `traj_dir`/expert.npz atomically (a temporary file renamed into place)."""
    import io
    import zipfile

    arrays = expert_labels(scene, piece, cfg)
    tmp = traj_dir / f".{EXPERT_FILE}.tmp"
    # np.savez stamps each member with the time of writing; fixed stamps keep two runs byte-identical.
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.save(buf, arrays[name], allow_pickle=False)
            z.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), buf.getvalue())
    os.replace(tmp, traj_dir / EXPERT_FILE)


def _check_same_drive(traj_dir: Path, piece) -> None:
    """A trajectory on disk must be the drive the generator makes now (its expert labels follow that drive's plan)."""
    from navwm.data.gnm import read_traj_data

    td = read_traj_data(traj_dir)
    if td.position.shape != piece.positions.shape or not (np.allclose(td.position, piece.positions, atol=1e-9, rtol=0)
                                                          and np.allclose(td.yaw, piece.yaws, atol=1e-9, rtol=0)):  # fmt: skip
        raise RuntimeError(f"{traj_dir}: its poses are not the drive this generator makes for it, so no expert labels can be "
                           f"made for it; regenerate the data (navwm-generate --force) or delete the folder")  # fmt: skip


def generate_scene(job: SceneJob) -> SceneResult:
    """Drive, render and write every route of one scene (skipping what is already complete)."""
    # Imported here so `navwm-generate --help` and spec errors stay fast.
    from navwm.render import CameraIntrinsics, Renderer
    from navwm.robot.driver import drive_route
    from navwm.robot.planner import Planner
    from navwm.robot.recovery import drive_recovery
    from navwm.scenes import build_scene

    spec, fam = job.spec, job.spec.families[job.family]
    out = Path(job.out)
    dataset = fam.dataset
    mpath = _manifest_path(out, dataset, job.seed)
    if not job.force:
        m = _read_manifest(mpath, out, dataset, spec.recovery_share)
        if m is not None:
            return SceneResult(job.family, job.seed, job.split, tuple(m["names"]), m["frames"], m["step_sum"],
                               m["steps"], 0)  # fmt: skip
    # Temporary folders left by a killed run of this scene (only this worker writes them).
    prefix = f".{job.family}_s{job.seed:04d}_r"
    ddir = out / dataset
    if ddir.is_dir():
        for stale in ddir.glob(prefix + "*.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)

    scene = build_scene(job.family, job.seed)
    cfg = spec.driver_config()
    planner = Planner(scene.occupancy, cfg.planner)
    renderer = Renderer(scene)
    intr = CameraIntrinsics.from_fov(spec.image.width, spec.image.height, spec.image.hfov_deg)
    names: list[str] = []
    frames = steps = rendered = 0
    step_sum = 0.0

    def record(name: str, piece, route_meta: dict) -> None:
        nonlocal frames, steps, rendered, step_sum
        names.append(name)
        frames += len(piece)
        steps += len(piece) - 1
        step_sum += float(np.linalg.norm(np.diff(piece.positions, axis=0), axis=1).sum())
        poses = np.concatenate([piece.positions, piece.yaws[:, None]], axis=1)  # (T, 3)
        if not job.force and (ddir / name / "traj_data.pkl").is_file():
            if not (ddir / name / EXPERT_FILE).is_file():
                _check_same_drive(ddir / name, piece)
                write_expert_labels(ddir / name, scene, piece, cfg)
            return
        chunks = [renderer.render(poses[i : i + RENDER_BATCH], intr) for i in range(0, len(poses), RENDER_BATCH)]
        meta = {
            "scene": {"family": job.family, "seed": job.seed},
            "camera": intr.to_dict(),
            "camera_height": float(scene.camera_height),
            "robot_radius": float(scene.robot_radius),
            "generator_version": GENERATOR_VERSION,
            "spec_version": spec.version,
            "split": job.split,
            "route": route_meta,
        }
        write_trajectory(
            out, dataset, name,
            rgb=np.concatenate([c.rgb for c in chunks]),
            position=piece.positions, yaw=piece.yaws,
            depth=np.concatenate([c.depth for c in chunks]),
            semantic=np.concatenate([c.semantic for c in chunks]),
            meta=meta,
        )  # fmt: skip
        write_expert_labels(ddir / name, scene, piece, cfg)
        rendered += len(piece)

    for r in range(fam.routes_per_scene):
        rng = route_rng(spec.global_seed, job.family, job.seed, r)
        for _ in range(MAX_DRIVE_ATTEMPTS):
            pieces = drive_route(scene, rng, cfg, planner)
            if sum(len(p) for p in pieces) >= MIN_DRIVE_FRAMES:
                break
        for k, piece in enumerate(pieces):
            record(traj_name(job.family, job.seed, r, k), piece, {"index": r, "piece": k, "detour": bool(piece.detour)})
    n_rec = spec.recovery_routes(len(names))
    missing = 0  # recovery recordings for which no attempt reached its goal as one piece
    for k in range(n_rec):
        rng = recovery_rng(spec.global_seed, job.family, job.seed, k)
        for _ in range(MAX_DRIVE_ATTEMPTS):
            rec = drive_recovery(scene, rng, cfg, planner)
            if rec is not None:
                break
        if rec is None:
            missing += 1
            continue
        info = {"kind": rec.kind, "goal": [round(float(v), 9) for v in rec.goal], "front_clearance_m": round(rec.front_clearance_m, 6),
                "recovery_steps": rec.recovery_steps}  # fmt: skip
        record(recovery_name(job.family, job.seed, k), rec, {"index": k, "piece": 0, "detour": False, "recovery": info})
    manifest = {"names": names, "frames": frames, "step_sum": round(step_sum, 9), "steps": steps, "expert_labels": EXPERT_LABELS_VERSION}
    if spec.recovery_share:
        manifest |= {"recovery_share": spec.recovery_share, "recovery_routes": n_rec, "recovery_missing": missing}
    atomic_write_text(mpath, json.dumps(manifest, sort_keys=True, indent=1) + "\n")
    return SceneResult(job.family, job.seed, job.split, tuple(names), frames, manifest["step_sum"], steps, rendered)


def _run_job(job: SceneJob) -> SceneResult:
    try:
        return generate_scene(job)
    except Exception as e:  # name the scene: a traceback from a pool worker hides it
        raise RuntimeError(f"navwm-generate: scene {job.family} seed {job.seed} failed: {type(e).__name__}: {e}") from e


def generate(spec: BenchmarkSpec, out: str | Path, workers: int = 1, force: bool = False,
             progress: bool = True) -> list[SceneResult]:  # fmt: skip
    """Generate every scene of `spec` into `out`, then its splits and data_config.yaml."""
    from tqdm import tqdm

    if workers < 1:
        raise ValueError(f"navwm-generate: --workers must be >= 1, got {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [SceneJob(spec, name, seed, split, str(out), force)
            for name, fam in spec.families.items() for seed, split in fam.scenes()]  # fmt: skip
    results: list[SceneResult] = []
    bar = tqdm(total=len(jobs), unit="scene", disable=not progress, desc="navwm-generate")
    if workers == 1:
        it = map(_run_job, jobs)
        pool = None
    else:
        # spawn: workers must not inherit a parent's embree / BLAS state through fork.
        pool = mp.get_context("spawn").Pool(workers)
        it = pool.imap(_run_job, jobs)  # ordered, so the splits below do not depend on timing
    try:
        frames = 0
        for res in it:
            results.append(res)
            frames += res.frames
            bar.update(1)
            bar.set_postfix(frames=frames)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()

    config = {}
    for name, fam in spec.families.items():
        mine = [r for r in results if r.family == name]
        train = [n for r in mine if r.split == "train" for n in r.names]
        test = [n for r in mine if r.split == "test" for n in r.names]
        write_splits(out, fam.dataset, train, test)
        steps = sum(r.steps for r in mine)
        if steps == 0:
            raise RuntimeError(f"navwm-generate: family {name} produced no trajectory steps")
        config[fam.dataset] = {"metric_waypoint_spacing": round(sum(r.step_sum for r in mine) / steps, 6)}
    write_data_config(out, config)
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="navwm-generate", description=__doc__.splitlines()[0])
    p.add_argument("--spec", default="scenes/benchmark.json", help="benchmark spec JSON")
    p.add_argument("--out", default="data/benchmark", help="output GNM root")
    p.add_argument("--families", default=None, help="comma-separated subset of the spec's families")
    p.add_argument("--workers", type=int, default=1, help="parallel scene workers")
    p.add_argument("--force", action="store_true", help="re-render trajectories that already exist")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    args = p.parse_args(argv)
    out = Path(args.out)
    problem = (f"--workers must be >= 1, got {args.workers}" if args.workers < 1
               else f"--out {out} exists and is not a folder" if out.exists() and not out.is_dir() else None)  # fmt: skip
    if problem:
        print(f"navwm-generate: error: {problem}", file=sys.stderr)
        return 2
    try:
        spec = load_spec(args.spec)
        if args.families:
            spec = spec.select([s.strip() for s in args.families.split(",") if s.strip()])
    except SpecError as e:
        print(f"navwm-generate: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    results = generate(spec, args.out, workers=args.workers, force=args.force, progress=not args.no_progress)
    dt = time.perf_counter() - t0
    frames = sum(r.frames for r in results)
    rendered = sum(r.rendered for r in results)
    trajs = sum(len(r.names) for r in results)
    print(f"navwm-generate: {len(results)} scenes, {trajs} trajectories, {frames} frames "
          f"({rendered} rendered now) in {dt:.1f} s -> {args.out}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
