"""The augmented-state PID equals the direct discrete PID; Gaussians pass through exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.pid import (
    PIDController,
    PIDStructure,
    augmentation_matrix,
    cartpole_structure,
    initial_pid_state,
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


def test_augmented_state_reproduces_the_direct_pid_step_by_step() -> None:
    rng = np.random.default_rng(0)
    structure = cartpole_structure()
    theta = rng.standard_normal(5)
    x = rng.standard_normal((50, 3))  # a 3-dim state; errors on components 2 and 0
    goal = rng.standard_normal((50, 2))
    errors = goal - x[:, [2, 0]]
    expected = direct_pid(theta, errors)

    m = augmentation_matrix(3, [2, 0], DT)
    k = structure.gain_matrix(torch.as_tensor(theta))
    previous, integral = initial_pid_state(torch.as_tensor(errors[0]))
    for t in range(50):
        z = torch.cat([torch.as_tensor(x[t]), previous, integral, torch.as_tensor(goal[t])])
        augmented = m @ z
        pid_inputs = augmented[-6:]  # e_t, I_t, D_t
        u = k @ pid_inputs
        assert float(u[0]) == pytest.approx(expected[t], rel=1e-12, abs=1e-12)
        previous, integral = augmented[-6:-4], augmented[-4:-2]  # z_{t+1} parts (eq. 44)

    controller = PIDController(structure, theta, DT, (2, 0), goal=lambda t: goal[round(t / DT)])
    applied = [controller(t * DT, x[t])[0] for t in range(50)]
    np.testing.assert_allclose(applied, expected, rtol=1e-12, atol=1e-12)


def test_gaussian_through_augmentation_and_pid_law_matches_monte_carlo() -> None:
    rng = np.random.default_rng(1)
    structure = cartpole_structure()
    k = structure.gain_matrix(torch.as_tensor(rng.standard_normal(5)))
    m = augmentation_matrix(2, [0, 1], DT)
    dim = m.shape[1]
    root = rng.standard_normal((dim, dim)) * 0.3
    cov = torch.as_tensor(root @ root.T + 0.01 * np.eye(dim))
    mean = torch.as_tensor(rng.standard_normal(dim))
    policy = torch.cat([torch.zeros(1, dim), k], dim=1)  # u from the last 6 entries of z~
    out = torch.cat([m, (policy[:, : m.shape[0]] @ m)])  # (z~, u) as one linear map
    closed_mean, closed_cov = out @ mean, out @ cov @ out.T
    samples = rng.multivariate_normal(mean.numpy(), cov.numpy(), size=200_000)
    mapped = samples @ out.numpy().T
    se = np.sqrt(np.diag(closed_cov.numpy()) / len(samples))
    assert np.all(np.abs(mapped.mean(0) - closed_mean.numpy()) < 5 * se)
    c = closed_cov.numpy()
    # standard error of a sample covariance: sqrt((s_ii s_jj + s_ij^2) / N)
    cov_se = np.sqrt((np.outer(np.diag(c), np.diag(c)) + c**2) / len(samples))
    assert np.all(np.abs(np.cov(mapped.T) - c) < 5 * cov_se)


def test_structures_refuse_wrong_shapes() -> None:
    with pytest.raises(ValueError, match="do not fit the structure"):
        cartpole_structure().gain_matrix(torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="outside K"):
        PIDStructure(1, 2, (("Kp", 0, 6),))
    with pytest.raises(ValueError, match="share one gain entry"):
        PIDStructure(1, 2, (("a", 0, 1), ("b", 0, 1)))
