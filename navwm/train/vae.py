"""Training and checkpoints of the KL autoencoder that replaces the SD VAE (DESIGN.md section 3).

A VAE checkpoint is a folder: `config.json` (type "navwm-vae", version, the `VAEConfig`) and
`model.safetensors`. `load_vae` rebuilds and loads strictly. Training reuses the NavWM trainer
(`navwm.train.trainer.Trainer`): `VAETrainable` adapts the autoencoder to its protocol, and
`FrameSource` serves random frames of the train split from memory. After training, the latent
scaling factor is set to 1 / std of the training latents and written into the exported config.

`AdversarialConfig` (off by default) adds LDM's adversarial term: a `PatchDiscriminator` trained
with the hinge loss from step `start` on, and the generator loss -D(x_hat) weighted against the
reconstruction (adaptively, as LDM's autoencoder: weight * |grad rec| / |grad adv| at the decoder's
last layer). The discriminator lives in `VAETrainable`, not in the autoencoder: the exported VAE
has the same keys as one trained without it, and its adversarial config goes to train_info.json.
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
from navwm.model.vae import KLAutoencoder, PatchDiscriminator, VAEConfig, hinge_d_loss, hinge_g_loss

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


def check_calibrated(path: str | os.PathLike) -> None:
    """Refuse a VAE folder that navwm-train-vae exported before calibrating its latent scaling.

    The trainer writes `final/` when training ends; `main` then measures the scaling factor and writes
    `final/` again with it (train_info.json gains "scaling_factor"). A reader in between (or after a
    kill in between) would encode latents at scale 1.0 under a model that expects another."""
    info = Path(path) / "train_info.json"
    if info.is_file() and "scaling_factor" not in json.loads(info.read_text()):
        raise ValueError(f"{path}: this VAE was exported before its latent scaling was calibrated (navwm-train-vae is still "
                         f"calibrating, or was stopped in between): wait for it, or rerun the same navwm-train-vae command")  # fmt: skip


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


@dataclasses.dataclass(frozen=True)
class AdversarialConfig:
    """The optional adversarial term of VAE training (LDM's autoencoder recipe, without LPIPS).

    weight    0 = off; else the generator term is weight * lambda * -mean D(x_hat), lambda =
              |d recon / d w_last| / (|d adv / d w_last| + 1e-4) (clamped to [0, 1e4]) with
              `adaptive`, 1 without; w_last = the decoder's output conv weight
    start     the optimisation step (0-based) from which the discriminator trains and the term is
              added: a warm-up on the reconstruction alone first, as LDM does
    channels, layers   `PatchDiscriminator` size
    """

    weight: float = 0.0
    start: int = 0
    adaptive: bool = True
    channels: int = 32
    layers: int = 2

    def __post_init__(self) -> None:
        if not (float(self.weight) >= 0.0 and self.start >= 0 and self.channels >= 1 and self.layers >= 1):
            raise ValueError(f"AdversarialConfig needs weight >= 0, start >= 0, channels >= 1, layers >= 1: {self}")

    @property
    def enabled(self) -> bool:
        return self.weight > 0.0


class VAETrainable(nn.Module):
    """Adapts `KLAutoencoder` to the trainer protocol: forward(batch, stage) -> (loss, logs).

    With an enabled `AdversarialConfig` it also owns the discriminator. The trainer makes one
    backward pass and one optimizer step over all parameters, so the two players are separated in
    the graph: the discriminator's hinge loss sees x_hat detached (no gradient to the VAE), and the
    generator term runs the discriminator with detached weights (no gradient to it). The clipping of
    the trainer's joint gradient norm couples them only through its scale, which Adam mostly
    normalises away. `step` counts training forwards (a buffer: resumes restore it) for `start`.
    """

    def __init__(self, vae: KLAutoencoder, adversarial: AdversarialConfig | None = None):
        super().__init__()
        self.vae = vae
        self.config = VAEConfigFile(vae.config)
        self.adversarial = adversarial if adversarial is not None else AdversarialConfig()
        adv = self.adversarial
        self.disc = PatchDiscriminator(adv.channels, adv.layers, vae.config.in_channels) if adv.enabled else None
        self.register_buffer("step", torch.zeros((), dtype=torch.long))

    def forward(self, batch: dict[str, torch.Tensor], stage: int = 1) -> tuple[torch.Tensor, dict[str, float]]:
        gen = torch.Generator().manual_seed(int(batch["seed"]))
        x = batch["images"]  # (B, 3, H, W)
        out, x_hat = self.vae.loss_and_reconstruction(x, generator=gen)
        total = out["total"]
        if self.disc is not None and self.training and int(self.step) >= self.adversarial.start:
            frozen = {k: v.detach() for k, v in self.disc.named_parameters()}
            g_loss = hinge_g_loss(torch.func.functional_call(self.disc, frozen, (x_hat,)))
            lam = self._adaptive_weight(out["recon"], g_loss) if self.adversarial.adaptive else torch.ones(())
            d_loss = hinge_d_loss(self.disc(x), self.disc(x_hat.detach()))
            total = total + self.adversarial.weight * lam * g_loss + d_loss
            out = {**out, "adv_g": g_loss, "adv_d": d_loss, "adv_lambda": lam}
        if self.training:
            self.step += 1
        out["total"] = total
        return total, {k: float(v.detach()) for k, v in out.items()}

    def _adaptive_weight(self, recon: torch.Tensor, g_loss: torch.Tensor) -> torch.Tensor:
        """LDM's lambda: |d recon / d w| / (|d g_loss / d w| + 1e-4) at the decoder's last conv
        weight w, clamped to [0, 1e4], detached (a scalar that balances the two gradients)."""
        w = self.vae.dec_out.weight
        g_rec = torch.autograd.grad(recon, w, retain_graph=True)[0]
        g_adv = torch.autograd.grad(g_loss, w, retain_graph=True)[0]
        return (g_rec.norm() / (g_adv.norm() + 1e-4)).clamp(0.0, 1e4).detach()

    def save_pretrained(self, path: str | os.PathLike, extra: dict | None = None) -> Path:
        if self.adversarial.enabled:
            extra = {**(extra or {}), "adversarial": dataclasses.asdict(self.adversarial)}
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
    g = p.add_argument_group("sharper decoding (defaults: the shipped recipe)")
    g.add_argument("--edge-weight", type=float, default=None, help="L1 on image gradients (default: the preset's VAEConfig.edge_weight)")
    g.add_argument("--lap-weight", type=float, default=None, help="L1 on the Laplacian-pyramid bands of the error (default: the preset's, 0)")
    g.add_argument("--decoder-channels", type=int, default=None, help="decoder base width (default: the encoder's)")
    g.add_argument("--decoder-res-blocks", type=int, default=None, help="res blocks per decoder level (default: the encoder's)")
    g.add_argument("--adv-weight", type=float, default=0.0, help="adversarial (PatchGAN, hinge) term weight; 0 = off")
    g.add_argument("--adv-start", type=int, default=0, help="step from which the discriminator trains and the term is added")
    g.add_argument("--adv-fixed", action="store_true", help="use --adv-weight as is, without LDM's adaptive balancing")
    g.add_argument("--disc-channels", type=int, default=32)
    g.add_argument("--disc-layers", type=int, default=2)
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
    over = {k: v for k, v in (("edge_weight", a.edge_weight), ("lap_weight", a.lap_weight), ("decoder_channels", a.decoder_channels),
                               ("decoder_res_blocks", a.decoder_res_blocks)) if v is not None}  # fmt: skip
    try:
        vcfg = dataclasses.replace(cfg.vae, scaling_factor=1.0, **over)
        adv = AdversarialConfig(weight=a.adv_weight, start=a.adv_start, adaptive=not a.adv_fixed, channels=a.disc_channels, layers=a.disc_layers)
    except ValueError as e:
        p.error(str(e))
    vae = KLAutoencoder(vcfg)
    tc = TrainConfig(run_dir=a.out, steps=a.steps, batch_size=a.batch, lr=a.lr, seed=a.seed, ckpt_every=a.ckpt_every, stop_after=a.stop_after, ema_decay=0.99)
    trainer = Trainer(VAETrainable(vae, adv), FrameSource(frames, seed=a.seed), tc)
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
