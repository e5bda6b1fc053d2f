"""Shared helpers of the bench scripts."""

import argparse
import statistics
import time


def median_time(fn, repeats: int, warmup: int = 1) -> float:
    """Median wall time (s) of `fn()` over `repeats` runs, after `warmup` untimed runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def held_out(data: str) -> set[tuple[str, str]]:
    """(dataset, trajectory name) of the validation carve of the TRAINING scenes (the probes' "val")."""
    from navwm.data.validation import carve_validation

    return {(d, t) for d, names in carve_validation(data, 2, 0).val.items() for t in names}


def policy_samples(data: str, split: str, goal_offset: tuple[int, int], count: int, context: int = 4, horizon: int = 4, image_size: int = 64):
    """(dataset, indices) of `count` evenly spaced nominal samples (recovery recordings left out) for
    probing a policy: split "val" takes them from the validation carve of the TRAINING scenes
    (navwm.data.validation), "test" from the seen families' test split; goals `goal_offset` ahead."""
    import numpy as np

    from navwm.data.dataset import NavSampleDataset
    from navwm.data.validation import carve_validation
    from navwm.eval.offline import group_datasets

    kw = dict(context=context, horizon=horizon, goal_offset=goal_offset, goal_mask_prob=0.0, image_size=image_size, seed=0)
    if split == "val":
        carve = carve_validation(data, 2, 0)
        ds = NavSampleDataset(data, "train", datasets=sorted(carve.val), **kw)
        held = held_out(data)
        pool = [i for i in range(len(ds)) if ds.entry(i)[:2] in held and "_rec" not in ds.entry(i)[1]]
    elif split == "test":
        ds = NavSampleDataset(data, "test", datasets=group_datasets(data, "seen"), **kw)
        pool = [i for i in range(len(ds)) if "_rec" not in ds.entry(i)[1]]
    else:
        raise ValueError(f"policy_samples: split must be 'val' or 'test', got {split!r}")
    if not pool:
        raise ValueError(f"{data}: no {split} sample with {context} context and {horizon} future frames")
    return ds, [pool[j] for j in np.unique(np.linspace(0, len(pool) - 1, min(count, len(pool))).round().astype(int))]


def expert_future(ds, index: int, horizon: int):
    """The expert's next `horizon` waypoints (N, 3) from sample `index`'s frame (the data's expert.npz;
    spacing units, its robot frame), or None for a trajectory without expert labels."""
    from navwm.data.gnm import read_expert_poses
    from navwm.geometry import expert_waypoints

    k, t = ds.location(index)
    tr = ds.trajectories[k]
    ex = read_expert_poses(tr.directory, len(tr))
    return None if ex is None else expert_waypoints(ex, tr.position, tr.yaw, t, horizon, ds.spacings[ds.dataset_of(k)])


def named_folders(specs: list[str], prog: str, flag: str = "--ckpt") -> list[tuple[str, str]]:
    """(name, folder) of NAME=FOLDER arguments; one clear error naming the bad one."""
    out = []
    for spec in specs:
        name, sep, folder = spec.partition("=")
        if not sep or not name or not folder:
            raise SystemExit(f"{prog}: {flag} takes NAME=FOLDER, got {spec!r}")
        out.append((name, folder))
    return out


def policy_probe_parser(doc: str) -> argparse.ArgumentParser:
    """The arguments of the policy probes (bench/goal_use.py, bench/proposal_spread.py)."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--ckpt", nargs="+", required=True, help="NAME=FOLDER checkpoints")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--split", default="val", choices=("val", "test"))
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--threads", type=int, default=1)
    return p
