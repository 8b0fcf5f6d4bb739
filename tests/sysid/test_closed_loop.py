"""The closed loop's pieces against closed forms and Monte Carlo: the clipped command's
moments, and a linear plant under a linear feedback, exact."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from sysid.closed_loop import LinearFeedback, bilinear_moments, clip_moments, closed_loop
from sysid.narx import GPNARX
from tests.gaussians import random_gaussian

F64 = torch.float64


def test_bilinear_moments_match_monte_carlo() -> None:
    """``E[pq]``, ``Cov(pq)`` and ``Cov(w, pq)`` of ``p = b . w + beta``, ``q = G w + g`` for
    two Gaussians of a batch: exact, so within 4 standard errors of 400,000 draws."""
    gen = torch.Generator().manual_seed(7)
    schedule = torch.randn(4, generator=gen, dtype=F64)
    beta = torch.tensor(0.3, dtype=F64)
    gain = torch.randn(2, 4, generator=gen, dtype=F64)
    offset = torch.randn(2, 2, generator=gen, dtype=F64)
    gaussians = [random_gaussian(seed, 4, 1.0) for seed in (5, 6)]
    mean, cov = (torch.stack(parts) for parts in zip(*gaussians, strict=True))
    pq_mean, pq_cov, cross = bilinear_moments(mean, cov, schedule, beta, gain, offset)
    n = 400_000
    rng = np.random.default_rng(8)
    for k in range(2):
        w = rng.multivariate_normal(mean[k].numpy(), cov[k].numpy(), size=n)
        pq = (w @ schedule.numpy() + 0.3)[:, None] * (w @ gain.numpy().T + offset[k].numpy())
        centred, w_centred = pq - pq.mean(0), w - w.mean(0)
        assert np.all(np.abs(pq.mean(0) - pq_mean[k].numpy()) < 4 * pq.std(0) / np.sqrt(n))
        # standard errors of the sample (cross-)covariances from their products' spread
        for sample, moment, left, right in ((np.cov(pq.T), pq_cov[k], centred, centred),
                                            ((w_centred.T @ centred) / n, cross[k], w_centred,
                                             centred)):  # fmt: skip
            products = left[:, :, None] * right[:, None, :]
            se = products.std(0) / np.sqrt(n)
            assert np.all(np.abs(sample - moment.numpy()) < 4 * se)


@pytest.mark.parametrize(
    ("scale", "between"), [(0.3, 0.01), (1.5, 0.05), (4.0, 0.2)]
)  # barely, partly and mostly saturated
def test_clip_moments_match_monte_carlo(scale: float, between: float) -> None:
    mean, cov = random_gaussian(3, 2, scale)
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
    mean, cov = random_gaussian(5, 2, 2.0)
    limit = torch.tensor([3.0, 2.0], dtype=torch.float64)
    mean.requires_grad_(True)
    cov.requires_grad_(True)
    torch.autograd.gradcheck(
        lambda m, s: clip_moments(m, (s + s.T) / 2, limit)[:2], (mean, cov), eps=1e-6, atol=1e-7
    )


def _one(step, feedback, start_mean, start_cov, steps, **options):  # type: ignore[no-untyped-def]
    """One loop through the batched :func:`closed_loop`: its fields without the leading K."""
    out = closed_loop(step, feedback, start_mean[None], start_cov[None], steps, **options)
    fields = {f: getattr(out, f)[0] for f in ("x_mean", "x_var", "u_mean", "u_var", "next_mean",
                                              "next_cov", "lost_from")}  # fmt: skip
    return SimpleNamespace(**fields)


def _linear_step(weights: torch.Tensor):  # type: ignore[no-untyped-def]
    """x_{t+1} = r @ weights: a linear model in gain form."""

    def step(mean: torch.Tensor, cov: torch.Tensor):  # type: ignore[no-untyped-def]
        return mean @ weights, weights.T @ cov @ weights, weights[None]

    return step


def test_a_linear_loop_with_measurement_noise_is_exact() -> None:
    """x_{t+1} = a x_t + b u_t + w_t, y_t = x_t + v_t, u_t = k y_t + k0: the mean follows
    the deterministic recursion and the variance var_{t+1} = (a + b k)^2 var_t
    + (b k)^2 R + Q; the first command is given."""
    a, b, k, k0, q, r = 0.9, 0.5, -0.6, 0.1, 0.01, 0.04
    feedback = LinearFeedback.static(torch.tensor([[k]], dtype=F64), torch.tensor([k0], dtype=F64))
    out = _one(
        _linear_step(torch.tensor([[a], [b]], dtype=F64)), feedback,
        torch.tensor([1.0], dtype=F64), torch.zeros(1, 1, dtype=F64), 8,
        history_y=1, history_u=1, feedback_noise=torch.tensor([q], dtype=F64),
        output_noise=torch.tensor([r], dtype=F64), given_commands=torch.zeros(1, 1, dtype=F64),
    )  # fmt: skip
    mean, var = [1.0, a], [0.0, q]
    for _ in range(7):
        mean.append((a + b * k) * mean[-1] + b * k0)
        var.append((a + b * k) ** 2 * var[-1] + (b * k) ** 2 * r + q)
    np.testing.assert_allclose(out.x_mean[:, 0], mean, rtol=1e-12)
    np.testing.assert_allclose(out.x_var[:, 0], var, rtol=1e-12)
    np.testing.assert_allclose(out.u_mean[1:, 0], k * np.array(mean[1:-1]) + k0, rtol=1e-12)
    np.testing.assert_allclose(out.u_var[1:, 0], k**2 * (np.array(var[1:-1]) + r), rtol=1e-12)
    # the joint of (x_{t+1}, u_t): Cov = b Var(u_t) + a Cov(x_t, u_t) with Cov(x_t, u_t) = k var_t
    cross = b * out.u_var[1:, 0] + a * k * torch.tensor(var[1:-1], dtype=F64)
    np.testing.assert_allclose(out.next_cov[1:, 0, 1], cross, rtol=1e-12)
    assert out.lost_from is None


def test_an_unstable_loop_is_reported_lost_not_nan() -> None:
    feedback = LinearFeedback.static(torch.tensor([[1.0]], dtype=F64), torch.zeros(1, dtype=F64))
    out = _one(
        _linear_step(torch.tensor([[1.5], [1.0]], dtype=F64)), feedback,
        torch.tensor([1.0], dtype=F64), torch.eye(1, dtype=F64), 200,
        history_y=1, history_u=1, feedback_noise=torch.tensor([0.1], dtype=F64),
        output_noise=torch.zeros(1, dtype=F64), max_var=1e6,
    )  # fmt: skip
    assert out.lost_from is not None and 5 < out.lost_from < 20
    assert torch.isinf(out.x_mean[out.lost_from + 1 :]).all()
    assert torch.isfinite(out.x_mean[: out.lost_from + 1]).all()
    with pytest.raises(ValueError, match="does not fit"):
        closed_loop(
            _linear_step(torch.tensor([[1.5], [1.0]], dtype=F64)), feedback,
            torch.zeros(2, dtype=F64), torch.eye(2, dtype=F64), 3, history_y=1, history_u=1,
            feedback_noise=torch.tensor([0.1], dtype=F64), output_noise=torch.zeros(1, dtype=F64),
        )  # fmt: skip


def test_a_covariance_moment_matching_cannot_factor_is_reported_lost() -> None:
    """Rounding in a long, diverging prediction can leave the state's covariance indefinite;
    moment matching then has no factor even with jitter. The loop is lost from that step
    (PILCO-PID's cost is 1 there) instead of raising: found on cartpole-latent, where the
    first iteration's prediction at zero gains ended in a ValueError."""
    g = torch.Generator().manual_seed(0)
    u = torch.randn(60, 1, generator=g, dtype=F64)
    y = torch.cumsum(0.1 * u, 0) + 0.01 * torch.randn(60, 1, generator=g, dtype=F64)
    model = GPNARX(1, 1, num_inducing=10, num_steps=3, seed=0)
    model.fit([(u, y)])
    feedback = LinearFeedback.static(torch.tensor([[-0.5]], dtype=F64), torch.zeros(1, dtype=F64))
    indefinite = torch.diag(torch.tensor([-1e3], dtype=F64))
    arguments = dict(history_y=1, history_u=1, feedback_noise=torch.tensor([1e-4], dtype=F64),
                     output_noise=torch.zeros(1, dtype=F64))  # fmt: skip
    out = _one(model.step(), feedback, torch.zeros(1, dtype=F64), indefinite, 10,
                      **arguments)  # type: ignore[arg-type]  # fmt: skip
    assert out.lost_from == 0
    assert torch.isinf(out.x_mean[1:]).all() and out.next_mean.shape == (10, 2)
    fine = _one(model.step(), feedback, torch.zeros(1, dtype=F64),
                       1e-4 * torch.eye(1, dtype=F64), 10, **arguments)  # type: ignore[arg-type]  # fmt: skip
    assert fine.lost_from is None and torch.isfinite(fine.x_mean).all()
    # in one batch, the lost loop leaves it and the other goes on as alone
    both = closed_loop(model.step(), feedback, torch.zeros(2, 1, dtype=F64),
                       torch.stack([indefinite, 1e-4 * torch.eye(1, dtype=F64)]), 10,
                       **arguments)  # type: ignore[arg-type]  # fmt: skip
    assert both.lost_from == (0, None) and torch.isinf(both.x_mean[0, 1:]).all()
    np.testing.assert_allclose(both.x_mean[1], fine.x_mean, rtol=1e-12)
    np.testing.assert_allclose(both.next_cov[1], fine.next_cov, rtol=1e-12)


def test_a_step_whose_own_moments_overflow_is_not_kept() -> None:
    """The overflow shows in step 0's own moments (a variance past the largest double): the
    loop is lost from step 0, so no inf reaches a cost, instead of from step 1 with step 0's
    inf moments kept."""
    feedback = LinearFeedback.static(torch.tensor([[0.0]], dtype=F64), torch.zeros(1, dtype=F64))
    out = _one(
        _linear_step(torch.tensor([[1e200], [0.0]], dtype=F64)), feedback,
        torch.tensor([1.0], dtype=F64), torch.eye(1, dtype=F64), 5,
        history_y=1, history_u=1, feedback_noise=torch.tensor([0.1], dtype=F64),
        output_noise=torch.zeros(1, dtype=F64),
    )  # fmt: skip
    assert out.lost_from == 0
    assert torch.isfinite(out.x_mean[0]).all() and torch.isinf(out.x_mean[1:]).all()
