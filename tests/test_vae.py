"""Tests for navwm.model.vae: the small KL autoencoder and the diffusers adapter."""

from __future__ import annotations

import sys
import types
from types import SimpleNamespace

import pytest
import torch
from torch import nn

from navwm.model.vae import (
    DiagonalGaussian,
    DiffusersVAE,
    KLAutoencoder,
    PatchDiscriminator,
    VAEConfig,
    gradient_l1,
    hinge_d_loss,
    hinge_g_loss,
    laplacian_l1,
    laplacian_pyramid,
)

TINY = VAEConfig(base_channels=8, channel_mults=(1, 2), num_res_blocks=1)


def _images(b=2, hw=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, hw, hw, generator=g)


def _model(cfg=TINY, seed=0):
    torch.manual_seed(seed)
    return KLAutoencoder(cfg)


def test_shapes_and_decode_range():
    vae = _model()
    x = _images()
    post = vae.encode(x)
    assert post.mean.shape == post.logvar.shape == (2, 4, 4, 4)
    assert post.sample(torch.Generator().manual_seed(0)).shape == (2, 4, 4, 4)
    with torch.no_grad():
        y = vae.decode(torch.randn(2, 4, 4, 4) * 10.0)  # far-out latents still decode into range
    assert y.shape == (2, 3, 16, 16)
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    assert vae(x).shape == x.shape
    default = KLAutoencoder()
    assert default.encode(torch.rand(1, 3, 64, 64)).mean.shape == (1, 4, 16, 16)
    n = sum(p.numel() for p in default.parameters())
    assert 2e5 < n < 2e6


def test_kl_zero_for_standard_normal_and_positive_otherwise():
    z = torch.zeros(2, 4, 3, 3)
    torch.testing.assert_close(DiagonalGaussian(z, z).kl(), torch.zeros(2), atol=0.0, rtol=0.0)
    kl = DiagonalGaussian(z + 0.3, z - 0.5).kl()
    assert kl.shape == (2,) and bool((kl > 0).all())
    # Closed form per element: 0.5 * (mu^2 + var - 1 - logvar).
    expect = 0.5 * (0.09 + torch.exp(torch.tensor(-0.5)) - 1.0 + 0.5) * 36
    torch.testing.assert_close(kl, expect.expand(2), atol=1e-5, rtol=1e-5)


def test_sampling_is_deterministic_with_a_generator():
    post = DiagonalGaussian(torch.zeros(1, 4, 2, 2), torch.zeros(1, 4, 2, 2))
    a = post.sample(torch.Generator().manual_seed(5))
    b = post.sample(torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b, atol=0.0, rtol=0.0)
    torch.testing.assert_close(post.mode(), torch.zeros(1, 4, 2, 2), atol=0.0, rtol=0.0)


def test_a_few_optimisation_steps_reduce_the_loss():
    vae = _model()
    # Smooth frames (a colour ramp per image), the kind a tiny autoencoder learns within steps.
    ramp = torch.linspace(0.1, 0.9, 16)
    x = torch.stack([ramp[None, :, None].expand(3, 16, 16), ramp[None, None, :].expand(3, 16, 16)])  # (2, 3, 16, 16)
    opt = torch.optim.Adam(vae.parameters(), lr=5e-3)
    losses = []
    for step in range(10):
        out = vae.loss(x, generator=torch.Generator().manual_seed(step))
        assert set(out) == {"recon", "kl", "total"} and all(v.ndim == 0 for v in out.values())
        opt.zero_grad()
        out["total"].backward()
        opt.step()
        losses.append(out["total"].detach().item())
    assert losses[-1] < 0.7 * losses[0], losses


def test_scaled_encode_decode_round_trip_of_the_scaling_factor():
    vae = _model().eval()
    x = _images(b=3)
    sf = vae.estimate_scaling_factor(x)
    with torch.no_grad():
        mode = vae.encode(x).mode()
    torch.testing.assert_close(sf, 1.0 / float(mode.std()), atol=1e-6, rtol=1e-6)
    vae.set_scaling_factor(sf)
    assert vae.config.scaling_factor == sf
    with torch.no_grad():
        z = vae.encode_scaled(x)
    torch.testing.assert_close(z, mode * sf, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(float(z.std()), 1.0, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(vae.decode_scaled(z), vae.decode(mode), atol=1e-5, rtol=1e-5)


def test_bad_inputs_and_config_raise():
    vae = _model()
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        vae.encode(_images() * 255.0)
    with pytest.raises(ValueError, match="divisible"):
        vae.encode(torch.rand(1, 3, 10, 16))
    with pytest.raises(ValueError, match="latents"):
        vae.decode(torch.zeros(1, 3, 4, 4))
    with pytest.raises(ValueError, match="channel_mults"):
        VAEConfig(channel_mults=())
    with pytest.raises(ValueError, match="scaling_factor"):
        VAEConfig(scaling_factor=0.0)
    assert VAEConfig(channel_mults=[1, 2]).channel_mults == (1, 2)
    assert VAEConfig().downsample_factor == 4
    for bad in ({"lap_weight": -1.0}, {"lap_levels": 0}, {"decoder_channels": 0}, {"decoder_res_blocks": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            VAEConfig(**bad)


def test_gradient_and_laplacian_losses_are_zero_for_identical_images_and_positive_otherwise():
    x = _images(b=2, hw=16)
    for fn in (gradient_l1, lambda p, t: laplacian_l1(p, t, 3)):
        assert float(fn(x, x)) == 0.0
        # A constant offset changes no gradient and no band-pass level (the low-pass residual is left out).
        torch.testing.assert_close(fn(x + 0.1, x), torch.zeros(()), atol=1e-6, rtol=0.0)
        assert float(fn(x, _images(b=2, hw=16, seed=1))) > 0.0
        # A blur loses fine detail: it is penalised.
        blur = torch.nn.functional.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)
        assert float(fn(blur, x)) > 0.01
    # Closed form of the gradient L1 for a horizontal ramp against a flat image: |dx| = 1/15 on
    # every horizontal difference, 0 vertically.
    ramp = torch.linspace(0.0, 1.0, 16)[None, None, None, :].expand(1, 3, 16, 16)
    torch.testing.assert_close(gradient_l1(ramp, torch.zeros_like(ramp)), torch.tensor(0.5 / 15), atol=1e-6, rtol=0.0)
    # The pyramid's bands and low-pass residual rebuild the image.
    bands = laplacian_pyramid(x, 2)
    assert [tuple(b.shape) for b in bands] == [(2, 3, 16, 16), (2, 3, 8, 8)]
    low = torch.nn.functional.avg_pool2d(x, 4)
    up = lambda z: torch.nn.functional.interpolate(z, scale_factor=2.0, mode="bilinear", align_corners=False)  # noqa: E731
    torch.testing.assert_close(bands[0] + up(bands[1] + up(low)), x, atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="divisible"):
        laplacian_pyramid(torch.rand(1, 3, 12, 12), 3)


def test_hinge_losses_signs():
    big = torch.full((2, 1, 3, 3), 2.0)
    # A discriminator that scores real >= 1 and fake <= -1 has nothing left to learn.
    assert float(hinge_d_loss(big, -big)) == 0.0
    # Fooled (real scored fake, fake scored real): 0.5 * (3 + 3).
    assert float(hinge_d_loss(-big, big)) == 3.0
    # Undecided (all zeros): 0.5 * (1 + 1).
    assert float(hinge_d_loss(torch.zeros(2, 1, 3, 3), torch.zeros(2, 1, 3, 3))) == 1.0
    # The generator gains (its loss falls) as its fakes are scored more real.
    assert float(hinge_g_loss(big)) == -2.0 and float(hinge_g_loss(-big)) == 2.0
    d = PatchDiscriminator(channels=8, layers=2)
    assert d(torch.rand(2, 3, 64, 64)).shape == (2, 1, 14, 14)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in d.modules())


def test_decoder_capacity_keeps_the_latent_shape_and_the_default_keys():
    wide = KLAutoencoder(VAEConfig(decoder_channels=48, decoder_res_blocks=2))
    x = torch.rand(1, 3, 64, 64)
    z = wide.encode(x).mode()
    assert z.shape == (1, 4, 16, 16) and wide.decode(z).shape == (1, 3, 64, 64)
    base = KLAutoencoder(VAEConfig())
    assert sum(p.numel() for p in wide.parameters()) > sum(p.numel() for p in base.parameters())
    # Encoders are identical; the defaults keep the module names of checkpoints written before the option.
    enc = {k: v.shape for k, v in base.state_dict().items() if not k.startswith(("decoder", "dec_", "post_quant"))}
    assert enc == {k: v.shape for k, v in wide.state_dict().items() if k in enc}
    assert KLAutoencoder(VAEConfig(decoder_channels=32, decoder_res_blocks=1)).state_dict().keys() == base.state_dict().keys()


def test_diffusers_vae_without_diffusers_raises_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "diffusers", None)  # makes `import diffusers` fail
    with pytest.raises(ImportError, match="diffusers"):
        DiffusersVAE(tmp_path)


class _FakeAutoencoderKL(nn.Module):
    """Stands in for diffusers.AutoencoderKL: 'latents' are the [-1, 1] image pooled 8x."""

    loaded_from = None

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.ones(()))
        self.config = SimpleNamespace(scaling_factor=0.5, latent_channels=3, block_out_channels=(1, 2, 3, 4))

    @classmethod
    def from_pretrained(cls, path, **kwargs):
        assert kwargs.get("local_files_only") is True
        cls.loaded_from = path
        return cls()

    def encode(self, x):
        assert float(x.min()) >= -1.0 and float(x.max()) <= 1.0
        mean = nn.functional.avg_pool2d(x, 8) * self.w
        return SimpleNamespace(latent_dist=SimpleNamespace(mode=lambda: mean, sample=lambda generator=None: mean))

    def decode(self, z):
        return SimpleNamespace(sample=nn.functional.interpolate(z, scale_factor=8.0, mode="nearest"))


def test_diffusers_vae_adapter_scales_and_maps_ranges(monkeypatch, tmp_path):
    fake = types.ModuleType("diffusers")
    fake.AutoencoderKL = _FakeAutoencoderKL
    monkeypatch.setitem(sys.modules, "diffusers", fake)
    with pytest.raises(FileNotFoundError, match="missing"):
        DiffusersVAE(tmp_path / "nowhere")
    (tmp_path / "config.json").write_text("{}")
    vae = DiffusersVAE(tmp_path)
    assert _FakeAutoencoderKL.loaded_from == str(tmp_path)
    assert vae.scaling_factor == 0.5 and vae.downsample_factor == 8 and vae.latent_channels == 3
    assert not any(p.requires_grad for p in vae.parameters())
    x = torch.full((1, 3, 16, 16), 0.75)
    z = vae.encode_scaled(x)
    torch.testing.assert_close(z, torch.full((1, 3, 2, 2), 0.5 * 0.5), atol=1e-6, rtol=1e-6)  # (2x-1) * sf
    torch.testing.assert_close(vae.decode_scaled(z), x, atol=1e-6, rtol=1e-6)
