"""Procedural scene families of the NavWM benchmark (DESIGN.md section 2).

The paper trains on indoor and outdoor robot datasets (GoStanford, SCAND, RECON, HuRoN) and
holds TartanDrive out as the unseen off-road test (paper, Experiments: "Datasets"). The
benchmark mirrors that with seen families `office`, `warehouse` (indoor) and `park`,
`street` (outdoor), and the unseen family `forest` (rough off-road), kept out of training.

`build_scene(family, seed)` is a pure function of its arguments: every random choice draws
from `np.random.default_rng([seed, crc32(family)])`, never from global state, so the same
(family, seed) always yields identical vertices, faces, classes, materials and occupancy.

Layout rules shared by all families: the world is a rectangle of 20-46 m per side with
boundary walls / hedges / facades / cliffs so the robot never sees the world's edge;
corridors, aisles, roads and trails form loops so routes between two points have
alternatives; the floor (z = 0) is walkable everywhere the occupancy grid says so.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from navwm.scenes.builder import BuilderConfig, SceneBuilder
from navwm.scenes.scene import Material, Scene


@dataclass(frozen=True)
class FamilyInfo:
    name: str
    role: str  # "seen" (training / validation) or "unseen" (zero-shot test, the TartanDrive role)
    indoor: bool
    description: str


FAMILIES: dict[str, FamilyInfo] = {
    "office": FamilyInfo("office", "seen", True, "rooms off a loop of corridors; doors, desks, chairs, cabinets; ceiling"),
    "warehouse": FamilyInfo("warehouse", "seen", True, "long shelving aisles with cross aisles, pallets, pillars; high ceiling"),
    "park": FamilyInfo("park", "seen", False, "grass with a paved path loop and crossings, trees, benches, rocks, lamps; hedge border"),
    "street": FamilyInfo("street", "seen", False, "a # grid of roads with lane markings, sidewalks, building blocks, parked cars, poles"),
    "forest": FamilyInfo("forest", "unseen", False, "rough off-road: dense varied trees, rocks, logs, bushes, mounds, dirt trails; cliffs"),
}

CAMERA_HEIGHT_M = 0.5
ROBOT_RADIUS_M = 0.3


def _mat(name: str, kind: str, base, alt, scale: float, **params) -> Material:
    return Material(name=name, kind=kind, base_color=tuple(float(c) for c in base),
                    alt_color=tuple(float(c) for c in alt), scale=float(scale), params=params)


def _jitter(rng: np.random.Generator, color, amount: float = 0.06) -> tuple[float, float, float]:
    """Per-seed colour variation, so seeds of one family do not look identical."""
    c = np.clip(np.asarray(color) + rng.uniform(-amount, amount, 3), 0.0, 1.0)
    return tuple(float(x) for x in np.round(c, 4))


class _Placer:
    """Axis-aligned rectangles (x0, y0, x1, y1) already used, for rejection sampling."""

    def __init__(self) -> None:
        self.rects: list[tuple[float, float, float, float]] = []

    def free(self, r, gap: float) -> bool:
        x0, y0, x1, y1 = r
        for a0, b0, a1, b1 in self.rects:
            if x0 - gap < a1 and a0 < x1 + gap and y0 - gap < b1 and b0 < y1 + gap:
                return False
        return True

    def add(self, r) -> None:
        self.rects.append(tuple(float(v) for v in r))


def _poisson_points(rng, lo, hi, n_target: int, min_dist: float, ok, tries: int = 30) -> list[np.ndarray]:
    """Dart throwing in the rectangle lo-hi: up to n_target points >= min_dist apart with ok(p)."""
    pts: list[np.ndarray] = []
    for _ in range(n_target * tries):
        if len(pts) >= n_target:
            break
        p = rng.uniform(lo, hi)
        if not ok(p):
            continue
        if pts and np.min(np.linalg.norm(np.asarray(pts) - p, axis=1)) < min_dist:
            continue
        pts.append(p)
    return pts


def _segment_dist(p, a, b) -> float:
    a, b, p = np.asarray(a, float), np.asarray(b, float), np.asarray(p, float)
    ab = b - a
    t = float(np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


# ----------------------------------------------------------------------------- shared props


def _tree(b: SceneBuilder, rng, xy, mats: dict, scale: float = 1.0, kind: str | None = None) -> None:
    """A tree = trunk + canopy, both "vegetation". Canopies start above 1.2 m, so only the trunk blocks."""
    kind = kind or ("conifer" if rng.random() < 0.35 else "broadleaf")
    r_trunk = float(rng.uniform(0.12, 0.25) * scale)
    if kind == "broadleaf":
        h = float(rng.uniform(2.2, 3.4) * scale)
        b.add_cylinder(xy, r_trunk, h + 0.4, "vegetation", mats["bark"], sections=7)
        rx = float(rng.uniform(1.1, 2.0) * scale)
        rz = float(min(rng.uniform(0.9, 1.6) * scale, (h - 1.25) / 0.4))  # canopy bottom h - 0.4 rz > 1.25 m
        b.add_ellipsoid((xy[0], xy[1], h + rz * 0.6), (rx, rx * rng.uniform(0.8, 1.2), rz), "vegetation",
                        mats["leaves"], yaw=float(rng.uniform(0, math.pi)))
    else:
        h = float(rng.uniform(3.5, 6.0) * scale)
        b.add_cylinder(xy, r_trunk * 0.8, h * 0.5, "vegetation", mats["bark"], sections=6)
        z0 = float(rng.uniform(1.2, 1.8))
        r = float(rng.uniform(1.0, 1.7) * scale)
        b.add_cone(xy, r, h * 0.55, "vegetation", mats["needles"], z0=z0, sections=8)
        b.add_cone(xy, r * 0.7, h * 0.5, "vegetation", mats["needles"], z0=z0 + h * 0.35, sections=8)


def _rock(b: SceneBuilder, rng, xy, mat, size: float) -> None:
    radii = (size * rng.uniform(0.8, 1.3), size * rng.uniform(0.6, 1.0), size * rng.uniform(0.4, 0.8))
    b.add_ellipsoid((xy[0], xy[1], radii[2] * 0.45), radii, "rock", mat, subdivisions=1, yaw=float(rng.uniform(0, math.pi)))


def _outer_trees(b: SceneBuilder, rng, lo, hi, mats: dict, n: int, margin=(2.0, 6.0)) -> None:
    """A ring of trees just outside the grid: only their canopies show above the boundary."""
    w, d = hi[0] - lo[0], hi[1] - lo[1]
    per = 2 * (w + d)
    for s in np.sort(rng.uniform(0, per, n)):
        off = float(rng.uniform(*margin))
        if s < w:
            xy = (lo[0] + s, lo[1] - off)
        elif s < w + d:
            xy = (hi[0] + off, lo[1] + s - w)
        elif s < 2 * w + d:
            xy = (hi[0] - (s - w - d), hi[1] + off)
        else:
            xy = (lo[0] - off, hi[1] - (s - 2 * w - d))
        _tree(b, rng, xy, mats, scale=float(rng.uniform(1.2, 1.8)))


def _tree_materials(rng) -> dict:
    return {
        "bark": _mat("bark", "stripes", _jitter(rng, (0.36, 0.26, 0.18), 0.04), (0.22, 0.15, 0.1), 0.12, axis="u", duty=0.45, grain=0.2),
        "leaves": _mat("leaves", "noise", _jitter(rng, (0.22, 0.45, 0.16), 0.05), (0.1, 0.28, 0.08), 0.35, contrast=2.0, grain=0.25),
        "needles": _mat("needles", "noise", _jitter(rng, (0.12, 0.32, 0.16), 0.04), (0.05, 0.18, 0.08), 0.3, contrast=2.0, grain=0.25),
    }


# ----------------------------------------------------------------------------- office


def _office(b: SceneBuilder, rng) -> None:
    W = float(np.round(rng.uniform(28.0, 36.0), 1))
    D = float(np.round(rng.uniform(22.0, 30.0), 1))
    H = 2.7
    t_wall = 0.12
    cw = float(rng.uniform(2.2, 2.8))  # corridor width
    nc, nr = int(rng.integers(2, 4)), 2
    b.set_bounds((0.0, 0.0), (W, D))

    tiles = _mat("corridor_tiles", "brick", _jitter(rng, (0.72, 0.7, 0.64)), (0.35, 0.33, 0.3), 0.6, aspect=1.0, mortar=0.05, offset=0.0, grain=0.15)
    carpets = [
        _mat("carpet_blue", "noise", _jitter(rng, (0.3, 0.36, 0.5)), (0.18, 0.2, 0.32), 0.2, contrast=1.4, grain=0.2),
        _mat("carpet_green", "checker", _jitter(rng, (0.34, 0.42, 0.34)), (0.27, 0.34, 0.27), 0.5, grain=0.22),
        _mat("carpet_brown", "noise", _jitter(rng, (0.5, 0.4, 0.3)), (0.32, 0.25, 0.18), 0.25, contrast=1.5, grain=0.2),
    ]
    walls = [
        _mat("wall_cream", "plain", _jitter(rng, (0.85, 0.82, 0.72)), (0.7, 0.66, 0.56), 1.0, grain=0.16),
        _mat("wall_paper", "stripes", _jitter(rng, (0.74, 0.78, 0.82)), (0.62, 0.66, 0.72), 0.3, axis="u", duty=0.5, grain=0.12),
        _mat("wall_sage", "stripes", _jitter(rng, (0.66, 0.74, 0.62)), (0.58, 0.64, 0.54), 0.45, axis="v", duty=0.3, grain=0.14),
    ]
    outer = _mat("outer_wall", "windows", _jitter(rng, (0.8, 0.8, 0.78)), (0.35, 0.45, 0.55), 1.8,
                 floor_height=H, window_w=0.6, window_h=0.42, sill=0.9, grain=0.12)
    ceiling = _mat("ceiling_tiles", "brick", (0.9, 0.9, 0.88), (0.55, 0.55, 0.55), 0.6, aspect=1.0, mortar=0.04, offset=0.0, grain=0.1)
    door_mat = _mat("door_wood", "noise", _jitter(rng, (0.55, 0.38, 0.22)), (0.4, 0.26, 0.14), 0.12, contrast=1.6, grain=0.15)
    frame_mat = _mat("door_frame", "plain", (0.3, 0.3, 0.32), (0.2, 0.2, 0.22), 0.5, grain=0.15)
    desk_mat = _mat("desk_wood", "stripes", _jitter(rng, (0.62, 0.48, 0.32)), (0.52, 0.38, 0.24), 0.08, axis="u", duty=0.5, grain=0.15)
    chair_mat = _mat("chair_fabric", "checker", _jitter(rng, (0.2, 0.2, 0.25)), (0.3, 0.3, 0.36), 0.06, grain=0.2)
    cab_mat = _mat("cabinet", "stripes", _jitter(rng, (0.55, 0.57, 0.6)), (0.25, 0.25, 0.28), 0.4, axis="v", duty=0.88, grain=0.12)
    pot_mat = _mat("pot", "stripes", (0.6, 0.3, 0.2), (0.45, 0.22, 0.14), 0.1, axis="v", duty=0.5, grain=0.15)
    plant_mat = _mat("plant", "noise", (0.2, 0.5, 0.2), (0.08, 0.28, 0.08), 0.12, contrast=2.0, grain=0.25)

    b.add_quad((0.0, 0.0), (W, D), 0.0, "floor", tiles)
    b.add_quad((0.0, 0.0), (W, D), H, "ceiling", ceiling, facing_up=False)
    # Boundary walls, inside [0, W] x [0, D]; windows only as texture.
    tb = 0.2
    b.add_box_bounds((0, 0, 0), (W, tb, H), "wall", outer)
    b.add_box_bounds((0, D - tb, 0), (W, D, H), "wall", outer)
    b.add_box_bounds((0, tb, 0), (tb, D - tb, H), "wall", outer)
    b.add_box_bounds((W - tb, tb, 0), (W, D - tb, H), "wall", outer)

    bw = (W - (nc + 1) * cw) / nc
    bd = (D - (nr + 1) * cw) / nr
    corridor_items = _Placer()
    for i in range(nc):
        for j in range(nr):
            x0 = cw + i * (bw + cw)
            y0 = cw + j * (bd + cw)
            _office_block(b, rng, (x0, y0, x0 + bw, y0 + bd), H, t_wall, walls[int(rng.integers(len(walls)))],
                          carpets, door_mat, frame_mat, desk_mat, chair_mat, cab_mat, pot_mat, plant_mat)
            corridor_items.add((x0, y0, x0 + bw, y0 + bd))
    # A few plants and cabinets against the boundary walls of the perimeter corridors.
    for _ in range(int(rng.integers(3, 7))):
        side = int(rng.integers(4))
        s = float(rng.uniform(1.5, (W if side < 2 else D) - 1.5))
        depth = 0.45
        if side == 0:
            r = (s - 0.3, tb, s + 0.3, tb + depth)
        elif side == 1:
            r = (s - 0.3, D - tb - depth, s + 0.3, D - tb)
        elif side == 2:
            r = (tb, s - 0.3, tb + depth, s + 0.3)
        else:
            r = (W - tb - depth, s - 0.3, W - tb, s + 0.3)
        if not corridor_items.free(r, 1.2):
            continue
        corridor_items.add(r)
        cx, cy = (r[0] + r[2]) / 2, (r[1] + r[3]) / 2
        if rng.random() < 0.6:
            b.add_cylinder((cx, cy), 0.2, 0.4, "furniture", pot_mat, sections=8)
            b.add_ellipsoid((cx, cy, 0.85), (0.35, 0.35, 0.5), "vegetation", plant_mat, subdivisions=1)
        else:
            b.add_box_bounds((r[0], r[1], 0.0), (r[2], r[3], 1.1), "furniture", cab_mat)


def _office_block(b, rng, rect, H, t, wall_mat, carpets, door_mat, frame_mat, desk_mat, chair_mat, cab_mat, pot_mat, plant_mat):
    """One block of rooms enclosed by walls, doors onto the surrounding corridors."""
    bx0, by0, bx1, by1 = rect
    along_x = (bx1 - bx0) >= (by1 - by0)
    long_len = (bx1 - bx0) if along_x else (by1 - by0)
    n_rooms = max(1, int(round(long_len / rng.uniform(4.5, 6.5))))
    cuts = np.linspace(bx0 if along_x else by0, bx1 if along_x else by1, n_rooms + 1)
    door_top = 2.1
    # openings[side] = list of (offset from the side's start, width); sides: 0 y=by0, 1 y=by1, 2 x=bx0, 3 x=bx1
    openings: dict[int, list[tuple[float, float]]] = {0: [], 1: [], 2: [], 3: []}
    doors: list[tuple[int, float, float, tuple]] = []  # (side, centre coordinate along side, width, room rect)
    for k in range(n_rooms):
        if along_x:
            room = (cuts[k], by0, cuts[k + 1], by1)
            sides = [0, 1] + ([2] if k == 0 else []) + ([3] if k == n_rooms - 1 else [])
        else:
            room = (bx0, cuts[k], bx1, cuts[k + 1])
            sides = [2, 3] + ([0] if k == 0 else []) + ([1] if k == n_rooms - 1 else [])
        n_doors = 2 if rng.random() < 0.65 else 1
        chosen = rng.choice(len(sides), size=min(n_doors, len(sides)), replace=False)
        for si in chosen:
            side = sides[int(si)]
            w = float(rng.uniform(1.2, 1.4))
            lo_s, hi_s = (room[0], room[2]) if side in (0, 1) else (room[1], room[3])
            a, c = lo_s + 0.6 + w / 2, hi_s - 0.6 - w / 2
            if c <= a:
                continue
            centre = float(rng.uniform(a, c))
            start = bx0 if side in (0, 1) else by0
            openings[side].append((centre - start, w))
            doors.append((side, centre, w, room))
        carpet = carpets[int(rng.integers(len(carpets)))]
        b.add_quad((room[0] + t / 2, room[1] + t / 2), (room[2] - t / 2, room[3] - t / 2), 0.004, "floor", carpet)

    ends = {0: ((bx0 - t / 2, by0), (bx1 + t / 2, by0)), 1: ((bx0 - t / 2, by1), (bx1 + t / 2, by1)),
            2: ((bx0, by0 + t / 2), (bx0, by1 - t / 2)), 3: ((bx1, by0 + t / 2), (bx1, by1 - t / 2))}
    for side, (p0, p1) in ends.items():
        # offsets were measured from bx0 / by0; the wall starts t/2 earlier (sides 0, 1) or later (2, 3)
        shift = t / 2 if side in (0, 1) else -t / 2
        ops = [(o + shift, w, 0.0, door_top) for o, w in openings[side]]
        b.add_wall(p0, p1, wall_mat, H, t, openings=ops)
    # Partition walls between rooms, half of them with an inner connecting door.
    inner_doors = []
    for k in range(1, n_rooms):
        c = float(cuts[k])
        length = (by1 - by0) if along_x else (bx1 - bx0)
        ops = []
        if rng.random() < 0.5 and length > 3.0:
            w = 1.2
            off = float(rng.uniform(0.7 + w / 2, length - t - 0.7 - w / 2))
            ops = [(off, w, 0.0, door_top)]
            inner_doors.append((k, off, w))
        if along_x:
            b.add_wall((c, by0 + t / 2), (c, by1 - t / 2), wall_mat, H, t, openings=ops)
        else:
            b.add_wall((bx0 + t / 2, c), (bx1 - t / 2, c), wall_mat, H, t, openings=ops)

    # Door frames (jambs + header, class door) and an open door leaf swung into the room.
    for side, centre, w, room in doors:
        horizontal = side in (0, 1)
        line = by0 if side == 0 else by1 if side == 1 else bx0 if side == 2 else bx1
        inward = 1.0 if side in (0, 2) else -1.0
        jt, depth = 0.06, t + 0.04
        for e in (-1.0, 1.0):
            s0 = centre + e * (w / 2 - jt / 2)
            if horizontal:
                b.add_box((s0, line, door_top / 2), (jt, depth, door_top), "door", frame_mat)
            else:
                b.add_box((line, s0, door_top / 2), (depth, jt, door_top), "door", frame_mat)
        if horizontal:
            b.add_box((centre, line, door_top + 0.04), (w, depth, 0.08), "door", frame_mat)
        else:
            b.add_box((line, centre, door_top + 0.04), (depth, w, 0.08), "door", frame_mat)
        leaf_w = w - 2 * jt - 0.05
        hinge = centre - w / 2 + jt + 0.03
        if horizontal:
            b.add_box((hinge, line + inward * (t / 2 + leaf_w / 2), 1.0), (0.04, leaf_w, 2.0), "door", door_mat)
        else:
            b.add_box((line + inward * (t / 2 + leaf_w / 2), hinge, 1.0), (leaf_w, 0.04, 2.0), "door", door_mat)

    # Furniture, per room, avoiding the space in front of doors.
    for k in range(n_rooms):
        room = (cuts[k], by0, cuts[k + 1], by1) if along_x else (bx0, cuts[k], bx1, cuts[k + 1])
        ix0, iy0, ix1, iy1 = room[0] + t / 2, room[1] + t / 2, room[2] - t / 2, room[3] - t / 2
        placer = _Placer()
        for side, centre, w, rm in doors:
            if rm != room:
                continue
            if side == 0:
                placer.add((centre - w / 2 - 0.4, iy0, centre + w / 2 + 0.4, iy0 + 1.6))
            elif side == 1:
                placer.add((centre - w / 2 - 0.4, iy1 - 1.6, centre + w / 2 + 0.4, iy1))
            elif side == 2:
                placer.add((ix0, centre - w / 2 - 0.4, ix0 + 1.6, centre + w / 2 + 0.4))
            else:
                placer.add((ix1 - 1.6, centre - w / 2 - 0.4, ix1, centre + w / 2 + 0.4))
        for kk, off, w in inner_doors:
            c = float(cuts[kk])
            if along_x:
                yc = by0 + t / 2 + off
                placer.add((c - 1.6, yc - w / 2 - 0.4, c + 1.6, yc + w / 2 + 0.4))
            else:
                xc = bx0 + t / 2 + off
                placer.add((xc - w / 2 - 0.4, c - 1.6, xc + w / 2 + 0.4, c + 1.6))
        # Cabinets flush against walls.
        for _ in range(int(rng.integers(1, 4))):
            for _try in range(10):
                side = int(rng.integers(4))
                wd, dp, hh = float(rng.uniform(0.8, 1.6)), 0.45, float(rng.uniform(1.0, 2.0))
                if side in (0, 1):
                    s = float(rng.uniform(ix0 + wd / 2, max(ix1 - wd / 2, ix0 + wd / 2 + 1e-3)))
                    r = (s - wd / 2, iy0, s + wd / 2, iy0 + dp) if side == 0 else (s - wd / 2, iy1 - dp, s + wd / 2, iy1)
                else:
                    s = float(rng.uniform(iy0 + wd / 2, max(iy1 - wd / 2, iy0 + wd / 2 + 1e-3)))
                    r = (ix0, s - wd / 2, ix0 + dp, s + wd / 2) if side == 2 else (ix1 - dp, s - wd / 2, ix1, s + wd / 2)
                if r[0] < ix0 - 1e-6 or r[2] > ix1 + 1e-6 or r[1] < iy0 - 1e-6 or r[3] > iy1 + 1e-6:
                    continue
                if placer.free(r, 0.3):
                    placer.add(r)
                    b.add_box_bounds((r[0], r[1], 0.0), (r[2], r[3], hh), "furniture", cab_mat)
                    break
        # Free-standing desks with a chair, at least 0.9 m from walls and other furniture.
        for _ in range(int(rng.integers(1, 4))):
            for _try in range(15):
                dw, dd = float(rng.uniform(1.2, 1.6)), float(rng.uniform(0.6, 0.8))
                rot = rng.random() < 0.5
                sx, sy = (dd, dw) if rot else (dw, dd)
                cx = float(rng.uniform(ix0 + 0.9 + sx / 2, ix1 - 0.9 - sx / 2)) if ix1 - ix0 > 1.8 + sx else None
                cy = float(rng.uniform(iy0 + 0.9 + sy / 2, iy1 - 0.9 - sy / 2)) if iy1 - iy0 > 1.8 + sy else None
                if cx is None or cy is None:
                    break
                # chair side: +-y for an x-long desk, +-x for a rotated one
                e = 1.0 if rng.random() < 0.5 else -1.0
                if rot:
                    chair = (cx + e * (sx / 2 + 0.3), cy)
                    r = (min(cx - sx / 2, chair[0] - 0.25), cy - sy / 2, max(cx + sx / 2, chair[0] + 0.25), cy + sy / 2)
                else:
                    chair = (cx, cy + e * (sy / 2 + 0.3))
                    r = (cx - sx / 2, min(cy - sy / 2, chair[1] - 0.25), cx + sx / 2, max(cy + sy / 2, chair[1] + 0.25))
                if not placer.free(r, 0.9):
                    continue
                placer.add(r)
                b.add_box((cx, cy, 0.72), (sx, sy, 0.05), "furniture", desk_mat)  # desk top
                b.add_box((cx, cy, 0.35), (sx - 0.1, sy - 0.1, 0.7), "furniture", desk_mat)  # modesty block
                b.add_box((chair[0], chair[1], 0.23), (0.48, 0.48, 0.46), "furniture", chair_mat)
                back = (chair[0] + (e * 0.22 if rot else 0.0), chair[1] + (0.0 if rot else e * 0.22), 0.72)
                b.add_box(back, (0.05, 0.46, 0.5) if rot else (0.46, 0.05, 0.5), "furniture", chair_mat)
                break
        # A plant in a free corner.
        if rng.random() < 0.6:
            corner = [(ix0 + 0.35, iy0 + 0.35), (ix1 - 0.35, iy0 + 0.35), (ix0 + 0.35, iy1 - 0.35), (ix1 - 0.35, iy1 - 0.35)][int(rng.integers(4))]
            r = (corner[0] - 0.25, corner[1] - 0.25, corner[0] + 0.25, corner[1] + 0.25)
            if placer.free(r, 0.3):
                placer.add(r)
                b.add_cylinder(corner, 0.22, 0.45, "furniture", pot_mat, sections=8)
                b.add_ellipsoid((corner[0], corner[1], 0.95), (0.4, 0.4, 0.55), "vegetation", plant_mat)


# ----------------------------------------------------------------------------- warehouse


def _warehouse(b: SceneBuilder, rng) -> None:
    W = float(np.round(rng.uniform(32.0, 40.0), 1))
    D = float(np.round(rng.uniform(26.0, 34.0), 1))
    H = float(rng.uniform(7.0, 9.0))
    b.set_bounds((0.0, 0.0), (W, D))
    concrete = _mat("concrete", "noise", _jitter(rng, (0.58, 0.57, 0.54)), (0.42, 0.41, 0.39), 0.9, contrast=1.8, grain=0.2)
    paint = _mat("floor_paint", "stripes", (0.85, 0.7, 0.15), (0.25, 0.25, 0.25), 0.5, axis="u", duty=0.6, grain=0.15)
    metal = _mat("corrugated", "stripes", _jitter(rng, (0.6, 0.64, 0.68)), (0.42, 0.46, 0.5), 0.6, axis="u", duty=0.5, grain=0.15)
    roof = _mat("roof", "stripes", (0.7, 0.7, 0.7), (0.5, 0.5, 0.52), 0.5, axis="u", duty=0.5, grain=0.12)
    rack_mat = _mat("rack_steel", "stripes", _jitter(rng, (0.85, 0.45, 0.1)), (0.6, 0.3, 0.06), 0.15, axis="v", duty=0.7, grain=0.15)
    board_mat = _mat("rack_board", "noise", (0.55, 0.45, 0.32), (0.4, 0.32, 0.22), 0.2, contrast=1.5, grain=0.15)
    box_mats = [
        _mat("cardboard", "noise", _jitter(rng, (0.66, 0.5, 0.3)), (0.52, 0.38, 0.22), 0.15, contrast=1.6, grain=0.18),
        _mat("crate", "stripes", _jitter(rng, (0.6, 0.52, 0.38)), (0.42, 0.34, 0.22), 0.15, axis="v", duty=0.8, grain=0.18),
        _mat("wrapped", "checker", _jitter(rng, (0.3, 0.45, 0.62)), (0.22, 0.36, 0.52), 0.2, grain=0.15),
    ]
    pallet_mat = _mat("pallet", "stripes", (0.62, 0.5, 0.34), (0.3, 0.22, 0.14), 0.2, axis="u", duty=0.7, grain=0.15)
    pillar_mat = _mat("pillar", "brick", (0.6, 0.6, 0.62), (0.85, 0.75, 0.1), 0.5, aspect=1.0, mortar=0.15, offset=0.0, grain=0.12)

    b.add_quad((0, 0), (W, D), 0.0, "floor", concrete)
    b.add_quad((0, 0), (W, D), H, "ceiling", roof, facing_up=False)
    tb = 0.25
    b.add_box_bounds((0, 0, 0), (W, tb, H), "wall", metal)
    b.add_box_bounds((0, D - tb, 0), (W, D, H), "wall", metal)
    b.add_box_bounds((0, tb, 0), (tb, D - tb, H), "wall", metal)
    b.add_box_bounds((W - tb, tb, 0), (W, D - tb, H), "wall", metal)

    perim = float(rng.uniform(2.6, 3.2))
    cross = float(rng.uniform(3.4, 4.2))
    aisle = float(rng.uniform(2.4, 3.0))
    loading = float(rng.uniform(5.0, 7.0))  # open loading zone at the y = D end
    n_sec = 2 if W < 36 else 3
    sec_len = (W - 2 * perim - (n_sec - 1) * cross) / n_sec
    y = perim
    y_end = D - loading
    rows: list[tuple[float, float]] = []
    while True:
        depth = 1.0 if rng.random() < 0.5 else 2.0
        if y + depth > y_end - 0.5:
            break
        rows.append((y, depth))
        y += depth + aisle
    for s in range(n_sec):
        x0 = perim + s * (sec_len + cross)
        for ry, depth in rows:
            _rack(b, rng, x0, ry, sec_len, depth, rack_mat, board_mat, box_mats)
    # Painted lines along the cross aisles and pillars on their centre lines.
    for s in range(1, n_sec):
        xc = perim + s * sec_len + (s - 0.5) * cross
        b.add_quad((xc - cross / 2 + 0.15, perim - 1.0), (xc - cross / 2 + 0.3, y_end), 0.003, "floor", paint)
        b.add_quad((xc + cross / 2 - 0.3, perim - 1.0), (xc + cross / 2 - 0.15, y_end), 0.003, "floor", paint)
        for ry, depth in rows[1::2]:
            yc = ry - aisle / 2
            b.add_box((xc, yc, H / 2), (0.45, 0.45, H), "wall", pillar_mat)
    # Loading zone: pallets with stacked boxes, spaced for the robot to weave between.
    placer = _Placer()
    for _ in range(int(rng.integers(5, 10))):
        for _try in range(20):
            cx = float(rng.uniform(perim + 1.0, W - perim - 1.0))
            cy = float(rng.uniform(y_end + 1.3, D - tb - 1.0))
            r = (cx - 0.6, cy - 0.5, cx + 0.6, cy + 0.5)
            if not placer.free(r, 1.4):
                continue
            placer.add(r)
            b.add_box((cx, cy, 0.07), (1.2, 1.0, 0.14), "furniture", pallet_mat)
            z = 0.14
            for _k in range(int(rng.integers(1, 4))):
                hh = float(rng.uniform(0.35, 0.7))
                b.add_box((cx + rng.uniform(-0.05, 0.05), cy + rng.uniform(-0.05, 0.05), z + hh / 2),
                          (float(rng.uniform(0.8, 1.15)), float(rng.uniform(0.7, 0.95)), hh), "furniture",
                          box_mats[int(rng.integers(len(box_mats)))], yaw=float(rng.uniform(-0.1, 0.1)))
                z += hh
            break


def _rack(b, rng, x0, y0, length, depth, rack_mat, board_mat, box_mats) -> None:
    """A shelving row along x: uprights at every bay, shelf boards at each level, boxes on shelves."""
    levels = int(rng.integers(3, 5))
    level_h = float(rng.uniform(0.9, 1.2))
    top = 0.1 + levels * level_h
    n_bays = max(1, int(round(length / rng.uniform(2.4, 2.9))))
    bay = length / n_bays
    for k in range(n_bays + 1):
        xk = x0 + k * bay
        xk = min(max(xk, x0 + 0.05), x0 + length - 0.05)
        for yk in (y0 + 0.05, y0 + depth - 0.05):
            b.add_box((xk, yk, top / 2), (0.1, 0.1, top), "furniture", rack_mat)
    for lv in range(levels):
        zb = 0.1 + lv * level_h
        b.add_box((x0 + length / 2, y0 + depth / 2, zb), (length, depth, 0.06), "furniture", board_mat)
        for k in range(n_bays):
            if rng.random() < 0.35:
                continue
            bx = float(rng.uniform(0.5, min(bay - 0.3, 1.4)))
            bh = float(rng.uniform(0.3, level_h - 0.15))
            cx = x0 + (k + 0.5) * bay + float(rng.uniform(-0.2, 0.2))
            b.add_box((cx, y0 + depth / 2, zb + 0.03 + bh / 2), (bx, depth - 0.1, bh), "furniture",
                      box_mats[int(rng.integers(len(box_mats)))])
    b.add_box((x0 + length / 2, y0 + depth / 2, top), (length, depth, 0.06), "furniture", board_mat)


# ----------------------------------------------------------------------------- park


def _park(b: SceneBuilder, rng) -> None:
    S = float(np.round(rng.uniform(32.0, 40.0), 1))
    b.set_bounds((0.0, 0.0), (S, S))
    trees = _tree_materials(rng)
    grass = _mat("grass", "noise", _jitter(rng, (0.32, 0.52, 0.2), 0.04), (0.2, 0.36, 0.12), 0.5, contrast=1.8, grain=0.28)
    paving = _mat("paving", "brick", _jitter(rng, (0.68, 0.62, 0.55)), (0.45, 0.42, 0.38), 0.35, aspect=1.0, mortar=0.08, offset=0.0, grain=0.15)
    gravel = _mat("gravel", "noise", _jitter(rng, (0.7, 0.64, 0.52)), (0.5, 0.45, 0.36), 0.12, contrast=1.6, grain=0.25)
    hedge = _mat("hedge", "noise", _jitter(rng, (0.3, 0.52, 0.22)), (0.1, 0.26, 0.08), 0.18, contrast=2.2, grain=0.35)
    fence = _mat("fence", "stripes", (0.55, 0.42, 0.3), (0.38, 0.28, 0.18), 0.2, axis="u", duty=0.8, grain=0.18)
    bench_mat = _mat("bench", "stripes", (0.55, 0.36, 0.2), (0.3, 0.2, 0.1), 0.1, axis="v", duty=0.7, grain=0.15)
    rock_mat = _mat("rock", "noise", _jitter(rng, (0.55, 0.54, 0.5)), (0.35, 0.34, 0.32), 0.25, contrast=1.8, grain=0.22)
    pole_mat = _mat("lamp_pole", "stripes", (0.2, 0.22, 0.24), (0.35, 0.37, 0.4), 0.4, axis="v", duty=0.8, grain=0.1)

    b.add_quad((-8, -8), (S + 8, S + 8), 0.0, "terrain", grass)
    # Paths: a rectangular loop plus one crossing in each direction.
    inset = float(rng.uniform(4.0, 6.0))
    pw = float(rng.uniform(2.0, 2.6))
    xm = float(rng.uniform(0.4, 0.6) * S)
    ym = float(rng.uniform(0.4, 0.6) * S)
    path_mat = paving if rng.random() < 0.6 else gravel
    segs = [((inset, inset), (S - inset, inset)), ((inset, S - inset), (S - inset, S - inset)),
            ((inset, inset), (inset, S - inset)), ((S - inset, inset), (S - inset, S - inset)),
            ((xm, inset), (xm, S - inset)), ((inset, ym), (S - inset, ym))]
    # A diagonal-ish shortcut path from a corner to the centre makes more route alternatives.
    for (a, c) in segs:
        lo = (min(a[0], c[0]) - pw / 2, min(a[1], c[1]) - pw / 2)
        hi = (max(a[0], c[0]) + pw / 2, max(a[1], c[1]) + pw / 2)
        b.add_quad(lo, hi, 0.01, "sidewalk", path_mat)

    def path_dist(p) -> float:
        return min(_segment_dist(p, a, c) for a, c in segs)

    # Boundary: hedge with a fence inside it, trees outside for the skyline.
    hh = float(rng.uniform(1.6, 2.2))
    b.add_box_bounds((0, 0, 0), (S, 0.8, hh), "vegetation", hedge)
    b.add_box_bounds((0, S - 0.8, 0), (S, S, hh), "vegetation", hedge)
    b.add_box_bounds((0, 0.8, 0), (0.8, S - 0.8, hh), "vegetation", hedge)
    b.add_box_bounds((S - 0.8, 0.8, 0), (S, S - 0.8, hh), "vegetation", hedge)
    _outer_trees(b, rng, (0, 0), (S, S), trees, n=int(rng.integers(14, 22)))

    # Trees off the paths (grass is walkable, so their spacing leaves room to pass).
    pts = _poisson_points(rng, (2.5, 2.5), (S - 2.5, S - 2.5), int(rng.integers(28, 45)), 3.2,
                          lambda p: path_dist(p) > pw / 2 + 1.4)
    for p in pts:
        _tree(b, rng, p, trees)
    taken = [np.asarray(p) for p in pts]

    def clear(p, r) -> bool:
        return not taken or float(np.min(np.linalg.norm(np.asarray(taken) - p, axis=1))) > r

    # Benches beside the paths, facing them.
    for (a, c) in segs:
        a, c = np.asarray(a, float), np.asarray(c, float)
        horizontal = abs(c[1] - a[1]) < 1e-6
        for _ in range(int(rng.integers(0, 3))):
            s = float(rng.uniform(0.2, 0.8))
            p = a + (c - a) * s
            e = 1.0 if rng.random() < 0.5 else -1.0
            off = pw / 2 + 0.45
            q = p + (np.array([0.0, e * off]) if horizontal else np.array([e * off, 0.0]))
            if not clear(q, 2.5) or path_dist(q) < pw / 2 + 0.3:
                continue
            taken.append(q)
            size = (1.6, 0.45, 0.08) if horizontal else (0.45, 1.6, 0.08)
            b.add_box((q[0], q[1], 0.45), size, "furniture", bench_mat)
            b.add_box((q[0], q[1], 0.2), (size[0] * 0.9, size[1] * 0.6, 0.4), "furniture", bench_mat)
            back = q + (np.array([0.0, e * 0.22]) if horizontal else np.array([e * 0.22, 0.0]))
            b.add_box((back[0], back[1], 0.72), (1.6, 0.06, 0.45) if horizontal else (0.06, 1.6, 0.45), "furniture", bench_mat)
    # Lamp posts at path edges.
    for (a, c) in segs[:4]:
        a, c = np.asarray(a, float), np.asarray(c, float)
        n = int(np.linalg.norm(c - a) // 9)
        for k in range(1, n + 1):
            p = a + (c - a) * k / (n + 1)
            horizontal = abs(c[1] - a[1]) < 1e-6
            q = p + (np.array([0.0, pw / 2 + 0.25]) if horizontal else np.array([pw / 2 + 0.25, 0.0]))
            if not clear(q, 1.0):
                continue
            taken.append(q)
            b.add_cylinder(q, 0.07, 3.6, "pole", pole_mat, sections=6)
            b.add_box((q[0], q[1], 3.7), (0.35, 0.35, 0.2), "pole", pole_mat)
    # Rocks on the grass and a short fence stretch along one path for variety.
    for p in _poisson_points(rng, (3, 3), (S - 3, S - 3), int(rng.integers(6, 12)), 3.0,
                             lambda p: path_dist(p) > pw / 2 + 1.0 and clear(p, 2.2)):
        _rock(b, rng, p, rock_mat, float(rng.uniform(0.3, 0.8)))
        taken.append(p)
    (a, c) = segs[int(rng.integers(4))]
    a, c = np.asarray(a, float), np.asarray(c, float)
    horizontal = abs(c[1] - a[1]) < 1e-6
    s0, s1 = sorted(rng.uniform(0.15, 0.85, 2))
    p0, p1 = a + (c - a) * s0, a + (c - a) * s1
    off = np.array([0.0, -(pw / 2 + 0.2)]) if horizontal else np.array([-(pw / 2 + 0.2), 0.0])
    if np.linalg.norm(p1 - p0) > 1.0:
        b.add_wall(p0 + off, p1 + off, fence, 0.9, 0.06)


# ----------------------------------------------------------------------------- street


def _street(b: SceneBuilder, rng) -> None:
    S = float(np.round(rng.uniform(40.0, 46.0), 1))
    b.set_bounds((0.0, 0.0), (S, S))
    rw = float(rng.uniform(6.0, 7.0))  # road width (two lanes)
    sw = float(rng.uniform(2.2, 3.0))  # sidewalk width
    asphalt = _mat("asphalt", "noise", _jitter(rng, (0.3, 0.3, 0.31), 0.03), (0.18, 0.18, 0.19), 0.3, contrast=1.6, grain=0.25)
    lane = _mat("lane_paint", "plain", (0.92, 0.92, 0.88), (0.8, 0.8, 0.75), 1.0, grain=0.1)
    zebra_x = _mat("zebra_x", "stripes", (0.92, 0.92, 0.9), (0.3, 0.3, 0.31), 0.8, axis="u", duty=0.5, grain=0.12)
    zebra_y = _mat("zebra_y", "stripes", (0.92, 0.92, 0.9), (0.3, 0.3, 0.31), 0.8, axis="v", duty=0.5, grain=0.12)
    pavement = _mat("pavement", "brick", _jitter(rng, (0.66, 0.64, 0.6)), (0.45, 0.44, 0.42), 0.5, aspect=1.0, mortar=0.05, offset=0.5, grain=0.15)
    facades = [
        _mat("facade_brick", "brick", _jitter(rng, (0.6, 0.3, 0.22)), (0.75, 0.72, 0.68), 0.3, aspect=2.0, mortar=0.1, offset=0.5, grain=0.12),
        _mat("facade_windows_a", "windows", _jitter(rng, (0.78, 0.74, 0.66)), (0.2, 0.28, 0.38), 2.2, floor_height=3.2, window_w=0.55, window_h=0.5, sill=0.9, grain=0.12),
        _mat("facade_windows_b", "windows", _jitter(rng, (0.5, 0.52, 0.56)), (0.15, 0.2, 0.3), 1.6, floor_height=3.0, window_w=0.7, window_h=0.55, sill=0.8, grain=0.12),
        _mat("facade_windows_c", "windows", _jitter(rng, (0.7, 0.55, 0.42)), (0.22, 0.24, 0.3), 2.6, floor_height=3.4, window_w=0.45, window_h=0.5, sill=1.0, grain=0.12),
    ]
    car_mats = [
        _mat(f"car_{i}", "stripes", _jitter(rng, c, 0.05), tuple(0.6 * np.asarray(c)), 0.5, axis="v", duty=0.85, grain=0.1)
        for i, c in enumerate([(0.7, 0.1, 0.1), (0.1, 0.25, 0.6), (0.8, 0.8, 0.82), (0.15, 0.15, 0.17), (0.2, 0.5, 0.3)])
    ]
    glass = _mat("car_glass", "noise", (0.2, 0.25, 0.3), (0.35, 0.42, 0.5), 0.3, contrast=1.5, grain=0.1)
    tyre = _mat("tyre", "stripes", (0.1, 0.1, 0.1), (0.2, 0.2, 0.2), 0.08, axis="u", duty=0.5, grain=0.1)
    pole_mat = _mat("street_pole", "stripes", (0.4, 0.42, 0.44), (0.25, 0.26, 0.28), 0.5, axis="v", duty=0.8, grain=0.1)
    bin_mat = _mat("bin", "stripes", (0.15, 0.35, 0.2), (0.1, 0.25, 0.14), 0.15, axis="v", duty=0.6, grain=0.12)
    trees = _tree_materials(rng)
    planter = _mat("planter", "brick", (0.55, 0.55, 0.55), (0.4, 0.4, 0.4), 0.2, aspect=2.0, mortar=0.1, offset=0.5, grain=0.12)

    # Ground: sidewalk paving everywhere, roads on top.
    b.add_quad((0, 0), (S, S), 0.0, "sidewalk", pavement)
    centres = []
    for _ in range(2):
        c1 = float(S / 3 + rng.uniform(-2.0, 2.0))
        c2 = float(2 * S / 3 + rng.uniform(-2.0, 2.0))
        centres.append((c1, c2))
    xs, ys = centres  # x-positions of the roads running along y; y-positions of the roads along x
    for yc in ys:
        b.add_quad((0, yc - rw / 2), (S, yc + rw / 2), 0.01, "road", asphalt)
    for xc in xs:
        b.add_quad((xc - rw / 2, 0), (xc + rw / 2, S), 0.01, "road", asphalt)

    def in_junction(x, y, pad=0.0) -> bool:
        return any(abs(x - xc) < rw / 2 + pad for xc in xs) and any(abs(y - yc) < rw / 2 + pad for yc in ys)

    # Dashed centre lines (skipping junctions) and zebra crossings next to each junction.
    dash, gap = 2.0, 2.0
    for yc in ys:
        x = 0.5
        while x + dash < S - 0.5:
            if not in_junction(x, yc, 0.5) and not in_junction(x + dash, yc, 0.5):
                b.add_quad((x, yc - 0.07), (x + dash, yc + 0.07), 0.02, "road", lane)
            x += dash + gap
    for xc in xs:
        y = 0.5
        while y + dash < S - 0.5:
            if not in_junction(xc, y, 0.5) and not in_junction(xc, y + dash, 0.5):
                b.add_quad((xc - 0.07, y), (xc + 0.07, y + dash), 0.02, "road", lane)
            y += dash + gap
    for xc in xs:
        for yc in ys:
            for e in (-1.0, 1.0):
                # crossing the road along y, just outside the junction (bars parallel to y -> vary with x)
                y0 = yc + e * (rw / 2 + 0.3)
                b.add_quad((xc - rw / 2, min(y0, y0 + e * 2.5)), (xc + rw / 2, max(y0, y0 + e * 2.5)), 0.02, "road", zebra_x)
                x0 = xc + e * (rw / 2 + 0.3)
                b.add_quad((min(x0, x0 + e * 2.5), yc - rw / 2), (max(x0, x0 + e * 2.5), yc + rw / 2), 0.02, "road", zebra_y)

    # Building blocks between the road corridors; the outer blocks reach the world's edge.
    edges_x = [0.0] + [v for xc in xs for v in (xc - rw / 2 - sw, xc + rw / 2 + sw)] + [S]
    edges_y = [0.0] + [v for yc in ys for v in (yc - rw / 2 - sw, yc + rw / 2 + sw)] + [S]
    plaza = rng.random() < 0.5
    for i in range(3):
        for j in range(3):
            x0, x1 = edges_x[2 * i], edges_x[2 * i + 1]
            y0, y1 = edges_y[2 * j], edges_y[2 * j + 1]
            if i == 1 and j == 1 and plaza:
                _plaza(b, rng, (x0, y0, x1, y1), trees, planter, bin_mat)
                continue
            along_x = (x1 - x0) >= (y1 - y0)
            n = int(rng.integers(1, 4))
            cuts = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0.25, 0.75, n - 1)]))
            for k in range(n):
                if along_x:
                    lo, hi = (x0 + cuts[k] * (x1 - x0), y0), (x0 + cuts[k + 1] * (x1 - x0), y1)
                else:
                    lo, hi = (x0, y0 + cuts[k] * (y1 - y0)), (x1, y0 + cuts[k + 1] * (y1 - y0))
                if hi[0] - lo[0] < 0.5 or hi[1] - lo[1] < 0.5:
                    continue
                h = float(rng.uniform(6.0, 18.0))
                b.add_box_bounds((lo[0], lo[1], 0.0), (hi[0], hi[1], h), "building", facades[int(rng.integers(len(facades)))])
    # Road ends at the world's edge are closed by low facades (no view past the world).
    for xc in xs:
        for y0, y1 in ((0.0, 0.4), (S - 0.4, S)):
            b.add_box_bounds((xc - rw / 2 - sw, y0, 0), (xc + rw / 2 + sw, y1, 7.0), "building", facades[0])
    for yc in ys:
        for x0, x1 in ((0.0, 0.4), (S - 0.4, S)):
            b.add_box_bounds((x0, yc - rw / 2 - sw, 0), (x1, yc + rw / 2 + sw, 7.0), "building", facades[0])

    # Parked cars in the kerb-side lanes, away from junctions and crossings.
    def car(cx, cy, along_x_road: bool, mat):
        L, Wc = float(rng.uniform(3.8, 4.6)), float(rng.uniform(1.7, 1.9))
        sx, sy = (L, Wc) if along_x_road else (Wc, L)
        b.add_box((cx, cy, 0.65), (sx, sy, 0.7), "vehicle", mat)
        cab = (sx * 0.55, sy * 0.9) if along_x_road else (sx * 0.9, sy * 0.55)
        b.add_box((cx, cy, 1.25), (cab[0], cab[1], 0.5), "vehicle", glass)
        for ex in (-1, 1):
            for ey in (-1, 1):
                if along_x_road:
                    p0 = (cx + ex * L * 0.32, cy + ey * (Wc / 2 - 0.12), 0.33)
                    p1 = (p0[0], p0[1] + ey * 0.22, 0.33)
                else:
                    p0 = (cx + ex * (Wc / 2 - 0.12), cy + ey * L * 0.32, 0.33)
                    p1 = (p0[0] + ex * 0.22, p0[1], 0.33)
                b.add_cylinder_between(p0, p1, 0.32, "vehicle", tyre, sections=8)

    for yc in ys:
        for e in (-1.0, 1.0):
            lane_c = yc + e * (rw / 2 - 1.1)
            x = float(rng.uniform(1.0, 5.0))
            while x < S - 3.0:
                if rng.random() < 0.45 and not in_junction(x, yc, 4.5) and x > 3.0:
                    car(x, lane_c, True, car_mats[int(rng.integers(len(car_mats)))])
                    x += 5.5
                else:
                    x += float(rng.uniform(3.0, 7.0))
    for xc in xs:
        for e in (-1.0, 1.0):
            lane_c = xc + e * (rw / 2 - 1.1)
            y = float(rng.uniform(1.0, 5.0))
            while y < S - 3.0:
                if rng.random() < 0.45 and not in_junction(xc, y, 4.5) and y > 3.0:
                    car(lane_c, y, False, car_mats[int(rng.integers(len(car_mats)))])
                    y += 5.5
                else:
                    y += float(rng.uniform(3.0, 7.0))

    # Street lights and sign poles at the kerb, bins against facades.
    for yc in ys:
        for e in (-1.0, 1.0):
            py = yc + e * (rw / 2 + 0.3)
            for x in np.arange(float(rng.uniform(3, 8)), S - 2, float(rng.uniform(9, 13))):
                if in_junction(x, yc, sw + 0.5):
                    continue
                b.add_cylinder((x, py), 0.08, 4.5, "pole", pole_mat, sections=6)
                b.add_box((x, py - e * 0.5, 4.55), (0.3, 1.1, 0.12), "pole", pole_mat)
    for xc in xs:
        for e in (-1.0, 1.0):
            px = xc + e * (rw / 2 + 0.3)
            for y in np.arange(float(rng.uniform(3, 8)), S - 2, float(rng.uniform(9, 13))):
                if in_junction(xc, y, sw + 0.5):
                    continue
                b.add_cylinder((px, y), 0.08, 4.5, "pole", pole_mat, sections=6)
                b.add_box((px - e * 0.5, y, 4.55), (1.1, 0.3, 0.12), "pole", pole_mat)
    for _ in range(int(rng.integers(4, 9))):
        yc = ys[int(rng.integers(2))]
        e = 1.0 if rng.random() < 0.5 else -1.0
        x = float(rng.uniform(3, S - 3))
        if in_junction(x, yc, sw + 1.0):
            continue
        py = yc + e * (rw / 2 + sw - 0.35)
        b.add_cylinder((x, py), 0.28, 0.9, "furniture", bin_mat, sections=8)


def _plaza(b, rng, rect, trees, planter, bin_mat) -> None:
    """The central block as an open square: trees in planters, benches, a fountain block."""
    x0, y0, x1, y1 = rect
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    fountain = _mat("fountain", "brick", (0.7, 0.7, 0.72), (0.5, 0.5, 0.52), 0.25, aspect=2.0, mortar=0.1, offset=0.5, grain=0.12)
    water = _mat("water", "noise", (0.3, 0.45, 0.6), (0.2, 0.32, 0.48), 0.2, contrast=1.5, grain=0.15)
    r = float(min(x1 - x0, y1 - y0) * 0.15)
    b.add_cylinder((cx, cy), r, 0.6, "furniture", fountain, sections=12)
    b.add_cylinder((cx, cy), r * 0.85, 0.02, "furniture", water, z0=0.6, sections=12)
    for ex in (-1, 1):
        for ey in (-1, 1):
            p = (cx + ex * (x1 - x0) * 0.3, cy + ey * (y1 - y0) * 0.3)
            b.add_box((p[0], p[1], 0.25), (1.2, 1.2, 0.5), "furniture", planter)
            _tree(b, rng, p, trees, kind="broadleaf")


# ----------------------------------------------------------------------------- forest


def _forest(b: SceneBuilder, rng) -> None:
    S = float(np.round(rng.uniform(30.0, 38.0), 1))
    b.set_bounds((0.0, 0.0), (S, S))
    trees = _tree_materials(rng)
    dirt = _mat("dirt", "noise", _jitter(rng, (0.42, 0.33, 0.22), 0.04), (0.26, 0.2, 0.12), 0.45, contrast=2.0, grain=0.3)
    moss = _mat("moss", "noise", _jitter(rng, (0.3, 0.4, 0.18), 0.04), (0.18, 0.26, 0.1), 0.3, contrast=2.0, grain=0.3)
    litter = _mat("leaf_litter", "noise", _jitter(rng, (0.5, 0.36, 0.2), 0.04), (0.32, 0.2, 0.1), 0.15, contrast=2.2, grain=0.3)
    trail = _mat("trail", "noise", (0.55, 0.46, 0.34), (0.4, 0.33, 0.24), 0.25, contrast=1.6, grain=0.25)
    rock_mat = _mat("forest_rock", "noise", _jitter(rng, (0.5, 0.5, 0.47)), (0.3, 0.3, 0.29), 0.2, contrast=2.0, grain=0.25)
    cliff = _mat("cliff", "noise", (0.45, 0.42, 0.38), (0.28, 0.26, 0.24), 0.6, contrast=2.0, grain=0.25)
    bush_mat = _mat("bush", "noise", _jitter(rng, (0.2, 0.38, 0.14)), (0.1, 0.22, 0.06), 0.2, contrast=2.0, grain=0.3)
    log_mat = _mat("log", "stripes", (0.4, 0.3, 0.2), (0.28, 0.2, 0.12), 0.1, axis="u", duty=0.5, grain=0.25)

    b.add_quad((-8, -8), (S + 8, S + 8), 0.0, "terrain", dirt)
    # Uneven-looking ground: overlapping patches of moss and leaf litter (walkable, flat).
    # Few and moderate in size: overlapping ground quads slow every downward ray (measured).
    for _ in range(int(rng.integers(5, 9))):
        c = rng.uniform(0, S, 2)
        half = rng.uniform(1.5, 4.0, 2)
        lo, hi = np.maximum(c - half, 0.0), np.minimum(c + half, S)
        b.add_quad(tuple(lo), tuple(hi), float(rng.uniform(0.003, 0.008)), "terrain", moss if rng.random() < 0.5 else litter)
    # Trails: a loop through four jittered waypoints plus one crossing; kept clear of trees.
    m = S * 0.22
    loop = [np.array([m, m]), np.array([S - m, m]), np.array([S - m, S - m]), np.array([m, S - m])]
    loop = [p + rng.uniform(-2.5, 2.5, 2) for p in loop]
    segs = [(loop[k], loop[(k + 1) % 4]) for k in range(4)]
    segs.append((loop[0] + (loop[1] - loop[0]) * rng.uniform(0.3, 0.7), loop[3] + (loop[2] - loop[3]) * rng.uniform(0.3, 0.7)))
    tw = float(rng.uniform(1.4, 2.0))
    for a, c in segs:
        d = c - a
        length = float(np.linalg.norm(d))
        mid = (a + c) / 2
        b.add_box((mid[0], mid[1], 0.005), (length + tw, tw, 0.01), "terrain", trail, yaw=math.atan2(d[1], d[0]))

    def trail_dist(p) -> float:
        return min(_segment_dist(p, a, c) for a, c in segs)

    # Boundary cliffs, trees outside for the skyline.
    ch = float(rng.uniform(3.0, 5.0))
    t = 1.0
    b.add_box_bounds((0, 0, 0), (S, t, ch), "rock", cliff)
    b.add_box_bounds((0, S - t, 0), (S, S, ch * rng.uniform(0.8, 1.2)), "rock", cliff)
    b.add_box_bounds((0, t, 0), (t, S - t, ch * rng.uniform(0.8, 1.2)), "rock", cliff)
    b.add_box_bounds((S - t, t, 0), (S, S - t, ch), "rock", cliff)
    _outer_trees(b, rng, (0, 0), (S, S), trees, n=int(rng.integers(16, 24)), margin=(1.5, 5.0))

    # Dense trees of varied size, plus dead trunks; off the trails.
    area = S * S
    pts = _poisson_points(rng, (1.8, 1.8), (S - 1.8, S - 1.8), int(area / rng.uniform(8.0, 11.0)), 1.9,
                          lambda p: trail_dist(p) > tw / 2 + 0.9)
    for p in pts:
        u = rng.random()
        if u < 0.12:
            # dead tree: a bare, slightly tilted trunk
            h = float(rng.uniform(2.0, 4.0))
            tilt = rng.uniform(-0.3, 0.3, 2)
            b.add_cylinder_between((p[0], p[1], 0.0), (p[0] + tilt[0], p[1] + tilt[1], h), float(rng.uniform(0.1, 0.2)),
                                   "vegetation", trees["bark"], sections=6)
        else:
            _tree(b, rng, p, trees, scale=float(rng.uniform(0.7, 1.5)), kind="conifer" if u < 0.55 else "broadleaf")
    taken = [np.asarray(p) for p in pts]

    def clear(p, r) -> bool:
        return float(np.min(np.linalg.norm(np.asarray(taken) - p, axis=1))) > r if taken else True

    def ok(p, r_trail, r_tree) -> bool:
        return trail_dist(p) > tw / 2 + r_trail and clear(p, r_tree)

    for p in _poisson_points(rng, (2, 2), (S - 2, S - 2), int(rng.integers(18, 30)), 2.0, lambda p: ok(p, 0.7, 1.6)):
        _rock(b, rng, p, rock_mat, float(rng.uniform(0.25, 0.9)))
        taken.append(p)
    for p in _poisson_points(rng, (2, 2), (S - 2, S - 2), int(rng.integers(20, 35)), 2.0, lambda p: ok(p, 0.6, 1.4)):
        r = float(rng.uniform(0.35, 0.8))
        b.add_ellipsoid((p[0], p[1], r * 0.5), (r, r * rng.uniform(0.8, 1.2), r * 0.8), "vegetation", bush_mat,
                        yaw=float(rng.uniform(0, math.pi)))
        taken.append(p)
    for p in _poisson_points(rng, (3, 3), (S - 3, S - 3), int(rng.integers(5, 10)), 3.0, lambda p: ok(p, 1.6, 2.2)):
        yaw = float(rng.uniform(0, math.pi))
        length = float(rng.uniform(1.5, 3.5))
        r = float(rng.uniform(0.12, 0.25))
        d = np.array([math.cos(yaw), math.sin(yaw)]) * length / 2
        b.add_cylinder_between((p[0] - d[0], p[1] - d[1], r), (p[0] + d[0], p[1] + d[1], r), r, "vegetation", log_mat, sections=7)
        taken.append(p)
    # Low mounds: visual bumps of the ground, but the robot must go around them.
    for p in _poisson_points(rng, (3, 3), (S - 3, S - 3), int(rng.integers(4, 9)), 3.0, lambda p: ok(p, 1.2, 2.0)):
        r = float(rng.uniform(0.8, 1.6))
        b.add_ellipsoid((p[0], p[1], -0.15), (r, r * rng.uniform(0.7, 1.0), 0.45), "terrain", moss, blocks=True,
                        yaw=float(rng.uniform(0, math.pi)))
        taken.append(p)


_BUILDERS = {"office": _office, "warehouse": _warehouse, "park": _park, "street": _street, "forest": _forest}
assert set(_BUILDERS) == set(FAMILIES)


def family_rng(family: str, seed: int) -> np.random.Generator:
    """The generator behind `build_scene`: seeded by (seed, crc32(family)), independent of global state."""
    return np.random.default_rng([int(seed), zlib.crc32(family.encode("utf-8"))])


def build_scene(family: str, seed: int) -> Scene:
    """Build scene `family` for `seed` (a non-negative int); identical output for identical input."""
    if family not in FAMILIES:
        raise ValueError(f"unknown scene family {family!r}; valid families: {', '.join(FAMILIES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"build_scene: seed={seed!r} must be a non-negative integer")
    info = FAMILIES[family]
    cfg = BuilderConfig(robot_radius=ROBOT_RADIUS_M, camera_height=CAMERA_HEIGHT_M, indoor=info.indoor)
    b = SceneBuilder(family=family, seed=int(seed), config=cfg)
    _BUILDERS[family](b, family_rng(family, int(seed)))
    return b.build()
