r"""PR-SSM's latent rollout with SE-ARD transitions as one autograd function, compiled.

Under autograd a training step records and replays some 60 small operations per time step
of the rollout, each a pass over ``(Dx, S B, P)`` tensors. Here the forward pass is one
compiled loop (numba) that fuses the elementwise work per time step around two matrix
products per latent dimension and keeps what the backward pass needs (``k``,
``k K^{-1}``, ``eps / 2 sd``); the backward pass is the adjoint recursion written out,
accumulating the gradients of the time-invariant quantities (``K^{-1} z``, ``K^{-1}``, the
kernel's weights) as it goes. It computes what the autograd graph of
:meth:`sysid.prssm.TransitionModel.rollout_autograd` computes (checked to 1e-10 relative
at float64 in ``tests/sysid/test_se_rollout.py``; timings in docs/benchmarks.md, Measured: speed).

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

import threading
from typing import Any

import numba
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sysid.fast_exp import exp_in_place

Array = NDArray[Any]

_compiled = numba.njit(cache=True, error_model="numpy")


@_compiled
def _forward(
    x1: Array, inputs: Array, noise: Array, weights: Array, offset: Array,
    log_variance: Array, variance: Array, alpha: Array, precision: Array,
    process_noise: Array, states: Array, features: Array, k_all: Array, kq_all: Array,
    half_noise_by_sd: Array, masked: Array, sd_all: Array, clamped: NDArray[np.bool_],
) -> None:  # fmt: skip
    """The loop of :class:`SERollout` (module docstring), into the buffers of
    :func:`_buffers`: the states ``(T, Dx, M)`` and what the adjoint needs: ``F``, ``k``,
    ``k K^{-1}``, ``eps / 2 sd`` (the sqrt's adjoint), the same where ``v >= 0`` and else 0
    (clamp_min's), ``sd`` and where ``log k`` was clamped."""
    dx, trajectories = x1.shape
    samples, inducing = alpha.shape[1], alpha.shape[2]
    steps, du = noise.shape[0], inputs.shape[2]
    d = dx + du
    per_sample = trajectories // samples
    states[0] = x1
    for t in range(steps):
        for m in range(trajectories):
            for j in range(dx):
                features[t, m, j] = states[t, j, m]
                features[t, m, d + j] = states[t, j, m] ** 2
            for j in range(du):
                features[t, m, dx + j] = inputs[t, m, j]
                features[t, m, d + dx + j] = inputs[t, m, j] ** 2
        log_k = k_all[t]
        for e in range(dx):
            np.dot(features[t], weights[e], log_k[e])
            for m in range(trajectories):
                for p in range(inducing):
                    value = log_k[e, m, p] + offset[e, p]
                    clamp = value > log_variance[e]  # rounding, at an inducing input
                    clamped[t, e, m, p] = clamp
                    log_k[e, m, p] = log_variance[e] if clamp else value
        with numba.objmode():
            exp_in_place(log_k)
        for e in range(dx):
            np.dot(k_all[t, e], precision[e], kq_all[t, e])
            for m in range(trajectories):
                k, kq, a = k_all[t, e, m], kq_all[t, e, m], alpha[e, m // per_sample]
                var, shift = variance[e], 0.0
                for p in range(inducing):
                    var -= kq[p] * k[p]
                    shift += k[p] * a[p]
                sd = np.sqrt(max(var, 0.0) + process_noise[e])
                sd_all[t, e, m] = sd
                half_noise_by_sd[t, e, m] = noise[t, e, m] / (2 * sd)
                masked[t, e, m] = half_noise_by_sd[t, e, m] if var >= 0 else 0.0
                states[t + 1, e, m] = states[t, e, m] + shift + sd * noise[t, e, m]


@_compiled
def _backward(
    grad_states: Array, features: Array, k_all: Array, kq_all: Array, half_noise_by_sd: Array,
    masked: Array, sd_all: Array, clamped: NDArray[np.bool_], weights: Array, alpha: Array,
    precision: Array,
) -> tuple[Array, Array, Array, Array, Array, Array, Array, Array, Array]:  # fmt: skip
    """The adjoint recursion of :func:`_forward`: the gradients of ``x1``, the noise, the
    kernel's weights and offsets, ``log sigma^2``, ``sigma^2``, ``alpha``, ``K^{-1}`` and
    ``sigma_x^2``."""
    steps, dx, trajectories, inducing = k_all.shape
    samples, d = alpha.shape[1], features.shape[2] // 2
    per_sample = trajectories // samples
    dtype = k_all.dtype
    g_log_variance, g_variance = np.zeros(dx, dtype), np.zeros(dx, dtype)
    g_process_noise = np.zeros(dx, dtype)
    g_weights, g_offset = np.zeros_like(weights), np.zeros((dx, inducing), dtype)
    g_alpha, g_precision = np.zeros_like(alpha), np.zeros_like(precision)
    g_noise = np.empty_like(sd_all)
    g_log_k = np.empty((trajectories, inducing), dtype)
    weighted_k = np.empty((trajectories, inducing), dtype)
    gx = grad_states[steps].copy()
    for t in range(steps - 1, -1, -1):
        g_features = np.zeros((trajectories, 2 * d), dtype)
        for e in range(dx):
            k, kq = k_all[t, e], kq_all[t, e]
            for m in range(trajectories):
                g_next = gx[e, m]  # the adjoint of x_{t+1}
                g_var = g_next * masked[t, e, m]
                g_variance[e] += g_var
                g_process_noise[e] += g_next * half_noise_by_sd[t, e, m]
                g_noise[t, e, m] = g_next * sd_all[t, e, m]
                a = alpha[e, m // per_sample]
                for p in range(inducing):
                    g = (g_next * a[p] - 2 * g_var * kq[m, p]) * k[m, p]
                    if clamped[t, e, m, p]:  # clamp_max's adjoint goes to its bound
                        g_log_variance[e] += g
                        g = 0.0
                    g_log_k[m, p] = g
                    weighted_k[m, p] = g_var * k[m, p]
                    g_alpha[e, m // per_sample, p] += g_next * k[m, p]
            g_precision[e] -= weighted_k.T @ k
            g_weights[e] += features[t].T @ g_log_k
            g_offset[e] += g_log_k.sum(axis=0)
            g_features += g_log_k @ weights[e].T
        for e in range(dx):
            for m in range(trajectories):
                g_x = g_features[m, e] + 2 * features[t, m, e] * g_features[m, d + e]
                gx[e, m] += g_x + grad_states[t, e, m]
    return (gx, g_noise, g_weights, g_offset, g_log_variance, g_variance, g_alpha,
            g_precision, g_process_noise)  # fmt: skip


def _buffers(
    dx: int, trajectories: int, inducing: int, steps: int, du: int, dtype: np.dtype[Any]
) -> list[NDArray[Any]]:
    """The arrays :func:`_forward` fills, allocated by numpy: it asks for huge pages, where
    numba's allocator takes 4 KiB pages and faults on each (measured: 30 ms of a 45 ms
    forward pass at the reference configuration)."""
    per_step = (steps, dx, trajectories)  # steps: transitions
    return [
        np.empty((steps + 1, dx, trajectories), dtype),
        np.empty((steps, trajectories, 2 * (dx + du)), dtype),  # [x, u, x^2, u^2]
        np.empty((*per_step, inducing), dtype),
        np.empty((*per_step, inducing), dtype),
        np.empty(per_step, dtype),
        np.empty(per_step, dtype),
        np.empty(per_step, dtype),
        np.empty((*per_step, inducing), np.bool_),
    ]


def _numpy(tensor: Tensor) -> NDArray[Any]:
    return np.ascontiguousarray(tensor.detach().numpy())


class _Spares:
    """The buffers of finished backward passes, for the next forward pass of the same sizes
    (a training step's): fresh ones are page faults, measured at 17 ms of a 54 ms forward
    pass at the reference configuration. One set of the latest sizes is kept."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._spare: tuple[tuple[Any, ...], list[NDArray[Any]]] | None = None

    def take(self, *sizes: Any) -> list[NDArray[Any]]:
        with self._lock:
            spare, self._spare = self._spare, None
        return spare[1] if spare is not None and spare[0] == sizes else _buffers(*sizes)

    def give(self, sizes: tuple[Any, ...], buffers: list[NDArray[Any]]) -> None:
        with self._lock:
            self._spare = (sizes, buffers)


_spares = _Spares()


class SERollout(torch.autograd.Function):
    """``apply(x1, inputs, noise, weights, offset, log_variance, variance, alpha, precision,
    process_noise)``: the loop of :func:`se_rollout` on its prepared arguments, compiled."""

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
        arrays = [_numpy(a) for a in (x1, inputs, noise, weights, offset, log_variance,
                                      variance, alpha, precision, process_noise)]  # fmt: skip
        dx, trajectories = x1.shape
        sizes = (dx, trajectories, alpha.shape[2], noise.shape[0], inputs.shape[2],
                 arrays[0].dtype)  # fmt: skip
        buffers = _spares.take(*sizes)
        _forward(*arrays, *buffers)
        ctx.sizes, ctx.buffers = sizes, buffers
        ctx.parameters = (arrays[3], arrays[7], arrays[8])  # weights, alpha, precision
        return torch.from_numpy(buffers[0].copy())  # the states (the buffer is reused)

    @staticmethod
    def backward(ctx: Any, grad_states: Tensor) -> tuple[Tensor | None, ...]:
        if ctx.buffers is None:
            raise RuntimeError("SERollout's backward pass runs once: its buffers are reused")
        buffers, ctx.buffers = ctx.buffers, None
        gradients = _backward(_numpy(grad_states), *buffers[1:], *ctx.parameters)
        _spares.give(ctx.sizes, buffers)
        grads = [torch.from_numpy(g) for g in gradients]
        g_x1, g_noise, *rest = (g.to(grad_states.dtype) for g in grads)
        return (g_x1, None, g_noise if ctx.needs_input_grad[2] else None, *rest)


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
