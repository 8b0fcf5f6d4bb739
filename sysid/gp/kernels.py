"""The squared-exponential kernel with automatic relevance determination (ARD)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from pyro.nn import PyroParam
from torch import Tensor
from torch.distributions import constraints

from sysid.gp.local_params import LocalParamModule

CrossCovariance = Callable[[Tensor], tuple[Tensor, Tensor]]
"""``x (N, D) -> (k(x, inducing) (E, N, P), k(x, x) (E, N))``."""


class SquaredExponential(LocalParamModule):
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

    def paired(self, x1: Tensor, x2: Tensor) -> Tensor:
        """Covariance of each output between its own point sets.

        Args:
            x1: shape ``(..., E, N, D)``.
            x2: shape ``(..., E, M, D)``.

        Returns:
            Shape ``(..., E, N, M)``.
        """
        scale = self.lengthscale[:, None, :]
        return _se_scaled(x1 / scale, x2 / scale, self.variance)

    def cross_to(self, inducing: Tensor) -> CrossCovariance:
        """``x -> (k_e(x, inducing_e), k_e(x, x))`` for many calls with the same inducing inputs.

        Args:
            inducing: per output its own points, shape ``(E, P, D)``.

        Returns:
            A function of ``x`` with shape ``(N, D)`` giving ``(E, N, P)`` and ``(E, N)``.
        """
        inv_l = self.lengthscale.reciprocal()[:, None, :]  # (E, 1, D)
        b = inducing * inv_l
        b_t = b.transpose(-1, -2)
        # log k = log s^2 - |a|^2/2 - |b|^2/2 + a.b, with the x-free part computed once
        log_variance = self.variance.log()[:, None, None]
        offset = log_variance - 0.5 * (b * b).sum(-1)[:, None, :]
        variance = self.variance[:, None]

        def cross(x: Tensor) -> tuple[Tensor, Tensor]:
            a = x * inv_l  # (E, N, D)
            log_k = torch.baddbmm(offset - 0.5 * (a * a).sum(-1, keepdim=True), a, b_t)
            return log_k.clamp_max(log_variance).exp(), variance.expand(-1, x.shape[0])

        return cross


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
    scale = lengthscale[:, None, :]
    return _se_scaled(x1.unsqueeze(-3) / scale, x2.unsqueeze(-3) / scale, variance)


def _se_scaled(a: Tensor, b: Tensor, variance: Tensor) -> Tensor:
    """SE covariance of lengthscale-scaled inputs ``(..., E, N, D)``, ``(..., E, M, D)``."""
    sq = (a * a).sum(-1)[..., :, None] + (b * b).sum(-1)[..., None, :] - 2 * a @ b.transpose(-1, -2)
    return variance[:, None, None] * torch.exp(-0.5 * sq.clamp_min(0.0))


class Linear(LocalParamModule):
    r"""Linear kernel with one weight per input dimension and output.

    .. math::
        k_e(x, x') = \sum_i w_{e,i}\, x_i x'_i

    A GP with this kernel is Bayesian linear regression; with it a GP state-space model is a
    linear-Gaussian one, which is how the PR-SSM sampler is checked against a Kalman filter.

    Args:
        input_dim: ``D``.
        output_dim: ``E``.
        weight: initial weight ``w`` (all dimensions and outputs).
    """

    weight: Tensor
    """Weights, shape ``(E, D)`` (a positive ``PyroParam``)."""

    def __init__(self, input_dim: int, output_dim: int = 1, *, weight: float = 1.0) -> None:
        super().__init__()
        self.input_dim, self.output_dim = input_dim, output_dim
        self.weight = PyroParam(  # type: ignore[assignment]
            torch.full((output_dim, input_dim), weight, dtype=torch.float64), constraints.positive
        )

    def paired(self, x1: Tensor, x2: Tensor) -> Tensor:
        """As :meth:`SquaredExponential.paired`: ``(..., E, N, D), (..., E, M, D)`` to
        ``(..., E, N, M)``."""
        return (x1 * self.weight[:, None, :]) @ x2.transpose(-1, -2)

    def cross_to(self, inducing: Tensor) -> CrossCovariance:
        """As :meth:`SquaredExponential.cross_to`."""
        w = self.weight[:, None, :]
        scaled_t = (inducing * w).transpose(-1, -2)  # (E, D, P)

        def cross(x: Tensor) -> tuple[Tensor, Tensor]:
            return x @ scaled_t, (x * x * w).sum(-1)

        return cross
