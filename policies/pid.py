"""Multivariate PID control as a linear feedback with memory (PILCO-PID).

The physical state is augmented by the PID's memory ``(e_{t-1}, dT sum_{tau<t} e_tau)``
(eq. 33); with the desired state ``x_des,t`` (eq. 34) every quantity the PID law needs is a
linear function of the measurement and that memory (eqs. 35-40), and the controller is
``u_t = K(theta) (e_t, I_t, D_t)`` (eq. 41) with structural zeros in ``K`` (eqs. 42-43).
Because every step is linear, a Gaussian over the loop's state stays Gaussian up to the
plant's clip (:func:`pid_feedback`, propagated by :func:`sysid.closed_loop.closed_loop`).

Shapes: ``Dx`` physical state, ``De`` error (a subset of the state chosen by
``error_index``), ``Du`` commands.

References:
    Doerr (2021), Sec. 4.1-4.2, eqs. 29-45.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sysid.closed_loop import LinearFeedback, ScheduledGains


@dataclass(frozen=True)
class PIDStructure:
    """Which entries of ``K`` (``Du x 3 De``, columns ``[e, I, D]``) are free parameters.

    Args:
        num_inputs: ``Du``.
        num_errors: ``De``.
        entries: per parameter, in ``theta``'s order, its name and ``(row, column)`` in ``K``;
            all other entries are structural zeros.
    """

    num_inputs: int
    num_errors: int
    entries: tuple[tuple[str, int, int], ...]

    def __post_init__(self) -> None:
        places = [(r, c) for _, r, c in self.entries]
        if len(set(places)) != len(places):
            raise ValueError("two PID parameters share one gain entry")
        for name, row, col in self.entries:
            if not (0 <= row < self.num_inputs and 0 <= col < 3 * self.num_errors):
                raise ValueError(
                    f"gain '{name}' at ({row}, {col}) is outside K of shape "
                    f"({self.num_inputs}, {3 * self.num_errors})"
                )

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(name for name, _, _ in self.entries)

    @property
    def num_parameters(self) -> int:
        return len(self.entries)

    def gain_matrix(self, theta: Tensor) -> Tensor:
        """``K(theta)``, shape ``(Du, 3 De)``, differentiable in ``theta`` ``(P,)``.

        Raises:
            ValueError: when ``theta`` has the wrong length.
        """
        if theta.shape != (self.num_parameters,):
            raise ValueError(
                f"gains of shape {tuple(theta.shape)} do not fit the structure "
                f"{self.names} ({self.num_parameters} parameters)"
            )
        rows = torch.as_tensor([r for _, r, _ in self.entries], dtype=torch.long)
        cols = torch.as_tensor([c for _, _, c in self.entries], dtype=torch.long)
        gains = torch.zeros(self.num_inputs, 3 * self.num_errors, dtype=theta.dtype)
        return gains.index_put((rows, cols), theta)


@dataclass(frozen=True)
class GainSchedule:
    """Gains affine in one measured output (thesis eq. 57 with ``K(x)`` linear in a
    scheduling variable): ``K(y) = K(theta_0) + sigma(y) K(theta_1)`` with
    ``sigma(y) = (y[output] - reference) / scale`` and ``theta = (theta_0, theta_1)``, both
    of the one :class:`PIDStructure` (so ``2 P`` parameters). ``reference`` and ``scale``
    are chosen so that ``sigma`` spans about ``[-1, 1]`` over the operating range: the
    gains' natural units (:func:`policies.pilco_pid.gain_scale`) then hold for both."""

    output: int
    reference: float
    scale: float

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ValueError(f"the gain schedule's scale must be positive, not {self.scale}")

    def variable(self, y: NDArray[np.float64]) -> float:
        """``sigma(y)`` of the measurement ``y`` ``(Dy,)``."""
        return float((y[self.output] - self.reference) / self.scale)


def parameter_count(structure: PIDStructure, schedule: GainSchedule | None) -> int:
    """Length of ``theta``: ``P``, or ``2 P`` when scheduled."""
    return structure.num_parameters * (1 if schedule is None else 2)


def cartpole_structure() -> PIDStructure:
    """The thesis' PID (cart position) + PD (pole angle) on one acceleration command, errors
    ``(x, theta)``: ``theta = (Kp_x, Ki_x, Kd_x, Kp_theta, Kd_theta)`` (eq. 43, Sec. 4.3.1)."""
    # columns of K: e_x, e_theta, I_x, I_theta, D_x, D_theta
    entries = (
        ("Kp_x", 0, 0),
        ("Ki_x", 0, 2),
        ("Kd_x", 0, 4),
        ("Kp_theta", 0, 1),
        ("Kd_theta", 0, 5),
    )
    return PIDStructure(1, 2, entries)


def error_selection(error_index: tuple[int, ...], output_dim: int, dtype: torch.dtype) -> Tensor:
    """``P`` ``(De, Dy)`` picking the controlled outputs: ``e = g - P y``."""
    pick = torch.zeros(len(error_index), output_dim, dtype=dtype)
    pick[torch.arange(len(error_index)), torch.as_tensor(error_index)] = 1.0
    return pick


def pid_feedback(
    structure: PIDStructure,
    theta: Tensor,
    error_index: tuple[int, ...],
    output_dim: int,
    dt: float,
    goal: Tensor,
    limit: Tensor | None,
    error_map: Tensor | None = None,
    schedule: GainSchedule | None = None,
) -> LinearFeedback:
    """The PID law of eq. 32 as a linear feedback with memory ``c = (e_{t-1}, I_{t-1})``
    (eqs. 33-40): with ``e_t = g_t - P y_t``, ``I_t = I_{t-1} + dT e_t`` and
    ``D_t = (e_t - e_{t-1}) / dT``, the command ``K_p e_t + K_i I_t + K_d D_t`` is

        ``[-K_d / dT, K_i] c + (K_p + dT K_i + K_d / dT) (g_t - P y_t)``

    and ``c_t = (g_t - P y_t, I_{t-1} + dT (g_t - P y_t))``; the plant's clip at ``limit``.

    Args:
        structure: the gain structure.
        theta: gains ``(P,)``, differentiable.
        error_index: the controlled outputs (``De``).
        output_dim: ``Dy``.
        dt: controller period, s.
        goal: desired controlled outputs, ``(De,)`` for every step (a feedback that is the
            same at every step), ``(H, De)`` per step, or per loop of a batch ``(K, H, De)``.
        limit: command limits ``(Du,)``, or ``None``.
        error_map: ``P`` per step, ``(H, De, Dy)`` or ``(K, H, De, Dy)``: errors in a frame
            that moves with the goal (a race car's lateral error is the normal of the
            target's heading times the position error), ``goal`` in that frame; default the
            selection of ``error_index``.
        schedule: gains affine in a measured output, ``theta`` ``(2 P,)``: the law above
            with ``theta_0`` plus ``sigma(y_t)`` times it with ``theta_1``
            (:class:`sysid.closed_loop.ScheduledGains`; the memory does not depend on them).
    """
    if schedule is not None:
        count = structure.num_parameters
        if theta.shape != (2 * count,):
            raise ValueError(
                f"scheduled gains of shape {tuple(theta.shape)} do not fit 2 x {count} "
                f"parameters of {structure.names}"
            )
        base, slope = (
            pid_feedback(structure, part, error_index, output_dim, dt, goal, limit, error_map)
            for part in (theta[:count], theta[count:])
        )
        weight = torch.zeros(output_dim, dtype=goal.dtype)
        weight[schedule.output] = 1 / schedule.scale
        return dataclasses.replace(base, scheduled=ScheduledGains(
            weight=weight, bias=torch.tensor(-schedule.reference / schedule.scale,
                                             dtype=goal.dtype),
            memory_gain=slope.memory_gain, output_gain=slope.output_gain, offset=slope.offset,
        ))  # fmt: skip
    de, dtype = len(error_index), goal.dtype
    k = structure.gain_matrix(theta)
    kp, ki, kd = k[:, :de], k[:, de : 2 * de], k[:, 2 * de :]
    pick = error_selection(error_index, output_dim, dtype) if error_map is None else error_map
    now = kp + dt * ki + kd / dt  # acts on e_t
    zeros, eye = torch.zeros(de, de, dtype=dtype), torch.eye(de, dtype=dtype)
    return LinearFeedback(
        memory_gain=torch.cat([-kd / dt, ki], 1),
        output_gain=-now @ pick,
        offset=goal @ now.T,
        memory_transition=torch.cat([torch.cat([zeros, zeros], 1), torch.cat([zeros, eye], 1)]),
        memory_input=torch.cat([-pick, -dt * pick], -2),
        memory_offset=torch.cat([goal, dt * goal], -1),
        limit=limit,
    )


@dataclass
class PIDController:
    """The discrete PID law of eq. 32 run on a plant (deterministic, stateful).

    Args:
        structure: the gain structure.
        theta: gains ``(P,)``.
        dt: controller period, s.
        error_index: which measured outputs are controlled (``De``).
        goal: desired outputs ``(t) -> (De,)``; ``None``: zero.
        error_map: ``(t) -> P_t`` ``(De, Dy)``, errors ``goal(t) - P_t y`` in a frame that
            moves with the goal (:func:`pid_feedback`); ``None``: ``error_index``'s outputs.
        schedule: gains affine in a measured output (``theta`` ``(2 P,)``), or ``None``.
    """

    structure: PIDStructure
    theta: NDArray[np.float64]
    dt: float
    error_index: tuple[int, ...]
    goal: object = None
    error_map: object = None
    schedule: GainSchedule | None = None

    def __post_init__(self) -> None:
        theta = torch.as_tensor(self.theta)
        count = self.structure.num_parameters
        if self.schedule is not None and theta.shape != (2 * count,):
            raise ValueError(
                f"scheduled gains need 2 x {count} parameters, not {tuple(theta.shape)}"
            )
        self.gains = self.structure.gain_matrix(theta[:count]).numpy()
        # K(theta_1), zero for a static PID
        self.slope = self.structure.gain_matrix(theta[count:]).numpy() if self.schedule else 0.0
        self.previous: NDArray[np.float64] | None = None
        self.integral = np.zeros(len(self.error_index))

    def desired(self, t: float) -> NDArray[np.float64]:
        if callable(self.goal):
            return np.asarray(self.goal(t), dtype=np.float64)
        return np.zeros(len(self.error_index))

    def __call__(self, t: float, y: NDArray[np.float64]) -> NDArray[np.float64]:
        if callable(self.error_map):
            error = self.desired(t) - np.asarray(self.error_map(t), dtype=np.float64) @ y
        else:
            error = self.desired(t) - y[list(self.error_index)]
        if self.previous is None:
            self.previous = error  # eq. 45
        self.integral = self.integral + self.dt * error
        derivative = (error - self.previous) / self.dt
        self.previous = error
        gains = self.gains
        if self.schedule is not None:
            gains = gains + self.schedule.variable(y) * self.slope
        command: NDArray[np.float64] = gains @ np.concatenate([error, self.integral, derivative])
        return command
