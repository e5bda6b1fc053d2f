"""Global route planning on a scene's occupancy grid (DESIGN.md section 2: goal-directed routes).

Pipeline: A* (8-connected, octile heuristic, no corner cutting) on the inflated occupancy grid,
optionally on a coarser grid for speed -> line-of-sight shortcut smoothing (greedy: jump to the
farthest path node visible from the current one) -> Chaikin corner cutting, where every refined
polyline is re-checked for collision and the last collision-free refinement is kept.

Grid conventions are those of `navwm.scenes.scene.OccupancyGrid`: (GY, GX) cells, rows along
world y, columns along world x, True = blocked for the robot's centre. P path points (P, 2).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from navwm.scenes.scene import OccupancyGrid


@dataclass(frozen=True)
class PlannerConfig:
    stride: int = 2  # A* runs on cells of stride x stride grid cells (conservative pooling)
    margin_m: float = 0.15  # extra clearance added to the grid's inflation while planning
    chaikin_iters: int = 3  # corner-cutting refinements (each one re-checked for collision)
    check_step_m: float = 0.03  # sampling step along segments for collision checks

    def __post_init__(self) -> None:
        if not (isinstance(self.stride, int) and self.stride >= 1):
            raise ValueError(f"PlannerConfig.stride must be an int >= 1, got {self.stride!r}")
        if not self.margin_m >= 0:
            raise ValueError(f"PlannerConfig.margin_m must be >= 0, got {self.margin_m}")
        if not (isinstance(self.chaikin_iters, int) and self.chaikin_iters >= 0):
            raise ValueError(f"PlannerConfig.chaikin_iters must be an int >= 0, got {self.chaikin_iters!r}")
        if not self.check_step_m > 0:
            raise ValueError(f"PlannerConfig.check_step_m must be positive, got {self.check_step_m}")


def dilate(grid: OccupancyGrid, margin_m: float) -> OccupancyGrid:
    """A copy of `grid` whose blocked cells are grown by a disk of radius `margin_m`."""
    cells = int(math.ceil(margin_m / grid.resolution - 1e-9))
    if cells <= 0:
        return grid
    yy, xx = np.mgrid[-cells : cells + 1, -cells : cells + 1]
    disk = (yy**2 + xx**2) <= (margin_m / grid.resolution) ** 2 + 1e-9
    occ = ndimage.binary_dilation(grid.occupied, structure=disk, border_value=1)
    return OccupancyGrid(occupied=occ, origin=np.asarray(grid.origin, dtype=np.float64), resolution=grid.resolution)


def coarsen(occupied: np.ndarray, stride: int) -> np.ndarray:
    """(GY, GX) blocked -> (ceil(GY/s), ceil(GX/s)) blocked; a coarse cell is free only if all its
    fine cells are free, so any coarse path is also a fine-grid path."""
    if stride == 1:
        return occupied
    gy, gx = occupied.shape
    py, px = (-gy) % stride, (-gx) % stride
    padded = np.pad(occupied, ((0, py), (0, px)), constant_values=True)
    return padded.reshape(padded.shape[0] // stride, stride, padded.shape[1] // stride, stride).any(axis=(1, 3))


_SQRT2 = math.sqrt(2.0)
_NEIGHBOURS = ((0, 1, 1.0), (0, -1, 1.0), (1, 0, 1.0), (-1, 0, 1.0),
               (1, 1, _SQRT2), (1, -1, _SQRT2), (-1, 1, _SQRT2), (-1, -1, _SQRT2))  # fmt: skip


def astar(blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> np.ndarray | None:
    """Shortest 8-connected path of cells from `start` to `goal` (both (row, col)), or None.

    Diagonal moves may not cut a blocked corner. Octile distance is the (admissible, consistent)
    heuristic, so the path is optimal. Returns (L, 2) int64 (row, col) including both ends.
    """
    gy, gx = blocked.shape
    for name, (r, c) in (("start", start), ("goal", goal)):
        if not (0 <= r < gy and 0 <= c < gx):
            raise ValueError(f"astar: {name} cell {(r, c)} is outside the {gy}x{gx} grid")
    if blocked[start] or blocked[goal]:
        return None
    # A one-cell blocked border removes all bounds checks from the inner loop.
    w = gx + 2
    free = (~np.pad(blocked, 1, constant_values=True)).ravel().tolist()
    s = (start[0] + 1) * w + start[1] + 1
    g = (goal[0] + 1) * w + goal[1] + 1
    gr, gc = goal[0] + 1, goal[1] + 1
    offsets = [(dr * w + dc, dr, dc, cost) for dr, dc, cost in _NEIGHBOURS]
    inf = math.inf
    gscore = [inf] * len(free)
    parent = [-1] * len(free)
    closed = bytearray(len(free))
    gscore[s] = 0.0
    k = _SQRT2 - 2.0
    h0 = abs(start[0] + 1 - gr) + abs(start[1] + 1 - gc) + k * min(abs(start[0] + 1 - gr), abs(start[1] + 1 - gc))
    # Heap key (f, -g, cell): among equal f prefer the deeper node, which expands fewer cells;
    # the cell index makes ties deterministic.
    heap = [(h0, -0.0, s)]
    pop, push = heapq.heappop, heapq.heappush
    found = False
    while heap:
        _, neg_g, cur = pop(heap)
        if closed[cur]:
            continue
        if cur == g:
            found = True
            break
        closed[cur] = 1
        gcur = -neg_g
        r, c = divmod(cur, w)
        for off, dr, dc, cost in offsets:
            n = cur + off
            if not free[n] or closed[n]:
                continue
            if dr and dc and not (free[cur + dc] and free[cur + dr * w]):
                continue  # no squeezing diagonally between two blocked cells
            ng = gcur + cost
            if ng < gscore[n]:
                gscore[n] = ng
                parent[n] = cur
                ar = r + dr - gr
                ac = c + dc - gc
                ar = -ar if ar < 0 else ar
                ac = -ac if ac < 0 else ac
                push(heap, (ng + ar + ac + k * (ar if ar < ac else ac), -ng, n))
    if not found:
        return None
    path = []
    cur = g
    while cur != -1:
        r, c = divmod(cur, w)
        path.append((r - 1, c - 1))
        cur = parent[cur]
    return np.asarray(path[::-1], dtype=np.int64)


def points_free(grid: OccupancyGrid, pts: np.ndarray) -> bool:
    """True if every point (..., 2) lies in a free cell of `grid`."""
    return bool(np.all(grid.is_free(pts)))


def segment_free(grid: OccupancyGrid, a: np.ndarray, b: np.ndarray, step: float) -> bool:
    """True if the straight segment a -> b (world xy) stays in free cells, sampled every `step`."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    n = max(1, int(math.ceil(float(np.linalg.norm(b - a)) / step)))
    t = np.linspace(0.0, 1.0, n + 1)[:, None]  # (n+1, 1)
    return points_free(grid, a + t * (b - a))


def polyline_free(grid: OccupancyGrid, pts: np.ndarray, step: float) -> bool:
    """True if every segment of the polyline (P, 2) is collision-free."""
    pts = np.asarray(pts, dtype=np.float64)
    if len(pts) == 1:
        return points_free(grid, pts)
    return all(segment_free(grid, pts[i], pts[i + 1], step) for i in range(len(pts) - 1))


def shortcut(grid: OccupancyGrid, pts: np.ndarray, step: float) -> np.ndarray:
    """Line-of-sight smoothing: from each kept node jump to the farthest node still visible.

    (P, 2) -> (Q, 2) with Q <= P, same end points; every new segment is collision-free.
    """
    pts = np.asarray(pts, dtype=np.float64)
    out = [pts[0]]
    i = 0
    while i < len(pts) - 1:
        j = len(pts) - 1
        # Scan from the far end: the first visible node is the farthest one.
        while j > i + 1 and not segment_free(grid, pts[i], pts[j], step):
            j -= 1
        out.append(pts[j])
        i = j
    return np.asarray(out)


def chaikin(pts: np.ndarray) -> np.ndarray:
    """One Chaikin corner-cutting pass (P, 2) -> (2P - 2, 2), end points kept."""
    pts = np.asarray(pts, dtype=np.float64)
    if len(pts) < 3:
        return pts
    a, b = pts[:-1], pts[1:]
    q = 0.75 * a + 0.25 * b  # (P-1, 2)
    r = 0.25 * a + 0.75 * b
    mid = np.stack([q, r], axis=1).reshape(-1, 2)[1:-1]
    return np.concatenate([pts[:1], mid, pts[-1:]], axis=0)


def smooth(grid: OccupancyGrid, pts: np.ndarray, iters: int, step: float) -> np.ndarray:
    """Chaikin refinements of a collision-free polyline; stops before the first one that collides."""
    cur = np.asarray(pts, dtype=np.float64)
    for _ in range(iters):
        nxt = chaikin(cur)
        if not polyline_free(grid, nxt, step):
            break
        cur = nxt
    return cur


def path_length(pts: np.ndarray) -> float:
    """Total length (metres) of a polyline (P, 2)."""
    pts = np.asarray(pts, dtype=np.float64)
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0


def resample(pts: np.ndarray, spacing: float) -> np.ndarray:
    """Points every `spacing` metres of arc length along the polyline (P, 2) -> (Q, 2), end kept."""
    pts = np.asarray(pts, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return pts[:1].copy()
    q = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], axis=-1)


class Planner:
    """A* + shortcut + Chaikin on one occupancy grid; the padded / coarse grids are built once."""

    def __init__(self, grid: OccupancyGrid, cfg: PlannerConfig | None = None):
        self.cfg = cfg or PlannerConfig()
        self.grid = grid
        self.plan_grid = dilate(grid, self.cfg.margin_m)  # keeps routes away from walls
        self._coarse = coarsen(self.plan_grid.occupied, self.cfg.stride)
        self._coarse_res = grid.resolution * self.cfg.stride

    def coarse_cell(self, xy: np.ndarray) -> tuple[int, int]:
        """(2,) world xy -> (row, col) of the coarse A* cell containing it (may be out of range)."""
        rc = np.floor((np.asarray(xy, dtype=np.float64)[::-1] - self.grid.origin[::-1]) / self._coarse_res)
        return int(rc[0]), int(rc[1])

    def _coarse_centre(self, cells: np.ndarray) -> np.ndarray:
        """(L, 2) coarse (row, col) -> (L, 2) world xy of their centres."""
        return self.grid.origin[None, :] + (cells[:, ::-1].astype(np.float64) + 0.5) * self._coarse_res

    @property
    def coarse_blocked(self) -> np.ndarray:
        """(CY, CX) bool: the grid A* searches (planning grid pooled by `stride`)."""
        return self._coarse

    def coarse_components(self) -> np.ndarray:
        """(CY, CX) int32 4-connected component labels of the free coarse cells, 0 = blocked.

        4-connected cells are also connected for A* (whose diagonal moves may not cut corners),
        so A* between two cells of one component always succeeds: callers can pick reachable
        start / goal pairs without failed searches."""
        labels, _ = ndimage.label(~self._coarse)
        return labels.astype(np.int32)

    def coarse_centres(self, cells: np.ndarray) -> np.ndarray:
        """(L, 2) coarse (row, col) -> (L, 2) world xy of their centres."""
        return self._coarse_centre(np.asarray(cells, dtype=np.int64))

    @property
    def coarse_resolution(self) -> float:
        return self._coarse_res

    def plan(self, start_xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray | None:
        """Smooth collision-free polyline (P, 2) world xy from start to goal, or None.

        Start and goal must be free in the planning grid (the scene grid plus `margin_m`) and
        their coarse cells must be free; the returned path begins at start and ends at goal.
        """
        step = self.cfg.check_step_m
        start_xy = np.asarray(start_xy, dtype=np.float64)
        goal_xy = np.asarray(goal_xy, dtype=np.float64)
        sc, gc = self.coarse_cell(start_xy), self.coarse_cell(goal_xy)
        gy, gx = self._coarse.shape
        for rc in (sc, gc):
            if not (0 <= rc[0] < gy and 0 <= rc[1] < gx) or self._coarse[rc]:
                return None
        cells = astar(self._coarse, sc, gc)
        if cells is None:
            return None
        # Replace the end cell centres by the exact start / goal. A straight segment from any point
        # of a free coarse cell to a point of a free 8-neighbour only crosses those cells and, for a
        # diagonal step, one of the two side cells, which A* required to be free (no corner
        # cutting); the check below is a guard, not an expected failure.
        inner = self._coarse_centre(cells)[1:-1]  # (L-2, 2)
        pts = np.concatenate([start_xy[None], inner, goal_xy[None]], axis=0)
        if not polyline_free(self.plan_grid, pts, step):
            return None
        pts = shortcut(self.plan_grid, pts, step)
        return smooth(self.plan_grid, pts, self.cfg.chaikin_iters, step)

    def _anchors(self, xy: np.ndarray, grid: OccupancyGrid, reach_m: float) -> np.ndarray:
        """Free coarse cells (L, 2) within `reach_m` of `xy` that a straight segment from `xy`
        free in `grid` reaches, nearest first (ties by cell order, so the choice is deterministic)."""
        cells = np.argwhere(~self._coarse)  # (F, 2)
        centres = self._coarse_centre(cells)  # (F, 2)
        d = np.linalg.norm(centres - xy, axis=1)
        near = np.flatnonzero(d <= reach_m)
        near = near[np.argsort(d[near], kind="stable")]
        ok = [i for i in near if segment_free(grid, xy, centres[i], self.cfg.check_step_m)]
        return cells[ok]

    def plan_via_free(self, start_xy: np.ndarray, goal_xy: np.ndarray, grid: OccupancyGrid | None = None,
                      reach_m: float = 2.0, max_anchors: int = 4) -> np.ndarray | None:  # fmt: skip
        """`plan(start, goal)`, or, where the planning grid refuses an end (a robot within the
        planning margin of a wall, e.g. a recovery start facing it), a path that leaves the start by
        a straight segment to a nearby free coarse cell and reaches the goal by one from a free
        coarse cell. Those end segments need only be free in `grid` (default: the scene grid the
        planner was built on, without the margin). None when nothing within `reach_m` connects.
        (P, 2) world xy from exactly start to exactly goal."""
        grid = self.grid if grid is None else grid
        start_xy = np.asarray(start_xy, dtype=np.float64)
        goal_xy = np.asarray(goal_xy, dtype=np.float64)
        direct = self.plan(start_xy, goal_xy)
        if direct is not None:
            return direct
        if not (bool(grid.is_free(start_xy)) and bool(grid.is_free(goal_xy))):
            return None
        labels = self.coarse_components()
        gy, gx = self._coarse.shape

        def ends(xy: np.ndarray) -> np.ndarray:
            rc = self.coarse_cell(xy)
            if 0 <= rc[0] < gy and 0 <= rc[1] < gx and not self._coarse[rc] and points_free(self.plan_grid, xy[None]):
                return np.asarray([rc])  # plannable itself: no end segment needed
            return self._anchors(xy, grid, reach_m)[:max_anchors]

        starts, goals = ends(start_xy), ends(goal_xy)
        for sc in starts:
            for gc in goals:
                if labels[tuple(sc)] != labels[tuple(gc)]:
                    continue
                a = start_xy if self.coarse_cell(start_xy) == tuple(sc) else self._coarse_centre(sc[None])[0]
                b = goal_xy if self.coarse_cell(goal_xy) == tuple(gc) else self._coarse_centre(gc[None])[0]
                mid = self.plan(a, b)
                if mid is None:
                    continue
                pts = [start_xy[None]] if a is not start_xy else []
                pts.append(mid)
                if b is not goal_xy:
                    pts.append(goal_xy[None])
                return np.concatenate(pts, axis=0)
        return None
