"""The SB3 baselines: defaults that are SB3's, settings that reach the algorithm, and the
deterministic policy on normalized observations."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from policies.environments import make_env
from policies.learning_curve import LearningCurve
from policies.sb3_baseline import Sb3Config, deterministic_policy, train_sb3
from sysid.reproducible import seeded


def test_the_default_is_sb3_ppo_as_it_comes() -> None:
    curve = train_sb3(lambda: make_env("cartpole"), Sb3Config("ppo"), 3, 2100)
    with seeded(3):  # SB3 seeds the global generators itself; this only restores them
        env = Monitor(make_env("cartpole"))
        PPO("MlpPolicy", env, seed=3, device="cpu").learn(2100)
    plain = LearningCurve(list(np.cumsum(env.get_episode_lengths())), env.get_episode_rewards())
    assert curve.returns == plain.returns and curve.steps == plain.steps


def test_settings_reach_the_algorithm_and_bad_ones_are_refused() -> None:
    config = Sb3Config("trpo", {"n_steps": 256, "learning_rate": 0.003}, n_envs=2)
    curve = train_sb3(lambda: make_env("cartpole"), config, 1, 512)
    assert curve.steps[-1] <= 512 and len(curve.returns) > 5
    with pytest.raises(ValueError, match=r"TRPO takes no setting \['clip_range'\]"):
        Sb3Config("trpo", {"clip_range": 0.2})  # a PPO setting
    with pytest.raises(ValueError, match=r"takes no setting \['seed'\]"):
        Sb3Config("ppo", {"seed": 1})  # the benchmark's seed decides
    with pytest.raises(ValueError, match="unknown SB3 algorithm 'sac'"):
        Sb3Config("sac")


def test_the_deterministic_policy_sees_normalized_observations() -> None:
    venv = VecNormalize(DummyVecEnv([lambda: make_env("cartpole")]))
    model = PPO("MlpPolicy", venv, seed=0, device="cpu")
    venv.obs_rms.mean = np.array([0.1, -0.2, 0.3, 0.0])
    venv.obs_rms.var = np.array([4.0, 0.25, 1.0, 9.0])
    observation = np.array([1.0, 0.5, -2.0, 30.0])
    expected = np.clip(
        (observation - venv.obs_rms.mean) / np.sqrt(venv.obs_rms.var + 1e-8), -10, 10
    )
    act = deterministic_policy(model)
    assert np.array_equal(act(observation), model.predict(expected, deterministic=True)[0])
    assert not np.array_equal(act(observation), model.predict(observation, deterministic=True)[0])
    assert venv.obs_rms.mean[0] == 0.1  # acting leaves the statistics alone
