"""Closed-form saturating cost against Monte Carlo and finite differences."""

from __future__ import annotations

import numpy as np
import torch

from policies.cost import expected_saturating_cost, saturating_cost
from tests.gaussians import random_gaussian

Q = torch.diag(torch.tensor([1 / 0.2**2, 1 / 0.02**2], dtype=torch.float64))  # eq. 55's Q


def test_expected_cost_matches_monte_carlo() -> None:
    mean, cov = random_gaussian(0, 2, 0.03)
    target = torch.tensor([0.01, -0.005], dtype=torch.float64)
    closed = float(expected_saturating_cost(mean, cov, target, Q))
    rng = np.random.default_rng(1)
    z = torch.as_tensor(rng.multivariate_normal(mean.numpy(), cov.numpy(), size=400_000))
    values = saturating_cost(z, target, Q).numpy()
    assert abs(values.mean() - closed) < 4 * values.std() / np.sqrt(len(values))
    assert 0.05 < closed < 0.95  # a regime where the saturation matters


def test_expected_cost_gradient_matches_finite_differences() -> None:
    mean, cov = random_gaussian(2, 3, 0.05)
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
