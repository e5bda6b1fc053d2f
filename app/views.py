"""Pure helpers that turn model outputs and data into what the page shows (no viser, no model).

Colour maps for depth and semantics (`navwm.constants.SEMANTIC_PALETTE`; semantic feature maps of
real-data checkpoints by a joint PCA to RGB), image grids with labels,
intent-probability colours, the planner score chart (plotly), camera orientations for frustums, and
the rollout export (GIF / MP4 through OpenCV, JSON of poses, candidates and scores).

Shapes: H x W images, K candidates, N horizon steps.
"""

from __future__ import annotations

import functools
import html
import json
import math
import os
import tempfile

import cv2
import numpy as np

from navwm.constants import IGNORE_CLASS, SEMANTIC_CLASSES, SEMANTIC_PALETTE
from navwm.render.camera import camera_axes

# Tiles shown in the page are upscaled to this size (nearest) so 32 / 64 px frames stay readable.
TILE_PX = 96
PAD_PX = 3
_PALETTE = np.zeros((256, 3), np.uint8)
_PALETTE[: len(SEMANTIC_PALETTE)] = np.asarray(SEMANTIC_PALETTE, np.uint8)
_PALETTE[IGNORE_CLASS] = (0, 0, 0)


def as_tile(img: np.ndarray, size: int = TILE_PX) -> np.ndarray:
    """(h, w, 3) or (h, w) uint8 -> (size, size, 3) uint8, nearest-neighbour (keeps pixels honest)."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"as_tile: expected an (h, w, 3) or (h, w) image, got shape {a.shape}")
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    return cv2.resize(a, (size, size), interpolation=cv2.INTER_NEAREST)


def blank_tile(size: int = TILE_PX, text: str = "") -> np.ndarray:
    """A grey tile, optionally with a short centred text (e.g. "n/a")."""
    t = np.full((size, size, 3), 40, np.uint8)
    if text:
        scale = 0.35 * size / 96
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        cv2.putText(t, text, ((size - tw) // 2, (size + th) // 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (200, 200, 200), 1, cv2.LINE_AA)
    return t


def colorize_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(h, w) metres -> (h, w, 3) uint8 turbo colours, near = red, far = blue; 0 / non-finite = black.

    Inverse depth is mapped, so near structure gets most of the colour range; `max_depth` fixes the
    far end (so predicted and real depth share one scale), default the 95th percentile.
    """
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"colorize_depth: expected (h, w) depth, got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    far = float(max_depth) if max_depth else float(np.percentile(d[valid], 95))
    near = 0.25
    far = max(far, near * 1.01)
    inv = np.where(valid, 1.0 / np.clip(d, near, far), 0.0)
    x = (inv - 1.0 / far) / (1.0 / near - 1.0 / far)  # 0 far .. 1 near
    u8 = np.clip(x * 255.0, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb


def colorize_semantic(classes: np.ndarray) -> np.ndarray:
    """(h, w) class ids -> (h, w, 3) uint8 palette colours; unknown / ignored ids are black."""
    c = np.asarray(classes)
    if c.ndim != 2:
        raise ValueError(f"colorize_semantic: expected (h, w) class ids, got shape {c.shape}")
    return _PALETTE[np.clip(c, 0, 255).astype(np.uint8)]


def colorize_features(maps: np.ndarray) -> np.ndarray:
    """(F, S, h, w) semantic feature maps (SAM-like, `semantic_mode="features"`) -> (F, h, w, 3) uint8.

    The first three principal components over every pixel of all F maps become R, G, B, so equal
    colours mean similar features across the whole panel (predicted and real maps passed together
    share one projection). Each component's sign is fixed (its largest loading positive) and it is
    stretched between its 2nd and 98th percentile. Fewer than 3 channels leave the rest black.
    """
    a = np.asarray(maps, np.float64)
    if a.ndim != 4:
        raise ValueError(f"colorize_features: expected (F, S, h, w) feature maps, got shape {a.shape}")
    f, c, h, w = a.shape
    x = a.transpose(0, 2, 3, 1).reshape(-1, c)  # (F*h*w, S)
    x = np.where(np.isfinite(x), x, 0.0)
    x = x - x.mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)  # rows of vt: principal directions (S,)
    comps = vt[: min(3, len(vt))]
    comps = comps * np.sign(comps[np.arange(len(comps)), np.abs(comps).argmax(1)])[:, None]
    y = x @ comps.T  # (F*h*w, <=3)
    out = np.zeros((len(x), 3))
    for i in range(y.shape[1]):
        lo, hi = np.percentile(y[:, i], [2, 98])
        out[:, i] = np.clip((y[:, i] - lo) / max(hi - lo, 1e-12), 0, 1)
    return (out * 255.0 + 0.5).astype(np.uint8).reshape(f, h, w, 3)


def semantic_legend_html(present: np.ndarray | None = None) -> str:
    """Colour swatches of the semantic classes (only those in `present` when given)."""
    ids = range(len(SEMANTIC_CLASSES)) if present is None else sorted({int(i) for i in np.unique(present) if int(i) < len(SEMANTIC_CLASSES)})
    items = []
    for i in ids:
        r, g, b = SEMANTIC_PALETTE[i]
        items.append(
            f'<span style="display:inline-block;margin:1px 6px 1px 0;white-space:nowrap;font-size:11px">'
            f'<span style="display:inline-block;width:10px;height:10px;background:rgb({r},{g},{b});'
            f'margin-right:3px;vertical-align:middle"></span>{html.escape(SEMANTIC_CLASSES[i])}</span>'
        )
    return '<div style="line-height:14px">' + "".join(items) + "</div>"


def grid(rows: list[list[np.ndarray]], labels: list[str] | None = None, size: int = TILE_PX) -> np.ndarray:
    """Tiles (each any size, upscaled to `size`) in rows -> one (R*size+pads, C*size+pads, 3) uint8 image.

    Rows may have different lengths (short rows are padded with blank tiles). A label is drawn in the
    top-left corner of the first tile of each row.
    """
    if not rows:
        raise ValueError("grid: no rows")
    cols = max(len(r) for r in rows)
    out = np.full((len(rows) * (size + PAD_PX) + PAD_PX, cols * (size + PAD_PX) + PAD_PX, 3), 18, np.uint8)
    for i, row in enumerate(rows):
        for j in range(cols):
            tile = as_tile(row[j], size) if j < len(row) and row[j] is not None else blank_tile(size)
            y, x = PAD_PX + i * (size + PAD_PX), PAD_PX + j * (size + PAD_PX)
            out[y : y + size, x : x + size] = tile
        if labels and i < len(labels) and labels[i]:
            y = PAD_PX + i * (size + PAD_PX)
            text = labels[i]
            (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.33, 1)
            cv2.rectangle(out, (PAD_PX, y), (PAD_PX + tw + 4, y + th + 5), (0, 0, 0), -1)
            cv2.putText(out, text, (PAD_PX + 2, y + th + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def intent_colors(probs: np.ndarray) -> np.ndarray:
    """(K,) probabilities -> (K, 3) uint8 colours on viridis, scaled by the largest probability."""
    p = np.asarray(probs, np.float64).reshape(-1)
    x = p / max(float(p.max()), 1e-9) if len(p) else p
    u8 = np.clip(x * 255.0, 0, 255).astype(np.uint8)[:, None]  # (K, 1)
    return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)[:, 0]


def camera_wxyz(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of the robot camera (OpenCV axes, as viser frustums use) at `yaw`."""
    r = camera_axes(np.array([float(yaw)]))[0]  # (3, 3) world-from-camera
    # Shepperd's method on a proper rotation matrix.
    t = np.trace(r)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def score_figure(scores: np.ndarray | None, probs: np.ndarray, chosen: int | None, scorer: str):
    """Plotly bar chart: planner score per candidate (chosen one highlighted) and intent probability.

    Built as a plain dict around a layout resolved once, and handed to plotly unvalidated: plotly's
    validation (the template above all) took ~15 ms of a plan on this machine, the dict ~1 ms.
    `score_figure_checked` is the validated oracle; tests assert both give the same JSON."""
    import plotly.graph_objects as go

    k = len(probs)
    names = [f"c{i}" for i in range(k)]
    data = []
    if scores is not None:
        colors = ["#e4572e" if i == chosen else "#4c78a8" for i in range(k)]
        data.append({"marker": {"color": colors}, "name": f"score ({scorer})", "x": names, "y": np.asarray(scores, float).tolist(), "type": "bar"})
    data.append({"marker": {"color": "#54a24b", "size": 8}, "mode": "markers+lines", "name": "intent p", "x": list(names),
                 "y": np.asarray(probs, float).tolist(), "yaxis": "y2", "type": "scatter"})  # fmt: skip
    return go.Figure({"data": data, "layout": json.loads(_score_layout_json())}, _validate=False)


@functools.lru_cache(maxsize=1)
def _score_layout_json() -> str:
    """The score chart's layout, template included, as plotly resolves it (once per process)."""
    return json.dumps(json.loads(score_figure_checked(None, np.zeros(1), None, "").to_json())["layout"])


def score_figure_checked(scores: np.ndarray | None, probs: np.ndarray, chosen: int | None, scorer: str):
    """`score_figure` through plotly's validating constructors (the oracle of the fast one)."""
    import plotly.graph_objects as go

    k = len(probs)
    names = [f"c{i}" for i in range(k)]
    fig = go.Figure()
    if scores is not None:
        colors = ["#e4572e" if i == chosen else "#4c78a8" for i in range(k)]
        fig.add_bar(x=names, y=np.asarray(scores, float).tolist(), name=f"score ({scorer})", marker_color=colors)
    fig.add_scatter(x=names, y=np.asarray(probs, float).tolist(), name="intent p", mode="markers+lines",
                    yaxis="y2", marker=dict(color="#54a24b", size=8))  # fmt: skip
    fig.update_layout(
        margin=dict(l=30, r=30, t=24, b=24), height=220, showlegend=True,
        legend=dict(orientation="h", y=1.18, x=0, font=dict(size=10)),
        yaxis=dict(title=None), yaxis2=dict(overlaying="y", side="right", range=[0, 1], showgrid=False),
        title=None, template="plotly_white",
    )  # fmt: skip
    return fig


# ------------------------------------------------------------------ export


def encode_video(frames: list[np.ndarray], kind: str = "gif", fps: float = 4.0) -> bytes:
    """RGB frames (h, w, 3) uint8 -> GIF or MP4 bytes through OpenCV (frames upscaled to TILE_PX*2)."""
    if not frames:
        raise ValueError("encode_video: no frames to export")
    size = TILE_PX * 2
    tiles = [cv2.cvtColor(as_tile(f, size), cv2.COLOR_RGB2BGR) for f in frames]
    if kind == "gif":
        anim = cv2.Animation()
        anim.frames = tiles
        anim.durations = [int(1000 / fps)] * len(tiles)
        ok, buf = cv2.imencodeanimation(".gif", anim)
        if not ok:
            raise RuntimeError("encode_video: OpenCV could not encode the GIF")
        return bytes(buf)
    if kind == "mp4":
        fd, path = tempfile.mkstemp(suffix=".mp4")
        os.close(fd)
        try:
            w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (size, size))
            if not w.isOpened():
                raise RuntimeError("encode_video: OpenCV has no MP4 writer here")
            for t in tiles:
                w.write(t)
            w.release()
            with open(path, "rb") as f:
                return f.read()
        finally:
            os.unlink(path)
    raise ValueError(f"encode_video: kind must be 'gif' or 'mp4', got {kind!r}")


def to_jsonable(obj):
    """numpy arrays / scalars inside dicts and lists -> plain JSON types (floats rounded to 1e-6)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return round(v, 6) if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def dumps(obj) -> str:
    return json.dumps(to_jsonable(obj), indent=1, sort_keys=True)


HOLE_COLOUR = (255, 0, 255)


def mark_holes(frames: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(F, H, W, 3) uint8 frames with the pixels where `visible` (F, H, W) is False painted magenta:
    the disocclusions a depth warp cannot fill (navwm.model.warp)."""
    out = np.array(frames, dtype=np.uint8, copy=True)
    out[~np.asarray(visible, dtype=bool)] = HOLE_COLOUR
    return out


def upscale(img: np.ndarray, factor: int) -> np.ndarray:
    """(H, W, 3) -> (factor H, factor W, 3), nearest neighbour: every model pixel stays a sharp block."""
    f = max(1, int(factor))
    return np.ascontiguousarray(np.repeat(np.repeat(np.asarray(img), f, axis=0), f, axis=1))


def project_ground(points_m: np.ndarray, intr, camera_height: float) -> np.ndarray:
    """Ground points (P, 2) in the robot frame at the camera (x forward, y left, metres, z = 0) ->
    pixels (P, 2) (u right, v down) of the pinhole camera `intr` (navwm.camera.CameraIntrinsics)
    mounted `camera_height` m above the floor looking straight ahead; NaN for points not in front."""
    p = np.asarray(points_m, np.float64)
    x = p[:, 0]
    ok = x > 0.05
    xs = np.where(ok, x, np.nan)
    u = intr.cx + intr.fx * (-p[:, 1]) / xs
    v = intr.cy + intr.fy * camera_height / xs
    return np.stack([u, v], 1)


def draw_paths(img: np.ndarray, paths_px: list[np.ndarray], colors: list, thickness: list[int]) -> np.ndarray:
    """Polylines (each (P, 2) pixels, NaN = not visible) drawn over a copy of `img`."""
    import cv2

    out = np.ascontiguousarray(img.copy())
    for pts, col, th in zip(paths_px, colors, thickness):
        good = np.all(np.isfinite(pts), 1)
        q = np.round(pts[good]).astype(np.int32)
        if len(q) >= 2:
            cv2.polylines(out, [q.reshape(-1, 1, 2)], False, tuple(int(c) for c in col), int(th), lineType=cv2.LINE_AA)
    return out


def candidate_legend_html(rows: list[tuple[tuple[int, int, int], str, bool]]) -> str:
    """The candidates' legend in the panel: (colour, text, highlighted) per row; 3D labels are kept
    for the chosen and the selected candidate only, so they never stack up in the scene."""
    cells = "".join(
        f'<div style="display:flex;align-items:center;gap:6px;{"font-weight:700;" if hi else ""}">'
        f'<span style="display:inline-block;width:18px;height:6px;background:rgb{tuple(col)}"></span>{txt}</div>'
        for col, txt, hi in rows
    )
    return f'<div style="font-size:12px;line-height:1.45">{cells}</div>'
