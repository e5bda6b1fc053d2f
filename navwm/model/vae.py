"""KL autoencoder that gives the world model its latent space (paper section 3.4; DESIGN.md section 3).

The paper encodes frames with the pretrained Stable Diffusion VAE. Its weights cannot be
downloaded here, so `KLAutoencoder` is a small convolutional KL-regularised autoencoder of the same
kind (LDM "AutoencoderKL" without attention) trained on the benchmark frames: 64x64x3 images ->
16x16x4 latents with the default two downsampling levels. LDM's autoencoders are also trained
against a PatchGAN discriminator after a warm-up; `PatchDiscriminator` and the hinge losses below
are that option (used by navwm.train.vae; the discriminator never leaves training). `DiffusersVAE` keeps
the path open for users who hold a diffusers `AutoencoderKL` in a local folder; both expose the
same `encode_scaled` / `decode_scaled` API, which is all the world model uses.

Images are float in [0, 1] at every public API and mapped to [-1, 1] inside. Latents handed to the
CDiT are multiplied by `scaling_factor` (set after training as 1 / std of the latents, like SD's
0.18215) so that flow matching starts from roughly unit-variance data.

Shapes: B images, C=3 channels, H x W pixels, c latent channels, h x w latent cells
(h = H / downsample_factor).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

# Scaling factor diffusers uses for SD 1.x/2.x VAEs when the folder's config lacks one.
SD_VAE_SCALING_FACTOR = 0.18215


@dataclass(frozen=True)
class VAEConfig:
    """Size and loss weights of `KLAutoencoder`.

    Every entry of `channel_mults` is one resolution level that ends with a 2x downsampling, so
    the downsampling factor is 2 ** len(channel_mults). KL is weighted like LDM (sum over latent
    elements vs. per-pixel reconstruction), `edge_weight` adds an L1 term on image gradients and
    `lap_weight` an L1 term on the Laplacian-pyramid bands of the error (`lap_levels` band-pass
    levels), both to keep decoded frames sharp without a perceptual network.

    `decoder_channels` / `decoder_res_blocks` widen / deepen the decoder alone (None: the
    encoder's `base_channels` / `num_res_blocks`): more decoder capacity at the same latent shape,
    which is what the world model depends on.
    """

    in_channels: int = 3
    latent_channels: int = 4
    base_channels: int = 32
    channel_mults: tuple[int, ...] = (1, 2)
    num_res_blocks: int = 1
    kl_weight: float = 1e-6
    edge_weight: float = 0.5
    lap_weight: float = 0.0
    lap_levels: int = 3
    decoder_channels: int | None = None
    decoder_res_blocks: int | None = None
    scaling_factor: float = 1.0

    def __post_init__(self) -> None:
        # JSON round trips turn tuples into lists; keep the frozen dataclass hashable.
        object.__setattr__(self, "channel_mults", tuple(int(m) for m in self.channel_mults))
        for name in ("in_channels", "latent_channels", "base_channels"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"VAEConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.channel_mults or any(m < 1 for m in self.channel_mults):
            raise ValueError(f"VAEConfig.channel_mults must be a non-empty tuple of ints >= 1, got {self.channel_mults}")
        if self.num_res_blocks < 0:
            raise ValueError(f"VAEConfig.num_res_blocks must be >= 0, got {self.num_res_blocks}")
        if self.decoder_channels is not None and int(self.decoder_channels) < 1:
            raise ValueError(f"VAEConfig.decoder_channels must be None or >= 1, got {self.decoder_channels}")
        if self.decoder_res_blocks is not None and int(self.decoder_res_blocks) < 0:
            raise ValueError(f"VAEConfig.decoder_res_blocks must be None or >= 0, got {self.decoder_res_blocks}")
        if int(self.lap_levels) < 1:
            raise ValueError(f"VAEConfig.lap_levels must be >= 1, got {self.lap_levels}")
        for name in ("kl_weight", "edge_weight", "lap_weight"):
            if not float(getattr(self, name)) >= 0.0:
                raise ValueError(f"VAEConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not (math.isfinite(self.scaling_factor) and self.scaling_factor > 0.0):
            raise ValueError(f"VAEConfig.scaling_factor must be finite and > 0, got {self.scaling_factor}")

    @property
    def downsample_factor(self) -> int:
        return 2 ** len(self.channel_mults)

    @property
    def decoder_base(self) -> int:
        return self.base_channels if self.decoder_channels is None else int(self.decoder_channels)

    @property
    def decoder_blocks(self) -> int:
        return self.num_res_blocks if self.decoder_res_blocks is None else int(self.decoder_res_blocks)


def _groups(channels: int) -> int:
    """Largest GroupNorm group count <= 32 that divides `channels`."""
    for g in (32, 16, 8, 4, 2, 1):
        if channels % g == 0:
            return g
    return 1


def _channels_last(x: torch.Tensor) -> torch.Tensor:
    """The conv stacks run channels-last on CPU: oneDNN's native layout, measured 1.2-1.5x faster for
    the decoder in float32 and more under a bfloat16 autocast. Outputs go back to the usual layout."""
    return x.contiguous(memory_format=torch.channels_last) if x.device.type == "cpu" else x


def gradient_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Scalar L1 distance of image gradients: 0.5 * (mean |dx pred - dx target| + mean |dy pred -
    dy target|) with forward differences dx = I[..., x+1] - I[..., x]; images (B, C, H, W).
    0 iff pred - target is constant over each image plane."""
    gx = (pred[..., :, 1:] - pred[..., :, :-1]) - (target[..., :, 1:] - target[..., :, :-1])  # (B, C, H, W-1)
    gy = (pred[..., 1:, :] - pred[..., :-1, :]) - (target[..., 1:, :] - target[..., :-1, :])  # (B, C, H-1, W)
    return 0.5 * (gx.abs().mean() + gy.abs().mean())


def laplacian_pyramid(x: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """Band-pass levels of x (B, C, H, W): [x - up(down(x)), the same of down(x), ...] (`levels`
    of them, finest first; the low-pass residual is left out). down = 2x2 average pooling, up =
    bilinear 2x upsampling, so every band of a constant image is 0; H and W must be divisible by
    2 ** levels."""
    if x.shape[-2] % 2**levels or x.shape[-1] % 2**levels:
        raise ValueError(f"laplacian_pyramid: image size {tuple(x.shape[-2:])} is not divisible by 2 ** {levels}")
    bands = []
    for _ in range(levels):
        low = F.avg_pool2d(x, 2)  # (B, C, H/2, W/2)
        bands.append(x - F.interpolate(low, scale_factor=2.0, mode="bilinear", align_corners=False))  # (B, C, H, W)
        x = low
    return bands


def laplacian_l1(pred: torch.Tensor, target: torch.Tensor, levels: int = 3) -> torch.Tensor:
    """Scalar mean over the `levels` bands of `laplacian_pyramid(pred - target)` of the band's mean
    absolute value (the pyramid is linear, so this is the L1 distance of the two pyramids): every
    band, fine texture included, weighs as much as the others, whatever its energy. Images (B, C,
    H, W); 0 where pred - target is constant over each image plane (and for a few smooth ramps the
    coarsest level passes), positive for any loss of fine detail."""
    return torch.stack([b.abs().mean() for b in laplacian_pyramid(pred - target, levels)]).mean()


class PatchDiscriminator(nn.Module):
    """PatchGAN discriminator (pix2pix / LDM's NLayerDiscriminator with GroupNorm instead of
    BatchNorm, so it has no running statistics): images (B, 3, H, W) in [0, 1] -> real-vs-fake
    logits per overlapping patch (B, 1, H/4 - 2, W/4 - 2) for the default two stride-2 layers.
    Every patch of a 64 x 64 frame sees a 34 x 34 window."""

    def __init__(self, channels: int = 32, layers: int = 2, in_channels: int = 3):
        super().__init__()
        if channels < 1 or layers < 1:
            raise ValueError(f"PatchDiscriminator needs channels >= 1 and layers >= 1, got {channels}, {layers}")
        mods: list[nn.Module] = [nn.Conv2d(in_channels, channels, 4, stride=2, padding=1), nn.LeakyReLU(0.2)]
        c = channels
        for i in range(1, layers + 1):
            c_out = channels * min(2**i, 8)
            stride = 2 if i < layers else 1
            mods += [nn.Conv2d(c, c_out, 4, stride=stride, padding=1), nn.GroupNorm(_groups(c_out), c_out), nn.LeakyReLU(0.2)]
            c = c_out
        mods.append(nn.Conv2d(c, 1, 4, stride=1, padding=1))
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(_channels_last(x * 2.0 - 1.0)).contiguous()  # (B, 1, h', w')


def hinge_d_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    """Discriminator hinge loss 0.5 * (mean relu(1 - D(real)) + mean relu(1 + D(fake))): 0 once
    every real patch scores >= 1 and every fake patch <= -1, positive otherwise."""
    return 0.5 * (F.relu(1.0 - real_logits).mean() + F.relu(1.0 + fake_logits).mean())


def hinge_g_loss(fake_logits: torch.Tensor) -> torch.Tensor:
    """Generator's adversarial loss -mean D(fake): falls as the discriminator scores the
    reconstructions as more real."""
    return -fake_logits.mean()


class ResBlock(nn.Module):
    """GroupNorm-SiLU-conv twice with a skip (1x1 conv when the width changes)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.norm1 = nn.GroupNorm(_groups(c_in), c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = nn.GroupNorm(_groups(c_out), c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))  # (B, c_out, H, W)
        h = self.conv2(F.silu(self.norm2(h)))  # (B, c_out, H, W)
        return self.skip(x) + h  # (B, c_out, H, W)


class DiagonalGaussian:
    """Diagonal Gaussian posterior q(z | x) with mean and logvar of shape (B, c, h, w)."""

    def __init__(self, mean: torch.Tensor, logvar: torch.Tensor):
        if mean.shape != logvar.shape:
            raise ValueError(f"DiagonalGaussian: mean {tuple(mean.shape)} and logvar {tuple(logvar.shape)} differ")
        self.mean = mean
        # Clamp as LDM does: keeps exp() finite early in training.
        self.logvar = logvar.clamp(-30.0, 20.0)
        self.std = torch.exp(0.5 * self.logvar)
        self.var = torch.exp(self.logvar)

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        eps = torch.randn(self.mean.shape, generator=generator, device=self.mean.device, dtype=self.mean.dtype)
        return self.mean + self.std * eps  # (B, c, h, w)

    def mode(self) -> torch.Tensor:
        return self.mean  # (B, c, h, w)

    def kl(self) -> torch.Tensor:
        """KL(q || N(0, I)) summed over latent elements: (B,) nats, >= 0, 0 iff q = N(0, I)."""
        return 0.5 * (self.mean.pow(2) + self.var - 1.0 - self.logvar).flatten(1).sum(1)  # (B,)


class KLAutoencoder(nn.Module):
    """Convolutional KL autoencoder: images (B, 3, H, W) in [0, 1] <-> latents (B, c, H/f, W/f)."""

    def __init__(self, config: VAEConfig | None = None):
        super().__init__()
        self.config = config if config is not None else VAEConfig()
        cfg = self.config
        widths = [cfg.base_channels * m for m in cfg.channel_mults]  # one per level

        # Encoder: conv_in, per level [res blocks, stride-2 conv], mid block, head -> (mean, logvar).
        self.enc_in = nn.Conv2d(cfg.in_channels, cfg.base_channels, 3, padding=1)
        enc: list[nn.Module] = []
        c = cfg.base_channels
        for w in widths:
            for _ in range(cfg.num_res_blocks):
                enc.append(ResBlock(c, w))
                c = w
            enc.append(nn.Conv2d(c, c, 3, stride=2, padding=1))
        enc.append(ResBlock(c, c))
        self.encoder = nn.Sequential(*enc)
        self.enc_norm = nn.GroupNorm(_groups(c), c)
        self.enc_out = nn.Conv2d(c, 2 * cfg.latent_channels, 3, padding=1)
        self.quant = nn.Conv2d(2 * cfg.latent_channels, 2 * cfg.latent_channels, 1)

        # Decoder mirrors it: per level [nearest 2x upsample + conv to the level width, res
        # blocks]. Narrowing in the upsampling conv (not after it) halves the cost of the
        # full-resolution layers, which dominate decode time.
        # Its widths follow `decoder_base` (the same module names at every width, so checkpoints
        # written before the option load unchanged).
        dec_widths = [cfg.decoder_base * m for m in cfg.channel_mults]
        c = dec_widths[-1]
        self.post_quant = nn.Conv2d(cfg.latent_channels, cfg.latent_channels, 1)
        self.dec_in = nn.Conv2d(cfg.latent_channels, c, 3, padding=1)
        dec: list[nn.Module] = [ResBlock(c, c)]
        for w in reversed(dec_widths):
            dec.append(nn.Upsample(scale_factor=2.0, mode="nearest"))
            dec.append(nn.Conv2d(c, w, 3, padding=1))
            c = w
            for _ in range(cfg.decoder_blocks):
                dec.append(ResBlock(c, c))
        self.decoder = nn.Sequential(*dec)
        self.dec_norm = nn.GroupNorm(_groups(c), c)
        self.dec_out = nn.Conv2d(c, cfg.in_channels, 3, padding=1)

    # ---- shape checks -------------------------------------------------------------------
    def _check_images(self, x: torch.Tensor) -> None:
        cfg, f = self.config, self.config.downsample_factor
        if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != cfg.in_channels:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"vae: images must be (B, {cfg.in_channels}, H, W), got {shape}")
        if x.shape[2] % f or x.shape[3] % f:
            raise ValueError(f"vae: image size {tuple(x.shape[2:])} must be divisible by downsample factor {f}")
        if not x.is_floating_point():
            raise ValueError(f"vae: images must be float in [0, 1], got dtype {x.dtype}")
        # A uint8-range or [-1, 1] image is the usual mistake; allow a little numeric slack.
        lo, hi = float(x.min()), float(x.max())
        if lo < -1e-3 or hi > 1.0 + 1e-3:
            raise ValueError(f"vae: images must be in [0, 1], got values in [{lo:.3g}, {hi:.3g}]")

    def _check_latents(self, z: torch.Tensor) -> None:
        c = self.config.latent_channels
        if not isinstance(z, torch.Tensor) or z.ndim != 4 or z.shape[1] != c:
            shape = tuple(z.shape) if isinstance(z, torch.Tensor) else type(z).__name__
            raise ValueError(f"vae: latents must be (B, {c}, h, w), got {shape}")

    # ---- encode / decode ----------------------------------------------------------------
    def encode(self, x: torch.Tensor) -> DiagonalGaussian:
        """Images (B, 3, H, W) in [0, 1] -> posterior over latents (B, c, H/f, W/f)."""
        self._check_images(x)
        h = self.enc_in(_channels_last(x * 2.0 - 1.0))  # (B, base, H, W)
        h = self.encoder(h)  # (B, C_top, h, w)
        h = self.enc_out(F.silu(self.enc_norm(h)))  # (B, 2c, h, w)
        mean, logvar = self.quant(h).contiguous().chunk(2, dim=1)  # (B, c, h, w) each
        return DiagonalGaussian(mean, logvar)

    def _decode_unbounded(self, z: torch.Tensor) -> torch.Tensor:
        """Latents (B, c, h, w) -> images (B, 3, H, W) in roughly [0, 1], not clamped.

        Training uses this unclamped output so pixels pushed past the range still get gradients.
        """
        self._check_latents(z)
        h = self.dec_in(self.post_quant(_channels_last(z)))  # (B, C_top, h, w)
        h = self.decoder(h)  # (B, base, H, W)
        y = self.dec_out(F.silu(self.dec_norm(h)))  # (B, 3, H, W) in ~[-1, 1]
        return ((y + 1.0) * 0.5).contiguous()  # (B, 3, H, W)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Latents (B, c, h, w) -> images (B, 3, H, W) clamped to [0, 1]."""
        return self._decode_unbounded(z).clamp(0.0, 1.0)  # (B, 3, H, W)

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Sampled reconstruction (B, 3, H, W) in [0, 1]."""
        return self.decode(self.encode(x).sample(generator))

    # ---- training loss ------------------------------------------------------------------
    def loss(self, x: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Scalar losses for images x (B, 3, H, W) in [0, 1].

        recon = L1 + MSE + edge_weight * `gradient_l1` + lap_weight * `laplacian_l1`, all means
                per pixel element;
        kl    = KL(q || N(0, I)) summed over latent elements, averaged over the batch and divided
                by the pixel elements per image (so `kl_weight` keeps LDM's balance of a summed
                reconstruction and a summed KL);
        total = recon + kl_weight * kl.
        """
        return self.loss_and_reconstruction(x, generator)[0]

    def loss_and_reconstruction(
        self, x: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """`loss` and the unclamped sampled reconstruction x_hat (B, 3, H, W) it scored (the
        adversarial term of navwm.train.vae scores the same x_hat)."""
        post = self.encode(x)
        x_hat = self._decode_unbounded(post.sample(generator))  # (B, 3, H, W)
        recon = (x_hat - x).abs().mean() + (x_hat - x).pow(2).mean()
        if self.config.edge_weight > 0.0:
            recon = recon + self.config.edge_weight * gradient_l1(x_hat, x)
        if self.config.lap_weight > 0.0:
            recon = recon + self.config.lap_weight * laplacian_l1(x_hat, x, self.config.lap_levels)
        kl = post.kl().mean() / float(x[0].numel())
        return {"recon": recon, "kl": kl, "total": recon + self.config.kl_weight * kl}, x_hat

    # ---- scaled latents for the world model ---------------------------------------------
    def encode_scaled(
        self, x: torch.Tensor, sample: bool = False, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Images (B, 3, H, W) in [0, 1] -> scaled latents (B, c, h, w): posterior mode (or a
        sample) times `scaling_factor`."""
        post = self.encode(x)
        z = post.sample(generator) if sample else post.mode()  # (B, c, h, w)
        return z * self.config.scaling_factor

    def decode_scaled(self, z: torch.Tensor) -> torch.Tensor:
        """Scaled latents (B, c, h, w) -> images (B, 3, H, W) in [0, 1]."""
        return self.decode(z / self.config.scaling_factor)

    @torch.no_grad()
    def estimate_scaling_factor(self, x: torch.Tensor) -> float:
        """1 / std of the unscaled posterior-mode latents of images x (B, 3, H, W); the value to
        put in the config after training (see `set_scaling_factor`)."""
        std = float(self.encode(x).mode().std())
        if not (math.isfinite(std) and std > 0.0):
            raise ValueError(f"vae: latent std is {std}; cannot derive a scaling factor")
        return 1.0 / std

    def set_scaling_factor(self, value: float) -> None:
        """Replace the config's scaling factor (the config travels with the weights)."""
        self.config = dataclasses.replace(self.config, scaling_factor=float(value))


class DiffusersVAE(nn.Module):
    """Adapter giving a diffusers `AutoencoderKL` (e.g. the SD VAE) the `KLAutoencoder` latent API.

    Loads `AutoencoderKL.from_pretrained(folder)` from a LOCAL folder only (never the network).
    The SD VAE takes images in [-1, 1], returns `latent_dist` from `encode` and an object with
    `.sample` from `decode`; latents are scaled by the folder config's `scaling_factor` (0.18215
    for SD 1.x/2.x when absent). The wrapped weights are frozen and in eval mode.
    """

    def __init__(self, folder: str | Path, subfolder: str | None = None, torch_dtype: torch.dtype | None = None):
        super().__init__()
        try:
            import diffusers  # noqa: F401  (optional dependency, imported only when asked for)
            from diffusers import AutoencoderKL
        except ImportError as exc:
            raise ImportError(
                "DiffusersVAE needs the optional package 'diffusers' (pip install diffusers); "
                "it is not installed. Use navwm.model.vae.KLAutoencoder instead."
            ) from exc
        path = Path(folder)
        cfg_path = path / subfolder / "config.json" if subfolder else path / "config.json"
        if not cfg_path.is_file():
            raise FileNotFoundError(f"DiffusersVAE: no diffusers AutoencoderKL folder at {path} (missing {cfg_path})")
        kwargs = {"local_files_only": True}
        if subfolder:
            kwargs["subfolder"] = subfolder
        if torch_dtype is not None:
            kwargs["torch_dtype"] = torch_dtype
        vae = AutoencoderKL.from_pretrained(str(path), **kwargs)
        vae.eval()
        vae.requires_grad_(False)
        self.vae = vae
        vcfg = getattr(vae, "config", None)
        sf = getattr(vcfg, "scaling_factor", None) if vcfg is not None else None
        self.scaling_factor = float(sf) if sf is not None else SD_VAE_SCALING_FACTOR
        self.latent_channels = int(getattr(vcfg, "latent_channels", 4)) if vcfg is not None else 4
        n_blocks = len(getattr(vcfg, "block_out_channels", (0, 0, 0, 0))) if vcfg is not None else 4
        # diffusers downsamples once per encoder block except the last.
        self.downsample_factor = 2 ** max(n_blocks - 1, 0)

    def _param_dtype(self) -> torch.dtype:
        p = next(iter(self.vae.parameters()), None)
        return p.dtype if p is not None else torch.float32

    def encode_scaled(
        self, x: torch.Tensor, sample: bool = False, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Images (B, 3, H, W) in [0, 1] -> scaled latents (B, 4, H/8, W/8) for the SD VAE."""
        if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"DiffusersVAE: images must be (B, 3, H, W), got {getattr(x, 'shape', type(x))}")
        dist = self.vae.encode((x * 2.0 - 1.0).to(self._param_dtype())).latent_dist
        z = dist.sample(generator=generator) if sample else dist.mode()  # (B, 4, h, w)
        return z.to(x.dtype) * self.scaling_factor

    def decode_scaled(self, z: torch.Tensor) -> torch.Tensor:
        """Scaled latents (B, 4, h, w) -> images (B, 3, H, W) in [0, 1]."""
        y = self.vae.decode((z / self.scaling_factor).to(self._param_dtype())).sample  # (B, 3, H, W) in [-1, 1]
        return ((y.to(z.dtype) + 1.0) * 0.5).clamp(0.0, 1.0)
