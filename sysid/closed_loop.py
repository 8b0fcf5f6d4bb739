r"""Closed-loop simulation of an autoregressive model under a linear feedback with memory,
with one Gaussian over everything the loop carries (thesis Fig. 12, eqs. 33-40 and 74).

The state before the command at time ``t`` (outputs and commands newest first):

.. math::
    s_t = (x_t, \dots, x_{t-L_y+1},\; u_{t-1}, \dots, u_{t-L_u+1},\; c_{t-1})

with ``x`` the model's outputs (GP-NARX: the measured ones; MSGP: the latent ones, measured as
``y_t = x_t + v_t`` with fresh noise ``v_t ~ N(0, R)``) and ``c`` the controller's memory
(a PID's last error and integral). Each step:

1. the controller sees ``y_t``: ``u_t = clip(F_c c_{t-1} + F_y y_t + f_t)`` and
   ``c_t = A_c c_{t-1} + A_y y_t + a_t``, linear and then clipped at the command limit
   (:func:`clip_moments`: exact moments; by Stein's lemma exact cross-covariances);
2. the model's one-step moments (:data:`sysid.simulate.Step`) at the regressor
   ``r = (x_t..x_{t-L_y+1}, u_t..u_{t-L_u+1})`` give ``x_{t+1}`` (plus the feedback noise),
   and its gain ``Cov(w, x_{t+1}) = Cov(w, r) G`` the covariance with everything else;
3. the window shifts.

No approximation enters beyond moment matching itself and, between two clipped commands,
:func:`clip_moments`' covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from sysid.gp.linalg import NotPositiveDefinite
from sysid.simulate import Step

_SQRT_2PI = math.sqrt(2 * math.pi)


def clip_moments(mean: Tensor, cov: Tensor, limit: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``clip(u, -limit, limit)`` for ``u ~ N(mean, cov)``: a plant's saturation.

    With ``u_i = m_i + s_i z``, ``clip(u_i) - m_i = s_i clip(z, a_i, b_i)`` for
    ``a_i = (-l_i - m_i) / s_i``, ``b_i = (l_i - m_i) / s_i``, whose moments are closed forms
    in the standard normal's ``Phi`` and ``phi``: the means and variances are exact. By
    Stein's lemma ``Cov(x, clip(u)) = Cov(x, u) C`` exactly for any ``x`` jointly Gaussian
    with ``u``, ``C = diag(P(|u_i| < l_i))``. Between two clipped commands the covariance is
    ``C_i Cov(u_i, u_j) C_j`` (exact when neither saturates, an approximation otherwise; the
    matrix stays positive semi-definite since ``Var(clip u_i) >= C_i^2 Var(u_i)``).

    Args:
        mean: ``(Du,)``.
        cov: ``(Du, Du)``.
        limit: ``(Du,)``.

    Returns:
        Mean ``(Du,)``, covariance ``(Du, Du)`` of the clipped command, and ``C`` ``(Du, Du)``.
    """
    var = torch.diagonal(cov)
    # a floor far below any command's resolution keeps a deterministic command finite
    sd = torch.sqrt(var.clamp_min(0.0) + (1e-12 * limit) ** 2)
    a, b = (-limit - mean) / sd, (limit - mean) / sd
    below, above = torch.special.ndtr(a), torch.special.ndtr(-b)
    pdf_a, pdf_b = torch.exp(-a * a / 2) / _SQRT_2PI, torch.exp(-b * b / 2) / _SQRT_2PI
    inside = 1 - below - above
    z_mean = a * below + b * above + pdf_a - pdf_b  # E[clip(z, a, b)]
    z_square = a * a * below + b * b * above + inside + a * pdf_a - b * pdf_b
    out_mean = mean + sd * z_mean
    out_var = sd * sd * (z_square - z_mean * z_mean).clamp_min(0.0)
    factor = torch.diag(inside)
    out_cov = factor @ cov @ factor
    out_cov = out_cov - torch.diag(out_cov.diagonal()) + torch.diag(out_var)
    return out_mean, out_cov, factor


@dataclass(frozen=True)
class LinearFeedback:
    """``u_t = clip(F_c c_{t-1} + F_y y_t + f_t)``, ``c_t = A_c c_{t-1} + A_y y_t + a_t``: a
    linear controller with memory ``c`` ``(M,)`` on the measured outputs ``y_t`` ``(Dy,)``
    (module docstring); ``f`` and ``a`` may vary with the step (a time-varying goal)."""

    memory_gain: Tensor
    """``F_c``, ``(Du, M)``."""
    output_gain: Tensor
    """``F_y``, ``(Du, Dy)``."""
    offset: Tensor
    """``f_t``: ``(Du,)`` for every step, or ``(H, Du)`` one row per step."""
    memory_transition: Tensor
    """``A_c``, ``(M, M)``."""
    memory_input: Tensor
    """``A_y``, ``(M, Dy)``."""
    memory_offset: Tensor
    """``a_t``: ``(M,)`` or ``(H, M)``."""
    limit: Tensor | None = None
    """Command limits ``(Du,)``; ``None``: unclipped."""

    @classmethod
    def static(cls, gain: Tensor, offset: Tensor) -> LinearFeedback:
        """``u = W y + b`` without memory or limit (``W`` ``(Du, Dy)``, ``b`` ``(Du,)``):
        exact Gaussian propagation (eq. 74)."""
        du, dy = gain.shape
        return cls(
            memory_gain=gain.new_zeros(du, 0), output_gain=gain, offset=offset,
            memory_transition=gain.new_zeros(0, 0), memory_input=gain.new_zeros(0, dy),
            memory_offset=gain.new_zeros(0),
        )  # fmt: skip

    @property
    def memory_dim(self) -> int:
        return int(self.memory_transition.shape[0])

    def offsets(self, t: int) -> tuple[Tensor, Tensor]:
        """``(f_t, a_t)``."""
        f, a = self.offset, self.memory_offset
        return (f[t] if f.ndim == 2 else f), (a[t] if a.ndim == 2 else a)


@dataclass(frozen=True)
class ClosedLoopMoments:
    """Marginals along ``H`` closed-loop steps; rows from ``lost_from`` on are ``inf``."""

    x_mean: Tensor
    """Model outputs ``(H + 1, Dy)``, the first row the start's ``x_t``."""
    x_var: Tensor
    u_mean: Tensor
    """Commands ``(H, Du)``."""
    u_var: Tensor
    next_mean: Tensor
    """Joint mean of ``(x_{t+1}, u_t)`` per step, ``(H, Dy + Du)``."""
    next_cov: Tensor
    """Their joint covariance, ``(H, Dy + Du, Dy + Du)``."""
    lost_from: int | None
    """The first step whose state variance left ``max_var`` (or was not finite) or whose
    moments could not be computed (a covariance no jitter makes positive definite), or
    ``None``."""


def _selection(columns: list[int], size: int, dtype: torch.dtype) -> Tensor:
    out = torch.zeros(len(columns), size, dtype=dtype)
    out[torch.arange(len(columns)), torch.as_tensor(columns, dtype=torch.long)] = 1.0
    return out


def _joined(
    mean: Tensor, cov: Tensor, new_mean: Tensor, new_cov: Tensor, cross: Tensor
) -> tuple[Tensor, Tensor]:
    """The joint of ``(w, z)`` from ``w``'s moments, ``z``'s and ``Cov(w, z)``."""
    return torch.cat([mean, new_mean]), torch.cat(
        [torch.cat([cov, cross], 1), torch.cat([cross.T, new_cov], 1)]
    )


def closed_loop(
    step: Step,
    feedback: LinearFeedback,
    start_mean: Tensor,
    start_cov: Tensor,
    steps: int,
    *,
    history_y: int,
    history_u: int,
    feedback_noise: Tensor,
    output_noise: Tensor,
    given_commands: Tensor | None = None,
    max_var: float = math.inf,
) -> ClosedLoopMoments:
    """Propagate the loop of the module docstring over ``steps`` steps.

    Args:
        step: the model's one-step moments in gain form.
        feedback: the controller.
        start_mean: ``s_0`` ``(n,)``, ``n = L_y Dy + (L_u - 1) Du + M``.
        start_cov: ``(n, n)``.
        steps: ``H``.
        history_y: ``L_y``.
        history_u: ``L_u`` (at least 1: the commands enter the model).
        feedback_noise: variance added to each prediction before it enters the window
            (GP-NARX: observation noise; MSGP: process noise), ``(Dy,)``.
        output_noise: the measurement's noise ``R`` on top of ``x`` (MSGP: observation
            noise; GP-NARX: zero), ``(Dy,)``.
        given_commands: the first ``K`` commands, known (a recording's, open loop),
            ``(K, Du)``; the controller's memory still follows the measurements.
        max_var: a state variance beyond which the loop counts as lost (the later rows are
            ``inf``, not NaN from an unstable closed loop).

    Returns:
        The marginals and, per step, the joint moments of ``(x_{t+1}, u_t)``.
    """
    dy = int(feedback_noise.shape[0])
    du = int(feedback.output_gain.shape[0])
    mem = feedback.memory_dim
    if history_u < 1:
        raise ValueError("the commands must enter the model: L_u >= 1")
    ny, nu = history_y * dy, (history_u - 1) * du
    n = ny + nu + mem
    if start_mean.shape != (n,) or start_cov.shape != (n, n):
        raise ValueError(
            f"start {tuple(start_mean.shape)}, {tuple(start_cov.shape)} does not fit "
            f"L_y={history_y}, L_u={history_u}, Dy={dy}, Du={du}, M={mem}"
        )
    dtype = start_mean.dtype
    given = 0 if given_commands is None else int(given_commands.shape[0])
    # the joint before the command, J = (s_t, v_t), and the maps out of it
    nj = n + dy
    y_map = _selection(list(range(dy)), nj, dtype) + _selection(list(range(n, nj)), nj, dtype)
    memory = _selection(list(range(ny + nu, n)), nj, dtype)
    pre_map = feedback.memory_gain @ memory + feedback.output_gain @ y_map  # (Du, nj)
    memory_map = feedback.memory_transition @ memory + feedback.memory_input @ y_map
    # after the command, (J, u_t); the regressor and the next state pick from (J, u_t, x_{t+1})
    size = nj + du + dy
    regressor = _selection(
        list(range(ny)) + list(range(nj, nj + du)) + list(range(ny, ny + nu)), nj + du, dtype
    )
    # next: x_{t+1}, x_t..x_{t-L_y+2}, then the L_u - 1 newest of u_t, u_{t-1}, ...
    commands = (list(range(nj, nj + du)) + list(range(ny, ny + nu)))[:nu]
    shift = _selection(list(range(nj + du, size)) + list(range(ny - dy)) + commands, size, dtype)
    to_next = torch.cat([shift, torch.nn.functional.pad(memory_map, (0, du + dy))])
    report = _selection(list(range(nj + du, size)) + list(range(nj, nj + du)), size, dtype)
    noise_cov = torch.diag(output_noise)
    feedback_cov = torch.diag(feedback_noise)
    mean, cov = start_mean, start_cov
    x_means, x_vars = [mean[:dy]], [cov.diagonal()[:dy]]
    u_means: list[Tensor] = []
    u_vars: list[Tensor] = []
    next_means: list[Tensor] = []
    next_covs: list[Tensor] = []
    lost_from = None
    for t in range(steps):
        f_t, a_t = feedback.offsets(t)
        j_mean = torch.cat([mean, mean.new_zeros(dy)])
        j_cov = torch.block_diag(cov, noise_cov)  # type: ignore[no-untyped-call]
        if t < given:
            assert given_commands is not None
            u_mean, u_cov = given_commands[t], j_cov.new_zeros(du, du)
            su = j_cov.new_zeros(nj, du)
        else:
            pre_mean = pre_map @ j_mean + f_t
            pre_cov = pre_map @ j_cov @ pre_map.T
            jac = torch.eye(du, dtype=dtype)
            u_mean, u_cov = pre_mean, pre_cov
            if feedback.limit is not None:
                u_mean, u_cov, jac = clip_moments(pre_mean, pre_cov, feedback.limit)
            su = j_cov @ pre_map.T @ jac  # Cov(J, u_t)
        a_mean, a_cov = _joined(j_mean, j_cov, u_mean, u_cov, su)
        r_mean, r_cov = regressor @ a_mean, regressor @ a_cov @ regressor.T
        try:
            x_mean, x_cov, gain = step(r_mean[None], ((r_cov + r_cov.T) / 2)[None])
        except NotPositiveDefinite:  # rounding made the state's covariance indefinite
            lost_from = t
            break
        x_cov = (x_cov[0] + x_cov[0].T) / 2 + feedback_cov
        cross = a_cov @ regressor.T @ gain[0]  # Cov((J, u_t), x_{t+1})
        f_mean, f_cov = _joined(a_mean, a_cov, x_mean[0], x_cov, cross)
        offset = torch.cat([mean.new_zeros(ny + nu), a_t])
        next_mean, next_cov = report @ f_mean, report @ f_cov @ report.T
        if not (torch.isfinite(next_mean).all() and torch.isfinite(next_cov).all()):
            lost_from = t  # this step's own moments overflowed: none of it is kept
            break
        mean = to_next @ f_mean + offset
        cov = to_next @ f_cov @ to_next.T
        cov = (cov + cov.T) / 2
        x_means.append(x_mean[0])
        x_vars.append(x_cov.diagonal())
        u_means.append(u_mean)
        u_vars.append(u_cov.diagonal())
        next_means.append(next_mean)
        next_covs.append(next_cov)
        if not (torch.isfinite(cov).all() and cov.diagonal().max() < max_var):
            lost_from = t + 1
            break
    missing = steps - len(u_means)
    if missing:
        x_lost = torch.full((dy,), math.inf, dtype=dtype)
        u_lost = torch.full((du,), math.inf, dtype=dtype)
        x_means += [x_lost] * missing
        x_vars += [x_lost] * missing
        u_means += [u_lost] * missing
        u_vars += [u_lost] * missing
        next_means += [torch.full((dy + du,), math.inf, dtype=dtype)] * missing
        next_covs += [torch.full((dy + du, dy + du), math.inf, dtype=dtype)] * missing
    return ClosedLoopMoments(
        torch.stack(x_means), torch.stack(x_vars), torch.stack(u_means), torch.stack(u_vars),
        torch.stack(next_means), torch.stack(next_covs), lost_from,
    )  # fmt: skip
