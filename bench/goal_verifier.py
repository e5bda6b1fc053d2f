"""What one goal-verifier reading costs, and where (issue 14's verifier against issue 15's budget).

    python bench/goal_verifier.py [--verifier checkpoints/navwm/goal_verifier ...] [--threads 1] [--rounds 15]

A reading (`GoalVerifier.read`: the coarse grid, then the fine grid around its best) on approach views of the
validation carve (one cache of `navwm-train-goal-verifier`, default runs/gv_cli/cache_val.npz: frame, goal,
the predicted depth), split into its parts, alternating in one process: the warp of the frame to every coarse
hypothesis by `forward_warp` pose by pose (the path before the twenty-first stop) and by `forward_warp_poses`
(one source back-projected once), the CNN on the coarse inputs at bfloat16 and at float32, and the whole
reading. Each folder given is timed the same way (a wider grid costs in proportion to its hypotheses). Prints
medians (the first 3 rounds dropped); compare ratios, not milliseconds, on a shared machine.
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--verifier", nargs="+", default=["checkpoints/navwm/goal_verifier"], help="goal-verifier folders")
    p.add_argument("--cache", default="runs/gv_cli/cache_val.npz", help="a navwm-train-goal-verifier view cache")
    p.add_argument("--ckpt", default="checkpoints/navwm", help="the NavWM folder whose camera (config.json frames) the views have")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=15)
    a = p.parse_args()
    import json
    import math

    import numpy as np
    import torch

    from navwm.model.goal_verifier import GoalVerifier, GoalVerifierError, verifier_inputs
    from navwm.camera import CameraIntrinsics
    from navwm.model.warp import forward_warp, forward_warp_poses
    from navwm.train.goal_verifier import _tensors

    torch.set_num_threads(a.threads)
    try:
        vers = [(path, GoalVerifier.from_pretrained(path).eval()) for path in a.verifier]
        cache = dict(np.load(a.cache))
        frame, goal, depth = _tensors(cache)
        hfov = float(json.load(open(f"{a.ckpt}/config.json"))["frames"]["hfov_deg"])
    except (GoalVerifierError, OSError, KeyError, ValueError) as e:
        raise SystemExit(f"bench/goal_verifier.py: error: {e}") from None
    if a.rounds < 4:
        raise SystemExit(f"bench/goal_verifier.py: error: --rounds must be at least 4 (the first 3 are dropped), got {a.rounds}")
    size = frame.shape[-1]
    fx = size / (2.0 * math.tan(math.radians(hfov) / 2.0))  # as NavWM's own intrinsics
    intr = CameraIntrinsics(width=size, height=size, fx=fx, fy=fx, cx=size / 2, cy=size / 2)
    for path, ver in vers:
        if ver.config.image_size != size:
            raise SystemExit(f"bench/goal_verifier.py: error: {path} reads {ver.config.image_size}-pixel frames, {a.cache} holds {size}")
    times: dict[str, list[float]] = {}

    def timed(name: str, fn) -> None:
        t0 = time.perf_counter()
        fn()
        times.setdefault(name, []).append(1000.0 * (time.perf_counter() - t0))

    with torch.no_grad():
        for r in range(a.rounds):
            i = (17 * r) % len(frame)
            f, g, d = frame[i : i + 1], goal[i : i + 1], depth[i : i + 1]
            for path, ver in vers:
                grid = ver.coarse_grid()
                n = len(grid)
                timed(f"{path}: warp, forward_warp pose by pose", lambda: forward_warp(f.expand(n, -1, -1, -1), d.expand(n, -1, -1).contiguous(), grid, intr, supersample=1))
                timed(f"{path}: warp, forward_warp_poses", lambda: forward_warp_poses(f, d, grid, intr))
                x = verifier_inputs(f.expand(n, -1, -1, -1), g.expand(n, -1, -1, -1), d.expand(n, -1, -1), grid, intr)
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    timed(f"{path}: CNN bfloat16", lambda: ver(x))
                timed(f"{path}: CNN float32", lambda: ver(x))
                timed(f"{path}: whole reading ({n} + {len(ver.fine_grid(grid[0]))} hypotheses)", lambda: ver.read(f, g, d, intr))
    print(f"bench/goal_verifier.py: {a.rounds} rounds, {a.threads} thread(s), median ms (first 3 dropped)")
    for name, ts in times.items():
        print(f"  {statistics.median(ts[3:]):8.1f}  {name}")


if __name__ == "__main__":
    main()
