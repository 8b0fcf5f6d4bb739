"""ARX free simulation against a Monte Carlo estimate of the same linear-Gaussian model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sysid.arx import ARX

STEPS, SAMPLES = 1000, 20_000


def random_stable_arx(dy: int, du: int, seed: int) -> ARX:
    """A fitted-looking ARX(2, 2): lightly damped, coupled outputs, spectral radius in (0.9, 0.97).

    Drawn around ``y_t = 1.5 y_{t-1} - 0.6 y_{t-2}`` per output, as least squares gives for
    smooth signals sampled fast (jackal's fit is of this kind); rejection keeps stable draws.
    """
    g = torch.Generator().manual_seed(seed)
    eye = torch.eye(dy, dtype=torch.float64)
    while True:
        a1 = 1.5 * eye + 0.3 * torch.randn(dy, dy, generator=g, dtype=torch.float64)
        a2 = -0.6 * eye + 0.3 * torch.randn(dy, dy, generator=g, dtype=torch.float64)
        companion = torch.zeros(2 * dy, 2 * dy, dtype=torch.float64)
        companion[:dy] = torch.cat([a1, a2], dim=1)
        companion[dy:, :dy] = eye
        radius = float(torch.linalg.eigvals(companion).abs().max())
        if 0.9 < radius < 0.97:
            break
    b_u = torch.randn(2 * du, dy, generator=g, dtype=torch.float64)  # u_{t-1}, u_{t-2}
    model = ARX(2, 2)
    # weights rows: y_{t-1}, y_{t-2}, u_{t-1}, u_{t-2}, 1 (the regressor order)
    bias = 0.1 * torch.randn(1, dy, generator=g, dtype=torch.float64)
    model.weights = torch.cat([a1.T, a2.T, b_u, bias])
    model.noise = 0.01 + 0.04 * torch.rand(dy, generator=g, dtype=torch.float64)
    return model


def monte_carlo(
    model: ARX, u: torch.Tensor, y_init: torch.Tensor, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample mean and unbiased variance ``(T, Dy)`` of ``SAMPLES`` noisy runs of the model.

    Written out from the model equation (independent of :func:`sysid.simulate.free_simulation`);
    numpy's generator because it draws normals an order of magnitude faster than torch's.
    """
    assert model.weights is not None and model.noise is not None
    rng = np.random.default_rng(seed)
    w, std = model.weights.numpy(), model.noise.sqrt().numpy()
    dy, du = y_init.shape[1], u.shape[1]
    a_y1, a_y2, b_u1, b_u2 = w[:dy], w[dy : 2 * dy], w[2 * dy : 2 * dy + du], w[2 * dy + du : -1]
    # inputs are known: their part of the mean is the same in every sample
    drive = u[1:-1].numpy() @ b_u1 + u[:-2].numpy() @ b_u2 + w[-1]
    older = np.broadcast_to(y_init[0].numpy(), (SAMPLES, dy))
    newer = np.broadcast_to(y_init[1].numpy(), (SAMPLES, dy))
    mean, var = [y_init[0].numpy(), y_init[1].numpy()], [np.zeros(dy), np.zeros(dy)]
    for t in range(2, u.shape[0]):
        y = newer @ a_y1 + older @ a_y2 + drive[t - 2] + rng.standard_normal((SAMPLES, dy)) * std
        mean.append(y.mean(0))
        var.append(y.var(0, ddof=1))
        older, newer = newer, y
    return torch.as_tensor(np.stack(mean)), torch.as_tensor(np.stack(var))


@pytest.mark.parametrize("dy", [1, 2])
def test_arx_free_simulation_matches_monte_carlo_over_1000_steps(dy: int) -> None:
    """Mean and variance at every step within 5 standard errors of the Monte Carlo estimators.

    The model is linear-Gaussian, so each sampled output is exactly Gaussian: the sample
    variance has relative standard error ``sqrt(2 / (S - 1))`` (1.0 % for S = 20 000) and the
    sample mean has standard error ``sqrt(var / S)``. Five of those bound 2000 correlated
    comparisons (a per-point two-sided tail of 6e-7); the seeds are fixed, so the test is
    deterministic. Before the fix, the round-off asymmetry of ``A^T Sigma A`` (Dy > 1),
    mirrored into the window covariance by free simulation, grew each step: the 2-output
    variance went negative and reached -4e+271 by step 1000 (1 output was always exact).
    """
    model = random_stable_arx(dy, du=2, seed=7)
    g = torch.Generator().manual_seed(8)
    u = torch.randn(STEPS, 2, generator=g, dtype=torch.float64)
    y_init = torch.randn(2, dy, generator=g, dtype=torch.float64)
    pred = model.simulate(u, y_init)
    mc_mean, mc_var = monte_carlo(model, u, y_init, seed=9)
    assert torch.isfinite(pred.var).all() and (pred.var[2:] > 0).all()
    rel_se = math.sqrt(2 / (SAMPLES - 1))
    np.testing.assert_array_less((pred.var[2:] / mc_var[2:] - 1).abs().numpy(), 5 * rel_se)
    mean_se = (pred.var[2:] / SAMPLES).sqrt()
    np.testing.assert_array_less((pred.mean[2:] - mc_mean[2:]).abs().numpy(), (5 * mean_se).numpy())
    np.testing.assert_array_equal(pred.mean[:2].numpy(), y_init.numpy())
    np.testing.assert_array_equal(pred.var[:2].numpy(), np.zeros((2, dy)))
