"""Renderer throughput: frames/s for 64x64 RGB + depth + semantics, per scene family.

Usage: `python bench/render.py [--repeats 7] [--size 64] [--families office,forest] [--threads N]`

For each family (seed 0) it renders batches of 1 and 32 poses drawn from free cells and
prints the median over repeats of wall-clock frames/s (what a caller sees) and of
process-CPU frames/s (less sensitive to other jobs sharing the machine's cores; this process's
only, so with forked helpers it reads about the wall rate), then batch 32 on one core and the
speed-up of all cores over it (issue 15).
Target (DESIGN.md section 2 / task brief): >= 1000 frames/s at batch 32 on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from navwm.render import CameraIntrinsics, Renderer  # noqa: E402
from navwm.scenes import FAMILIES, build_scene  # noqa: E402


def free_poses(scene, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) poses on free occupancy cells with random yaw."""
    free = np.argwhere(~scene.occupancy.occupied)
    xy = scene.occupancy.cell_to_world(free[rng.integers(len(free), size=n)])
    return np.concatenate([xy, rng.uniform(-np.pi, np.pi, (n, 1))], axis=1)


def measure(renderer: Renderer, poses: np.ndarray, k: CameraIntrinsics, repeats: int) -> tuple[float, float]:
    """Median wall-clock and process-CPU frames/s of `renderer.render(poses, k)` over repeats."""
    renderer.render(poses, k)  # warm-up (caches, page faults)
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        renderer.render(poses, k)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    b = len(poses)
    return b / float(np.median(wall)), b / float(np.median(cpu))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--hfov", type=float, default=90.0)
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--threads", type=int, default=None,
                    help="cores to render a batch on (default: the renderer's own, all cores); also measures 1 for the ratio")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        raise SystemExit(f"--repeats={args.repeats} must be >= 1")
    k = CameraIntrinsics.from_fov(args.size, args.size, args.hfov)
    fams = [f for f in args.families.split(",") if f]
    print(f"{args.size}x{args.size} RGB+depth+semantics, hfov {args.hfov:g} deg, median of {args.repeats} repeats")
    print(f"{'family':10s} {'faces':>6s} {'b=1 wall':>9s} {'b=1 cpu':>8s} {'b=32 wall':>10s} {'b=32 cpu':>9s} {'b=32 1 core':>12s} {'ratio':>6s}  (frames/s)")
    for fam in fams:
        scene = build_scene(fam, 0)
        r = Renderer(scene, threads=args.threads)
        one = Renderer(scene, threads=1)  # the one-core path, for the ratio (cpu = wall there)
        rng = np.random.default_rng(0)
        w1, c1 = measure(r, free_poses(scene, 1, rng), k, args.repeats * 4)
        poses = free_poses(scene, 32, rng)
        w32, c32 = measure(r, poses, k, args.repeats)
        s32, _ = measure(one, poses, k, args.repeats)
        print(f"{fam:10s} {len(scene.mesh.faces):6d} {w1:9.0f} {c1:8.0f} {w32:10.0f} {c32:9.0f} {s32:12.0f} {w32 / s32:5.2f}x")


if __name__ == "__main__":
    main()
