"""GP algebra against closed forms and Monte Carlo."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from sysid.gp import GPPosterior, SparseGP, jitter_cholesky, moment_match
from tests.conftest import REPO


def random_posterior(seed: int, dim: int, outputs: int, inducing: int = 15) -> GPPosterior:
    """A real FITC posterior on random data, with random (untrained) hyperparameters."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(120, dim, generator=g, dtype=torch.float64)
    w = torch.randn(dim, outputs, generator=g, dtype=torch.float64)
    y = torch.sin(x @ w) + 0.1 * torch.randn(120, outputs, generator=g, dtype=torch.float64)
    gp = SparseGP(x[:inducing], outputs, noise=0.05)
    with torch.no_grad():
        gp.kernel.lengthscale = 0.7 + 1.5 * torch.rand(
            outputs, dim, generator=g, dtype=torch.float64
        )
        gp.kernel.variance = 0.5 + torch.rand(outputs, generator=g, dtype=torch.float64)
        post = gp.posterior(x, y)
    return post.detached()


@pytest.mark.parametrize(("seed", "dim", "outputs"), [(0, 1, 1), (1, 3, 2), (2, 4, 3), (3, 2, 2)])
def test_moment_matching_equals_monte_carlo(seed: int, dim: int, outputs: int) -> None:
    post = random_posterior(seed, dim, outputs)
    g = torch.Generator().manual_seed(100 + seed)
    mean = 0.5 * torch.randn(1, dim, generator=g, dtype=torch.float64)
    a = 0.6 * torch.randn(dim, dim, generator=g, dtype=torch.float64)
    cov = (a @ a.T + 0.05 * torch.eye(dim, dtype=torch.float64))[None]
    mm = moment_match(post, mean, cov)

    torch.manual_seed(seed)
    xs = torch.distributions.MultivariateNormal(mean[0], cov[0]).sample((100_000,))
    f_mean, f_var = post.predict(xs)
    fs = f_mean + f_var.sqrt() * torch.randn_like(f_mean)
    mc_mean, mc_cov = fs.mean(0), torch.cov(fs.T).reshape(outputs, outputs)
    mc_io = (xs - xs.mean(0)).T @ (fs - fs.mean(0)) / (xs.shape[0] - 1)
    # 2 % relative error, relative to the natural scale of each moment (its standard
    # deviations), since means and covariances near zero have no relative error of their own
    f_std = mc_cov.diagonal().sqrt()
    x_std = cov[0].diagonal().sqrt()
    assert torch.all((mm.mean[0] - mc_mean).abs() <= 0.02 * (mc_mean.abs() + f_std))
    assert torch.all(
        (mm.cov[0] - mc_cov).abs() <= 0.02 * (mc_cov.abs() + f_std[:, None] * f_std[None])
    )
    assert torch.all(
        (mm.input_cov[0] - mc_io).abs() <= 0.02 * (mc_io.abs() + x_std[:, None] * f_std[None])
    )


def test_zero_input_covariance_gives_the_deterministic_prediction() -> None:
    post = random_posterior(5, 3, 2)
    x = torch.randn(4, 3, dtype=torch.float64)
    mm = moment_match(post, x, torch.zeros(4, 3, 3, dtype=torch.float64))
    mean, var = post.predict(x)
    torch.testing.assert_close(mm.mean, mean)
    torch.testing.assert_close(mm.cov.diagonal(dim1=-2, dim2=-1), var, atol=1e-9, rtol=1e-7)
    torch.testing.assert_close(mm.input_cov, torch.zeros(4, 3, 2, dtype=torch.float64))


def test_moment_matching_is_differentiable() -> None:
    post = random_posterior(6, 2, 1)
    mean = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
    cov = (0.1 * torch.eye(2, dtype=torch.float64))[None].requires_grad_()
    moment_match(post, mean, cov).cov.sum().backward()
    assert mean.grad is not None and torch.isfinite(mean.grad).all()
    assert torch.autograd.gradcheck(
        lambda m: moment_match(post, m, cov.detach()).mean,
        (mean.detach().clone().requires_grad_(),),
    )


def test_near_duplicate_inducing_inputs_still_factorize_with_reported_jitter() -> None:
    x = torch.linspace(-2, 2, 50, dtype=torch.float64)[:, None]
    inducing = torch.cat([x[:10], x[:1] + 1e-10])  # a near-duplicate
    gp = SparseGP(inducing, 1, base_jitter=0.0)
    lml = gp.log_marginal_likelihood(x, torch.sin(x))
    assert torch.isfinite(lml) and gp.last_jitter > 0  # escalated from none
    default = SparseGP(inducing, 1)
    assert torch.isfinite(default.log_marginal_likelihood(x, torch.sin(x)))
    assert default.last_jitter >= 1e-6


def test_jitter_cholesky_reports_and_refuses() -> None:
    ok = jitter_cholesky(torch.eye(3, dtype=torch.float64))
    assert ok.jitter == 0.0
    singular = torch.ones(3, 3, dtype=torch.float64)
    assert jitter_cholesky(singular).jitter > 0
    with pytest.raises(ValueError, match="not positive definite"):
        jitter_cholesky(-torch.eye(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN/Inf"):
        jitter_cholesky(torch.full((2, 2), float("nan"), dtype=torch.float64))


def test_fitc_with_inducing_at_data_equals_exact_gp() -> None:
    """With Z = X, FITC is the exact GP: compare with the closed-form posterior and evidence."""
    g = torch.Generator().manual_seed(7)
    x = torch.randn(25, 2, generator=g, dtype=torch.float64)
    y = torch.sin(x[:, :1]) + 0.1 * torch.randn(25, 1, generator=g, dtype=torch.float64)
    gp = SparseGP(x.clone(), 1, noise=0.02)
    k = gp.kernel(x, x)[0]
    ky = k + 0.02 * torch.eye(25, dtype=torch.float64)
    exact = torch.distributions.MultivariateNormal(torch.zeros(25, dtype=torch.float64), ky)
    torch.testing.assert_close(
        gp.log_marginal_likelihood(x, y), exact.log_prob(y[:, 0]), rtol=1e-6, atol=1e-6
    )
    xs = torch.randn(5, 2, generator=g, dtype=torch.float64)
    ks = gp.kernel(xs, x)[0]
    mean, var = gp.posterior(x, y).predict(xs)
    torch.testing.assert_close(
        mean[:, 0], ks @ torch.linalg.solve(ky, y[:, 0]), rtol=1e-5, atol=1e-6
    )
    exact_var = gp.kernel.variance[0] - (ks * torch.linalg.solve(ky, ks.T).T).sum(-1)
    torch.testing.assert_close(var[:, 0], exact_var, rtol=1e-4, atol=1e-6)


def test_training_increases_the_evidence() -> None:
    g = torch.Generator().manual_seed(8)
    x = torch.rand(80, 1, generator=g, dtype=torch.float64) * 6 - 3
    y = torch.sin(2 * x) + 0.05 * torch.randn(80, 1, generator=g, dtype=torch.float64)
    gp = SparseGP(x[:12].clone(), 1, noise=0.5, lengthscale=3.0)
    losses = gp.fit(x, y, num_steps=40)
    assert losses[-1] < losses[0] - 0.5
    mean, _ = gp.posterior(x, y).predict(x)
    assert (mean - torch.sin(2 * x)).pow(2).mean().sqrt() < 0.1


def test_training_that_leaves_the_float_range_restarts_from_the_best_parameters() -> None:
    """Captured data (tests/data/gp_fit_leaves_float_range.npz): the standardized regressors
    ``(79, 14)``, output changes ``(79, 2)`` and initial inducing inputs of PILCO-PID's
    ``fit_dynamics`` on cartpole-lag, seed 1, second iteration, from a 2026-12-14 experiment
    with a wider start belief. A line search of a step the curbs made huge reaches
    lengthscales of e^-217, where the kernel matrices hold NaN; fit used to raise."""
    data = np.load(REPO / "tests" / "data" / "gp_fit_leaves_float_range.npz")
    x, y, z = (torch.as_tensor(data[k]) for k in ("x", "y", "inducing"))
    gp = SparseGP(z.clone(), 2, noise=0.1, lengthscale=1.0)
    with pytest.warns(RuntimeWarning, match="left the floating-point range"):
        losses = gp.fit(x, y, num_steps=100, snr_max=500.0, lengthscale_max=100.0)
    assert gp.fit_note is not None
    failed = [int(k) for k in re.findall(r"evaluation (\d+)", gp.fit_note)]
    assert failed and failed == sorted(failed) and failed[-1] < len(losses)
    # the budget, 125, which each optimizer's last line search may overrun by one (seen with
    # one thread: 126 evaluations)
    assert len(losses) <= 125 + 1 + len(failed)
    for k in failed:  # each restart re-evaluates the best parameters before it, then goes on
        assert losses[k] == pytest.approx(min(losses[:k]), rel=1e-12)
    assert min(losses[failed[-1] :]) <= min(losses[: failed[-1]])
    assert all(torch.isfinite(p).all() for p in gp.parameters())
    mean, var = gp.posterior(x, y).predict(x)
    assert torch.isfinite(mean).all() and (var > 0).all()


def test_training_refuses_a_first_evaluation_that_is_not_finite() -> None:
    x = torch.linspace(0, 1, 10, dtype=torch.float64)[:, None]
    y = torch.ones(10, 1, dtype=torch.float64)
    y[3] = math.nan
    with pytest.raises(FloatingPointError, match="first evaluation"):
        SparseGP(x[:4].clone(), 1).fit(x, y, num_steps=5)


def test_rescaled_posterior_predicts_in_the_new_units() -> None:
    rng = torch.Generator().manual_seed(0)
    p = GPPosterior(
        inducing=torch.randn(5, 3, generator=rng, dtype=torch.float64),
        beta=torch.randn(2, 5, generator=rng, dtype=torch.float64),
        precision=0.1 * torch.eye(5, dtype=torch.float64).expand(2, 5, 5),
        lengthscale=torch.rand(2, 3, generator=rng, dtype=torch.float64) + 0.5,
        variance=torch.tensor([1.0, 2.0], dtype=torch.float64),
        noise=torch.tensor([0.1, 0.2], dtype=torch.float64),
    )
    a, c = (
        torch.tensor([2.0, 0.5, 3.0], dtype=torch.float64),
        torch.tensor([4.0, 0.1], dtype=torch.float64),
    )
    x = torch.randn(7, 3, generator=rng, dtype=torch.float64)
    mean, var = p.predict(x)
    scaled_mean, scaled_var = p.rescaled(a, c).predict(x * a)
    torch.testing.assert_close(scaled_mean, mean * c)
    torch.testing.assert_close(scaled_var, var * c**2)
