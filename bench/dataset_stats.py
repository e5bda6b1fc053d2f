"""Statistics of a generated GNM root and a sample sheet (DESIGN.md section 2, the benchmark).

    python bench/dataset_stats.py data/benchmark [--out docs/benchmark_samples.png]

Prints per dataset (family): role, scenes, trajectories, frames, mean spacing (metres per step,
measured and as configured), mean trajectory length, per split. Writes a grid image: for each
family a few frames, each with its depth (colour-mapped, near = bright) and its semantics in
`navwm.constants.SEMANTIC_PALETTE`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from navwm.constants import SEMANTIC_PALETTE  # noqa: E402
from navwm.data.gnm import GNMRoot  # noqa: E402


def colorize_depth(depth: np.ndarray, max_depth: float = 20.0) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB; log-depth colour map (0.5 m bright .. max_depth dark),
    invalid (0) is black."""
    valid = depth > 0
    x = np.clip((np.log(np.maximum(depth, 1e-3)) - np.log(0.5)) / (np.log(max_depth) - np.log(0.5)), 0, 1)
    img = cv2.applyColorMap(((1.0 - x) * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
    img[~valid] = 0
    return img


def colorize_semantic(sem: np.ndarray) -> np.ndarray:
    palette = np.zeros((256, 3), np.uint8)
    palette[: len(SEMANTIC_PALETTE)] = np.asarray(SEMANTIC_PALETTE, np.uint8)
    return palette[sem]


def family_stats(root: GNMRoot, dataset: str) -> list[dict]:
    rows = []
    for split in ("train", "test"):
        try:
            names = root.traj_names(dataset, split)
        except Exception:
            names = []
        if not names:
            continue
        scenes, lengths, steps = set(), [], []
        for n in names:
            tr = root.load_trajectory(dataset, n)
            if tr.meta is not None:
                scenes.add(tr.meta["scene"]["seed"])
            lengths.append(len(tr))
            steps.append(np.linalg.norm(np.diff(tr.position, axis=0), axis=1))
        st = np.concatenate(steps)
        rows.append({"dataset": dataset, "split": split, "scenes": len(scenes), "trajs": len(names),
                     "frames": int(sum(lengths)), "spacing": float(st.mean()), "len": float(np.mean(lengths))})  # fmt: skip
    return rows


def sample_sheet(root: GNMRoot, datasets: list[str], per_family: int = 4, rng_seed: int = 0) -> np.ndarray:
    """Rows = families; each cell is RGB | depth | semantic of one frame (from the first split found)."""
    rng = np.random.default_rng(rng_seed)
    rows = []
    for ds in datasets:
        names = root.traj_names(ds, "train") or root.traj_names(ds, "test")
        cells = []
        for k in range(per_family):
            tr = root.load_trajectory(ds, names[int(rng.integers(len(names)))])
            i = int(rng.integers(len(tr)))
            rgb = root.read_frame(tr.frames[i])
            parts = [rgb]
            if tr.depth is not None:
                parts.append(colorize_depth(root.read_depth(tr.depth[i])))
            if tr.semantic is not None:
                parts.append(colorize_semantic(root.read_semantic(tr.semantic[i])))
            cell = np.concatenate(parts, axis=1)
            cells.append(np.pad(cell, ((2, 2), (2, 2), (0, 0)), constant_values=255))
        row = np.concatenate(cells, axis=1)
        label = np.full((14, row.shape[1], 3), 255, np.uint8)
        cv2.putText(label, ds, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([label, row], axis=0))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return np.concatenate(rows, axis=0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", help="GNM root written by navwm-generate")
    p.add_argument("--out", default="docs/benchmark_samples.png", help="sample sheet PNG")
    p.add_argument("--per-family", type=int, default=4)
    p.add_argument("--scale", type=int, default=2, help="nearest-neighbour upscaling of the sheet")
    args = p.parse_args(argv)
    root = GNMRoot(args.root)
    datasets = root.datasets
    header = f"{'dataset':<18}{'split':<7}{'scenes':>7}{'trajs':>7}{'frames':>8}{'spacing m':>11}{'cfg m':>8}{'mean len':>10}"
    print(header)
    print("-" * len(header))
    totals = {"train": 0, "test": 0}
    for ds in datasets:
        for r in family_stats(root, ds):
            totals[r["split"]] += r["frames"]
            print(f"{r['dataset']:<18}{r['split']:<7}{r['scenes']:>7}{r['trajs']:>7}{r['frames']:>8}"
                  f"{r['spacing']:>11.3f}{root.spacing(ds):>8.3f}{r['len']:>10.1f}")  # fmt: skip
    print("-" * len(header))
    print(f"total frames: train {totals['train']}, test {totals['test']}, all {sum(totals.values())}")
    sheet = sample_sheet(root, datasets, args.per_family)
    if args.scale > 1:
        sheet = cv2.resize(sheet, None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_NEAREST)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    print(f"wrote {out} ({sheet.shape[1]}x{sheet.shape[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
