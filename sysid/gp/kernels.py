"""The squared-exponential kernel with automatic relevance determination (ARD)."""

from __future__ import annotations

import torch
from pyro.nn import PyroModule, PyroParam
from torch import Tensor
from torch.distributions import constraints


class SquaredExponential(PyroModule):
    r"""SE-ARD kernel, one set of hyperparameters per output.

    .. math::
        k_e(x, x') = \sigma_{f,e}^2 \exp\big(-\tfrac12 (x - x')^\top \Lambda_e^{-1} (x - x')\big),
        \quad \Lambda_e = \mathrm{diag}(l_{e,1}^2, \dots, l_{e,D}^2)

    References:
        Doerr (2021), eq. 75.

    Args:
        input_dim: ``D``.
        output_dim: ``E``.
        lengthscale: initial lengthscale (all dimensions and outputs).
        variance: initial signal variance ``sigma_f^2``.
    """

    lengthscale: Tensor
    """Lengthscales, shape ``(E, D)`` (a positive ``PyroParam``)."""
    variance: Tensor
    """Signal variances, shape ``(E,)`` (a positive ``PyroParam``)."""

    def __init__(
        self,
        input_dim: int,
        output_dim: int = 1,
        *,
        lengthscale: float = 1.0,
        variance: float = 1.0,
    ) -> None:
        super().__init__()
        self.input_dim, self.output_dim = input_dim, output_dim
        dtype = torch.float64  # GP algebra needs double precision
        self.lengthscale = PyroParam(  # type: ignore[assignment]
            torch.full((output_dim, input_dim), lengthscale, dtype=dtype), constraints.positive
        )
        self.variance = PyroParam(  # type: ignore[assignment]
            torch.full((output_dim,), variance, dtype=dtype), constraints.positive
        )

    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        """Covariance between ``x1`` of shape ``(..., N, D)`` and ``x2`` of shape ``(..., M, D)``.

        Returns:
            Shape ``(..., E, N, M)``.
        """
        if x1.shape[-1] != self.input_dim or x2.shape[-1] != self.input_dim:
            raise ValueError(
                f"inputs of shapes {tuple(x1.shape)}, {tuple(x2.shape)} "
                f"need last dim {self.input_dim}"
            )
        return se_covariance(x1, x2, self.lengthscale, self.variance)

    def diag(self, x: Tensor) -> Tensor:
        """Prior variances at ``x`` of shape ``(..., N, D)``; returns ``(..., E, N)``."""
        return self.variance[:, None].expand(*x.shape[:-2], self.output_dim, x.shape[-2])


def se_covariance(x1: Tensor, x2: Tensor, lengthscale: Tensor, variance: Tensor) -> Tensor:
    """SE-ARD covariance for given hyperparameters.

    Args:
        x1: shape ``(..., N, D)``.
        x2: shape ``(..., M, D)``.
        lengthscale: shape ``(E, D)``.
        variance: signal variances, shape ``(E,)``.

    Returns:
        Shape ``(..., E, N, M)``.
    """
    a = x1.unsqueeze(-3) / lengthscale[:, None, :]  # (..., E, N, D)
    b = x2.unsqueeze(-3) / lengthscale[:, None, :]
    sq = (a * a).sum(-1)[..., :, None] + (b * b).sum(-1)[..., None, :] - 2 * a @ b.transpose(-1, -2)
    return variance[:, None, None] * torch.exp(-0.5 * sq.clamp_min(0.0))
