"""Gymnasium's MuJoCo ``InvertedPendulum-v5`` behind the :class:`~policies.plants.base.Plant`
interface: the command is its actuator force (+/- 3), the measurement its cart position and
pole angle; Gymnasium's termination (``|theta| > 0.2 rad``) ends the episode."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from policies.plants.base import Signal


class GymInvertedPendulum:
    """``InvertedPendulum-v5`` (25 Hz, 1000 steps per episode)."""

    name: str = "inverted-pendulum"
    inputs: tuple[Signal, ...] = (Signal("cart_force", "N"),)
    outputs: tuple[Signal, ...] = (Signal("cart_position", "m"), Signal("pole_angle", "rad"))

    def __init__(self, seed: int = 0) -> None:
        self.env = gym.make("InvertedPendulum-v5")
        self.dt = float(self.env.unwrapped.dt)  # type: ignore[attr-defined]
        steps = self.env.spec.max_episode_steps if self.env.spec else 1000
        self.episode_seconds = float(steps or 1000) * self.dt
        self.command_limit = np.asarray(self.env.action_space.high, dtype=np.float64)  # type: ignore[attr-defined]
        self.seed = seed
        self.episodes = 0

    def reset(self, initial_state: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Gymnasium's randomized start (seeded per episode), or ``initial_state``
        (x, theta, x_dot, theta_dot)."""
        observation, _ = self.env.reset(seed=self.seed + self.episodes)
        self.episodes += 1
        if initial_state is not None:
            unwrapped = self.env.unwrapped
            unwrapped.set_state(initial_state[:2], initial_state[2:])  # type: ignore[attr-defined]
            observation = np.asarray(initial_state)
        return np.asarray(observation[:2], dtype=np.float64)

    def step(self, command: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        action = np.clip(command, -self.command_limit, self.command_limit).astype(np.float32)
        observation, _, terminated, _, _ = self.env.step(action)
        return np.asarray(observation[:2], dtype=np.float64), bool(terminated)
