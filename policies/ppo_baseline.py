"""PPO baseline: Stable-Baselines3's PPO with its default hyperparameters on the same
environments and step budgets, reporting the same learning curve as DD-OPG."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor

from policies.evaluation import Act, Evaluator
from policies.learning_curve import LearningCurve
from sysid.reproducible import generators_restored

Callback = Callable[[int, dict[str, float]], None]


class _EpisodeRecorder(BaseCallback):
    """Appends every finished training episode (Monitor's ``episode`` info) to the curve and
    hands the policy of each update (a rollout starts after it) to the evaluator."""

    def __init__(
        self, curve: LearningCurve, callback: Callback | None, evaluator: Evaluator | None
    ) -> None:
        super().__init__()
        self.curve = curve
        self.user_callback = callback
        self.evaluator = evaluator

    def mean_action(self) -> Act:
        model = self.model

        def act(observation: NDArray[np.float64]) -> NDArray[np.float64]:
            return np.asarray(model.predict(observation, deterministic=True)[0], np.float64)

        return act

    def _on_rollout_start(self) -> None:
        if self.evaluator is not None:
            self.evaluator.maybe_evaluate(self.num_timesteps, self.mean_action)

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            if "episode" in info:
                self.curve.add(self.num_timesteps, float(info["episode"]["r"]))
                if self.user_callback is not None:
                    self.user_callback(
                        len(self.curve.returns) - 1,
                        {"return": self.curve.returns[-1], "env_steps": float(self.num_timesteps)},
                    )
        return True


# it seeds torch's global generator (SB3 also numpy's and random's): the caller's are put back
@generators_restored()
def train_ppo(
    env: gym.Env[Any, Any],
    seed: int,
    steps: int,
    callback: Callback | None = None,
    progress: bool = False,
    evaluator: Evaluator | None = None,
) -> LearningCurve:
    """SB3 PPO (``MlpPolicy``, defaults, CPU) for ``steps`` environment steps;
    ``evaluator``: the mean action after each update where an evaluation is due."""
    curve = LearningCurve()
    torch.manual_seed(seed)
    model = PPO("MlpPolicy", Monitor(env), seed=seed, device="cpu", verbose=0)
    recorder = _EpisodeRecorder(curve, callback, evaluator)
    model.learn(total_timesteps=steps, callback=recorder, progress_bar=progress)
    if evaluator is not None:  # the update after the last rollout
        evaluator.finish(model.num_timesteps, recorder.mean_action)
    return curve
