"""Closed-form Gaussian expectations the policy search needs: PILCO's saturating cost and
the sine squashing that keeps commands inside their limits.

References:
    Doerr (2021), eq. 55; Deisenroth and Rasmussen (2011), PILCO.
"""

from __future__ import annotations

import torch
from torch import Tensor


def saturating_cost(z: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """``1 - exp(-(z - target)^T W (z - target) / 2)`` at deterministic ``z`` ``(..., D)``."""
    d = z - target
    quad = (d @ weight * d).sum(-1)
    cost: Tensor = 1 - torch.exp(-quad / 2)
    return cost


def expected_saturating_cost(mean: Tensor, cov: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """``E[1 - exp(-(z - t)^T W (z - t) / 2)]`` for ``z ~ N(mean, cov)``.

    .. math::
        1 - |I + \\Sigma W|^{-1/2} \\exp(-\\tfrac12 (\\mu - t)^T W (I + \\Sigma W)^{-1}
        (\\mu - t))

    Args:
        mean: ``(..., D)``.
        cov: ``(..., D, D)``.
        target: ``(D,)`` or ``(..., D)``.
        weight: ``W``, symmetric positive semi-definite ``(D, D)``.

    Returns:
        Shape ``(...)``, differentiable in every argument.
    """
    eye = torch.eye(mean.shape[-1], dtype=mean.dtype)
    # (I + S W)^{-1}: W (I + S W)^{-1} = (W^{-1} + S)^{-1} without inverting a singular W
    a = eye + cov @ weight
    d = (mean - target)[..., None]
    solved = torch.linalg.solve(a.transpose(-1, -2), weight @ d)  # (I + W S)^{-1} W d
    quad = (d.transpose(-1, -2) @ solved)[..., 0, 0]
    cost: Tensor = 1 - torch.exp(-quad / 2) / torch.sqrt(torch.linalg.det(a))
    return cost


def squash_moments(mean: Tensor, cov: Tensor, limit: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``limit * sin(u / limit)`` for ``u ~ N(mean, cov)`` (PILCO's gSin).

    The sine keeps commands in ``[-limit, limit]`` and is close to the identity for
    ``|u| << limit``; its Gaussian moments are exact.

    Args:
        mean: ``(Du,)``.
        cov: ``(Du, Du)``.
        limit: ``(Du,)``.

    Returns:
        Mean ``(Du,)``, covariance ``(Du, Du)`` of the squashed command, and the expected
        Jacobian ``C = E[d squashed / d u]`` ``(Du, Du)``: the cross-covariance of any
        ``x`` jointly Gaussian with ``u`` and the squashed command is ``Cov(x, u) C``.
    """
    m = mean / limit
    s = cov / (limit[:, None] * limit[None, :])
    var = torch.diagonal(s)
    decay = torch.exp(-var / 2)
    out_mean = limit * decay * torch.sin(m)
    # E[sin a sin b] = (E cos(a - b) - E cos(a + b)) / 2 for jointly Gaussian a, b
    vi, vj = var[:, None], var[None, :]
    lq = torch.exp(-(vi + vj - 2 * s) / 2) * torch.cos(m[:, None] - m[None, :])
    lp = torch.exp(-(vi + vj + 2 * s) / 2) * torch.cos(m[:, None] + m[None, :])
    second = (lq - lp) / 2
    out_cov = limit[:, None] * limit[None, :] * second - out_mean[:, None] * out_mean[None, :]
    # Cov(u_i, limit_j sin(u_j/limit_j)) = cov_ij * decay_j cos(m_j) (Stein's lemma)
    factor = torch.diag(decay * torch.cos(m))
    return out_mean, out_cov, factor
