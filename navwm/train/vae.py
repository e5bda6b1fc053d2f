"""Training and checkpoints of the KL autoencoder that replaces the SD VAE (DESIGN.md section 3).

A VAE checkpoint is a folder: `config.json` (type "navwm-vae", version, the `VAEConfig`) and
`model.safetensors`. `load_vae` rebuilds and loads strictly. Training reuses the NavWM trainer
(`navwm.train.trainer.Trainer`): `VAETrainable` adapts the autoencoder to its protocol, and
`FrameSource` serves random frames of the train split from memory. After training, the latent
scaling factor is set to 1 / std of the training latents and written into the exported config.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from navwm.io import atomic_directory
from navwm.model.vae import KLAutoencoder, VAEConfig

VAE_TYPE = "navwm-vae"
VAE_VERSION = 1


class VAEConfigFile:
    """The `config` object the trainer writes beside resumable weights."""

    def __init__(self, cfg: VAEConfig):
        self.cfg = cfg

    def to_json(self) -> str:
        return json.dumps({"type": VAE_TYPE, "version": VAE_VERSION, **dataclasses.asdict(self.cfg)}, indent=2, sort_keys=True)


def save_vae(vae: KLAutoencoder, path: str | os.PathLike, extra: dict | None = None) -> Path:
    """Write `path/` = config.json + model.safetensors (+ train_info.json), atomically."""
    def write(tmp: Path) -> None:
        (tmp / "config.json").write_text(VAEConfigFile(vae.config).to_json())
        save_file({k: v.detach().contiguous().cpu() for k, v in vae.state_dict().items()}, str(tmp / "model.safetensors"))
        if extra:
            (tmp / "train_info.json").write_text(json.dumps(extra, indent=1, sort_keys=True, default=str))

    return atomic_directory(path, write)


def load_vae(path: str | os.PathLike) -> KLAutoencoder:
    """Rebuild a `KLAutoencoder` from a VAE checkpoint folder; strict load, clear errors."""
    path = Path(path)
    cfg_file, w_file = path / "config.json", path / "model.safetensors"
    if not cfg_file.is_file() or not w_file.is_file():
        raise FileNotFoundError(f"VAE checkpoint {path} needs config.json and model.safetensors")
    d = json.loads(cfg_file.read_text())
    if d.pop("type", None) != VAE_TYPE or d.pop("version", None) != VAE_VERSION:
        raise ValueError(f"{cfg_file}: not a {VAE_TYPE} v{VAE_VERSION} config")
    vae = KLAutoencoder(VAEConfig(**d))
    state = load_file(str(w_file))
    try:
        vae.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{w_file} does not match {cfg_file}: {e}") from e
    return vae.eval()


class VAETrainable(nn.Module):
    """Adapts `KLAutoencoder` to the trainer protocol: forward(batch, stage) -> (loss, logs)."""

    def __init__(self, vae: KLAutoencoder):
        super().__init__()
        self.vae = vae
        self.config = VAEConfigFile(vae.config)

    def forward(self, batch: dict[str, torch.Tensor], stage: int = 1) -> tuple[torch.Tensor, dict[str, float]]:
        gen = torch.Generator().manual_seed(int(batch["seed"]))
        out = self.vae.loss(batch["images"], generator=gen)
        return out["total"], {k: float(v.detach()) for k, v in out.items()}

    def save_pretrained(self, path: str | os.PathLike, extra: dict | None = None) -> Path:
        return save_vae(self.vae, path, extra)


class FrameSource:
    """Frames (F, H, W, 3) uint8 held in memory; batches are random horizontal flips of them."""

    def __init__(self, frames: np.ndarray, seed: int = 0):
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"frames must be (F, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
        self.frames, self.seed = frames, seed

    def __len__(self) -> int:
        return len(self.frames)

    def batch(self, indices: np.ndarray, epoch: int) -> dict[str, torch.Tensor]:
        x = torch.from_numpy(self.frames[np.sort(indices)]).permute(0, 3, 1, 2).float() / 255.0  # (B, 3, H, W)
        rng = np.random.default_rng((self.seed, epoch, int(indices[0]) if len(indices) else 0))
        flip = torch.from_numpy(rng.random(len(x)) < 0.5)
        x = torch.where(flip[:, None, None, None], x.flip(-1), x)
        return {"images": x, "seed": torch.tensor(int(rng.integers(2**31)))}


@torch.no_grad()
def calibrate_scaling(vae: KLAutoencoder, frames: np.ndarray, n: int = 2048, seed: int = 0) -> float:
    """Set and return the scaling factor 1 / std of the posterior-mode latents of up to n frames."""
    idx = np.random.default_rng(seed).choice(len(frames), min(n, len(frames)), replace=False)
    x = torch.from_numpy(frames[np.sort(idx)]).permute(0, 3, 1, 2).float() / 255.0
    vae.set_scaling_factor(1.0)
    sf = vae.estimate_scaling_factor(x)
    vae.set_scaling_factor(sf)
    return sf


def load_split_frames(root: str | os.PathLike, split: str, image_size: int) -> np.ndarray:
    """Every frame (F, S, S, 3) uint8 of `split` over all datasets of a GNM root that have it."""
    import cv2
    from tqdm import tqdm

    from navwm.data.gnm import GNMRoot

    gnm = GNMRoot(root)
    paths = []
    for ds in gnm.datasets:
        if (gnm.splits_dir / ds / split / "traj_names.txt").is_file():
            for name in gnm.traj_names(ds, split):
                paths += gnm.load_trajectory(ds, name).frames
    if not paths:
        raise ValueError(f"{root}: no trajectory in any '{split}' split")
    out = np.empty((len(paths), image_size, image_size, 3), np.uint8)
    for i, p in enumerate(tqdm(paths, desc=f"loading {split} frames", dynamic_ncols=True, mininterval=2)):
        f = gnm.read_frame(p)
        out[i] = f if f.shape[:2] == (image_size, image_size) else cv2.resize(f, (image_size, image_size), interpolation=cv2.INTER_AREA)
    return out


def extract_vae(checkpoint: str | os.PathLike, out: str | os.PathLike) -> Path:
    """The frozen VAE inside a NavWM checkpoint folder, written as a VAE checkpoint `out/`.

    A retrained NavWM keeps the autoencoder every other shipped checkpoint was trained with, so
    their latents (and foresight numbers) stay comparable; its float16 weights load into float32."""
    from navwm.model.navwm import NavWM

    model = NavWM.from_pretrained(checkpoint)
    return save_vae(model.vae, out, extra={"extracted_from": str(checkpoint), "scaling_factor": model.config.vae.scaling_factor})


def main(argv: list[str] | None = None) -> int:
    """navwm-train-vae: train the KL autoencoder on the train-split frames; resumable."""
    import argparse

    from navwm.model.config import preset
    from navwm.train.trainer import TrainConfig, Trainer

    p = argparse.ArgumentParser(prog="navwm-train-vae", description="Train the NavWM KL autoencoder on the frames of a GNM root.")
    p.add_argument("--data", default=None, help="GNM root (its train splits are used)")
    p.add_argument("--out", required=True, help="run folder; the exported VAE is <out>/final")
    p.add_argument("--from-checkpoint", default=None, metavar="NAVWM_DIR",
                   help="train nothing: write the VAE inside this NavWM checkpoint to <out>/final (keeps shipped checkpoints comparable)")
    p.add_argument("--preset", default="default", help="NavWM preset whose VAE config and image size to train")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=200)
    p.add_argument("--stop-after", type=int, default=None)
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args(argv)
    if a.from_checkpoint is not None:
        out = extract_vae(a.from_checkpoint, Path(a.out) / "final")
        print(f"navwm-train-vae: wrote the VAE of {a.from_checkpoint} to {out}")
        return 0
    if a.data is None or a.steps is None:
        p.error("--data and --steps are required to train (or pass --from-checkpoint)")
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    cfg = preset(a.preset)
    frames = load_split_frames(a.data, "train", cfg.frames.image_size)
    torch.manual_seed(a.seed)
    vae = KLAutoencoder(dataclasses.replace(cfg.vae, scaling_factor=1.0))
    tc = TrainConfig(run_dir=a.out, steps=a.steps, batch_size=a.batch, lr=a.lr, seed=a.seed, ckpt_every=a.ckpt_every, stop_after=a.stop_after, ema_decay=0.99)
    trainer = Trainer(VAETrainable(vae), FrameSource(frames, seed=a.seed), tc)
    out = trainer.fit()
    if out is None:
        return 0
    final = load_vae(out)
    sf = calibrate_scaling(final, frames, seed=a.seed)
    info = json.loads((out / "train_info.json").read_text()) if (out / "train_info.json").is_file() else {}
    save_vae(final, out, extra={**info, "scaling_factor": sf, "frames": int(len(frames))})
    print(f"navwm-train-vae: exported {out} (scaling factor {sf:.4f})")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
