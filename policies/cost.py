"""Closed-form Gaussian expectations the policy search needs: PILCO's saturating cost and
the moments of a command clipped to its limits.

References:
    Doerr (2021), eq. 55; Deisenroth and Rasmussen (2011), PILCO.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

_SQRT_2PI = math.sqrt(2 * math.pi)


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


def clip_moments(mean: Tensor, cov: Tensor, limit: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``clip(u, -limit, limit)`` for ``u ~ N(mean, cov)``: the plant's saturation.

    With ``u_i = m_i + s_i z``, ``clip(u_i) - m_i = s_i clip(z, a_i, b_i)`` for
    ``a_i = (-l_i - m_i) / s_i``, ``b_i = (l_i - m_i) / s_i``, whose moments are closed forms
    in the standard normal's ``Phi`` and ``phi``: the means and variances are exact. By
    Stein's lemma ``Cov(x, clip(u)) = Cov(x, u) C`` exactly for any ``x`` jointly Gaussian
    with ``u``, ``C = diag(P(|u_i| < l_i))``. Between two clipped commands the covariance is
    ``C_i Cov(u_i, u_j) C_j`` (exact when neither saturates, an approximation otherwise; the
    matrix stays positive semi-definite since ``Var(clip u_i) >= C_i^2 Var(u_i)``).

    Args:
        mean: ``(Du,)``.
        cov: ``(Du, Du)``.
        limit: ``(Du,)``.

    Returns:
        Mean ``(Du,)``, covariance ``(Du, Du)`` of the clipped command, and ``C`` ``(Du, Du)``.
    """
    var = torch.diagonal(cov)
    # a floor far below any command's resolution keeps a deterministic command finite
    sd = torch.sqrt(var.clamp_min(0.0) + (1e-12 * limit) ** 2)
    a, b = (-limit - mean) / sd, (limit - mean) / sd
    below, above = torch.special.ndtr(a), torch.special.ndtr(-b)
    pdf_a, pdf_b = torch.exp(-a * a / 2) / _SQRT_2PI, torch.exp(-b * b / 2) / _SQRT_2PI
    inside = 1 - below - above
    z_mean = a * below + b * above + pdf_a - pdf_b  # E[clip(z, a, b)]
    z_square = a * a * below + b * b * above + inside + a * pdf_a - b * pdf_b
    out_mean = mean + sd * z_mean
    out_var = sd * sd * (z_square - z_mean * z_mean).clamp_min(0.0)
    factor = torch.diag(inside)
    out_cov = factor @ cov @ factor
    out_cov = out_cov - torch.diag(out_cov.diagonal()) + torch.diag(out_var)
    return out_mean, out_cov, factor
