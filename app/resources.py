"""Server-wide, thread-safe resources shared by every browser tab (DESIGN.md section 1).

    Resources.model(path)        a `ModelEntry` per checkpoint folder (the checkpoint picker's, or
                                 `--checkpoint` by default): the NavWM `Predictor`, loaded once at the
                                 app's precision; a missing or mismatched checkpoint becomes
                                 `ModelUnavailable` with the reason, and the app keeps serving the
                                 data views. `Resources.predictor()` etc. are the default entry's
    Resources.root(path)         a `GNMRoot` per data folder (benchmark or any GNM folder); a folder
                                 that holds trajectories directly (`recon/<traj>/traj_data.pkl`) is
                                 opened as the one dataset of its parent (`resolve_data_folder`)
    Resources.datasets(path)     the datasets shown for that folder
    Resources.spacing(path, ds)  metres per waypoint unit: the folder's data_config.yaml, else the
                                 published spacing of a known upstream dataset (UPSTREAM_SPACINGS)
    Resources.trajectory(...)    a loaded `Trajectory` (poses + file paths), cached
    Resources.frame/depth/semantic/semantic_features(path)   decoded images / feature maps, LRU-cached
    Resources.world(family, seed)          a benchmark scene: `Scene`, `Renderer` (for goal clicks,
                                 closed-loop frames and the "real" teleop view) and the display mesh
    Capabilities.of(predictor)   what a checkpoint can do (anchor codebook, world model, reasoning,
                                 proposals), so the app switches off what a baseline lacks

Real robot data (RECON, SCAND, ... processed by the upstream GNM scripts) has frames and poses but
no scene reference, depth or semantics: `scene_ref` is None for it and the app draws a ground plane
instead of the scene mesh (app/session.py says which simulator-only features are off and why).

Torch inference is serialised by `model_lock`, a FIFO lock (app/scheduling.py): tabs share one
model, two concurrent forward passes on 2 CPU cores would only slow each other down, and in arrival
order no tab can keep the model from another. Every file read goes through app/safeio.py (regular
files only, size-capped, with a timeout on its own thread), and what files hold is checked by
app/validate.py (meta.json that is not an object, absurd cameras); `Resources.model_warnings` says
what is off in a checkpoint that still loads (anchors.json, normalization.json, config sections).
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from app import safeio
from app.scheduling import FairLock, install_cancel_hooks
from app.validate import camera_of_meta, checkpoint_warnings, config_section_warnings, meta_dict
from navwm.data.gnm import (META_FILE, TRAJ_DATA_FILE, GNMFormatError, GNMRoot, Trajectory, read_depth, read_frame,
                            read_semantic, read_semantic_features)  # fmt: skip
from navwm.render import CameraIntrinsics, Renderer
from navwm.scenes import build_scene, display_mesh
from navwm.scenes.scene import Scene


# metric_waypoint_spacing (metres per frame at 4 Hz) of the upstream datasets (DESIGN.md section 2),
# used when a folder has no data_config.yaml entry for them; any other dataset needs one.
UPSTREAM_SPACINGS = {"recon": 0.25, "scand": 0.38, "go_stanford": 0.12, "sacson": 0.255, "tartan_drive": 0.72}


class ModelUnavailable(RuntimeError):
    """No usable NavWM checkpoint; the message says which folder and why."""


@dataclass(frozen=True)
class Capabilities:
    """What a loaded checkpoint can do; baselines (navwm-train --baseline / --head / --no-*) lack parts.

    proposals     a trajectory head (candidate trajectories + probabilities)
    anchors       an anchor codebook (only the paper's anchor head has one)
    world_model   the CDiT: imagined frames, foresight scorers other than "intent", CEM, imagined
                  rollouts and teleop
    reasoning     the depth / semantics head; `semantic_mode` "classes" or "features"
    goal_head     a goal estimate (the goal head, the goal reader or the critic's pose head; issue 14) the "goal" scorer steers by
    foresight     the critic and the foresight weights the shipped planner's "foresight" scorer needs (what
                  scripts/eval-report's rollouts use): the Plan tab's default scorer then
    """

    head: str
    proposals: bool
    anchors: bool
    world_model: bool
    reasoning: bool
    semantic_mode: str
    goal_head: bool = False
    foresight: bool = False

    @classmethod
    def of(cls, predictor) -> "Capabilities":
        m, c = predictor.model, predictor.cfg
        traj = getattr(m, "trajectory", None)
        return cls(head=c.trajectory.head if traj is not None else "none", proposals=traj is not None,
                   anchors=traj is not None and getattr(traj, "anchors", None) is not None,
                   world_model=getattr(m, "world_model", None) is not None, reasoning=getattr(m, "reasoning", None) is not None,
                   semantic_mode=c.reasoning.semantic_mode, goal_head=bool(getattr(predictor, "has_goal_estimate", False)),
                   foresight=bool(getattr(predictor, "has_foresight_scorer", False)))  # fmt: skip

    def missing(self) -> list[str]:
        """One line per switched-off feature, saying why (empty for a full NavWM)."""
        out = []
        if not self.proposals:
            out.append("**no trajectory head** (trajectory.enabled = false): no candidate proposals; "
                       "only the CEM planner" + ("" if self.world_model else " — which needs a world model too, so no planning at all"))  # fmt: skip
        elif not self.anchors:
            out.append(f"**{self.head} head, no anchor codebook**: candidates come from the {self.head} head, no anchors are drawn")
        if not self.world_model:
            out.append("**no world model** (world_model.enabled = false): no imagined frames, so the foresight "
                       "planner falls back to the intent scorer (the head's own proposals ranked by probability), "
                       "and CEM, imagined rollouts and teleop are off")  # fmt: skip
        if not self.reasoning:
            out.append("**no world-reasoning head**: no predicted depth / semantics")
        return out


@dataclass
class World:
    """A benchmark scene with everything the app needs to show it and render views inside it."""

    scene: Scene
    renderer: Renderer
    mesh: trimesh.Trimesh  # display mesh: per-face colours as unshared vertex colours, no ceiling

    @property
    def bounds(self) -> np.ndarray:
        return np.asarray(self.scene.mesh.bounds)  # (2, 3)


def web_mesh(scene: Scene) -> trimesh.Trimesh:
    """The display mesh with one vertex per face corner so per-face colours survive the GLB export
    (glTF only carries vertex colours; shared vertices would blur neighbouring faces together)."""
    m = display_mesh(scene)
    tri = np.asarray(m.vertices)[np.asarray(m.faces)]  # (F, 3, 3)
    colors = np.repeat(np.asarray(m.visual.face_colors), 3, axis=0)  # (3F, 4)
    faces = np.arange(3 * len(tri)).reshape(-1, 3)
    return trimesh.Trimesh(vertices=tri.reshape(-1, 3), faces=faces, vertex_colors=colors, process=False)


class ModelEntry:
    """One checkpoint folder: its `Predictor`, loaded once on first use, or the reason it cannot be
    used (`error`); what it can do (`capabilities`) and what is off in it (`warnings`)."""

    def __init__(self, checkpoint: str | os.PathLike, device: str = "cpu", precision: str = "float32"):
        self.checkpoint = Path(checkpoint)
        self.device = device
        self.precision = precision
        self._lock = threading.Lock()
        self._predictor = None
        self._error: str | None = None
        self.warnings: list[str] = []  # what is off in a checkpoint that loaded (validate.checkpoint_warnings)
        self._caps: Capabilities | None = None

    def load(self) -> str | None:
        """Try to load the checkpoint once; returns None on success, else the error message."""
        from navwm.inference import Predictor
        from navwm.model.navwm import CheckpointError

        with self._lock:
            if self._predictor is not None or self._error is not None:
                return self._error
            if not self.checkpoint.exists():
                self._error = (f"checkpoint folder '{self.checkpoint}' does not exist: train one with navwm-train "
                               "(see README) or start the app with --checkpoint <folder>")  # fmt: skip
                return self._error
            try:
                self._predictor = Predictor.from_pretrained(self.checkpoint, device=self.device, precision=self.precision)
            except (CheckpointError, ValueError, OSError) as e:
                why = "; ".join(config_section_warnings(self.checkpoint))  # what likely made it fail
                self._error = f"checkpoint '{self.checkpoint}' cannot be used: {e}" + (f" ({why})" if why else "")
            else:
                install_cancel_hooks(self._predictor.model)  # a superseded plan stops between network calls
                self.warnings = checkpoint_warnings(self.checkpoint, self._predictor.model)
            return self._error

    @property
    def error(self) -> str | None:
        return self.load()

    def predictor(self):
        err = self.load()
        if err is not None:
            raise ModelUnavailable(err)
        return self._predictor

    def capabilities(self) -> Capabilities | None:
        """What the checkpoint can do; None when there is no usable checkpoint."""
        if self.load() is not None:
            return None
        with self._lock:
            if self._caps is None:
                self._caps = Capabilities.of(self._predictor)
            return self._caps


class Resources:
    def __init__(self, checkpoint: str | os.PathLike, device: str = "cpu", max_worlds: int = 6, precision: str = "float32",
                 max_models: int = 4):  # fmt: skip
        self.device = device
        self.precision = precision
        self.model_lock = FairLock()  # one for every checkpoint: they share the CPU cores
        self._lock = threading.Lock()
        self.default = ModelEntry(checkpoint, device, precision)
        self._models: OrderedDict[str, ModelEntry] = OrderedDict({str(Path(os.path.realpath(checkpoint))): self.default})
        self._max_models = max_models
        self._roots: dict[str, tuple[GNMRoot, list[str]]] = {}
        self._trajs: dict[tuple[str, str, str], Trajectory] = {}
        self._worlds: OrderedDict[tuple[str, int], World] = OrderedDict()
        self._world_locks: dict[tuple[str, int], threading.Lock] = {}
        self._max_worlds = max_worlds

    # ------------------------------------------------------------------ models
    def model(self, checkpoint: str | os.PathLike | None = None) -> ModelEntry:
        """The entry of a checkpoint folder (the --checkpoint one by default), shared by every tab; a
        few are kept (the default always)."""
        if checkpoint is None:
            return self.default
        key = str(Path(os.path.realpath(checkpoint)))
        with self._lock:
            entry = self._models.get(key)
            if entry is None:
                entry = self._models[key] = ModelEntry(checkpoint, self.device, self.precision)
                for k in [k for k, e in self._models.items() if e is not self.default and e is not entry][: max(0, len(self._models) - self._max_models)]:
                    del self._models[k]
            return entry

    @property
    def checkpoint(self) -> Path:
        return self.default.checkpoint

    def load_model(self) -> str | None:
        return self.default.load()

    @property
    def model_error(self) -> str | None:
        return self.default.error

    @property
    def model_warnings(self) -> list[str]:
        return self.default.warnings

    def predictor(self):
        return self.default.predictor()

    def capabilities(self) -> Capabilities | None:
        return self.default.capabilities()

    # ------------------------------------------------------------------ data
    def _folder(self, path: str | os.PathLike) -> tuple[GNMRoot, list[str]]:
        key = str(Path(path).resolve())
        with self._lock:
            hit = self._roots.get(key)
        if hit is None:
            # Listing a folder on a hung mount must not hold the tab forever.
            hit = safeio.timed(lambda: resolve_data_folder(path), str(path))  # raises GNMFormatError naming the folder
            with self._lock:
                self._roots[key] = hit
        return hit

    def root(self, path: str | os.PathLike) -> GNMRoot:
        return self._folder(path)[0]

    def datasets(self, path: str | os.PathLike) -> list[str]:
        return list(self._folder(path)[1])

    def spacing(self, path: str | os.PathLike, dataset: str) -> tuple[float, str]:
        """(metres per waypoint unit, note): the data config, else UPSTREAM_SPACINGS, else the model's."""
        root = self.root(path)
        try:
            return root.spacing(dataset), ""
        except GNMFormatError as e:
            known = UPSTREAM_SPACINGS.get(dataset.lower())
            if known is not None:
                return known, (f"{root.root}: no data_config.yaml entry for '{dataset}': using its published "
                               f"metric_waypoint_spacing {known} m")  # fmt: skip
            err = self.default.load()
            sp = self.default.predictor().cfg.frames.spacing if err is None else 0.25
            return sp, f"{e}; using {sp} m per waypoint unit"

    def trajectory(self, root_path: str | os.PathLike, dataset: str, name: str) -> Trajectory:
        key = (str(Path(root_path).resolve()), dataset, name)
        with self._lock:
            hit = self._trajs.get(key)
        if hit is not None:
            return hit
        root, datasets = self._folder(root_path)
        if dataset not in datasets:
            raise GNMFormatError(f"{root_path}: no dataset '{dataset}' (found: {datasets})")
        tr = safeio.timed(lambda: _load_checked(root, dataset, name), f"{root.root}/{dataset}/{name}")
        with self._lock:
            self._trajs[key] = tr
        return tr

    # Decoded files shared by every tab (callers must not modify them); regular files only, read
    # with a timeout off the caller's thread (app/safeio.py). Plain callables: Resources.frame(p)
    # and self.res.frame(p) both work.
    frame = safeio.TimedCache(read_frame, maxsize=2048)  # (H, W, 3) uint8
    depth = safeio.TimedCache(read_depth, maxsize=1024)  # (H, W) float32 metres
    semantic = safeio.TimedCache(read_semantic, maxsize=1024)  # (H, W) uint8 class ids
    semantic_features = safeio.TimedCache(read_semantic_features, maxsize=1024)  # (C, r, r) float32, navwm-label's

    # ------------------------------------------------------------------ scenes
    def world(self, family: str, seed: int) -> World:
        """The benchmark scene `family`/`seed` (built on first use; a few are kept)."""
        key = (str(family), int(seed))
        with self._lock:
            if key in self._worlds:
                self._worlds.move_to_end(key)
                return self._worlds[key]
            lock = self._world_locks.setdefault(key, threading.Lock())
        with lock:  # two tabs opening the same scene build it once
            with self._lock:
                if key in self._worlds:
                    return self._worlds[key]
            scene = build_scene(*key)
            w = World(scene=scene, renderer=Renderer(scene), mesh=web_mesh(scene))
            with self._lock:
                self._worlds[key] = w
                while len(self._worlds) > self._max_worlds:
                    self._worlds.popitem(last=False)
            return w


MAX_META_BYTES = 1 << 20  # meta.json is a few hundred bytes; a larger one is not ours


def _load_checked(root: GNMRoot, dataset: str, name: str) -> Trajectory:
    """`root.load_trajectory` after checking the files it opens are regular (a named pipe would
    block it) and meta.json is small."""
    d = root.traj_dir(dataset, name)
    safeio.check_regular(d / TRAJ_DATA_FILE)
    meta = d / META_FILE
    if os.path.lexists(meta):
        safeio.check_regular(meta, MAX_META_BYTES)
    return root.load_trajectory(dataset, name)


def _has_trajectories(folder: Path) -> bool:
    try:
        return any(t.is_dir() and (t / TRAJ_DATA_FILE).is_file() for t in folder.iterdir())
    except OSError:
        return False


def resolve_data_folder(path: str | os.PathLike) -> tuple[GNMRoot, list[str]]:
    """(GNMRoot, datasets) of a data folder given to the app (--data, --extra-data, "Open folder").

    `path` is a GNM root (`<path>/<dataset>/<traj>/traj_data.pkl`, the benchmark and upstream
    processed roots) or one dataset folder of upstream processing (`<path>/<traj>/traj_data.pkl`,
    e.g. `.../recon`), which is opened as the dataset `<path>.name` of the root `<path>.parent`.
    Raises GNMFormatError naming the folder when neither layout is there.
    """
    p = Path(path).expanduser()
    root = GNMRoot(p)  # raises for a missing folder
    datasets = root.datasets
    if datasets:
        return root, datasets
    if _has_trajectories(p):
        return GNMRoot(p.parent), [p.name]
    raise GNMFormatError(f"{p}: no GNM data: expected <root>/<dataset>/<traj>/{TRAJ_DATA_FILE} "
                         f"(or a dataset folder <dataset>/<traj>/{TRAJ_DATA_FILE}) and no data_config.yaml lists a dataset")  # fmt: skip


def scene_ref(traj: Trajectory) -> tuple[str, int] | None:
    """(family, seed) of a benchmark trajectory from its meta.json, None for upstream GNM folders."""
    s = meta_dict(traj.meta).get("scene")
    if not isinstance(s, dict) or "family" not in s or "seed" not in s:
        return None
    try:
        return str(s["family"]), int(s["seed"])
    except (TypeError, ValueError):
        return None


def intrinsics_of(traj: Trajectory, hfov_deg: float = 90.0) -> CameraIntrinsics:
    """Camera intrinsics from meta.json, else a square 90-degree camera at the frame size."""
    return camera_and_note(traj, hfov_deg)[0]


def camera_and_note(traj: Trajectory, hfov_deg: float = 90.0) -> tuple[CameraIntrinsics, str]:
    """(intrinsics, note): meta.json's camera when `validate.camera_of_meta` accepts it for these
    frames, else a square `hfov_deg` camera at the frame size and a note saying why."""
    h, w = Resources.frame(traj.frames[0]).shape[:2]
    cam, why = camera_of_meta(traj.meta, (h, w))
    if cam is not None:
        return cam, ""
    note = f"{traj.dataset}/{traj.name}: {why}; using a {hfov_deg:.0f}° camera at the {w}x{h} frame size" if why else ""
    return CameraIntrinsics.from_fov(w, h, hfov_deg), note


__all__ = ["UPSTREAM_SPACINGS", "Capabilities", "GNMFormatError", "ModelEntry", "ModelUnavailable", "Resources", "World", "camera_and_note", "intrinsics_of",
           "resolve_data_folder", "scene_ref", "web_mesh"]
