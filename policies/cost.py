"""PILCO's saturating cost and its closed-form Gaussian expectation.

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
