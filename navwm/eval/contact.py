"""The closed loop's contact model: where a commanded step that runs into an obstacle ends (issue 14).

The occupancy grid of a scene (`navwm.scenes.scene.OccupancyGrid`) is inflated by the robot's
radius, so a free cell is a centre position where the robot's disc touches nothing. A policy
commands straight steps p -> q (its waypoints); a real robot pressed against a wall neither
passes through it nor freezes: it slides along it, keeping the tangential part of its motion.
That is this model:

1. The segment p -> q is sampled every `sample_frac * resolution` metres. All samples free: the
   robot reaches q, no contact.
2. Otherwise it advances to c, the last free sample before the first blocked one.
3. The rest of the motion r = q - c is projected onto the obstacle's tangent at c. The obstacle
   normal n (unit, pointing into free space) runs from the centre of the blocked cell nearest to
   c's cell (a Euclidean distance transform of the grid) to the centre of c's cell; only the
   part of r that points into the obstacle is removed: s = r - min(r . n, 0) n.
4. The robot slides from c along s as far as the samples stay free (no second slide).

A step that touched an obstacle counts one contact, whatever the slide achieved. The heading is
the rollout's business (it takes the commanded yaw: a unicycle can turn against a wall). Every
sample of the executed path is free, so the robot never ends a step in a blocked cell and its path
cuts a blocked cell's corner by less than one sample spacing at most; a start in
a blocked cell (never on recorded data) moves nowhere and counts a contact. Outside the grid
counts as blocked, as in `OccupancyGrid.is_free`.

Shapes: positions (2,) world metres; the grid is (GY, GX) cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from navwm.scenes.scene import OccupancyGrid

CONTACT_MODEL = "slide"  # recorded with each closed-loop result (earlier results, without it, froze the robot at a contact)


@dataclass(frozen=True)
class ContactStep:
    """Where one commanded step ended."""

    position: np.ndarray  # (2,) world xy reached
    stop: np.ndarray  # (2,) where the straight motion stopped at the obstacle (= position without contact)
    contact: bool  # the step touched an obstacle (its straight segment was not free)
    slide_m: float  # metres travelled along the obstacle's tangent after the contact (0 without contact)


class ContactModel:
    """The slide-along-the-obstacle contact model of the module docstring, for one grid."""

    def __init__(self, grid: OccupancyGrid, sample_frac: float = 0.25):
        if not 0 < sample_frac <= 1:
            raise ValueError(f"ContactModel: sample_frac must be in (0, 1], got {sample_frac}")
        self.grid = grid
        self.sample_m = sample_frac * grid.resolution
        # A one-cell blocked border: outside the grid is blocked, so walls at the grid's edge get normals too.
        free = np.pad(~np.asarray(grid.occupied, bool), 1, constant_values=False)  # (GY+2, GX+2)
        _, idx = ndimage.distance_transform_edt(free, return_indices=True)  # (2, GY+2, GX+2) nearest blocked (row, col)
        self._nearest = idx[:, 1:-1, 1:-1] - 1  # (2, GY, GX) in the unpadded grid's cells (-1 / GY, GX: the border)

    def _free_prefix(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:
        """(last free sample of the segment a -> b, whether the whole segment is free)."""
        n = max(1, int(math.ceil(float(np.linalg.norm(b - a)) / self.sample_m)))
        t = np.linspace(0.0, 1.0, n + 1)[:, None]  # (n+1, 1)
        pts = a + t * (b - a)  # (n+1, 2)
        free = self.grid.is_free(pts)  # (n+1,)
        if free.all():
            return b.copy(), True
        k = int(np.argmin(free))  # first blocked sample
        return (pts[k - 1].copy() if k > 0 else a.copy()), False

    def normal(self, xy: np.ndarray) -> np.ndarray:
        """(2,) unit normal of the nearest obstacle at the free position `xy`, pointing away from it
        (zeros when `xy` is not in a free cell of the grid)."""
        rc = self.grid.world_to_cell(np.asarray(xy, np.float64))
        gy, gx = self.grid.occupied.shape
        if not (0 <= rc[0] < gy and 0 <= rc[1] < gx) or self.grid.occupied[rc[0], rc[1]]:
            return np.zeros(2)
        v = self.grid.cell_to_world(rc) - self.grid.cell_to_world(self._nearest[:, rc[0], rc[1]])  # (2,)
        norm = float(np.linalg.norm(v))
        return v / norm if norm > 0 else np.zeros(2)

    def move(self, start_xy: np.ndarray, target_xy: np.ndarray) -> ContactStep:
        """Execute the straight step start -> target under the contact model."""
        p = np.asarray(start_xy, np.float64).reshape(2)
        q = np.asarray(target_xy, np.float64).reshape(2)
        if not bool(self.grid.is_free(p)):
            return ContactStep(p.copy(), p.copy(), True, 0.0)
        c, free = self._free_prefix(p, q)
        if free:
            return ContactStep(c, c.copy(), False, 0.0)
        r = q - c
        n = self.normal(c)
        s = r - min(float(r @ n), 0.0) * n  # the tangential part (and any part leaving the obstacle)
        end, _ = self._free_prefix(c, c + s)
        return ContactStep(end, c, True, float(np.linalg.norm(end - c)))
