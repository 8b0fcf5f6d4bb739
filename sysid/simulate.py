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

# One step: window mean (B, D) and covariance (B, D, D) -> output mean (B, Dy), covariance
# (B, Dy, Dy) and gain (B, D, Dy): Cov(w, y) = Cov(w, r) gain for anything w jointly Gaussian
# with the window r (the window's own Cov(r, y) = cov @ gain), so a closed loop that carries
# more than the window (a controller's memory) gets its cross-covariances too.
Step = Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]


Recording = tuple[Tensor, Tensor]
"""Inputs ``(T, Du)`` and outputs ``(T, Dy)`` of one experiment (normalized)."""


@dataclass(frozen=True)
class Predictive:
    """A prediction per time step (marginals): Gaussian, or a sample-based model's mixture
    of its samples (:mod:`sysid.predictive_density`)."""

    mean: Tensor
    """Shape ``(T, Dy)``."""
    var: Tensor
    """Shape ``(T, Dy)``."""
    samples: Tensor | None = None
    """A sample-based model's noise-free output samples ``(S, T, Dy)``: the prediction is
    their equal-weight mixture of ``N(sample, noise_var)``."""
    noise_var: Tensor | None = None
    """The mixture components' variance per output, ``(Dy,)``."""
    cov: Tensor | None = None
    """The joint covariance of the outputs ``(T, Dy, Dy)`` where moment matching gives it
    (its diagonal is :attr:`var`); ``None`` where only the marginals are computed."""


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
    """Simulate a model freely from ``L`` given outputs over given inputs, feeding back its
    own predictions (closed loop: :func:`sysid.closed_loop.closed_loop`).

    The window belief is one Gaussian over outputs and inputs; the inputs are known.

    Args:
        step: the model's one-step moments (module ``Step``).
        u: inputs, shape ``(T, Du)``.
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
        Predictive mean and variance of the outputs, shape ``(T, Dy)``, and their joint
        covariance ``(T, Dy, Dy)``; the first ``L`` rows are ``y_init`` with variance
        ``init_var``.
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
    means, covs = [y_init], [torch.diag(init_var).expand(lag, dy, dy)]
    dw = du if history_u > 0 else 0  # inputs that enter the regressors
    # each step extends the window w by x_t (and u_t): the next window, newest first, picks
    # from e = [w, x_t, u_t] with one gather, of the means and of the joint covariance
    ext = ny + nu + dy + dw
    picked = (
        list(range(ny + nu, ny + nu + dy))
        + list(range(ny - dy))
        + list(range(ny + nu + dy, ext))
        + list(range(ny, ny + nu - du))
    )
    pick = torch.tensor(picked)
    pick_cov = (pick[:, None] * ext + pick[None, :]).reshape(-1)
    feedback, output = torch.diag(feedback_noise), torch.diag(output_noise)
    blind = torch.zeros_like(cov)[None]
    for t in range(lag, steps):
        seen = cov[None] if propagate_uncertainty else blind
        f_mean, f_cov, f_gain = step(mean[None], seen)
        x_mean, x_cov, x_cross = f_mean[0], f_cov[0] + feedback, seen[0] @ f_gain[0]  # (D, Dy)
        means.append(f_mean)
        covs.append((x_cov + output)[None])
        joint = torch.cat([torch.cat([cov, x_cross], 1), torch.cat([x_cross.T, x_cov], 1)])
        u_mean = u[t, :dw]
        joint = torch.nn.functional.pad(joint, (0, dw, 0, dw))  # known inputs
        cov = joint.reshape(-1)[pick_cov].view(ny + nu, ny + nu)
        mean = torch.cat([mean, x_mean, u_mean])[pick]
    out_cov = torch.cat(covs)
    return Predictive(mean=torch.cat(means), var=out_cov.diagonal(dim1=1, dim2=2), cov=out_cov)
