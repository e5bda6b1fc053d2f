"""The benchmark spec (`scenes/benchmark.json`): which scenes, routes and camera make the dataset.

DESIGN.md section 2: several seen scene families whose held-out scenes form the test split, and
an unseen family (the TartanDrive role, paper section 4.1) that has only a test split. One
dataset per family, named `navwm_<family>`. Everything the generator does is a deterministic
function of this spec.

JSON layout:

    {"version": 1, "global_seed": 20240601,
     "image": {"width": 64, "height": 64, "hfov_deg": 90.0},
     "driver": {...optional DriverConfig overrides...},
     "recovery_share": 0.25,   # optional, default 0: share of each scene's trajectories that are recovery drives
     "families": {"office": {"role": "seen", "train_seeds": [...], "test_seeds": [...],
                             "routes_per_scene": 6}, ...}}
"""

from __future__ import annotations

import json
import math
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path

SPEC_VERSION = 1
ROLES = ("seen", "unseen")


class SpecError(ValueError):
    """A benchmark spec is invalid; the message names the file and the field."""


def dataset_name(family: str) -> str:
    return f"navwm_{family}"


@dataclass(frozen=True)
class ImageSpec:
    width: int = 64
    height: int = 64
    hfov_deg: float = 90.0


@dataclass(frozen=True)
class FamilySpec:
    name: str
    role: str  # "seen" | "unseen"
    train_seeds: tuple[int, ...]
    test_seeds: tuple[int, ...]
    routes_per_scene: int

    @property
    def dataset(self) -> str:
        return dataset_name(self.name)

    def scenes(self) -> list[tuple[int, str]]:
        """(scene seed, split) pairs in a fixed order: train scenes first, then test scenes."""
        return [(s, "train") for s in self.train_seeds] + [(s, "test") for s in self.test_seeds]


@dataclass(frozen=True)
class BenchmarkSpec:
    version: int
    global_seed: int
    image: ImageSpec
    families: dict[str, FamilySpec]
    driver: dict = field(default_factory=dict)  # DriverConfig field overrides
    source: str = "<memory>"  # the file it came from, for error messages
    # Share of each scene's trajectories that are recovery drives (navwm.robot.recovery, issue 14):
    # a scene whose nominal routes gave P trajectories (GNM pieces) also gets
    # floor(P * share / (1 - share) + 1/2) recovery recordings (one trajectory each).
    recovery_share: float = 0.0

    def recovery_routes(self, nominal_trajectories: int) -> int:
        """Recovery recordings of a scene whose nominal routes gave `nominal_trajectories` pieces."""
        return int(math.floor(nominal_trajectories * self.recovery_share / (1.0 - self.recovery_share) + 0.5))

    def driver_config(self):
        """The `DriverConfig` of this spec (defaults plus the spec's overrides)."""
        from navwm.robot.driver import DriverConfig

        return DriverConfig.from_dict(self.driver)

    def select(self, names: list[str]) -> "BenchmarkSpec":
        """The same spec restricted to the families `names` (unknown ones raise SpecError)."""
        unknown = [n for n in names if n not in self.families]
        if unknown:
            raise SpecError(f"{self.source}: families {unknown} are not in the spec (has {sorted(self.families)})")
        return BenchmarkSpec(self.version, self.global_seed, self.image, {n: self.families[n] for n in names},
                             dict(self.driver), self.source, self.recovery_share)  # fmt: skip


MAX_IMAGE_SIDE = 4096
MAX_RECOVERY_SHARE = 0.9  # a spec of recovery drives only would have no nominal route to learn from


def _int(v, where: str, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise SpecError(f"{where} must be an integer, got {v!r}")
    if lo is not None and v < lo:
        raise SpecError(f"{where} must be >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise SpecError(f"{where} must be <= {hi}, got {v!r}")
    return int(v)


def parse_spec(obj: dict, source: str = "<memory>", known_families: dict | None = None) -> BenchmarkSpec:
    """Validate a spec dict. `known_families` (name -> info with `.role`) defaults to
    `navwm.scenes.FAMILIES`; every family must be known and declare the role it has there."""
    if known_families is None:
        from navwm.scenes import FAMILIES as known_families  # imported lazily: scenes pull in trimesh
    f = source
    if not isinstance(obj, dict):
        raise SpecError(f"{f}: the spec must be a JSON object, got {type(obj).__name__}")
    allowed = {"version", "global_seed", "image", "families", "driver", "description", "recovery_share"}
    extra = sorted(set(obj) - allowed)
    if extra:
        raise SpecError(f"{f}: unknown top-level field(s) {extra} (allowed: {sorted(allowed)})")
    for key in ("version", "global_seed", "image", "families"):
        if key not in obj:
            raise SpecError(f"{f}: missing field '{key}'")
    version = _int(obj["version"], f"{f}: field 'version'")
    if version != SPEC_VERSION:
        raise SpecError(f"{f}: field 'version' is {version}, this code reads version {SPEC_VERSION}")
    seed = _int(obj["global_seed"], f"{f}: field 'global_seed'", lo=0)

    img = obj["image"]
    if not isinstance(img, dict) or set(img) != {"width", "height", "hfov_deg"}:
        raise SpecError(f"{f}: field 'image' must be an object with exactly width, height, hfov_deg; got {img!r}")
    # Up to 4096 pixels a side: a frame is rendered and held in memory whole (a 100000^2 frame would
    # need ~30 GB per buffer).
    w = _int(img["width"], f"{f}: field 'image.width'", lo=1, hi=MAX_IMAGE_SIDE)
    h = _int(img["height"], f"{f}: field 'image.height'", lo=1, hi=MAX_IMAGE_SIDE)
    fov = img["hfov_deg"]
    if isinstance(fov, bool) or not isinstance(fov, numbers.Real) or not 0 < fov < 180:
        raise SpecError(f"{f}: field 'image.hfov_deg' must be in (0, 180), got {fov!r}")
    image = ImageSpec(w, h, float(fov))

    driver = obj.get("driver", {})
    if not isinstance(driver, dict):
        raise SpecError(f"{f}: field 'driver' must be an object of DriverConfig overrides")
    if driver:
        from navwm.robot.driver import DriverConfig

        try:
            DriverConfig.from_dict(driver)
        except ValueError as e:
            raise SpecError(f"{f}: field 'driver' is invalid: {e}") from e

    share = obj.get("recovery_share", 0.0)
    if isinstance(share, bool) or not isinstance(share, numbers.Real) or not 0.0 <= share <= MAX_RECOVERY_SHARE:
        raise SpecError(f"{f}: field 'recovery_share' must be a number in [0, {MAX_RECOVERY_SHARE}], got {share!r}")

    fams = obj["families"]
    if not isinstance(fams, dict) or not fams:
        raise SpecError(f"{f}: field 'families' must be a non-empty object")
    families: dict[str, FamilySpec] = {}
    for name, fs in fams.items():
        where = f"{f}: field 'families.{name}'"

        def fld(sub: str) -> str:
            return f"{f}: field 'families.{name}.{sub}'"

        if name not in known_families:
            raise SpecError(f"{where}: unknown family '{name}' (known: {sorted(known_families)})")
        if not isinstance(fs, dict):
            raise SpecError(f"{where} must be an object")
        need = {"role", "train_seeds", "test_seeds", "routes_per_scene"}
        if set(fs) != need:
            raise SpecError(f"{where} must have exactly the fields {sorted(need)}, got {sorted(fs)}")
        role = fs["role"]
        if role not in ROLES:
            raise SpecError(f"{fld('role')} must be one of {ROLES}, got {role!r}")
        true_role = getattr(known_families[name], "role", role)
        if role != true_role:
            raise SpecError(f"{fld('role')} is '{role}' but family '{name}' is '{true_role}'")
        seeds = {}
        for key in ("train_seeds", "test_seeds"):
            lst = fs[key]
            if not isinstance(lst, list):
                raise SpecError(f"{fld(key)} must be a list of integers")
            seeds[key] = tuple(_int(s, fld(f"{key}[{i}]"), lo=0) for i, s in enumerate(lst))
            if len(set(seeds[key])) != len(seeds[key]):
                raise SpecError(f"{fld(key)} has duplicate seeds")
        both = sorted(set(seeds["train_seeds"]) & set(seeds["test_seeds"]))
        if both:
            raise SpecError(f"{where}: seeds {both} are in both train_seeds and test_seeds (test scenes must be held out)")
        if role == "unseen" and seeds["train_seeds"]:
            raise SpecError(f"{fld('train_seeds')} must be empty: unseen family '{name}' is never trained on")
        if not seeds["test_seeds"]:
            raise SpecError(f"{fld('test_seeds')} is empty: every family needs held-out test scenes")
        routes = _int(fs["routes_per_scene"], fld("routes_per_scene"), lo=1)
        families[name] = FamilySpec(name, role, seeds["train_seeds"], seeds["test_seeds"], routes)
    return BenchmarkSpec(version, seed, image, families, dict(driver), source, float(share))


def load_spec(path: str | os.PathLike, known_families: dict | None = None) -> BenchmarkSpec:
    """Read and validate a spec JSON file; errors name the file (and the field)."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise SpecError(f"{path}: cannot read spec ({e.strerror or e})") from e
    except UnicodeDecodeError as e:
        raise SpecError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from e
    except json.JSONDecodeError as e:
        raise SpecError(f"{path}: invalid JSON ({e})") from e
    return parse_spec(obj, str(path), known_families)
