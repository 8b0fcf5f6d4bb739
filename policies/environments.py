"""The policy-gradient benchmark environments (thesis Table 11) as Gymnasium environments with
the thesis' horizons, built by name.

``cartpole`` is MuJoCo ``InvertedPendulum-v5`` (horizon 100, reward 1 per step upright),
``mountaincar`` is ``MountainCarContinuous-v0`` (horizon 500), ``swimmer`` MuJoCo
``Swimmer-v5`` (horizon 1000), and ``cartpole-lag`` the PILCO-PID plant
(:mod:`policies.plants.cartpole_lag`) seen through the same interface. Any other Gymnasium
id with a continuous action box works too, at its registered horizon.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit
from numpy.typing import NDArray

from policies.plants.base import Plant, Rollout
from policies.plants.cartpole_lag import CartpoleLag
from policies.plants.learned import LearnedPlant, check_model_fits
from policies.trajectory_buffer import Trajectory
from sysid.persistence import TrainedModel


@dataclass(frozen=True)
class EnvironmentSpec:
    """What the benchmark knows about an environment."""

    gym_id: str
    horizon: int


ENVIRONMENTS: dict[str, EnvironmentSpec] = {
    "cartpole": EnvironmentSpec("InvertedPendulum-v5", 100),
    "mountaincar": EnvironmentSpec("MountainCarContinuous-v0", 500),
    "swimmer": EnvironmentSpec("Swimmer-v5", 1000),
    "cartpole-lag": EnvironmentSpec("deft/cartpole-lag", 500),
}


class CartpoleLagEnv(gym.Env[NDArray[np.float64], NDArray[np.float64]]):
    """The cartpole-lag plant as a Gymnasium environment.

    Observation: the last two measurements (cart position, pole angle) and their difference
    quotient, shape ``(6,)`` (the plant measures no velocities). Action: the commanded cart
    acceleration in m/s^2. Reward 1 per step inside the safety limits, minus a small
    penalty on the distance from the origin so that balancing in place is preferred.

    Args:
        make_plant: ``seed -> plant`` with the cartpole-lag interface (default: the MuJoCo
            plant; :func:`learned_env` puts a learned simulator there).
    """

    def __init__(self, make_plant: Callable[[int], Plant] = CartpoleLag) -> None:
        self.make_plant = make_plant
        self.plant = make_plant(0)
        limit = self.plant.command_limit.astype(np.float64)
        self.action_space = gym.spaces.Box(-limit, limit, dtype=np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float64)
        self.previous = np.zeros(2)

    def _observation(self, y: NDArray[np.float64]) -> NDArray[np.float64]:
        rate = (y - self.previous) / self.plant.dt
        observation = np.concatenate([y, self.previous, rate])
        self.previous = y
        return observation

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.plant = self.make_plant(seed)
        y = self.plant.reset()
        self.previous = y
        return self._observation(y), {}

    def step(
        self, action: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        y, terminated = self.plant.step(np.asarray(action, dtype=np.float64))
        reward = 1.0 - float(y[0] ** 2 / 0.3**2 + y[1] ** 2 / 0.5**2) / 2
        return self._observation(y), reward, terminated, False, {}


def plant_rollout(trajectory: Trajectory, plant: Plant) -> Rollout:
    """A :class:`CartpoleLagEnv` episode as a rollout of its plant: the measurement each
    observation starts with and the (clipped) command applied after it, so a policy's
    episodes can train a model like any recording. Termination is not recorded in a
    trajectory (a rollouts dataset does not use it)."""
    steps, outputs = len(trajectory.states), len(plant.outputs)
    limit = plant.command_limit
    return Rollout(
        t=np.arange(steps, dtype=np.float64) * plant.dt,
        u=np.clip(trajectory.actions, -limit, limit),
        y=trajectory.states[:, :outputs].copy(),
        terminated=False,
    )


def horizon_of(name: str) -> int:
    """The thesis' horizon of a benchmark environment, else the Gymnasium registration's."""
    if name in ENVIRONMENTS:
        return ENVIRONMENTS[name].horizon
    try:
        steps = gym.spec(name).max_episode_steps
    except gym.error.Error as error:
        known = ", ".join(ENVIRONMENTS)
        raise ValueError(
            f"unknown environment '{name}' (known: {known}, or a Gymnasium id)"
        ) from error
    if steps is None:
        raise ValueError(f"environment '{name}' has no time limit; give a horizon")
    return steps


def make_env(name: str, horizon: int | None = None) -> gym.Env[Any, Any]:
    """A fresh environment with a continuous action box, truncated at ``horizon`` steps
    (default: :func:`horizon_of`). ``name`` is a benchmark name or any Gymnasium id.

    Raises:
        ValueError: for an unknown name, a horizon below 1, or an environment whose action
            space is not a continuous box.
    """
    steps = _steps(name, horizon)
    if name == "cartpole-lag":
        inner: gym.Env[Any, Any] = CartpoleLagEnv()
    else:
        gym_id = ENVIRONMENTS[name].gym_id if name in ENVIRONMENTS else name
        inner = gym.make(gym_id).unwrapped
    check_continuous(inner, name)
    return TimeLimit(inner, max_episode_steps=steps)


def _steps(name: str, horizon: int | None) -> int:
    """The episode length: ``horizon``, by default :func:`horizon_of` ``name``; at least 1."""
    steps = horizon_of(name) if horizon is None else horizon
    if steps < 1:
        raise ValueError(f"environment '{name}': the horizon must be at least 1 step, got {steps}")
    return steps


def learned_env(
    name: str,
    trained: TrainedModel,
    data_dt: float,
    model_name: str = "the model",
    horizon: int | None = None,
) -> gym.Env[Any, Any]:
    """Environment ``name`` with a trained PR-SSM in its plant's place
    (:class:`policies.plants.learned.LearnedPlant`): the same observations, reward, limits
    and horizon.

    Args:
        data_dt: the sampling period of the model's training data, s.
        model_name: how errors name the model.

    Raises:
        ValueError: for an environment without a plant behind it (only ``cartpole-lag``
            observes a plant's measurements), or a model that does not fit the plant
            (:func:`policies.plants.learned.check_model_fits`).
    """
    if name != "cartpole-lag":
        raise ValueError(
            f"environment '{name}' has no learned simulator: only cartpole-lag observes a "
            "plant's measurements"
        )
    check_model_fits(trained, CartpoleLag(), data_dt, model_name)
    steps = _steps(name, horizon)
    inner = CartpoleLagEnv(lambda seed: LearnedPlant(trained, CartpoleLag(seed), seed))
    return TimeLimit(inner, max_episode_steps=steps)


def check_continuous(env: gym.Env[Any, Any], name: str) -> None:
    """Raise ``ValueError`` unless ``env`` has a bounded continuous action box."""
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise ValueError(
            f"environment '{name}' has a {type(space).__name__} action space; "
            "DD-OPG and the baselines need a continuous Box"
        )
    if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
        raise ValueError(f"environment '{name}': the action box must be bounded, got {space}")
