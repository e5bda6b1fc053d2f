"""The pinhole camera-intrinsics type of the whole project: the renderer (navwm.render) draws with it
and the model (navwm.model.rays / warp: ray fields, the depth warp) reasons with it, so both agree
on one definition and one validation. Pixels: (u, v) = (col + 0.5, row + 0.5); `cx = W / 2` puts
the optical axis at the image centre (conventions: navwm.render.camera).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass


def _check_resolution(name: str, value) -> int:
    # bool is an int subclass, but `True` pixels is certainly a bug.
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"CameraIntrinsics: {name}={value!r} must be a positive integer")
    if value <= 0:
        raise ValueError(f"CameraIntrinsics: {name}={value!r} must be a positive integer")
    return int(value)


def _check_finite(name: str, value, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"CameraIntrinsics: {name}={value!r} must be a finite number")
    if positive and value <= 0:
        raise ValueError(f"CameraIntrinsics: {name}={value!r} must be positive")
    return float(value)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels; validated on construction."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        # frozen dataclass: normalise types through object.__setattr__ after validation.
        object.__setattr__(self, "width", _check_resolution("width", self.width))
        object.__setattr__(self, "height", _check_resolution("height", self.height))
        object.__setattr__(self, "fx", _check_finite("fx", self.fx, positive=True))
        object.__setattr__(self, "fy", _check_finite("fy", self.fy, positive=True))
        object.__setattr__(self, "cx", _check_finite("cx", self.cx, positive=False))
        object.__setattr__(self, "cy", _check_finite("cy", self.cy, positive=False))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> "CameraIntrinsics":
        """Square pixels, principal point at the image centre, horizontal field of view in degrees."""
        width = _check_resolution("width", width)
        height = _check_resolution("height", height)
        if isinstance(hfov_deg, bool) or not isinstance(hfov_deg, numbers.Real) or not (0.0 < hfov_deg < 180.0):
            raise ValueError(f"CameraIntrinsics.from_fov: hfov_deg={hfov_deg!r} must lie in (0, 180) degrees")
        fx = 0.5 * width / math.tan(math.radians(float(hfov_deg)) / 2.0)
        return cls(width=width, height=height, fx=fx, fy=fx, cx=width / 2.0, cy=height / 2.0)

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.fx))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.height / self.fy))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CameraIntrinsics":
        keys = {"width", "height", "fx", "fy", "cx", "cy"}
        if not isinstance(d, dict) or set(d) != keys:
            got = sorted(d) if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"CameraIntrinsics.from_dict: expected keys {sorted(keys)}, got {got}")
        return cls(**d)
