"""Regressors, free simulation, ARX and GP-NARX against closed forms."""

from __future__ import annotations

import numpy as np
import pyro
import pytest
import torch

from sysid.arx import ARX
from sysid.narx import GPNARX
from sysid.simulate import regressors


def linear_system(steps: int, seed: int, noise: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """y_t = 0.7 y_{t-1} + 0.5 u_{t-1} (+ noise), u uniform in [-1, 1]."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(steps, 1, generator=g, dtype=torch.float64) * 2 - 1
    y = torch.zeros(steps, 1, dtype=torch.float64)
    for t in range(1, steps):
        y[t] = (
            0.7 * y[t - 1]
            + 0.5 * u[t - 1]
            + noise * torch.randn(1, generator=g, dtype=torch.float64)
        )
    return u, y


def test_regressors_hold_the_newest_outputs_then_inputs() -> None:
    u = torch.arange(10, dtype=torch.float64)[:, None] + 100
    y = torch.arange(10, dtype=torch.float64)[:, None]
    x, target = regressors(u, y, history_u=2, history_y=3)
    assert x.shape == (7, 5) and target.shape == (7, 1)
    assert x[0].tolist() == [2, 1, 0, 102, 101] and target[0].item() == 3
    with pytest.raises(ValueError, match="too few for a history of 3"):
        regressors(u[:3], y[:3], 2, 3)


def test_arx_recovers_a_linear_system_and_propagates_variance_exactly() -> None:
    u, y = linear_system(2000, 0, noise=0.1)
    model = ARX(1, 1)
    model.fit([(u, y)])
    assert model.weights is not None and model.noise is not None
    np.testing.assert_allclose(model.weights[:2, 0].numpy(), [0.7, 0.5], atol=0.02)
    pred = model.simulate(
        torch.zeros(6, 1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64)
    )
    a, s2 = float(model.weights[0, 0]), float(model.noise[0])
    closed_form = [s2 * sum(a ** (2 * i) for i in range(k)) for k in range(6)]  # var after k steps
    np.testing.assert_allclose(pred.var[:, 0].numpy(), closed_form, rtol=1e-10)


def test_gp_narx_one_step_predictions_on_a_noise_free_linear_system_are_exact() -> None:
    pyro.set_rng_seed(0)
    u, y = linear_system(200, 0)
    model = GPNARX(
        1,
        1,
        num_inducing=199,
        num_steps=800,
        snr_max=None,
        lengthscale_max=None,
        jitter=1e-12,
        seed=0,
    )
    model.fit([(u, y)])
    train_x, _ = regressors(u, y, 1, 1)
    low, high = train_x.min(0).values, train_x.max(0).values
    for uu, yy in ((u, y), linear_system(60, 1)):  # the training and a fresh trajectory
        pred = model.predict_one_step(uu, yy)
        x, _ = regressors(uu, yy, 1, 1)
        inside = ((x >= low) & (x <= high)).all(1)  # interpolation, not extrapolation
        assert inside.sum() > 40
        assert (pred.mean - yy[1:])[inside].abs().max() < 1e-6


def test_gp_narx_free_simulation_tracks_a_noisy_system_with_honest_uncertainty() -> None:
    pyro.set_rng_seed(1)
    model = GPNARX(1, 1, num_inducing=30, num_steps=100, seed=1)
    model.fit([linear_system(300, 2, noise=0.05)])
    u, y = linear_system(100, 3, noise=0.05)
    with torch.no_grad():
        pred = model.simulate(u, y[:1])
        mean_only = model.simulate(u, y[:1], propagation="mean")
    rmse = (pred.mean[1:] - y[1:]).pow(2).mean().sqrt()
    assert rmse < 0.1  # output std is about 0.35
    inside = ((pred.mean[1:] - y[1:]).abs() <= 1.96 * pred.var[1:].sqrt()).double().mean()
    assert inside > 0.85
    assert torch.all(pred.var[2:] >= mean_only.var[2:] - 1e-12)  # propagation only adds variance


def test_gp_narx_same_seed_same_model() -> None:
    data = [linear_system(100, 4, noise=0.05)]
    losses = []
    for _ in range(2):
        pyro.set_rng_seed(3)
        losses.append(GPNARX(1, 1, num_inducing=20, num_steps=30, seed=3).fit(data))
    assert losses[0] == losses[1]


def test_the_linear_parts_coefficient_variance_matches_monte_carlo() -> None:
    """``linear_variance``: the fitted ``[W_d, b_d]`` are ``N(., s2_d G^-1)`` with ``G`` the
    design's Gram matrix; at ``r ~ N(m, S)`` the variance they add to output ``d`` is the
    Monte Carlo variance of ``c r~`` over coefficients and regressors less that of the fitted
    ``c_hat r~``, i.e. the mean of ``((c - c_hat) r~)^2`` (400,000 draws of both, within
    1 %), and one step ahead at a known ``r`` it is
    ``s2_d r~^T G^-1 r~`` exactly."""
    u, y = linear_system(120, 3, noise=0.05)
    plain = GPNARX(1, 2, num_inducing=20, num_steps=30, target="change", linear=True, seed=0)
    model = GPNARX(1, 2, num_inducing=20, num_steps=30, target="change", linear=True,
                   linear_variance=True, seed=0)  # fmt: skip
    plain.fit([(u, y)])
    model.fit([(u, y)])
    x, _ = regressors(u, y, 1, 2)
    design = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], 1)
    assert model.gram_inverse is not None and model.posterior is not None
    ridge = 1e-8 * len(x) * torch.eye(design.shape[1], dtype=x.dtype)
    torch.testing.assert_close(model.gram_inverse, torch.linalg.inv(design.T @ design + ridge))
    noise = model.posterior.noise
    # one step ahead: the fit is the same, the variance grows by s2 r~^T G^-1 r~
    with_var, without = model.predict_one_step(u, y), plain.predict_one_step(u, y)
    torch.testing.assert_close(with_var.mean, without.mean)
    added = torch.einsum("bi,ij,bj->b", design, model.gram_inverse, design)[:, None] * noise
    torch.testing.assert_close(with_var.var - without.var, added)
    # at a Gaussian regressor, against sampled coefficients and regressors
    mean = torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64)
    root = torch.tensor([[0.2, 0.0, 0.0], [0.1, 0.15, 0.0], [0.0, 0.05, 0.3]], dtype=torch.float64)
    cov = (root @ root.T)[None]
    g = torch.Generator().manual_seed(1)
    n = 400_000
    r = mean + torch.randn(n, 3, generator=g, dtype=torch.float64) @ root.T
    r1 = torch.cat([r, torch.ones(n, 1, dtype=torch.float64)], 1)
    spread = torch.linalg.cholesky(noise[0] * model.gram_inverse)
    errors = torch.randn(n, 4, generator=g, dtype=torch.float64) @ spread.T  # c - c_hat
    # Var(c r~) - Var(c_hat r~) = E[((c - c_hat) r~)^2]: c is independent of r, mean c_hat
    monte_carlo = ((errors * r1).sum(1) ** 2).mean()
    _, cov_with, _ = model.step()(mean, cov)
    _, cov_without, _ = plain.step()(mean, cov)
    closed_form = cov_with[0, 0, 0] - cov_without[0, 0, 0]
    assert closed_form > 0
    assert float(closed_form) == pytest.approx(float(monte_carlo), rel=0.01)


def test_linear_variance_needs_the_linear_part() -> None:
    with pytest.raises(ValueError, match="linear_variance needs the linear part"):
        GPNARX(1, 1, linear_variance=True)
