"""Server-wide, thread-safe resources shared by every browser tab (DESIGN.md section 1).

    Resources.predictor()        the NavWM `Predictor` from `--checkpoint`, loaded once; a missing or
                                 mismatched checkpoint becomes `ModelUnavailable` with the reason,
                                 and the app keeps serving the data views
    Resources.root(path)         a `GNMRoot` per data folder (benchmark or any GNM folder)
    Resources.trajectory(...)    a loaded `Trajectory` (poses + file paths), cached
    Resources.frame/depth/semantic(path)   decoded images, LRU-cached
    Resources.world(family, seed)          a benchmark scene: `Scene`, `Renderer` (for goal clicks,
                                 closed-loop frames and the "real" teleop view) and the display mesh

Torch inference is serialised by `model_lock`: tabs share one model and two concurrent forward
passes on 2 CPU cores would only slow each other down.
"""

from __future__ import annotations

import functools
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from navwm.data.gnm import GNMFormatError, GNMRoot, Trajectory, read_depth, read_frame, read_semantic
from navwm.render import CameraIntrinsics, Renderer
from navwm.scenes import build_scene, display_mesh
from navwm.scenes.scene import Scene


class ModelUnavailable(RuntimeError):
    """No usable NavWM checkpoint; the message says which folder and why."""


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


class Resources:
    def __init__(self, checkpoint: str | os.PathLike, device: str = "cpu", max_worlds: int = 6):
        self.checkpoint = Path(checkpoint)
        self.device = device
        self.model_lock = threading.Lock()
        self._lock = threading.Lock()
        self._predictor = None
        self._model_error: str | None = None
        self._roots: dict[str, GNMRoot] = {}
        self._trajs: dict[tuple[str, str, str], Trajectory] = {}
        self._worlds: OrderedDict[tuple[str, int], World] = OrderedDict()
        self._world_locks: dict[tuple[str, int], threading.Lock] = {}
        self._max_worlds = max_worlds

    # ------------------------------------------------------------------ model
    def load_model(self) -> str | None:
        """Try to load the checkpoint once; returns None on success, else the error message."""
        from navwm.inference import Predictor
        from navwm.model.navwm import CheckpointError

        with self._lock:
            if self._predictor is not None or self._model_error is not None:
                return self._model_error
            if not self.checkpoint.exists():
                self._model_error = (
                    f"checkpoint folder '{self.checkpoint}' does not exist: train one with navwm-train "
                    "(see README) or start the app with --checkpoint <folder>"
                )
                return self._model_error
            try:
                self._predictor = Predictor.from_pretrained(self.checkpoint, device=self.device)
            except (CheckpointError, ValueError, OSError) as e:
                self._model_error = f"checkpoint '{self.checkpoint}' cannot be used: {e}"
            return self._model_error

    @property
    def model_error(self) -> str | None:
        return self.load_model()

    def predictor(self):
        err = self.load_model()
        if err is not None:
            raise ModelUnavailable(err)
        return self._predictor

    # ------------------------------------------------------------------ data
    def root(self, path: str | os.PathLike) -> GNMRoot:
        key = str(Path(path).resolve())
        with self._lock:
            if key not in self._roots:
                self._roots[key] = GNMRoot(path)  # raises GNMFormatError naming the folder
            return self._roots[key]

    def trajectory(self, root_path: str | os.PathLike, dataset: str, name: str) -> Trajectory:
        key = (str(Path(root_path).resolve()), dataset, name)
        with self._lock:
            hit = self._trajs.get(key)
        if hit is not None:
            return hit
        tr = self.root(root_path).load_trajectory(dataset, name)
        with self._lock:
            self._trajs[key] = tr
        return tr

    @staticmethod
    @functools.lru_cache(maxsize=2048)
    def frame(path: Path) -> np.ndarray:
        return read_frame(path)  # shared by every tab: callers must not modify it

    @staticmethod
    @functools.lru_cache(maxsize=1024)
    def depth(path: Path) -> np.ndarray:
        return read_depth(path)

    @staticmethod
    @functools.lru_cache(maxsize=1024)
    def semantic(path: Path) -> np.ndarray:
        return read_semantic(path)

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


def scene_ref(traj: Trajectory) -> tuple[str, int] | None:
    """(family, seed) of a benchmark trajectory from its meta.json, None for upstream GNM folders."""
    meta = traj.meta or {}
    s = meta.get("scene")
    if not isinstance(s, dict) or "family" not in s or "seed" not in s:
        return None
    try:
        return str(s["family"]), int(s["seed"])
    except (TypeError, ValueError):
        return None


def intrinsics_of(traj: Trajectory, hfov_deg: float = 90.0) -> CameraIntrinsics:
    """Camera intrinsics from meta.json, else a square 90-degree camera at the frame size."""
    meta = traj.meta or {}
    if isinstance(meta.get("camera"), dict):
        try:
            return CameraIntrinsics.from_dict(meta["camera"])
        except ValueError:
            pass
    h, w = Resources.frame(traj.frames[0]).shape[:2]
    return CameraIntrinsics.from_fov(w, h, hfov_deg)


__all__ = ["GNMFormatError", "ModelUnavailable", "Resources", "World", "intrinsics_of", "scene_ref", "web_mesh"]
