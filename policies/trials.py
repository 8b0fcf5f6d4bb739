"""Trials of a tuned controller beyond the training task: an impulse on the pole and a slow
sinusoidal cart target (the time-varying goal of the thesis' Sec. 4.2.4 and Fig. 16)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from policies.pid import PIDController, PIDStructure
from policies.pilco_pid import HeldPlant
from policies.plants.base import Rollout, run_episode
from policies.plants.cartpole_lag import CartpoleLag


@dataclass(frozen=True)
class TrialResult:
    rollout: Rollout
    survived: bool
    """No safety limit ended the episode."""
    error_rms: NDArray[np.float64]
    """RMS error per controlled output over the last half of the episode."""


def _run(
    plant: CartpoleLag, hold: int, structure: PIDStructure, theta: NDArray[np.float64],
    seconds: float, goal: object = None, push_at: float | None = None, push: float = 0.0,
) -> TrialResult:  # fmt: skip
    held = HeldPlant(plant, hold)
    controller = PIDController(structure, theta, held.dt, (0, 1), goal=goal)

    def with_push(t: float, y: NDArray[np.float64]) -> NDArray[np.float64]:
        if push_at is not None and abs(t - push_at) < held.dt / 2:
            plant.push(push)
        return controller(t, y)  # the plant clips

    rollout = run_episode(held, with_push, seconds=seconds, initial_state=np.zeros(4))
    desired = np.array([controller.desired(t) for t in rollout.t])
    half = len(rollout.t) // 2
    error = rollout.y[half:] - desired[half:]
    return TrialResult(rollout, not rollout.terminated, np.sqrt((error**2).mean(0)))


def impulse_trial(
    structure: PIDStructure, theta: NDArray[np.float64], *, seed: int = 0, hold: int = 4,
    angular_velocity: float = 0.5, at: float = 2.0, seconds: float = 10.0,
) -> TrialResult:  # fmt: skip
    """Balance, hit the pole with ``angular_velocity`` rad/s at ``at`` s, keep balancing."""
    return _run(
        CartpoleLag(seed), hold, structure, theta, seconds, push_at=at, push=angular_velocity
    )


def tracking_trial(
    structure: PIDStructure, theta: NDArray[np.float64], *, seed: int = 0, hold: int = 4,
    amplitude: float = 0.1, period: float = 10.0, seconds: float = 20.0,
) -> TrialResult:  # fmt: skip
    """Follow the cart target ``amplitude sin(2 pi t / period)`` with the pole upright."""

    def goal(t: float) -> NDArray[np.float64]:
        return np.array([amplitude * math.sin(2 * math.pi * t / period), 0.0])

    return _run(CartpoleLag(seed), hold, structure, theta, seconds, goal=goal)


def largest_push(
    structure: PIDStructure, theta: NDArray[np.float64], *, seed: int = 0, hold: int = 4,
    pushes: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0),
) -> float:  # fmt: skip
    """The largest impulse in ``pushes`` (rad/s) that :func:`impulse_trial` survives with the
    pole back within 1 deg RMS; 0 if none."""
    best = 0.0
    for push in pushes:
        trial = impulse_trial(structure, theta, seed=seed, hold=hold, angular_velocity=push)
        if not (trial.survived and trial.error_rms[1] < math.radians(1.0)):
            break
        best = push
    return best
