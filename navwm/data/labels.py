"""Pseudo-labels for real robot data: Depth Anything V2 depth and SAM feature maps (paper 3.3).

The paper supervises latent world reasoning on RECON / SCAND / GoStanford / SACSoN with dense
pseudo-labels: depth from Depth Anything V2 (scale-invariant log loss, eq. 1) and SAM image
features (MSE). `navwm-label` writes them beside the frames of a GNM root (DESIGN.md section 2),
from models the user has on local disk (`transformers` folders: `config.json` + weights); nothing
is ever downloaded.

    <root>/<dataset>/<traj>/depth/{i}.png               uint16 millimetres, 0 = invalid (the reader's
                                                        depth convention, navwm.data.gnm)
    <root>/<dataset>/<traj>/semantic_features/{i}.npy   float16 (C, r, r) reduced SAM features
    <root>/<dataset>/<traj>/labels.json                 per-trajectory marker (complete, settings)
    <root>/labels_manifest.json                         models, depth kind, r, C, reduction
    <root>/labels_pca.npz                               the feature reduction (mean, components, scale)

Depth. A Depth Anything checkpoint is either *metric* (`depth_estimation_type: metric`, e.g. the
Metric-Indoor / -Outdoor V2 models: the head outputs metres) or *relative* (the default V2 models:
the head outputs affine-invariant inverse depth, larger = nearer). `--depth-kind auto` reads it
from the checkpoint's config. Metric depth is stored as it is. Relative output d is turned into
pseudo-metres z = 1 / d rescaled per frame so that the frame's median valid depth is
`RELATIVE_MEDIAN_M` (2 m); pixels with d <= 0, or beyond the uint16 millimetre range (more than
~32x the median, e.g. sky), are stored as 0 = invalid. The scale of such a frame is arbitrary,
which the scale-invariant log loss tolerates (exactly invariant with `si_lambda` = 1, half-weighted
with the default 0.5); the per-frame median keeps the scale consistent over a trajectory. The
world model's geometric prior, though, warps the current frame by the depth world reasoning learns
from these labels, so it needs metres: `--metric-scale odometry` (the default) multiplies each
trajectory's relative depth by the factor that best explains its own motion
(`odometry_depth_scale`: warp frame i by s * depth to the odometry pose of frame i + 2, compare
with that frame, median over 8 pairs; recorded as `depth_scale_from_odometry` in the marker). The
shift of the affine-invariant output is ignored (z = 1/d is an approximation): use a metric
checkpoint where metric depth matters. The kind is recorded in the manifest and every marker.

Semantic features. The SAM image encoder (`SamModel.get_image_embeddings`) gives (D, E, E)
embeddings (D = 256, E = 64 for a 1024 input) of the padded square input; the part covering the
frame is cropped, adaptive-average-pooled to the world-reasoning resolution r (`--preset` or
`--size`) and reduced to C = `ReasoningConfig.semantic_channels` channels (`--channels`, 16 by
default) by PCA. The PCA is fitted once per root, on the pooled features of up to `--pca-frames`
frames spread evenly over the selected trajectories, and stored in `labels_pca.npz`, so every
trajectory (including ones labelled by a later run) shares one basis. The projection is divided by
sqrt(mean of the kept eigenvalues), so the average channel has unit variance and the MSE of
features mode is O(1), comparable to the other losses. Component signs are fixed (largest entry
positive) so a refit on the same frames gives the same basis.

Preprocessing. When a model folder has `preprocessor_config.json` its `transformers` image
processor is used (the PIL backend without torchvision); otherwise the standard recipe of each
model: Depth Anything resizes the shorter side to `--depth-input` (518) with both sides multiples
of the patch size, bicubic, ImageNet normalisation; SAM resizes the longer side to the encoder's
input size, normalises with ImageNet statistics and pads bottom / right to a square.

Resumable and crash-safe: a trajectory whose marker says complete with the current settings is
skipped (when every selected trajectory is done the models are not even loaded); each trajectory's
labels are written into a hidden temporary folder inside the trajectory and renamed into place
only when all frames are done, so an interrupted run leaves no half-written file (a killed run's
temporary folder is removed by the next run). A `depth/` folder that navwm-label did not write
(sensor or simulator depth, e.g. the benchmark's exact depth) is kept unless `--replace-depth`.

`import navwm` never imports transformers: it is imported only when models are loaded.
Shapes: B frames in a batch, H x W frame, D encoder channels, E encoder grid, r label map side,
C reduced channels.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from navwm.data.gnm import (
    DATA_SPLITS_DIR,
    SEMANTIC_FEATURES_DIR,
    TRAJ_DATA_FILE,
    GNMFormatError,
    GNMRoot,
    atomic_write_text,
    depth_to_png,
    read_frame,
)

LABELS_VERSION = 1
MANIFEST_FILE = "labels_manifest.json"  # in the GNM root
PCA_FILE = "labels_pca.npz"  # in the GNM root
MARKER_FILE = "labels.json"  # in every labelled trajectory
DEPTH_DIR = "depth"
TMP_PREFIX = ".labels.tmp-"
DEFAULT_FEATURE_CHANNELS = 16  # C: ReasoningConfig.semantic_channels of a features-mode model
RELATIVE_MEDIAN_M = 2.0  # median pseudo-depth of a frame labelled by a relative checkpoint
DEPTH_KINDS = ("auto", "relative", "metric")
_MAX_PNG_DEPTH_M = np.iinfo(np.uint16).max / 1000.0  # 65.535 m: the largest storable depth
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class LabelError(RuntimeError):
    """A model folder, a labels manifest or a setting is wrong; the message names it."""


# ---------------------------------------------------------------------------------------------
# Depth conversion (pure functions)


def relative_to_depth(disparity: np.ndarray, median_m: float = RELATIVE_MEDIAN_M) -> np.ndarray:
    """Relative inverse depth (H, W) (Depth Anything relative head, larger = nearer) -> pseudo-metres.

    z = 1 / d on pixels with finite d > 0, scaled so the median valid z is `median_m`; pixels with
    d <= 0 or z beyond the uint16 millimetre range (65.535 m) are 0 (invalid). A frame with no
    valid pixel is all 0. Returns (H, W) float32.
    """
    d = np.asarray(disparity, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    z = np.zeros(d.shape, np.float64)
    if not valid.any():
        return z.astype(np.float32)
    z[valid] = 1.0 / d[valid]
    z *= median_m / np.median(z[valid])
    z[z > _MAX_PNG_DEPTH_M] = 0.0
    return z.astype(np.float32)


def odometry_depth_scale(frames: np.ndarray, depths: np.ndarray, position: np.ndarray, yaw: np.ndarray, hfov_deg: float = 90.0,
                         width: int = 64, pairs: int = 8, gap: int = 2, min_move_m: float = 0.05) -> float | None:
    """Metric scale of a trajectory's relative depth from the robot's odometry (issue 13).

    frames (T, H, W, 3) uint8, depths (T, H, W) pseudo-metres (0 = invalid), position (T, 2) metres,
    yaw (T,) radians. For up to `pairs` evenly spaced frame pairs (i, i + gap) between which the robot
    moved at least `min_move_m`, `navwm.model.warp.estimate_depth_scale` finds the factor that makes
    the depth warp of frame i to the odometry pose of frame i + gap best explain frame i + gap
    (frames resized to `width` pixels wide, a pinhole of `hfov_deg`); the median over pairs is
    returned, or None when no pair moved enough. The world model's prior warps by world
    reasoning's depth, trained on these labels: without a metric scale it would move pixels by the
    wrong amount for a given action."""
    import torch

    from navwm.geometry import to_local
    from navwm.camera import CameraIntrinsics
    from navwm.model.warp import estimate_depth_scale

    t = len(frames)
    cand = [i for i in range(t - gap) if np.linalg.norm(position[i + gap] - position[i]) >= min_move_m]
    if not cand:
        return None
    chosen = [cand[j] for j in np.unique(np.linspace(0, len(cand) - 1, min(pairs, len(cand))).round().astype(int))]
    h0, w0 = frames.shape[1:3]
    h = max(8, int(round(h0 * width / w0)))
    f = width / (2.0 * np.tan(np.radians(hfov_deg) / 2.0))
    k = CameraIntrinsics(width=int(width), height=int(h), fx=f, fy=f, cx=width / 2, cy=h / 2)

    def img(i):
        return torch.from_numpy(cv2.resize(frames[i], (width, h), interpolation=cv2.INTER_AREA)).permute(2, 0, 1).float() / 255.0

    scales = []
    for i in chosen:
        xy, dyaw = to_local(position[i + gap : i + gap + 1], yaw[i + gap : i + gap + 1], position[i], float(yaw[i]))
        rel = torch.tensor([xy[0, 0], xy[0, 1], dyaw[0]], dtype=torch.float32)
        d = torch.from_numpy(cv2.resize(depths[i].astype(np.float32), (width, h), interpolation=cv2.INTER_NEAREST))
        scales.append(estimate_depth_scale(img(i), img(i + gap), d, rel, k))
    return float(np.median(scales))


def metric_to_depth(depth: np.ndarray) -> np.ndarray:
    """Metric depth (H, W) metres (Depth Anything metric head): non-finite, <= 0 or beyond the
    uint16 millimetre range -> 0 (invalid). Returns (H, W) float32."""
    z = np.asarray(depth, dtype=np.float64)
    z = np.where(np.isfinite(z) & (z > 0) & (z <= _MAX_PNG_DEPTH_M), z, 0.0)
    return z.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Model folders


def _read_model_config(path: str | os.PathLike, flag: str) -> dict:
    """config.json of a local `transformers` model folder; LabelError naming the flag and path."""
    p = Path(path)
    if not p.is_dir():
        raise LabelError(f"{flag} {p}: no such model folder (give a local transformers folder; nothing is downloaded)")
    cfg_file = p / "config.json"
    if not cfg_file.is_file():
        raise LabelError(f"{flag} {p}: not a transformers model folder (no config.json)")
    try:
        cfg = json.loads(cfg_file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise LabelError(f"{flag} {cfg_file}: unreadable config ({e})") from e
    if not isinstance(cfg, dict):
        raise LabelError(f"{flag} {cfg_file}: config is not a JSON object")
    return cfg


def model_fingerprint(path: str | os.PathLike) -> str:
    """sha256 of a model folder's config.json and the names and sizes of its weight files (cheap:
    the weights themselves are not hashed)."""
    p = Path(path)
    h = hashlib.sha256((p / "config.json").read_bytes())
    for f in sorted(p.iterdir()):
        if f.suffix in (".safetensors", ".bin", ".pt", ".pth") or f.name.endswith(".index.json"):
            h.update(f"{f.name}:{f.stat().st_size}\n".encode())
    return h.hexdigest()


def _resolve_depth_kind(cfg: dict, kind: str, flag: str, path) -> str:
    if kind not in DEPTH_KINDS:
        raise LabelError(f"--depth-kind must be one of {DEPTH_KINDS}, got {kind!r}")
    stored = cfg.get("depth_estimation_type", "relative")
    if kind == "auto":
        return stored
    if kind != stored:
        raise LabelError(f"{flag} {path}: the checkpoint's head is '{stored}' (depth_estimation_type), not --depth-kind {kind}")
    return kind


def _check_type(cfg: dict, model_type: str, flag: str, path) -> None:
    if cfg.get("model_type") != model_type:
        raise LabelError(f"{flag} {path}: expected a '{model_type}' checkpoint, config.json has model_type {cfg.get('model_type')!r}")


def _load_pretrained(cls, path, flag: str, model_type: str, cfg: dict):
    _check_type(cfg, model_type, flag, path)
    try:
        return cls.from_pretrained(str(path), local_files_only=True).eval()
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as e:
        raise LabelError(f"{flag} {path}: cannot load the model ({type(e).__name__}: {e})") from e


def _image_processor(path: Path, flag: str):
    """The folder's transformers image processor, or None when it has no preprocessor_config.json."""
    if not (path / "preprocessor_config.json").is_file():
        return None
    from transformers import AutoImageProcessor
    from transformers.utils import logging as hf_logging

    old = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()  # silences "torchvision not installed, using the PIL backend"
    try:
        return AutoImageProcessor.from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise LabelError(f"{flag} {path / 'preprocessor_config.json'}: cannot build the image processor ({e})") from e
    finally:
        hf_logging.set_verbosity(old)


def _transformers():
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # belt and braces: local folders only
    try:
        import transformers
    except ImportError as e:
        raise LabelError("navwm-label needs transformers: pip install -e '.[labels]'") from e
    transformers.utils.logging.disable_progress_bar()
    return transformers


def _to_tensor(frames: np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0


def _normalise(x: torch.Tensor, mean, std) -> torch.Tensor:
    m = torch.tensor(mean, dtype=x.dtype).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=x.dtype).view(1, 3, 1, 1)
    return (x - m) / s


class DepthLabeller:
    """Depth Anything (V2) from a local folder: frames (B, H, W, 3) uint8 -> depth (B, H, W) float32
    metres (metric checkpoints) or pseudo-metres (relative ones, see `relative_to_depth`)."""

    def __init__(self, path: str | os.PathLike, device: str = "cpu", kind: str = "auto", input_size: int = 518):
        self.path = Path(path)
        cfg = _read_model_config(self.path, "--depth-model")
        self.kind = _resolve_depth_kind(cfg, kind, "--depth-model", self.path)
        tf = _transformers()
        self.model = _load_pretrained(tf.DepthAnythingForDepthEstimation, self.path, "--depth-model", "depth_anything", cfg).to(device)
        self.processor = _image_processor(self.path, "--depth-model")
        self.device, self.input_size = torch.device(device), int(input_size)
        self.patch = int(self.model.config.patch_size if isinstance(self.model.config.patch_size, int) else self.model.config.patch_size[0])

    def _pixels(self, frames: np.ndarray) -> torch.Tensor:
        if self.processor is not None:
            return self.processor(images=list(frames), return_tensors="pt")["pixel_values"]
        h, w = frames.shape[1:3]
        s = self.input_size / min(h, w)  # shorter side -> input_size, both sides multiples of the patch
        size = (max(self.patch, round(h * s / self.patch) * self.patch), max(self.patch, round(w * s / self.patch) * self.patch))
        x = F.interpolate(_to_tensor(frames), size=size, mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
        return _normalise(x, _IMAGENET_MEAN, _IMAGENET_STD)

    @torch.inference_mode()
    def predict(self, frames: np.ndarray) -> np.ndarray:
        h, w = frames.shape[1:3]
        x = self._pixels(frames).to(self.device)  # (B, 3, h', w')
        raw = self.model(pixel_values=x).predicted_depth  # (B, h', w')
        raw = F.interpolate(raw[:, None].float(), size=(h, w), mode="bilinear", align_corners=False)[:, 0].cpu().numpy()
        conv = relative_to_depth if self.kind == "relative" else metric_to_depth
        return np.stack([conv(r) for r in raw])  # (B, H, W)


class FeatureEncoder:
    """SAM image encoder from a local folder: frames (B, H, W, 3) uint8 -> pooled embeddings
    (B, D, r, r) float32 of the part of the padded input that the frame covers."""

    def __init__(self, path: str | os.PathLike, size: int, device: str = "cpu"):
        self.path = Path(path)
        cfg = _read_model_config(self.path, "--sam-model")
        tf = _transformers()
        self.model = _load_pretrained(tf.SamModel, self.path, "--sam-model", "sam", cfg).to(device)
        self.processor = _image_processor(self.path, "--sam-model")
        vc = self.model.config.vision_config
        self.input_size = int(vc.image_size if isinstance(vc.image_size, int) else vc.image_size[0])
        self.channels = int(vc.output_channels)  # D
        self.size, self.device = int(size), torch.device(device)

    def _pixels(self, frames: np.ndarray) -> tuple[torch.Tensor, tuple[int, int]]:
        """(B, 3, S, S) encoder input and the (rows, cols) of it that the frame covers."""
        if self.processor is not None:
            out = self.processor(images=list(frames), return_tensors="pt")
            rh, rw = (int(v) for v in out["reshaped_input_sizes"][0])
            return out["pixel_values"], (rh, rw)
        h, w = frames.shape[1:3]
        s = self.input_size / max(h, w)
        rh, rw = max(1, round(h * s)), max(1, round(w * s))
        x = F.interpolate(_to_tensor(frames), size=(rh, rw), mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)
        x = F.pad(_normalise(x, _IMAGENET_MEAN, _IMAGENET_STD), (0, self.input_size - rw, 0, self.input_size - rh))
        return x, (rh, rw)

    @torch.inference_mode()
    def encode(self, frames: np.ndarray) -> np.ndarray:
        x, (rh, rw) = self._pixels(frames)
        emb = self.model.get_image_embeddings(x.to(self.device)).float()  # (B, D, E, E)
        eh, ew = emb.shape[-2:]
        vh, vw = math.ceil(rh * eh / x.shape[-2]), math.ceil(rw * ew / x.shape[-1])  # grid cells the frame covers
        pooled = F.adaptive_avg_pool2d(emb[:, :, :vh, :vw], self.size)  # (B, D, r, r)
        return pooled.cpu().numpy()


# ---------------------------------------------------------------------------------------------
# Feature reduction


@dataclass
class FeatureReduction:
    """y = components @ (x - mean) / scale per pixel: D encoder channels -> C label channels."""

    mean: np.ndarray  # (D,) float64
    components: np.ndarray  # (C, D) float64, orthonormal rows, decreasing variance
    scale: float
    eigenvalues: np.ndarray  # (C,) variance of each kept component
    total_variance: float
    fit_frames: int

    @classmethod
    def fit(cls, total: np.ndarray, outer: np.ndarray, count: int, channels: int, fit_frames: int) -> FeatureReduction:
        """PCA from accumulated sums: total (D,) = sum x, outer (D, D) = sum x x^T over `count` pixels."""
        if count < 2:
            raise LabelError(f"the feature PCA needs at least 2 pooled pixels, got {count}")
        mean = total / count
        cov = (outer - count * np.outer(mean, mean)) / (count - 1)  # (D, D)
        vals, vecs = np.linalg.eigh((cov + cov.T) / 2)  # ascending
        order = np.argsort(vals)[::-1][:channels]
        comps = vecs[:, order].T  # (C, D)
        flip = np.sign(comps[np.arange(len(comps)), np.abs(comps).argmax(1)])  # largest entry positive
        comps = comps * flip[:, None]
        kept = np.clip(vals[order], 0.0, None)
        scale = float(np.sqrt(kept.mean())) if kept.mean() > 1e-12 else 1.0
        return cls(mean, comps, scale, kept, float(np.clip(vals, 0, None).sum()), int(fit_frames))

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(B, D, r, r) -> (B, C, r, r) float32."""
        y = np.einsum("cd,bdij->bcij", self.components, x - self.mean[None, :, None, None]) / self.scale
        return y.astype(np.float32)

    @property
    def explained(self) -> float:
        return float(self.eigenvalues.sum() / self.total_variance) if self.total_variance > 0 else 1.0

    def save(self, path: Path) -> None:
        tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}.npz")
        try:
            np.savez(tmp, mean=self.mean, components=self.components, scale=np.float64(self.scale), eigenvalues=self.eigenvalues,
                     total_variance=np.float64(self.total_variance), fit_frames=np.int64(self.fit_frames))  # fmt: skip
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()

    @classmethod
    def load(cls, path: Path) -> FeatureReduction:
        try:
            with np.load(path, allow_pickle=False) as z:
                return cls(z["mean"], z["components"], float(z["scale"]), z["eigenvalues"], float(z["total_variance"]), int(z["fit_frames"]))
        except (OSError, KeyError, ValueError) as e:
            raise LabelError(f"{path}: unreadable feature reduction ({e}); relabel with --overwrite") from e


# ---------------------------------------------------------------------------------------------
# Selecting and checking trajectories


def select_trajectories(gnm: GNMRoot, datasets: list[str] | None = None, splits: list[str] | None = None) -> list[tuple[str, str]]:
    """(dataset, trajectory) pairs to label: the trajectories of `splits` (their traj_names.txt), or
    every trajectory folder (with a traj_data.pkl) when `splits` is None; sorted, deduplicated."""
    available = [d for d in gnm.datasets if (gnm.root / d).is_dir()]  # a data config may list more
    names = list(datasets) if datasets else available
    unknown = [d for d in names if not (gnm.root / d).is_dir()]
    if unknown:
        raise LabelError(f"{gnm.root}: no dataset folder {unknown} (datasets here: {available})")
    out: set[tuple[str, str]] = set()
    for ds in names:
        if splits is None:
            for t in (gnm.root / ds).iterdir():
                if t.is_dir() and not t.name.startswith(".") and t.name != DATA_SPLITS_DIR and (t / TRAJ_DATA_FILE).is_file():
                    out.add((ds, t.name))
        else:
            for split in splits:
                out.update((ds, n) for n in gnm.traj_names(ds, split))
    return sorted(out)


def _read_marker(traj_dir: Path) -> dict | None:
    p = traj_dir / MARKER_FILE
    if not p.is_file():
        return None
    try:
        m = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # a marker is written atomically, so this is foreign or damaged: relabel
    return m if isinstance(m, dict) else None


def _complete(traj_dir: Path, n_frames: int, settings_id: str) -> bool:
    m = _read_marker(traj_dir)
    if not m or not m.get("complete") or m.get("settings") != settings_id or m.get("frames") != n_frames:
        return False
    for sub, ext in ((DEPTH_DIR, "png"), (SEMANTIC_FEATURES_DIR, "npy")):
        if not all((traj_dir / sub / f"{i}.{ext}").is_file() for i in (0, n_frames - 1)):
            return False
    return True


def _settings(depth_path: Path, depth_kind: str, sam_path: Path, size: int, channels: int) -> dict:
    """What makes two runs' labels interchangeable (compared with the root's manifest)."""
    return {
        "version": LABELS_VERSION,
        "depth_model_fingerprint": model_fingerprint(depth_path),
        "depth_kind": depth_kind,
        "relative_median_m": RELATIVE_MEDIAN_M if depth_kind == "relative" else None,
        "sam_model_fingerprint": model_fingerprint(sam_path),
        "size": int(size),
        "channels": int(channels),
        "reduction": "pca",
    }


def _settings_id(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------
# Writing one trajectory


def _write_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise LabelError(f"{path}: PNG encoding failed")
    path.write_bytes(buf.tobytes())


def _place(tmp_sub: Path, final: Path) -> None:
    """Rename a finished folder into place, swapping out (then removing) an old one."""
    old = None
    if final.exists():
        old = final.with_name(f"{TMP_PREFIX}old-{final.name}-{uuid.uuid4().hex[:8]}")
        os.replace(final, old)
    os.replace(tmp_sub, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _clean_stale(traj_dir: Path) -> None:
    for p in traj_dir.glob(f"{TMP_PREFIX}*"):  # left by a killed run (an exception cleans up itself)
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def label_trajectory(traj_dir: Path, frames: tuple[Path, ...], depth: DepthLabeller | None, encoder: FeatureEncoder,
                     reduction: FeatureReduction, settings_id: str, depth_kind: str, batch: int, bar=None,
                     odometry: tuple[np.ndarray, np.ndarray] | None = None, hfov_deg: float = 90.0) -> None:  # fmt: skip
    """Label every frame of one trajectory; `depth` None keeps its existing depth/ folder. Relative
    depth is given the metric scale of `odometry` (position (T, 2), yaw (T,)), see
    `odometry_depth_scale`, when it is passed."""
    _clean_stale(traj_dir)
    tmp = traj_dir / f"{TMP_PREFIX}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    (tmp / SEMANTIC_FEATURES_DIR).mkdir(parents=True)
    if depth is not None:
        (tmp / DEPTH_DIR).mkdir()
    scale_later = depth is not None and depth_kind == "relative" and odometry is not None
    kept: list[np.ndarray] = []
    kept_frames: list[np.ndarray] = []
    scale = None
    try:
        for start in range(0, len(frames), batch):
            idx = range(start, min(start + batch, len(frames)))
            imgs = [read_frame(frames[i]) for i in idx]
            if any(im.shape != imgs[0].shape for im in imgs):
                raise GNMFormatError(f"{traj_dir}: frames {idx.start}..{idx.stop - 1} differ in size")
            x = np.stack(imgs)  # (B, H, W, 3)
            if depth is not None:
                for i, d in zip(idx, depth.predict(x)):
                    if scale_later:
                        kept.append(d.astype(np.float32))
                        kept_frames.append(imgs[i - idx.start])
                    else:
                        _write_png(tmp / DEPTH_DIR / f"{i}.png", depth_to_png(d))
            feats = reduction.apply(encoder.encode(x))  # (B, C, r, r)
            for i, f in zip(idx, feats):
                np.save(tmp / SEMANTIC_FEATURES_DIR / f"{i}.npy", np.clip(f, -65000, 65000).astype(np.float16), allow_pickle=False)
            if bar is not None:
                bar.update(len(idx))
        if scale_later:
            scale = odometry_depth_scale(np.stack(kept_frames), np.stack(kept), odometry[0], odometry[1], hfov_deg)
            for i, d in enumerate(kept):
                _write_png(tmp / DEPTH_DIR / f"{i}.png", depth_to_png(d * (scale if scale is not None else 1.0)))
        marker = {"version": LABELS_VERSION, "settings": settings_id, "frames": len(frames),
                  "depth": "pseudo" if depth is not None else "kept", "depth_kind": depth_kind if depth is not None else "existing"}  # fmt: skip
        if scale_later:
            marker["depth_scale_from_odometry"] = scale  # None: the robot never moved enough to measure it
        # Announce the swap first: a run killed between the renames below leaves a marker saying
        # depth/ is ours (so the next run replaces it) and not complete (so it relabels).
        atomic_write_text(traj_dir / MARKER_FILE, json.dumps({**marker, "complete": False}, indent=1, sort_keys=True) + "\n")
        _place(tmp / SEMANTIC_FEATURES_DIR, traj_dir / SEMANTIC_FEATURES_DIR)
        if depth is not None:
            _place(tmp / DEPTH_DIR, traj_dir / DEPTH_DIR)
        atomic_write_text(traj_dir / MARKER_FILE, json.dumps({**marker, "complete": True}, indent=1, sort_keys=True) + "\n")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _owns_depth(traj_dir: Path) -> bool:
    """Whether traj_dir/depth, if any, was written by navwm-label (then it may be replaced)."""
    m = _read_marker(traj_dir)
    return bool(m) and m.get("depth") == "pseudo"


# ---------------------------------------------------------------------------------------------
# The whole root


def fit_reduction(frames: list[Path], encoder: FeatureEncoder, channels: int, max_frames: int, batch: int) -> FeatureReduction:
    """PCA of the pooled encoder features of up to `max_frames` of `frames`, spread evenly."""
    if not frames:
        raise LabelError("no frame to fit the feature reduction on")
    pick = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
    d = encoder.channels
    total, outer, count = np.zeros(d), np.zeros((d, d)), 0
    group: list[np.ndarray] = []

    def flush():
        nonlocal total, outer, count
        if group:
            v = encoder.encode(np.stack(group)).astype(np.float64).transpose(0, 2, 3, 1).reshape(-1, d)  # (B r r, D)
            total, outer, count = total + v.sum(0), outer + v.T @ v, count + len(v)
            group.clear()

    for i in tqdm(pick, desc="labels: fitting feature PCA", unit="frame", dynamic_ncols=True):
        img = read_frame(frames[i])
        if group and (img.shape != group[0].shape or len(group) >= batch):
            flush()
        group.append(img)
    flush()
    return FeatureReduction.fit(total, outer, count, channels, len(pick))


def label_root(root: str | os.PathLike, depth_model: str | os.PathLike, sam_model: str | os.PathLike, size: int,
               channels: int = DEFAULT_FEATURE_CHANNELS, datasets: list[str] | None = None, splits: list[str] | None = None,
               device: str = "cpu", batch: int = 8, depth_kind: str = "auto", depth_input: int = 518, pca_frames: int = 512,
               replace_depth: bool = False, overwrite: bool = False, progress: bool = True, metric_scale: str = "odometry",
               hfov_deg: float = 90.0) -> dict:  # fmt: skip
    """Label the selected trajectories of a GNM root; returns {"labelled": n, "skipped": n, "manifest": path}."""
    if metric_scale not in ("odometry", "none"):
        raise LabelError(f"--metric-scale must be 'odometry' or 'none', got {metric_scale!r}")
    if size < 1 or channels < 1 or batch < 1 or pca_frames < 1:
        raise LabelError(f"--size, --channels, --batch and --pca-frames must be >= 1, got {size}, {channels}, {batch}, {pca_frames}")
    gnm = GNMRoot(root)
    depth_path, sam_path = Path(depth_model), Path(sam_model)
    dcfg = _read_model_config(depth_path, "--depth-model")
    scfg = _read_model_config(sam_path, "--sam-model")
    _check_type(dcfg, "depth_anything", "--depth-model", depth_path)
    _check_type(scfg, "sam", "--sam-model", sam_path)
    kind = _resolve_depth_kind(dcfg, depth_kind, "--depth-model", depth_path)
    enc_channels = int((scfg.get("vision_config") or {}).get("output_channels", 256))
    if channels > enc_channels:
        raise LabelError(f"--channels {channels}: the SAM encoder of {sam_path} has only {enc_channels} channels")
    settings = _settings(depth_path, kind, sam_path, size, channels)
    sid = _settings_id(settings)
    man_path, pca_path = gnm.root / MANIFEST_FILE, gnm.root / PCA_FILE
    if man_path.is_file() and not overwrite:
        try:
            old = json.loads(man_path.read_text())["settings"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise LabelError(f"{man_path}: unreadable labels manifest ({e}); relabel with --overwrite") from e
        diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
        if diff:
            raise LabelError(f"{man_path}: the labels here were made with other settings ({', '.join(f'{k}: {old.get(k)!r} -> {settings.get(k)!r}' for k in diff)}); "
                             "pass --overwrite to relabel every trajectory")  # fmt: skip
        if not pca_path.is_file():
            raise LabelError(f"{pca_path}: missing (the labels of {gnm.root} were made with it); relabel with --overwrite")

    selected = select_trajectories(gnm, datasets, splits)
    if not selected:
        raise LabelError(f"{gnm.root}: no trajectory selected (datasets {datasets or gnm.datasets}, splits {splits or 'all'})")
    trajs = {(ds, n): gnm.load_trajectory(ds, n) for ds, n in selected}
    todo = [k for k in selected if overwrite or not _complete(trajs[k].directory, len(trajs[k]), sid)
            or (replace_depth and not _owns_depth(trajs[k].directory))]
    result = {"labelled": len(todo), "skipped": len(selected) - len(todo), "manifest": str(man_path)}
    if not todo:
        return result  # nothing to do: the models are not even loaded

    enc = FeatureEncoder(sam_path, size, device)
    need_depth = [k for k in todo if replace_depth or not (trajs[k].directory / DEPTH_DIR).is_dir() or _owns_depth(trajs[k].directory)]
    dl = DepthLabeller(depth_path, device, kind, depth_input) if need_depth else None
    if overwrite or not pca_path.is_file():
        reduction = fit_reduction([f for k in selected for f in trajs[k].frames], enc, channels, pca_frames, batch)
        reduction.save(pca_path)
    else:
        reduction = FeatureReduction.load(pca_path)
        if reduction.components.shape != (channels, enc.channels):
            raise LabelError(f"{pca_path}: reduction {reduction.components.shape} does not map {enc.channels} -> {channels} channels; relabel with --overwrite")
    manifest = {
        "settings": settings,
        "settings_id": sid,
        "depth": {"model": str(depth_path.resolve()), "kind": kind,
                  "stored_as": "uint16 millimetres, 0 = invalid; " + ("metres" if kind == "metric" else f"pseudo-metres 1/d, frame median {RELATIVE_MEDIAN_M} m"
                                                                        + (", times the trajectory's odometry scale (marker: depth_scale_from_odometry)" if metric_scale == "odometry" else ""))},
        "semantic": {"model": str(sam_path.resolve()), "encoder_channels": enc.channels, "size": size, "channels": channels,
                     "reduction": {"kind": "pca", "file": PCA_FILE, "fit_frames": reduction.fit_frames, "explained_variance": round(reduction.explained, 4)}},
    }  # fmt: skip
    atomic_write_text(man_path, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    need = set(need_depth)
    total = sum(len(trajs[k]) for k in todo)
    with tqdm(total=total, desc="labels", unit="frame", dynamic_ncols=True, disable=not progress) as bar:
        for k in todo:
            tr = trajs[k]
            bar.set_postfix_str(f"{k[0]}/{k[1]}", refresh=False)
            odo = (tr.position, tr.yaw) if metric_scale == "odometry" else None
            label_trajectory(tr.directory, tr.frames, dl if k in need else None, enc, reduction, sid, kind, batch, bar, odo, hfov_deg)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="navwm-label", description="Write Depth Anything V2 depth and SAM feature pseudo-labels "
                                "beside the frames of a GNM root, from local model folders (nothing is downloaded).")  # fmt: skip
    p.add_argument("--data", required=True, help="GNM root (<root>/<dataset>/<traj>/{i}.jpg, traj_data.pkl)")
    p.add_argument("--depth-model", required=True, help="local folder of a Depth Anything (V2) transformers checkpoint")
    p.add_argument("--sam-model", required=True, help="local folder of a SAM transformers checkpoint (its image encoder is used)")
    p.add_argument("--datasets", nargs="*", default=None, help="only these datasets of the root (default: all)")
    p.add_argument("--splits", nargs="*", default=None, help="only the trajectories of these splits (default: every trajectory folder)")
    p.add_argument("--preset", default="default", help="model preset whose world-reasoning map size r the features are pooled to")
    p.add_argument("--size", type=int, default=None, help="feature map side r (overrides --preset)")
    p.add_argument("--channels", type=int, default=DEFAULT_FEATURE_CHANNELS, help="C: PCA channels = the model's reasoning.semantic_channels")
    p.add_argument("--depth-kind", default="auto", choices=DEPTH_KINDS, help="relative (inverse depth) or metric head; auto reads the checkpoint config")
    p.add_argument("--metric-scale", default="odometry", choices=("odometry", "none"),
                   help="relative depth: scale each trajectory by its odometry (the warp of frame t by s * depth to frame t+2's "
                        "recorded pose best explains frame t+2), so the world model's geometric prior moves pixels by metres")
    p.add_argument("--hfov", type=float, default=90.0, help="horizontal field of view of the robot camera, degrees (for --metric-scale)")
    p.add_argument("--depth-input", type=int, default=518, help="Depth Anything input shorter side without a preprocessor config")
    p.add_argument("--pca-frames", type=int, default=512, help="frames the feature PCA is fitted on (once per root)")
    p.add_argument("--replace-depth", action="store_true", help="also replace depth/ folders that navwm-label did not write")
    p.add_argument("--overwrite", action="store_true", help="relabel every selected trajectory and refit the PCA")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    p.add_argument("--batch", type=int, default=8, help="frames per forward pass")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    a = p.parse_args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    size = a.size
    if size is None:
        from navwm.model.config import preset

        try:
            size = preset(a.preset).reasoning_size
        except ValueError as e:
            p.error(str(e))
    try:
        out = label_root(a.data, a.depth_model, a.sam_model, size, a.channels, a.datasets, a.splits, a.device, a.batch,
                         a.depth_kind, a.depth_input, a.pca_frames, a.replace_depth, a.overwrite, metric_scale=a.metric_scale, hfov_deg=a.hfov)  # fmt: skip
    except (LabelError, GNMFormatError) as e:
        print(f"navwm-label: error: {e}", file=sys.stderr)
        return 2
    print(f"navwm-label: labelled {out['labelled']} trajectories, {out['skipped']} already done ({out['manifest']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
