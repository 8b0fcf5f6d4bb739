"""The free simulation's joint output covariance, against the closed form of a linear system."""

from __future__ import annotations

import numpy as np
import torch

from sysid.simulate import free_simulation

F64 = torch.float64


def test_a_linear_two_output_system_gets_its_exact_output_covariance() -> None:
    """x_{t+1} = A x_t + B u_t + w_t, y_t = x_t + v_t (L_y = L_u = 1): moment matching is exact,
    Cov(x_{t+1}) = A Cov(x_t) A^T + Q and Cov(y_t) = Cov(x_t) + R, off-diagonals included."""
    a = torch.tensor([[0.7, 0.4], [0.3, 0.6]], dtype=F64)
    b = torch.tensor([[0.5, -0.2]], dtype=F64)
    weights = torch.cat([a.T, b])  # rows: the regressor (x_t, u_t), columns: the outputs

    def step(mean: torch.Tensor, cov: torch.Tensor):  # type: ignore[no-untyped-def]
        return mean @ weights, weights.T @ cov @ weights, weights[None]

    q = torch.tensor([0.01, 0.04], dtype=F64)
    r = torch.tensor([0.02, 0.03], dtype=F64)
    x0 = torch.tensor([[1.0, -0.5]], dtype=F64)
    u = torch.linspace(-1, 1, 12, dtype=F64)[:, None]
    init_var = torch.full((2,), 0.05, dtype=F64)
    pred = free_simulation(step, u, x0, 1, 1, feedback_noise=q, output_noise=r, init_var=init_var)
    assert pred.cov is not None and pred.cov.shape == (12, 2, 2)
    cov, mean = torch.diag(init_var), x0[0]
    for t in range(1, 12):
        mean, cov = a @ mean + b[0] * u[t - 1, 0], a @ cov @ a.T + torch.diag(q)
        np.testing.assert_allclose(pred.mean[t], mean, rtol=1e-12)
        np.testing.assert_allclose(pred.cov[t], cov + torch.diag(r), rtol=1e-12, atol=1e-15)
    correlation = pred.cov[5, 0, 1] / (pred.cov[5, 0, 0] * pred.cov[5, 1, 1]).sqrt()
    assert correlation > 0.5  # the cross-output covariance is not negligible here
    torch.testing.assert_close(pred.var, pred.cov.diagonal(dim1=1, dim2=2))
