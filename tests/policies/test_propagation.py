"""The closed-loop moment propagation agrees with a simulation of the same loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from policies.pid import cartpole_structure
from policies.propagation import ClosedLoopSetup, predict
from sysid.gp import SparseGP
from sysid.simulate import regressors

F64 = torch.float64


def _fitted_posterior(seed: int) -> tuple[torch.Tensor, object]:
    """A GP on a smooth 2-output, 1-input difference map with history L_y = 2, L_u = 2."""
    rng = np.random.default_rng(seed)
    u = torch.as_tensor(rng.standard_normal((150, 1)))
    y = torch.zeros(150, 2, dtype=F64)
    for t in range(1, 150):
        y[t, 0] = 0.9 * y[t - 1, 0] + 0.1 * torch.tanh(u[t - 1, 0])
        y[t, 1] = 0.8 * y[t - 1, 1] - 0.05 * y[t - 1, 0] + 0.05 * u[t - 1, 0]
    x, target = regressors(u, y, 2, 2)
    delta = target - x[:, :2]
    gp = SparseGP(x[:40].clone(), 2, noise=1e-4, lengthscale=2.0)
    gp.fit(x, delta, num_steps=30)
    with torch.no_grad():
        return torch.full((2,), 1e-10, dtype=F64), gp.posterior(x, delta)


def _setup(noise: torch.Tensor, posterior: object) -> ClosedLoopSetup:
    return ClosedLoopSetup(
        posterior=posterior,  # type: ignore[arg-type]
        noise=noise,
        history_y=2,
        history_u=2,
        structure=cartpole_structure(),
        error_index=(0, 1),
        dt=0.04,
        limit=torch.tensor([3.0], dtype=F64),
        error_weight=torch.diag(torch.tensor([1 / 0.2**2, 1 / 0.02**2], dtype=F64)),
        command_weight=torch.tensor([[1 / 0.4**2]], dtype=F64),
    )


def test_without_uncertainty_the_moments_follow_the_deterministic_loop() -> None:
    noise, posterior = _fitted_posterior(0)
    setup = _setup(noise, posterior)
    theta = torch.tensor([0.5, 0.2, 0.05, -1.0, -0.02], dtype=F64)
    y_window = torch.tensor([[0.1, -0.05], [0.08, -0.04]], dtype=F64)
    u_window = torch.tensor([[0.3]], dtype=F64)
    goal = torch.tensor([[0.2, 0.0]], dtype=F64).repeat(30, 1)
    out = predict(setup, theta, y_window, u_window, goal, window_var=torch.zeros(2, dtype=F64))

    # the same loop by hand: PID (eq. 32), sine squashing, y_{t+1} = y_t + GP mean
    k = setup.structure.gain_matrix(theta)
    ys, us = [y_window[1], y_window[0]], [u_window[0]]
    previous, integral = goal[0] - ys[-1], torch.zeros(2, dtype=F64)
    for t in range(30):
        e = goal[t] - ys[-1]
        integral = integral + 0.04 * e
        u = k @ torch.cat([e, integral, (e - previous) / 0.04])
        u = 3.0 * torch.sin(u / 3.0)
        previous = e
        x = torch.cat([ys[-1], ys[-2], u, us[-1]])[None]
        with torch.no_grad():
            delta, _ = posterior.predict(x)  # type: ignore[attr-defined]
        ys.append(ys[-1] + delta[0])
        us.append(u)
    np.testing.assert_allclose(out.y_mean[1:].detach(), torch.stack(ys[2:]), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(out.u_mean.detach(), torch.stack(us[1:]), rtol=1e-6, atol=1e-9)
    assert torch.all(out.y_var < 1e-6)


def test_gradients_flow_to_the_gains_and_the_cost_is_a_probability() -> None:
    _, posterior = _fitted_posterior(1)
    setup = _setup(torch.full((2,), 1e-4, dtype=F64), posterior)
    theta = torch.zeros(5, dtype=F64, requires_grad=True)
    y_window = torch.tensor([[0.05, 0.02], [0.05, 0.02]], dtype=F64)
    out = predict(
        setup, theta, y_window, torch.zeros(1, 1, dtype=F64), torch.zeros(20, 2, dtype=F64)
    )
    total = out.cost.sum()
    total.backward()
    assert theta.grad is not None and torch.isfinite(theta.grad).all()
    assert theta.grad.abs().sum() > 0
    assert torch.all((out.cost >= 0) & (out.cost <= 1))
    assert torch.all(out.y_var[1:] > 0)


def test_wrong_windows_are_refused() -> None:
    noise, posterior = _fitted_posterior(0)
    with pytest.raises(ValueError, match="do not fit"):
        predict(
            _setup(noise, posterior), torch.zeros(5, dtype=F64), torch.zeros(3, 2, dtype=F64),
            torch.zeros(1, 1, dtype=F64), torch.zeros(5, 2, dtype=F64),
        )  # fmt: skip


def test_a_diverging_prediction_costs_one_instead_of_nan() -> None:
    _, posterior = _fitted_posterior(0)
    setup = _setup(torch.full((2,), 1e-4, dtype=F64), posterior)
    growth = torch.zeros(2, 6, dtype=F64)
    growth[:, :2] = 0.5 * torch.eye(2, dtype=F64)  # y_{t+1} = 1.5 y_t + ...: unstable
    unstable = dataclasses.replace(setup, linear=growth)
    theta = torch.zeros(5, dtype=F64, requires_grad=True)
    y_window = torch.zeros(2, 2, dtype=F64)
    out = predict(unstable, theta, y_window, torch.zeros(1, 1, dtype=F64),
                  torch.zeros(400, 2, dtype=F64), max_var=1.0)  # fmt: skip
    assert torch.isfinite(out.cost).all() and float(out.cost[-1]) == 1.0
    assert torch.isinf(out.y_mean[-1]).all()  # reported lost, not NaN
    out.cost.sum().backward()
    assert theta.grad is not None and torch.isfinite(theta.grad).all()
