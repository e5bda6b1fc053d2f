"""Procedural materials evaluated at 3D hit points (DESIGN.md section 2, scene benchmark).

A world model learns motion from how image content moves, so every surface must carry
texture at the scale a 64x64 camera resolves (a few centimetres to a metre). Patterns are
evaluated in a planar projection of the world coordinates picked by the face normal's
dominant axis (floor/ceiling -> (x, y), walls facing x -> (y, z), walls facing y -> (x, z)),
so textures never stretch along a surface and stay fixed to the world as the robot moves.

Every material is `base_color` mixed towards `alt_color` by a pattern value t in [0, 1],
then multiplied by a brightness term (per-brick / per-tile jitter and a two-scale grain).
Given the pixel footprint on the surface, each pattern component fades to its mean once it
is finer than about a pixel (`_fade`), a cheap pre-filter against aliasing flicker.
Noise comes from one fixed 256 x 256 lattice table (`_lattice`), shifted per material.

Kinds and their `Material.params` (all optional):

    plain     base colour with a faint large-scale mottle            -
    checker   squares of side `scale`                                -
    stripes   bands of period `scale`                                axis ("u"|"v"), duty
    noise     2-octave value-noise fBm with feature size `scale`     contrast
    brick     running-bond bricks of height `scale`                  aspect, mortar, offset
              (offset=0 gives tiles); alt_color = mortar
    windows   facade: wall colour with a grid of windows;             floor_height, window_w,
              `scale` = horizontal window spacing; alt = glass        window_h, sill
    common    grain (brightness amplitude of the fine noise, default 0.12)

Shapes: N points, M materials.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from navwm.scenes.scene import Material

KINDS: tuple[str, ...] = ("plain", "checker", "stripes", "noise", "brick", "windows")
KIND_ID: dict[str, int] = {k: i for i, k in enumerate(KINDS)}

# Allowed params per kind with defaults; "grain" is accepted by every kind.
_PARAM_DEFAULTS: dict[str, dict[str, float | str]] = {
    "plain": {},
    "checker": {},
    "stripes": {"axis": "u", "duty": 0.5},
    "noise": {"contrast": 1.6},
    "brick": {"aspect": 2.0, "mortar": 0.08, "offset": 0.5},
    "windows": {"floor_height": 3.0, "window_w": 0.5, "window_h": 0.5, "sill": 1.0},
}
_GRAIN_DEFAULT = 0.12
# Feature sizes (metres) of the two grain octaves: a 64x64 camera resolves the fine one when
# the robot stands next to a surface (0.3-1 m), the medium one at 1-4 m; beyond that they
# fade out (see `_fade`) and the pattern itself carries the texture.
_GRAIN_FINE_M = 0.03
_GRAIN_MEDIUM_M = 0.12


def validate_material(m: Material) -> None:
    """Raise ValueError naming the material and the bad field."""
    if m.kind not in KIND_ID:
        raise ValueError(f"material {m.name!r}: unknown kind {m.kind!r}; valid kinds: {', '.join(KINDS)}")
    for field_name in ("base_color", "alt_color"):
        c = np.asarray(getattr(m, field_name), dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)) or c.min() < 0 or c.max() > 1:
            raise ValueError(f"material {m.name!r}: {field_name}={getattr(m, field_name)!r} must be 3 values in [0, 1]")
    if not (np.isfinite(m.scale) and m.scale > 0):
        raise ValueError(f"material {m.name!r}: scale={m.scale!r} must be a positive number of metres")
    allowed = set(_PARAM_DEFAULTS[m.kind]) | {"grain"}
    for key, value in m.params.items():
        if key not in allowed:
            raise ValueError(f"material {m.name!r}: param {key!r} is not valid for kind {m.kind!r}; valid: {sorted(allowed)}")
        if key == "axis":
            if value not in ("u", "v"):
                raise ValueError(f"material {m.name!r}: axis={value!r} must be 'u' or 'v'")
        elif not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
            raise ValueError(f"material {m.name!r}: param {key}={value!r} must be a non-negative number")


@dataclass(frozen=True)
class MaterialTable:
    """Per-material parameters as flat arrays, gathered per pixel by row id. Multi-channel fields
    are stored channel-first, so a gather by column gives each channel as one contiguous row.
    `rows` re-indexes the table (e.g. one row per mesh face, saving the face -> material gather)."""

    kind: np.ndarray  # (M,) int8 index into KINDS
    base: np.ndarray  # (3, M) float32
    alt: np.ndarray  # (3, M) float32
    inv_scale: np.ndarray  # (M,) float32, 1 / scale
    grain: np.ndarray  # (M,) float32
    p: np.ndarray  # (4, M) float32 kind-specific params, order as in _PARAM_DEFAULTS
    seed: np.ndarray  # (M,) int32 lattice shift of the material's noise: 17 * material index + 13

    @classmethod
    def from_materials(cls, materials: list[Material]) -> "MaterialTable":
        if not materials:
            raise ValueError("MaterialTable: a scene needs at least one material")
        m_count = len(materials)
        kind = np.zeros(m_count, np.int8)
        base = np.zeros((3, m_count), np.float32)
        alt = np.zeros((3, m_count), np.float32)
        inv_scale = np.zeros(m_count, np.float32)
        grain = np.zeros(m_count, np.float32)
        p = np.zeros((4, m_count), np.float32)
        for i, m in enumerate(materials):
            validate_material(m)
            kind[i] = KIND_ID[m.kind]
            base[:, i] = m.base_color
            alt[:, i] = m.alt_color
            # windows: `scale` is the window spacing; everything else scales the pattern.
            inv_scale[i] = 1.0 / m.scale
            grain[i] = float(m.params.get("grain", _GRAIN_DEFAULT))
            for j, (key, default) in enumerate(_PARAM_DEFAULTS[m.kind].items()):
                value = m.params.get(key, default)
                p[j, i] = (1.0 if value == "v" else 0.0) if key == "axis" else float(value)
        seed = np.arange(m_count, dtype=np.int32) * np.int32(17) + np.int32(13)
        return cls(kind, base, alt, inv_scale, grain, p, seed)

    def rows(self, ids: np.ndarray) -> "MaterialTable":
        """The table re-indexed: row i of the result is row ids[i] of this one. ids (N,) int."""
        ids = np.asarray(ids, np.int64)
        return MaterialTable(
            kind=self.kind[ids], base=np.ascontiguousarray(self.base[:, ids]), alt=np.ascontiguousarray(self.alt[:, ids]),
            inv_scale=self.inv_scale[ids], grain=self.grain[ids], p=np.ascontiguousarray(self.p[:, ids]), seed=self.seed[ids],
        )


def select(mask: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`np.where(mask, a, b)` for float32 arrays of one shape, bit for bit, by integer masking.

    np.where branches per element: ~6x slower than this when the mask mixes (walls beside floor,
    faces of either winding). mask bool, a, b float32 (N,) -> (N,) float32.
    """
    m = mask.view(np.uint8).astype(np.int32)
    np.negative(m, out=m)  # 0 or all ones
    bi = b.view(np.int32)
    out = a.view(np.int32) ^ bi
    out &= m
    out ^= bi
    return out.view(np.float32)


# ----------------------------------------------------------------------------- noise


@functools.lru_cache(maxsize=1)
def _lattice() -> tuple[np.ndarray, np.ndarray]:
    """A 256 x 256 periodic lattice of uniform [0, 1) values (fixed seed, read-only):
    (65536,) float32 values and (65536, 4) float32 corner rows (a, b - a, c, d - c) of the
    corners a = i, b = i+x, c = i+y, d = i+x+y, so value noise needs one gather instead of four
    (the differences are the float32 ones the interpolation would compute)."""
    table = np.random.default_rng(0x5EED).random(1 << 16, dtype=np.float32)
    grid = table.reshape(256, 256)  # [iy, ix]
    a, b = grid, np.roll(grid, -1, axis=1)
    c, d = np.roll(grid, -1, axis=0), np.roll(np.roll(grid, -1, axis=0), -1, axis=1)
    quads = np.stack([a, b - a, c, d - c], axis=-1).reshape(-1, 4)
    table.flags.writeable = False
    quads = np.ascontiguousarray(quads)
    quads.flags.writeable = False
    return table, quads


def _lattice_index(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray | int) -> np.ndarray:
    # Each seed shifts the lattice (53, 97 are odd, so shifts differ for seeds 0..255).
    s = np.asarray(seed).astype(np.int32)
    return ((ix + s * np.int32(53)) & np.int32(255)) | (((iy + s * np.int32(97)) & np.int32(255)) << np.int32(8))


def hash2(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray | int) -> np.ndarray:
    """Integer lattice value -> float32 in [0, 1). ix, iy int32 (N,), seed int or (N,).

    A table look-up (period 256 cells), measured ~2x faster here than an arithmetic integer hash.
    """
    return np.take(_lattice()[0], _lattice_index(ix, iy, seed))


def value_noise(x: np.ndarray, y: np.ndarray, seed: np.ndarray | int) -> np.ndarray:
    """Smooth 2D value noise in [0, 1) with unit feature size. x, y (N,) float32 -> (N,) float32."""
    fx = np.floor(x)
    fy = np.floor(y)
    q = np.take(_lattice()[1], _lattice_index(fx.astype(np.int32), fy.astype(np.int32), seed), axis=0)  # (N, 4)
    tx = np.subtract(x, fx, out=fx)
    ty = np.subtract(y, fy, out=fy)
    sx = _smoothstep(tx)  # C1-continuous at lattice lines
    sy = _smoothstep(ty)
    ab = q[:, 1] * sx  # a + (b - a) * sx
    ab += q[:, 0]
    cd = q[:, 3] * sx  # c + (d - c) * sx
    cd += q[:, 2]
    cd -= ab  # ab + (cd - ab) * sy
    cd *= sy
    cd += ab
    return cd.astype(np.float32, copy=False)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    """t * t * (3 - 2 t), in place in t (the float32 operations in that order)."""
    s = np.multiply(t, np.float32(2.0))
    np.subtract(np.float32(3.0), s, out=s)
    t *= t
    t *= s
    return t


# ----------------------------------------------------------------------------- projection


def dominant_axis(normals: np.ndarray) -> np.ndarray:
    """(N, 3) normals -> (N,) int8 index of the largest |component| (0 = x, 1 = y, 2 = z)."""
    return np.argmax(np.abs(normals), axis=1).astype(np.int8)


def planar_uv(x: np.ndarray, y: np.ndarray, z: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points as coordinate rows x, y, z (N,) float32 and dominant normal axes (N,) ->
    texture coordinates u, v (N,) metres.

    Axis z -> (x, y); x -> (y, z); y -> (x, z). So on vertical faces v is the height.
    """
    x, y, z = (np.ascontiguousarray(c, np.float32) for c in (x, y, z))
    return select(axis == 0, y, x), select(axis == 2, y, z)


def _fade(x: np.ndarray) -> np.ndarray:
    """Contrast kept for a pattern whose feature is 1 / x pixels wide (x = footprint / feature size).

    Full contrast while a feature spans 2 or more pixels, none below 2/3 of a pixel: cheap
    pre-filtering, so sub-pixel patterns turn into their mean colour instead of aliasing into
    flicker that a world model could not predict.
    """
    return np.clip(np.float32(1.5) - x, np.float32(0.0), np.float32(1.0))


# ----------------------------------------------------------------------------- patterns
# Each pattern maps (u, v) in pattern units, params (4, n), material seeds (n,) and the pixel
# footprint in pattern units fp (n,) to the mix value t (n,) and a brightness factor (n,) or None.


def _plain(u, v, p, seed, fp):
    t = np.float32(0.35) * value_noise(u * np.float32(0.5), v * np.float32(0.5), seed)
    return t, None


def _checker(u, v, p, seed, fp):
    t = ((np.floor(u) + np.floor(v)) % np.float32(2.0)).astype(np.float32)
    f = _fade(fp)
    return np.float32(0.5) + (t - np.float32(0.5)) * f, None


def _stripes(u, v, p, seed, fp):
    q = select(p[0] > 0.5, v, u)
    duty = p[1]
    t = ((q - np.floor(q)) < duty).astype(np.float32)
    return duty + (t - duty) * _fade(fp), None


def _noise(u, v, p, seed, fp):
    total = np.zeros_like(u)
    amp, norm, freq = 1.0, 0.0, 1.0
    for o in range(2):  # a third octave would duplicate the fine grain
        n = value_noise(u * np.float32(freq), v * np.float32(freq), seed + np.int32(o * 101))
        total += np.float32(amp) * (np.float32(0.5) + (n - np.float32(0.5)) * _fade(fp * np.float32(freq)))
        norm += amp
        amp *= 0.5
        freq *= 2.03  # not exactly 2, so octave lattices do not line up
    n = total / np.float32(norm)
    return np.clip((n - np.float32(0.5)) * p[0] + np.float32(0.5), np.float32(0.0), np.float32(1.0)), None


def _brick(u, v, p, seed, fp):
    # Brick height = 1 pattern unit; width = aspect; mortar width in units of brick height.
    aspect, mortar, offset = p[0], p[1], p[2]
    row = np.floor(v)
    ub = u / aspect + offset * (row % np.float32(2.0))
    col = np.floor(ub)
    fu = (ub - col) * aspect  # position inside the brick, in units of brick height
    fv = v - row
    t = ((fu < mortar) | (fv < mortar)).astype(np.float32)
    mean = np.minimum(mortar * (np.float32(1.0) + np.float32(1.0) / aspect), np.float32(1.0))
    t = mean + (t - mean) * _fade(fp / np.maximum(np.float32(3.0) * mortar, np.float32(1e-3)))
    jitter = np.float32(0.82) + np.float32(0.36) * hash2(col.astype(np.int32), row.astype(np.int32), seed)
    bright = np.float32(1.0) + (jitter - np.float32(1.0)) * _fade(fp * np.float32(0.5))
    return t, bright


def _windows(u, v, p, seed, fp, inv_scale):
    # u in units of window spacing; heights in metres (storeys have their own height).
    floor_h, win_w, win_h, sill = p[0], p[1], p[2], p[3]
    v_m = v / inv_scale
    storey = np.floor(v_m / floor_h)
    fv = v_m - storey * floor_h  # metres above this storey's floor
    col = np.floor(u)
    fu = u - col
    in_win = (np.abs(fu - np.float32(0.5)) < np.float32(0.5) * win_w) & (fv > sill) & (fv < sill + win_h * floor_h)
    f = _fade(fp / np.maximum(win_w, np.float32(0.05)))
    mean = win_w * win_h
    t = mean + (in_win.astype(np.float32) - mean) * f
    # Faint courses on the wall (0.3 m high, 1/4 spacing long) and lit / unlit windows.
    course = np.floor(v_m * np.float32(1.0 / 0.3))
    wall_j = np.float32(0.88) + np.float32(0.24) * hash2(np.floor(u * np.float32(4.0)).astype(np.int32), course.astype(np.int32), seed)
    lit = np.float32(0.6) + np.float32(0.9) * hash2(col.astype(np.int32), storey.astype(np.int32), seed + np.int32(7))
    bright = select(in_win, lit, wall_j)
    return t, np.float32(1.0) + (bright - np.float32(1.0)) * f


_PATTERNS = {
    "plain": _plain,
    "checker": _checker,
    "stripes": _stripes,
    "noise": _noise,
    "brick": _brick,
}


def evaluate_uv(table: MaterialTable, material_id: np.ndarray, u: np.ndarray, v: np.ndarray,
                footprint: np.ndarray | None = None) -> np.ndarray:
    """Albedo from texture coordinates.

    material_id (N,) int row of `table`, u, v (N,) float32 metres (see `planar_uv`), footprint (N,)
    metres covered by one pixel on the surface (None = infinitely fine sampling) -> (3, N) float32
    channel rows in [0, 1].
    """
    n_pts = len(material_id)
    fp_m = np.zeros(n_pts, np.float32) if footprint is None else footprint.astype(np.float32, copy=False)
    kind = np.take(table.kind, material_id)  # (N,)
    seed = np.take(table.seed, material_id)  # (N,) per-material lattice shift
    inv_s = np.take(table.inv_scale, material_id)  # (N,)
    t = np.empty(n_pts, np.float32)
    bright = np.ones(n_pts, np.float32)
    for k, name in enumerate(KINDS):
        in_kind = kind == k
        count = np.count_nonzero(in_kind)
        if count == 0:
            continue
        # One kind everywhere (a whole chunk of one wall or forest floor): no gathers / scatters.
        idx = slice(None) if count == n_pts else np.flatnonzero(in_kind)
        s = inv_s[idx]
        uk = u[idx] * s
        vk = v[idx] * s
        fpk = fp_m[idx] * s
        p = np.take(table.p, material_id[idx], axis=1)  # (4, n)
        sk = seed[idx]
        if name == "windows":
            tk, bk = _windows(uk, vk, p, sk, fpk, s)
        else:
            tk, bk = _PATTERNS[name](uk, vk, p, sk, fpk)
        t[idx] = tk
        if bk is not None:
            bright[idx] = bk
    # Two-scale grain: on every material, so no surface is ever a flat colour.
    inv_f = np.float32(1.0 / _GRAIN_FINE_M)
    inv_m = np.float32(1.0 / _GRAIN_MEDIUM_M)
    grain = value_noise(u * inv_f, v * inv_f, seed + np.int32(3))
    grain -= np.float32(0.5)
    grain *= _fade(fp_m * inv_f)
    medium = value_noise(u * inv_m, v * inv_m, seed + np.int32(5))
    medium -= np.float32(0.5)
    medium *= _fade(fp_m * inv_m)
    grain += medium
    g = np.take(table.grain, material_id)
    g *= np.float32(2.0)
    g *= grain
    g += np.float32(1.0)
    bright *= g  # bright * (1 + 2 g grain)
    base = np.take(table.base, material_id, axis=1)  # (3, N)
    color = np.take(table.alt, material_id, axis=1)
    color -= base  # base + (alt - base) t
    color *= t
    color += base
    color *= bright
    return np.clip(color, np.float32(0.0), np.float32(1.0), out=color)


def evaluate(table: MaterialTable, material_id: np.ndarray, points: np.ndarray, normals: np.ndarray,
             footprint: np.ndarray | None = None) -> np.ndarray:
    """Albedo at world points (N, 3) with normals (N, 3) -> (N, 3) float32 in [0, 1]."""
    pts = np.asarray(points, np.float32)
    u, v = planar_uv(pts[:, 0], pts[:, 1], pts[:, 2], dominant_axis(normals))
    return np.ascontiguousarray(evaluate_uv(table, np.asarray(material_id, np.int64), u, v, footprint).T)
