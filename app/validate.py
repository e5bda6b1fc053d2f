"""Server-side checks of every value a page (or a file) hands the explorer (issue 17).

A websocket can send any value for any control: the page's slider limits and dropdown lists are
only a suggestion. Every handler reads its controls through these helpers, which either clamp a
number into its range (and say so) or refuse the value with `Refused`, whose message names the
control and the value and is shown in that tab. Files other people wrote are checked the same way:
`meta_dict` (meta.json that is not an object), `camera_of_meta` (absurd camera sizes).

The helpers are pure and take no session, so a tab module can use them as they are.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from numbers import Real
from pathlib import Path

MAX_CAMERA_SIDE = 4096  # the largest frame side navwm-generate accepts; larger cameras are refused
MAX_TEXT = 4096  # characters of a typed path


class Refused(ValueError):
    """A value a control or file holds that the explorer cannot use; the message says which and why."""


def short(value: object, limit: int = 60) -> str:
    """`repr(value)` cut to `limit` characters, for messages about values a client sent."""
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 1] + "…"


def as_number(value: object, name: str) -> float:
    """A finite real number (bool is not one); raises Refused otherwise."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise Refused(f"{name}: {short(value)} is not a number")
    v = float(value)
    if not math.isfinite(v):
        raise Refused(f"{name}: {short(value)} is not a finite number")
    return v


def clamp_int(value: object, lo: int, hi: int, name: str) -> tuple[int, str | None]:
    """(integer in [lo, hi], note): a number is rounded and clamped, the note says so (None when
    the value was already in range); a non-number is refused."""
    v = round(as_number(value, name))
    if lo <= v <= hi:
        return int(v), None
    c = min(max(v, lo), hi)
    return int(c), f"{name} {v} is outside {lo}..{hi}: using {c}"


def int_in(value: object, lo: int, hi: int, name: str) -> int:
    """An integer in [lo, hi]; a number outside is refused (where clamping would pick a wrong frame)."""
    v = round(as_number(value, name))
    if not lo <= v <= hi:
        raise Refused(f"{name} {v} is outside {lo}..{hi}")
    return int(v)


def choice(value: object, options: Sequence[str], name: str) -> str:
    """`value` when it is one of `options`; refused otherwise (a dropdown value the page never offered)."""
    if not isinstance(value, str) or value not in options:
        shown = ", ".join(map(str, list(options)[:8])) + (", …" if len(options) > 8 else "")
        raise Refused(f"{name}: {short(value)} is not one of the offered values ({shown})")
    return value


def flag(value: object, name: str) -> bool:
    """A checkbox value: True / False only."""
    if not isinstance(value, bool):
        raise Refused(f"{name}: {short(value)} is not true / false")
    return value


def text(value: object, name: str, max_len: int = MAX_TEXT) -> str:
    """Typed text (a folder path): a string of at most `max_len` characters without NUL bytes."""
    if not isinstance(value, str):
        raise Refused(f"{name}: {short(value)} is not text")
    if len(value) > max_len:
        raise Refused(f"{name}: {len(value)} characters is longer than the {max_len} accepted")
    if "\x00" in value:
        raise Refused(f"{name}: contains a NUL byte")
    return value


def vector3(value: object, name: str):
    """A finite 3-vector as a (3,) float64 array (a click ray); refused otherwise."""
    import numpy as np

    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise Refused(f"{name}: {short(value)} is not a 3-vector") from None
    if a.shape != (3,) or not np.isfinite(a).all():
        raise Refused(f"{name}: {short(value)} is not a finite 3-vector")
    return a


def meta_dict(meta: object) -> dict:
    """meta.json content as a dict: anything else (a list, a number) counts as no meta data."""
    return meta if isinstance(meta, dict) else {}


def camera_of_meta(meta: object, frame_hw: tuple[int, int] | None = None):
    """(CameraIntrinsics | None, note): the meta.json camera when it is usable, else None and why.

    Refused: not an object, missing / extra keys, non-finite or non-positive focal lengths, a side
    above MAX_CAMERA_SIDE (a 100000 x 100000 camera would allocate tens of GB of rays), or a size
    other than the frames' (`frame_hw`), which the renderer's views would then not match.
    """
    from navwm.render import CameraIntrinsics

    cam = meta_dict(meta).get("camera")
    if cam is None:
        return None, ""
    if not isinstance(cam, dict):
        return None, f"meta.json camera is {type(cam).__name__}, not an object"
    try:
        w, h = int_in(cam.get("width"), 1, MAX_CAMERA_SIDE, "camera width"), int_in(cam.get("height"), 1, MAX_CAMERA_SIDE, "camera height")
        for k in ("fx", "fy"):
            if as_number(cam.get(k), f"camera {k}") <= 0:
                raise Refused(f"camera {k} must be positive")
        for k in ("cx", "cy"):
            as_number(cam.get(k), f"camera {k}")
        if frame_hw is not None and (h, w) != tuple(frame_hw):
            raise Refused(f"camera {w}x{h} does not match the {frame_hw[1]}x{frame_hw[0]} frames")
        return CameraIntrinsics.from_dict(cam), ""
    except (Refused, ValueError, TypeError) as e:
        return None, f"meta.json camera unusable ({e})"


CONFIG_SECTIONS = ("frames", "vae", "backbone", "reasoning", "trajectory", "world_model")
MAX_SIDECAR_BYTES = 16 << 20


def _json_file(path) -> tuple[object, str]:
    """(content, problem) of a small JSON side file; problem "" when it parsed."""
    from app.safeio import check_regular

    try:
        check_regular(path, MAX_SIDECAR_BYTES)
        return json.loads(path.read_text()), ""
    except (OSError, ValueError, UnicodeDecodeError) as e:  # GNMFormatError and JSONDecodeError are ValueErrors
        return None, str(e)


def config_section_warnings(folder) -> list[str]:
    """One line per section of CONFIG_SECTIONS that a checkpoint's config.json lacks (its defaults
    are then used, which for a trained model usually means weights that do not fit)."""
    from navwm.model.navwm import CONFIG_NAME

    cfg, _ = _json_file(Path(folder) / CONFIG_NAME)
    if not isinstance(cfg, dict):
        return []
    return [f"{CONFIG_NAME} has no '{sec}' section: the model was built with the default {sec} settings"
            for sec in CONFIG_SECTIONS if sec not in cfg]  # fmt: skip


def checkpoint_warnings(folder, model) -> list[str]:
    """What is off in a checkpoint folder whose weights loaded (one line each, empty when nothing):
    config.json sections that were missing (their defaults were used), and an anchors.json /
    normalization.json that is missing, unreadable or disagrees with the weights and config (the
    weights' anchor buffer and config.json are what the model uses)."""
    import numpy as np

    from navwm.model.navwm import ANCHORS_NAME, CONFIG_NAME, STATS_NAME

    folder = Path(folder)
    out = config_section_warnings(folder)
    traj = getattr(model, "trajectory", None)
    codebook = getattr(traj, "anchors", None) if traj is not None else None
    anchors, why = _json_file(folder / ANCHORS_NAME)
    if why:
        out.append(f"{ANCHORS_NAME}: {why} (the anchors stored with the weights are used)")
    elif not isinstance(anchors, dict) or "anchors_spacing_units" not in anchors:
        out.append(f"{ANCHORS_NAME} is not an object with 'anchors_spacing_units' (the anchors stored with the weights are used)")
    else:
        listed = anchors["anchors_spacing_units"]
        if (listed is None) != (codebook is None):
            out.append(f"{ANCHORS_NAME} " + ("lists no anchors but the weights hold a codebook" if listed is None
                                             else "lists anchors but this head has no codebook"))  # fmt: skip
        elif codebook is not None:
            try:
                a = np.asarray(listed, dtype=np.float64)
                ok = a.shape == tuple(codebook.shape) and np.allclose(a, codebook.detach().cpu().numpy(), atol=1e-4)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                out.append(f"{ANCHORS_NAME} disagrees with the anchor codebook stored with the weights (the weights' are used)")
    stats, why = _json_file(folder / STATS_NAME)
    if why:
        out.append(f"{STATS_NAME}: {why} (the latent scale and waypoint spacing of {CONFIG_NAME} are used)")
    elif not isinstance(stats, dict):
        out.append(f"{STATS_NAME} is not an object (the latent scale and waypoint spacing of {CONFIG_NAME} are used)")
    else:
        c = model.config
        for key, want in (("latent_scaling_factor", c.vae.scaling_factor), ("metric_waypoint_spacing", c.frames.spacing)):
            got = stats.get(key)
            if got is None:
                out.append(f"{STATS_NAME} has no '{key}' ({CONFIG_NAME}'s {want} is used)")
            elif isinstance(got, bool) or not isinstance(got, Real) or not math.isclose(float(got), float(want), rel_tol=1e-6):
                out.append(f"{STATS_NAME} '{key}' is {short(got)}, {CONFIG_NAME} says {want} ({CONFIG_NAME}'s is used)")
    return out
