"""Latent cache: encode every frame of a GNM root once, so training never re-encodes images.

`build_latent_cache` writes, per trajectory, `<cache>/<dataset>/<traj>.npz` with
    latents   (T, C, h, h) float16  scaled VAE posterior modes (navwm.model.vae.encode_scaled)
    frames    (T, S, S, 3) uint8    the RGB frames at the model's image size S: the geometric prior
                                    of the world model warps the current frame in pixel space
                                    (navwm.model.warp), so training needs the image, not only its latent
    depth     (T, r, r)    float16  metres, 0 = invalid (only when the trajectory has depth)
    semantic  (T, r, r)    uint8    class ids (only when it has semantics)
    features  (T, C, r, r) float16  semantic feature pseudo-labels (only when navwm-label wrote
                                    semantic_features/; navwm.data.labels), with
    labels_settings ()     str      the settings id of the labels they came from
at the world-reasoning resolution r, plus `<cache>/manifest.json` naming the VAE weights it was made
with (their sha256) so a stale cache is refused. Files are written then renamed; a second run
skips finished trajectories, except those that gained labels since (or were relabelled), which are
encoded again. `LatentNavDataset` serves training batches (navwm.train.data) from it, with exactly
the sample plan (t, goal, goal mask) of `navwm.data.dataset.NavSampleDataset`.

The model config decides the semantic target: `reasoning.semantic_mode == "classes"` trains on the
exact class ids (benchmark scenes), "features" on the feature maps (MSE, real robot data, as in
the paper). A trajectory without the target of the model's mode, or without depth, has
`has_semantic` / `has_depth` False and contributes no such loss (NavWM.loss masks it); nothing is
faked for it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from navwm.constants import IGNORE_CLASS
from navwm.data.dataset import NavSampleDataset, local_goal_pose
from navwm.data.gnm import EXPERT_FILE, SEMANTIC_FEATURES_DIR, GNMRoot, atomic_write_text, read_expert_poses
from navwm.data.labels import MARKER_FILE
from navwm.geometry import expert_waypoints, future_waypoints
from navwm.model.config import NavWMConfig
from navwm.train.data import collate, flow_matching_draws

MANIFEST = "manifest.json"


class CacheError(RuntimeError):
    """The latent cache is missing, incomplete or was made with other VAE weights."""


def file_digest(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _resize_label(img: np.ndarray, r: int) -> np.ndarray:
    return cv2.resize(img, (r, r), interpolation=cv2.INTER_NEAREST) if img.shape[:2] != (r, r) else img


def _resize_features(f: np.ndarray, r: int) -> np.ndarray:
    """(C, s, s) -> (C, r, r): area average when shrinking (as the labeller pooled), bilinear when growing."""
    if f.shape[1:] == (r, r):
        return f
    x = torch.from_numpy(np.ascontiguousarray(f, dtype=np.float32))[None]
    y = torch.nn.functional.adaptive_avg_pool2d(x, r) if f.shape[1] > r else torch.nn.functional.interpolate(x, size=(r, r), mode="bilinear", align_corners=False)
    return y[0].numpy()


def _labels_settings(traj_dir: Path) -> str:
    """Settings id of the trajectory's navwm-label labels ("" when unknown)."""
    try:
        return str(json.loads((traj_dir / MARKER_FILE).read_text()).get("settings", ""))
    except (OSError, json.JSONDecodeError, AttributeError):
        return ""


def _cache_is_current(npz: Path, traj_dir: Path) -> bool:
    """The cached file exists and holds every label the trajectory has now (labels added or
    relabelled since it was written make it stale)."""
    if not npz.is_file():
        return False
    want = {"latents", "frames"} | {k for k, sub in (("depth", "depth"), ("semantic", "semantic"), ("features", SEMANTIC_FEATURES_DIR)) if (traj_dir / sub).is_dir()}
    try:
        with np.load(npz, allow_pickle=False) as z:
            if not want <= set(z.files):
                return False
            return "features" not in want or str(z["labels_settings"]) == _labels_settings(traj_dir)
    except (OSError, ValueError, KeyError):
        return False


@torch.no_grad()
def build_latent_cache(root: str | os.PathLike, vae_dir: str | os.PathLike, out: str | os.PathLike, reason_size: int,
                       image_size: int, splits: tuple[str, ...] = ("train", "test"), batch: int = 256) -> Path:
    """Encode all trajectories of `splits` of every dataset of `root`; returns the cache folder."""
    from navwm.train.vae import check_calibrated, load_vae

    out = Path(out)
    try:
        check_calibrated(vae_dir)
    except ValueError as e:
        raise CacheError(str(e)) from e
    vae = load_vae(vae_dir)
    digest = file_digest(Path(vae_dir) / "model.safetensors")
    manifest = {"vae_sha256": digest, "reason_size": reason_size, "image_size": image_size, "scaling_factor": vae.config.scaling_factor}
    if (out / MANIFEST).is_file():
        old = json.loads((out / MANIFEST).read_text())
        if old != manifest:
            raise CacheError(f"{out / MANIFEST} was made with other settings ({old}); remove {out} or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
    gnm = GNMRoot(root)
    todo = []
    for ds in gnm.datasets:
        for split in splits:
            if (gnm.splits_dir / ds / split / "traj_names.txt").is_file():
                todo += [(ds, n) for n in gnm.traj_names(ds, split) if not _cache_is_current(out / ds / f"{n}.npz", gnm.traj_dir(ds, n))]
    for ds, name in tqdm(todo, desc="latent cache", dynamic_ncols=True):
        tr = gnm.load_trajectory(ds, name)
        frames = np.stack([gnm.read_frame(p) for p in tr.frames])  # (T, H, W, 3)
        if frames.shape[1:3] != (image_size, image_size):
            frames = np.stack([cv2.resize(f, (image_size, image_size), interpolation=cv2.INTER_AREA) for f in frames])
        x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
        lat = torch.cat([vae.encode_scaled(x[i : i + batch]) for i in range(0, len(x), batch)]).numpy().astype(np.float16)
        arrays = {"latents": lat, "frames": np.ascontiguousarray(frames, dtype=np.uint8)}
        if tr.depth is not None:
            arrays["depth"] = np.stack([_resize_label(gnm.read_depth(p), reason_size) for p in tr.depth]).astype(np.float16)
        if tr.semantic is not None:
            arrays["semantic"] = np.stack([_resize_label(gnm.read_semantic(p), reason_size) for p in tr.semantic]).astype(np.uint8)
        if tr.semantic_features is not None:
            arrays["features"] = np.stack([_resize_features(gnm.read_semantic_features(p), reason_size) for p in tr.semantic_features]).astype(np.float16)
            arrays["labels_settings"] = np.array(_labels_settings(tr.directory))
        final = out / ds / f"{name}.npz"
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(f".{name}.tmp-{os.getpid()}.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, final)
    return out


class LatentNavDataset:
    """Training batches from the latent cache; implements the trainer's `BatchSource`."""

    def __init__(self, root: str | os.PathLike, cache: str | os.PathLike, split: str, config: NavWMConfig, seed: int = 0,
                 datasets: list[str] | None = None, goal_mask_prob: float = 0.15):
        fc = config.frames
        self.cfg = config
        self.samples = NavSampleDataset(root, split, datasets=datasets, context=fc.context, horizon=fc.horizon,
                                        goal_offset=fc.goal_offset, goal_mask_prob=goal_mask_prob, seed=seed,
                                        goal_near=(fc.goal_near_share, fc.goal_near_max))  # fmt: skip
        if len(self.samples) == 0:
            raise CacheError(f"{root}: split '{split}' has no sample with {fc.context} context and {fc.horizon} future frames")
        cache = Path(cache)
        if not (cache / MANIFEST).is_file():
            raise CacheError(f"{cache}: no latent cache here (run navwm-cache-latents first)")
        man = json.loads((cache / MANIFEST).read_text())
        r = config.reasoning_size
        if man["reason_size"] != r or man["image_size"] != fc.image_size:
            raise CacheError(f"{cache / MANIFEST}: made for reasoning maps {man['reason_size']} / images {man['image_size']}, the model needs {r} / {fc.image_size}")
        if abs(man["scaling_factor"] - config.vae.scaling_factor) > 1e-6 * max(1.0, abs(config.vae.scaling_factor)):
            raise CacheError(f"{cache / MANIFEST}: latents scaled by {man['scaling_factor']}, the model's VAE uses {config.vae.scaling_factor}")
        rc = config.reasoning
        self.semantic_key = "semantic" if rc.semantic_mode == "classes" else "features"
        self.r, self.seed = r, seed
        # The proposal heads' targets (TrajectoryConfig.targets): the expert's poses where the data hold
        # them (every benchmark trajectory, navwm-generate); a folder without a meta.json (upstream GNM
        # data, real robots: no map to plan on) keeps its recorded poses.
        self.expert: list[np.ndarray | None] = [None] * len(self.samples.trajectories)
        if config.trajectory.enabled and config.trajectory.targets == "expert":
            for i, tr in enumerate(self.samples.trajectories):
                self.expert[i] = read_expert_poses(tr.directory, len(tr))
                if self.expert[i] is None and tr.meta is not None:
                    raise CacheError(f"{tr.directory}: no {EXPERT_FILE}, which trajectory targets 'expert' train on "
                                     f"(rerun navwm-generate on {root}: it adds them without rendering)")  # fmt: skip
                if self.expert[i] is not None and self.expert[i].shape[1] < fc.horizon:
                    raise CacheError(f"{tr.directory / EXPERT_FILE}: {self.expert[i].shape[1]} expert poses per frame, the model's horizon is {fc.horizon}")
        self.arrays = []
        for tr in self.samples.trajectories:
            f = cache / tr.dataset / f"{tr.name}.npz"
            if not f.is_file():
                raise CacheError(f"{f}: trajectory missing from the latent cache (rerun navwm-cache-latents)")
            with np.load(f, allow_pickle=False) as z:
                self.arrays.append({k: z[k] for k in z.files})
            if len(self.arrays[-1]["latents"]) != len(tr):
                raise CacheError(f"{f}: {len(self.arrays[-1]['latents'])} latents for {len(tr)} poses (stale cache)")
            feats = self.arrays[-1].get("features")
            if self.semantic_key == "features" and feats is not None and feats.shape[1] != rc.semantic_channels:
                raise CacheError(f"{f}: {feats.shape[1]} semantic feature channels, the model's reasoning.semantic_channels is "
                                 f"{rc.semantic_channels} (label with navwm-label --channels {rc.semantic_channels})")  # fmt: skip

    def __len__(self) -> int:
        return len(self.samples)

    def item(self, index: int, epoch: int) -> dict[str, np.ndarray]:
        fc = self.cfg.frames
        m, n = fc.context, fc.horizon
        k, t, g, masked = self.samples.plan(index, epoch)
        tr, arr = self.samples.trajectories[k], self.arrays[k]
        spacing = self.samples.spacings[self.samples.dataset_of(k)]
        lat = arr["latents"]
        c, h = lat.shape[1], lat.shape[2]
        rng = np.random.default_rng((self.seed, epoch, index, 1))  # separate stream from the plan's
        frame, tau, noise = flow_matching_draws(rng, n, c, h)
        has_d, has_s = "depth" in arr, self.semantic_key in arr
        # Labels of frames t .. t+N: the current frame's depth is what stage 1 warps by.
        if self.semantic_key == "semantic":
            sem = arr["semantic"][t : t + 1 + n].astype(np.int64) if has_s else np.full((n + 1, self.r, self.r), IGNORE_CLASS, np.int64)
        else:  # (N+1, C, r, r) feature maps; zeros where absent are masked by has_semantic, never trained on
            sem = arr["features"][t : t + 1 + n].astype(np.float32) if has_s else np.zeros((n + 1, self.cfg.reasoning.semantic_channels, self.r, self.r), np.float32)
        depth = arr["depth"][t : t + 1 + n].astype(np.float32) if has_d else np.zeros((n + 1, self.r, self.r), np.float32)
        if "frames" in arr:
            image = arr["frames"][t].transpose(2, 0, 1).astype(np.float32) / 255.0  # (3, S, S)
        else:  # a cache written before frames were cached: refused where the prior needs the image
            if self.cfg.world_model.enabled and self.cfg.world_model.prior != "none":
                raise CacheError(f"{tr.dataset}/{tr.name}: the latent cache has no frames, which the geometric prior needs (rerun navwm-cache-latents)")
            image = np.zeros((3, fc.image_size, fc.image_size), np.float32)
        # Where the goal frame lies in the robot frame at t (spacing units, rad) and how many steps
        # ahead: the goal head's targets (zeros for a masked goal, which it does not learn from).
        goal_pose = np.zeros(3, np.float32) if masked else local_goal_pose(tr, t, g, spacing).astype(np.float32)
        return {
            "context": lat[t - m : t].astype(np.float32),
            "goal_pose": goal_pose,
            "goal_steps": np.int64(0 if masked else g - t),
            "obs": lat[t].astype(np.float32),
            "goal": np.zeros((c, h, h), np.float32) if masked else lat[g].astype(np.float32),
            "goal_mask": np.bool_(masked),
            "future": lat[t + 1 : t + 1 + n].astype(np.float32),
            "waypoints": future_waypoints(tr.position, tr.yaw, t, n, spacing).astype(np.float32),
            **({"target_waypoints": self._targets(k, t)} if self.expert_targets else {}),
            "spacing": np.float32(spacing),
            "future_depth": depth[1:],
            "future_semantic": sem[1:],
            "obs_depth": depth[0],
            "obs_semantic": sem[0],
            "obs_image": image,
            "has_depth": np.bool_(has_d), "has_semantic": np.bool_(has_s),
            "fm_frame": np.int64(frame), "fm_tau": np.float32(tau), "fm_noise": noise,
        }

    @property
    def expert_targets(self) -> bool:
        """Whether the samples carry "target_waypoints" (TrajectoryConfig.targets = "expert")."""
        return self.cfg.trajectory.enabled and self.cfg.trajectory.targets == "expert"

    def _targets(self, k: int, t: int) -> np.ndarray:
        """The proposal heads' target (N, 3) for anchor frame t of trajectory k: the expert's poses, or
        the recorded ones for a trajectory without expert labels."""
        tr, n = self.samples.trajectories[k], self.cfg.frames.horizon
        spacing = self.samples.spacings[self.samples.dataset_of(k)]
        if self.expert[k] is None:
            return future_waypoints(tr.position, tr.yaw, t, n, spacing).astype(np.float32)
        return expert_waypoints(self.expert[k], tr.position, tr.yaw, t, n, spacing).astype(np.float32)

    def batch(self, indices: np.ndarray, epoch: int) -> dict[str, torch.Tensor]:
        return collate([self.item(int(i), epoch) for i in indices])

    def anchor_targets(self) -> np.ndarray:
        """Ground-truth targets (S, 2): the last waypoint the proposal heads learn of every training
        sample (the expert's with targets "expert")."""
        n = self.cfg.frames.horizon
        out = []
        for i in range(len(self.samples)):
            k, t = self.samples.location(i)
            if self.expert_targets:
                out.append(self._targets(k, t)[-1, :2])
                continue
            tr = self.samples.trajectories[k]
            out.append(future_waypoints(tr.position, tr.yaw, t, n, self.samples.spacings[self.samples.dataset_of(k)])[-1, :2])
        return np.asarray(out, dtype=np.float32)


def cache_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="navwm-cache-latents", description="Encode every frame of a GNM root with the VAE once.")
    p.add_argument("--data", required=True, help="GNM root")
    p.add_argument("--vae", required=True, help="VAE checkpoint folder")
    p.add_argument("--out", required=True, help="cache folder")
    p.add_argument("--preset", default="default", help="model preset whose reasoning-map size and image size the cache serves")
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    from navwm.model.config import preset

    cfg = preset(a.preset)
    out = build_latent_cache(a.data, a.vae, a.out, cfg.reasoning_size, cfg.frames.image_size)
    print(f"navwm-cache-latents: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(cache_main())
