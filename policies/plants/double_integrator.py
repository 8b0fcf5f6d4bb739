"""``double-integrator``: ``x'' = u`` with a sensor on ``x`` only, exact zero-order-hold
discretization. A linear plant with known good PD controllers, to test the learning loop."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from policies.plants.base import Signal


class DoubleIntegrator:
    """Position ``x`` driven by its acceleration; starts at ``x = 1`` at rest.

    Args:
        seed: seeds the sensor noise.
        noise: std of the position sensor.
    """

    name: str = "double-integrator"
    dt: float = 0.1
    episode_seconds: float = 10.0
    inputs: tuple[Signal, ...] = (Signal("acceleration", "m/s^2"),)
    outputs: tuple[Signal, ...] = (Signal("position", "m"),)
    position_limit = 5.0

    def __init__(self, seed: int = 0, *, noise: float = 0.005) -> None:
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.command_limit = np.array([2.0])
        self.state = np.zeros(2)

    def reset(self, initial_state: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        self.state = np.array([1.0, 0.0]) if initial_state is None else np.asarray(initial_state)
        return self.state[:1] + self.noise * self.rng.standard_normal(1)

    def step(self, command: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        a, h = float(command[0]), self.dt
        x, v = self.state
        self.state = np.array([x + h * v + 0.5 * h * h * a, v + h * a])
        measured = self.state[:1] + self.noise * self.rng.standard_normal(1)
        return measured, bool(abs(self.state[0]) > self.position_limit)
