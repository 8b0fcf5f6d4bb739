"""One evaluation protocol for every policy-gradient algorithm: the deterministic policy
(DD-OPG's MLP, PPO's and REINFORCE's mean action) on evaluation episodes that count as no
training step, at the same step marks and from the same reset seeds for every algorithm.

Training-episode returns compare unlike things: PPO and REINFORCE train on stochastic
episodes, DD-OPG on deterministic rollouts. The evaluation curve compares the policies each
would deploy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from policies.environments import make_env
from policies.learning_curve import LearningCurve

Act = Callable[[NDArray[np.float64]], NDArray[np.float64]]
"""The deterministic policy: observation -> action."""


@dataclass(frozen=True)
class EvaluationProtocol:
    """When and how the deterministic policy is evaluated."""

    every_steps: int
    """Evaluate the current policy at training step 0, whenever the training steps pass a
    further multiple of this, and at the end of training."""
    episodes: int = 5
    """Evaluation episodes per evaluation, their mean return recorded."""
    seed: int = 10_000
    """Evaluation episode ``k`` resets with seed ``seed + k``: the same starts for every
    algorithm, training seed and evaluation."""

    def __post_init__(self) -> None:
        if self.every_steps < 1 or self.episodes < 1:
            raise ValueError(f"every_steps and episodes must be >= 1: {self}")


EVALUATE_EVERY = {"cartpole": 500}
"""Training steps between evaluations where not 5,000: cartpole's 25,000-step benchmark gets
50 evaluations, mountaincar's and swimmer's 100,000 steps 20."""


def default_protocol(env_name: str) -> EvaluationProtocol:
    """The benchmark's protocol for ``env_name``."""
    return EvaluationProtocol(EVALUATE_EVERY.get(env_name, 5_000))


def episode_return(env: gym.Env[Any, Any], act: Act, seed: int) -> float:
    """Return of one episode of ``act`` from the reset with ``seed``."""
    observation, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        action = act(np.asarray(observation, dtype=np.float64))
        observation, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        done = terminated or truncated
    return total


class Evaluator:
    """Evaluates a training run's deterministic policy on a separate environment instance
    and keeps the curve of mean evaluation returns against training steps."""

    def __init__(self, env_name: str, protocol: EvaluationProtocol) -> None:
        self.env = make_env(env_name)
        self.protocol = protocol
        self.curve = LearningCurve()

    def evaluate(self, training_steps: int, act: Act) -> float:
        """Record the mean return of ``act`` over the protocol's episodes at
        ``training_steps``."""
        p = self.protocol
        returns = [episode_return(self.env, act, p.seed + k) for k in range(p.episodes)]
        mean = float(np.mean(returns))
        self.curve.add(training_steps, mean)
        return mean

    def maybe_evaluate(self, training_steps: int, act: Callable[[], Act]) -> None:
        """:meth:`evaluate` if one is due (none yet, or a multiple of the protocol's steps
        passed since the last); ``act`` builds the policy only then."""
        every = self.protocol.every_steps
        steps = self.curve.steps
        if not steps or training_steps >= (steps[-1] // every + 1) * every:
            self.evaluate(training_steps, act())

    def finish(self, training_steps: int, act: Callable[[], Act]) -> None:
        """Evaluate the final policy unless it was just evaluated at ``training_steps``."""
        if not self.curve.steps or self.curve.steps[-1] != training_steps:
            self.evaluate(training_steps, act())
