"""Ray-cast renderer for benchmark scenes: RGB, metric z-depth and per-pixel semantics
(DESIGN.md section 2: "every frame has exact RGB, metric depth and per-pixel semantic
class", the labels the paper's Latent World Reasoning (section 3) distils from Depth Anything V2 and SAM).

Pipeline per call: poses -> world rays (`camera.pose_rays`) -> embree intersection of all
B * P rays at once -> then, in cache-sized chunks of rays, per-face tables (normal, class,
material, texture projection axis) gathered by primitive id ->
procedural albedo at the hit point (`navwm.scenes.textures`, as channel rows (3, n)) -> Lambert shading with a
fixed sun plus a weaker opposite fill and ambient -> mild distance fade to the horizon
colour -> sky gradient (with procedural clouds on a plane high above) for misses.

Both cores: the rays are cut into at least `threads` chunks and each chunk is intersected and
shaded on a worker thread. Embree's intersection and the numpy shading release the GIL, so the
chunks run in parallel (measured: intersection of 131k rays 23.9 ms on one thread, 13.0 ms wall on
two). Every operation is per ray, so the frames are bit-identical for any thread count.

Depth is z-depth along the optical axis (hit distance times the ray's forward component),
0 where nothing is hit or the hit lies beyond `MAX_DEPTH_M`. Semantics: the hit face's class,
"sky" (0) on a miss. Everything is vectorised float32 numpy; per-face tables are built once.

Shapes: B poses, H x W image, P = H * W rays per pose, R rays in total, F faces.
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from navwm.constants import CLASS_ID, MAX_DEPTH_M
from navwm.render.camera import CameraIntrinsics, camera_rays, pose_rays
from navwm.scenes.scene import Scene
from navwm.scenes.textures import MaterialTable, dominant_axis, evaluate_uv, planar_uv, value_noise


def _check_color(name: str, c) -> tuple[float, float, float]:
    a = np.asarray(c, np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
        raise ValueError(f"RenderConfig: {name}={c!r} must be 3 values in [0, 1]")
    return tuple(float(x) for x in a)


@dataclass(frozen=True)
class RenderConfig:
    """Lighting and sky of the renderer (fixed, so frames are a pure function of the pose)."""

    sun_direction: tuple[float, float, float] = (0.45, 0.3, 0.84)  # towards the sun, world frame
    sun: float = 0.75  # diffuse strength of the sun
    fill: float = 0.25  # diffuse strength of the opposite fill light (keeps back faces readable)
    ambient: float = 0.32
    fade_distance: float = 45.0  # metres; colour fades to the horizon colour as 1 - exp(-t / d)
    sky_horizon: tuple[float, float, float] = (0.78, 0.85, 0.92)
    sky_zenith: tuple[float, float, float] = (0.30, 0.50, 0.82)
    cloud_height: float = 40.0  # metres; clouds live on a plane this high, so they move with yaw
    cloud_amount: float = 0.55  # 0 disables clouds
    max_depth: float = MAX_DEPTH_M

    def __post_init__(self) -> None:
        d = np.asarray(self.sun_direction, np.float64)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            raise ValueError(f"RenderConfig: sun_direction={self.sun_direction!r} must be a non-zero 3-vector")
        for name in ("sun", "fill", "ambient", "cloud_amount"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"RenderConfig: {name}={v!r} must be a non-negative number")
        for name in ("fade_distance", "cloud_height", "max_depth"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RenderConfig: {name}={v!r} must be positive")
        object.__setattr__(self, "sky_horizon", _check_color("sky_horizon", self.sky_horizon))
        object.__setattr__(self, "sky_zenith", _check_color("sky_zenith", self.sky_zenith))


@dataclass
class RenderOutput:
    rgb: np.ndarray  # (B, H, W, 3) uint8
    depth: np.ndarray  # (B, H, W) float32 metres, z-depth; 0 = no hit / beyond max depth
    semantic: np.ndarray  # (B, H, W) uint8 class ids (navwm.constants.SEMANTIC_CLASSES)


@dataclass
class RayHits:
    distance: np.ndarray  # (R,) float32 metres along the (normalised) ray; inf on a miss
    face: np.ndarray  # (R,) int64 face index into scene.mesh.faces; -1 on a miss
    point: np.ndarray = field(repr=False)  # (R, 3) float32 world hit point; NaN on a miss

    @property
    def hit(self) -> np.ndarray:
        return self.face >= 0


def default_render_threads() -> int:
    """Worker threads per renderer: the CPUs this process may run on (`NAVWM_RENDER_THREADS` overrides,
    e.g. 1 inside each of several worker processes)."""
    env = os.environ.get("NAVWM_RENDER_THREADS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"NAVWM_RENDER_THREADS={env!r} must be a positive integer") from None
        if n < 1:
            raise ValueError(f"NAVWM_RENDER_THREADS={env!r} must be a positive integer")
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


class Renderer:
    """Renders one `Scene`; build once, call `render` many times (thread-safe: concurrent calls
    share the renderer's worker pool)."""

    # Rays shaded per numpy pass: small enough that temporaries stay in cache (measured
    # ~1.5x faster than one pass over a whole batch of 32 64x64 frames).
    CHUNK = 32768

    def __init__(self, scene: Scene, config: RenderConfig | None = None, threads: int | None = None):
        self.scene = scene
        self.config = config or RenderConfig()
        self.threads = default_render_threads() if threads is None else int(threads)
        if self.threads < 1:
            raise ValueError(f"Renderer: threads={threads!r} must be >= 1")
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        verts = np.ascontiguousarray(scene.mesh.vertices, dtype=np.float32)
        faces = np.ascontiguousarray(scene.mesh.faces, dtype=np.int32)
        n_faces = len(faces)
        if n_faces == 0:
            raise ValueError(f"Renderer: scene {scene.name!r} has no faces")
        if len(scene.face_class) != n_faces or len(scene.face_material) != n_faces:
            raise ValueError(
                f"Renderer: scene {scene.name!r} has {n_faces} faces but {len(scene.face_class)} classes "
                f"and {len(scene.face_material)} materials"
            )
        mat = np.asarray(scene.face_material, np.int64)
        if mat.min() < 0 or mat.max() >= len(scene.materials):
            raise ValueError(f"Renderer: scene {scene.name!r} references a material index outside 0..{len(scene.materials) - 1}")
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._embree, vertices=verts, indices=faces)
        tri = verts[faces].astype(np.float64)  # (F, 3, 3)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        sun = np.asarray(self.config.sun_direction, np.float64)
        self._sun = (sun / np.linalg.norm(sun)).astype(np.float32)
        # Per-face tables with one extra row at index F for misses, so gathers need no masks.
        normal = np.concatenate([n, np.zeros((1, 3))]).astype(np.float32)  # (F+1, 3)
        self._ndl = (normal @ self._sun).astype(np.float32)  # (F+1,) n . sun
        self._normal = np.ascontiguousarray(normal.T)  # (3, F+1) channel rows: a gather gives contiguous x, y, z
        self._axis = np.concatenate([dominant_axis(n), [2]]).astype(np.int8)  # (F+1,) texture projection
        self._cls = np.concatenate([scene.face_class.astype(np.uint8), [CLASS_ID["sky"]]]).astype(np.uint8)
        # The material table with one row per face (F+1 rows): shading gathers by face id directly.
        self._faces = MaterialTable.from_materials(scene.materials).rows(np.concatenate([mat, [0]]))

    def _executor(self) -> ThreadPoolExecutor:
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="navwm-render")
            return self._pool

    def close(self) -> None:
        """Stop the worker threads (they also end with the process)."""
        with self._pool_lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None

    # ------------------------------------------------------------------ rays

    def _intersect(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """origins, dirs (R, 3) float32 contiguous -> tfar (R,) float32, primID (R,) int32 (-1 miss)."""
        out = self._embree.run(origins, dirs, output=1)
        return out["tfar"], out["primID"]

    def cast(self, origins, dirs) -> RayHits:
        """Intersect arbitrary rays: origins (R, 3) or (3,), dirs (R, 3) world -> `RayHits`.

        Directions are normalised here, so `distance` is in metres. Used e.g. by the app to
        turn a mouse click into a floor point.
        """
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origins, np.float64).reshape(-1, 3), d.shape)
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))) or np.any(norm == 0):
            raise ValueError("Renderer.cast: origins and dirs must be finite and dirs non-zero")
        d = d / norm
        tfar, prim = self._intersect(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32))
        hit = prim >= 0
        dist = np.where(hit, tfar, np.inf).astype(np.float32)
        point = np.where(hit[:, None], o + d * np.where(hit, tfar, 0)[:, None], np.nan).astype(np.float32)
        return RayHits(distance=dist, face=prim.astype(np.int64), point=point)

    # ------------------------------------------------------------------ render

    def render(self, poses, intrinsics: CameraIntrinsics, camera_height: float | None = None) -> RenderOutput:
        """poses (B, 3) or (3,) world (x, y, yaw) -> `RenderOutput` with batch B (1 for a single pose)."""
        if not isinstance(intrinsics, CameraIntrinsics):
            raise ValueError(f"Renderer.render: intrinsics must be CameraIntrinsics, got {type(intrinsics).__name__}")
        h_cam = self.scene.camera_height if camera_height is None else float(camera_height)
        origins, dirs = pose_rays(poses, intrinsics, h_cam)  # (B, 3), (B, P, 3)
        b, p = dirs.shape[:2]
        flat_dirs = dirs.reshape(-1, 3)  # (R, 3)
        flat_orig = np.repeat(origins, p, axis=0)  # (R, 3)
        fwd = np.tile(camera_rays(intrinsics)[:, 2], b)  # (R,) forward component: z-depth = t * fwd
        pixel_angle = np.float32(1.0 / min(intrinsics.fx, intrinsics.fy))

        r_total = b * p
        rgb = np.empty((r_total, 3), np.uint8)
        depth = np.empty(r_total, np.float32)
        semantic = np.empty(r_total, np.uint8)

        def work(sl: slice) -> None:
            o, d = flat_orig[sl], flat_dirs[sl]  # contiguous row slices of contiguous arrays
            tfar, prim = self._intersect(o, d)
            self._shade_chunk(o, d, tfar, prim, fwd[sl], pixel_angle, rgb[sl], depth[sl], semantic[sl])

        # Equal chunks, at least one per thread and none above CHUNK rays.
        # Below ~8k rays (two 64x64 frames) thread hand-off costs more than it saves.
        n_chunks = max(min(self.threads, -(-r_total // 8192)), -(-r_total // self.CHUNK))
        bounds = np.linspace(0, r_total, n_chunks + 1).astype(np.int64)
        slices = [slice(int(a), int(z)) for a, z in zip(bounds[:-1], bounds[1:]) if z > a]
        if self.threads == 1 or len(slices) == 1:
            for sl in slices:
                work(sl)
        else:
            for f in [self._executor().submit(work, sl) for sl in slices]:
                f.result()  # re-raises a worker's exception here
        hh, ww = intrinsics.height, intrinsics.width
        return RenderOutput(rgb=rgb.reshape(b, hh, ww, 3), depth=depth.reshape(b, hh, ww), semantic=semantic.reshape(b, hh, ww))

    def _shade_chunk(self, o, d, tfar, prim, fwd, pixel_angle, rgb_out, depth_out, sem_out) -> None:
        """One chunk of n rays: origins, dirs (n, 3), tfar, prim, fwd (n,) -> writes rgb (n, 3) uint8, depth, semantic (n,).

        Colours are computed as channel rows (3, n): numpy broadcasts a per-ray factor over
        contiguous rows several times faster than over (n, 3) rows of three.
        """
        cfg = self.config
        hit = prim >= 0
        face = np.where(hit, prim, np.int32(len(self._cls) - 1))  # (n,) int32; misses -> sentinel row
        t = np.where(hit, tfar, np.float32(0.0))
        z = t * fwd
        z[(~hit) | (z > np.float32(cfg.max_depth))] = 0.0
        depth_out[:] = z
        sem_out[:] = np.take(self._cls, face)

        n = len(prim)
        o_t, d_t = np.ascontiguousarray(o.T), np.ascontiguousarray(d.T)  # (3, n)
        hi = np.flatnonzero(hit)
        all_hit = len(hi) == n
        rgb = np.empty((3, n), np.float32)
        if len(hi):
            if all_hit:
                oh, dh, th, fh = o_t, d_t, t, face
            else:
                oh, dh, th, fh = np.take(o_t, hi, axis=1), np.take(d_t, hi, axis=1), t[hi], face[hi]
            pts = dh * th  # (3, n) o + d t
            pts += oh
            nrm = np.take(self._normal, fh, axis=1)  # (3, n)
            cos = nrm[0] * dh[0]  # (n,) n . d, < 0 when facing us
            cos += nrm[1] * dh[1]
            cos += nrm[2] * dh[2]
            # Two-sided lighting: the normal that faces the camera decides, so winding never matters.
            # n . sun negated where cos > 0: the sign bit flipped (exactly ndl * -1).
            ndl = np.take(self._ndl, fh)
            flip = (cos > 0).view(np.uint8).astype(np.uint32)
            flip <<= np.uint32(31)
            ndl_bits = ndl.view(np.uint32)
            ndl_bits ^= flip
            light = np.maximum(ndl, np.float32(0.0))  # ambient + sun max(ndl, 0) + fill max(-ndl, 0)
            light *= np.float32(cfg.sun)
            light += np.float32(cfg.ambient)
            back = np.negative(ndl)
            np.maximum(back, np.float32(0.0), out=back)
            back *= np.float32(cfg.fill)
            light += back
            # Pixel footprint on the surface (metres): grows with distance and grazing angle.
            footprint = th * pixel_angle
            footprint /= np.maximum(np.abs(cos), np.float32(0.25))
            u, v = planar_uv(pts[0], pts[1], pts[2], np.take(self._axis, fh))
            color = evaluate_uv(self._faces, fh, u, v, footprint)  # (3, n) albedo
            color *= light
            fade = np.float32(1.0) - np.exp(-th * np.float32(1.0 / cfg.fade_distance))
            haze = np.asarray(cfg.sky_horizon, np.float32)[:, None] - color  # colour + (horizon - colour) fade
            haze *= fade
            color += haze
            if all_hit:
                rgb = color
            else:
                for c in range(3):
                    rgb[c][hi] = color[c]
        if not all_hit:
            mi = np.flatnonzero(~hit)
            sky = self._sky(np.take(o_t, mi, axis=1), np.take(d_t, mi, axis=1))
            for c in range(3):
                rgb[c][mi] = sky[c]
        np.clip(rgb, np.float32(0.0), np.float32(1.0), out=rgb)
        rgb *= np.float32(255.0)
        rgb += np.float32(0.5)
        np.copyto(rgb_out.T, rgb, casting="unsafe")  # truncation to uint8, as astype

    def _sky(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Missed rays: origins, dirs (3, n) channel rows -> RGB (3, n): elevation gradient plus clouds."""
        cfg = self.config
        dz = d[2]
        elev = np.clip(dz, np.float32(0.0), np.float32(1.0))  # sin(elevation); below-horizon misses get the horizon colour
        w = np.sqrt(elev)
        horizon = np.asarray(cfg.sky_horizon, np.float32)[:, None]
        zenith = np.asarray(cfg.sky_zenith, np.float32)[:, None]
        sky = (zenith - horizon) * w  # (3, n) horizon + (zenith - horizon) w
        sky += horizon
        if cfg.cloud_amount > 0:
            # Point on the cloud plane; clouds fade out towards the horizon to avoid aliasing.
            k = (np.float32(cfg.cloud_height) - o[2]) / np.maximum(dz, np.float32(0.05))
            cx = (o[0] + d[0] * k) * np.float32(1.0 / 12.0)
            cy = (o[1] + d[1] * k) * np.float32(1.0 / 12.0)
            c = value_noise(cx, cy, 11) * np.float32(0.65) + value_noise(cx * np.float32(3.1), cy * np.float32(3.1), 12) * np.float32(0.35)
            cover = np.clip((c - np.float32(0.45)) * np.float32(3.0), 0.0, 1.0) * np.float32(cfg.cloud_amount)
            cover *= np.clip(elev * np.float32(4.0), 0.0, 1.0)
            clouds = np.float32(1.0) - sky  # sky + (1 - sky) cover
            clouds *= cover
            sky += clouds
        return sky
