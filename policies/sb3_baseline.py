"""The Stable-Baselines3 baselines, PPO and sb3-contrib's TRPO, with their defaults or a
given configuration, on the same environments and step budgets as DD-OPG, reporting the
same learning curve and evaluated by the same protocol.

A configuration (:class:`Sb3Config`) holds what RL Baselines3 Zoo's hyperparameter files
hold: the algorithm's constructor arguments, the number of parallel environments and
whether observations and rewards are normalized (``VecNormalize``).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from policies.evaluation import Act, Evaluator
from policies.learning_curve import LearningCurve
from sysid.reproducible import generators_restored

Callback = Callable[[int, dict[str, float]], None]


def deterministic_policy(model: BaseAlgorithm) -> Act:
    """The model's mean action for a raw observation: normalized first with the training's
    current ``VecNormalize`` statistics where it has them (which this does not update)."""
    normalizer = model.get_vec_normalize_env()

    def act(observation: NDArray[np.float64]) -> NDArray[np.float64]:
        seen = observation if normalizer is None else normalizer.normalize_obs(observation)
        return np.asarray(model.predict(seen, deterministic=True)[0], np.float64)

    return act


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
        return deterministic_policy(self.model)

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


ALGORITHMS: dict[str, type[OnPolicyAlgorithm]] = {"ppo": PPO, "trpo": TRPO}


@dataclass(frozen=True)
class Sb3Config:
    """An SB3 algorithm and its settings (SB3's defaults when empty)."""

    algorithm: str
    """``ppo`` or ``trpo``."""
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    """Constructor arguments (``learning_rate``, ``n_steps``, ``batch_size``, ``gamma``,
    ``policy_kwargs``, ...)."""
    n_envs: int = 1
    normalize: bool = False
    """Observations and rewards through ``VecNormalize`` (its ``gamma`` the algorithm's)."""
    source: str = "Stable-Baselines3 defaults"
    """Where the settings come from."""

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            known = ", ".join(ALGORITHMS)
            raise ValueError(f"unknown SB3 algorithm '{self.algorithm}' (known: {known})")
        accepted = inspect.signature(ALGORITHMS[self.algorithm].__init__).parameters
        fixed = {"policy", "env", "seed", "device", "verbose"}
        if unknown := sorted(k for k in self.hyperparameters if k not in accepted or k in fixed):
            raise ValueError(f"{self.algorithm.upper()} takes no setting {unknown}")
        if self.n_envs < 1:
            raise ValueError(f"n_envs must be at least 1, got {self.n_envs}")


# it seeds the global generators (SB3 torch's, numpy's and random's): the caller's are put back
@generators_restored()
def train_sb3(
    make_env: Callable[[], gym.Env[Any, Any]],
    config: Sb3Config,
    seed: int,
    steps: int,
    callback: Callback | None = None,
    progress: bool = False,
    evaluator: Evaluator | None = None,
) -> LearningCurve:
    """``config``'s algorithm (``MlpPolicy``, CPU) for ``steps`` environment steps over all
    ``config.n_envs`` copies of ``make_env()``; ``evaluator``: the deterministic policy after
    each update where an evaluation is due (on normalized observations where
    ``config.normalize``, without updating the statistics)."""
    curve = LearningCurve()
    torch.manual_seed(seed)
    venv: VecEnv = DummyVecEnv([lambda: Monitor(make_env()) for _ in range(config.n_envs)])
    if config.normalize:
        venv = VecNormalize(venv, gamma=config.hyperparameters.get("gamma", 0.99))
    model = ALGORITHMS[config.algorithm](
        "MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **config.hyperparameters
    )
    recorder = _EpisodeRecorder(curve, callback, evaluator)
    model.learn(total_timesteps=steps, callback=recorder, progress_bar=progress)
    if evaluator is not None:  # the update after the last rollout
        evaluator.finish(model.num_timesteps, recorder.mean_action)
    return curve


ZOO = "RL Baselines3 Zoo 2.9.0a2 (commit 22e3ff2), hyperparams/{file}, entry {entry}"
_TRPO_MUJOCO = {  # the Zoo's TRPO defaults for MuJoCo (its "pybullet-defaults" anchor)
    "batch_size": 128, "n_steps": 1024, "gamma": 0.99, "gae_lambda": 0.95,
    "sub_sampling_factor": 1, "cg_max_steps": 25, "cg_damping": 0.1, "n_critic_updates": 20,
    "learning_rate": 1e-3,
}  # fmt: skip
TUNED: dict[tuple[str, str], Sb3Config] = {
    ("ppo", "cartpole"): Sb3Config(
        "ppo",
        {"batch_size": 64, "n_steps": 32, "gamma": 0.999, "learning_rate": 0.000222425,
         "ent_coef": 1.37976e-07, "clip_range": 0.4, "n_epochs": 5, "gae_lambda": 0.9,
         "max_grad_norm": 0.3, "vf_coef": 0.19816},
        normalize=True, source=ZOO.format(file="ppo.yml", entry="InvertedPendulum-v2"),
    ),
    ("ppo", "swimmer"): Sb3Config(
        "ppo",
        {"gamma": 0.9999, "n_steps": 1024, "batch_size": 256, "learning_rate": 6e-4,
         "gae_lambda": 0.98},
        n_envs=4, normalize=True, source=ZOO.format(file="ppo.yml", entry="Swimmer-v4"),
    ),
    ("ppo", "mountaincar"): Sb3Config(
        "ppo",
        {"batch_size": 256, "n_steps": 8, "gamma": 0.9999, "learning_rate": 7.77e-05,
         "ent_coef": 0.00429, "clip_range": 0.1, "n_epochs": 10, "gae_lambda": 0.9,
         "max_grad_norm": 5, "vf_coef": 0.19, "use_sde": True,
         "policy_kwargs": {"log_std_init": -3.29, "ortho_init": False}},
        normalize=True, source=ZOO.format(file="ppo.yml", entry="MountainCarContinuous-v0"),
    ),
    ("trpo", "cartpole"): Sb3Config(
        "trpo", {"n_steps": 256, "target_kl": 0.03}, normalize=True,
        source="Deft's sweep (the Zoo has no TRPO entry for an inverted pendulum): 12 settings "
        "(n_steps 256-2048, target_kl 0.01/0.03, normalize), 25,000 steps, seeds 1-3 (not "
        "benchmarked), the largest mean evaluation return (97.4); "
        "bench/sweep-trpo-cartpole-a.json and -b.json, 2026-12-17",
    ),
    ("trpo", "swimmer"): Sb3Config(
        "trpo", _TRPO_MUJOCO | {"gamma": 0.9999},
        n_envs=2, normalize=True, source=ZOO.format(file="trpo.yml", entry="Swimmer-v4"),
    ),
    ("trpo", "mountaincar"): Sb3Config(
        "trpo", {"use_sde": True, "sde_sample_freq": 4},
        n_envs=2, normalize=True,
        source=ZOO.format(file="trpo.yml", entry="MountainCarContinuous-v0"),
    ),
}  # fmt: skip
"""Published settings per (algorithm, benchmark environment): the Zoo's entry for the same
task where it has one (its ``n_timesteps`` aside: the benchmark sets the budget)."""
