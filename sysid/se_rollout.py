r"""PR-SSM's latent rollout with SE-ARD transitions as one autograd function.

Under autograd a training step records and replays some 60 small operations per time step
of the rollout. Here the forward pass is a plain loop of about 20 operations per time step
that keeps what the backward pass needs (``k``, ``k K^{-1}``, ``eps / 2 sd``), and the
backward pass is the adjoint recursion written out in about 15, accumulating the gradients
of the time-invariant quantities (``K^{-1} z``, ``K^{-1}``, the kernel's weights) as it
goes. It computes what the autograd graph of
:meth:`sysid.prssm.TransitionModel.rollout_autograd` computes (checked to 1e-10 relative
at float64 in ``tests/sysid/test_se_rollout.py``); measured, a training step at the
reference configuration takes about half the time (README, Measured: speed).

The SE kernel is linear in the features ``F = [f, f^2]`` of ``f = [x_t, u_t]``: with
``lambda_d = 1 / l_d^2``,

.. math::
    \log k_d(f, \zeta_p) = \underbrace{\log\sigma_d^2 - \tfrac12 \textstyle\sum_j
        \lambda_{dj}\zeta_{pj}^2}_{\text{offset}_{dp}}
        + \sum_j f_j\,\underbrace{\lambda_{dj}\zeta_{pj}}_{W_{d,j,p}}
        + \sum_j f_j^2\,\underbrace{(-\tfrac12\lambda_{dj})}_{W_{d,D+j,p}}

so one batched product gives every latent dimension's cross-covariances. Then, per
trajectory ``m`` (``M = S B``, sample-major) and latent dimension ``d``,

.. math::
    k = \exp\min(\log k, \log\sigma_d^2), \quad v = \sigma_d^2 - k^\top K_d^{-1} k, \quad
    x_{t+1} = x_t + k^\top \alpha_{d,s(m)} + \sqrt{\max(v, 0) + \sigma_{x,d}^2}\,
        \epsilon_t, \qquad \alpha_{d,s} = K_d^{-1} z_{d,s}.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


class SERollout(torch.autograd.Function):
    """``apply(x1, inputs, noise, weights, offset, log_variance, variance, alpha, precision,
    process_noise)``: the loop of :func:`se_rollout` on its prepared arguments."""

    @staticmethod
    def forward(
        ctx: Any,
        x1: Tensor,
        inputs: Tensor,
        noise: Tensor,
        weights: Tensor,
        offset: Tensor,
        log_variance: Tensor,
        variance: Tensor,
        alpha: Tensor,
        precision: Tensor,
        process_noise: Tensor,
    ) -> Tensor:
        (dx, trajectories), (samples, inducing), steps = x1.shape, alpha.shape[1:], len(noise)
        du = inputs.shape[-1]
        d = dx + du
        features = x1.new_empty(steps, trajectories, 2 * d)  # [x, u, x^2, u^2]
        features[..., dx:d] = inputs[:steps]
        torch.square(inputs[:steps], out=features[..., d + dx :])
        k_all = x1.new_empty(steps, dx, trajectories, inducing)
        kq_all = torch.empty_like(k_all)
        states = x1.new_empty(steps + 1, dx, trajectories)
        states[0] = x1
        half_noise_by_sd = torch.empty_like(noise)  # (eps / 2 sd): the sqrt's adjoint
        masked = torch.empty_like(noise)  # the same where v >= 0 (clamp_min's adjoint), else 0
        sd_all = torch.empty_like(noise) if ctx.needs_input_grad[2] else None
        clamped: list[Tensor | None] = []
        max_log_k = log_variance[:, None, None]
        by_sample = (dx * samples, -1, inducing)
        alpha_columns = alpha.reshape(dx * samples, inducing, 1)
        for t in range(steps):
            x_t = states[t].T  # (M, Dx)
            features[t, :, :dx] = x_t
            torch.square(x_t, out=features[t, :, d : d + dx])
            log_k = torch.baddbmm(offset[:, None, :], features[t].expand(dx, -1, -1), weights)
            over = None  # entries above sigma^2 (rounding, at an inducing input): clamped
            if bool((log_k.amax((1, 2)) > log_variance).any()):
                over = log_k > max_log_k
                log_k = torch.minimum(log_k, max_log_k)
            clamped.append(over)
            k = torch.exp(log_k, out=k_all[t])  # (Dx, M, P)
            kq = torch.bmm(k, precision, out=kq_all[t])
            var = variance[:, None] - torch.linalg.vecdot(kq, k)  # (Dx, M)
            shift = torch.bmm(k.view(by_sample), alpha_columns).view(dx, trajectories)
            sd = (var.clamp_min(0.0) + process_noise[:, None]).sqrt_()
            if sd_all is not None:
                sd_all[t] = sd
            torch.div(noise[t], 2 * sd, out=half_noise_by_sd[t])
            torch.mul(half_noise_by_sd[t], var >= 0, out=masked[t])
            torch.addcmul(states[t] + shift, sd, noise[t], out=states[t + 1])
        ctx.save_for_backward(states, features, k_all, kq_all, half_noise_by_sd, masked,
                              weights, alpha, precision)  # fmt: skip
        ctx.clamped, ctx.sd_all, ctx.input_dim = clamped, sd_all, du
        return states

    @staticmethod
    def backward(ctx: Any, grad_states: Tensor) -> tuple[Tensor | None, ...]:
        states, features, k_all, kq_all, half_noise_by_sd, masked, weights, alpha, precision = (
            ctx.saved_tensors
        )
        steps, dx, _, inducing = k_all.shape
        samples, d = alpha.shape[1], dx + ctx.input_dim
        g_log_variance = states.new_zeros(dx)
        g_weights = torch.zeros_like(weights)
        g_offset = states.new_zeros(dx, inducing)
        g_alpha = states.new_zeros(dx * samples, 1, inducing)
        g_precision = torch.zeros_like(precision)
        weights_t = weights.transpose(-1, -2)  # (Dx, P, 2D)
        alpha_rows = alpha[:, :, None, :]  # (Dx, S, 1, P)
        by_sample = (dx * samples, -1, inducing)
        g_next: list[Tensor] = []  # adjoint of x_{t+1}, newest first
        g_var_sum = states.new_zeros(dx)
        grad_states = grad_states.contiguous()  # the rollout's output is used permuted
        gx = grad_states[steps]
        for t in reversed(range(steps)):
            k, kq = k_all[t], kq_all[t]
            g_next.append(gx)
            g_var = gx * masked[t]  # adjoint of v_t
            g_var_sum += g_var.sum(-1)
            g_log_k = (gx.reshape(dx, samples, -1, 1) * alpha_rows).view_as(k)
            g_log_k.addcmul_(g_var[..., None], kq, value=-2.0).mul_(k)  # through exp
            if (over := ctx.clamped[t]) is not None:  # clamp_max's adjoint goes to its bound
                g_log_variance += (g_log_k * over).sum((1, 2))
                g_log_k.masked_fill_(over, 0.0)
            g_alpha.baddbmm_(gx.reshape(dx * samples, 1, -1), k.view(by_sample))
            g_precision.baddbmm_((k * g_var[..., None]).transpose(-1, -2), k, alpha=-1.0)
            g_weights.baddbmm_(features[t].T.expand(dx, -1, -1), g_log_k)
            g_offset += g_log_k.sum(1)
            g_features = torch.bmm(g_log_k, weights_t).sum(0)  # (M, 2D)
            g_x = torch.addcmul(g_features[:, :dx], features[t, :, :dx], g_features[:, d : d + dx],
                                value=2.0)  # fmt: skip
            gx = gx + g_x.T + grad_states[t]
        g_next_all = torch.stack(g_next[::-1])  # (T-1, Dx, M)
        g_process_noise = (g_next_all * half_noise_by_sd).sum((0, 2))
        g_noise = g_next_all * ctx.sd_all if ctx.sd_all is not None else None
        return (gx, None, g_noise, g_weights, g_offset, g_log_variance, g_var_sum,
                g_alpha.view_as(alpha), g_precision, g_process_noise)  # fmt: skip


def se_rollout(
    x1: Tensor,
    inputs: Tensor,
    noise: Tensor,
    lengthscale: Tensor,
    variance: Tensor,
    inducing: Tensor,
    alpha: Tensor,
    precision: Tensor,
    process_noise: Tensor,
) -> Tensor:
    """Latent trajectories of PR-SSM with SE-ARD transition GPs.

    Args:
        x1: initial states, dimension-major, shape ``(Dx, M)`` with ``M = S B`` sample-major.
        inputs: shape ``(T, M, Du)``.
        noise: standard-normal transition noise, shape ``(T - 1, Dx, M)``.
        lengthscale: ``l``, shape ``(Dx, Dx + Du)``.
        variance: ``sigma_d^2``, shape ``(Dx,)``.
        inducing: ``zeta``, shape ``(Dx, P, Dx + Du)``.
        alpha: ``K_d^{-1} z_d`` per sample, shape ``(Dx, S, P)``.
        precision: ``K_d^{-1}``, shape ``(Dx, P, P)`` (used symmetrized).
        process_noise: ``sigma_x^2``, shape ``(Dx,)``.

    Returns:
        States, shape ``(T, Dx, M)``.
    """
    precision = 0.5 * (precision + precision.transpose(-1, -2))  # the backward assumes it
    rate = lengthscale.pow(-2)[:, None, :]  # lambda, (Dx, 1, D)
    weights = torch.cat([inducing * rate, (-0.5 * rate).expand_as(inducing)], -1)
    log_variance = variance.log()
    offset = log_variance[:, None] - 0.5 * (rate * inducing * inducing).sum(-1)
    out: Tensor = SERollout.apply(  # type: ignore[no-untyped-call]
        x1, inputs, noise, weights.transpose(-1, -2), offset, log_variance, variance, alpha,
        precision, process_noise,
    )  # fmt: skip
    return out
