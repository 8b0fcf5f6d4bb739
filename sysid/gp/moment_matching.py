"""Exact moment matching of a Gaussian input through SE-kernel GPs.

References:
    Quinonero-Candela, Girard & Rasmussen (2002); Deisenroth (2010);
    Doerr (2021), appendix B.2, eqs. 126-131.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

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


def moment_match(posterior: GPPosterior, mean: Tensor, cov: Tensor) -> MomentMatch:
    r"""Mean, covariance and input-output covariance of a GP at a Gaussian input.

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

    Args:
        posterior: the GP predictor.
        mean: input means, shape ``(B, D)``.
        cov: input covariances, shape ``(B, D, D)``; zero gives the deterministic prediction.

    Returns:
        The moments; differentiable with respect to all arguments.
    """
    if mean.ndim != 2 or cov.shape != (*mean.shape, mean.shape[-1]):
        raise ValueError(
            f"mean {tuple(mean.shape)} and cov {tuple(cov.shape)} must be (B, D), (B, D, D)"
        )
    z, beta, lengthscale, sf2 = (
        posterior.inducing,
        posterior.beta,
        posterior.lengthscale,
        posterior.variance,
    )
    num_out, dim = lengthscale.shape
    eye = torch.eye(dim, dtype=mean.dtype)
    nu = z[None, :, :] - mean[:, None, :]  # (B, P, D)
    lam = lengthscale**2  # (E, D)

    # mean and input-output covariance
    s_plus = cov[:, None] + torch.diag_embed(lam)[None]  # (B, E, D, D)
    sol = torch.linalg.solve(s_plus, nu[:, None].transpose(-1, -2)).transpose(
        -1, -2
    )  # (B, E, P, D)
    _, logdet_plus = torch.linalg.slogdet(s_plus)
    log_q = (
        sf2.log()[None, :, None]
        - 0.5 * (logdet_plus - lam.log().sum(-1)[None])[..., None]
        - 0.5 * (nu[:, None] * sol).sum(-1)
    )  # (B, E, P)
    bq = beta[None] * log_q.exp()  # (B, E, P)
    out_mean = bq.sum(-1)
    input_gain = (bq[..., None] * sol).sum(-2).transpose(-1, -2)  # (B, D, E)
    input_cov = cov @ input_gain

    # second moments
    inv_lam = 1 / lam  # (E, D)
    zeta = nu[:, None] * inv_lam[None, :, None, :]  # (B, E, P, D)
    log_k = sf2.log()[None, :, None] - 0.5 * (nu[:, None] * zeta).sum(-1)  # (B, E, P)
    r = cov[:, None, None] * (inv_lam[:, None, :] + inv_lam[None, :, :])[None, :, :, None, :] + eye
    t = torch.linalg.solve(r, cov[:, None, None].expand_as(r))  # R^{-1} Sigma, symmetric
    t = 0.5 * (t + t.transpose(-1, -2))
    _, logdet_r = torch.linalg.slogdet(r)  # (B, E, E)
    # quadratic forms in zeta_a T_ab zeta_b, as batched matmuls (einsum's path search
    # costs more than the arithmetic at these sizes, once per time step)
    zeta_a, zeta_b = zeta[:, :, None], zeta[:, None]  # (B, E, 1, P, D), (B, 1, E, P, D)
    ta = zeta_a @ t  # (B, E, E, P, D)
    own = (ta * zeta_a).sum(-1)  # (B, E, E, P)
    other = ((zeta_b @ t) * zeta_b).sum(-1)  # (B, E, E, P)
    cross = ta @ zeta_b.transpose(-1, -2)  # (B, E, E, P, P)
    log_qq = (
        log_k[:, :, None, :, None]
        + log_k[:, None, :, None, :]
        - 0.5 * logdet_r[..., None, None]
        + 0.5 * (own[..., :, None] + other[..., None, :] + 2 * cross)
    )  # (B, E, E, P, P)
    qq = log_qq.exp()
    second = ((qq @ beta[None, None, :, :, None]).squeeze(-1) * beta[None, :, None, :]).sum(-1)
    diag_qq = qq.diagonal(dim1=1, dim2=2).permute(0, 3, 1, 2)  # (B, E, P, P)
    expected_var = sf2[None] - (posterior.precision[None] * diag_qq).sum((-1, -2))
    out_cov = second - out_mean[:, :, None] * out_mean[:, None, :] + torch.diag_embed(expected_var)
    out_cov = 0.5 * (out_cov + out_cov.transpose(-1, -2))
    if num_out != out_mean.shape[-1]:  # pragma: no cover - shapes tie by construction
        raise ValueError("output dimension mismatch")
    return MomentMatch(mean=out_mean, cov=out_cov, input_cov=input_cov, input_gain=input_gain)
