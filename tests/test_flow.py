"""Tests for navwm.model.flow: rectified flow matching (paper eq. 7) and Euler sampling."""

from __future__ import annotations

import pytest
import torch

from navwm.model.flow import euler_sample, flow_matching_loss, interpolate

TOL = dict(atol=1e-5, rtol=1e-5)


def _data(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    z0 = torch.randn(3, 4, 5, 5, generator=g)
    z1 = torch.randn(3, 4, 5, 5, generator=g) * 0.5 + 1.0
    return z0, z1


def test_interpolate_endpoints_and_midpoint():
    z0, z1 = _data()
    torch.testing.assert_close(interpolate(z0, z1, torch.zeros(3)), z0, atol=0.0, rtol=0.0)
    torch.testing.assert_close(interpolate(z0, z1, torch.ones(3)), z1, atol=0.0, rtol=0.0)
    mid = interpolate(z0, z1, torch.tensor([0.0, 0.5, 1.0]))
    torch.testing.assert_close(mid[1], 0.5 * (z0[1] + z1[1]), **TOL)
    with pytest.raises(ValueError, match="tau"):
        interpolate(z0, z1, torch.zeros(2))


def test_loss_is_zero_for_the_perfect_velocity():
    z0, z1 = _data()
    perfect = lambda z, tau: z1 - z0  # noqa: E731  (the constant straight-line velocity)
    loss = flow_matching_loss(perfect, z1, z0=z0, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(loss, torch.tensor(0.0), atol=0.0, rtol=0.0)


def test_loss_positive_for_a_wrong_field_and_matches_formula():
    z0, z1 = _data()
    tau = torch.tensor([0.1, 0.5, 0.9])
    zero_field = lambda z, t: torch.zeros_like(z)  # noqa: E731
    loss = flow_matching_loss(zero_field, z1, z0=z0, tau=tau)
    assert float(loss) > 0.1
    torch.testing.assert_close(loss, (z1 - z0).pow(2).mean(), **TOL)
    per = flow_matching_loss(zero_field, z1, z0=z0, tau=tau, reduction="none")
    assert per.shape == (3,)
    torch.testing.assert_close(per.mean(), loss, **TOL)


def test_loss_samples_are_deterministic_given_a_generator_and_see_z_tau():
    _, z1 = _data()
    seen = {}

    def field(z, tau):
        seen["tau"] = tau
        return z  # depends on z_tau, so the loss depends on the draws

    a = flow_matching_loss(field, z1, generator=torch.Generator().manual_seed(3))
    tau_a = seen["tau"].clone()
    b = flow_matching_loss(field, z1, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b, atol=0.0, rtol=0.0)
    assert tau_a.shape == (3,) and bool(((tau_a >= 0) & (tau_a < 1)).all())
    c = flow_matching_loss(field, z1, generator=torch.Generator().manual_seed(4))
    assert float((a - c).abs()) > 0.0


@pytest.mark.parametrize("steps", [1, 7])
def test_euler_with_the_straight_field_recovers_z1(steps):
    z0, z1 = _data()

    def straight(z, tau):
        # Exact velocity of the straight path through z: (z1 - z) / (1 - tau) == z1 - z0 on the path.
        assert tau.shape == (3,)
        return (z1 - z) / (1.0 - tau).reshape(-1, 1, 1, 1)

    out, traj = euler_sample(straight, z0, steps, return_trajectory=True)
    torch.testing.assert_close(out, z1, **TOL)
    assert traj.shape == (steps + 1, 3, 4, 5, 5)
    torch.testing.assert_close(traj[0], z0, atol=0.0, rtol=0.0)
    # Every intermediate state lies on the interpolation path.
    for k in range(steps + 1):
        torch.testing.assert_close(traj[k], interpolate(z0, z1, torch.full((3,), k / steps)), **TOL)


def test_euler_constant_field_and_bad_steps():
    z0, z1 = _data()
    out = euler_sample(lambda z, t: z1 - z0, z0, 4)
    torch.testing.assert_close(out, z1, **TOL)
    with pytest.raises(ValueError, match="steps"):
        euler_sample(lambda z, t: z, z0, 0)
