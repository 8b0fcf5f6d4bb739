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
) -> Predictive:
    """Simulate a model freely from ``L`` given outputs, feeding back its own predictions.

    Args:
        step: the model's one-step moments (module ``Step``).
        u: inputs over the whole horizon, shape ``(T, Du)``.
        y_init: the first ``L = max(L_u, L_y)`` outputs, shape ``(L, Dy)``.
        history_u: ``L_u``.
        history_y: ``L_y``.
        feedback_noise: variance added to each prediction before it enters the window
            (GP-NARX: observation noise; MSGP: process noise), shape ``(Dy,)``.
        output_noise: variance added to the reported output only (MSGP: observation noise),
            shape ``(Dy,)``.
        init_var: variance of the given outputs, shape ``(Dy,)`` (default 0).
        propagate_uncertainty: ``False`` propagates the mean only (zero window covariance).

    Returns:
        Predictive mean and variance, shape ``(T, Dy)``; the first ``L`` rows are ``y_init``
        with variance ``init_var``.
    """
    lag = max(history_u, history_y)
    steps, dy = u.shape[0], y_init.shape[1]
    if y_init.shape[0] != lag:
        raise ValueError(f"y_init has {y_init.shape[0]} rows, the history needs {lag}")
    init_var = torch.zeros(dy, dtype=u.dtype) if init_var is None else init_var
    # window output part, newest first: y_{L-1}, ..., y_{L-L_y}
    y_mean = torch.flip(y_init[lag - history_y :], dims=[0]).reshape(-1)
    y_cov = torch.diag(init_var.repeat(history_y))
    means, variances = [y_init], [init_var.expand(lag, dy)]
    keep = dy * (history_y - 1)
    for t in range(lag, steps):
        u_part = torch.flip(u[t - history_u : t], dims=[0]).reshape(-1)
        mean = torch.cat([y_mean, u_part])[None]
        cov = torch.zeros(1, mean.shape[1], mean.shape[1], dtype=u.dtype)
        if propagate_uncertainty:
            cov[0, : y_mean.shape[0], : y_mean.shape[0]] = y_cov
        f_mean, f_cov, f_cross = step(mean, cov)
        f_cov = f_cov[0] + torch.diag(feedback_noise)
        cross_y = f_cross[0, :keep]  # (keep, Dy): old outputs that stay in the window
        y_mean = torch.cat([f_mean[0], y_mean[:keep]])
        y_cov = torch.cat(
            [torch.cat([f_cov, cross_y.T], dim=1), torch.cat([cross_y, y_cov[:keep, :keep]], dim=1)]
        )
        means.append(f_mean)
        variances.append((f_cov.diagonal() + output_noise)[None])
    return Predictive(mean=torch.cat(means), var=torch.cat(variances))
