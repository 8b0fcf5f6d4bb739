"""DD-OPG's surrogate return model (thesis Sec. 10.2-10.3): deterministic rollouts compared
under the Gaussian evaluation policy N(a | mu_theta(s), Sigma) (eq. 107), surrogate weights
against the empirical mixture of the behaviour policies (eq. 109), the self-normalized
estimate (eq. 108), its effective sample size (eq. 111) and the lower-bound penalty (eq. 114).

Everything is in log space (trajectory likelihoods are products over up to 1000 steps) and
vectorized over trajectories and time. Trajectories of different lengths are padded; ``mask``
marks the real steps. ``N`` trajectories, ``T`` padded steps, ``J`` policies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


def trajectory_log_likelihood(
    actions: Tensor, means: Tensor, mask: Tensor, sigma: Tensor
) -> Tensor:
    """log prod_t N(a_t | mu(s_t), diag(sigma^2)) of each trajectory.

    Args:
        actions: taken actions, shape ``(N, T, Du)``.
        means: evaluation-policy means at the same states, shape ``(..., N, T, Du)``.
        mask: real (not padded) steps, shape ``(N, T)``.
        sigma: evaluation standard deviation per action dimension, shape ``(Du,)``.

    Returns:
        Log likelihoods, shape ``(..., N)``.
    """
    z = (actions - means) / sigma
    per_step = (
        -0.5 * (z**2).sum(-1) - torch.log(sigma).sum() - 0.5 * len(sigma) * math.log(2 * math.pi)
    )
    return (per_step * mask).sum(-1)


def surrogate_log_weights(target: Tensor, behaviour: Tensor) -> Tensor:
    """log of eq. 109: the target likelihood over the mean of the behaviour likelihoods.

    Args:
        target: log likelihood of each trajectory under the evaluated policy, shape ``(N,)``.
        behaviour: ``behaviour[j, i]`` is the log likelihood of trajectory ``i`` under
            behaviour policy ``j``, shape ``(J, N)``.

    Returns:
        Log surrogate weights, shape ``(N,)``.
    """
    mixture = torch.logsumexp(behaviour, dim=0) - math.log(behaviour.shape[0])
    return target - mixture


@dataclass(frozen=True)
class SurrogateEstimate:
    """The surrogate model at one policy."""

    expected_return: Tensor
    """Self-normalized estimate (eq. 108 with Z = sum of the weights), scalar."""
    ess: Tensor
    """Effective sample size of the normalized weights (eq. 111), scalar in [1, N]."""
    weights: Tensor
    """Normalized weights, shape ``(N,)``."""


def weighted_estimate(log_weights: Tensor, returns: Tensor) -> SurrogateEstimate:
    """Eq. 108 and 111 from log surrogate weights ``(N,)`` and returns ``(N,)``."""
    weights = torch.softmax(log_weights, dim=0)
    return SurrogateEstimate(
        expected_return=(weights * returns).sum(),
        ess=1.0 / (weights**2).sum(),
        weights=weights,
    )


def lower_bound(estimate: SurrogateEstimate, returns: Tensor, penalty: float) -> Tensor:
    """The penalized objective J - gamma ||R||_inf sqrt(1 / ESS) (eq. 112-114)."""
    return estimate.expected_return - penalty * returns.abs().max() * estimate.ess.rsqrt()
