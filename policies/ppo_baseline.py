"""PPO baseline: Stable-Baselines3's PPO with its default hyperparameters on the same
environments and step budgets, reporting the same learning curve as DD-OPG."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor

from policies.learning_curve import LearningCurve

Callback = Callable[[int, dict[str, float]], None]


class _EpisodeRecorder(BaseCallback):
    """Appends every finished training episode (Monitor's ``episode`` info) to the curve."""

    def __init__(self, curve: LearningCurve, callback: Callback | None) -> None:
        super().__init__()
        self.curve = curve
        self.user_callback = callback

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


def train_ppo(
    env: gym.Env[Any, Any],
    seed: int,
    steps: int,
    callback: Callback | None = None,
    progress: bool = False,
) -> LearningCurve:
    """SB3 PPO (``MlpPolicy``, defaults, CPU) for ``steps`` environment steps."""
    curve = LearningCurve()
    torch.manual_seed(seed)
    model = PPO("MlpPolicy", Monitor(env), seed=seed, device="cpu", verbose=0)
    model.learn(
        total_timesteps=steps, callback=_EpisodeRecorder(curve, callback), progress_bar=progress
    )
    return curve
