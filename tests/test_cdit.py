"""Tests for navwm.model.cdit: the CDiT velocity network (AdaLN-Zero, cross-attention, rays)."""

from __future__ import annotations

import pytest
import torch

from navwm.model.cdit import CDiT, CDiTConfig, patchify, sincos_pos_embed_2d, unpatchify
from navwm.model.rays import plucker_ray_field


def _cfg(patch_size=2, **kw):
    base = dict(latent_channels=4, latent_size=8, patch_size=patch_size, d_model=32, depth=2, num_heads=4,
                mlp_ratio=2.0, context_dim=24, ray_grid=4, time_freq_dim=32, action_hidden=8)
    base.update(kw)
    return CDiTConfig(**base)


def _inputs(cfg: CDiTConfig, b=2, s=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(b, cfg.latent_channels, cfg.latent_size, cfg.latent_size, generator=g)  # (B, C, h, w)
    tau = torch.rand(b, generator=g)  # (B,)
    pose = torch.randn(b, 3, generator=g) * 0.5  # (B, 3)
    rays = plucker_ray_field(pose, (4.0, 4.0, 4.0, 4.0, 8.0, 8.0), (cfg.ray_grid, cfg.ray_grid))  # (B, 6, g, g)
    ctx = torch.randn(b, s, cfg.context_dim, generator=g)  # (B, S, Dc)
    return z, tau, rays, ctx


def _perturb(model: torch.nn.Module, seed=1, std=0.1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * std)


def test_output_is_exactly_zero_at_init():
    torch.manual_seed(0)
    model = CDiT(_cfg())
    out = model(*_inputs(model.config))
    assert out.shape == (2, 4, 8, 8)
    torch.testing.assert_close(out, torch.zeros_like(out), atol=0.0, rtol=0.0)


@pytest.mark.parametrize("patch_size", [1, 2])
def test_shapes_for_patch_sizes(patch_size):
    torch.manual_seed(0)
    cfg = _cfg(patch_size=patch_size)
    model = CDiT(cfg)
    _perturb(model)
    z, tau, rays, ctx = _inputs(cfg, b=3, s=7)
    out = model(z, tau, rays, ctx)
    assert out.shape == z.shape
    assert model.pos_embed.shape == (1, cfg.num_tokens, cfg.d_model)
    assert cfg.num_tokens == (8 // patch_size) ** 2
    # A scalar tau is broadcast over the batch.
    torch.testing.assert_close(model(z, 0.3, rays, ctx), model(z, torch.full((3,), 0.3), rays, ctx), atol=0.0, rtol=0.0)


def test_output_depends_on_tau_rays_and_context():
    torch.manual_seed(0)
    model = CDiT(_cfg())
    _perturb(model)
    z, tau, rays, ctx = _inputs(model.config)
    with torch.no_grad():
        base = model(z, tau, rays, ctx)
        for name, out in {
            "tau": model(z, tau * 0.5 + 0.25, rays, ctx),
            "rays": model(z, tau, torch.flip(rays, dims=[0]), ctx),
            "context": model(z, tau, rays, ctx + 1.0),
            "z": model(z * 0.5, tau, rays, ctx),
        }.items():
            assert float((out - base).abs().max()) > 1e-3, f"output does not depend on {name}"
        # Samples are independent: changing the context of sample 1 leaves sample 0 alone.
        ctx2 = ctx.clone()
        ctx2[1] += 1.0
        torch.testing.assert_close(model(z, tau, rays, ctx2)[0], base[0], atol=1e-5, rtol=1e-5)


def test_context_mask_hides_masked_tokens():
    torch.manual_seed(0)
    model = CDiT(_cfg())
    _perturb(model)
    z, tau, rays, ctx = _inputs(model.config, s=5)
    mask = torch.tensor([[True, True, True, False, False]] * 2)
    with torch.no_grad():
        a = model(z, tau, rays, ctx, context_mask=mask)
        ctx2 = ctx.clone()
        ctx2[:, 3:] = 100.0  # only masked tokens change
        b = model(z, tau, rays, ctx2, context_mask=mask)
        c = model(z, tau, rays, ctx[:, :3])
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a, c, atol=1e-5, rtol=1e-5)


def test_gradients_reach_all_parameters_once_perturbed():
    torch.manual_seed(0)
    model = CDiT(_cfg())
    _perturb(model)
    z, tau, rays, ctx = _inputs(model.config)
    model(z, tau, rays, ctx).pow(2).mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or float(p.grad.abs().max()) == 0.0]
    assert not missing, missing


def test_patchify_round_trip_and_pos_embed():
    z = torch.randn(2, 4, 8, 8)
    for p in (1, 2, 4):
        tok = patchify(z, p)
        assert tok.shape == (2, (8 // p) ** 2, p * p * 4)
        torch.testing.assert_close(unpatchify(tok, p, 4, 8, 8), z, atol=0.0, rtol=0.0)
    pe = sincos_pos_embed_2d(16, 3, 3)
    assert pe.shape == (9, 16)
    assert len({tuple(r.tolist()) for r in pe}) == 9  # every position is distinct


def test_bad_config_and_inputs_raise():
    with pytest.raises(ValueError, match="num_heads"):
        CDiTConfig(d_model=30, num_heads=4)
    with pytest.raises(ValueError, match="patch_size"):
        CDiTConfig(latent_size=15, patch_size=2)
    model = CDiT(_cfg())
    z, tau, rays, ctx = _inputs(model.config)
    with pytest.raises(ValueError, match="z_tau"):
        model(z[:, :3], tau, rays, ctx)
    with pytest.raises(ValueError, match="ray_field"):
        model(z, tau, rays[:, :3], ctx)
    with pytest.raises(ValueError, match="context"):
        model(z, tau, rays, ctx[..., :5])
    with pytest.raises(ValueError, match="tau"):
        model(z, tau[:1], rays, ctx)


def test_default_size_stays_in_the_cpu_budget():
    cfg = CDiTConfig()
    assert cfg.num_tokens == 64
    n = CDiT(cfg).num_parameters()
    assert 3e6 <= n["total"] <= 6e6, n


def test_flow_matching_training_reduces_the_loss():
    from navwm.model.flow import euler_sample, flow_matching_loss

    torch.manual_seed(0)
    model = CDiT(_cfg())
    z1, _, rays, ctx = _inputs(model.config)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(123)  # not the seed that drew z1, or z0 == z1
    losses = []
    for _ in range(80):
        loss = flow_matching_loss(lambda z, t: model(z, t, rays, ctx), z1, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.detach().item())
    # Loss starts near E||z1 - z0||^2 = 2 (zero output) and must fall clearly below it
    # (measured: first-10 mean 2.0, last-10 mean ~1.45).
    assert sum(losses[-10:]) / 10 < 0.85 * sum(losses[:10]) / 10, losses
    with torch.no_grad():
        out = euler_sample(lambda z, t: model(z, t, rays, ctx), torch.randn_like(z1), steps=3)
    assert out.shape == z1.shape and bool(torch.isfinite(out).all())


def test_bfloat16_training_attention_runs_in_float32():
    """Under a bfloat16 autocast with gradients, attention runs in float32 on the bfloat16
    projections (the CPU flash kernel's bfloat16 backward is slow): its output equals float32
    attention of the same projections, cast back, and stays within bfloat16 rounding of the
    bfloat16 kernel that inference keeps (|diff| <= 0.02 for unit-scale inputs)."""
    import torch.nn.functional as F

    from navwm.model.cdit import Attention

    torch.manual_seed(0)
    attn = Attention(32, 4, cross=True)
    x, kv = torch.randn(2, 6, 32), torch.randn(2, 5, 32)
    mask = torch.tensor([[True] * 5, [True, True, True, False, False]])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        train_out = attn(x, kv, mask)
        with torch.no_grad():
            infer_out = attn(x, kv, mask)
            q = attn.q(x).reshape(2, 6, 4, 8).transpose(1, 2)
            k, v = attn.kv(kv).reshape(2, 5, 2, 4, 8).permute(2, 0, 3, 1, 4)
            with torch.autocast("cpu", enabled=False):
                o = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask[:, None, None, :]).to(q.dtype)
            want = attn.proj(o.transpose(1, 2).reshape(2, 6, 32))
    assert train_out.dtype == infer_out.dtype == torch.bfloat16
    torch.testing.assert_close(train_out.detach(), want, rtol=0, atol=0)
    torch.testing.assert_close(train_out.detach().float(), infer_out.float(), rtol=0, atol=0.02)
    train_out.float().sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in attn.parameters())
