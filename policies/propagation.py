"""Long-term prediction of a PID-controlled plant through a GP-NARX model (PILCO-PID).

One Gaussian is carried over the whole closed-loop state

    s_t = (y_t, ..., y_{t-L_y+1}, u_{t-1}, ..., u_{t-L_u+1}, e_{t-1}, I_{t-1})

(the NARX window of measured outputs and past commands, and the PID memory of eq. 33).
Each step (thesis Fig. 12): the PID inputs ``(e_t, I_t, D_t)`` are linear in ``s_t`` and the
goal (eqs. 35-40), the command ``u_t = squash(K (e_t, I_t, D_t))`` has exact moments
(sine squashing to the command limit), the GP's next output ``y_{t+1}`` is moment matched at
the regressor ``(y_t, ..., u_t, ...)``, and its covariance with everything else follows from
the moment-matching gain ``V`` (``Cov[w, y] = Cov[w, r] V``) without approximations beyond
moment matching itself. The expected saturating cost (eq. 55) of ``(e_{t+1}, u_t)`` is summed
along the horizon. Everything is differentiable in the gains.

The model is any one-step model in gain form (:data:`sysid.simulate.Step`), PILCO-PID's the
GP-NARX of :class:`sysid.narx.GPNARX` on the change ``y_{t+1} - y_t`` with a linear part
(thesis Sec. 4.3.1, "GP setup"): its moments at a Gaussian regressor are exact, and its gain
gives the next output's covariance with the whole closed-loop state.

Shapes: ``Dy`` outputs, ``Du`` commands, ``De`` controlled outputs (``error_index``),
``H`` horizon steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from policies.cost import clip_moments, expected_saturating_cost
from policies.pid import PIDStructure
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

    @property
    def output_dim(self) -> int:
        return int(self.noise.shape[0])

    @property
    def input_dim(self) -> int:
        return int(self.limit.shape[0])


@dataclass(frozen=True)
class ClosedLoopPrediction:
    """Marginals along the horizon."""

    y_mean: Tensor
    """``(H + 1, Dy)``, the first row the start."""
    y_var: Tensor
    u_mean: Tensor
    """``(H, Du)``."""
    u_var: Tensor
    cost: Tensor
    """Expected cost per step ``(H,)``."""


def _selection(rows: list[int], size: int) -> Tensor:
    out = torch.zeros(len(rows), size, dtype=torch.float64)
    out[torch.arange(len(rows)), torch.as_tensor(rows, dtype=torch.long)] = 1.0
    return out


def predict(
    setup: ClosedLoopSetup,
    theta: Tensor,
    y_window: Tensor,
    u_window: Tensor,
    goal: Tensor,
    window_var: Tensor | None = None,
    max_var: float = 1e4,
) -> ClosedLoopPrediction:
    """Closed-loop moments over ``H = goal.shape[0]`` steps.

    Args:
        setup: the problem.
        theta: gains ``(P,)``.
        y_window: the last ``L_y`` measured outputs, newest first, ``(L_y, Dy)``.
        u_window: the last ``L_u - 1`` commands, newest first, ``(L_u - 1, Du)``.
        goal: desired controlled outputs per step, ``(H, De)`` (``goal[0]`` now).
        window_var: variance of the start ``y_0``, ``(Dy,)``, one draw shared by every lag of
            the window (default: the sensor noise).
        max_var: a state variance beyond which the prediction counts as lost: later steps
            cost 1 and their moments are reported as ``inf``.

    Returns:
        Predicted outputs, commands and the expected cost per step.
    """
    dy, du, de = setup.output_dim, setup.input_dim, len(setup.error_index)
    ly, lu = setup.history_y, setup.history_u
    if lu < 1:
        raise ValueError("the commands must enter the model: L_u >= 1")
    if y_window.shape != (ly, dy) or u_window.shape != (lu - 1, du):
        raise ValueError(
            f"windows {tuple(y_window.shape)}, {tuple(u_window.shape)} do not fit "
            f"L_y={ly}, L_u={lu}, Dy={dy}, Du={du}"
        )
    ny, nu = ly * dy, (lu - 1) * du
    n = ny + nu + 2 * de
    f64 = torch.float64
    var = setup.noise if window_var is None else window_var
    # s_0 is linear in one draw of the start y_0 ~ N(y_window[0], diag(var)): the plant starts
    # at rest, so every lag of the window is that draw (fully correlated), the past commands
    # are zero, and eq. 45's memory e_{-1} = g_0 - P y_0 (no derivative kick), I_{-1} = 0
    start = torch.zeros(n, dy, dtype=f64)
    start[:ny] = torch.eye(dy, dtype=f64).repeat(ly, 1)
    start[ny + nu : ny + nu + de] = -torch.eye(dy, dtype=f64)[list(setup.error_index)]
    e0 = goal[0] - y_window[0, list(setup.error_index)]
    mean = torch.cat([y_window.reshape(-1), u_window.reshape(-1), e0, torch.zeros(de, dtype=f64)])
    cov = start @ torch.diag(var) @ start.T
    gains = setup.structure.gain_matrix(theta)
    # the current error's dependence on s: e_t = g_t - P s
    error_rows = _selection(list(setup.error_index), n)
    prev_rows = _selection(list(range(ny + nu, ny + nu + de)), n)
    int_rows = _selection(list(range(ny + nu + de, n)), n)
    # regressor (y window, u_t, u window) from the joint (s, u_t)
    regressor = _selection(
        list(range(ny)) + list(range(n, n + du)) + list(range(ny, ny + nu)), n + du
    )
    cost_weight = torch.block_diag(setup.error_weight, setup.command_weight)  # type: ignore[no-untyped-call]
    y_means, y_vars, u_means, u_vars, costs = [mean[:dy]], [cov.diagonal()[:dy]], [], [], []
    for t in range(goal.shape[0]):
        g = goal[t]
        # PID inputs (e, I, D) = A s + a (eqs. 35-37)
        a_rows = torch.cat(
            [-error_rows, int_rows - setup.dt * error_rows, (-error_rows - prev_rows) / setup.dt]
        )
        a_const = torch.cat([g, setup.dt * g, g / setup.dt])
        g_lin = gains @ a_rows  # (Du, n)
        pre_mean = g_lin @ mean + gains @ a_const
        pre_cov = g_lin @ cov @ g_lin.T
        u_mean, u_cov, jac = clip_moments(pre_mean, pre_cov, setup.limit)
        su = cov @ g_lin.T @ jac  # Cov(s, u)
        joint_mean = torch.cat([mean, u_mean])
        joint_cov = torch.cat([torch.cat([cov, su], 1), torch.cat([su.T, u_cov], 1)])
        r_mean, r_cov = regressor @ joint_mean, regressor @ joint_cov @ regressor.T
        next_mean, next_cov, gain = setup.step(r_mean[None], (r_cov + r_cov.T)[None] / 2)
        cov_joint_y = joint_cov @ regressor.T @ gain[0]  # Cov((s, u), y_{t+1})
        y_mean = next_mean[0]
        y_cov = (next_cov[0] + next_cov[0].T) / 2 + torch.diag(setup.noise)
        # the full joint (s, u_t, y_{t+1}) and the next state from it
        full_mean = torch.cat([joint_mean, y_mean])
        full_cov = torch.cat(
            [torch.cat([joint_cov, cov_joint_y], 1), torch.cat([cov_joint_y.T, y_cov], 1)]
        )
        size = n + du + dy
        pad = torch.zeros(de, du + dy, dtype=f64)
        e_map = torch.cat([-error_rows, pad], 1)  # e_t, from s
        i_map = torch.cat([int_rows - setup.dt * error_rows, pad], 1)  # I_t
        keep = (
            list(range(n + du, size))  # y_{t+1}
            + list(range(ny - dy))  # y_t .. y_{t-L_y+2}
            + list(range(n, n + du))  # u_t
            + list(range(ny, ny + nu - du))  # u_{t-1} .. u_{t-L_u+2}
        )
        step = torch.cat([_selection(keep, size), e_map, i_map])
        offset = torch.cat([torch.zeros(len(keep), dtype=f64), g, setup.dt * g])
        mean = step @ full_mean + offset
        cov = step @ full_cov @ step.T
        cov = (cov + cov.T) / 2
        # cost of the next error and this command (eq. 55)
        next_goal = goal[min(t + 1, goal.shape[0] - 1)]
        cost_map = torch.cat(
            [
                -_selection([n + du + k for k in setup.error_index], size),
                _selection(list(range(n, n + du)), size),
            ]
        )
        c_mean = cost_map @ full_mean + torch.cat([next_goal, torch.zeros(du, dtype=f64)])
        c_cov = cost_map @ full_cov @ cost_map.T
        costs.append(expected_saturating_cost(c_mean, c_cov, torch.zeros_like(c_mean), cost_weight))
        y_means.append(y_mean)
        y_vars.append(y_cov.diagonal())
        u_means.append(u_mean)
        u_vars.append(u_cov.diagonal())
        if not (torch.isfinite(cov).all() and cov.diagonal().max() < max_var):
            # lost: every later step costs 1 (the saturating cost's limit) instead of
            # overflowing the moments of an unstable closed loop into NaN
            done = len(costs)
            lost = torch.ones((), dtype=f64)
            costs += [lost] * (goal.shape[0] - done)
            lost_y = torch.full((dy,), float("inf"), dtype=f64)
            lost_u = torch.full((du,), float("inf"), dtype=f64)
            y_means += [lost_y] * (goal.shape[0] - done)
            y_vars += [lost_y] * (goal.shape[0] - done)
            u_means += [lost_u] * (goal.shape[0] - done)
            u_vars += [lost_u] * (goal.shape[0] - done)
            break
    return ClosedLoopPrediction(
        torch.stack(y_means), torch.stack(y_vars), torch.stack(u_means), torch.stack(u_vars),
        torch.stack(costs),
    )  # fmt: skip
