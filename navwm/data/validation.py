"""A validation split carved from the TRAINING scenes (never from test).

What the learned goal-progress critic is validated on and what chooses the foresight score's
weights (navwm.eval.scorers, `navwm-choose-weights`): whole scenes of the train split are held
out, so a validation trajectory never shares a scene with a trajectory the critic trained on.
(The shipped world model did train on every train trajectory; the carve keeps the critic and the
weight choice honest, not the world model.)

    carve_validation(root, scenes_per_dataset=2, seed=0) -> Carve
        per dataset, `scenes_per_dataset` scenes (meta.json scene family + seed; a trajectory
        without scene meta is its own scene) drawn with `np.random.default_rng((seed, crc32(dataset)))`
        from the sorted scene keys of its train split; Carve.train / Carve.val: {dataset: [traj names]}

The carve is a pure function of (the root's train split and meta files, scenes_per_dataset, seed).
"""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import dataclass, field

import numpy as np

from navwm.data.gnm import GNMRoot


@dataclass
class Carve:
    train: dict[str, list[str]] = field(default_factory=dict)  # dataset -> trajectory names the critic trains on
    val: dict[str, list[str]] = field(default_factory=dict)  # dataset -> held-out trajectory names
    val_scenes: dict[str, list[str]] = field(default_factory=dict)  # dataset -> held-out scene keys
    scenes_per_dataset: int = 2
    seed: int = 0

    def describe(self) -> dict:
        """JSON-ready record of the carve (what a weights / critic file states about its split)."""
        return {"source_split": "train", "scenes_per_dataset": self.scenes_per_dataset, "seed": self.seed,
                "val_scenes": self.val_scenes, "val_trajectories": sum(map(len, self.val.values())),
                "train_trajectories": sum(map(len, self.train.values()))}  # fmt: skip


def scene_key(gnm: GNMRoot, dataset: str, name: str) -> str:
    """'family/seed' of a trajectory's scene (meta.json), or the trajectory name without scene meta."""
    f = gnm.traj_dir(dataset, name) / "meta.json"
    try:
        sc = json.loads(f.read_text())["scene"]
        return f"{sc['family']}/{int(sc['seed'])}"
    except (OSError, KeyError, TypeError, ValueError):
        return f"traj:{name}"


def carve_validation(root: str | os.PathLike | GNMRoot, scenes_per_dataset: int = 2, seed: int = 0) -> Carve:
    if scenes_per_dataset < 1:
        raise ValueError(f"carve_validation: scenes_per_dataset must be >= 1, got {scenes_per_dataset}")
    gnm = root if isinstance(root, GNMRoot) else GNMRoot(root)
    carve = Carve(scenes_per_dataset=scenes_per_dataset, seed=seed)
    for ds in gnm.datasets:
        if not (gnm.splits_dir / ds / "train" / "traj_names.txt").is_file():
            continue
        names = gnm.traj_names(ds, "train")
        if not names:
            continue
        keys = {n: scene_key(gnm, ds, n) for n in names}
        scenes = sorted(set(keys.values()))
        if len(scenes) <= scenes_per_dataset:
            # Holding out every scene would leave the critic nothing of this dataset to learn from.
            carve.train[ds] = list(names)
            continue
        rng = np.random.default_rng((seed, zlib.crc32(ds.encode())))  # a draw of its own per dataset
        held = sorted(scenes[i] for i in rng.choice(len(scenes), scenes_per_dataset, replace=False))
        carve.val_scenes[ds] = held
        carve.val[ds] = [n for n in names if keys[n] in held]
        carve.train[ds] = [n for n in names if keys[n] not in held]
    if not carve.val:
        raise ValueError(f"{gnm.root}: no dataset with more than {scenes_per_dataset} train scenes to carve a validation split from")
    return carve
