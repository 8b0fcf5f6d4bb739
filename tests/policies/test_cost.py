"""Closed-form saturating cost and clipped-command moments against Monte Carlo and finite
differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.cost import clip_moments, expected_saturating_cost, saturating_cost

Q = torch.diag(torch.tensor([1 / 0.2**2, 1 / 0.02**2], dtype=torch.float64))  # eq. 55's Q


def _gaussian(seed: int, dim: int, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    root = rng.standard_normal((dim, dim)) * scale
    return (
        torch.as_tensor(rng.standard_normal(dim) * scale),
        torch.as_tensor(root @ root.T + 1e-4 * np.eye(dim)),
    )


def test_expected_cost_matches_monte_carlo() -> None:
    mean, cov = _gaussian(0, 2, 0.03)
    target = torch.tensor([0.01, -0.005], dtype=torch.float64)
    closed = float(expected_saturating_cost(mean, cov, target, Q))
    rng = np.random.default_rng(1)
    z = torch.as_tensor(rng.multivariate_normal(mean.numpy(), cov.numpy(), size=400_000))
    values = saturating_cost(z, target, Q).numpy()
    assert abs(values.mean() - closed) < 4 * values.std() / np.sqrt(len(values))
    assert 0.05 < closed < 0.95  # a regime where the saturation matters


def test_expected_cost_gradient_matches_finite_differences() -> None:
    mean, cov = _gaussian(2, 3, 0.05)
    weight = torch.diag(torch.tensor([25.0, 4.0, 0.0], dtype=torch.float64))  # singular W
    target = torch.zeros(3, dtype=torch.float64)
    mean.requires_grad_(True)
    cov.requires_grad_(True)
    torch.autograd.gradcheck(
        lambda m, s: expected_saturating_cost(m, (s + s.T) / 2, target, weight),
        (mean, cov),
        eps=1e-6,
        atol=1e-7,
    )


@pytest.mark.parametrize(
    ("scale", "between"), [(0.3, 0.01), (1.5, 0.05), (4.0, 0.2)]
)  # barely, partly and mostly saturated
def test_clip_moments_match_monte_carlo(scale: float, between: float) -> None:
    mean, cov = _gaussian(3, 2, scale)
    limit = torch.tensor([3.0, 2.0], dtype=torch.float64)
    out_mean, out_cov, factor = clip_moments(mean, cov, limit)
    rng = np.random.default_rng(4)
    u = rng.multivariate_normal(mean.numpy(), cov.numpy(), size=400_000)
    clipped = np.clip(u, -limit.numpy(), limit.numpy())
    se = clipped.std(0) / np.sqrt(len(u))
    assert np.all(np.abs(clipped.mean(0) - out_mean.numpy()) < 4 * se)
    # the variances are exact (4 standard errors of a sample variance) ...
    var_se = np.sqrt(2 / len(u)) * clipped.var(0)
    assert np.all(np.abs(clipped.var(0) - out_cov.diagonal().numpy()) < 4 * var_se + 1e-12)
    # ... and so is the cross-covariance with the unclipped command (Stein's lemma)
    cross = ((u - u.mean(0)).T @ (clipped - clipped.mean(0))) / len(u)
    np.testing.assert_allclose(cross, cov.numpy() @ factor.numpy(), rtol=0.02, atol=2e-3)
    # between the two clipped commands it is C_i Cov(u_i, u_j) C_j: approximate once both
    # clip (measured: 0.19 of sd_i sd_j at the heaviest saturation of seeds 3-9)
    off = np.cov(clipped.T)[0, 1]
    assert abs(off - float(out_cov[0, 1])) < between * np.sqrt(np.prod(clipped.var(0)))
    assert torch.linalg.eigvalsh(out_cov).min() >= -1e-12


def test_a_deterministic_command_is_clipped_exactly_with_finite_gradients() -> None:
    mean = torch.tensor([-7.0, 0.5, 2.0], dtype=torch.float64, requires_grad=True)
    limit = torch.tensor([3.0, 3.0, 2.0], dtype=torch.float64)
    out_mean, out_cov, factor = clip_moments(mean, torch.zeros(3, 3, dtype=torch.float64), limit)
    np.testing.assert_allclose(out_mean.detach(), [-3.0, 0.5, 2.0], atol=1e-11)
    assert float(out_cov.abs().max()) < 1e-20
    np.testing.assert_allclose(factor.diagonal().detach(), [0.0, 1.0, 0.5], atol=1e-12)
    out_mean.sum().backward()
    assert mean.grad is not None and torch.isfinite(mean.grad).all()
    np.testing.assert_allclose(mean.grad, [0.0, 1.0, 0.5], atol=1e-9)


def test_clip_moments_gradients_match_finite_differences() -> None:
    mean, cov = _gaussian(5, 2, 2.0)
    limit = torch.tensor([3.0, 2.0], dtype=torch.float64)
    mean.requires_grad_(True)
    cov.requires_grad_(True)
    torch.autograd.gradcheck(
        lambda m, s: clip_moments(m, (s + s.T) / 2, limit)[:2], (mean, cov), eps=1e-6, atol=1e-7
    )
