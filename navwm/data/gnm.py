"""The GNM / visualnav-transformer on-disk format: safe reader and atomic writer (DESIGN.md section 2).

Layout (what NoMaD, NWM and UniWM read; our benchmark adds folders those loaders ignore):

    <root>/<dataset>/<traj>/0.jpg ... (T-1).jpg     RGB frames, no zero padding
    <root>/<dataset>/<traj>/traj_data.pkl            {"position": (T, 2) m, "yaw": (T,) or (T, 1) rad}
    <root>/<dataset>/<traj>/depth/{i}.png            ours: uint16 millimetres, 0 = invalid
    <root>/<dataset>/<traj>/semantic/{i}.png         ours: uint8 class ids (navwm.constants)
    <root>/<dataset>/<traj>/meta.json                ours: scene {family, seed}, camera, version
    <root>/<dataset>/<traj>/semantic_features/{i}.npy  ours: float16 (C, r, r) pseudo-label features
    <root>/<dataset>/<traj>/labels.json              ours: what navwm-label wrote (navwm.data.labels)
    <splits>/<dataset>/{train,test}/traj_names.txt   one trajectory name per line
    <root>/data_config.yaml                          <dataset>: {metric_waypoint_spacing: m/frame}

`traj_data.pkl` is a pickle, so it is never read with plain `pickle.load`: `safe_load_pickle`
allows only the globals numpy needs to rebuild arrays, scalars and dtypes.

Writes are crash-safe: a trajectory is written into a temporary sibling folder and renamed into
place with `os.replace`; text / YAML files are written to a temporary file and renamed.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import stat
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from navwm.constants import DEPTH_PNG_SCALE
from navwm.data import safepickle

SPLITS = ("train", "test")
DATA_SPLITS_DIR = "data_splits"
DATA_CONFIG_FILE = "data_config.yaml"
TRAJ_DATA_FILE = "traj_data.pkl"
META_FILE = "meta.json"
EXPERT_FILE = "expert.npz"  # ours: the privileged expert's next poses from every frame (navwm.data.generate)
SEMANTIC_FEATURES_DIR = "semantic_features"  # navwm-label's SAM feature maps (navwm.data.labels)
JPEG_QUALITY = 95
_DEPTH_MAX_MM = np.iinfo(np.uint16).max


class GNMFormatError(ValueError):
    """A file of a GNM folder is missing, truncated or has the wrong content; names the file."""


# Positions and yaws of one trajectory: far above any recorded run (4 Hz for 28 days), far below a memory bomb.
MAX_TRAJ_VALUES = 20_000_000


class UnsafePickleError(GNMFormatError):
    """A pickle asked for a global outside the numpy allow-list; names the file and the global."""


# ---------------------------------------------------------------------------------------------
# Safe pickle loading


def safe_load_pickle(path: str | os.PathLike) -> Any:
    """Load a pickle that may hold only dicts, lists, tuples, str/number scalars and numpy data.

    Read by `navwm.data.safepickle` (an opcode interpreter that never runs pickle's own loader, so
    no forged dtype, global or allocation can reach numpy). Raises UnsafePickleError (naming the
    file and what was refused) for anything else, and GNMFormatError for a missing, truncated,
    corrupt or oversized file.
    """
    path = str(path)
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):  # a named pipe or a device would block the reader (or never end)
            raise GNMFormatError(f"{path}: not a regular file")
        if st.st_size > safepickle.MAX_FILE_BYTES:
            raise GNMFormatError(f"{path}: {st.st_size} bytes is too large for a trajectory pickle (limit {safepickle.MAX_FILE_BYTES})")
        with open(path, "rb") as f:
            data = f.read(safepickle.MAX_FILE_BYTES + 1)
    except OSError as e:
        raise GNMFormatError(f"{path}: cannot read pickle ({e.strerror or e})") from e
    try:
        return safepickle.loads(data, path)
    except safepickle.RefusedPickleError as e:
        raise UnsafePickleError(str(e)) from e
    except safepickle.SafePickleError as e:
        raise GNMFormatError(str(e)) from e


# ---------------------------------------------------------------------------------------------
# Reading


@dataclass(frozen=True)
class TrajData:
    position: np.ndarray  # (T, 2) float64 metres
    yaw: np.ndarray  # (T,) float64 radians

    def __len__(self) -> int:
        return len(self.position)


def parse_traj_data(obj: Any, path: str) -> TrajData:
    """Validate the content of a traj_data.pkl: keys, shapes ((T, 2) and (T,) / (T, 1)), finiteness."""
    if not isinstance(obj, dict):
        raise GNMFormatError(f"{path}: expected a dict with 'position' and 'yaw', got {type(obj).__name__}")
    missing = [k for k in ("position", "yaw") if k not in obj]
    if missing:
        raise GNMFormatError(f"{path}: missing key(s) {missing}; found {sorted(map(str, obj))}")
    for key in ("position", "yaw"):
        if not isinstance(obj[key], (np.ndarray, list, tuple)) or (isinstance(obj[key], np.ndarray) and obj[key].dtype.kind not in "biuf"):
            raise GNMFormatError(f"{path}: '{key}' must be a real numeric array or list, got {type(obj[key]).__name__}")
        try:
            safepickle.count_elements(obj[key], MAX_TRAJ_VALUES)
        except safepickle.SafePickleError as e:
            raise GNMFormatError(f"{path}: '{key}' is not a trajectory-sized array ({e})") from e
    try:
        pos = np.asarray(obj["position"], dtype=np.float64)
        yaw = np.asarray(obj["yaw"], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise GNMFormatError(f"{path}: 'position' / 'yaw' are not numeric arrays ({e})") from e
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise GNMFormatError(f"{path}: 'position' must have shape (T, 2), got {pos.shape}")
    if yaw.ndim == 2 and yaw.shape[1] == 1:
        yaw = yaw[:, 0]  # upstream processing stores (T, 1) for some datasets
    if yaw.ndim != 1 or len(yaw) != len(pos):
        raise GNMFormatError(f"{path}: 'yaw' must have shape ({len(pos)},) or ({len(pos)}, 1), got {np.shape(obj['yaw'])}")
    if len(pos) == 0:
        raise GNMFormatError(f"{path}: empty trajectory")
    if not (np.isfinite(pos).all() and np.isfinite(yaw).all()):
        raise GNMFormatError(f"{path}: 'position' / 'yaw' contain NaN or inf")
    return TrajData(position=np.ascontiguousarray(pos), yaw=np.ascontiguousarray(yaw))


def read_traj_data(traj_dir: str | os.PathLike) -> TrajData:
    """Read and validate `<traj_dir>/traj_data.pkl`."""
    path = os.path.join(os.fspath(traj_dir), TRAJ_DATA_FILE)
    return parse_traj_data(safe_load_pickle(path), path)


def read_frame(path: str | os.PathLike) -> np.ndarray:
    """An RGB frame (H, W, 3) uint8; raises GNMFormatError naming a missing / unreadable file."""
    img = cv2.imread(os.fspath(path), cv2.IMREAD_COLOR)
    if img is None:
        raise GNMFormatError(f"{os.fspath(path)}: missing or unreadable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """A depth map (H, W) float32 metres from a uint16 millimetre PNG; 0 = invalid."""
    img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise GNMFormatError(f"{os.fspath(path)}: missing or unreadable depth PNG")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise GNMFormatError(f"{os.fspath(path)}: depth PNG must be single-channel uint16, got {img.dtype} {img.shape}")
    return img.astype(np.float32) / np.float32(DEPTH_PNG_SCALE)


def read_semantic(path: str | os.PathLike) -> np.ndarray:
    """A semantic map (H, W) uint8 of class ids."""
    img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise GNMFormatError(f"{os.fspath(path)}: missing or unreadable semantic PNG")
    if img.dtype != np.uint8 or img.ndim != 2:
        raise GNMFormatError(f"{os.fspath(path)}: semantic PNG must be single-channel uint8, got {img.dtype} {img.shape}")
    return img


def read_semantic_features(path: str | os.PathLike) -> np.ndarray:
    """A semantic feature map (C, r, r) float32 from a float16 .npy (navwm-label); no pickles."""
    path = os.fspath(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise GNMFormatError(f"{path}: missing or unreadable semantic feature map ({e})") from e
    if arr.dtype != np.float16 or arr.ndim != 3 or arr.shape[1] != arr.shape[2]:
        raise GNMFormatError(f"{path}: semantic features must be float16 (C, r, r), got {arr.dtype} {arr.shape}")
    return arr.astype(np.float32)


@dataclass(frozen=True)
class Trajectory:
    """One trajectory of a GNM root: poses and the paths of its per-frame files."""

    dataset: str
    name: str
    directory: Path
    position: np.ndarray  # (T, 2) float64 metres
    yaw: np.ndarray  # (T,) float64 radians
    frames: tuple[Path, ...]  # T RGB frame paths
    depth: tuple[Path, ...] | None  # T depth PNG paths, None for upstream folders
    semantic: tuple[Path, ...] | None  # T semantic PNG paths, None for upstream folders
    meta: dict | None  # meta.json content, None for upstream folders
    semantic_features: tuple[Path, ...] | None = None  # T feature-map paths (navwm-label), else None

    def __len__(self) -> int:
        return len(self.position)


def load_trajectory_dir(directory: str | os.PathLike, dataset: str = "", name: str | None = None) -> Trajectory:
    """Read one trajectory folder; frames must exist for every pose (checked once here)."""
    d = Path(directory)
    traj = read_traj_data(d)
    t = len(traj)
    frames = tuple(d / f"{i}.jpg" for i in range(t))
    for p in (frames[0], frames[-1]):
        if not p.is_file():
            raise GNMFormatError(f"{p}: missing image (traj_data.pkl of {d} has {t} poses)")

    def optional(sub: str, ext: str) -> tuple[Path, ...] | None:
        if not (d / sub).is_dir():
            return None
        paths = tuple(d / sub / f"{i}.{ext}" for i in range(t))
        for p in (paths[0], paths[-1]):
            if not p.is_file():
                raise GNMFormatError(f"{p}: missing {sub} image ({d} has {t} poses)")
        return paths

    meta = None
    if (d / META_FILE).is_file():
        try:
            meta = json.loads((d / META_FILE).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise GNMFormatError(f"{d / META_FILE}: unreadable meta.json ({e})") from e
    return Trajectory(dataset=dataset, name=name if name is not None else d.name, directory=d,
                      position=traj.position, yaw=traj.yaw, frames=frames,
                      depth=optional("depth", "png"), semantic=optional("semantic", "png"), meta=meta,
                      semantic_features=optional(SEMANTIC_FEATURES_DIR, "npy"))  # fmt: skip


def read_expert_poses(traj_dir: str | os.PathLike, length: int) -> np.ndarray | None:
    """The expert poses (T, H, 3) float64 world x, y, yaw of a trajectory folder's expert.npz (the
    privileged expert's next H poses from each recorded pose), None when the folder has none."""
    path = Path(traj_dir) / EXPERT_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            poses = np.asarray(z["poses"], np.float64)
    except (OSError, ValueError, KeyError) as e:
        raise GNMFormatError(f"{path}: unreadable expert labels ({e})") from e
    if poses.ndim != 3 or poses.shape[0] != length or poses.shape[2] != 3 or not np.isfinite(poses).all():
        raise GNMFormatError(f"{path}: expert poses must be finite ({length}, H, 3) for the folder's {length} frames, got {poses.shape}")
    return poses


def read_data_config(path: str | os.PathLike) -> dict[str, dict]:
    """Datasets of a data_config.yaml: entries that are mappings with `metric_waypoint_spacing`.

    Upstream files also hold non-dataset keys (e.g. `action_stats`); those are left out."""
    path = os.fspath(path)
    try:
        with open(path) as f:
            cfg = yaml.safe_load(f)
    except OSError as e:
        raise GNMFormatError(f"{path}: cannot read data config ({e.strerror or e})") from e
    except yaml.YAMLError as e:
        raise GNMFormatError(f"{path}: invalid YAML ({e})") from e
    if cfg is None:
        return {}
    if not isinstance(cfg, dict):
        raise GNMFormatError(f"{path}: expected a mapping of dataset -> settings, got {type(cfg).__name__}")
    out = {}
    for name, entry in cfg.items():
        if isinstance(entry, dict) and "metric_waypoint_spacing" in entry:
            s = entry["metric_waypoint_spacing"]
            if isinstance(s, bool) or not isinstance(s, (int, float)) or not np.isfinite(s) or s <= 0:
                raise GNMFormatError(f"{path}: {name}.metric_waypoint_spacing must be a positive number, got {s!r}")
            out[str(name)] = dict(entry)
    return out


class GNMRoot:
    """Read access to a GNM root (ours or upstream).

    `splits_dir` defaults to `<root>/data_splits`, `data_config` to `<root>/data_config.yaml`.
    Datasets are those of the data config when it exists, else the folders of `root` that hold
    trajectories.
    """

    def __init__(self, root: str | os.PathLike, splits_dir: str | os.PathLike | None = None,
                 data_config: str | os.PathLike | None = None):  # fmt: skip
        self.root = Path(root)
        if not self.root.is_dir():
            raise GNMFormatError(f"{self.root}: GNM root folder does not exist")
        self.splits_dir = Path(splits_dir) if splits_dir is not None else self.root / DATA_SPLITS_DIR
        self.data_config_path = Path(data_config) if data_config is not None else self.root / DATA_CONFIG_FILE
        if data_config is not None and not self.data_config_path.is_file():
            raise GNMFormatError(f"{self.data_config_path}: data config not found")
        self.config = read_data_config(self.data_config_path) if self.data_config_path.is_file() else {}

    @property
    def datasets(self) -> list[str]:
        if self.config:
            return sorted(self.config)
        names = []
        for d in sorted(self.root.iterdir()):
            if d.is_dir() and d.name != DATA_SPLITS_DIR and not d.name.startswith((".", "_")):
                if any((t / TRAJ_DATA_FILE).is_file() for t in d.iterdir() if t.is_dir()):
                    names.append(d.name)
        return names

    def spacing(self, dataset: str) -> float:
        """metric_waypoint_spacing (metres per frame) of `dataset` from the data config."""
        if dataset not in self.config:
            raise GNMFormatError(
                f"{self.data_config_path}: no metric_waypoint_spacing for dataset '{dataset}' "
                f"(configured: {sorted(self.config)})"
            )
        return float(self.config[dataset]["metric_waypoint_spacing"])

    def traj_names(self, dataset: str, split: str) -> list[str]:
        """Names listed in `<splits>/<dataset>/<split>/traj_names.txt` (blank lines ignored)."""
        path = self.splits_dir / dataset / split / "traj_names.txt"
        try:
            lines = path.read_text().splitlines()
        except OSError as e:
            raise GNMFormatError(f"{path}: cannot read split file ({e.strerror or e})") from e
        return [ln.strip() for ln in lines if ln.strip()]

    def traj_dir(self, dataset: str, name: str) -> Path:
        return self.root / dataset / name

    def load_trajectory(self, dataset: str, name: str) -> Trajectory:
        return load_trajectory_dir(self.traj_dir(dataset, name), dataset=dataset, name=name)

    read_frame = staticmethod(read_frame)
    read_depth = staticmethod(read_depth)
    read_semantic = staticmethod(read_semantic)
    read_semantic_features = staticmethod(read_semantic_features)


# ---------------------------------------------------------------------------------------------
# Writing


def _tmp_sibling(path: Path) -> Path:
    # Hidden and unique, so readers never take it for a trajectory and concurrent writers of
    # different trajectories never collide.
    return path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` through a temporary file + os.replace."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(path)
    try:
        with open(tmp, "w", newline="\n") as f:
            f.write(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _imwrite(path: Path, img: np.ndarray, params: list[int] | None = None) -> None:
    ok, buf = cv2.imencode(path.suffix, img, params or [])
    if not ok:
        raise GNMFormatError(f"{path}: image encoding failed")
    path.write_bytes(buf.tobytes())


def depth_to_png(depth: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> uint16 millimetres, 0 (and non-finite / negative) = invalid, clipped."""
    d = np.asarray(depth, dtype=np.float64)
    mm = np.where(np.isfinite(d) & (d > 0), np.rint(d * DEPTH_PNG_SCALE), 0.0)
    return np.clip(mm, 0, _DEPTH_MAX_MM).astype(np.uint16)


def write_trajectory(root: str | os.PathLike, dataset: str, traj_name: str, rgb: np.ndarray,
                     position: np.ndarray, yaw: np.ndarray, depth: np.ndarray | None = None,
                     semantic: np.ndarray | None = None, meta: dict | None = None) -> Path:  # fmt: skip
    """Write one trajectory atomically; returns its final folder `<root>/<dataset>/<traj_name>`.

    rgb (T, H, W, 3) uint8, position (T, 2), yaw (T,), depth (T, H, W) metres, semantic
    (T, H, W) uint8. An existing folder of the same name is replaced.
    """
    rgb = np.asarray(rgb)
    t = len(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"write_trajectory({traj_name}): rgb must be (T, H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    pos = np.asarray(position, dtype=np.float64)
    yw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    if pos.shape != (t, 2) or yw.shape != (t,):
        raise ValueError(f"write_trajectory({traj_name}): position {pos.shape} / yaw {yw.shape} do not match {t} frames")
    if not (np.isfinite(pos).all() and np.isfinite(yw).all()):
        raise ValueError(f"write_trajectory({traj_name}): position / yaw contain NaN or inf")
    hw = rgb.shape[1:3]
    if depth is not None and np.shape(depth) != (t, *hw):
        raise ValueError(f"write_trajectory({traj_name}): depth {np.shape(depth)} must be {(t, *hw)}")
    if semantic is not None and (np.shape(semantic) != (t, *hw) or np.asarray(semantic).dtype != np.uint8):
        raise ValueError(f"write_trajectory({traj_name}): semantic must be {(t, *hw)} uint8")
    if not traj_name or "/" in traj_name or traj_name.startswith("."):
        raise ValueError(f"write_trajectory: bad trajectory name {traj_name!r}")

    final = Path(root) / dataset / traj_name
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(final)
    tmp.mkdir()
    try:
        jpeg = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
        for i in range(t):
            _imwrite(tmp / f"{i}.jpg", cv2.cvtColor(rgb[i], cv2.COLOR_RGB2BGR), jpeg)
        if depth is not None:
            (tmp / "depth").mkdir()
            for i in range(t):
                _imwrite(tmp / "depth" / f"{i}.png", depth_to_png(depth[i]))
        if semantic is not None:
            (tmp / "semantic").mkdir()
            for i in range(t):
                _imwrite(tmp / "semantic" / f"{i}.png", np.ascontiguousarray(semantic[i]))
        with open(tmp / TRAJ_DATA_FILE, "wb") as f:
            pickle.dump({"position": pos, "yaw": yw}, f, protocol=4)
        if meta is not None:
            (tmp / META_FILE).write_text(json.dumps(meta, sort_keys=True, indent=1) + "\n")
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return final


def write_splits(root: str | os.PathLike, dataset: str, train_names: list[str], test_names: list[str],
                 splits_dir: str | os.PathLike | None = None) -> None:  # fmt: skip
    """Write `<splits>/<dataset>/{train,test}/traj_names.txt` (splits defaults to <root>/data_splits)."""
    base = Path(splits_dir) if splits_dir is not None else Path(root) / DATA_SPLITS_DIR
    overlap = sorted(set(train_names) & set(test_names))
    if overlap:
        raise ValueError(f"write_splits({dataset}): trajectories in both train and test: {overlap[:5]}")
    for split, names in (("train", train_names), ("test", test_names)):
        atomic_write_text(base / dataset / split / "traj_names.txt", "".join(f"{n}\n" for n in names))


def write_data_config(root: str | os.PathLike, entries: dict[str, dict]) -> Path:
    """Merge `entries` ({dataset: {"metric_waypoint_spacing": s, ...}}) into <root>/data_config.yaml."""
    path = Path(root) / DATA_CONFIG_FILE
    cfg: dict = {}
    if path.is_file():
        with open(path) as f:
            loaded = yaml.safe_load(f)
        if loaded is not None and not isinstance(loaded, dict):
            raise GNMFormatError(f"{path}: expected a mapping, cannot merge into it")
        cfg = dict(loaded or {})
    for name, entry in entries.items():
        s = entry.get("metric_waypoint_spacing")
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not np.isfinite(s) or s <= 0:
            raise ValueError(f"write_data_config: {name}.metric_waypoint_spacing must be a positive number, got {s!r}")
        cfg[name] = {**(cfg.get(name) or {}), **{k: (float(v) if isinstance(v, (np.floating,)) else v)
                                                    for k, v in entry.items()}}  # fmt: skip
    atomic_write_text(path, yaml.safe_dump(cfg, sort_keys=True, default_flow_style=False))
    return path
