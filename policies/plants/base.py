"""What a plant is to the policy code: commands in, noisy measured outputs out, at a fixed
period, with safety limits that end an episode; and a recorded rollout."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

Controller = Callable[[float, NDArray[np.float64]], NDArray[np.float64]]
"""``(t, y (Dy,)) -> command (Du,)``, called once per control period."""


@dataclass(frozen=True)
class Signal:
    """A plant channel: name and unit."""

    name: str
    unit: str


class Plant(Protocol):
    """A controlled system sampled every :attr:`dt` seconds."""

    name: str
    dt: float
    """Control and measurement period, s."""
    episode_seconds: float
    inputs: tuple[Signal, ...]
    outputs: tuple[Signal, ...]
    command_limit: NDArray[np.float64]
    """Commands are clipped to ``+/- command_limit``, shape ``(Du,)``."""

    def reset(self, initial_state: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Start an episode; returns the first measured outputs ``(Dy,)``."""
        ...

    def step(self, command: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        """Apply a command for one period; returns the next measurement and whether a safety
        limit ended the episode."""
        ...


@dataclass(frozen=True)
class Rollout:
    """One episode: the measurement at each step and the (clipped) command applied after it."""

    t: NDArray[np.float64]
    """Time, shape ``(T,)``."""
    u: NDArray[np.float64]
    """Applied commands, shape ``(T, Du)``."""
    y: NDArray[np.float64]
    """Measured outputs, shape ``(T, Dy)``."""
    terminated: bool
    """A safety limit ended the episode before its full length."""

    @property
    def seconds(self) -> float:
        """Interaction time of the episode."""
        return float(len(self.t) * (self.t[1] - self.t[0])) if len(self.t) > 1 else 0.0


def run_episode(
    plant: Plant,
    controller: Controller,
    seconds: float | None = None,
    initial_state: NDArray[np.float64] | None = None,
) -> Rollout:
    """Run ``controller`` on ``plant`` until the episode ends or a safety limit stops it.

    Raises:
        ValueError: when the controller returns a command of the wrong shape or NaN.
    """
    steps = round((seconds or plant.episode_seconds) / plant.dt)
    y = plant.reset(initial_state)
    ts, us, ys = [], [], []
    terminated = False
    for k in range(steps):
        t = k * plant.dt
        command = np.asarray(controller(t, y), dtype=np.float64)
        if command.shape != plant.command_limit.shape or not np.isfinite(command).all():
            raise ValueError(
                f"plant '{plant.name}': command {command!r} at t={t:.2f} s is not a finite "
                f"vector of shape {plant.command_limit.shape}"
            )
        command = np.clip(command, -plant.command_limit, plant.command_limit)
        ts.append(t)
        us.append(command)
        ys.append(y)
        y, stop = plant.step(command)
        if stop:
            terminated = True
            break
    return Rollout(np.array(ts), np.array(us), np.array(ys), terminated)


def white_noise_rollouts(
    plant: Plant, episodes: int, command_std: float, seed: int
) -> list[Rollout]:
    """``episodes`` episodes under commands drawn i.i.d. from ``N(0, command_std^2)`` each
    period (clipped to the limit), seeded: identification data that excites every input."""
    rng = np.random.default_rng(seed)
    noise = lambda t, y: rng.normal(0.0, command_std, plant.command_limit.shape)  # noqa: E731
    return [run_episode(plant, noise) for _ in range(episodes)]
