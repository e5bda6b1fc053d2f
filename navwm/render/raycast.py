"""Ray-cast renderer for benchmark scenes: RGB, metric z-depth and per-pixel semantics
(DESIGN.md section 2: "every frame has exact RGB, metric depth and per-pixel semantic
class", the labels the paper's Latent World Reasoning (section 3) distils from Depth Anything V2 and SAM).

Pipeline per call: poses -> world rays (`camera.pose_rays`) -> in cache-sized chunks of rays:
embree intersection -> per-face tables (normal, class, material, texture projection axis)
gathered by primitive id -> procedural albedo at the hit point (`navwm.scenes.textures`, as
channel rows (3, n)) -> Lambert shading with a fixed sun plus a weaker opposite fill and ambient
-> mild distance fade to the horizon colour -> sky gradient (with procedural clouds on a plane
high above) for misses.

Both cores: a batch is cut into `threads` shares of poses; this process renders the first and
forked helper processes (`_Helper`, started on the first batch worth splitting) render the others
into shared memory. Processes rather than threads: numpy shading makes ~100 calls a chunk, and on
threads the GIL hand-offs between them and the page faults of the workers' malloc arenas took
most of the second core (measured on 2 cores, batch 32 at 64x64: 1.1-1.3x one core's speed on
threads, 1.9-2.0x with a helper process). Every operation is per ray, so the frames are bit-identical for any split.

Depth is z-depth along the optical axis (hit distance times the ray's forward component),
0 where nothing is hit or the hit lies beyond `MAX_DEPTH_M`. Semantics: the hit face's class,
"sky" (0) on a miss. Everything is vectorised float32 numpy; per-face tables are built once.

Shapes: B poses, H x W image, P = H * W rays per pose, R rays in total, F faces.
"""

from __future__ import annotations

import math
import mmap
import multiprocessing
import os
import signal
import threading
import time
import weakref
from dataclasses import dataclass, field

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from navwm.constants import CLASS_ID, MAX_DEPTH_M
from navwm.render.camera import CameraIntrinsics, _as_poses, camera_rays, pose_rays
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
    """Cores per renderer: the CPUs this process may run on (`NAVWM_RENDER_THREADS` overrides,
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


class _Helper:
    """A forked copy of a renderer in another process: it renders the poses it is sent into a
    shared buffer (Linux fork: the parent's embree scene and tables are shared copy-on-write,
    nothing is rebuilt). One request at a time (`lock`); `capacity` rays fit the buffer.
    os.fork rather than multiprocessing.Process, whose kept arguments would tie the renderer to
    itself in a reference cycle and hold the helper until the cyclic garbage collector runs."""

    BYTES_PER_RAY = 8  # depth float32, rgb 3 x uint8, semantic uint8

    def __init__(self, renderer: "Renderer", capacity: int):
        # The child only intersects a committed scene and runs numpy element-wise: embree builds its
        # BVH (on its own threads) at the first intersection, so that happens here, before the fork.
        renderer._intersect(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))
        self.capacity = capacity
        self.buf = mmap.mmap(-1, capacity * self.BYTES_PER_RAY)  # anonymous MAP_SHARED: the child sees the parent's writes and vice versa
        self.conn, child_conn = multiprocessing.Pipe()
        parent_pid = os.getpid()
        self.pid = os.fork()
        if self.pid == 0:  # the child: serve, then leave without the parent's exit handlers
            code = 1
            try:
                self.conn.close()
                _helper_main(renderer, child_conn, self.buf, parent_pid)
                code = 0
            finally:
                os._exit(code)
        child_conn.close()
        self.lock = threading.Lock()
        self._status: int | None = None

    def is_alive(self) -> bool:
        if self._status is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self._status = status
        return self._status is None

    def views(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """rgb (n, 3) uint8, depth (n,) float32, semantic (n,) uint8 over the shared buffer."""
        return (np.ndarray((n, 3), np.uint8, self.buf, 4 * n), np.ndarray((n,), np.float32, self.buf, 0),
                np.ndarray((n,), np.uint8, self.buf, 7 * n))

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (OSError, ValueError):
            pass
        for _ in range(200):  # up to 2 s to finish a request and leave
            if not self.is_alive():
                break
            time.sleep(0.01)
        else:
            os.kill(self.pid, signal.SIGKILL)
            self._status = os.waitpid(self.pid, 0)[1]
        self.conn.close()
        try:
            self.buf.close()
        except BufferError:  # a view is still alive somewhere; the mapping goes with the process
            pass


def _helper_main(renderer: "Renderer", conn, buf: mmap.mmap, parent_pid: int) -> None:
    """A helper's loop: (poses, intrinsics, camera height) -> renders into `buf` and answers None,
    or the error's text. Ends on None, a closed pipe, or when the parent process is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's; it stops the helpers
    while True:
        while not conn.poll(1.0):
            if os.getppid() != parent_pid:
                return
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        poses, intrinsics, h_cam = msg
        try:
            n = len(poses) * intrinsics.height * intrinsics.width
            rgb = np.ndarray((n, 3), np.uint8, buf, 4 * n)
            depth = np.ndarray((n,), np.float32, buf, 0)
            semantic = np.ndarray((n,), np.uint8, buf, 7 * n)
            renderer._render_into(poses, intrinsics, h_cam, rgb, depth, semantic)
            del rgb, depth, semantic
            conn.send(None)
        except Exception as e:  # noqa: BLE001 - sent to the parent, which raises it
            conn.send(f"{type(e).__name__}: {e}")


def _stop_helpers(helpers: list[_Helper | None], owner_pid: int) -> None:
    if os.getpid() != owner_pid:  # a forked copy of the owner: the helpers are not its own
        return
    for i, h in enumerate(helpers):
        if h is not None:
            with h.lock:
                h.stop()
            helpers[i] = None


class Renderer:
    """Renders one `Scene`; build once, call `render` many times. Thread-safe: a call that finds
    a helper busy with another call renders that share itself."""

    # Rays shaded per numpy pass: small enough that temporaries stay in cache (measured
    # ~1.5x faster than one pass over a whole batch of 32 64x64 frames).
    CHUNK = 32768
    # Below this many rays (two 64x64 frames) a helper's round trip costs more than it saves.
    MIN_SPLIT_RAYS = 8192
    # A helper that has not answered in this long is stopped and its share rendered here.
    HELPER_TIMEOUT_S = 60.0

    def __init__(self, scene: Scene, config: RenderConfig | None = None, threads: int | None = None):
        """threads: cores to render a batch on, this process and threads - 1 forked helpers
        (default `default_render_threads`; 1 renders everything here, as where fork is missing)."""
        self.scene = scene
        self.config = config or RenderConfig()
        self.threads = default_render_threads() if threads is None else int(threads)
        if self.threads < 1:
            raise ValueError(f"Renderer: threads={threads!r} must be >= 1")
        self._can_fork = hasattr(os, "fork")
        self._new_helpers()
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

    def _new_helpers(self) -> None:
        self._owner_pid = os.getpid()
        self._helpers: list[_Helper | None] = [None] * (self.threads - 1)
        self._helpers_lock = threading.Lock()
        self._finalizer = weakref.finalize(self, _stop_helpers, self._helpers, self._owner_pid)

    def close(self) -> None:
        """Stop the helper processes (they also end with this process or when it is collected)."""
        _stop_helpers(self._helpers, self._owner_pid)

    def _helper(self, i: int, rays: int) -> _Helper | None:
        """Helper i, locked, with room for `rays` (started or restarted bigger as needed), or None
        when it is busy with another call or fork is missing."""
        if not self._can_fork:
            return None
        if os.getpid() != self._owner_pid:  # this process is a fork of the renderer's: helpers of its own
            self._finalizer.detach()
            self._new_helpers()
        with self._helpers_lock:
            h = self._helpers[i]
            if h is not None and not h.lock.acquire(blocking=False):
                return None
            if h is not None and (h.capacity < rays or not h.is_alive()):
                h.stop()
                h.lock.release()
                h = None
            if h is None:
                try:
                    h = _Helper(self, max(rays, 2 * self.MIN_SPLIT_RAYS))
                except OSError:  # no more processes allowed: one core here
                    self._can_fork = False
                    return None
                h.lock.acquire()
                self._helpers[i] = h
            return h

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
        poses = _as_poses(poses)  # (B, 3)
        if not math.isfinite(h_cam) or h_cam <= 0:
            raise ValueError(f"camera_height={camera_height!r} must be a positive number of metres")
        b, p = len(poses), intrinsics.height * intrinsics.width
        rgb = np.empty((b * p, 3), np.uint8)
        depth = np.empty(b * p, np.float32)
        semantic = np.empty(b * p, np.uint8)
        # Equal shares of poses, none below MIN_SPLIT_RAYS; the first is rendered here.
        n_shares = max(1, min(self.threads, b * p // self.MIN_SPLIT_RAYS, b))
        bounds = np.linspace(0, b, n_shares + 1).astype(np.int64)
        sent: list[tuple[_Helper, int, int]] = []
        local = [(0, int(bounds[1]))]
        try:
            for i, (a, z) in enumerate(zip(bounds[1:-1], bounds[2:])):
                a, z = int(a), int(z)
                h = self._helper(i, (z - a) * p)
                try:
                    if h is None:
                        raise OSError("no helper")
                    h.conn.send((poses[a:z], intrinsics, h_cam))
                    sent.append((h, a, z))
                except (OSError, ValueError):  # busy, missing or dead: this process renders the share
                    if h is not None:
                        h.lock.release()
                    local.append((a, z))
            for a, z in local:
                self._render_into(poses[a:z], intrinsics, h_cam, rgb[a * p:z * p], depth[a * p:z * p], semantic[a * p:z * p])
        finally:
            errors, lost = [], []
            for h, a, z in sent:
                try:
                    if not h.conn.poll(self.HELPER_TIMEOUT_S):
                        # Hung (e.g. a lock some other thread held at the fork): no more helpers.
                        self._can_fork = False
                        h.stop()
                        raise EOFError("no answer")
                    err = h.conn.recv()
                    if err is None:
                        h_rgb, h_depth, h_sem = h.views((z - a) * p)
                        rgb[a * p:z * p], depth[a * p:z * p], semantic[a * p:z * p] = h_rgb, h_depth, h_sem
                        del h_rgb, h_depth, h_sem
                    else:
                        errors.append(err)
                except (EOFError, OSError):  # the helper died mid-request: its share is rendered here
                    lost.append((a, z))
                finally:
                    h.lock.release()
        if errors:
            raise RuntimeError(f"Renderer.render: a helper process failed: {errors[0]}")
        for a, z in lost:
            self._render_into(poses[a:z], intrinsics, h_cam, rgb[a * p:z * p], depth[a * p:z * p], semantic[a * p:z * p])
        hh, ww = intrinsics.height, intrinsics.width
        return RenderOutput(rgb=rgb.reshape(b, hh, ww, 3), depth=depth.reshape(b, hh, ww), semantic=semantic.reshape(b, hh, ww))

    def _render_into(self, poses: np.ndarray, intrinsics: CameraIntrinsics, h_cam: float,
                     rgb: np.ndarray, depth: np.ndarray, semantic: np.ndarray) -> None:
        """Render poses (b, 3) here, one chunk after another, into rgb (R, 3) uint8, depth, semantic (R,)."""
        origins, dirs = pose_rays(poses, intrinsics, h_cam)  # (b, 3), (b, P, 3)
        b, p = dirs.shape[:2]
        flat_dirs = dirs.reshape(-1, 3)  # (R, 3)
        flat_orig = np.repeat(origins, p, axis=0)  # (R, 3)
        fwd = np.tile(camera_rays(intrinsics)[:, 2], b)  # (R,) forward component: z-depth = t * fwd
        pixel_angle = np.float32(1.0 / min(intrinsics.fx, intrinsics.fy))
        for a in range(0, b * p, self.CHUNK):
            sl = slice(a, min(a + self.CHUNK, b * p))
            o, d = flat_orig[sl], flat_dirs[sl]  # contiguous row slices of contiguous arrays
            tfar, prim = self._intersect(o, d)
            self._shade_chunk(o, d, tfar, prim, fwd[sl], pixel_angle, rgb[sl], depth[sl], semantic[sl])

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
