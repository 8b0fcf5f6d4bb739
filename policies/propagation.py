"""Long-term prediction of a PID-controlled plant through a learned model (PILCO-PID).

One Gaussian is carried over the whole closed-loop state

    s_t = (y_t, ..., y_{t-L_y+1}, u_{t-1}, ..., u_{t-L_u+1}, e_{t-1}, I_{t-1})

(the NARX window of measured outputs and past commands, and the PID memory of eq. 33) by
:func:`sysid.closed_loop.closed_loop`, the one closed-loop propagation of Deft: the PID
(:func:`policies.pid.pid_feedback`, eqs. 35-41) is linear in ``s_t`` and the goal, the plant
clips the command at its limit (exact moments), and the model's one-step moments at the
regressor give ``y_{t+1}`` and, through their gain, its covariance with everything else. The
start is the plant's: every lag of the window one draw of the reset state, the memory
``e_{-1} = e_0`` moving with it (eq. 45, no derivative kick). The expected saturating cost
(eq. 55) of ``(e_{t+1}, u_t)`` is summed along the horizon; everything is differentiable in
the gains.

The model is any one-step model in gain form (:data:`sysid.simulate.Step`), PILCO-PID's the
GP-NARX of :class:`sysid.narx.GPNARX` on the change ``y_{t+1} - y_t`` with a linear part
(thesis Sec. 4.3.1, "GP setup").

Shapes: ``Dy`` outputs, ``Du`` commands, ``De`` controlled outputs (``error_index``),
``H`` horizon steps.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from policies.cost import expected_saturating_cost
from policies.pid import GainSchedule, PIDStructure, error_selection, pid_feedback
from sysid.closed_loop import apply_map, closed_loop
from sysid.simulate import Step


@dataclass(frozen=True)
class ClosedLoopSetup:
    """Everything but the gains: model, NARX layout, PID structure, goal and cost."""

    step: Step
    """The model's one-step moments of ``y_{t+1}`` at the regressor
    ``(y_t..y_{t-L_y+1}, u_t..u_{t-L_u+1})`` (for example :meth:`sysid.narx.GPNARX.step`)."""
    noise: Tensor
    """Observation noise variances of the measured outputs, ``(Dy,)``."""
    history_y: int
    history_u: int
    structure: PIDStructure
    error_index: tuple[int, ...]
    dt: float
    """Controller (and model) period, s."""
    limit: Tensor
    """Command limits ``(Du,)``."""
    error_weight: Tensor
    """``Q`` on the errors, ``(De, De)``."""
    command_weight: Tensor
    """``R`` on the commands, ``(Du, Du)``."""
    schedule: GainSchedule | None = None
    """Gains affine in a measured output (``theta`` ``(2 P,)``), or ``None``."""

    @property
    def output_dim(self) -> int:
        return int(self.noise.shape[0])

    @property
    def input_dim(self) -> int:
        return int(self.limit.shape[0])


@dataclass(frozen=True)
class ClosedLoopPrediction:
    """Marginals along the horizon, per pair of a start and a goal trajectory (a leading
    ``K``) or of the one pair."""

    y_mean: Tensor
    """``(K, H + 1, Dy)``, the first row the start."""
    y_var: Tensor
    u_mean: Tensor
    """``(K, H, Du)``."""
    u_var: Tensor
    cost: Tensor
    """Expected cost per step ``(K, H)``."""


def predict(
    setup: ClosedLoopSetup,
    theta: Tensor,
    y_window: Tensor,
    u_window: Tensor,
    goal: Tensor,
    window_var: Tensor | None = None,
    max_var: float = 1e4,
    error_map: Tensor | None = None,
) -> ClosedLoopPrediction:
    """Closed-loop moments over ``H = goal.shape[-2]`` steps from ``K`` pairs of a start
    distribution and a goal trajectory at once (thesis eqs. 51-54: the policy search sums
    their expected costs), one batched propagation; without the leading ``K`` the one pair's,
    without it in the result too.

    Args:
        setup: the problem.
        theta: gains ``(P,)``, or ``(2 P,)`` with ``setup.schedule``.
        y_window: the last ``L_y`` measured outputs, newest first, ``(K, L_y, Dy)``.
        u_window: the last ``L_u - 1`` commands, newest first, ``(K, L_u - 1, Du)``.
        goal: desired controlled outputs per step, ``(K, H, De)`` (``goal[:, 0]`` now).
        window_var: variance of the start ``y_0``, ``(K, Dy)``, one draw shared by every lag
            of the window (default: the sensor noise).
        max_var: a state variance beyond which a pair's prediction counts as lost: its later
            steps cost 1 and their moments are reported as ``inf``.
        error_map: errors ``e_t = goal_t - P_t y_t`` in a frame that moves with the goal,
            ``P_t`` ``(K, H, De, Dy)`` (:func:`policies.pid.pid_feedback`); default the
            selection of ``setup.error_index``. The cost is on these errors.

    Returns:
        Predicted outputs, commands and the expected cost per step.
    """
    single = y_window.ndim == 2
    if single:
        y_window, u_window, goal = y_window[None], u_window[None], goal[None]
        window_var = None if window_var is None else window_var[None]
        error_map = None if error_map is None else error_map[None]
    dy, du, de = setup.output_dim, setup.input_dim, len(setup.error_index)
    ly, lu = setup.history_y, setup.history_u
    pairs, horizon = int(goal.shape[0]), int(goal.shape[1])
    if lu < 1:
        raise ValueError("the commands must enter the model: L_u >= 1")
    if y_window.shape != (pairs, ly, dy) or u_window.shape != (pairs, lu - 1, du):
        raise ValueError(
            f"windows {tuple(y_window.shape)}, {tuple(u_window.shape)} do not fit "
            f"K={pairs}, L_y={ly}, L_u={lu}, Dy={dy}, Du={du}"
        )
    if error_map is not None and error_map.shape != (pairs, horizon, de, dy):
        raise ValueError(
            f"error map {tuple(error_map.shape)} does not fit K={pairs}, H={horizon}, "
            f"De={de}, Dy={dy}"
        )
    ny, nu = ly * dy, (lu - 1) * du
    f64 = torch.float64
    var = setup.noise.expand(pairs, dy) if window_var is None else window_var
    pick = error_selection(setup.error_index, dy, f64) if error_map is None else error_map
    first = pick if error_map is None else pick[:, 0]  # (De, Dy) or per pair
    # s_0 is linear in one draw of the start y_0 ~ N(y_window[0], diag(var)): the plant starts
    # at rest, so every lag of the window is that draw (fully correlated), the past commands
    # are zero, and eq. 45's memory e_{-1} = g_0 - P y_0 (no derivative kick), I_{-1} = 0
    start = torch.zeros(*first.shape[:-2], ny + nu + 2 * de, dy, dtype=f64)
    start[..., :ny, :] = torch.eye(dy, dtype=f64).repeat(ly, 1)
    start[..., ny + nu : ny + nu + de, :] = -first
    e0 = goal[:, 0] - apply_map(first, y_window[:, 0])
    mean = torch.cat([y_window.reshape(pairs, -1), u_window.reshape(pairs, -1), e0,
                      torch.zeros(pairs, de, dtype=f64)], -1)  # fmt: skip
    feedback = pid_feedback(setup.structure, theta, setup.error_index, dy, setup.dt, goal,
                            setup.limit, error_map, setup.schedule)  # fmt: skip
    loop = closed_loop(
        setup.step, feedback, mean, (start * var[:, None, :]) @ start.mT, horizon,
        history_y=ly, history_u=lu, feedback_noise=setup.noise,
        output_noise=torch.zeros_like(setup.noise), max_var=max_var,
    )  # fmt: skip
    # the cost of (e_{t+1}, u_t) (eq. 55): e_{t+1} = g_{t+1} - P_{t+1} x_{t+1}
    if error_map is None:
        cost_map = torch.block_diag(-pick, torch.eye(du, dtype=f64))  # type: ignore[no-untyped-call]
    else:
        cost_map = torch.zeros(pairs, horizon, de + du, dy + du, dtype=f64)
        cost_map[..., :de, :dy] = -torch.cat([pick[:, 1:], pick[:, -1:]], 1)
        cost_map[..., de:, dy:] = torch.eye(du, dtype=f64)
    next_goal = torch.cat([goal[:, 1:], goal[:, -1:]], 1)
    c_mean = apply_map(cost_map, loop.next_mean)
    c_mean = c_mean + torch.cat([next_goal, torch.zeros(pairs, horizon, du, dtype=f64)], -1)
    c_cov = cost_map @ loop.next_cov @ cost_map.mT
    weight = torch.block_diag(setup.error_weight, setup.command_weight)  # type: ignore[no-untyped-call]
    steps = torch.tensor([horizon if k is None else k for k in loop.lost_from])
    kept = torch.arange(horizon)[None] < steps[:, None]  # (K, H)

    def expected_cost(mask: Tensor) -> Tensor:
        # lost steps' moments are inf: replaced before the expectation, so that neither the
        # cost nor its gradient sees them
        safe_mean = torch.where(mask[..., None], c_mean, 0.0)
        safe_cov = torch.where(mask[..., None, None], c_cov, torch.eye(de + du, dtype=f64))
        return expected_saturating_cost(safe_mean, safe_cov, torch.zeros_like(c_mean), weight)

    cost = expected_cost(kept)
    if not (finite := torch.isfinite(cost) | ~kept).all():
        # a covariance left indefinite by rounding has no expected cost: lost from there,
        # recomputed without those steps (their NaN would reach the gradient)
        kept = kept & (torch.cumsum((~finite).long(), 1) == 0)
        cost = expected_cost(kept)
    # lost: every later step costs 1 (the saturating cost's limit) instead of overflowing
    # the moments of an unstable closed loop into NaN
    cost = torch.where(kept, cost, 1.0)
    out = ClosedLoopPrediction(loop.x_mean, loop.x_var, loop.u_mean, loop.u_var, cost)
    if single:
        return ClosedLoopPrediction(
            **{f.name: getattr(out, f.name)[0] for f in dataclasses.fields(out)}
        )
    return out
