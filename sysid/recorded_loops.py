"""Free simulations of recorded stretches, each under the policy that produced it, batched.

A model trained on closed-loop data (MSGP, thesis eq. 66) is scored on how well it predicts
each recording when its own predictions drive the recording's controller. A stretch starts
from ``L = max(L_u, L_y)`` recorded outputs and the recorded commands before them; its
command at ``t = L - 1`` is the recorded one, later ones the policy's (a closed loop,
:func:`sysid.closed_loop.closed_loop`) or, without a policy, the recorded ones replayed.
Stretches of one length run as one batch: each its own gains, memory and replayed commands.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from sysid.closed_loop import LinearFeedback, closed_loop
from sysid.simulate import Predictive, Step

Policy = LinearFeedback
"""A linear feedback on the measured outputs, the same at every step: memoryless
(:meth:`LinearFeedback.static`) or with memory (a PID, :func:`policies.pid.pid_feedback`),
optionally clipped. Its memory starts at zero with the recording and follows the recorded
outputs up to where the prediction starts (for a PID that is eq. 45's start: ``e_{-1}``
only enters the first command, which is the recording's)."""
Segment = tuple[Tensor, Tensor, Policy | None, Tensor | None]
"""A stretch to predict: inputs ``(T, Du)``, outputs ``(T, Dy)`` (at least the first ``L``),
the policy that produced them and its memory ``(M,)`` before the command at ``t = L - 1``
(:func:`policy_memories`), or ``None`` for both (open loop)."""


def _check_constant(policy: Policy) -> None:
    if policy.varies or policy.offset.ndim > 1 or policy.memory_offset.ndim > 1:
        raise ValueError("a recording's policy must be the same at every step (a fixed goal)")
    if policy.scheduled is not None or policy.memory_gain.ndim > 2:
        raise ValueError("a recording's policy must be one linear feedback, not scheduled")


def policy_memories(policy: Policy, y: Tensor) -> Tensor:
    """The policy's memory ``c`` after each prefix of the outputs ``y`` ``(t, Dy)``:
    ``(t + 1, M)``, row ``k`` after ``y[:k]``, by ``c_t = A_c c_{t-1} + A_y y_t + a`` from
    ``c = 0`` (:data:`Policy`)."""
    _check_constant(policy)
    memories = [y.new_zeros(policy.memory_dim)]
    for row in y:
        memory = policy.memory_transition @ memories[-1] + policy.memory_input @ row
        memories.append(memory + policy.memory_offset)
    return torch.stack(memories)


def segment_loops(
    step: Step,
    segments: list[Segment],
    history_y: int,
    history_u: int,
    *,
    feedback_noise: Tensor,
    output_noise: Tensor,
    init_var: Tensor,
) -> list[Predictive]:
    """One batched propagation of segments of one length ``T``.

    Args:
        step: the model's one-step moments.
        segments: the stretches (:data:`Segment`), every one ``T`` inputs long; their
            policies share the memory's transition and the command limit.
        history_y: ``L_y``.
        history_u: ``L_u``.
        feedback_noise: variance fed back with each prediction, ``(Dy,)``.
        output_noise: variance on top of the predicted outputs (the measurement), ``(Dy,)``.
        init_var: variance of the given outputs, independent per lag, ``(Dy,)``.

    Returns:
        Per segment the prediction ``(T, Dy)`` with its joint covariance; the first ``L``
        rows are the given outputs.
    """
    lag = max(history_y, history_u)
    length = int(segments[0][0].shape[0])
    if any(int(u.shape[0]) != length for u, _, _, _ in segments) or length <= lag:
        raise ValueError(f"segments of one length above the history {lag} are batched")
    policies = [p for _, _, p, _ in segments if p is not None]
    for policy in policies:
        _check_constant(policy)
    first = policies[0] if policies else None
    mem = 0 if first is None else first.memory_dim

    def same(a: Tensor | None, b: Tensor | None) -> bool:
        return a is b or (a is not None and b is not None and torch.equal(a, b))

    if first is not None and any(
        p.memory_dim != mem or not same(p.memory_transition, first.memory_transition)
        or not same(p.limit, first.limit) for p in policies
    ):  # fmt: skip
        raise ValueError("the policies of one batch differ in their memory or command limit")
    u0, y0 = segments[0][0], segments[0][1]
    du, dy, dtype = int(u0.shape[1]), int(y0.shape[1]), u0.dtype
    steps = length - lag

    def per_loop(value: Tensor) -> Tensor:  # held over the steps
        return value.expand(steps, *value.shape)

    rows: list[tuple[Tensor, ...]] = []
    for u, _, recorded, _ in segments:
        if recorded is None:  # the recorded commands, replayed by a feedback that sees nothing
            rows.append((u.new_zeros(du, mem), per_loop(u.new_zeros(du, dy)),
                         u[lag - 1 : length - 1], per_loop(u.new_zeros(mem, dy)),
                         per_loop(u.new_zeros(mem))))  # fmt: skip
        else:
            rows.append((recorded.memory_gain, per_loop(recorded.output_gain),
                         per_loop(recorded.offset), per_loop(recorded.memory_input),
                         per_loop(recorded.memory_offset)))  # fmt: skip
    memory_gain, output_gain, offset, memory_input, memory_offset = (
        torch.stack(column) for column in zip(*rows, strict=True)
    )
    feedback = LinearFeedback(
        memory_gain=memory_gain, output_gain=output_gain, offset=offset,
        memory_transition=u0.new_zeros(0, 0) if first is None else first.memory_transition,
        memory_input=memory_input, memory_offset=memory_offset,
        limit=None if first is None else first.limit,
    )  # fmt: skip
    ly, lu = history_y, history_u
    starts = []
    for u, y, _, memory in segments:
        window = torch.flip(y[lag - ly : lag], [0]).reshape(-1)
        commands = torch.flip(u[lag - lu : lag - 1], [0]).reshape(-1)
        starts.append(torch.cat([window, commands, u.new_zeros(mem) if memory is None else memory]))
    loops = len(segments)
    start_cov = torch.zeros(loops, starts[0].numel(), starts[0].numel(), dtype=dtype)
    start_cov[:, : ly * dy, : ly * dy] = torch.diag(init_var.repeat(ly))
    given = torch.stack([u[lag - 1 : lag] for u, _, _, _ in segments])
    loop = closed_loop(
        step, feedback, torch.stack(starts), start_cov, steps, history_y=ly, history_u=lu,
        feedback_noise=feedback_noise, output_noise=output_noise, given_commands=given,
    )  # fmt: skip
    # next_cov's first block is Cov(x_{t+1}), the fed-back noise included
    head = torch.diag(init_var).expand(lag, dy, dy)
    out = []
    for k, (_, y, _, _) in enumerate(segments):
        cov = torch.cat([head, loop.next_cov[k, :, :dy, :dy] + torch.diag(output_noise)])
        out.append(Predictive(mean=torch.cat([y[:lag], loop.x_mean[k, 1:]]),
                              var=cov.diagonal(dim1=1, dim2=2), cov=cov))  # fmt: skip
    return out


def predict_segments(
    segments: list[Segment],
    lag: int,
    open_loop: Callable[[Tensor, Tensor], Predictive],
    closed_loops: Callable[[list[Segment]], list[Predictive]],
    batch_open: bool,
) -> list[Predictive]:
    """Predictions of ``segments`` in their order: open-loop ones by ``open_loop(u, y_init)``
    unless ``batch_open``; the others by ``closed_loops``, one call per length."""
    out: list[Predictive | None] = [None] * len(segments)
    groups: dict[int, list[int]] = {}
    for i, (u, y, policy, _) in enumerate(segments):
        if policy is None and not batch_open:
            out[i] = open_loop(u, y[:lag])
        else:
            groups.setdefault(int(u.shape[0]), []).append(i)
    for members in groups.values():
        predictions = closed_loops([segments[i] for i in members])
        for i, prediction in zip(members, predictions, strict=True):
            out[i] = prediction
    return [p for p in out if p is not None]
