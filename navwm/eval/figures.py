"""`navwm-figures`: the result pictures of the benchmark report (issue 5) for one checkpoint.

    navwm-figures --ckpt checkpoints/navwm --data data/benchmark --out docs/results [--samples 3] [--seed 0] [--threads 1]

The evaluation suite (`navwm-eval`, navwm.eval.report) already draws foresight.png (imagined vs real
frames along the recorded path), trajectories.png and k_sweep.png. This module draws the rest, for a
few test samples picked deterministically (`--samples` evenly spaced ones of the seen families' test
split and one of the unseen families'; goal always shown, as navwm.eval.offline does):

    candidates_<i>.png   left: the scene's occupancy map (inflated by the robot radius), the robot pose,
                         the recorded future path and the goal position (an arrow at the edge when it
                         lies outside the view), and the K candidate trajectories in world metres
                         coloured by intent probability, the foresight planner's choice thick; under it
                         the current frame and the goal image; right: the real future frames t+1..t+N
                         (reference row), then one row of imagined frames per candidate labelled with
                         its probability and planner score, the chosen row framed
    reasoning_<i>.png    world reasoning conditioned on the recorded future path (what the training loss
                         compares, paper 3.3): real future frame / ground-truth depth / predicted depth /
                         ground-truth semantics / predicted semantics for t+1..t+N at the reasoning
                         resolution, one depth colour scale for both depth rows
    rollout.png          one closed-loop rollout of the foresight planner on the first seen episode of
                         the episode list: recorded vs driven path with the goal circle, and a filmstrip
                         of the rendered observations along the driven path
    figures.json         what was drawn: per sample its entry (dataset/trajectory/t), probs (K,), planner
                         scores (K,) of the default scorer, chosen (the planner's pick), most_probable,
                         closest and candidate_ate (K,) (ATE to the recorded future, spacing units), the
                         reasoning errors (depth AbsRel, semantic pixel accuracy); the rollout summary
                         (navwm.eval.rollout.summarize without the pose lists); files; skipped (figure, reason)

A checkpoint without a world model gets the candidate maps without imagined frames (no planner choice:
the most probable candidate is marked instead), the reasoning figures, and no rollout; one without a
trajectory head gets no candidate figures and no rollout. Each skip is printed and listed under
"skipped" in figures.json. Every file is written to a temporary name, then renamed.

Letters: K candidates, N horizon, M context frames, r reasoning-map side.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from navwm.constants import IGNORE_CLASS, SEMANTIC_CLASSES, SEMANTIC_PALETTE
from navwm.eval import metrics
from navwm.eval.episodes import DEFAULT_EPISODES
from navwm.geometry import to_world

DPI = 90
FIGURES_VERSION = 1
FILMSTRIP_FRAMES = 6
CELL_PX = 128  # every frame / map of a mosaic is upscaled (nearest) to this side
GAP_PX = 8


class FiguresError(ValueError):
    """The data cannot give a figure what it needs (no test sample, no scene for the rollout, ...)."""


# ---------------------------------------------------------------------------------------------
# Small pure helpers


def evenly_spaced(n: int, count: int) -> list[int]:
    """`count` indices evenly spread over range(n), each at the centre of its 1/count share (so a
    single pick is the middle, not the first sample); fewer when n < count."""
    if n <= 0 or count <= 0:
        return []
    return sorted(set(int(i) for i in ((np.arange(min(count, n)) + 0.5) * n / min(count, n)).astype(int)))


def depth_abs_rel(pred, gt) -> float:
    """Mean absolute relative depth error mean_p |d̂_p - d_p| / d_p over valid pixels (gt > 0).

    pred, gt (..., h, w) metres; NaN when no pixel is valid."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    ok = gt > 0
    return float(np.mean(np.abs(pred[ok] - gt[ok]) / gt[ok])) if ok.any() else float("nan")


def pixel_accuracy(pred, gt) -> float:
    """Fraction of labelled pixels (gt != IGNORE_CLASS) whose predicted class id equals the label.

    pred, gt (..., h, w) integer class ids; NaN when no pixel is labelled."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    ok = gt != IGNORE_CLASS
    return float(np.mean(pred[ok] == gt[ok])) if ok.any() else float("nan")


def colour_semantic(ids: np.ndarray) -> np.ndarray:
    """(h, w) class ids -> (h, w, 3) uint8 RGB with SEMANTIC_PALETTE; unknown / ignored ids grey."""
    lut = np.full((256, 3), 128, np.uint8)
    lut[: len(SEMANTIC_PALETTE)] = np.asarray(SEMANTIC_PALETTE, np.uint8)
    return lut[np.asarray(ids, np.uint8)]


def features_to_rgb(feat: np.ndarray) -> np.ndarray:
    """Feature maps (F, S, h, w) -> (F, h, w, 3) uint8: their first three principal components,
    shared over the F maps and stretched to [0, 255] (for checkpoints with semantic_mode "features")."""
    f = np.asarray(feat, np.float64)
    x = f.transpose(0, 2, 3, 1).reshape(-1, f.shape[1])  # (F*h*w, S)
    x = x - x.mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    y = x @ vt[: min(3, len(vt))].T
    y = np.pad(y, ((0, 0), (0, 3 - y.shape[1])))
    lo, hi = np.percentile(y, 2, 0), np.percentile(y, 98, 0)
    y = np.clip((y - lo) / np.maximum(hi - lo, 1e-9), 0, 1)
    return (y * 255 + 0.5).astype(np.uint8).reshape(f.shape[0], f.shape[2], f.shape[3], 3)


def _u8(x) -> np.ndarray:
    """(..., 3, H, W) float tensor in [0, 1] -> (..., H, W, 3) uint8."""
    a = np.asarray(x.detach().cpu() if hasattr(x, "detach") else x, np.float32)
    return (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8).transpose(*range(a.ndim - 3), a.ndim - 2, a.ndim - 1, a.ndim - 3)


def _world_path(wp: np.ndarray, spacing: float, pose: np.ndarray) -> np.ndarray:
    """Waypoints (N, 3) in spacing units in the robot frame of world pose (3,) -> (N + 1, 2) world
    metres, starting at the robot."""
    xy, _ = to_world(np.asarray(wp, np.float64)[:, :2] * spacing, np.asarray(wp, np.float64)[:, 2], pose[:2], float(pose[2]))
    return np.concatenate([pose[None, :2], xy])


def _save(fig, path: Path) -> Path:
    """Write a figure as an RGB PNG at DPI through a temporary sibling, then rename (readers never see
    half a file). RGB, not matplotlib's RGBA: the opaque alpha channel only costs bytes (~13%)."""
    import matplotlib.pyplot as plt
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    try:
        fig.set_dpi(DPI)
        fig.canvas.draw()
        rgb = np.ascontiguousarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])  # (H, W, 3) uint8
    finally:
        plt.close(fig)
    Image.fromarray(rgb).save(tmp, format="PNG")
    os.replace(tmp, path)
    return path


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")

    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(f"figures.json: cannot write {type(o).__name__}")

    tmp.write_text(json.dumps(obj, indent=1, default=default) + "\n")
    os.replace(tmp, path)


def _finite(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


# ---------------------------------------------------------------------------------------------
# Scene maps


def _occupancy(meta: dict | None):
    """The occupancy grid of a trajectory's benchmark scene, or None for data without scene meta."""
    scene = (meta or {}).get("scene")
    if not scene:
        return None
    from navwm.eval.rollout import scene_and_renderer

    return scene_and_renderer(str(scene["family"]), int(scene["seed"]))[0].occupancy


def _draw_map(ax, grid, pts: np.ndarray, margin: float = 1.5, min_span: float = 4.0) -> None:
    """Occupancy grid background (blocked cells dark) and limits around pts (P, 2), equal aspect."""
    if grid is not None:
        gy, gx = grid.occupied.shape
        ext = [grid.origin[0], grid.origin[0] + gx * grid.resolution, grid.origin[1], grid.origin[1] + gy * grid.resolution]
        ax.imshow(grid.occupied, origin="lower", extent=ext, cmap="Greys", alpha=0.55, interpolation="nearest", zorder=0)
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    c, half = (lo + hi) / 2, max(float((hi - lo).max()), min_span) / 2
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)", fontsize=7)
    ax.set_ylabel("y (m)", fontsize=7)
    ax.tick_params(labelsize=6)


def _goal_marker(ax, origin: np.ndarray, goal: np.ndarray) -> None:
    """When `goal` (2,) lies outside the view, an arrow at the view's edge on the line origin -> goal,
    labelled with the goal's distance from origin."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    if x0 <= goal[0] <= x1 and y0 <= goal[1] <= y1:
        return
    d = goal - origin
    inset = 0.06 * (x1 - x0)
    s = 1.0
    for k, (lo, hi) in enumerate(((x0, x1), (y0, y1))):
        if d[k] > 0:
            s = min(s, (hi - inset - origin[k]) / d[k])
        elif d[k] < 0:
            s = min(s, (lo + inset - origin[k]) / d[k])
    tip = origin + max(s, 0.0) * d
    tail = tip - 0.08 * (x1 - x0) * d / max(float(np.hypot(*d)), 1e-9)
    ax.annotate(f"goal {float(np.hypot(*d)):.1f} m", xy=tip, xytext=tail, fontsize=6, color="crimson", ha="center", va="center",
                arrowprops={"arrowstyle": "-|>", "color": "crimson", "lw": 1.5}, zorder=8)  # fmt: skip


def mosaic(cells: list[list[np.ndarray | None]], size: int = CELL_PX, gap: int = GAP_PX, gap_y: int | None = None) -> np.ndarray:
    """Rows of images (h, w, 3) uint8 (None: blank) -> one white (R*(size+gap_y)-gap_y, C*(size+gap)-gap, 3)
    canvas, each image upscaled to size x size (nearest). One image axis per figure part keeps
    matplotlib fast (a hundred small axes cost seconds per figure)."""
    gy = gap if gap_y is None else gap_y
    rows, cols = len(cells), max(len(r) for r in cells)
    canvas = np.full((rows * (size + gy) - gy, cols * (size + gap) - gap, 3), 255, np.uint8)
    for r, row in enumerate(cells):
        for c, img in enumerate(row):
            if img is None:
                continue
            a = np.asarray(img)
            a = np.repeat(a[..., None], 3, -1) if a.ndim == 2 else a
            if a.shape[:2] != (size, size):
                a = cv2.resize(a, (size, size), interpolation=cv2.INTER_NEAREST)
            y, x = r * (size + gy), c * (size + gap)
            canvas[y : y + size, x : x + size] = a
    return canvas


def _mosaic_ax(ax, cells, row_labels=None, col_labels=None, captions=None, frames=None, gap_y: int | None = None) -> None:
    """Show a `mosaic` in ax: row labels left, column labels on top, captions {(r, c): text} above
    cells (leave gap_y room), frames {row: colour} outline whole rows."""
    from matplotlib.patches import Rectangle

    gy = GAP_PX if gap_y is None else gap_y
    ax.imshow(mosaic(cells, gap_y=gy))
    step_x, step_y = CELL_PX + GAP_PX, CELL_PX + gy
    ax.set_xticks([c * step_x + CELL_PX / 2 for c in range(len(col_labels or []))], col_labels or [], fontsize=6)
    ax.xaxis.tick_top()
    ax.set_yticks([r * step_y + CELL_PX / 2 for r in range(len(row_labels or []))], row_labels or [], fontsize=6)
    ax.tick_params(length=0, pad=2)
    for s in ax.spines.values():
        s.set_visible(False)
    for (r, c), text in (captions or {}).items():
        ax.text(c * step_x + CELL_PX / 2, r * step_y - 3, text, ha="center", va="bottom", fontsize=6)
    cols = max(len(r) for r in cells)
    for r, colour in (frames or {}).items():
        ax.add_patch(Rectangle((-GAP_PX / 2, r * step_y - GAP_PX / 2), cols * step_x, CELL_PX + GAP_PX, fill=False, edgecolor=colour, lw=2))
        ax.get_yticklabels()[r].set_color(colour)
        ax.get_yticklabels()[r].set_fontweight("bold")


# ---------------------------------------------------------------------------------------------
# Samples


def select_samples(root, cfg, samples: int, seed: int) -> list[dict]:
    """The samples to draw: `samples` evenly spaced ones of the seen test split, then one of the
    unseen families' test split (when the root has one). Each: group, dataset (a NavSampleDataset,
    goal always shown), index."""
    from navwm.data.dataset import NavSampleDataset
    from navwm.eval.offline import group_datasets

    picks = []
    for group, count in (("seen", samples), ("unseen", 1)):
        names = group_datasets(root, group)
        if not names or count < 1:
            continue
        ds = NavSampleDataset(root, "test", datasets=names, context=cfg.frames.context, horizon=cfg.frames.horizon,
                              goal_mask_prob=0.0, image_size=cfg.frames.image_size, seed=seed)  # fmt: skip
        picks += [{"group": group, "dataset": ds, "index": i} for i in evenly_spaced(len(ds), count)]
    return picks


def _labels(traj, t: int, n: int, r: int):
    """Ground-truth depth (N, r, r) metres and semantics (N, r, r) ids of frames t+1..t+N at the
    reasoning resolution (nearest-neighbour, as the latent cache stores them); None where absent."""
    from navwm.data.gnm import read_depth, read_semantic

    def fit(img):
        return cv2.resize(img, (r, r), interpolation=cv2.INTER_NEAREST) if img.shape[:2] != (r, r) else img

    depth = np.stack([fit(read_depth(traj.depth[i])) for i in range(t + 1, t + 1 + n)]) if traj.depth is not None else None
    sem = np.stack([fit(read_semantic(traj.semantic[i])) for i in range(t + 1, t + 1 + n)]) if traj.semantic is not None else None
    return depth, sem


# ---------------------------------------------------------------------------------------------
# Figure 1: candidates


def draw_candidates(path: Path, title: str, grid, pose: np.ndarray, past_xy: np.ndarray, future_xy: np.ndarray,
                    to_goal_xy: np.ndarray, cand_xy: np.ndarray, probs: np.ndarray, chosen: int | None, chosen_label: str,
                    row_labels: list[str], obs: np.ndarray, goal: np.ndarray, future: np.ndarray,
                    imagined: np.ndarray | None, note: str | None) -> Path:  # fmt: skip
    """candidates_<i>.png. cand_xy (K, N+1, 2) world metres from the robot; future_xy (N+1, 2) the
    recorded future; to_goal_xy the recorded path on to the goal; imagined (K, N, H, W, 3) or None;
    `chosen` is outlined in the frame grid only when frames were imagined (a planner chose it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm, colors

    k, n = len(cand_xy), future.shape[0]
    rows = 1 + (k if imagined is not None else 0)
    grid_w = 0.72 * n + 1.3  # ~65 px per frame at DPI 90: the frames' own 64 px
    fig = plt.figure(figsize=(5.8 + grid_w, max(6.4, 0.72 * rows + 1.4)), layout="constrained")
    left, right = fig.subfigures(1, 2, width_ratios=[5.8, grid_w])
    gs = left.add_gridspec(2, 2, height_ratios=[4.4, 1.6])
    ax = left.add_subplot(gs[0, :])
    lo, hi = float(probs.min()), float(probs.max())
    norm = colors.Normalize(lo, max(hi, lo + 1e-6))  # the candidates' own range: near-uniform intents still tell apart
    cmap = plt.get_cmap("viridis")
    # The view fits the candidates and the recorded future; a goal further away gets an arrow at the edge.
    _draw_map(ax, grid, np.concatenate([cand_xy.reshape(-1, 2), future_xy, past_xy, pose[None, :2]]), margin=0.8, min_span=3.0)
    _goal_marker(ax, pose[:2], to_goal_xy[-1])
    ax.plot(to_goal_xy[:, 0], to_goal_xy[:, 1], ":", color="0.35", lw=1.2, label="recorded path on to the goal", zorder=2)
    if len(past_xy):
        ax.plot(past_xy[:, 0], past_xy[:, 1], ".", color="0.45", ms=4, label="context poses", zorder=2)
    for j in np.argsort(probs, kind="stable"):  # most probable drawn last (on top)
        ax.plot(cand_xy[j, :, 0], cand_xy[j, :, 1], "-", color=cmap(norm(probs[j])), lw=3.6 if j == chosen else 1.4,
                zorder=4 if j == chosen else 3, solid_capstyle="round")  # fmt: skip
        ax.annotate(str(j), cand_xy[j, -1], fontsize=6, xytext=(2, 2), textcoords="offset points", zorder=6)
    ax.plot([], [], "-", color=cmap(0.5), lw=1.4, label="candidate k (number at its end)")
    if chosen is not None:
        ax.plot([], [], "-", color=cmap(norm(probs[chosen])), lw=3.6, label=f"candidate {chosen}: {chosen_label}")
    ax.plot(future_xy[:, 0], future_xy[:, 1], "k--o", lw=1.4, ms=3, label=f"recorded future t+1..t+{n}", zorder=5)
    ax.plot(*to_goal_xy[-1], "*", color="crimson", ms=13, mec="k", mew=0.6, label="goal position", zorder=6, clip_on=True)
    ax.quiver(pose[0], pose[1], np.cos(pose[2]), np.sin(pose[2]), color="crimson", scale=18, width=0.01, zorder=7, label="robot at t")
    left.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.75, aspect=30, pad=0.01, label="intent probability")
    ax.set_title("candidates over the scene map (blocked cells grey, inflated by the robot radius)", fontsize=7)
    _mosaic_ax(left.add_subplot(gs[1, 0]), [[obs, goal]], col_labels=["current frame t", "goal image"])
    leg = left.add_subplot(gs[1, 1])
    leg.axis("off")
    leg.legend(*ax.get_legend_handles_labels(), fontsize=6, loc="center", frameon=False)

    cells = [list(future)] + ([list(imagined[j]) for j in range(k)] if imagined is not None else [])
    labels = ["real future"] + (row_labels if imagined is not None else [])
    framed = {1 + chosen: "crimson"} if imagined is not None and chosen is not None else None
    _mosaic_ax(right.subplots(), cells, labels, [f"t+{s + 1}" for s in range(n)], frames=framed)
    right.suptitle("imagined future frames of every candidate" if imagined is not None else "the real future frames (nothing imagined)", fontsize=8)
    fig.suptitle(title, fontsize=8)
    if note:
        fig.text(0.99, 0.005, note, ha="right", va="bottom", fontsize=7, color="crimson", wrap=True)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# Figure 2: world reasoning


def draw_reasoning(path: Path, title: str, future: np.ndarray, gt_depth, pred_depth: np.ndarray, gt_sem, pred_sem: np.ndarray,
                   sem_mode: str) -> Path:  # fmt: skip
    """reasoning_<i>.png. future (N, H, W, 3) real frames; gt_depth / pred_depth (N, r, r) metres
    (gt 0 = no depth); gt_sem (N, r, r) ids; pred_sem (N, r, r) ids ("classes") or (N, S, r, r) features."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm, colors
    from matplotlib.patches import Patch

    n = len(future)
    vals = [pred_depth.ravel()] + ([gt_depth[gt_depth > 0]] if gt_depth is not None and (gt_depth > 0).any() else [])
    norm = colors.Normalize(0.0, max(float(np.percentile(np.concatenate(vals), 98)), 1e-3))
    cmap = plt.get_cmap("turbo")

    def depth_rgb(d, valid=None):
        rgb = (cmap(norm(d))[..., :3] * 255 + 0.5).astype(np.uint8)
        if valid is not None:
            rgb[~valid] = 255
        return rgb

    pred_rgb = [colour_semantic(s) for s in pred_sem] if sem_mode == "classes" else list(features_to_rgb(pred_sem))
    cells = [list(future),
             [depth_rgb(d, d > 0) for d in gt_depth] if gt_depth is not None else [None] * n,
             [depth_rgb(d) for d in pred_depth],
             [colour_semantic(s) for s in gt_sem] if gt_sem is not None else [None] * n,
             pred_rgb]  # fmt: skip
    names = ["real future frame", "GT depth" + ("" if gt_depth is not None else " (no label)"), "predicted depth",
             "GT semantics" + ("" if gt_sem is not None else " (no label)"),
             "predicted semantics" if sem_mode == "classes" else "predicted features (PCA)"]  # fmt: skip
    fig = plt.figure(figsize=(1.25 * n + 2.6, 7.6), layout="constrained")
    ax = fig.subplots()
    _mosaic_ax(ax, cells, names, [f"t+{s + 1}" for s in range(n)])
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.45, anchor=(0.0, 0.75), label="depth (m); white: no depth (sky)")
    present = set(np.unique(gt_sem).tolist()) if gt_sem is not None else set()
    if sem_mode == "classes":
        present |= set(np.unique(pred_sem).tolist())
    handles = [Patch(color=np.asarray(SEMANTIC_PALETTE[c]) / 255, label=SEMANTIC_CLASSES[c]) for c in sorted(present) if c < len(SEMANTIC_CLASSES)]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncol=min(5, len(handles)), fontsize=6, frameon=False)
    fig.suptitle(title, fontsize=8)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# Figure 3: closed-loop rollout


def draw_rollout(path: Path, title: str, grid, gt_xy: np.ndarray, path_xy: np.ndarray, goal_xy: np.ndarray, radius: float,
                 strip: list[tuple[int, np.ndarray, float]], goal_img: np.ndarray) -> Path:  # fmt: skip
    """rollout.png. gt_xy (L+1, 2) recorded, path_xy (T+1, 2) driven; strip: (step, frame, metres to goal)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 4
    items = [(f"{m + 1}: step {stp}, {dist:.1f} m to goal", img) for m, (stp, img, dist) in enumerate(strip)] + [("goal image", goal_img)]
    rows = int(np.ceil(len(items) / cols))
    fig = plt.figure(figsize=(5.6 + cols * 1.4, max(4.6, rows * 1.6 + 1.0)), layout="constrained")
    left, right = fig.subfigures(1, 2, width_ratios=[5.6, cols * 1.4])
    ax = left.subplots()
    _draw_map(ax, grid, np.concatenate([gt_xy, path_xy]))
    ax.plot(gt_xy[:, 0], gt_xy[:, 1], "k--", lw=1.6, label="recorded path")
    ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color="tab:blue", lw=2.0, label="driven (foresight planner)")
    ax.add_patch(plt.Circle(goal_xy, radius, color="crimson", fill=False, lw=1.5, label=f"goal, {radius:g} m"))
    ax.plot(*gt_xy[0], "ko", ms=5, label="start")
    for m, (stp, _, _) in enumerate(strip):
        ax.plot(*path_xy[stp], "o", color="tab:orange", ms=5, mec="k", mew=0.5, zorder=5)
        ax.annotate(str(m + 1), path_xy[stp], fontsize=7, xytext=(3, 3), textcoords="offset points", zorder=6)
    ax.legend(fontsize=6, loc="best", framealpha=0.85)
    ax.set_title(title, fontsize=8)
    bx = right.subplots()
    cells = [[img for _, img in items[r * cols : (r + 1) * cols]] for r in range(rows)]
    caps = {(i // cols, i % cols): text for i, (text, _) in enumerate(items)}
    _mosaic_ax(bx, cells, captions=caps, gap_y=30)
    bx.set_ylim(rows * (CELL_PX + 30) - 30, -26)  # room for the first row's captions
    right.suptitle("rendered observations along the driven path", fontsize=8)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# Running


def _skip(report: dict, figure: str, why: str, log) -> None:
    report["skipped"].append({"figure": figure, "reason": why})
    log(f"navwm-figures: skipped {figure}: {why}")


def make_figures(ckpt, data, out, samples: int = 3, seed: int = 0, episodes=DEFAULT_EPISODES, log=print, scorer: str | None = None) -> dict:
    """Draw every figure of the module docstring for checkpoint `ckpt` on GNM root `data` into `out`;
    returns (and writes) the figures.json content. `scorer`: the planner's (navwm.eval.scorers); None picks
    the shipped planner's, `foresight`, when the checkpoint carries its critic and foresight weights, else
    the paper's default."""
    from navwm.eval.planner import DEFAULT_SCORER, PlannerConfig, plan
    from navwm.inference import Predictor

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    predictor = Predictor.from_pretrained(ckpt)
    cfg = predictor.cfg
    has_traj, has_wm, has_wr = predictor.has_trajectory, predictor.has_world_model, predictor.has_reasoning
    n = cfg.frames.horizon
    if scorer is None:
        scorer = "foresight" if predictor.has_foresight_scorer else DEFAULT_SCORER
    report: dict = {"version": FIGURES_VERSION, "checkpoint": str(ckpt), "data": str(data), "seed": seed,
                    "scorer": scorer if has_traj and has_wm else None,
                    "modules": {"trajectory": has_traj, "world_model": has_wm, "reasoning": has_wr,
                                "head": getattr(cfg.trajectory, "head", "anchor"), "k": int(cfg.trajectory.num_anchors) if has_traj else 0},
                    "samples": [], "rollout": None, "files": [], "skipped": []}  # fmt: skip
    no_wm = "the checkpoint has no world model (world_model.enabled = false), so nothing is imagined and the foresight planner cannot score"
    no_traj = "the checkpoint has no trajectory head (trajectory.enabled = false), so there are no candidates"
    picks = select_samples(data, cfg, samples, seed)
    if not any(p["group"] == "unseen" for p in picks):
        _skip(report, "the unseen-family sample", f"{data} has no unseen family with a test split", log)
    if not picks:
        raise FiguresError(f"{data}: no test sample with {cfg.frames.context} context and {n} future frames in any test split")
    for i, pk in enumerate(picks):
        ds, idx = pk["dataset"], pk["index"]
        item = ds[idx]
        k_traj, t = ds.location(idx)
        tr = ds.trajectories[k_traj]
        sp = float(item["spacing"])
        goal_t = int(item["goal_t"])
        pose = np.array([tr.position[t, 0], tr.position[t, 1], tr.yaw[t]])
        gt_wp = item["waypoints"].numpy()  # (N, 3)
        enc = predictor.encode(item["context"], item["obs"], item["goal"])
        fam = ((tr.meta or {}).get("scene") or {}).get("family")
        where = f"{pk['group']}{' (' + fam + ')' if fam else ''} {tr.dataset}/{tr.name} t={t}"
        entry: dict = {"i": i, "group": pk["group"], "family": fam, "entry": f"{tr.dataset}/{tr.name}/{t}", "sample_index": idx,
                       "goal_t": goal_t, "spacing": ds.spacings[ds.dataset_of(k_traj)], "files": []}  # fmt: skip
        obs, goal, future = _u8(item["obs"]), _u8(item["goal"]), _u8(item["future"])  # (H, W, 3), (H, W, 3), (N, H, W, 3)

        # Figure 1: candidates.
        name = f"candidates_{i}.png"
        if not has_traj:
            _skip(report, name, no_traj, log)
        else:
            psd = seed + idx  # the per-sample seed of navwm.eval.offline
            if has_wm:
                res = plan(predictor, None, None, item["goal"], sp, PlannerConfig(scorer=scorer, seed=psd), encoded=enc)
                pred, scores, chosen = res.prediction, res.scores, res.index
                chosen_label, note = f"the planner's choice ({scorer} {scores[chosen]:.3f})", None
            else:
                pred = predictor.predict(None, None, spacing=sp, imagine=False, reason=False, seed=psd, encoded=enc)
                scores, chosen = None, int(np.argmax(pred.probs))
                chosen_label = "the most probable (no planner)"
                note = f"imagined frames skipped: {no_wm}"
                _skip(report, f"the imagined frames of {name}", no_wm, log)
            wp = pred.waypoints  # (K, N, 3)
            ate = metrics.ate(wp, np.broadcast_to(gt_wp, wp.shape))  # (K,)
            closest = int(np.argmin(ate))
            labels = []
            for j in range(len(wp)):
                lab = f"cand. {j}  p={pred.probs[j]:.3f}" + (f"\n{scorer} {scores[j]:.3f}" if scores is not None else "")
                lab += "  CHOSEN" if j == chosen and scores is not None else ""
                lab += "\n(closest to recorded)" if j == closest else ""
                labels.append(lab)
            fut_xy = np.concatenate([pose[None, :2], tr.position[t + 1 : t + 1 + n]])
            to_goal = tr.position[t : goal_t + 1]
            past = tr.position[max(0, t - cfg.frames.context) : t]
            cand_xy = np.stack([_world_path(w, sp, pose) for w in wp])  # (K, N+1, 2)
            title = f"sample {i}: {where}, goal t={goal_t}\nK={len(wp)} candidates; " + (
                f"foresight planner, scorer {scorer}" if has_wm else "no world model, so no foresight planner")
            draw_candidates(out / name, title, _occupancy(tr.meta), pose, past, fut_xy, to_goal, cand_xy, pred.probs, chosen, chosen_label,
                            labels, obs, goal, future, pred.frames, note)  # fmt: skip
            entry["files"].append(name)
            entry.update(probs=pred.probs, scores=scores, chosen=chosen if scores is not None else None, most_probable=int(np.argmax(pred.probs)),
                         closest=closest, candidate_ate=ate, imagined=pred.frames is not None)  # fmt: skip
            log(f"navwm-figures: {name}: {where}; chosen {entry['chosen']}, closest to recorded {closest}")

        # Figure 2: world reasoning along the recorded path.
        name = f"reasoning_{i}.png"
        if not has_wr:
            _skip(report, name, "the checkpoint has no world reasoning (reasoning.enabled = false)", log)
        else:
            depth, sem = predictor.reason_candidates(enc, np.asarray(gt_wp, np.float32)[None])  # (1, N, r, r), (1, N, r, r) ids or (1, N, S, r, r)
            mode = cfg.reasoning.semantic_mode
            pred_depth, pred_sem = depth[0], sem[0]
            r = pred_depth.shape[-1]
            gt_depth, gt_sem = _labels(tr, t, n, r)
            rel = depth_abs_rel(pred_depth, gt_depth) if gt_depth is not None else float("nan")
            acc = pixel_accuracy(pred_sem, gt_sem) if gt_sem is not None and mode == "classes" else float("nan")
            title = (f"sample {i}: {where}\nworld reasoning along the recorded path at {r}x{r}: "
                     f"depth AbsRel {metrics.fmt(rel)}, semantic pixel accuracy {metrics.fmt(acc)}")  # fmt: skip
            draw_reasoning(out / name, title, future, gt_depth, pred_depth, gt_sem, pred_sem, mode)
            entry["files"].append(name)
            entry["reasoning"] = {"resolution": r, "depth_abs_rel": _finite(rel), "semantic_accuracy": _finite(acc),
                                  "conditioned_on": "recorded path"}  # fmt: skip
            log(f"navwm-figures: {name}: depth AbsRel {metrics.fmt(rel)}, semantic accuracy {metrics.fmt(acc)}")
        report["files"] += entry["files"]
        report["samples"].append(entry)

    # Figure 3: one closed-loop rollout of the foresight planner.
    name = "rollout.png"
    if not (has_traj and has_wm):
        _skip(report, name, no_traj if not has_traj else no_wm, log)
    else:
        try:
            report["rollout"] = rollout_figure(predictor, data, episodes, out / name, seed, log, scorer)
            report["files"].append(name)
        except FiguresError as e:
            _skip(report, name, str(e), log)
    _write_json(out / "figures.json", report)
    return report


def rollout_figure(predictor, data, episodes, path: Path, seed: int = 0, log=print, scorer: str | None = None) -> dict:
    """Run the foresight planner in closed loop on the first seen episode of `episodes`, draw
    rollout.png, print the one-line summary; returns the summary (navwm.eval.rollout.summarize without
    the pose lists) for figures.json. FiguresError when the episode cannot run on `data`."""
    from navwm.data.gnm import GNMRoot
    from navwm.eval.episodes import load_episodes
    from navwm.eval.planner import DEFAULT_SCORER, PlannerConfig
    from navwm.eval.rollout import RolloutConfig, load_episode_data, start_rollout, step, summarize

    seen = load_episodes(episodes, groups=("seen",), limit=1)
    if not seen:
        raise FiguresError(f"{episodes} has no seen episode")
    ep = seen[0]
    try:
        d = load_episode_data(ep, GNMRoot(data), predictor.cfg.frames.context, with_scene=True)
    except ValueError as e:  # EpisodeError (the data changed), GNMFormatError, no scene meta
        raise FiguresError(f"episode {ep.id} of {episodes} cannot run in closed loop on {data}: {e}") from e
    rc = RolloutConfig(mode="closed_loop", policy="foresight", planner=PlannerConfig(scorer=scorer or DEFAULT_SCORER, seed=seed), seed=seed)
    t0 = time.perf_counter()
    st = start_rollout(d, predictor, rc)  # run_rollout's loop, keeping the state: its history holds the rendered frames
    while not st.done:
        step(st)
    wall = time.perf_counter() - t0
    summ = summarize(st)
    path_xy = np.asarray(summ["path"])[:, :2]  # (T+1, 2)
    obs_along = st.history[len(d.context) :]  # the observation at each pose of the path, the start frame first
    marks = sorted(set(np.linspace(0, len(path_xy) - 1, min(FILMSTRIP_FRAMES, len(path_xy))).round().astype(int).tolist()))
    strip = [(m, obs_along[m], float(np.hypot(*(path_xy[m] - d.goal_pose[:2])))) for m in marks]
    title = (f"closed loop, foresight planner ({scorer or DEFAULT_SCORER}): {ep.id}\nsuccess {summ['success']} ({summ['reason']}), {summ['steps']} steps, "
             f"{summ['collisions']} collisions, {summ['final_distance_m']:.2f} m from the goal; ATE {metrics.fmt(summ['ate'])} spacing units")  # fmt: skip
    draw_rollout(path, title, d.scene.occupancy, np.asarray(d.gt_poses)[:, :2], path_xy, d.goal_pose[:2], rc.success_radius, strip, d.goal_frame)
    log(f"navwm-figures: rollout {ep.id}: success {summ['success']}, ATE {metrics.fmt(summ['ate'])}, RPE {metrics.fmt(summ['rpe'])}, "
        f"steps {summ['steps']}/{summ['budget']}, collisions {summ['collisions']}, wall {wall:.1f} s")  # fmt: skip
    return {k: v for k, v in summ.items() if k not in ("path", "gt")} | {"wall_total_s": wall, "filmstrip_steps": marks, "file": path.name}


def build_parser() -> argparse.ArgumentParser:
    from navwm.eval.scorers import SCORERS

    p = argparse.ArgumentParser(prog="navwm-figures", description="Draw the report's candidate, world-reasoning and rollout figures for one checkpoint.")
    p.add_argument("--ckpt", default="checkpoints/navwm", help="NavWM checkpoint folder")
    p.add_argument("--data", default="data/benchmark", help="GNM root")
    p.add_argument("--out", required=True, help="folder for the PNGs and figures.json")
    p.add_argument("--samples", type=int, default=3, help="seen test samples (one unseen-family sample is added)")
    p.add_argument("--seed", type=int, default=0, help="dataset draws and world-model noise")
    p.add_argument("--episodes", default=str(DEFAULT_EPISODES), help="episode list; the rollout runs its first seen episode")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's default)")
    p.add_argument("--scorer", default=None, choices=SCORERS, help="the planner's scorer (default: foresight when the checkpoint has its critic and weights, else the paper's)")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.samples < 1:
        raise SystemExit(f"navwm-figures: --samples must be >= 1, got {a.samples}")
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    from navwm.data.gnm import GNMFormatError
    from navwm.eval.episodes import EpisodeError
    from navwm.eval.planner import PlannerError
    from navwm.model.navwm import CheckpointError

    t0 = time.perf_counter()
    try:
        rep = make_figures(a.ckpt, a.data, a.out, a.samples, a.seed, a.episodes, scorer=a.scorer)
    except (CheckpointError, GNMFormatError, EpisodeError, FiguresError, PlannerError, FileNotFoundError) as e:  # PlannerError: a scorer the checkpoint cannot run
        raise SystemExit(f"navwm-figures: {e}") from e
    print(f"navwm-figures: {len(rep['files'])} figures -> {a.out} ({len(rep['skipped'])} skipped) in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
