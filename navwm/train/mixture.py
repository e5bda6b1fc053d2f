"""Training on a weighted mixture of GNM datasets (the paper trains on RECON, SCAND, GoStanford and
SACSoN together and holds TartanDrive out as the unseen test).

A mixture file (YAML, or JSON which YAML reads too) names its members:

    version: 1
    samples_per_epoch: 20000      # optional; default: the sum of the seen members' sample counts
    members:
      recon:                      # any name
        root: /data/gnm           # a GNM root; its data_config.yaml gives metric_waypoint_spacing
        cache: /data/cache/gnm    # navwm-cache-latents output of that root (same VAE for every member)
        datasets: [recon]         # datasets of the root (default: every one with the split)
        split: train              # default train
        weight: 1.0               # share of every epoch's samples (normalised over seen members)
        role: seen                # seen = trained on; unseen = held out, never sampled
      tartan_drive: {root: ..., cache: ..., datasets: [tartan_drive], role: unseen}

Relative paths are relative to the mixture file's folder. Each member is a `LatentNavDataset`,
so it keeps its datasets' own waypoint spacing (waypoints are in spacing units, the world model
gets metres) and its own labels; its samples are masked for the losses it has no labels for.

Sampling is stratified and deterministic: epoch e of S samples gives member m exactly
n_m = S * w_m / sum(w) of them (largest remainders), drawn from a fresh permutation of the member's
samples per (seed, epoch, m), cycling when n_m exceeds the member's size (each cycle with its own
per-sample draws). Virtual sample i of epoch e is thus a pure function of (seed, epoch, i), which is
what the trainer's global batch indices and DDP rely on (navwm.train.trainer.global_batch_indices).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml

from navwm.model.config import NavWMConfig
from navwm.train.data import collate

MIXTURE_VERSION = 1
ROLES = ("seen", "unseen")
_MEMBER_KEYS = {"root", "cache", "datasets", "split", "weight", "role"}
_TOP_KEYS = {"version", "samples_per_epoch", "members", "description"}
_MIX_STREAM = 0x6D6978  # separates the mixture's permutations from every other seeded stream


class MixtureError(ValueError):
    """A mixture file is malformed or its members do not fit together; names the file and member."""


@dataclass(frozen=True)
class MixtureMember:
    name: str
    root: Path
    cache: Path
    datasets: tuple[str, ...] | None = None  # None: every dataset of the root that has the split
    split: str = "train"
    weight: float = 1.0
    role: str = "seen"


@dataclass(frozen=True)
class MixtureConfig:
    members: tuple[MixtureMember, ...]
    samples_per_epoch: int | None = None
    source: str = "<mixture>"

    @property
    def seen(self) -> tuple[MixtureMember, ...]:
        return tuple(m for m in self.members if m.role == "seen")

    @property
    def unseen(self) -> tuple[MixtureMember, ...]:
        return tuple(m for m in self.members if m.role == "unseen")

    def weights(self) -> np.ndarray:
        """Sampling probabilities (M_seen,) of the seen members."""
        w = np.array([m.weight for m in self.seen], np.float64)
        return w / w.sum()


def parse_mixture(obj, source: str = "<mixture>", base: str | os.PathLike = ".") -> MixtureConfig:
    """Validate a mixture mapping (see the module docstring); relative paths are joined to `base`."""
    def err(msg: str) -> MixtureError:
        return MixtureError(f"{source}: {msg}")

    if not isinstance(obj, dict):
        raise err(f"expected a mapping with 'members', got {type(obj).__name__}")
    extra = set(obj) - _TOP_KEYS
    if extra:
        raise err(f"unknown key(s) {sorted(extra)} (allowed: {sorted(_TOP_KEYS)})")
    if obj.get("version", MIXTURE_VERSION) != MIXTURE_VERSION:
        raise err(f"version {obj.get('version')!r} is not supported (expected {MIXTURE_VERSION})")
    spe = obj.get("samples_per_epoch")
    if spe is not None and (isinstance(spe, bool) or not isinstance(spe, int) or spe < 1):
        raise err(f"samples_per_epoch must be a positive integer, got {spe!r}")
    raw = obj.get("members")
    if not isinstance(raw, dict) or not raw:
        raise err("'members' must be a non-empty mapping of name -> {root, cache, ...}")
    base = Path(base)
    members = []
    for name, e in raw.items():
        where = f"members.{name}"
        if not isinstance(e, dict):
            raise err(f"{where} must be a mapping, got {type(e).__name__}")
        extra = set(e) - _MEMBER_KEYS
        if extra:
            raise err(f"{where}: unknown key(s) {sorted(extra)} (allowed: {sorted(_MEMBER_KEYS)})")
        for k in ("root", "cache"):
            if not isinstance(e.get(k), str) or not e[k]:
                raise err(f"{where}.{k} must be a path string")
        role = e.get("role", "seen")
        if role not in ROLES:
            raise err(f"{where}.role must be one of {ROLES}, got {role!r}")
        w = e.get("weight", 1.0)
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w <= 0:
            raise err(f"{where}.weight must be a positive number, got {w!r}")
        ds = e.get("datasets")
        if ds is not None and (not isinstance(ds, list) or not ds or not all(isinstance(d, str) and d for d in ds)):
            raise err(f"{where}.datasets must be a non-empty list of dataset names, got {ds!r}")
        split = e.get("split", "train")
        if not isinstance(split, str) or not split:
            raise err(f"{where}.split must be a split name, got {split!r}")
        members.append(MixtureMember(name=str(name), root=base / e["root"], cache=base / e["cache"],
                                     datasets=tuple(ds) if ds is not None else None, split=split,
                                     weight=float(w), role=role))  # fmt: skip
    cfg = MixtureConfig(tuple(members), spe, source)
    if not cfg.seen:
        raise err("no member has role 'seen': nothing to train on")
    # A held-out dataset must not leak into training.
    for u in cfg.unseen:
        for s in cfg.seen:
            if s.root.resolve() == u.root.resolve():
                both = set(s.datasets or ()) & set(u.datasets or ()) if (s.datasets and u.datasets) else {"(all datasets)"}
                if both:
                    raise err(f"unseen member '{u.name}' shares dataset(s) {sorted(both)} of {u.root} with seen member '{s.name}'")
    return cfg


def load_mixture(path: str | os.PathLike) -> MixtureConfig:
    """Read and validate a mixture file (YAML or JSON)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise MixtureError(f"{path}: cannot read mixture file ({e.strerror or e})") from e
    try:
        obj = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise MixtureError(f"{path}: invalid YAML / JSON ({e})") from e
    return parse_mixture(obj, str(path), path.parent)


def allocate(total: int, weights: np.ndarray) -> np.ndarray:
    """Integer counts (M,) summing to `total`, proportional to `weights` (largest remainders, ties
    to the lower index). Every member with a positive weight gets at least one sample when total >= M."""
    share = total * np.asarray(weights, np.float64) / np.sum(weights)
    counts = np.floor(share).astype(np.int64)
    rest = total - int(counts.sum())
    order = np.lexsort((np.arange(len(share)), -(share - counts)))
    counts[order[:rest]] += 1
    if total >= len(counts):
        for i in np.flatnonzero(counts == 0):  # a tiny weight still gets sampled
            j = int(np.argmax(counts))
            counts[j] -= 1
            counts[i] += 1
    return counts


@dataclass
class MixtureSource:
    """A `BatchSource` over the seen members of a mixture (see the module docstring)."""

    config: MixtureConfig
    model_config: NavWMConfig
    seed: int = 0
    members: list = field(default_factory=list)  # LatentNavDataset per seen member

    def __post_init__(self):
        from navwm.train.latents import MANIFEST, CacheError, LatentNavDataset

        cfg = self.config
        if not self.members:
            for k, m in enumerate(cfg.seen):
                try:
                    # Members get distinct seeds so their per-sample draws are independent streams.
                    self.members.append(LatentNavDataset(m.root, m.cache, m.split, self.model_config, seed=self.seed * 1024 + k,
                                                         datasets=list(m.datasets) if m.datasets else None))  # fmt: skip
                except (CacheError, ValueError, OSError) as e:
                    raise MixtureError(f"{cfg.source}: member '{m.name}' ({m.root}, cache {m.cache}): {e}") from e
            vaes = {}
            for m in cfg.seen:
                vaes[m.name] = json.loads((m.cache / MANIFEST).read_text()).get("vae_sha256")
            if len(set(vaes.values())) > 1:
                raise MixtureError(f"{cfg.source}: the members' latent caches were made with different VAE weights {vaes}; "
                                   "encode every root with the same --vae")  # fmt: skip
        self.sizes = np.array([len(d) for d in self.members], np.int64)  # (M,)
        self.length = int(cfg.samples_per_epoch or self.sizes.sum())
        self.counts = allocate(self.length, cfg.weights())  # (M,) samples of each member per epoch
        self.starts = np.concatenate([[0], np.cumsum(self.counts)])  # (M + 1,)
        self.cycles = np.maximum(1, -(-self.counts // self.sizes))  # (M,) passes over a member per epoch
        self._perm_epoch, self._perms = None, []

    def __len__(self) -> int:
        return self.length

    def describe(self) -> list[dict]:
        """One row per seen member: name, datasets with their spacings, samples, share per epoch."""
        rows = []
        for m, d, c in zip(self.config.seen, self.members, self.counts):
            rows.append({"member": m.name, "datasets": dict(zip(d.samples.datasets, d.samples.spacings)),
                         "samples": len(d), "per_epoch": int(c), "weight": m.weight})  # fmt: skip
        return rows

    def _permutations(self, epoch: int) -> list[np.ndarray]:
        if self._perm_epoch != epoch:
            self._perms = [np.random.default_rng((self.seed, epoch, k, _MIX_STREAM)).permutation(int(n)) for k, n in enumerate(self.sizes)]
            self._perm_epoch = epoch
        return self._perms

    def locate(self, index: int, epoch: int) -> tuple[int, int, int]:
        """(member k, member sample index j, member epoch) of virtual sample `index` in `epoch`."""
        if not 0 <= index < self.length:
            raise IndexError(f"mixture: index {index} out of range for {self.length} samples per epoch")
        k = int(np.searchsorted(self.starts, index, side="right") - 1)
        pos = index - int(self.starts[k])
        cycle, off = divmod(pos, int(self.sizes[k]))
        j = int(self._permutations(epoch)[k][off])
        return k, j, epoch * int(self.cycles[k]) + cycle

    def item(self, index: int, epoch: int) -> dict[str, np.ndarray]:
        k, j, e = self.locate(index, epoch)
        it = self.members[k].item(j, e)
        it["mixture_member"] = np.int64(k)
        return it

    def batch(self, indices: np.ndarray, epoch: int) -> dict[str, torch.Tensor]:
        return collate([self.item(int(i), epoch) for i in indices])

    def anchor_targets(self) -> np.ndarray:
        """Targets (S, 2) of the samples of epoch 0, so the anchor codebook sees the mixture's weights."""
        per_member = [d.anchor_targets() for d in self.members]
        return np.stack([per_member[k][j] for k, j, _ in (self.locate(i, 0) for i in range(self.length))]).astype(np.float32)


def build_mixture_source(path: str | os.PathLike, model_config: NavWMConfig, seed: int = 0) -> MixtureSource:
    return MixtureSource(load_mixture(path), model_config, seed)
