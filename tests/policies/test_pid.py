"""The PID as a linear feedback with memory equals the direct discrete PID."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.pid import (
    GainSchedule,
    PIDController,
    PIDStructure,
    cartpole_structure,
    pid_feedback,
)

DT = 0.04


def direct_pid(theta: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """Eq. 32 per loop of the cartpole structure, written out by hand."""
    kp_x, ki_x, kd_x, kp_th, kd_th = theta
    u = []
    for t in range(len(errors)):
        e = errors[t]
        previous = errors[t - 1] if t > 0 else errors[0]
        integral = DT * errors[: t + 1].sum(0)
        derivative = (e - previous) / DT
        u.append(
            kp_x * e[0] + ki_x * integral[0] + kd_x * derivative[0]
            + kp_th * e[1] + kd_th * derivative[1]
        )  # fmt: skip
    return np.array(u)


def test_the_linear_feedback_reproduces_the_direct_pid_step_by_step() -> None:
    rng = np.random.default_rng(0)
    structure = cartpole_structure()
    theta = rng.standard_normal(5)
    y = rng.standard_normal((50, 3))  # 3 outputs; errors on outputs 2 and 0
    goal = rng.standard_normal((50, 2))
    expected = direct_pid(theta, goal - y[:, [2, 0]])

    fb = pid_feedback(structure, torch.as_tensor(theta), (2, 0), 3, DT, torch.as_tensor(goal),
                      None)  # fmt: skip
    memory = torch.cat([torch.as_tensor(goal[0] - y[0, [2, 0]]), torch.zeros(2)])  # eq. 45
    for t in range(50):
        y_t = torch.as_tensor(y[t])
        f_t, a_t = fb.offsets(t)
        u = fb.memory_gain @ memory + fb.output_gain @ y_t + f_t
        assert float(u[0]) == pytest.approx(expected[t], rel=1e-11, abs=1e-11)
        memory = fb.memory_transition @ memory + fb.memory_input @ y_t + a_t

    controller = PIDController(structure, theta, DT, (2, 0), goal=lambda t: goal[round(t / DT)])
    applied = [controller(t * DT, y[t])[0] for t in range(50)]
    np.testing.assert_allclose(applied, expected, rtol=1e-12, atol=1e-12)


def test_errors_in_a_moving_frame_follow_the_direct_pid_step_by_step() -> None:
    """A per-step error map P_t (errors in the frame of a turning goal, as a race car's
    lateral and heading errors): the linear feedback and the plant's controller both give
    the direct PID law on e_t = g_t - P_t y_t."""
    rng = np.random.default_rng(1)
    structure = cartpole_structure()
    theta = rng.standard_normal(5)
    y = rng.standard_normal((50, 3))
    goal = rng.standard_normal((50, 2))
    angle = np.linspace(0.0, 3.0, 50)
    maps = np.stack([[[-np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]] for a in angle])
    errors = goal - np.einsum("tij,tj->ti", maps, y)
    expected = direct_pid(theta, errors)

    fb = pid_feedback(structure, torch.as_tensor(theta), (0, 1), 3, DT, torch.as_tensor(goal),
                      None, error_map=torch.as_tensor(maps))  # fmt: skip
    memory = torch.cat([torch.as_tensor(errors[0]), torch.zeros(2)])  # eq. 45
    for t in range(50):
        y_t = torch.as_tensor(y[t])
        f_t, a_t = fb.offsets(t)
        output_gain, memory_input = fb.output_gains(t)
        u = fb.memory_gain @ memory + output_gain @ y_t + f_t
        assert float(u[0]) == pytest.approx(expected[t], rel=1e-11, abs=1e-11)
        memory = fb.memory_transition @ memory + memory_input @ y_t + a_t

    controller = PIDController(structure, theta, DT, (0, 1), goal=lambda t: goal[round(t / DT)],
                               error_map=lambda t: maps[round(t / DT)])  # fmt: skip
    applied = [controller(t * DT, y[t])[0] for t in range(50)]
    np.testing.assert_allclose(applied, expected, rtol=1e-12, atol=1e-12)


def test_scheduled_gains_are_affine_in_the_scheduling_output() -> None:
    """``K(y) = K(theta_0) + sigma(y) K(theta_1)``: the plant's controller gives the direct
    PID of each half's gains combined per step, and the feedback's scheduled part holds the
    slope's linear law and ``sigma``'s map."""
    rng = np.random.default_rng(2)
    structure = cartpole_structure()
    base, slope = rng.standard_normal(5), rng.standard_normal(5)
    y = rng.standard_normal((50, 3))
    goal = rng.standard_normal((50, 2))
    schedule = GainSchedule(output=1, reference=0.5, scale=2.0)
    sigma = (y[:, 1] - 0.5) / 2.0
    errors = goal - y[:, [2, 0]]
    expected = direct_pid(base, errors) + sigma * direct_pid(slope, errors)
    theta = np.concatenate([base, slope])
    controller = PIDController(structure, theta, DT, (2, 0), goal=lambda t: goal[round(t / DT)],
                               schedule=schedule)  # fmt: skip
    applied = [controller(t * DT, y[t])[0] for t in range(50)]
    np.testing.assert_allclose(applied, expected, rtol=1e-12, atol=1e-12)

    fb = pid_feedback(structure, torch.as_tensor(theta), (2, 0), 3, DT, torch.as_tensor(goal),
                      None, schedule=schedule)  # fmt: skip
    alone = pid_feedback(structure, torch.as_tensor(slope), (2, 0), 3, DT,
                         torch.as_tensor(goal), None)  # fmt: skip
    assert fb.scheduled is not None
    torch.testing.assert_close(fb.scheduled.output_gain, alone.output_gain)
    torch.testing.assert_close(fb.scheduled.memory_gain, alone.memory_gain)
    y_t = torch.as_tensor(y[7])
    assert float(fb.scheduled.weight @ y_t + fb.scheduled.bias) == pytest.approx(sigma[7])
    with pytest.raises(ValueError, match="2 x 5"):
        PIDController(structure, base, DT, (2, 0), schedule=schedule)
    with pytest.raises(ValueError, match="positive"):
        GainSchedule(1, 0.0, 0.0)


def test_structures_refuse_wrong_shapes() -> None:
    with pytest.raises(ValueError, match="do not fit the structure"):
        cartpole_structure().gain_matrix(torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="outside K"):
        PIDStructure(1, 2, (("Kp", 0, 6),))
    with pytest.raises(ValueError, match="share one gain entry"):
        PIDStructure(1, 2, (("a", 0, 1), ("b", 0, 1)))
