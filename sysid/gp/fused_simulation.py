r"""Free simulation of one SE-kernel GP output by moment matching, fused into compiled loops.

MSGP's trajectory loss and GP-NARX's free simulation of a single-output system run one
moment-matching step per time step on a window of ``D = L_y + L_u D_u`` regressors and
``P`` inducing inputs. Under torch every step costs some hundred tensor operations of a
few microseconds each, which is most of the time (docs/benchmarks.md, Measured: speed). Here the
whole trajectory is one autograd node: the forward pass is a compiled loop (numba) over
the time steps, and the backward pass walks the same steps in reverse with the adjoint of
the moments (:class:`sysid.gp.moment_matching._SingleMoments`, line by line) and of the
window shift. What the backward needs of a step is recomputed from the saved window belief
(``(T, D)`` means and ``(T, D, D)`` covariances), so memory stays linear in ``T``.

It computes :func:`sysid.simulate.free_simulation` with :func:`sysid.narx.gp_step` (no
linear part): ``tests/sysid/gp/test_fused_simulation.py`` checks values and gradients
against it to 1e-10 at float64.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sysid.fast_exp import exp_in_place
from sysid.gp.sparse import GPPosterior
from sysid.simulate import Predictive

Array = NDArray[np.float64]
Saved = tuple[Any, ...]
"""What :func:`_moments` keeps for its adjoint."""

_compiled = numba.njit(cache=True, error_model="numpy")


@_compiled
def _cholesky(matrix: Array) -> tuple[Array, bool]:
    """Lower factor of a symmetric matrix, and whether it is positive definite."""
    n = matrix.shape[0]
    factor = np.zeros_like(matrix)
    for j in range(n):
        pivot = matrix[j, j] - np.dot(factor[j, :j], factor[j, :j])
        if not pivot > 0.0:
            return factor, False
        root = np.sqrt(pivot)
        factor[j, j] = root
        for i in range(j + 1, n):
            factor[i, j] = (matrix[i, j] - np.dot(factor[i, :j], factor[j, :j])) / root
    return factor, True


@_compiled
def _jitter_cholesky(matrix: Array) -> Array:
    """:func:`sysid.gp.linalg.jitter_cholesky`'s escalation (relative 1e-9 up to 1e-1)."""
    factor, ok = _cholesky(matrix)
    if ok:
        return factor
    scale = max(abs(float(np.mean(np.diag(matrix)))), 1e-300)
    jitter = 1e-9
    while jitter <= 1e-1 * (1 + 1e-12):
        factor, ok = _cholesky(matrix + (jitter * scale) * np.eye(matrix.shape[0]))
        if ok:
            return factor
        jitter *= 10.0
    raise ValueError("a window covariance is not positive definite even with jitter 0.1")


@_compiled
def _lower_inverse(factor: Array) -> Array:
    n = factor.shape[0]
    inverse = np.zeros_like(factor)
    for j in range(n):
        inverse[j, j] = 1.0 / factor[j, j]
        for i in range(j + 1, n):
            total = 0.0
            for k in range(j, i):
                total += factor[i, k] * inverse[k, j]
            inverse[i, j] = -total / factor[i, i]
    return inverse


@_compiled
def _moments(
    mean: Array, cov: Array, inducing: Array, beta: Array, precision: Array,
    variance: float, lam: Array,
) -> Saved:  # fmt: skip
    """Moments of the GP at ``N(mean, cov)``: output mean and variance, ``Cov[x, f]``, and
    what the adjoint needs (the names of ``_SingleMoments.forward``)."""
    log_sf2 = np.log(variance)
    inv_lam, lam_ab = 1.0 / lam, 0.5 * lam
    nu = inducing - mean  # (P, D)
    chol_inv = _lower_inverse(_jitter_cholesky(cov + np.diag(lam)))
    w = chol_inv @ nu.T  # (D, P)
    log_scale = log_sf2 + 0.5 * np.sum(np.log(lam)) + np.sum(np.log(np.diag(chol_inv)))
    q = np.exp(log_scale - 0.5 * np.sum(w * w, axis=0))  # (P,)
    bq = beta * q
    out_mean = np.sum(bq)
    gain = chol_inv.T @ (w @ bq)  # (D,)
    chol_ab_inv = _lower_inverse(_jitter_cholesky(cov + np.diag(lam_ab)))
    v = chol_ab_inv @ cov
    t = cov - v.T @ v
    zeta = nu * inv_lam  # (P, D)
    zeta_t = zeta @ t
    half_logdet_r = -np.sum(np.log(np.diag(chol_ab_inv))) - 0.5 * np.sum(np.log(lam_ab))
    own = 0.5 * (np.sum(zeta_t * zeta, axis=1) - np.sum(nu * zeta, axis=1))
    own += log_sf2 - 0.5 * half_logdet_r
    qq = zeta_t @ zeta.T  # (P, P), then exp(. + own_i + own_j)
    inducing_count = qq.shape[0]
    for i in range(inducing_count):
        for j in range(inducing_count):
            qq[i, j] += own[i] + own[j]
    with numba.objmode():  # a vectorized exp (numba's is scalar), 5 us to get there
        exp_in_place(qq)
    qq_beta = qq @ beta
    expected_var = variance
    for i in range(inducing_count):
        for j in range(inducing_count):
            expected_var -= precision[i, j] * qq[i, j]
    out_var = np.dot(beta, qq_beta) - out_mean * out_mean + expected_var
    return (out_mean, out_var, cov @ gain, nu, chol_inv, w, q, bq, gain, chol_ab_inv, zeta,
            zeta_t, qq, qq_beta)  # fmt: skip


@_compiled
def _moments_adjoint(
    g_out_mean: float, g_out_var: float, g_input_cov: Array, cov: Array, beta: Array,
    second_weight: Array, variance: float, lam: Array, saved: Saved, g_precision: Array,
) -> tuple[Array, Array, Array, Array, float, Array]:  # fmt: skip
    """The adjoint of :func:`_moments` (``_SingleMoments.backward``): gradients of the input
    mean and (symmetrized) covariance, the inducing inputs, beta, the signal variance and
    ``lam`` (through ``lam``, ``1 / lam`` and ``lam / 2``); the precision's is added to
    ``g_precision``."""
    (out_mean, _, _, nu, chol_inv, w, q, bq, gain, chol_ab_inv, zeta, zeta_t, qq,
     qq_beta) = saved  # fmt: skip
    inv_lam, lam_ab = 1.0 / lam, 0.5 * lam
    g_m = g_out_mean - 2 * g_out_var * out_mean
    g_beta = 2 * g_out_var * qq_beta
    # m = the adjoint of log Q (g_var (beta beta^T - A) Q) with 0.5 g_own on its diagonal
    inducing_count = qq.shape[0]
    m, g_own = np.empty_like(qq), np.zeros(inducing_count)
    for i in range(inducing_count):
        for j in range(inducing_count):
            m[i, j] = g_out_var * second_weight[i, j] * qq[i, j]
            g_own[i] += m[i, j]
            g_precision[i, j] -= g_out_var * qq[i, j]
    g_half_logdet_r = -np.sum(g_own)
    g_own *= 2
    for i in range(inducing_count):
        m[i, i] += 0.5 * g_own[i]
    g_zeta = 2 * (m @ zeta_t)
    g_t = zeta.T @ (m @ zeta)
    g_log_sf2 = np.sum(g_own)
    g_nu = g_zeta * inv_lam - g_own[:, None] * zeta
    g_inv_lam = np.sum(g_zeta * nu - 0.5 * g_own[:, None] * nu * nu, axis=0)
    s_inv = chol_ab_inv.T @ chol_ab_inv
    s_inv_sigma = s_inv @ cov
    g_s = s_inv_sigma @ g_t @ s_inv_sigma.T + 0.5 * g_half_logdet_r * s_inv
    g_cov = g_t - g_t @ s_inv_sigma.T - s_inv_sigma @ g_t + g_s
    g_lam_ab = np.diag(g_s) - 0.5 * g_half_logdet_r / lam_ab
    g_cov += np.outer(g_input_cov, gain)
    s1_inv = chol_inv.T @ chol_inv
    g_y = s1_inv @ (cov @ g_input_cov)
    g_s1 = -np.outer(g_y, gain)
    g_bq = g_m + nu @ g_y
    g_beta += g_bq * q
    g_log_q = g_bq * bq
    g_scale = np.sum(g_log_q)
    sol = chol_inv.T @ w  # (D, P)
    weighted = sol * g_log_q
    g_nu += np.outer(bq, g_y) - weighted.T
    g_s1 += 0.5 * (weighted @ sol.T - g_scale * s1_inv)
    g_cov += g_s1
    g_lam = np.diag(g_s1) + 0.5 * g_scale / lam - g_inv_lam * inv_lam * inv_lam + 0.5 * g_lam_ab
    g_variance = g_out_var + (g_log_sf2 + g_scale) / variance
    g_mean = -np.sum(g_nu, axis=0)
    return g_mean, 0.5 * (g_cov + g_cov.T), g_nu, g_beta, g_variance, g_lam


@_compiled
def _window_picks(history_y: int, history_u: int, input_dim: int) -> NDArray[np.int64]:
    """Where the next window's entries come from in ``e = [w, x_t, u_t]`` (newest first:
    ``x_t, y_{t-1}, ..., u_t, u_{t-1}, ...``)."""
    d = history_y + history_u * input_dim
    picks = np.empty(d, dtype=np.int64)
    picks[0] = d
    for k in range(1, history_y):
        picks[k] = k - 1
    if history_u > 0:
        for j in range(input_dim):
            picks[history_y + j] = d + 1 + j
        for j in range((history_u - 1) * input_dim):
            picks[history_y + input_dim + j] = history_y + j
    return picks


@_compiled
def _start(
    u: Array, y_init: Array, init_var: float, history_u: int, history_y: int
) -> tuple[Array, Array]:
    lag, du = max(history_u, history_y), u.shape[1]
    d = history_y + history_u * du
    mean, cov = np.empty(d), np.zeros((d, d))
    for k in range(history_y):
        mean[k] = y_init[lag - 1 - k]
        cov[k, k] = init_var
    for k in range(history_u):
        mean[history_y + k * du : history_y + (k + 1) * du] = u[lag - 1 - k]
    return mean, cov


@_compiled
def _forward(
    inducing: Array, beta: Array, precision: Array, variance: float, lam: Array, u: Array,
    y_init: Array, init_var: float, feedback_noise: float, output_noise: float,
    history_u: int, history_y: int,
) -> tuple[Array, Array, Array, Array]:  # fmt: skip
    lag, du = max(history_u, history_y), u.shape[1]
    steps = u.shape[0] - lag
    mean, cov = _start(u, y_init, init_var, history_u, history_y)
    d = mean.shape[0]
    picks = _window_picks(history_y, history_u, du)
    means, variances = np.empty(steps), np.empty(steps)
    window_means, window_covs = np.empty((steps, d)), np.empty((steps, d, d))
    extended_mean, joint = np.zeros(d + 1 + du), np.zeros((d + 1 + du, d + 1 + du))
    for n in range(steps):
        window_means[n], window_covs[n] = mean, cov
        out_mean, out_var, cross = _moments(mean, cov, inducing, beta, precision, variance,
                                            lam)[:3]  # fmt: skip
        means[n], variances[n] = out_mean, out_var + feedback_noise + output_noise
        extended_mean[:d], extended_mean[d] = mean, out_mean
        extended_mean[d + 1 :] = u[lag + n]
        joint[:d, :d], joint[:d, d], joint[d, :d] = cov, cross, cross
        joint[d, d] = out_var + feedback_noise
        mean = extended_mean[picks]
        cov = np.empty((d, d))
        for i in range(d):
            for j in range(d):
                cov[i, j] = joint[picks[i], picks[j]]
    return means, variances, window_means, window_covs


@_compiled
def _backward(
    g_means: Array, g_variances: Array, window_means: Array, window_covs: Array,
    inducing: Array, beta: Array, precision: Array, variance: float, lam: Array,
    history_u: int, history_y: int, input_dim: int,
) -> tuple[Array, Array, Array, float, Array, float, float, float]:  # fmt: skip
    steps, d = window_means.shape
    picks = _window_picks(history_y, history_u, input_dim)
    second_weight = np.outer(beta, beta) - precision
    g_inducing, g_beta = np.zeros_like(inducing), np.zeros_like(beta)
    g_precision, g_lam = np.zeros_like(precision), np.zeros_like(lam)
    g_variance = g_feedback = g_output = 0.0
    g_mean, g_cov = np.zeros(d), np.zeros((d, d))  # adjoint of the next window's belief
    size = d + 1 + input_dim
    for n in range(steps - 1, -1, -1):
        g_extended, g_joint = np.zeros(size), np.zeros((size, size))
        for i in range(d):
            g_extended[picks[i]] += g_mean[i]
            for j in range(d):
                g_joint[picks[i], picks[j]] += g_cov[i, j]
        g_out_var = g_variances[n] + g_joint[d, d]
        g_feedback += g_out_var
        g_output += g_variances[n]
        mean, cov = window_means[n], window_covs[n]
        saved = _moments(mean, cov, inducing, beta, precision, variance, lam)
        g_m, g_c, g_z, g_b, g_v, g_l = _moments_adjoint(
            g_means[n] + g_extended[d], g_out_var, g_joint[:d, d] + g_joint[d, :d], cov, beta,
            second_weight, variance, lam, saved, g_precision,
        )  # fmt: skip
        g_mean = g_extended[:d] + g_m
        g_cov = g_joint[:d, :d] + g_c
        g_inducing += g_z
        g_beta += g_b
        g_variance += g_v
        g_lam += g_l
    g_init_var = 0.0
    for k in range(history_y):
        g_init_var += g_cov[k, k]
    return g_inducing, g_beta, g_precision, g_variance, g_lam, g_feedback, g_output, g_init_var


def _numpy(tensor: Tensor) -> Array:
    return np.ascontiguousarray(tensor.detach().cpu().numpy(), dtype=np.float64)


class _FusedSimulation(torch.autograd.Function):
    """``apply(inducing, beta, precision, variance, lam, feedback_noise, output_noise,
    init_var, u, y_init, history_u, history_y)``: predicted means and variances ``(T - L,)``."""

    @staticmethod
    def forward(
        ctx: Any,
        inducing: Tensor,
        beta: Tensor,
        precision: Tensor,
        variance: Tensor,
        lam: Tensor,
        feedback_noise: Tensor,
        output_noise: Tensor,
        init_var: Tensor,
        u: Tensor,
        y_init: Tensor,
        history_u: int,
        history_y: int,
    ) -> tuple[Tensor, Tensor]:
        params = tuple(_numpy(p) for p in (inducing, beta, precision, lam))
        means, variances, window_means, window_covs = _forward(
            params[0], params[1], params[2], float(variance), params[3], _numpy(u),
            _numpy(y_init), float(init_var), float(feedback_noise), float(output_noise),
            history_u, history_y,
        )  # fmt: skip
        ctx.saved = (params, float(variance), window_means, window_covs, u.shape[1])
        ctx.history = (history_u, history_y)
        return torch.from_numpy(means).to(u.dtype), torch.from_numpy(variances).to(u.dtype)

    @staticmethod
    def backward(ctx: Any, g_means: Tensor, g_variances: Tensor) -> tuple[Tensor | None, ...]:
        (inducing, beta, precision, lam), variance, window_means, window_covs, du = ctx.saved
        history_u, history_y = ctx.history
        grads = _backward(
            _numpy(g_means), _numpy(g_variances), window_means, window_covs, inducing, beta,
            precision, variance, lam, history_u, history_y, du,
        )  # fmt: skip
        dtype = g_means.dtype
        as_tensors = [torch.as_tensor(g, dtype=dtype) for g in grads]
        return (*as_tensors, None, None, None, None)


def supports(posterior: GPPosterior, history_y: int) -> bool:
    """Whether :func:`fused_free_simulation` can simulate this GP: one output, float64,
    CPU, and the output fed back (``L_y >= 1``)."""
    inducing = posterior.inducing
    return (
        posterior.beta.shape[0] == 1
        and history_y >= 1
        and inducing.dtype == torch.float64
        and inducing.device.type == "cpu"
    )


def fused_free_simulation(
    posterior: GPPosterior,
    u: Tensor,
    y_init: Tensor,
    history_u: int,
    history_y: int,
    *,
    feedback_noise: Tensor,
    output_noise: Tensor,
    init_var: Tensor,
) -> Predictive:
    """:func:`sysid.simulate.free_simulation` with :func:`sysid.narx.gp_step` of a
    single-output GP (:func:`supports`), fused (module docstring); the same arguments,
    each noise of shape ``(1,)``, and the same result; differentiable in the posterior's
    tensors and the noises."""
    lag = max(history_u, history_y)
    if y_init.shape != (lag, 1):
        raise ValueError(f"y_init has shape {tuple(y_init.shape)}, the history needs ({lag}, 1)")
    means, variances = _FusedSimulation.apply(  # type: ignore[no-untyped-call]
        posterior.inducing, posterior.beta[0], posterior.precision[0], posterior.variance[0],
        posterior.lengthscale[0] ** 2, feedback_noise[0], output_noise[0], init_var[0], u,
        y_init[:, 0], history_u, history_y,
    )  # fmt: skip
    return Predictive(
        mean=torch.cat([y_init, means[:, None]]),
        var=torch.cat([init_var.expand(lag, 1), variances[:, None]]),
    )
