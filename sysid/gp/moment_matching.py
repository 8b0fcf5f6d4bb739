"""Exact moment matching of a Gaussian input through SE-kernel GPs.

References:
    Quinonero-Candela, Girard & Rasmussen (2002); Deisenroth (2010);
    Doerr (2021), appendix B.2, eqs. 126-131.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sysid.gp.linalg import jitter_cholesky
from sysid.gp.sparse import GPPosterior


@dataclass(frozen=True)
class MomentMatch:
    """Moments of ``f(x)`` for ``x ~ N(mean, cov)``, latent (without observation noise)."""

    mean: Tensor
    """``E[f]``, shape ``(B, E)``."""
    cov: Tensor
    """``Cov[f]``, shape ``(B, E, E)``."""
    input_cov: Tensor
    """``Cov[x, f]``, shape ``(B, D, E)``."""
    input_gain: Tensor
    """``V`` with ``Cov[x, f] = Sigma V``, shape ``(B, D, E)``: the cross-covariance of any
    ``w`` jointly Gaussian with ``x`` is ``Cov[w, x] V`` (no inverse of ``Sigma`` needed)."""


def _factor(matrix: Tensor) -> Tensor:
    """Cholesky factor of symmetric positive definite ``(..., D, D)`` matrices; jitter only
    where rounding has made an input covariance slightly indefinite."""
    try:
        factor: Tensor = torch.linalg.cholesky(matrix)
    except RuntimeError:  # torch.linalg.LinAlgError
        factor = jitter_cholesky(matrix).factor
    return factor


class MomentMatcher:
    r"""Moment matching through one GP: :func:`moment_match` with what depends on the GP
    alone computed once (free simulation calls it once per time step, on tiny tensors, so
    the number of operations per call is what costs).

    With :math:`\nu_i = z_i - \mu`, :math:`\Lambda_e = \mathrm{diag}(l_e^2)`:

    .. math::
        q_{ei} = \sigma_{f,e}^2\, |\Sigma\Lambda_e^{-1} + I|^{-1/2}
                 \exp(-\tfrac12 \nu_i^\top (\Sigma + \Lambda_e)^{-1} \nu_i), \quad
        \mathbb{E}[f_e] = q_e^\top \beta_e,

        \mathrm{Cov}[x, f_e] = \Sigma (\Sigma + \Lambda_e)^{-1}
                               \textstyle\sum_i \beta_{ei} q_{ei} \nu_i,

        \mathbb{E}[f_a f_b] = \beta_a^\top Q_{ab} \beta_b, \quad
        Q_{abij} = \frac{k_a(z_i, \mu) k_b(z_j, \mu)}{\sqrt{|R_{ab}|}}
                   \exp(\tfrac12 \zeta_{ij}^\top R_{ab}^{-1}\Sigma\, \zeta_{ij}),

    with :math:`R_{ab} = \Sigma(\Lambda_a^{-1} + \Lambda_b^{-1}) + I`,
    :math:`\zeta_{ij} = \Lambda_a^{-1}\nu_i + \Lambda_b^{-1}\nu_j`, and the expected
    posterior variance :math:`\sigma_{f,a}^2 - \mathrm{tr}(A_a Q_{aa})` added on the diagonal.

    Only Cholesky factors are needed, also where :math:`\Sigma` is singular (known inputs
    in a window): with :math:`\Lambda_{ab} = (\Lambda_a^{-1} + \Lambda_b^{-1})^{-1}`,
    :math:`R_{ab}^{-1}\Sigma = \Sigma - \Sigma(\Sigma + \Lambda_{ab})^{-1}\Sigma` and
    :math:`|R_{ab}| = |\Sigma + \Lambda_{ab}| / |\Lambda_{ab}|`.

    Args:
        posterior: the GP predictor (differentiable: gradients reach its tensors).
    """

    def __init__(self, posterior: GPPosterior) -> None:
        self.posterior = posterior
        lam = posterior.lengthscale**2  # (E, D)
        self.inv_lam = 1 / lam
        lam_ab = 1 / (self.inv_lam[:, None] + self.inv_lam[None])  # (E, E, D)
        self.diag_lam, self.diag_lam_ab = torch.diag_embed(lam), torch.diag_embed(lam_ab)
        self.log_sf2 = posterior.variance.log()
        self.log_scale = self.log_sf2 + 0.5 * lam.log().sum(-1)  # (E,)
        self.half_log_lam_ab = 0.5 * lam_ab.log().sum(-1)  # (E, E)
        self.beta_b = posterior.beta[:, :, None]  # (E, P, 1)

    def __call__(self, mean: Tensor, cov: Tensor) -> MomentMatch:
        """Moments at inputs of mean ``(B, D)`` and covariance ``(B, D, D)``."""
        if mean.ndim != 2 or cov.shape != (*mean.shape, mean.shape[-1]):
            raise ValueError(
                f"mean {tuple(mean.shape)} and cov {tuple(cov.shape)} must be (B, D), (B, D, D)"
            )
        post, beta = self.posterior, self.posterior.beta
        nu = post.inducing - mean[:, None, :]  # (B, P, D)

        # mean and input-output covariance: w = L^-1 nu with L L^T = Sigma + Lambda_e
        chol = _factor(cov[:, None] + self.diag_lam)  # (B, E, D, D)
        w = torch.linalg.solve_triangular(chol, nu[:, None].mT, upper=False)  # (B, E, D, P)
        half_logdet = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # (B, E)
        log_q = (self.log_scale - half_logdet)[..., None] - 0.5 * (w * w).sum(-2)  # (B, E, P)
        bq = beta * log_q.exp()  # (B, E, P)
        out_mean = bq.sum(-1)  # (B, E)
        # (Sigma + Lambda)^-1 sum_i bq_i nu_i = L^-T (w bq)
        gain = torch.linalg.solve_triangular(chol.mT, w @ bq[..., None], upper=True)
        input_gain = gain.squeeze(-1).mT  # (B, D, E)

        # second moments: T_ab = R_ab^-1 Sigma, symmetric in (a, b) and as a matrix
        sigma = cov[:, None, None]  # (B, 1, 1, D, D)
        chol_ab = _factor(sigma + self.diag_lam_ab)  # (B, E, E, D, D)
        v = torch.linalg.solve_triangular(chol_ab, sigma.expand_as(chol_ab), upper=False)
        t = sigma - v.mT @ v
        half_logdet_r = chol_ab.diagonal(dim1=-2, dim2=-1).log().sum(-1) - self.half_log_lam_ab
        zeta = nu[:, None] * self.inv_lam[:, None, :]  # (B, E, P, D)
        log_k = self.log_sf2[:, None] - 0.5 * (nu[:, None] * zeta).sum(-1)  # (B, E, P)
        zeta_t = zeta[:, :, None] @ t  # (B, E, E, P, D): zeta_a T_ab
        cross = zeta_t @ zeta[:, None].mT  # (B, E, E, P, P): zeta_a,i T_ab zeta_b,j
        # with zeta_a,i T_ab zeta_a,i; the b-side term is its transpose in (a, b)
        own = log_k[:, :, None] + 0.5 * (zeta_t * zeta[:, :, None]).sum(-1)  # (B, E, E, P)
        log_qq = cross + own[..., :, None] + own.transpose(1, 2)[..., None, :]
        qq = (log_qq - half_logdet_r[..., None, None]).exp()  # (B, E, E, P, P)
        second = ((qq @ self.beta_b).squeeze(-1) * beta[:, None]).sum(-1)  # (B, E, E)
        diag_qq = qq.diagonal(dim1=1, dim2=2).movedim(-1, 1)  # (B, E, P, P)
        expected_var = post.variance - (post.precision * diag_qq).sum((-1, -2))
        out_cov = second - out_mean[:, :, None] * out_mean[:, None, :]
        out_cov = 0.5 * (out_cov + out_cov.mT) + torch.diag_embed(expected_var)
        return MomentMatch(
            mean=out_mean, cov=out_cov, input_cov=cov @ input_gain, input_gain=input_gain
        )


def moment_match(posterior: GPPosterior, mean: Tensor, cov: Tensor) -> MomentMatch:
    """Mean, covariance and input-output covariance of a GP at a Gaussian input
    (:class:`MomentMatcher`, which is faster for many calls through one GP).

    Args:
        posterior: the GP predictor.
        mean: input means, shape ``(B, D)``.
        cov: input covariances, shape ``(B, D, D)``; zero gives the deterministic prediction.

    Returns:
        The moments; differentiable with respect to all arguments.
    """
    return MomentMatcher(posterior)(mean, cov)
