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

A gain-scheduled controller (:class:`ScheduledGains`, thesis eq. 57) adds
``sigma_t (G_c c_{t-1} + G_y y_t + g_t)`` with ``sigma_t`` linear in ``y_t``: the command is
then a quadratic form of the Gaussian state, whose mean, covariance and covariance with the
state are exact (:func:`bilinear_moments`). The one approximation it adds: from the clip
on, the joint of the state and that command is taken as the Gaussian with these moments
(the clip's Stein covariance and the model's step assume it).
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
        mean: ``(..., Du)``.
        cov: ``(..., Du, Du)``.
        limit: ``(Du,)``.

    Returns:
        Mean ``(..., Du)``, covariance ``(..., Du, Du)`` of the clipped command, and ``C``
        ``(..., Du, Du)``.
    """
    var = cov.diagonal(dim1=-2, dim2=-1)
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
    factor = torch.diag_embed(inside)
    out_cov = factor @ cov @ factor
    out_cov = out_cov - torch.diag_embed(out_cov.diagonal(dim1=-2, dim2=-1))
    out_cov = out_cov + torch.diag_embed(out_var)
    return out_mean, out_cov, factor


def bilinear_moments(
    mean: Tensor, cov: Tensor, schedule: Tensor, schedule_offset: Tensor,
    gain: Tensor, offset: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    r"""Exact moments of ``p q`` for ``w ~ N(mean, cov)``, ``p = b . w + beta`` (a scalar) and
    ``q = G w + g``: a gain that is affine in a scheduling variable ``p`` acting on a linear
    ``q`` (eq. 57). By Isserlis' theorem, with ``c = Cov(q, p) = G S b``:

    .. math::
        E[pq] = \mu_p \mu_q + c, \qquad
        Cov(w, pq) = S b \mu_q^T + \mu_p S G^T,

        Cov(pq) = (\mu_p^2 + \sigma_p^2) G S G^T + \mu_p (c \mu_q^T + \mu_q c^T)
                  + \sigma_p^2 \mu_q \mu_q^T + c c^T

    (the third central moments of a Gaussian vanish). ``pq`` is not Gaussian; these are its
    first two moments and its covariance with ``w``, all exact.

    Args:
        mean: ``(A, n)``.
        cov: ``(A, n, n)``.
        schedule: ``b`` ``(n,)``.
        schedule_offset: ``beta``, a scalar tensor.
        gain: ``G`` ``(Du, n)`` or per batch ``(A, Du, n)``.
        offset: ``g`` ``(A, Du)``.

    Returns:
        ``E[pq]`` ``(A, Du)``, ``Cov(pq)`` ``(A, Du, Du)`` and ``Cov(w, pq)`` ``(A, n, Du)``.
    """
    sb = cov @ schedule  # (A, n)
    p_mean, p_var = mean @ schedule + schedule_offset, sb @ schedule  # (A,)
    q_mean = apply_map(gain, mean) + offset
    sg = cov @ gain.mT  # (A, n, Du)
    c = apply_map(gain, sb)  # (A, Du)
    qq = gain @ sg
    outer = q_mean[:, :, None] * c[:, None, :]
    pq_cov = (
        (p_mean**2 + p_var)[:, None, None] * qq + p_mean[:, None, None] * (outer + outer.mT)
        + p_var[:, None, None] * q_mean[:, :, None] * q_mean[:, None, :]
        + c[:, :, None] * c[:, None, :]
    )  # fmt: skip
    cross = sb[:, :, None] * q_mean[:, None, :] + p_mean[:, None, None] * sg
    return p_mean[:, None] * q_mean + c, pq_cov, cross


def _at(value: Tensor, t: int, rank: int = 1) -> Tensor:
    """Step ``t``'s entry of a vector (``rank`` 1) or matrix (2) that holds for every step,
    or is given per step (one more leading dimension, ``H``) or per loop and step (``K, H``)."""
    return value.select(-rank - 1, t) if value.ndim > rank else value


@dataclass(frozen=True)
class ScheduledGains:
    """The part of a command whose gains scale with a scheduling variable
    ``sigma_t = w . y_t + w_0`` (a measured speed, normalized): ``sigma_t (G_c c_{t-1} + G_y
    y_t + g_t)``, added to :class:`LinearFeedback`'s linear command before the clip. The
    command is then no longer linear in the state; its mean, covariance and covariance with
    the state are exact (:func:`bilinear_moments`), and the loop carries it, from the clip
    on, as a Gaussian with those moments."""

    weight: Tensor
    """``w``, ``(Dy,)``."""
    bias: Tensor
    """``w_0``, a scalar tensor."""
    memory_gain: Tensor
    """``G_c``, ``(Du, M)``."""
    output_gain: Tensor
    """``G_y``, shaped as :attr:`LinearFeedback.output_gain`."""
    offset: Tensor
    """``g_t``, shaped as :attr:`LinearFeedback.offset`."""


@dataclass(frozen=True)
class LinearFeedback:
    """``u_t = clip(F_c c_{t-1} + F_y y_t + f_t)``, ``c_t = A_c c_{t-1} + A_y y_t + a_t``: a
    linear controller with memory ``c`` ``(M,)`` on the measured outputs ``y_t`` ``(Dy,)``
    (module docstring); ``f`` and ``a`` may vary with the step (a time-varying goal)."""

    memory_gain: Tensor
    """``F_c``, ``(Du, M)``, or per loop of a batch ``(K, Du, M)`` (each loop its own gains,
    :func:`sysid.recorded_loops.segment_loops`)."""
    output_gain: Tensor
    """``F_y``, ``(Du, Dy)``, or per step ``(H, Du, Dy)`` or ``(K, H, Du, Dy)`` (errors in a
    frame that moves with a time-varying goal)."""
    offset: Tensor
    """``f_t``: ``(Du,)`` for every step, ``(H, Du)`` one row per step, or ``(K, H, Du)``
    per loop of a batch (each loop its own goal)."""
    memory_transition: Tensor
    """``A_c``, ``(M, M)``."""
    memory_input: Tensor
    """``A_y``, ``(M, Dy)``, ``(H, M, Dy)`` or ``(K, H, M, Dy)``."""
    memory_offset: Tensor
    """``a_t``: ``(M,)``, ``(H, M)`` or ``(K, H, M)``."""
    limit: Tensor | None = None
    """Command limits ``(Du,)``; ``None``: unclipped."""
    scheduled: ScheduledGains | None = None
    """Gains that scale with a scheduling variable, or ``None``: a linear feedback."""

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
        """``(f_t, a_t)``: ``(Du,)`` and ``(M,)``, or per loop ``(K, Du)`` and ``(K, M)``."""
        return _at(self.offset, t), _at(self.memory_offset, t)

    def output_gains(self, t: int) -> tuple[Tensor, Tensor]:
        """``(F_y, A_y)`` at step ``t``: ``(Du, Dy)`` and ``(M, Dy)``, or per loop."""
        return _at(self.output_gain, t, 2), _at(self.memory_input, t, 2)

    @property
    def varies(self) -> bool:
        """Whether the gains on the measurement change with the step."""
        scheduled = self.scheduled is not None and self.scheduled.output_gain.ndim > 2
        return self.output_gain.ndim > 2 or self.memory_input.ndim > 2 or scheduled


@dataclass(frozen=True)
class ClosedLoopMoments:
    """Marginals along ``H`` closed-loop steps of ``K`` loops propagated together; a loop's
    rows from its ``lost_from`` on are ``inf``."""

    x_mean: Tensor
    """Model outputs ``(K, H + 1, Dy)``, the first row the start's ``x_t``."""
    x_var: Tensor
    u_mean: Tensor
    """Commands ``(K, H, Du)``."""
    u_var: Tensor
    next_mean: Tensor
    """Joint mean of ``(x_{t+1}, u_t)`` per step, ``(K, H, Dy + Du)``."""
    next_cov: Tensor
    """Their joint covariance, ``(K, H, Dy + Du, Dy + Du)``."""
    lost_from: tuple[int | None, ...]
    """Per loop, the first step whose state variance left ``max_var`` (or was not finite) or
    whose moments could not be computed (a covariance no jitter makes positive definite), or
    ``None``."""


def _selection(columns: list[int], size: int, dtype: torch.dtype) -> Tensor:
    out = torch.zeros(len(columns), size, dtype=dtype)
    out[torch.arange(len(columns)), torch.as_tensor(columns, dtype=torch.long)] = 1.0
    return out


def _joined(
    mean: Tensor, cov: Tensor, new_mean: Tensor, new_cov: Tensor, cross: Tensor
) -> tuple[Tensor, Tensor]:
    """The joint of ``(w, z)`` from ``w``'s moments ``(K, a)``, ``(K, a, a)``, ``z``'s
    ``(K, b)``, ``(K, b, b)`` and ``Cov(w, z)`` ``(K, a, b)``."""
    return torch.cat([mean, new_mean], -1), torch.cat(
        [torch.cat([cov, cross], -1), torch.cat([cross.mT, new_cov], -1)], -2
    )


def apply_map(matrix: Tensor, vectors: Tensor) -> Tensor:
    """``matrix`` ``(a, b)``, or one per vector ``(..., a, b)``, times ``vectors`` ``(..., b)``."""
    if matrix.ndim == 2:
        return vectors @ matrix.T
    return (matrix @ vectors[..., None])[..., 0]


def _symmetric(cov: Tensor) -> Tensor:
    return (cov + cov.mT) / 2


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
    """Propagate ``K`` loops of the module docstring over ``steps`` steps, batched: one
    controller and model, each loop its own start and, through the feedback's per-loop
    offsets and gains, its own goal and error frame. A lost loop leaves the batch; the
    others go on as they would alone (to rounding).

    Args:
        step: the model's one-step moments in gain form.
        feedback: the controller; its offsets and output gains fixed, per step or per loop
            and step (:class:`LinearFeedback`).
        start_mean: ``s_0`` ``(K, n)``, ``n = L_y Dy + (L_u - 1) Du + M``.
        start_cov: ``(K, n, n)``.
        steps: ``H``.
        history_y: ``L_y``.
        history_u: ``L_u`` (at least 1: the commands enter the model).
        feedback_noise: variance added to each prediction before it enters the window
            (GP-NARX: observation noise; MSGP: process noise), ``(Dy,)``.
        output_noise: the measurement's noise ``R`` on top of ``x`` (MSGP: observation
            noise; GP-NARX: zero), ``(Dy,)``.
        given_commands: the first ``G`` commands, known (a recording's, open loop),
            ``(G, Du)`` or ``(K, G, Du)``; the controller's memory still follows the
            measurements.
        max_var: a state variance beyond which a loop counts as lost (its later rows are
            ``inf``, not NaN from an unstable closed loop).

    Returns:
        The marginals and, per step, the joint moments of ``(x_{t+1}, u_t)``.
    """
    dy = int(feedback_noise.shape[0])
    du = int(feedback.output_gain.shape[-2])
    mem = feedback.memory_dim
    if history_u < 1:
        raise ValueError("the commands must enter the model: L_u >= 1")
    ny, nu = history_y * dy, (history_u - 1) * du
    n = ny + nu + mem
    loops = int(start_mean.shape[0]) if start_mean.ndim == 2 else 0
    if start_mean.shape != (loops, n) or start_cov.shape != (loops, n, n) or not loops:
        raise ValueError(
            f"start {tuple(start_mean.shape)}, {tuple(start_cov.shape)} does not fit "
            f"(K, n), (K, n, n) with n from L_y={history_y}, L_u={history_u}, Dy={dy}, "
            f"Du={du}, M={mem}"
        )
    dtype = start_mean.dtype
    given = 0 if given_commands is None else int(given_commands.shape[-2])
    # the joint before the command, J = (s_t, v_t), and the maps out of it
    nj = n + dy
    y_map = _selection(list(range(dy)), nj, dtype) + _selection(list(range(n, nj)), nj, dtype)
    memory = _selection(list(range(ny + nu, n)), nj, dtype)
    # after the command, (J, u_t); the regressor and the next state pick from (J, u_t, x_{t+1})
    size = nj + du + dy
    regressor = _selection(
        list(range(ny)) + list(range(nj, nj + du)) + list(range(ny, ny + nu)), nj + du, dtype
    )
    # next: x_{t+1}, x_t..x_{t-L_y+2}, then the L_u - 1 newest of u_t, u_{t-1}, ...
    commands = (list(range(nj, nj + du)) + list(range(ny, ny + nu)))[:nu]
    shift = _selection(list(range(nj + du, size)) + list(range(ny - dy)) + commands, size, dtype)

    scheduled = feedback.scheduled

    def maps(t: int) -> tuple[Tensor, Tensor, Tensor | None]:
        """The command's map ``(Du, nj)`` out of ``J``, the next state's ``(n, size)`` out
        of ``(J, u_t, x_{t+1})`` and the scheduled gains' map ``(Du, nj)`` at step ``t``
        (per loop when the gains vary)."""
        output_gain, memory_input = feedback.output_gains(t)
        pre = feedback.memory_gain @ memory + output_gain @ y_map
        memory_map = feedback.memory_transition @ memory + memory_input @ y_map
        memory_map = torch.nn.functional.pad(memory_map, (0, du + dy))
        to_next = torch.cat([shift.expand(*memory_map.shape[:-2], -1, -1), memory_map], -2)
        if scheduled is None:
            return pre, to_next, None
        gain = scheduled.memory_gain @ memory + _at(scheduled.output_gain, t, 2) @ y_map
        return pre, to_next, gain

    fixed_maps = None if feedback.varies else maps(0)
    report = _selection(list(range(nj + du, size)) + list(range(nj, nj + du)), size, dtype)
    noise_cov = torch.diag(output_noise)
    feedback_cov = torch.diag(feedback_noise)

    def advance(rows: Tensor, mean: Tensor, cov: Tensor, t: int) -> tuple[Tensor, ...]:
        """Step ``t`` of the loops ``rows`` from their state ``(A, n)``, ``(A, n, n)``."""
        a = int(rows.shape[0])
        f_t, a_t = (v.expand(loops, -1)[rows] for v in feedback.offsets(t))
        pre_map, to_next, scheduled_map = fixed_maps or maps(t)
        # per loop: the batch's rows
        pre_map = pre_map[rows] if pre_map.ndim == 3 else pre_map
        to_next = to_next[rows] if to_next.ndim == 3 else to_next
        j_mean = torch.cat([mean, mean.new_zeros(a, dy)], -1)
        j_cov = torch.cat(
            [torch.cat([cov, cov.new_zeros(a, n, dy)], -1),
             torch.cat([cov.new_zeros(a, dy, n), noise_cov.expand(a, dy, dy)], -1)], -2
        )  # fmt: skip
        if t < given:
            assert given_commands is not None
            u_mean = _at(given_commands, t).expand(loops, -1)[rows]
            u_cov, su = j_cov.new_zeros(a, du, du), j_cov.new_zeros(a, nj, du)
        else:
            pre_mean = apply_map(pre_map, j_mean) + f_t
            pre_cov = pre_map @ j_cov @ pre_map.mT
            s_cross = None
            if scheduled is not None and scheduled_map is not None:
                gain = scheduled_map[rows] if scheduled_map.ndim == 3 else scheduled_map
                s_mean, s_cov, s_cross = bilinear_moments(
                    j_mean, j_cov, scheduled.weight @ y_map, scheduled.bias, gain,
                    _at(scheduled.offset, t).expand(loops, -1)[rows],
                )  # fmt: skip
                linear_cross = pre_map @ s_cross  # Cov(linear part, scheduled part)
                pre_mean = pre_mean + s_mean
                pre_cov = _symmetric(pre_cov + linear_cross + linear_cross.mT + s_cov)
            jac = torch.eye(du, dtype=dtype).expand(a, du, du)
            u_mean, u_cov = pre_mean, pre_cov
            if feedback.limit is not None:
                u_mean, u_cov, jac = clip_moments(pre_mean, pre_cov, feedback.limit)
            # Cov(J, u_t), built after the clip: built before it, autograd accumulates the
            # static loop's gradients in another order, and L-BFGS amplifies that rounding
            pre_cross = j_cov @ pre_map.mT
            su = (pre_cross if s_cross is None else pre_cross + s_cross) @ jac
        a_mean, a_cov = _joined(j_mean, j_cov, u_mean, u_cov, su)
        r_mean, r_cov = a_mean @ regressor.T, regressor @ a_cov @ regressor.T
        x_mean, x_cov, gain = step(r_mean, _symmetric(r_cov))
        x_cov = _symmetric(x_cov) + feedback_cov
        cross = a_cov @ regressor.T @ gain  # Cov((J, u_t), x_{t+1})
        f_mean, f_cov = _joined(a_mean, a_cov, x_mean, x_cov, cross)
        offset = torch.cat([mean.new_zeros(a, ny + nu), a_t], -1)
        return (
            x_mean, x_cov.diagonal(dim1=-2, dim2=-1), u_mean, u_cov.diagonal(dim1=-2, dim2=-1),
            f_mean @ report.T, report @ f_cov @ report.T,
            apply_map(to_next, f_mean) + offset, _symmetric(to_next @ f_cov @ to_next.mT),
        )  # fmt: skip

    def fails_alone(k: int, mean: Tensor, cov: Tensor, t: int) -> bool:
        try:
            out = advance(torch.tensor([k]), mean[k : k + 1], cov[k : k + 1], t)
        except NotPositiveDefinite:
            return True
        return not (torch.isfinite(out[4]).all() and torch.isfinite(out[5]).all())

    mean, cov = start_mean, start_cov
    lost_from: list[int | None] = [None] * loops
    records: list[list[Tensor]] = [[] for _ in range(6)]  # x mean, var, u mean, var, next
    widths = ((dy,), (dy,), (du,), (du,), (dy + du,), (dy + du, dy + du))
    for t in range(steps):
        rows = torch.tensor([k for k in range(loops) if lost_from[k] is None], dtype=torch.long)
        if not len(rows):
            break
        while True:
            try:
                out = advance(rows, mean[rows], cov[rows], t)
                finite = torch.isfinite(out[4]).all(-1) & torch.isfinite(out[5]).flatten(1).all(-1)
                failing = [int(k) for k, ok in zip(rows, finite, strict=True) if not ok]
            except NotPositiveDefinite:  # rounding made some state's covariance indefinite
                failing = [int(k) for k in rows if fails_alone(int(k), mean, cov, t)]
                if not failing:
                    raise
            if not failing:
                break
            # these loops' own moments at step t overflowed or could not be computed: none of
            # it is kept, and the others' step is recomputed without them (no inf in the graph)
            for k in failing:
                lost_from[k] = t
            rows = torch.tensor([k for k in rows.tolist() if k not in failing], dtype=torch.long)
            if not len(rows):
                break
        if not len(rows):
            break
        for record, value, width in zip(records, out[:6], widths, strict=True):
            full = value.new_full((loops, *width), math.inf)
            record.append(full.index_copy(0, rows, value))
        mean, cov = mean.index_copy(0, rows, out[6]), cov.index_copy(0, rows, out[7])
        spread = cov[rows].diagonal(dim1=-2, dim2=-1)
        healthy = torch.isfinite(cov[rows]).flatten(1).all(-1) & (spread.max(-1).values < max_var)
        for k, ok in zip(rows.tolist(), healthy.tolist(), strict=True):
            if not ok:
                lost_from[k] = t + 1
    for record, width in zip(records, widths, strict=True):
        record += [start_mean.new_full((loops, *width), math.inf)] * (steps - len(record))
    x_mean, x_var, u_mean, u_var, next_mean, next_cov = (
        torch.stack(r, 1) if r else start_mean.new_zeros(loops, 0, *w)
        for r, w in zip(records, widths, strict=True)
    )
    return ClosedLoopMoments(
        torch.cat([start_mean[:, None, :dy], x_mean], 1),
        torch.cat([start_cov.diagonal(dim1=-2, dim2=-1)[:, None, :dy], x_var], 1),
        u_mean, u_var, next_mean, next_cov, tuple(lost_from),
    )  # fmt: skip
