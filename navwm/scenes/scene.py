"""The `Scene` container every stage shares: a triangle mesh whose faces carry a semantic
class and a material, plus a 2D occupancy grid for the robot's route planner.

F faces, M materials; the grid is (GY, GX) cells of `resolution` metres with cell (0, 0)
centred at `origin + resolution / 2`. Occupied means a robot of the scene's radius cannot
stand with its centre in that cell (obstacles are already inflated by `robot_radius`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh


@dataclass(frozen=True)
class OccupancyGrid:
    occupied: np.ndarray  # (GY, GX) bool, True = blocked (inflated by robot_radius)
    origin: np.ndarray  # (2,) world xy of the grid's lower-left corner, metres
    resolution: float  # metres per cell

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world metres -> (..., 2) integer (row, col) cells (may be out of range)."""
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.stack([row, col], axis=-1)

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """(..., 2) (row, col) cells -> (..., 2) world xy of the cell centres."""
        rc = np.asarray(rc, dtype=np.float64)
        x = self.origin[0] + (rc[..., 1] + 0.5) * self.resolution
        y = self.origin[1] + (rc[..., 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world xy -> (...,) bool; outside the grid counts as blocked."""
        rc = self.world_to_cell(xy)
        gy, gx = self.occupied.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < gy) & (rc[..., 1] >= 0) & (rc[..., 1] < gx)
        r = np.clip(rc[..., 0], 0, gy - 1)
        c = np.clip(rc[..., 1], 0, gx - 1)
        return inside & ~self.occupied[r, c]


@dataclass(frozen=True)
class Material:
    """A procedural texture: `kind` in {"checker", "stripes", "noise", "brick", "plain", ...}."""

    name: str
    kind: str
    base_color: tuple[float, float, float]  # RGB in [0, 1]
    alt_color: tuple[float, float, float]  # second colour of the pattern
    scale: float  # pattern period, metres
    params: dict = field(default_factory=dict)


@dataclass
class Scene:
    family: str
    seed: int
    mesh: trimesh.Trimesh  # all geometry, world z-up, metres
    face_class: np.ndarray  # (F,) uint8 semantic class id (navwm.constants.SEMANTIC_CLASSES)
    face_material: np.ndarray  # (F,) int32 index into `materials`
    materials: list[Material]
    occupancy: OccupancyGrid
    robot_radius: float  # metres; obstacles in `occupancy` are inflated by it
    camera_height: float  # metres above the floor (z = 0)
    indoor: bool  # indoor scenes have a ceiling; outdoor ones show the sky

    @property
    def name(self) -> str:
        return f"{self.family}-{self.seed}"
