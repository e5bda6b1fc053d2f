"""The chunked SSD scan equals the sequential reference (values and gradients); its in-place decay
weights equal their autograd form bit for bit; dispatcher rules.

Tolerances: float64 comparisons use atol = rtol = 1e-10 (the two paths differ only by summation
order); the float32 comparison uses atol = rtol = 1e-4.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from navwm.model.ssm import (
    ScanBackendUnavailable,
    _DecayWeights,
    _segsum,
    resolve_scan_impl,
    selective_scan,
    ssd_scan_chunked,
    ssd_scan_ref,
)

F64 = dict(atol=1e-10, rtol=1e-10)
F32 = dict(atol=1e-4, rtol=1e-4)


def make_inputs(b, length, h, p, g, n, dtype=torch.float64, seed=0, with_state=False):
    """Random scan inputs with dt > 0 and A < 0, all requiring grad."""
    gen = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=gen, dtype=dtype)

    inputs = {
        "x": rnd(b, length, h, p),
        "dt": F.softplus(rnd(b, length, h) - 1.0),
        "A": -torch.exp(rnd(h) * 0.5),
        "B": rnd(b, length, g, n),
        "C": rnd(b, length, g, n),
        "D": rnd(h),
    }
    if with_state:
        inputs["initial_state"] = rnd(b, h, p, n)
    return {k: v.requires_grad_(True) for k, v in inputs.items()}


def run_and_grad(fn, inputs, with_state, **kwargs):
    """Outputs (y[, final]) and the gradients of a fixed random loss w.r.t. every input."""
    out = fn(**inputs, return_final_state=with_state, **kwargs)
    outs = out if with_state else (out,)
    gen = torch.Generator().manual_seed(123)
    loss = sum((o * torch.randn(o.shape, generator=gen, dtype=o.dtype)).sum() for o in outs)
    names = list(inputs)
    grads = torch.autograd.grad(loss, [inputs[k] for k in names])
    return outs, dict(zip(names, grads))


CASES = [
    # (b, L, h, p, g, n, chunk_size, with_state)
    pytest.param(2, 32, 4, 3, 1, 5, 8, False, id="L-multiple-of-chunk"),
    pytest.param(2, 37, 4, 3, 2, 5, 8, False, id="L-not-multiple-grouped"),
    pytest.param(1, 29, 6, 2, 3, 4, 16, True, id="initial-and-final-state-grouped"),
    pytest.param(2, 13, 2, 3, 2, 3, 1, True, id="chunk-size-1"),
    pytest.param(2, 20, 2, 3, 1, 4, 64, True, id="chunk-size-greater-than-L"),
    pytest.param(1, 24, 2, 2, 1, 3, 24, False, id="chunk-size-equal-L"),
]


@pytest.mark.parametrize("b,length,h,p,g,n,chunk,with_state", CASES)
def test_chunked_matches_reference_float64(b, length, h, p, g, n, chunk, with_state):
    inputs = make_inputs(b, length, h, p, g, n, with_state=with_state)
    ref_outs, ref_grads = run_and_grad(ssd_scan_ref, inputs, with_state)
    chk_outs, chk_grads = run_and_grad(ssd_scan_chunked, inputs, with_state, chunk_size=chunk)
    assert len(ref_outs) == len(chk_outs) == (2 if with_state else 1)
    for r, c in zip(ref_outs, chk_outs):
        torch.testing.assert_close(c, r, **F64)
    assert set(ref_grads) == set(chk_grads)
    for name in ref_grads:
        torch.testing.assert_close(chk_grads[name], ref_grads[name], **F64, msg=lambda m: f"grad {name}: {m}")


def test_chunked_matches_reference_float32():
    inputs = make_inputs(2, 100, 4, 8, 2, 16, dtype=torch.float32, seed=1, with_state=True)
    ref_outs, ref_grads = run_and_grad(ssd_scan_ref, inputs, True)
    chk_outs, chk_grads = run_and_grad(ssd_scan_chunked, inputs, True, chunk_size=16)
    for r, c in zip(ref_outs, chk_outs):
        torch.testing.assert_close(c, r, **F32)
    for name in ref_grads:
        torch.testing.assert_close(chk_grads[name], ref_grads[name], **F32, msg=lambda m: f"grad {name}: {m}")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_decay_weights_equal_their_autograd_form_bit_for_bit(dtype):
    """_DecayWeights (in place, backward written out) = cb * exp(segsum(a_cs)) under autograd:
    the same operations in the same order, so values and both gradients are identical."""
    gen = torch.Generator().manual_seed(0)
    bt, g, r, k, q = 3, 2, 4, 2, 16
    cb = torch.randn(bt, g, 1, k, q, q, generator=gen, dtype=dtype)
    a_cs = (-torch.rand(bt, g, r, k, q, generator=gen, dtype=dtype) * 0.5).cumsum(-1)
    grad_w = torch.randn(bt, g, r, k, q, q, generator=gen, dtype=dtype)
    results = []
    for fast in (False, True):
        cb_, a_ = cb.clone().requires_grad_(True), a_cs.clone().requires_grad_(True)
        w = _DecayWeights.apply(cb_, a_[..., :, None], a_[..., None, :]) if fast else cb_ * torch.exp(_segsum(a_))
        w.backward(grad_w)
        results.append((w.detach(), cb_.grad, a_.grad))
    for slow, fast in zip(*results):
        assert torch.equal(slow, fast)
    assert torch.equal(results[1][0].triu(1), torch.zeros_like(results[1][0]))  # causal: exact zeros above the diagonal


def test_reference_matches_closed_form_single_step_chain():
    """Oracle sanity: with one head, P = N = 1 and B = C = 1, y_t = sum_s exp(A sum dt) dt_s x_s."""
    length = 6
    x = torch.arange(1.0, length + 1, dtype=torch.float64).reshape(1, length, 1, 1)
    dt = torch.full((1, length, 1), 0.5, dtype=torch.float64)
    A = torch.tensor([-0.3], dtype=torch.float64)
    ones = torch.ones(1, length, 1, 1, dtype=torch.float64)
    y = ssd_scan_ref(x, dt, A, ones, ones)
    expected = torch.zeros(length, dtype=torch.float64)
    for t in range(length):
        for s in range(t + 1):
            expected[t] += math.exp(-0.3 * 0.5 * (t - s)) * 0.5 * (s + 1)
    torch.testing.assert_close(y.reshape(length), expected, **F64)


def test_scan_is_causal():
    inputs = {k: v.detach() for k, v in make_inputs(1, 20, 2, 2, 1, 3).items()}
    y = ssd_scan_chunked(**inputs, chunk_size=8)
    inputs["x"] = inputs["x"].clone()
    inputs["x"][:, 15] += 1.0
    y2 = ssd_scan_chunked(**inputs, chunk_size=8)
    torch.testing.assert_close(y2[:, :15], y[:, :15], atol=0.0, rtol=0.0)
    assert (y2[:, 15:] - y[:, 15:]).abs().max() > 1e-3


def test_dispatcher_picks_chunked_on_cpu():
    inputs = {k: v.detach() for k, v in make_inputs(1, 10, 2, 2, 1, 3).items()}
    assert resolve_scan_impl("auto", inputs["x"]) == "chunked"
    auto = selective_scan(**inputs, chunk_size=4, impl="auto")
    chunked = ssd_scan_chunked(**inputs, chunk_size=4)
    torch.testing.assert_close(auto, chunked, atol=0.0, rtol=0.0)
    ref = selective_scan(**inputs, impl="ref")
    torch.testing.assert_close(ref, chunked, **F64)


def test_cuda_impl_without_gpu_raises_clear_error():
    inputs = {k: v.detach() for k, v in make_inputs(1, 10, 2, 2, 1, 3).items()}
    with pytest.raises(ScanBackendUnavailable, match="cuda"):
        selective_scan(**inputs, impl="cuda")


def test_bad_inputs_raise():
    inputs = {k: v.detach() for k, v in make_inputs(1, 10, 4, 2, 1, 3).items()}
    with pytest.raises(ValueError, match="unknown scan impl"):
        selective_scan(**inputs, impl="fast")
    with pytest.raises(ValueError, match="chunk_size"):
        ssd_scan_chunked(**inputs, chunk_size=0)
    bad = dict(inputs, B=inputs["B"].expand(1, 10, 3, 3), C=inputs["C"].expand(1, 10, 3, 3))
    with pytest.raises(ValueError, match="divisible"):
        ssd_scan_ref(**bad)
    with pytest.raises(ValueError, match="dt must be"):
        ssd_scan_chunked(**dict(inputs, dt=inputs["dt"][:, :5]))
