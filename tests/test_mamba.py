"""Bidirectional Mamba encoder and attentional pooling: shapes, bidirectionality, masks, grads.

Tolerance for "same output" checks: atol = rtol = 1e-5 in float32 (ref vs chunked scan inside a
mixer), exact (0) where the computation is literally the same on unchanged inputs.
"""

from __future__ import annotations

import pytest
import torch

from navwm.model.mamba import BiMambaEncoder, MambaConfig, MambaMixer
from navwm.model.pooling import AttentionalPooling

TINY = dict(d_model=16, d_state=4, expand=2, headdim=8, chunk_size=8)


def tiny_encoder(merge: str = "add", n_layers: int = 2, seed: int = 0) -> BiMambaEncoder:
    torch.manual_seed(seed)
    return BiMambaEncoder(MambaConfig(**TINY, bidirectional_merge=merge), n_layers=n_layers).eval()


@pytest.mark.parametrize("merge", ["add", "concat"])
def test_encoder_shapes(merge):
    enc = tiny_encoder(merge)
    x = torch.randn(3, 21, 16)
    assert enc(x).shape == (3, 21, 16)


@pytest.mark.parametrize("merge", ["add", "concat"])
def test_encoder_is_bidirectional(merge):
    enc = tiny_encoder(merge)
    x = torch.randn(2, 19, 16)
    with torch.no_grad():
        y = enc(x)
        x_last = x.clone()
        x_last[:, -1] += 1.0
        y_last = enc(x_last)
        x_first = x.clone()
        x_first[:, 0] += 1.0
        y_first = enc(x_first)
    # A causal-only model could never let the last token reach the first output.
    assert (y_last[:, 0] - y[:, 0]).abs().max() > 1e-4
    assert (y_first[:, -1] - y[:, -1]).abs().max() > 1e-4


def test_single_mixer_is_causal():
    """Control for the test above: one direction alone does not see the future."""
    torch.manual_seed(0)
    mixer = MambaMixer(MambaConfig(**TINY)).eval()
    x = torch.randn(2, 19, 16)
    x2 = x.clone()
    x2[:, -1] += 1.0
    with torch.no_grad():
        y, y2 = mixer(x), mixer(x2)
    torch.testing.assert_close(y2[:, :-1], y[:, :-1], atol=0.0, rtol=0.0)
    assert (y2[:, -1] - y[:, -1]).abs().max() > 1e-4


def test_mixer_ref_and_chunked_agree():
    torch.manual_seed(0)
    cfg = MambaConfig(**dict(TINY, ngroups=2))
    mixer = MambaMixer(cfg)
    x = torch.randn(2, 21, 16)  # 21 is not a multiple of chunk_size 8
    torch.testing.assert_close(mixer(x, scan_impl="chunked"), mixer(x, scan_impl="ref"), atol=1e-5, rtol=1e-5)


def test_mixer_init_ranges():
    torch.manual_seed(0)
    mixer = MambaMixer(MambaConfig(d_model=64, headdim=8))  # 16 heads
    dt = torch.nn.functional.softplus(mixer.dt_bias.detach())
    assert dt.min() >= 1e-3 * (1 - 1e-5) and dt.max() <= 1e-1 * (1 + 1e-5)
    a = torch.exp(mixer.A_log.detach())
    assert a.min() >= 1.0 and a.max() <= 16.0


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError, match="headdim"):
        MambaConfig(d_model=10, headdim=8)
    with pytest.raises(ValueError, match="bidirectional_merge"):
        MambaConfig(d_model=16, headdim=8, bidirectional_merge="mean")
    with pytest.raises(ValueError, match="scan_impl"):
        MambaConfig(d_model=16, headdim=8, scan_impl="fast")
    with pytest.raises(ValueError, match="ngroups"):
        MambaConfig(d_model=16, headdim=8, ngroups=3)
    cfg = MambaConfig(**TINY)
    assert MambaConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="n_layers"):
        BiMambaEncoder(cfg, n_layers=0)
    with pytest.raises(ValueError, match="d_model"):
        BiMambaEncoder(cfg, n_layers=1)(torch.randn(2, 5, 8))


def test_pooling_shapes():
    torch.manual_seed(0)
    pool = AttentionalPooling(d_model=16, num_queries=5, num_heads=4)
    assert pool(torch.randn(3, 11, 16)).shape == (3, 5, 16)


def test_pooling_key_padding_mask_excludes_tokens():
    torch.manual_seed(0)
    pool = AttentionalPooling(d_model=16, num_queries=3, num_heads=2).eval()
    tokens = torch.randn(2, 9, 16)
    mask = torch.zeros(2, 9, dtype=torch.bool)
    mask[0, 6:] = True
    mask[1, 2:4] = True
    with torch.no_grad():
        out = pool(tokens, key_padding_mask=mask)
        changed = tokens.clone()
        changed[mask] = torch.randn(int(mask.sum()), 16) * 10.0
        out_changed = pool(changed, key_padding_mask=mask)
        # Control: without the mask the same change does move the output.
        moved = pool(changed)
    torch.testing.assert_close(out_changed, out, atol=1e-6, rtol=1e-6)
    assert (moved - out).abs().max() > 1e-3
    with pytest.raises(ValueError, match="every token"):
        pool(tokens, key_padding_mask=torch.ones(2, 9, dtype=torch.bool))


@pytest.mark.parametrize("merge", ["add", "concat"])
def test_gradients_reach_every_parameter(merge):
    enc = tiny_encoder(merge).train()
    pool = AttentionalPooling(d_model=16, num_queries=3, num_heads=2)
    x = torch.randn(2, 13, 16)
    loss = pool(enc(x)).pow(2).mean()
    loss.backward()
    for module in (enc, pool):
        for name, param in module.named_parameters():
            assert param.grad is not None, f"no grad for {name}"
            assert torch.isfinite(param.grad).all(), f"non-finite grad for {name}"
            assert param.grad.abs().max() > 0, f"zero grad for {name}"


def test_bfloat16_silu_on_a_contiguous_copy_is_bit_for_bit_the_same():
    """The mixer copies its bfloat16 conv output to a contiguous layout before SiLU (faster loops):
    values and gradients equal SiLU on the transposed layout exactly."""
    import torch.nn.functional as F

    torch.manual_seed(0)
    base = torch.randn(3, 40, 21).to(torch.bfloat16)  # (B, C, L), read as (B, L, C) like the mixer
    grad = torch.randn(3, 21, 40).to(torch.bfloat16)
    outs = []
    for contiguous in (False, True):
        x = base.clone().requires_grad_(True)
        h = x.transpose(1, 2)
        y = F.silu(h.contiguous() if contiguous else h)
        y.backward(grad)
        outs.append((y.detach().contiguous(), x.grad))
    for a, b in zip(*outs):
        assert torch.equal(a, b)
