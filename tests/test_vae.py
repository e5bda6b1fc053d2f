"""Tests for navwm.model.vae: the small KL autoencoder and the diffusers adapter."""

from __future__ import annotations

import sys
import types
from types import SimpleNamespace

import pytest
import torch
from torch import nn

from navwm.model.vae import DiagonalGaussian, DiffusersVAE, KLAutoencoder, VAEConfig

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
