"""Free simulation of autoregressive (NARX-type) models with Gaussian beliefs.

The state is the regressor window ``[y_{t-1}, ..., y_{t-L_y}, u_{t-1}, ..., u_{t-L_u}]``
(outputs newest first, then inputs newest first). Inputs are known; the output part
carries a Gaussian belief that each step extends by the model's prediction and its
cross-covariance with the window, so uncertainty is propagated through the whole history.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

# One step: window mean (B, D) and covariance (B, D, D) -> output mean (B, Dy),
# covariance (B, Dy, Dy) and window-output covariance (B, D, Dy).
Step = Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]


Recording = tuple[Tensor, Tensor]
"""Inputs ``(T, Du)`` and outputs ``(T, Dy)`` of one experiment (normalized)."""


@dataclass(frozen=True)
class Predictive:
    """A Gaussian prediction per time step (marginals)."""

    mean: Tensor
    """Shape ``(T, Dy)``."""
    var: Tensor
    """Shape ``(T, Dy)``."""


def regressors(u: Tensor, y: Tensor, history_u: int, history_y: int) -> tuple[Tensor, Tensor]:
    """NARX regressors and one-step targets of one recording.

    Args:
        u: inputs, shape ``(T, Du)``.
        y: outputs, shape ``(T, Dy)``.
        history_u: ``L_u``.
        history_y: ``L_y``.

    Returns:
        Regressors ``(T - L, Dy L_y + Du L_u)`` and targets ``(T - L, Dy)``, ``L = max(L_u, L_y)``.

    Raises:
        ValueError: for mismatched lengths or a recording too short for its history.
    """
    if u.ndim != 2 or y.ndim != 2 or u.shape[0] != y.shape[0]:
        raise ValueError(f"u {tuple(u.shape)} and y {tuple(y.shape)} must be (T, Du), (T, Dy)")
    lag = max(history_u, history_y)
    steps = y.shape[0]
    if steps <= lag:
        raise ValueError(f"{steps} samples are too few for a history of {lag}")
    parts = [y[lag - k - 1 : steps - k - 1] for k in range(history_y)]
    parts += [u[lag - k - 1 : steps - k - 1] for k in range(history_u)]
    return torch.cat(parts, dim=1), y[lag:]


Policy = Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]
"""A feedback policy on a Gaussian output belief: ``(mean (Dy,), cov (Dy, Dy))`` to the input's
mean ``(Du,)``, covariance ``(Du, Du)`` and ``cov(y)^{-1} cov(y, u)`` of shape ``(Dy, Du)``."""


class LinearPolicy:
    """``u = W y + b``: exact Gaussian propagation (Doerr 2021, eq. 74).

    Args:
        gain: ``W``, shape ``(Du, Dy)``.
        offset: ``b``, shape ``(Du,)``.
    """

    def __init__(self, gain: Tensor, offset: Tensor) -> None:
        self.gain, self.offset = gain, offset

    def __call__(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return self.gain @ mean + self.offset, self.gain @ cov @ self.gain.T, self.gain.T


def free_simulation(
    step: Step,
    u: Tensor,
    y_init: Tensor,
    history_u: int,
    history_y: int,
    *,
    feedback_noise: Tensor,
    output_noise: Tensor,
    init_var: Tensor | None = None,
    propagate_uncertainty: bool = True,
    policy: Policy | None = None,
) -> Predictive:
    """Simulate a model freely from ``L`` given outputs, feeding back its own predictions.

    The window belief is one Gaussian over outputs and inputs. Open loop, inputs are the
    given ``u`` (no uncertainty). Closed loop, ``u_t`` comes from ``policy`` applied to the
    belief of the observed output ``y_t`` (prediction plus ``output_noise``), so its
    uncertainty and its correlation with the outputs enter the next regressors (eq. 74).

    Args:
        step: the model's one-step moments (module ``Step``).
        u: inputs, shape ``(T, Du)``; closed loop only the first ``L`` rows are used.
        y_init: the first ``L = max(L_u, L_y)`` outputs, shape ``(L, Dy)``.
        history_u: ``L_u``.
        history_y: ``L_y``.
        feedback_noise: variance added to each prediction before it enters the window
            (GP-NARX: observation noise; MSGP: process noise), shape ``(Dy,)``.
        output_noise: variance added to the reported output only (MSGP: observation noise),
            shape ``(Dy,)``.
        init_var: variance of the given outputs, shape ``(Dy,)`` (default 0).
        propagate_uncertainty: ``False`` propagates the mean only (zero window covariance).
        policy: closed-loop feedback (module ``Policy``), or ``None`` for open loop.

    Returns:
        Predictive mean and variance of the outputs, shape ``(T, Dy)``; the first ``L`` rows
        are ``y_init`` with variance ``init_var``.
    """
    lag = max(history_u, history_y)
    steps, dy, du = u.shape[0], y_init.shape[1], u.shape[1]
    if y_init.shape[0] != lag:
        raise ValueError(f"y_init has {y_init.shape[0]} rows, the history needs {lag}")
    dtype = u.dtype
    init_var = torch.zeros(dy, dtype=dtype) if init_var is None else init_var
    ny, nu = dy * history_y, du * history_u
    # window, newest first: y_{t-1}, ..., y_{t-L_y}, u_{t-1}, ..., u_{t-L_u}
    mean = torch.cat(
        [
            torch.flip(y_init[lag - history_y :], [0]).reshape(-1),
            torch.flip(u[lag - history_u : lag], [0]).reshape(-1),
        ]
    )
    cov = torch.zeros(ny + nu, ny + nu, dtype=dtype)
    cov[:ny, :ny] = torch.diag(init_var.repeat(history_y))
    means, variances = [y_init], [init_var.expand(lag, dy)]
    keep_y = list(range(ny - dy))  # outputs that stay in the window
    keep_u = list(range(ny, ny + nu - du))
    for t in range(lag, steps):
        f_mean, f_cov, f_cross = step(mean[None], (cov if propagate_uncertainty else 0 * cov)[None])
        x_cov = f_cov[0] + torch.diag(feedback_noise)  # the new output state
        x_cross = f_cross[0]  # (D, Dy): window with the new output
        means.append(f_mean)
        variances.append((x_cov.diagonal() + output_noise)[None])
        if policy is None:
            u_mean = u[t]
            u_cov = torch.zeros(du, du, dtype=dtype)
            u_cross_x = torch.zeros(dy, du, dtype=dtype)  # cov(x_t, u_t)
            u_cross_w = torch.zeros(ny + nu, du, dtype=dtype)  # cov(window, u_t)
        else:
            y_cov = x_cov + torch.diag(output_noise)
            u_mean, u_cov, io = policy(f_mean[0], y_cov)
            u_cross_x = x_cov @ io
            u_cross_w = x_cross @ io
        if history_u == 0:  # inputs do not enter the regressors
            u_mean, u_cov = u_mean[:0], u_cov[:0, :0]
            u_cross_x, u_cross_w = u_cross_x[:, :0], u_cross_w[:, :0]
        dw = u_mean.shape[0]
        # new window [x_t, kept outputs, u_t, kept inputs] and its joint covariance
        old = keep_y + keep_u
        block_old = cov[old][:, old]
        cross_old = torch.cat([x_cross[old], u_cross_w[old]], dim=1)  # (kept, Dy + Du)
        new = torch.cat(
            [torch.cat([x_cov, u_cross_x], dim=1), torch.cat([u_cross_x.T, u_cov], dim=1)]
        )
        full = torch.cat(
            [torch.cat([new, cross_old.T], dim=1), torch.cat([cross_old, block_old], dim=1)]
        )
        # reorder [x_t, u_t, kept y, kept u] -> [x_t, kept y, u_t, kept u]
        order = (
            list(range(dy))
            + list(range(dy + dw, dy + dw + len(keep_y)))
            + list(range(dy, dy + dw))
            + list(range(dy + dw + len(keep_y), full.shape[0]))
        )
        cov = full[order][:, order]
        mean = torch.cat([f_mean[0], mean[keep_y], u_mean, mean[keep_u]])
    return Predictive(mean=torch.cat(means), var=torch.cat(variances))
