"""`NavSampleDataset`: training / evaluation samples from any GNM root (DESIGN.md section 2).

One sample is anchored at frame t of a trajectory: M context frames t-M..t-1, the current
observation t, a goal frame g later on the same trajectory (g - t drawn uniformly from `goal_offset`,
default N..GOAL_OFFSET_MAX = 64 frames, clipped to the trajectory's end; hidden with probability
`goal_mask_prob`; 15% in the paper's implementation details, section 4.1), and the N future
frames t+1..t+N with their waypoints / actions (GNM conventions, `navwm.geometry`) and, on
benchmark data, their depth and semantics (the targets of latent world reasoning, section 3.3).

Valid anchors: t >= M and t + N < T. Per-sample randomness (goal offset, goal mask) comes from
`np.random.default_rng((seed, epoch, index))`, so a sample is a pure function of
(seed, epoch, index) whatever the DataLoader worker; call `set_epoch(e)` between epochs (with
persistent workers, recreate the loader or the workers keep their own copy of the epoch).

Shapes: M context frames, N horizon, H x W pixels (after `image_size` resizing).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from navwm.constants import GOAL_OFFSET_MAX, IGNORE_CLASS
from navwm.data.gnm import GNMFormatError, GNMRoot, Trajectory
from navwm.geometry import future_waypoints, to_local, waypoints_to_actions


def local_goal_pose(tr: Trajectory, t: int, g: int, spacing: float) -> np.ndarray:
    """(3,) frame g's pose in the robot frame at frame t: x, y in spacing units, yaw in radians."""
    gxy, gyaw = to_local(tr.position[g : g + 1], tr.yaw[g : g + 1], tr.position[t], float(tr.yaw[t]))
    return np.array([gxy[0, 0] / spacing, gxy[0, 1] / spacing, gyaw[0]])


@dataclass(frozen=True)
class SampleConfig:
    context: int = 4  # M
    horizon: int = 4  # N
    goal_offset: tuple[int, int] = (4, GOAL_OFFSET_MAX)  # inclusive range of g - t, clipped to the trajectory end
    goal_mask_prob: float = 0.15
    image_size: tuple[int, int] | None = None  # (H, W) to resize to, None = as stored
    seed: int = 0
    # Near goals (issue 14): with probability goal_near_share the offset is drawn from
    # [lo, goal_near_max] instead of [lo, hi]. 0 keeps the uniform draw (and the random stream) as it was.
    goal_near_share: float = 0.0
    goal_near_max: int = 12

    def __post_init__(self) -> None:
        if not 0.0 <= self.goal_near_share <= 1.0 or self.goal_near_max < 1:
            raise ValueError(f"NavSampleDataset: goal_near_share must be in [0, 1] and goal_near_max >= 1, got {self.goal_near_share}, {self.goal_near_max}")
        if not (isinstance(self.context, int) and self.context >= 0):
            raise ValueError(f"NavSampleDataset: context must be an int >= 0, got {self.context!r}")
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"NavSampleDataset: horizon must be an int >= 1, got {self.horizon!r}")
        lo, hi = self.goal_offset
        if not (1 <= lo <= hi):
            raise ValueError(f"NavSampleDataset: goal_offset must satisfy 1 <= lo <= hi, got {self.goal_offset}")
        if not 0.0 <= self.goal_mask_prob <= 1.0:
            raise ValueError(f"NavSampleDataset: goal_mask_prob must be in [0, 1], got {self.goal_mask_prob}")
        if self.image_size is not None and not (len(self.image_size) == 2 and min(self.image_size) >= 1):
            raise ValueError(f"NavSampleDataset: image_size must be (H, W) positive, got {self.image_size}")


def _as_size(image_size) -> tuple[int, int] | None:
    if image_size is None:
        return None
    if isinstance(image_size, int):
        return (image_size, image_size)
    return tuple(int(s) for s in image_size)


class NavSampleDataset(Dataset):
    """Samples over the trajectories of `split` in `datasets` (default: every dataset of the root
    that has that split) of the GNM root `root`. See the module docstring for the item contract."""

    def __init__(self, root: str | os.PathLike, split: str, datasets: list[str] | None = None,
                 context: int = 4, horizon: int = 4, goal_offset: tuple[int, int] | None = None,
                 goal_mask_prob: float = 0.15, image_size: int | tuple[int, int] | None = None,
                 seed: int = 0, splits_dir: str | os.PathLike | None = None,
                 data_config: str | os.PathLike | None = None, goal_near: tuple[float, int] = (0.0, 12)):  # fmt: skip
        self.cfg = SampleConfig(context, horizon, tuple(goal_offset) if goal_offset is not None else (horizon, GOAL_OFFSET_MAX),
                                goal_mask_prob, _as_size(image_size), seed, float(goal_near[0]), int(goal_near[1]))  # fmt: skip
        self.gnm = GNMRoot(root, splits_dir=splits_dir, data_config=data_config)
        self.split = split
        explicit = datasets is not None
        names = list(datasets) if explicit else self.gnm.datasets
        self.datasets: list[str] = []
        self.spacings: list[float] = []
        self.trajectories: list[Trajectory] = []
        self._traj_dataset: list[int] = []
        for name in names:
            split_file = self.gnm.splits_dir / name / split / "traj_names.txt"
            if not split_file.is_file():
                if explicit:
                    raise GNMFormatError(f"{split_file}: split '{split}' of dataset '{name}' not found")
                continue
            di = len(self.datasets)
            self.datasets.append(name)
            self.spacings.append(self.gnm.spacing(name))
            for tn in self.gnm.traj_names(name, split):
                self.trajectories.append(self.gnm.load_trajectory(name, tn))
                self._traj_dataset.append(di)
        m, n = self.cfg.context, self.cfg.horizon
        rows = [np.stack([np.full(len(tr) - n - m, k), np.arange(m, len(tr) - n)], axis=1)
                for k, tr in enumerate(self.trajectories) if len(tr) - n - m > 0]  # fmt: skip
        self._index = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 2), np.int64)  # (S, 2)
        self.epoch = 0

    # ------------------------------------------------------------------ index helpers

    def __len__(self) -> int:
        return len(self._index)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def entry(self, index: int) -> tuple[str, str, int]:
        """(dataset name, trajectory name, t) of sample `index`."""
        k, t = self._index[index]
        tr = self.trajectories[k]
        return tr.dataset, tr.name, int(t)

    @property
    def entries(self) -> list[tuple[str, str, int]]:
        """(dataset, trajectory name, t) of every sample, in index order."""
        return [self.entry(i) for i in range(len(self))]

    def frame_paths(self, traj_index: int) -> tuple[Path, ...]:
        """RGB frame paths of trajectory `traj_index` (for building a latent cache)."""
        return self.trajectories[traj_index].frames

    def traj_index(self, index: int) -> int:
        return int(self._index[index, 0])

    def location(self, index: int) -> tuple[int, int]:
        """(trajectory index k, anchor frame t) of sample `index`."""
        k, t = self._index[index]
        return int(k), int(t)

    def dataset_of(self, traj_index: int) -> int:
        """Index into `datasets` / `spacings` of trajectory `traj_index`."""
        return self._traj_dataset[traj_index]

    def plan(self, index: int, epoch: int | None = None) -> tuple[int, int, int, bool]:
        """The random draws of sample `index`: (trajectory k, anchor t, goal frame g, goal masked).

        A pure function of (seed, epoch, index); `epoch` defaults to the one set by `set_epoch`.
        Latent-cache datasets call this to reproduce exactly the samples of this class.
        """
        if not 0 <= index < len(self):
            raise IndexError(f"NavSampleDataset: index {index} out of range for {len(self)} samples")
        cfg = self.cfg
        k, t = self.location(index)
        rng = np.random.default_rng((cfg.seed, self.epoch if epoch is None else int(epoch), index))
        last = min(cfg.goal_offset[1], len(self.trajectories[k]) - 1 - t)  # t + N < T, so last >= N >= 1
        first = min(cfg.goal_offset[0], last)
        if cfg.goal_near_share > 0 and rng.random() < cfg.goal_near_share:
            last = max(first, min(last, cfg.goal_near_max))
        g = t + int(rng.integers(first, last + 1))
        masked = bool(rng.random() < cfg.goal_mask_prob)
        return k, t, g, masked

    # ------------------------------------------------------------------ loading

    def _rgb(self, path: Path) -> np.ndarray:
        img = self.gnm.read_frame(path)  # (H, W, 3) uint8 RGB; names a missing file
        if self.cfg.image_size is not None and img.shape[:2] != self.cfg.image_size:
            img = cv2.resize(img, self.cfg.image_size[::-1], interpolation=cv2.INTER_AREA)
        return img.astype(np.float32).transpose(2, 0, 1) / np.float32(255.0)  # (3, H, W)

    def _label(self, path: Path, depth: bool) -> np.ndarray:
        img = self.gnm.read_depth(path) if depth else self.gnm.read_semantic(path)
        if self.cfg.image_size is not None and img.shape[:2] != self.cfg.image_size:
            img = cv2.resize(img, self.cfg.image_size[::-1], interpolation=cv2.INTER_NEAREST)
        return img

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        m, n = cfg.context, cfg.horizon
        k, t, g, masked = self.plan(index)
        tr = self.trajectories[k]
        di = self._traj_dataset[k]
        spacing = self.spacings[di]

        context = np.stack([self._rgb(tr.frames[i]) for i in range(t - m, t)]) if m else None  # (M, 3, H, W)
        obs = self._rgb(tr.frames[t])  # (3, H, W)
        future = np.stack([self._rgb(tr.frames[i]) for i in range(t + 1, t + 1 + n)])  # (N, 3, H, W)
        hw = obs.shape[1:]
        if context is None:
            context = np.zeros((0, 3, *hw), np.float32)
        goal = np.zeros_like(obs) if masked else self._rgb(tr.frames[g])
        # Labels of frames t (the current one: the geometric prior warps it by its depth) .. t+N.
        if tr.depth is not None:
            depth = np.stack([self._label(tr.depth[i], True) for i in range(t, t + 1 + n)])  # (N+1, H, W)
        else:
            depth = np.zeros((n + 1, *hw), np.float32)
        if tr.semantic is not None:
            sem = np.stack([self._label(tr.semantic[i], False) for i in range(t, t + 1 + n)]).astype(np.int64)
        else:
            sem = np.full((n + 1, *hw), IGNORE_CLASS, np.int64)

        goal_pose = local_goal_pose(tr, t, g, spacing)  # (3,)
        wp = future_waypoints(tr.position, tr.yaw, t, n, spacing)  # (N, 3)
        act = waypoints_to_actions(wp)  # (N, 3)

        def f32(a):
            return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

        return {
            "context": f32(context),
            "obs": f32(obs),
            "goal": f32(goal),
            "goal_mask": torch.tensor(masked),
            "goal_pose": f32(goal_pose),
            "future": f32(future),
            "waypoints": f32(wp),
            "actions": f32(act),
            "future_depth": f32(depth[1:]),
            "future_semantic": torch.from_numpy(np.ascontiguousarray(sem[1:])),
            "obs_depth": f32(depth[0]),  # (H, W) metres, 0 = no hit / no label
            "obs_semantic": torch.from_numpy(np.ascontiguousarray(sem[0])),
            "has_depth": torch.tensor(tr.depth is not None),
            "has_semantic": torch.tensor(tr.semantic is not None),
            "spacing": torch.tensor(spacing, dtype=torch.float32),
            "dataset_index": torch.tensor(di, dtype=torch.int64),
            "traj_index": torch.tensor(k, dtype=torch.int64),
            "t": torch.tensor(t, dtype=torch.int64),
            "goal_t": torch.tensor(g, dtype=torch.int64),
        }
