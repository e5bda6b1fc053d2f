"""Rectified flow matching for the world model (paper section 3.4, eq. 7).

Probability path z_tau = tau * z1 + (1 - tau) * z0 from noise z0 ~ N(0, I) (tau = 0) to data z1
(tau = 1); its velocity is the constant u = z1 - z0, which v_theta regresses with a squared error:

    L_visual = E_{tau ~ U(0,1), z0, z1} || v_theta(z_tau, tau, F, H) - (z1 - z0) ||^2.

Sampling integrates dz/dtau = v_theta(z, tau) from tau = 0 to 1 with uniform Euler steps; for a
perfectly straight flow a single step is exact.

`velocity_fn(z, tau)` is any callable taking latents (B, ...) and flow times (B,) and returning a
velocity shaped like z; the caller closes over the conditioning (ray field, context).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _bcast(tau: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Flow times (B,) -> (B, 1, ..., 1) broadcastable against `like` (B, ...)."""
    return tau.reshape(tau.shape[0], *([1] * (like.ndim - 1)))


def _check_tau(tau: torch.Tensor, b: int) -> None:
    if tau.shape != (b,):
        raise ValueError(f"flow: tau must have shape ({b},), got {tuple(tau.shape)}")


def interpolate(z0: torch.Tensor, z1: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """z_tau = tau * z1 + (1 - tau) * z0 for z0, z1 (B, ...) and tau (B,) -> (B, ...)."""
    if z0.shape != z1.shape:
        raise ValueError(f"flow: z0 {tuple(z0.shape)} and z1 {tuple(z1.shape)} differ")
    _check_tau(tau, z1.shape[0])
    t = _bcast(tau.to(z1.dtype), z1)  # (B, 1, ..., 1)
    return t * z1 + (1.0 - t) * z0


def flow_matching_loss(
    velocity_fn: VelocityFn,
    z1: torch.Tensor,
    generator: torch.Generator | None = None,
    tau: torch.Tensor | None = None,
    z0: torch.Tensor | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """Rectified flow-matching loss (eq. 7) for data latents z1 (B, ...).

    z0 ~ N(0, I) and tau ~ U(0, 1) (one per sample) are drawn from `generator` unless given.
    Returns the mean over all elements of (v - (z1 - z0))^2 (reduction="mean", a scalar) or the
    per-sample mean (reduction="none", shape (B,)) for callers that weight samples.
    """
    if reduction not in ("mean", "none"):
        raise ValueError(f"flow: reduction must be 'mean' or 'none', got {reduction!r}")
    b = z1.shape[0]
    if z0 is None:
        z0 = torch.randn(z1.shape, generator=generator, device=z1.device, dtype=z1.dtype)  # (B, ...)
    elif z0.shape != z1.shape:
        raise ValueError(f"flow: z0 {tuple(z0.shape)} and z1 {tuple(z1.shape)} differ")
    if tau is None:
        tau = torch.rand(b, generator=generator, device=z1.device, dtype=z1.dtype)  # (B,)
    _check_tau(tau, b)
    z_tau = interpolate(z0, z1, tau)  # (B, ...)
    v = velocity_fn(z_tau, tau)  # (B, ...)
    if v.shape != z1.shape:
        raise ValueError(f"flow: velocity_fn returned {tuple(v.shape)}, expected {tuple(z1.shape)}")
    err = (v - (z1 - z0)).pow(2).reshape(b, -1).mean(1)  # (B,)
    return err.mean() if reduction == "mean" else err


def euler_sample(
    velocity_fn: VelocityFn, z0: torch.Tensor, steps: int, return_trajectory: bool = False
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Integrate dz/dtau = velocity_fn(z, tau) from tau = 0 (z0, (B, ...)) to tau = 1.

    `steps` uniform Euler steps: z_{k+1} = z_k + v(z_k, k/steps) / steps. Returns z1_hat (B, ...),
    or (z1_hat, trajectory (steps + 1, B, ...)) with z0 first. Gradients are not disabled here;
    wrap the call in `torch.no_grad()` for inference.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"flow: steps must be a positive int, got {steps!r}")
    b = z0.shape[0]
    dt = 1.0 / steps
    z = z0
    traj = [z0] if return_trajectory else None
    for k in range(steps):
        tau = torch.full((b,), k * dt, device=z0.device, dtype=z0.dtype)  # (B,)
        v = velocity_fn(z, tau)  # (B, ...)
        if v.shape != z.shape:
            raise ValueError(f"flow: velocity_fn returned {tuple(v.shape)}, expected {tuple(z.shape)}")
        z = z + dt * v  # (B, ...)
        if traj is not None:
            traj.append(z)
    if traj is not None:
        return z, torch.stack(traj, 0)  # (B, ...), (steps + 1, B, ...)
    return z
