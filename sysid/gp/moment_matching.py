r"""Exact moment matching of a Gaussian input through SE-kernel GPs.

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
:math:`\zeta_{ij} = \Lambda_a^{-1}\nu_i + \Lambda_b^{-1}\nu_j`, and the expected posterior
variance :math:`\sigma_{f,a}^2 - \mathrm{tr}(A_a Q_{aa})` added on the diagonal.

Only Cholesky factors are needed, also where :math:`\Sigma` is singular (known inputs in a
window): with :math:`\Lambda_{ab} = (\Lambda_a^{-1} + \Lambda_b^{-1})^{-1}`,
:math:`T_{ab} = R_{ab}^{-1}\Sigma = \Sigma - \Sigma(\Sigma + \Lambda_{ab})^{-1}\Sigma` and
:math:`|R_{ab}| = |\Sigma + \Lambda_{ab}| / |\Lambda_{ab}|`.

Free simulation calls this once per time step on tiny tensors, where the cost is the
number of operations, not arithmetic: what depends on the GP alone is computed once
(:class:`MomentMatcher`), and the gradient is the adjoint written out
(:class:`_Moments`, and :class:`_SingleMoments` for one input and one output), one
autograd node per call instead of about a hundred. ``tests/sysid/gp/test_moment_matching.py``
checks the moments against the textbook formulas to 1e-10 and the adjoint against autograd
through them to 1e-9.

References:
    Quinonero-Candela, Girard & Rasmussen (2002); Deisenroth (2010);
    Doerr (2021), appendix B.2, eqs. 126-131.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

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
    """Cholesky factor of symmetric positive definite ``(D, D)`` or ``(B, ..., D, D)``
    matrices; jitter only where rounding has made an input covariance slightly indefinite,
    and only on that input of the batch (each loop of a batched closed loop stays what it is
    alone)."""
    try:
        factor: Tensor = torch.linalg.cholesky(matrix)
    except RuntimeError:  # torch.linalg.LinAlgError
        if matrix.ndim == 2:
            return jitter_cholesky(matrix).factor
        factor = torch.stack([jitter_cholesky(one).factor for one in matrix])
    return factor


@dataclass(frozen=True)
class _Derived:
    """Functions of the lengthscales and variances, detached (the adjoint accounts for them)."""

    diag_lam: Tensor  # (E, D, D)
    diag_lam_ab: Tensor  # (E, E, D, D)
    log_sf2: Tensor  # (E,)
    log_scale: Tensor  # log sf2 + 0.5 sum log lam, (E,)
    half_log_lam_ab: Tensor  # (E, E)
    eye: Tensor  # (D, D)
    beta_outer_minus_precision: Tensor  # beta beta^T - A, (E, P, P)


class _Moments(torch.autograd.Function):
    """``apply(mean, cov, inducing, beta, precision, variance, lam, inv_lam, lam_ab,
    derived)``: the moments (mean, cov, input_cov, input_gain) and their adjoint."""

    @staticmethod
    def forward(
        ctx: Any,
        mean: Tensor,
        cov: Tensor,
        inducing: Tensor,
        beta: Tensor,
        precision: Tensor,
        variance: Tensor,
        lam: Tensor,
        inv_lam: Tensor,
        lam_ab: Tensor,
        derived: _Derived,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        nu = inducing - mean[:, None, :]  # (B, P, D)
        # mean and input-output covariance: w = L^-1 nu with L L^T = Sigma + Lambda_e
        chol = _factor(cov[:, None] + derived.diag_lam)  # (B, E, D, D)
        w = torch.linalg.solve_triangular(chol, nu[:, None].mT, upper=False)  # (B, E, D, P)
        half_logdet = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # (B, E)
        q = (
            (derived.log_scale - half_logdet)[..., None] - 0.5 * torch.linalg.vecdot(w, w, dim=-2)
        ).exp()
        bq = beta * q  # (B, E, P)
        out_mean = bq.sum(-1)  # (B, E)
        # (Sigma + Lambda)^-1 sum_i bq_i nu_i = L^-T (w bq)
        gain = torch.linalg.solve_triangular(chol.mT, w @ bq[..., None], upper=True)
        input_gain = gain.squeeze(-1).mT  # (B, D, E)

        # second moments, per output pair (a, b): T_ab = T_ba symmetric
        sigma = cov[:, None, None]  # (B, 1, 1, D, D)
        chol_ab = _factor(sigma + derived.diag_lam_ab)  # (B, E, E, D, D)
        v = torch.linalg.solve_triangular(chol_ab, sigma.expand_as(chol_ab), upper=False)
        t = sigma - v.mT @ v
        half_logdet_r = chol_ab.diagonal(dim1=-2, dim2=-1).log().sum(-1) - derived.half_log_lam_ab
        zeta = nu[:, None] * inv_lam[:, None, :]  # (B, E, P, D)
        log_k = derived.log_sf2[:, None] - 0.5 * torch.linalg.vecdot(nu[:, None], zeta)  # (B, E, P)
        zeta_t = zeta[:, :, None] @ t  # (B, E, E, P, D): zeta_a T_ab
        cross = zeta_t @ zeta[:, None].mT  # (B, E, E, P, P): zeta_a,i T_ab zeta_b,j
        # with zeta_a,i T_ab zeta_a,i; the b-side term is its transpose in (a, b)
        own = log_k[:, :, None] + 0.5 * torch.linalg.vecdot(
            zeta_t, zeta[:, :, None]
        )  # (B, E, E, P)
        log_qq = cross + own[..., :, None] + own.transpose(1, 2)[..., None, :]
        qq = (log_qq - half_logdet_r[..., None, None]).exp()  # (B, E, E, P, P)
        qq_beta = (qq @ beta[:, :, None]).squeeze(-1)  # (B, E, E, P): Q_ab beta_b
        second = (qq_beta * beta[:, None]).sum(-1)  # (B, E, E)
        diag_qq = qq.diagonal(dim1=1, dim2=2).movedim(-1, 1)  # (B, E, P, P)
        expected_var = variance - (precision * diag_qq).sum((-1, -2))
        out_cov = second - out_mean[:, :, None] * out_mean[:, None, :]
        out_cov = 0.5 * (out_cov + out_cov.mT) + torch.diag_embed(expected_var)
        ctx.save_for_backward(nu, cov, chol, w, q, bq, out_mean, input_gain, chol_ab, t,
                              zeta, zeta_t, qq, qq_beta, beta, precision, variance, lam,
                              inv_lam, lam_ab)  # fmt: skip
        return out_mean, out_cov, cov @ input_gain, input_gain

    @staticmethod
    def backward(
        ctx: Any, g_out_mean: Tensor, g_out_cov: Tensor, g_input_cov: Tensor, g_input_gain: Tensor
    ) -> tuple[Tensor | None, ...]:
        (nu, cov, chol, w, q, bq, out_mean, input_gain, chol_ab, t, zeta, zeta_t, qq, qq_beta,
         beta, precision, variance, lam, inv_lam, lam_ab) = ctx.saved_tensors  # fmt: skip
        # output covariance: sym(second - m m^T) + diag(expected variance)
        g_sym = 0.5 * (g_out_cov + g_out_cov.mT)  # (B, E, E)
        g_ev = g_out_cov.diagonal(dim1=-2, dim2=-1)  # (B, E)
        g_m = g_out_mean - 2 * (g_sym @ out_mean[..., None]).squeeze(-1)
        g_variance = g_ev.sum(0)
        diag_qq = qq.diagonal(dim1=1, dim2=2).movedim(-1, 1)
        g_precision = -(g_ev[..., None, None] * diag_qq).sum(0)
        # second_ab = beta_a^T Q_ab beta_b, and the expected variance's tr(A_a Q_aa)
        g_qq = g_sym[..., None, None] * (beta[:, None, :, None] * beta[None, :, None, :])
        g_qq.diagonal(dim1=1, dim2=2).sub_(g_ev[:, None, None, :] * precision.permute(1, 2, 0))
        g_beta = 2 * (g_sym[..., None] * qq_beta).sum((0, 2))  # Q_ab = Q_ba^T
        g_log_qq = g_qq * qq
        g_half_logdet_r = -g_log_qq.sum((-1, -2))  # (B, E, E)
        g_own = g_log_qq.sum(-1) + g_log_qq.sum(-2).transpose(1, 2)  # (B, E, E, P)
        g_log_k = g_own.sum(2)  # (B, E, P)
        g_zeta_t = 0.5 * g_own[..., None] * zeta[:, :, None] + g_log_qq @ zeta[:, None]
        g_zeta = (0.5 * g_own[..., None] * zeta_t + g_zeta_t @ t).sum(2) + (
            g_log_qq.mT @ zeta_t
        ).sum(1)  # (B, E, P, D)
        g_t = zeta[:, :, None].mT @ g_zeta_t  # (B, E, E, D, D)
        # log_k = log sf2 - 0.5 sum nu^2 / lam, zeta = nu / lam
        g_log_sf2 = g_log_k.sum((0, 2))
        g_nu = (g_zeta * inv_lam[:, None, :] - g_log_k[..., None] * zeta).sum(1)  # (B, P, D)
        g_inv_lam = ((g_zeta - 0.5 * g_log_k[..., None] * nu[:, None]) * nu[:, None]).sum((0, 2))
        # T = Sigma - Sigma S^-1 Sigma and 0.5 log|S|, S = Sigma + Lambda_ab
        g_t = 0.5 * (g_t + g_t.mT)
        s_inv = torch.cholesky_inverse(chol_ab)
        s_inv_sigma = s_inv @ cov[:, None, None]
        g_s = s_inv_sigma @ g_t @ s_inv_sigma.mT + 0.5 * g_half_logdet_r[..., None, None] * s_inv
        g_cov = (g_t - g_t @ s_inv_sigma.mT - s_inv_sigma @ g_t + g_s).sum((1, 2))  # (B, D, D)
        g_lam_ab = (
            g_s.diagonal(dim1=-2, dim2=-1).sum(0) - 0.5 * g_half_logdet_r.sum(0)[..., None] / lam_ab
        )

        # input-output covariance Sigma h with h = S^-1 nu^T bq, S = Sigma + Lambda_e
        g_cov = g_cov + g_input_cov @ input_gain.mT
        g_h = (g_input_gain + cov @ g_input_cov).mT[..., None]  # (B, E, D, 1)
        g_y = torch.cholesky_solve(g_h, chol)  # (B, E, D, 1)
        g_s1 = -g_y @ input_gain.mT[..., None, :]  # (B, E, D, D)
        g_nu = g_nu + (g_y.mT * bq[..., None]).sum(1)
        g_bq = g_m[..., None] + (nu[:, None] @ g_y).squeeze(-1)  # (B, E, P)
        g_beta = g_beta + (g_bq * q).sum(0)
        g_log_q = g_bq * bq
        # log q = log sf2 + 0.5 sum log lam - 0.5 log|S| - 0.5 nu^T S^-1 nu
        g_scale = g_log_q.sum((0, 2))
        sol = torch.linalg.solve_triangular(chol.mT, w, upper=True)  # S^-1 nu^T, (B, E, D, P)
        g_nu = g_nu - (g_log_q[:, :, None, :] * sol).sum(1).mT
        g_s1 = g_s1 + 0.5 * (sol * g_log_q[:, :, None, :]) @ sol.mT
        g_s1 = g_s1 - 0.5 * g_log_q.sum(-1)[..., None, None] * torch.cholesky_inverse(chol)
        g_cov = g_cov + g_s1.sum(1)
        g_lam = g_s1.diagonal(dim1=-2, dim2=-1).sum(0) + 0.5 * g_scale[:, None] / lam
        g_variance = g_variance + (g_log_sf2 + g_scale) / variance
        g_cov = 0.5 * (g_cov + g_cov.mT)  # Sigma is symmetric: the symmetric part counts
        return (-g_nu.sum(1), g_cov, g_nu.sum(0), g_beta, g_precision, g_variance, g_lam,
                g_inv_lam, g_lam_ab, None)  # fmt: skip


class _SingleMoments(torch.autograd.Function):
    """:class:`_Moments` for one input (``B = 1``) and one output (``E = 1``), as free
    simulation and policy search of single-output systems call it: the same formulas on
    matrices instead of broadcast batches, and the adjoint shortened by the symmetries of
    a single output (``Q`` symmetric, ``Lambda_ab = Lambda / 2``)."""

    @staticmethod
    def forward(
        ctx: Any,
        mean: Tensor,
        cov: Tensor,
        inducing: Tensor,
        beta: Tensor,
        precision: Tensor,
        variance: Tensor,
        lam: Tensor,
        inv_lam: Tensor,
        lam_ab: Tensor,
        derived: _Derived,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        sigma, b = cov[0], beta[0]  # (D, D), (P,)
        nu = inducing - mean  # (P, D)
        # explicit inverse factors: one solve each, then only products (cheaper than solves)
        chol = _factor(sigma + derived.diag_lam[0])
        chol_inv = torch.linalg.solve_triangular(chol, derived.eye, upper=False)
        w = chol_inv @ nu.T  # (D, P)
        log_scale = derived.log_scale - chol.diagonal().log().sum()
        q = (log_scale - 0.5 * torch.linalg.vecdot(w, w, dim=0)).exp()  # (P,)
        bq = b * q
        out_mean = bq.sum()
        gain = chol_inv.T @ (w @ bq[:, None])  # (D, 1)
        chol_ab = _factor(sigma + derived.diag_lam_ab[0, 0])
        chol_ab_inv = torch.linalg.solve_triangular(chol_ab, derived.eye, upper=False)
        v = chol_ab_inv @ sigma
        t = sigma - v.T @ v
        zeta = nu * inv_lam  # (P, D)
        zeta_t = zeta @ t
        own = 0.5 * (torch.linalg.vecdot(zeta_t, zeta) - torch.linalg.vecdot(nu, zeta))
        half_logdet_r = chol_ab.diagonal().log().sum() - derived.half_log_lam_ab[0]
        own = own + (derived.log_sf2 - 0.5 * half_logdet_r)  # own_i + own_j: once each
        qq = torch.addmm(own[:, None] + own[None, :], zeta_t, zeta.T).exp()  # (P, P)
        qq_beta = qq @ b
        expected_var = variance - torch.dot(precision[0].reshape(-1), qq.reshape(-1))
        out_var = torch.dot(b, qq_beta) - out_mean * out_mean + expected_var
        ctx.save_for_backward(nu, sigma, chol_inv, w, q, bq, out_mean, gain, chol_ab_inv, zeta,
                              zeta_t, qq, qq_beta, variance, lam, inv_lam, lam_ab,
                              derived.beta_outer_minus_precision)  # fmt: skip
        return out_mean.view(1, 1), out_var.view(1, 1, 1), (sigma @ gain)[None], gain[None]

    @staticmethod
    def backward(
        ctx: Any, g_out_mean: Tensor, g_out_var: Tensor, g_input_cov: Tensor, g_input_gain: Tensor
    ) -> tuple[Tensor | None, ...]:
        (nu, sigma, chol_inv, w, q, bq, out_mean, gain, chol_ab_inv, zeta, zeta_t, qq, qq_beta,
         variance, lam, inv_lam, lam_ab, second_weight) = ctx.saved_tensors  # fmt: skip
        g_var = g_out_var.reshape(1)
        g_m = g_out_mean.reshape(1) - 2 * g_var * out_mean
        g_precision = -g_var * qq[None]
        g_beta = 2 * g_var * qq_beta
        # Q's adjoint through second moment and expected variance, then through its exponent
        g_log_qq = g_var * second_weight[0] * qq  # symmetric
        g_half_logdet_r = -g_log_qq.sum()
        g_own = 2 * g_log_qq.sum(1)  # (P,)
        # exponent: zeta T zeta^T + own_i + own_j, own carrying 0.5 zeta_i T zeta_i
        m = g_log_qq
        m.diagonal().add_(0.5 * g_own)
        g_zeta = 2 * (m @ zeta_t)
        g_t = zeta.T @ (m @ zeta)
        g_log_sf2 = g_own.sum()
        g_nu = g_zeta * inv_lam - g_own[:, None] * zeta
        g_inv_lam = (g_zeta * nu - 0.5 * g_own[:, None] * nu * nu).sum(0, keepdim=True)
        # T = Sigma - Sigma S^-1 Sigma and 0.5 log|S|, S = Sigma + Lambda / 2
        s_inv = chol_ab_inv.T @ chol_ab_inv
        s_inv_sigma = s_inv @ sigma
        g_s = s_inv_sigma @ g_t @ s_inv_sigma.T + 0.5 * g_half_logdet_r * s_inv
        g_cov = g_t - g_t @ s_inv_sigma.T - s_inv_sigma @ g_t + g_s
        g_lam_ab = g_s.diagonal() - 0.5 * g_half_logdet_r / lam_ab.view(-1)
        # input-output covariance Sigma h with h = S^-1 nu^T bq, S = Sigma + Lambda
        g_cov = g_cov + g_input_cov[0] @ gain.T
        s1_inv = chol_inv.T @ chol_inv
        g_y = s1_inv @ (g_input_gain[0] + sigma @ g_input_cov[0])  # (D, 1)
        g_s1 = -g_y @ gain.T
        g_bq = g_m + (nu @ g_y).squeeze(-1)  # (P,)
        g_beta = g_beta + g_bq * q
        g_log_q = g_bq * bq
        g_scale = g_log_q.sum()
        sol = chol_inv.T @ w  # S^-1 nu^T, (D, P)
        weighted = sol * g_log_q
        g_nu = g_nu + bq[:, None] * g_y.T - weighted.T
        g_s1 = g_s1 + 0.5 * (weighted @ sol.T - g_scale * s1_inv)
        g_cov = g_cov + g_s1
        g_lam = g_s1.diagonal() + 0.5 * g_scale / lam[0]
        g_variance = g_var + (g_log_sf2 + g_scale) / variance
        return (-g_nu.sum(0, keepdim=True), (0.5 * (g_cov + g_cov.T))[None], g_nu,
                g_beta[None], g_precision, g_variance, g_lam[None], g_inv_lam,
                g_lam_ab.view(1, 1, -1), None)  # fmt: skip


class MomentMatcher:
    """Moment matching through one GP (module docstring), for many calls.

    Args:
        posterior: the GP predictor (differentiable: gradients reach its tensors).
    """

    def __init__(self, posterior: GPPosterior) -> None:
        self.posterior = posterior
        self.lam = posterior.lengthscale**2  # (E, D)
        self.inv_lam = 1 / self.lam
        self.lam_ab = 1 / (self.inv_lam[:, None] + self.inv_lam[None])  # (E, E, D)
        with torch.no_grad():
            log_sf2 = posterior.variance.log()
            self.derived = _Derived(
                diag_lam=torch.diag_embed(self.lam),
                diag_lam_ab=torch.diag_embed(self.lam_ab),
                log_sf2=log_sf2,
                log_scale=log_sf2 + 0.5 * self.lam.log().sum(-1),
                half_log_lam_ab=0.5 * self.lam_ab.log().sum(-1),
                eye=torch.eye(self.lam.shape[-1], dtype=self.lam.dtype, device=self.lam.device),
                beta_outer_minus_precision=posterior.beta[:, :, None] * posterior.beta[:, None, :]
                - posterior.precision,
            )

    def __call__(self, mean: Tensor, cov: Tensor) -> MomentMatch:
        """Moments at inputs of mean ``(B, D)`` and symmetric covariance ``(B, D, D)``."""
        if mean.ndim != 2 or cov.shape != (*mean.shape, mean.shape[-1]):
            raise ValueError(
                f"mean {tuple(mean.shape)} and cov {tuple(cov.shape)} must be (B, D), (B, D, D)"
            )
        post = self.posterior
        single = mean.shape[0] == 1 and post.beta.shape[0] == 1
        moments = _SingleMoments if single else _Moments
        out_mean, out_cov, input_cov, input_gain = moments.apply(  # type: ignore[no-untyped-call]
            mean, cov, post.inducing, post.beta, post.precision, post.variance, self.lam,
            self.inv_lam, self.lam_ab, self.derived,
        )  # fmt: skip
        return MomentMatch(mean=out_mean, cov=out_cov, input_cov=input_cov, input_gain=input_gain)


def moment_match(posterior: GPPosterior, mean: Tensor, cov: Tensor) -> MomentMatch:
    """Mean, covariance and input-output covariance of a GP at a Gaussian input
    (:class:`MomentMatcher` for many calls through one GP).

    Args:
        posterior: the GP predictor.
        mean: input means, shape ``(B, D)``.
        cov: input covariances, shape ``(B, D, D)``, symmetric; zero gives the deterministic
            prediction.

    Returns:
        The moments; differentiable with respect to all arguments.
    """
    return MomentMatcher(posterior)(mean, cov)
