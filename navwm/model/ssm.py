"""Selective state-space scan of the NavWM backbone (paper section 3.2, "Bidirectional Mamba").

The backbone's sequence mixer is a Mamba-2 / SSD selective scan (Dao & Gu, 2024). For every
head the state S is a (P x N) matrix and, at each step t,

    S_t = exp(dt_t * A) * S_{t-1} + dt_t * x_t (outer) B_t          (state update)
    y_t = S_t C_t + D * x_t                                           (readout)

with a scalar negative A per head, per-step positive dt (already softplus-ed) per head and
input-dependent B_t, C_t shared by the heads of a group. Three implementations of exactly this
math, chosen by `selective_scan(..., impl=...)`:

- `ssd_scan_ref`      a Python loop over time. Slow; it is the oracle of the tests.
- `ssd_scan_chunked`  the default on CPU: the sequence is cut into chunks of Q steps. Inside a
                      chunk the scan is a masked (Q x Q) matrix product whose decay factors come
                      from segment sums of dt*A taken in log space; between chunks the states
                      are passed on by a recurrence of length L/Q. No loop over time.
- `ssd_scan_cuda`     `mamba_ssm.ops.triton.ssd_combined.mamba_chunk_scan_combined`, used when
                      `mamba_ssm` is importable and the tensors live on a CUDA device. The
                      package is imported lazily, so CPU machines never need it.

Dimension letters (used in every shape comment of this module):
    Bt batch, L sequence length, H heads, P head dim, G groups of B/C (H % G == 0),
    R = H // G heads per group, N state size, Q chunk length, K = number of chunks.
Head h uses group h // R, the convention of `mamba_ssm`.
"""

from __future__ import annotations

import functools
import importlib
from typing import Callable

import torch
import torch.nn.functional as F

SCAN_IMPLS: tuple[str, ...] = ("auto", "ref", "chunked", "cuda")

ScanOutput = torch.Tensor | tuple[torch.Tensor, torch.Tensor]


class ScanBackendUnavailable(RuntimeError):
    """The requested scan implementation cannot run here (e.g. "cuda" without mamba_ssm/GPU)."""


def _check_inputs(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None,
    initial_state: torch.Tensor | None,
) -> tuple[int, int, int, int, int, int]:
    """Validate the shapes shared by every implementation; returns (Bt, L, H, P, G, N)."""
    if x.dim() != 4:
        raise ValueError(f"ssm: x must be (batch, length, heads, headdim), got shape {tuple(x.shape)}")
    bt, length, h, p = x.shape
    if dt.shape != (bt, length, h):
        raise ValueError(f"ssm: dt must be {(bt, length, h)} to match x, got {tuple(dt.shape)}")
    if A.shape != (h,):
        raise ValueError(f"ssm: A must be ({h},) (one scalar per head), got {tuple(A.shape)}")
    if B.dim() != 4 or B.shape[:2] != (bt, length):
        raise ValueError(f"ssm: B must be (batch={bt}, length={length}, groups, d_state), got {tuple(B.shape)}")
    if C.shape != B.shape:
        raise ValueError(f"ssm: C must have the shape of B {tuple(B.shape)}, got {tuple(C.shape)}")
    g, n = B.shape[2], B.shape[3]
    if g < 1 or h % g != 0:
        raise ValueError(f"ssm: number of heads {h} must be divisible by the number of groups {g}")
    if D is not None and D.shape not in ((h,), (h, p)):
        raise ValueError(f"ssm: D must be ({h},) or ({h}, {p}), got {tuple(D.shape)}")
    if initial_state is not None and initial_state.shape != (bt, h, p, n):
        raise ValueError(
            f"ssm: initial_state must be (batch, heads, headdim, d_state) = {(bt, h, p, n)}, "
            f"got {tuple(initial_state.shape)}"
        )
    return bt, length, h, p, g, n


def _skip(x: torch.Tensor, D: torch.Tensor | None) -> torch.Tensor | None:
    """D * x for D of shape (H,) or (H, P); x (Bt, L, H, P)."""
    if D is None:
        return None
    return x * (D[:, None] if D.dim() == 1 else D)  # (Bt, L, H, P)


def ssd_scan_ref(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    initial_state: torch.Tensor | None = None,
    return_final_state: bool = False,
) -> ScanOutput:
    """Sequential reference scan (the test oracle): one Python step per time index.

    x (Bt, L, H, P), dt (Bt, L, H) > 0, A (H,) < 0, B and C (Bt, L, G, N), D (H,) or (H, P),
    initial_state (Bt, H, P, N). Returns y (Bt, L, H, P), and the final state (Bt, H, P, N)
    when `return_final_state`.
    """
    bt, length, h, p, g, n = _check_inputs(x, dt, A, B, C, D, initial_state)
    r = h // g
    Bh = B.repeat_interleave(r, dim=2)  # (Bt, L, H, N)
    Ch = C.repeat_interleave(r, dim=2)  # (Bt, L, H, N)
    state = initial_state if initial_state is not None else x.new_zeros(bt, h, p, n)  # (Bt, H, P, N)
    ys = []
    for t in range(length):
        decay = torch.exp(dt[:, t] * A)  # (Bt, H)
        inp = (dt[:, t, :, None] * x[:, t])[..., None] * Bh[:, t, :, None, :]  # (Bt, H, P, N)
        state = decay[..., None, None] * state + inp  # (Bt, H, P, N)
        ys.append(torch.einsum("bhpn,bhn->bhp", state, Ch[:, t]))  # (Bt, H, P)
    y = torch.stack(ys, dim=1)  # (Bt, L, H, P)
    skip = _skip(x, D)
    if skip is not None:
        y = y + skip
    return (y, state) if return_final_state else y


def _segsum(a_cs: torch.Tensor) -> torch.Tensor:
    """Segment sums of log-decays from their cumulative sum: (..., Q) -> (..., Q, Q). The
    autograd form of what `_DecayWeights` computes in place (its oracle in the tests).

    out[i, j] = a_cs[i] - a_cs[j] = sum_{j<k<=i} a_k for i >= j, and -inf above the diagonal,
    so exp(out) is the causal decay matrix with exact zeros. The mask is applied *before* exp:
    above the diagonal the differences are positive and could overflow to inf, and inf * 0
    would turn the backward pass into NaN. Cumulative sums restart at every chunk, so they stay
    of order Q * dt * |A|; the relative error of a decay factor is about float eps times that
    (~1e-5 in float32 for Q = 64, dt = 0.1, |A| = 16), the same scheme as mamba_ssm's kernels.
    """
    q = a_cs.shape[-1]
    causal = torch.tril(torch.ones(q, q, dtype=torch.bool, device=a_cs.device))
    diff = a_cs[..., :, None] - a_cs[..., None, :]  # (..., Q(i), Q(j))
    return diff.masked_fill(~causal, float("-inf"))


class _DecayWeights(torch.autograd.Function):
    """Step 1's weights `cb[:, :, None] * torch.exp(_segsum(a_cs))` with the backward written out.

    The same float32 operations in the same order as autograd runs for that expression (the mask
    before exp, the product's two gradients, exp's, the mask's, the difference's), so values and
    gradients are bit for bit the same (tests/test_ssm.py), but in place: 2 instead of 4 tensors
    of (Bt, G, R, K, Q, Q) allocated forward, 1 instead of 5 backward. They are the scan's largest
    (Bt H K Q^2 elements, 16 MB at batch 32) and the fresh pages of each cost about as much as the
    arithmetic on it.

    cb (Bt, G, 1, K, Q, Q), a_i = a_cs[..., :, None] (..., Q, 1), a_j = a_cs[..., None, :] (..., 1, Q)
    -> weights (Bt, G, R, K, Q, Q).

    The causal mask is a float 0/1 matrix multiplied in, twice, rather than `masked_fill(-inf)`
    before exp: exp of -inf (or of anything below float32's underflow) takes libm's slow path, 10x
    the time of a finite exp, and a broadcast boolean `masked_fill_` costs 3x a multiply (bench at
    batch 1: 414 -> 61 us per call; batch 32: 14.4 -> 2.8 ms). The values are the same bit for bit:
    below the diagonal x * 1 = x, above it the difference is zeroed before exp (so it cannot
    overflow, as `_segsum` requires) and the product zeroed after it, exp(-inf) = 0 as before.
    """

    @staticmethod
    def forward(ctx, cb: torch.Tensor, a_i: torch.Tensor, a_j: torch.Tensor) -> torch.Tensor:
        q = a_i.shape[-2]
        causal = torch.tril(torch.ones(q, q, dtype=a_i.dtype, device=a_i.device))  # (Q, Q) 1 on and below the diagonal
        decay = a_i - a_j  # (..., Q(i), Q(j)) segment sums, see _segsum
        decay.mul_(causal)  # above the diagonal: 0, so exp cannot overflow
        decay.exp_()
        decay.mul_(causal)  # above the diagonal: exp(-inf) = 0
        ctx.save_for_backward(cb, decay, causal)
        return cb * decay

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cb, decay, causal = ctx.saved_tensors
        grad_cb = (grad * decay).sum(dim=2, keepdim=True)  # summed over the heads R cb is broadcast to
        g = grad * cb  # d/d decay
        g *= decay  # d/d segment sums (exp' = exp)
        g.mul_(causal)  # the masked entries carry no gradient (decay is 0 there already; this keeps it exact)
        grad_i = g.sum(-1, keepdim=True)
        g.neg_()  # a_i - a_j: minus for a_j
        grad_j = g.sum(-2, keepdim=True)
        return grad_cb, grad_i, grad_j


def ssd_scan_chunked(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    initial_state: torch.Tensor | None = None,
    return_final_state: bool = False,
    chunk_size: int = 64,
) -> ScanOutput:
    """Chunked SSD scan: same inputs, outputs and math as `ssd_scan_ref`, no loop over time.

    L is zero-padded to a multiple of `chunk_size`; padded steps have dt = 0, i.e. decay 1 and
    no input, so they change neither the outputs kept nor the final state. Cost per chunk is
    O(Q^2 (N + P)) for the intra-chunk part plus O(Q P N) for the chunk states. Work is done in
    a head-major layout (Bt, G, R, K, Q, .) so that every product is a plain batched matmul.
    """
    bt, length, h, p, g, n = _check_inputs(x, dt, A, B, C, D, initial_state)
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"ssm: chunk_size must be a positive int, got {chunk_size!r}")
    r = h // g
    q = chunk_size
    pad = (-length) % q
    if pad:
        x_p = F.pad(x, (0, 0, 0, 0, 0, pad))  # (Bt, K*Q, H, P)
        dt_p = F.pad(dt, (0, 0, 0, pad))  # (Bt, K*Q, H)
        B_p = F.pad(B, (0, 0, 0, 0, 0, pad))  # (Bt, K*Q, G, N)
        C_p = F.pad(C, (0, 0, 0, 0, 0, pad))  # (Bt, K*Q, G, N)
    else:
        x_p, dt_p, B_p, C_p = x, dt, B, C
    k = (length + pad) // q

    dtc = dt_p.reshape(bt, k, q, g, r).permute(0, 3, 4, 1, 2)  # (Bt, G, R, K, Q)
    xdt = x_p.reshape(bt, k, q, g, r, p).permute(0, 3, 4, 1, 2, 5) * dtc[..., None]  # (Bt, G, R, K, Q, P)
    Bc = B_p.reshape(bt, k, q, g, n).permute(0, 3, 1, 2, 4)  # (Bt, G, K, Q, N)
    Cc = C_p.reshape(bt, k, q, g, n).permute(0, 3, 1, 2, 4)  # (Bt, G, K, Q, N)
    a_cs = (dtc * A.reshape(g, r)[:, :, None, None]).cumsum(dim=-1)  # (Bt, G, R, K, Q) log-decay since chunk start

    # 1. Intra-chunk outputs: y_i = sum_{j<=i} (C_i . B_j) exp(sum_{j<k<=i} a_k) dt_j x_j.
    cb = Cc @ Bc.transpose(-1, -2)  # (Bt, G, K, Q(i), Q(j))
    weights = _DecayWeights.apply(cb[:, :, None], a_cs[..., :, None], a_cs[..., None, :])  # (Bt, G, R, K, Q, Q)
    y = weights @ xdt  # (Bt, G, R, K, Q, P)

    # 2. State each chunk leaves behind from its own inputs (decay from step j to the chunk end).
    # The decay is folded into B (N wide) rather than into x (P wide): less elementwise work.
    to_end = torch.exp(a_cs[..., -1:] - a_cs)  # (Bt, G, R, K, Q)
    chunk_states = xdt.transpose(-1, -2) @ (Bc[:, :, None] * to_end[..., None])  # (Bt, G, R, K, P, N)

    # 3. Inter-chunk recurrence over the K chunks: the state entering each chunk.
    chunk_decay = torch.exp(a_cs[..., -1])  # (Bt, G, R, K) decay across a whole chunk
    if initial_state is not None:
        state = initial_state.reshape(bt, g, r, p, n)  # (Bt, G, R, P, N)
    else:
        state = x.new_zeros(bt, g, r, p, n)
    entering = []
    for c in range(k):
        entering.append(state)
        state = chunk_decay[..., c, None, None] * state + chunk_states[:, :, :, c]  # (Bt, G, R, P, N)
    prev_states = torch.stack(entering, dim=3)  # (Bt, G, R, K, P, N)

    # 4. Contribution of the entering state: y_i += exp(a_cs_i) * S_prev C_i.
    c_decayed = Cc[:, :, None] * torch.exp(a_cs)[..., None]  # (Bt, G, R, K, Q, N)
    y = y + c_decayed @ prev_states.transpose(-1, -2)  # (Bt, G, R, K, Q, P)

    y = y.permute(0, 3, 4, 1, 2, 5).reshape(bt, k * q, h, p)[:, :length]  # (Bt, L, H, P)
    skip = _skip(x, D)
    if skip is not None:
        y = y + skip
    if return_final_state:
        return y, state.reshape(bt, h, p, n)  # (Bt, H, P, N)
    return y


@functools.lru_cache(maxsize=1)
def _load_mamba_kernel() -> Callable | None:
    """Import mamba_ssm's fused SSD kernel on first use; None when the package is missing."""
    try:
        module = importlib.import_module("mamba_ssm.ops.triton.ssd_combined")
    except Exception:  # ImportError, or a broken triton/CUDA install raising at import time
        return None
    return getattr(module, "mamba_chunk_scan_combined", None)


def cuda_scan_available(x: torch.Tensor) -> bool:
    """True when the mamba_ssm kernel can run on `x` (CUDA tensor and the package importable)."""
    return x.is_cuda and _load_mamba_kernel() is not None


def ssd_scan_cuda(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    initial_state: torch.Tensor | None = None,
    return_final_state: bool = False,
    chunk_size: int = 64,
) -> ScanOutput:
    """The same scan through `mamba_ssm`'s Triton kernel (`mamba_chunk_scan_combined`).

    The kernel signature is `(x, dt, A, B, C, chunk_size, D=None, z=None, dt_bias=None,
    initial_states=None, seq_idx=None, dt_softplus=False, ..., return_final_states=False)` with
    the same layouts as here; dt is passed already softplus-ed, so dt_softplus stays False.
    """
    _check_inputs(x, dt, A, B, C, D, initial_state)
    if not x.is_cuda:
        raise ScanBackendUnavailable(f"ssm: scan impl 'cuda' needs CUDA tensors, got device {x.device}")
    kernel = _load_mamba_kernel()
    if kernel is None:
        raise ScanBackendUnavailable(
            "ssm: scan impl 'cuda' needs the mamba_ssm package "
            "(mamba_ssm.ops.triton.ssd_combined.mamba_chunk_scan_combined), which is not importable; "
            "use impl='chunked' or 'auto'"
        )
    out = kernel(
        x, dt, A, B, C, chunk_size, D=D, initial_states=initial_state, return_final_states=return_final_state
    )
    if return_final_state:
        y, final_state = out
        return y, final_state
    return out


def resolve_scan_impl(impl: str, x: torch.Tensor) -> str:
    """Concrete implementation for `impl` on `x`: "auto" means cuda when possible, else chunked."""
    if impl not in SCAN_IMPLS:
        raise ValueError(f"ssm: unknown scan impl {impl!r}, expected one of {SCAN_IMPLS}")
    if impl == "auto":
        return "cuda" if cuda_scan_available(x) else "chunked"
    return impl


def selective_scan(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    initial_state: torch.Tensor | None = None,
    return_final_state: bool = False,
    chunk_size: int = 64,
    impl: str = "auto",
) -> ScanOutput:
    """Dispatch the selective scan to impl "ref", "chunked", "cuda" or "auto" (see module doc).

    Shapes as in `ssd_scan_ref`; `chunk_size` is ignored by "ref".
    """
    chosen = resolve_scan_impl(impl, x)
    if chosen == "ref":
        return ssd_scan_ref(x, dt, A, B, C, D, initial_state, return_final_state)
    if chosen == "chunked":
        return ssd_scan_chunked(x, dt, A, B, C, D, initial_state, return_final_state, chunk_size=chunk_size)
    return ssd_scan_cuda(x, dt, A, B, C, D, initial_state, return_final_state, chunk_size=chunk_size)
