"""DD-OPG's surrogate return model against brute force, the closed-form gradient of
Proposition 1 (eq. 145), and the limits the thesis states."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import norm

from policies.mlp_policy import MlpShape, actions, initial_parameters
from policies.surrogate import (
    lower_bound,
    surrogate_log_weights,
    trajectory_log_likelihood,
    weighted_estimate,
)

SHAPE = MlpShape(obs_dim=3, act_dim=2, hidden=(5, 4), action_low=(-1.0, -2.0), action_high=(1, 2))


def random_setup(seed: int, n: int = 4, t: int = 6, sigma: float = 0.8):
    """``n`` behaviour policies, one short trajectory each (actions near their own policy),
    padded by one masked step for the last one."""
    generator = torch.Generator().manual_seed(seed)
    params = torch.stack([initial_parameters(SHAPE, generator) for _ in range(n)])
    states = torch.randn(n, t, 3, generator=generator, dtype=torch.float64)
    own = actions(SHAPE, params, states)
    taken = own + 0.1 * torch.randn(n, t, 2, generator=generator, dtype=torch.float64)
    mask = torch.ones(n, t, dtype=torch.float64)
    mask[-1, -1] = 0.0
    returns = torch.randn(n, generator=generator, dtype=torch.float64) * 10
    return (
        params,
        states,
        taken,
        mask,
        returns,
        torch.tensor([sigma, 2 * sigma], dtype=torch.float64),
    )


def test_mlp_batched_equals_one_policy_at_a_time() -> None:
    params, states, *_ = random_setup(0)
    batched = actions(SHAPE, params, states)
    single = torch.stack([actions(SHAPE, params[j], states[j]) for j in range(len(params))])
    torch.testing.assert_close(batched, single, rtol=0, atol=1e-12)
    assert (batched[..., 1].abs() <= 2).all() and (batched[..., 0].abs() <= 1).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_surrogate_weights_equal_brute_force_eq_109(seed: int) -> None:
    params, states, taken, mask, _, sigma = random_setup(seed)
    n = len(params)
    target = initial_parameters(SHAPE, torch.Generator().manual_seed(100 + seed))
    behaviour = trajectory_log_likelihood(
        taken, actions(SHAPE, params, states.expand(n, *states.shape)), mask, sigma
    )
    log_w = surrogate_log_weights(
        trajectory_log_likelihood(taken, actions(SHAPE, target, states), mask, sigma), behaviour
    )

    def density(theta: torch.Tensor, i: int) -> float:
        """prod over real steps and action dimensions of the Gaussian pdf, in plain floats."""
        mu = actions(SHAPE, theta, states[i]).numpy()
        p = 1.0
        for t in range(states.shape[1]):
            if mask[i, t]:
                for d in range(2):
                    p *= norm.pdf(taken[i, t, d].item(), mu[t, d], sigma[d].item())
        return p

    brute = np.array(
        [density(target, i) / np.mean([density(params[j], i) for j in range(n)]) for i in range(n)]
    )
    np.testing.assert_allclose(log_w.exp().numpy(), brute, rtol=1e-10)


def test_gradient_of_weighted_estimate_equals_eq_145() -> None:
    params, states, taken, mask, returns, sigma = random_setup(3)
    n = len(params)
    with torch.no_grad():
        behaviour = trajectory_log_likelihood(
            taken, actions(SHAPE, params, states.expand(n, *states.shape)), mask, sigma
        )
    theta = (params[0] + 0.05 * torch.randn_like(params[0])).requires_grad_(True)

    def weights(p: torch.Tensor) -> torch.Tensor:
        target = trajectory_log_likelihood(taken, actions(SHAPE, p, states), mask, sigma)
        return surrogate_log_weights(target, behaviour).exp()

    estimate = weighted_estimate(weights(theta).log(), returns).expected_return
    (autograd,) = torch.autograd.grad(estimate, theta)
    w = weights(theta).detach()
    grad_w = torch.autograd.functional.jacobian(weights, theta.detach())  # (N, P)
    closed_form = (grad_w * (returns - estimate.detach())[:, None]).sum(0) / w.sum()
    torch.testing.assert_close(autograd, closed_form, rtol=1e-9, atol=1e-12)


def test_ess_is_n_for_identical_policies_and_one_for_a_dominant_trajectory() -> None:
    params, states, taken, mask, returns, sigma = random_setup(4)
    n = len(params)
    same = params[:1].expand(n, -1)
    behaviour = trajectory_log_likelihood(
        taken, actions(SHAPE, same, states.expand(n, *states.shape)), mask, sigma
    )
    target = trajectory_log_likelihood(taken, actions(SHAPE, params[0], states), mask, sigma)
    estimate = weighted_estimate(surrogate_log_weights(target, behaviour), returns)
    assert estimate.ess.item() == pytest.approx(n, rel=1e-12)
    assert estimate.expected_return.item() == pytest.approx(returns.mean().item(), rel=1e-12)

    dominant = weighted_estimate(torch.tensor([0.0, -800.0, -900.0, -1000.0]), returns)
    assert dominant.ess.item() == pytest.approx(1.0, rel=1e-12)
    assert dominant.expected_return.item() == pytest.approx(returns[0].item(), rel=1e-12)


def test_large_sigma_gives_the_mean_return() -> None:
    """Sec. 10.3: for Sigma -> infinity the surrogate is the average of all returns."""
    params, states, taken, mask, returns, _ = random_setup(5)
    n = len(params)
    target = initial_parameters(SHAPE, torch.Generator().manual_seed(7))
    for scale, tolerance in ((1e2, 1e-2), (1e4, 1e-6)):
        sigma = torch.tensor([scale, scale], dtype=torch.float64)
        behaviour = trajectory_log_likelihood(
            taken, actions(SHAPE, params, states.expand(n, *states.shape)), mask, sigma
        )
        log_w = surrogate_log_weights(
            trajectory_log_likelihood(taken, actions(SHAPE, target, states), mask, sigma),
            behaviour,
        )
        estimate = weighted_estimate(log_w, returns)
        assert estimate.expected_return.item() == pytest.approx(
            returns.mean().item(), abs=tolerance * returns.abs().max().item()
        )
        assert estimate.ess.item() == pytest.approx(n, rel=tolerance)


def test_lower_bound_penalizes_low_ess() -> None:
    returns = torch.tensor([10.0, -20.0, 5.0], dtype=torch.float64)
    uniform = weighted_estimate(torch.zeros(3, dtype=torch.float64), returns)
    peaked = weighted_estimate(torch.tensor([0.0, -50.0, -50.0], dtype=torch.float64), returns)
    gap_uniform = uniform.expected_return - lower_bound(uniform, returns, 0.05)
    gap_peaked = peaked.expected_return - lower_bound(peaked, returns, 0.05)
    assert gap_uniform.item() == pytest.approx(0.05 * 20 / 3**0.5)
    assert gap_peaked.item() == pytest.approx(0.05 * 20, rel=1e-9)
