"""One checkpoint folder for a small network: `config.json` (with its type tag) + `model.safetensors`
(+ `metrics.json`), written atomically and read back strictly (STYLE: lerobot's saved policy).

Used by the planning extras that live in a NavWM checkpoint's subfolders: the goal-progress critic
(navwm.model.critic, `critic/`) and the goal reader (navwm.model.goal_reader, `goal_reader/`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Callable, TypeVar

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from navwm.io import atomic_directory

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
METRICS_NAME = "metrics.json"

M = TypeVar("M", bound=nn.Module)
C = TypeVar("C")


def tagged_config_json(config, type_tag: str, version: int) -> str:
    """A dataclass config as the folder's config.json: its fields under a type tag and a version."""
    return json.dumps({"type": type_tag, "version": version, **dataclasses.asdict(config)}, indent=2, sort_keys=True)


def tagged_config_from_dict(cls: type[C], d: dict, type_tag: str, version: int, kind: str, source: str) -> C:
    """The inverse of `tagged_config_json`: ValueError naming `source` for another type tag, another
    version or unknown fields (`kind`, e.g. "critic", in the message)."""
    d = dict(d)
    if d.pop("type", None) != type_tag:
        raise ValueError(f"{source}: not a {kind} config (type tag must be {type_tag!r})")
    if d.pop("version", None) != version:
        raise ValueError(f"{source}: {kind} config version is not {version}")
    try:
        return cls(**d)
    except TypeError as e:
        raise ValueError(f"{source}: {e}") from e


def save_folder(path: str | os.PathLike, module: nn.Module, config_json: str, type_tag: str, metrics: dict | None = None,
                dtype: torch.dtype | None = None) -> Path:  # fmt: skip
    """Write `path/` = config.json (`config_json`), model.safetensors (floating tensors cast to `dtype`
    when given, e.g. float16 for a shipped copy), metrics.json (when given), atomically."""

    def write(tmp: Path) -> None:
        (tmp / CONFIG_NAME).write_text(config_json)
        state = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
        if dtype is not None:
            state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
        save_file(state, str(tmp / WEIGHTS_NAME), metadata={"format": "pt", "type": type_tag})
        if metrics is not None:
            (tmp / METRICS_NAME).write_text(json.dumps(metrics, indent=1, sort_keys=True))

    return atomic_directory(path, write)


def load_folder(path: str | os.PathLike, kind: str, error: type[Exception], parse_config: Callable[[dict, str], object],
                build: Callable[[object], M], map_location: str = "cpu") -> M:  # fmt: skip
    """Rebuild the module from `path/config.json` (`parse_config(dict, source)`, which raises ValueError
    on a bad config) with `build(config)`, then load `path/model.safetensors` strictly, as float32.
    Every failure is one `error` naming the folder or file (`kind`, e.g. "critic", in the message)."""
    path = Path(path)
    cfg_file, w_file = path / CONFIG_NAME, path / WEIGHTS_NAME
    if not path.is_dir():
        raise error(f"{kind} folder {path} does not exist")
    for f in (cfg_file, w_file):
        if not f.is_file():
            raise error(f"{kind} {path} lacks {f.name}")
    try:
        cfg = parse_config(json.loads(cfg_file.read_text()), str(cfg_file))
    except (ValueError, json.JSONDecodeError) as e:
        raise error(f"{cfg_file}: {e}") from e
    model = build(cfg)
    try:
        state = load_file(str(w_file), device=map_location)
    except Exception as e:  # safetensors raises its own error types for corrupt files
        raise error(f"{w_file}: cannot read weights ({e})") from e
    own = model.state_dict()
    bad = sorted(set(own) ^ set(state)) + sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if bad:
        raise error(f"{w_file} does not match {cfg_file}: keys / shapes differ at {bad[:5]}")
    model.load_state_dict({k: v.float() for k, v in state.items()}, strict=True)
    return model.eval()
