"""`SceneBuilder`: primitives tagged with a semantic class and a material -> `Scene`
(DESIGN.md section 2, procedural 3D scene benchmark).

Every primitive is a small convex mesh (box, cylinder, cone, ellipsoid, horizontal quad).
`build()` concatenates them into one trimesh (face order = insertion order, never merged or
re-ordered, so `face_class[f]` and `face_material[f]` stay aligned with face f), and computes
the robot's occupancy grid from the footprints of blocking primitives:

* a primitive blocks when its class is not walkable ground (floor, road, sidewalk, terrain)
  and its lowest point is below `block_height` (a camera robot can pass under a desk top
  only if it is modelled that way; a door lintel or a tree canopy does not block);
  `blocks=True/False` overrides this (e.g. a terrain mound that the robot must avoid);
* its footprint is the convex hull of its vertices below `block_height` projected to xy;
  a cell is marked when its centre lies within half a cell of the footprint, so thin poles
  are never lost between cell centres;
* marked cells are inflated by `robot_radius` (Euclidean distance transform), and the grid
  border is blocked, so a free cell is one where the robot's disc fits.

Shapes: V vertices, F faces, C primitives, (GY, GX) grid cells.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from navwm.constants import CLASS_ID
from navwm.scenes.scene import Material, OccupancyGrid, Scene
from navwm.scenes.textures import MaterialTable, evaluate, validate_material

WALKABLE_CLASSES: tuple[str, ...] = ("floor", "road", "sidewalk", "terrain")
# Distances are compared with this slack (metres) so that 3 cells * 0.1 m counts as 0.3 m and
# the grid stays symmetric under floating-point rounding.
_EPS = 1e-6


@dataclass(frozen=True)
class BuilderConfig:
    """Robot / grid settings baked into the built `Scene`."""

    resolution: float = 0.1  # occupancy cell size, metres
    robot_radius: float = 0.3  # metres; obstacles are inflated by it
    camera_height: float = 0.5  # metres above the floor
    block_height: float = 1.0  # primitives reaching below this height block the robot
    indoor: bool = False

    def __post_init__(self) -> None:
        for name in ("resolution", "robot_radius", "camera_height", "block_height"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"BuilderConfig: {name}={value!r} must be a positive number of metres")


def _box_mesh(size) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box(extents=size)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _convex_hull_2d(pts: np.ndarray) -> np.ndarray:
    """Andrew's monotone chain: (n, 2) -> (h, 2) counter-clockwise hull (h >= 1)."""
    pts = np.unique(np.round(pts, 9), axis=0)
    if len(pts) <= 2:
        return pts
    order = np.lexsort((pts[:, 1], pts[:, 0]))
    pts = pts[order]

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[np.ndarray] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[np.ndarray] = []
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points q (n, 2) to segment a-b -> (n,)."""
    ab = b - a
    denom = float(ab @ ab)
    t = np.zeros(len(q)) if denom == 0 else np.clip(((q - a) @ ab) / denom, 0.0, 1.0)
    return np.linalg.norm(q - (a + t[:, None] * ab), axis=1)


def rasterize_footprint(hull: np.ndarray, occupied: np.ndarray, origin: np.ndarray, res: float, margin: float) -> None:
    """Mark (in place) cells whose centre lies within `margin` of the convex polygon `hull` (h, 2)."""
    gy, gx = occupied.shape
    lo = hull.min(axis=0) - margin
    hi = hull.max(axis=0) + margin
    c0 = max(int(math.floor((lo[0] - origin[0]) / res)), 0)
    c1 = min(int(math.ceil((hi[0] - origin[0]) / res)), gx - 1)
    r0 = max(int(math.floor((lo[1] - origin[1]) / res)), 0)
    r1 = min(int(math.ceil((hi[1] - origin[1]) / res)), gy - 1)
    if c1 < c0 or r1 < r0:
        return
    xs = origin[0] + (np.arange(c0, c1 + 1) + 0.5) * res
    ys = origin[1] + (np.arange(r0, r1 + 1) + 0.5) * res
    qx, qy = np.meshgrid(xs, ys)  # (nr, nc)
    q = np.stack([qx.ravel(), qy.ravel()], axis=1)  # (n, 2)
    if len(hull) >= 3:
        inside = np.ones(len(q), bool)
        for i in range(len(hull)):
            a, b = hull[i], hull[(i + 1) % len(hull)]
            inside &= (b[0] - a[0]) * (q[:, 1] - a[1]) - (b[1] - a[1]) * (q[:, 0] - a[0]) >= 0
        dist = np.full(len(q), np.inf)
        for i in range(len(hull)):
            dist = np.minimum(dist, _segment_distance(q, hull[i], hull[(i + 1) % len(hull)]))
        hit = inside | (dist <= margin + _EPS)
    else:
        # Degenerate footprint (a point or a segment, e.g. a zero-width board).
        a, b = hull[0], hull[-1]
        hit = _segment_distance(q, a, b) <= margin + _EPS
    occupied[r0 : r1 + 1, c0 : c1 + 1] |= hit.reshape(qx.shape)


class SceneBuilder:
    """Accumulates class- and material-tagged primitives; `build()` returns a `Scene`."""

    def __init__(self, family: str = "custom", seed: int = 0, config: BuilderConfig | None = None):
        self.family = family
        self.seed = int(seed)
        self.config = config or BuilderConfig()
        self._verts: list[np.ndarray] = []  # per primitive (v, 3)
        self._faces: list[np.ndarray] = []  # per primitive (f, 3), local vertex ids
        self._cls: list[int] = []  # per primitive class id
        self._mat: list[int] = []  # per primitive material id
        self._blocks: list[bool] = []
        self.materials: list[Material] = []
        self._mat_index: dict[str, int] = {}
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None
        self.num_faces = 0

    # ------------------------------------------------------------------ registration

    def material(self, m: Material | int) -> int:
        """Register a material (deduplicated by name) -> its index."""
        if isinstance(m, (int, np.integer)):
            if not 0 <= int(m) < len(self.materials):
                raise ValueError(f"SceneBuilder: material index {m} out of range ({len(self.materials)} materials)")
            return int(m)
        if not isinstance(m, Material):
            raise ValueError(f"SceneBuilder: expected a Material or an index, got {type(m).__name__}")
        if m.name in self._mat_index:
            i = self._mat_index[m.name]
            if self.materials[i] != m:
                raise ValueError(f"SceneBuilder: two different materials are both named {m.name!r}")
            return i
        validate_material(m)
        self._mat_index[m.name] = len(self.materials)
        self.materials.append(m)
        return len(self.materials) - 1

    def set_bounds(self, lo_xy, hi_xy) -> None:
        """Extent of the occupancy grid (world xy); default: the xy bounds of all geometry."""
        lo = np.asarray(lo_xy, np.float64)
        hi = np.asarray(hi_xy, np.float64)
        if lo.shape != (2,) or hi.shape != (2,) or not np.all(hi > lo):
            raise ValueError(f"SceneBuilder.set_bounds: need lo < hi as (x, y) pairs, got {lo_xy!r}, {hi_xy!r}")
        self._bounds = (lo, hi)

    def add_mesh(self, vertices, faces, cls: str, material: Material | int, blocks: bool | None = None) -> int:
        """Add a convex mesh (vertices (v, 3) world metres, faces (f, 3)) -> primitive index."""
        if cls not in CLASS_ID or cls == "sky":
            valid = ", ".join(c for c in CLASS_ID if c != "sky")
            raise ValueError(f"SceneBuilder: unknown semantic class {cls!r}; valid: {valid}")
        v = np.asarray(vertices, np.float64).reshape(-1, 3)
        f = np.asarray(faces, np.int64).reshape(-1, 3)
        if len(f) == 0 or f.min() < 0 or f.max() >= len(v) or not np.all(np.isfinite(v)):
            raise ValueError(f"SceneBuilder.add_mesh: bad geometry for class {cls!r} ({len(v)} vertices, {len(f)} faces)")
        mid = self.material(material)
        if blocks is None:
            blocks = cls not in WALKABLE_CLASSES and float(v[:, 2].min()) < self.config.block_height
        self._verts.append(v)
        self._faces.append(f)
        self._cls.append(CLASS_ID[cls])
        self._mat.append(mid)
        self._blocks.append(bool(blocks))
        self.num_faces += len(f)
        return len(self._cls) - 1

    # ------------------------------------------------------------------ primitives

    def add_box(self, center, size, cls: str, material, yaw: float = 0.0, blocks: bool | None = None) -> int:
        """Box with centre (x, y, z), extents (sx, sy, sz) along its own axes, rotated by yaw about z."""
        size = np.asarray(size, np.float64)
        if size.shape != (3,) or np.any(size <= 0):
            raise ValueError(f"SceneBuilder.add_box: size={size.tolist()} must be 3 positive extents")
        v, f = _box_mesh(size)
        v = v @ _yaw_matrix(yaw).T + np.asarray(center, np.float64)
        return self.add_mesh(v, f, cls, material, blocks)

    def add_box_bounds(self, lo, hi, cls: str, material, blocks: bool | None = None) -> int:
        """Axis-aligned box from its min corner lo (3,) to max corner hi (3,)."""
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        return self.add_box((lo + hi) / 2.0, hi - lo, cls, material, blocks=blocks)

    def add_wall(
        self,
        start_xy,
        end_xy,
        material,
        height: float,
        thickness: float = 0.12,
        cls: str = "wall",
        z0: float = 0.0,
        openings=(),
    ) -> list[int]:
        """Straight wall from start to end (centre line) with rectangular openings.

        openings: iterable of (offset, width, z_bottom, z_top), offset = distance of the
        opening's centre from `start` along the wall; a door is (offset, width, z0, 2.1).
        The wall is split into solid boxes around the openings (so every part is convex).
        """
        a = np.asarray(start_xy, np.float64)
        b = np.asarray(end_xy, np.float64)
        length = float(np.linalg.norm(b - a))
        if length <= 0:
            raise ValueError(f"SceneBuilder.add_wall: zero-length wall at {a.tolist()}")
        d = (b - a) / length
        yaw = math.atan2(d[1], d[0])
        top = z0 + height
        ops = sorted((float(o), float(w), float(zb), float(zt)) for o, w, zb, zt in openings)
        ids: list[int] = []

        def piece(s0: float, s1: float, zb: float, zt: float) -> None:
            if s1 - s0 > 1e-6 and zt - zb > 1e-6:
                mid = a + d * (s0 + s1) / 2.0
                ids.append(self.add_box((mid[0], mid[1], (zb + zt) / 2.0), (s1 - s0, thickness, zt - zb), cls, material, yaw))

        s = 0.0
        for off, w, zb, zt in ops:
            o0, o1 = max(off - w / 2.0, 0.0), min(off + w / 2.0, length)
            if o0 < s - 1e-6:
                raise ValueError(f"SceneBuilder.add_wall: openings overlap near offset {off:.2f} m")
            piece(s, o0, z0, top)
            piece(o0, o1, z0, max(zb, z0))  # below a window
            piece(o0, o1, min(zt, top), top)  # lintel
            s = o1
        piece(s, length, z0, top)
        return ids

    def add_cylinder(self, center_xy, radius: float, height: float, cls: str, material, z0: float = 0.0,
                     sections: int = 8, blocks: bool | None = None) -> int:
        """Vertical cylinder standing on z0."""
        m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
        v = np.asarray(m.vertices) + np.array([center_xy[0], center_xy[1], z0 + height / 2.0])
        return self.add_mesh(v, m.faces, cls, material, blocks)

    def add_cylinder_between(self, p0, p1, radius: float, cls: str, material, sections: int = 8,
                             blocks: bool | None = None) -> int:
        """Cylinder along the segment p0 (3,) -> p1 (3,) (logs, rails)."""
        seg = np.array([p0, p1], np.float64)
        m = trimesh.creation.cylinder(radius=radius, segment=seg, sections=sections)
        return self.add_mesh(m.vertices, m.faces, cls, material, blocks)

    def add_cone(self, center_xy, radius: float, height: float, cls: str, material, z0: float = 0.0,
                 sections: int = 8, blocks: bool | None = None) -> int:
        """Upright cone, base disc at z0 (conifer canopies)."""
        m = trimesh.creation.cone(radius=radius, height=height, sections=sections)
        v = np.asarray(m.vertices) + np.array([center_xy[0], center_xy[1], z0])
        return self.add_mesh(v, m.faces, cls, material, blocks)

    def add_ellipsoid(self, center, radii, cls: str, material, subdivisions: int = 1, yaw: float = 0.0,
                      blocks: bool | None = None) -> int:
        """Ellipsoid (icosphere scaled by radii (3,) or a float), rotated by yaw (canopies, rocks, bushes)."""
        m = trimesh.creation.icosphere(subdivisions=subdivisions)
        r = np.broadcast_to(np.asarray(radii, np.float64), (3,))
        v = (np.asarray(m.vertices) * r) @ _yaw_matrix(yaw).T + np.asarray(center, np.float64)
        return self.add_mesh(v, m.faces, cls, material, blocks)

    def add_quad(self, lo_xy, hi_xy, z: float, cls: str, material, facing_up: bool = True,
                 blocks: bool | None = None) -> int:
        """Horizontal rectangle at height z (ground patches, ceilings, lane markings)."""
        x0, y0 = lo_xy
        x1, y1 = hi_xy
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"SceneBuilder.add_quad: need lo < hi, got {lo_xy!r}, {hi_xy!r}")
        v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], np.float64)
        f = np.array([[0, 1, 2], [0, 2, 3]]) if facing_up else np.array([[0, 2, 1], [0, 3, 2]])
        return self.add_mesh(v, f, cls, material, blocks)

    # ------------------------------------------------------------------ build

    def _grid_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if self._bounds is not None:
            return self._bounds
        allv = np.concatenate(self._verts)
        return allv[:, :2].min(axis=0), allv[:, :2].max(axis=0)

    def occupancy(self) -> OccupancyGrid:
        """Occupancy grid of the primitives added so far (see the module docstring)."""
        cfg = self.config
        res = cfg.resolution
        lo, hi = self._grid_bounds()
        gx = max(int(math.ceil((hi[0] - lo[0]) / res - 1e-9)), 1)
        gy = max(int(math.ceil((hi[1] - lo[1]) / res - 1e-9)), 1)
        marked = np.zeros((gy, gx), bool)
        for v, blocks in zip(self._verts, self._blocks):
            if not blocks:
                continue
            low = v[v[:, 2] < cfg.block_height] if np.any(v[:, 2] < cfg.block_height) else v
            rasterize_footprint(_convex_hull_2d(low[:, :2]), marked, lo, res, margin=0.5 * res)
        # The scene's edge always blocks: the robot must never see beyond the world.
        marked[0, :] = marked[-1, :] = True
        marked[:, 0] = marked[:, -1] = True
        dist = ndimage.distance_transform_edt(~marked) * res  # metres to the nearest marked centre
        occupied = dist <= cfg.robot_radius + _EPS
        return OccupancyGrid(occupied=occupied, origin=np.asarray(lo, np.float64).copy(), resolution=float(res))

    def build(self) -> Scene:
        if not self._verts:
            raise ValueError(f"SceneBuilder({self.family!r}): no primitives were added")
        offsets = np.cumsum([0] + [len(v) for v in self._verts[:-1]])
        vertices = np.concatenate(self._verts)  # (V, 3)
        faces = np.concatenate([f + o for f, o in zip(self._faces, offsets)])  # (F, 3)
        counts = [len(f) for f in self._faces]
        face_class = np.repeat(np.asarray(self._cls, np.uint8), counts)  # (F,)
        face_material = np.repeat(np.asarray(self._mat, np.int32), counts)  # (F,)
        # process=False: trimesh must not merge vertices or drop / reorder faces, or the
        # per-face class and material tables would no longer line up.
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        return Scene(
            family=self.family,
            seed=self.seed,
            mesh=mesh,
            face_class=face_class,
            face_material=face_material,
            materials=list(self.materials),
            occupancy=self.occupancy(),
            robot_radius=float(self.config.robot_radius),
            camera_height=float(self.config.camera_height),
            indoor=bool(self.config.indoor),
        )


def scene_digest(scene: Scene) -> str:
    """sha256 over vertices, faces, classes, materials and occupancy: equal iff the scene is identical."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(scene.mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(scene.mesh.faces, np.int64).tobytes())
    h.update(np.ascontiguousarray(scene.face_class).tobytes())
    h.update(np.ascontiguousarray(scene.face_material).tobytes())
    h.update(repr([(m.name, m.kind, m.base_color, m.alt_color, m.scale, sorted(m.params.items())) for m in scene.materials]).encode())
    h.update(np.packbits(scene.occupancy.occupied).tobytes())
    return h.hexdigest()


def display_mesh(scene: Scene, drop_ceiling: bool = True) -> trimesh.Trimesh:
    """Copy of the scene mesh with per-face colours (texture sampled at each face centroid,
    mixed with the material's mean colour) for a web 3D view; ceiling faces dropped so the
    view can look inside from above."""
    keep = np.ones(len(scene.face_class), bool)
    if drop_ceiling:
        keep &= scene.face_class != CLASS_ID["ceiling"]
    faces = np.asarray(scene.mesh.faces)[keep]
    verts = np.asarray(scene.mesh.vertices)
    tri = verts[faces]  # (F', 3, 3)
    centroids = tri.mean(axis=1)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    mat = scene.face_material[keep].astype(np.int64)
    table = MaterialTable.from_materials(scene.materials)
    sampled = evaluate(table, mat, centroids.astype(np.float32), normals.astype(np.float32))
    mean = 0.5 * (table.base[:, mat] + table.alt[:, mat]).T
    rgb = np.clip(0.5 * sampled + 0.5 * mean, 0, 1)
    colors = np.concatenate([(rgb * 255).astype(np.uint8), np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    # Unused vertices (of dropped faces) are harmless for display; keep indices unchanged.
    out = trimesh.Trimesh(vertices=verts.copy(), faces=faces.copy(), face_colors=colors, process=False)
    return out
