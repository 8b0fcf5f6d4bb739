"""DD-OPG's pieces: buffer, selection, learning curve, environments, baselines, persistence,
and (slow) that the learner improves on cartpole."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from policies.ddopg import Ddopg, DdopgConfig
from policies.ddopg_persistence import SavedDdopg, load_ddopg, save_ddopg
from policies.environments import make_env
from policies.learning_curve import LearningCurve
from policies.reinforce import LinearFeatureBaseline, reward_to_go
from policies.trajectory_buffer import Trajectory, TrajectoryBuffer


def make_buffer(returns: list[float], length: int = 3) -> TrajectoryBuffer:
    buffer = TrajectoryBuffer()
    for k, r in enumerate(returns):
        rewards = np.full(length, r / length)
        buffer.add(Trajectory(np.full((length, 2), k), np.full((length, 1), -k), rewards,
                              np.arange(4.0) + k))  # fmt: skip
    return buffer


def test_selection_keeps_the_newest_and_prefers_high_returns() -> None:
    buffer = make_buffer([0.0] * 90 + [100.0] * 10 + [0.0])
    rng = np.random.default_rng(0)
    assert buffer.select(200, 0.1, rng) == list(range(101))
    picks = [buffer.select(11, 0.1, rng) for _ in range(20)]
    assert all(p[-1] == 100 and len(set(p)) == 11 for p in picks)
    high = np.mean([sum(90 <= i < 100 for i in p[:-1]) for p in picks])
    assert high > 9  # the 10 best of 100 get e^10 times the weight of the others
    flat = np.mean([sum(90 <= i < 100 for i in p[:-1]) for p in
                    (buffer.select(11, 100.0, rng) for _ in range(50))])  # fmt: skip
    assert flat < 3  # a high temperature draws nearly uniformly (expected 1)


def test_batch_pads_and_masks() -> None:
    buffer = make_buffer([1.0, 2.0], length=3)
    buffer.add(Trajectory(np.ones((5, 2)), np.ones((5, 1)), np.ones(5), np.zeros(4)))
    batch = buffer.batch([0, 2])
    assert batch.states.shape == (2, 5, 2) and batch.mask.sum().item() == 8
    torch.testing.assert_close(batch.returns, torch.tensor([1.0, 5.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="shapes differ"):
        buffer.add(Trajectory(np.ones((5, 3)), np.ones((5, 1)), np.ones(5), np.zeros(4)))


def test_buffer_parquet_frames_round_trip(tmp_path: Path) -> None:
    buffer = make_buffer([1.0, 2.0, 3.0])
    steps, policies = buffer.to_frames()
    steps.to_parquet(tmp_path / "s.parquet")
    policies.to_parquet(tmp_path / "p.parquet")
    import pandas as pd

    back = TrajectoryBuffer.from_frames(
        pd.read_parquet(tmp_path / "s.parquet"), pd.read_parquet(tmp_path / "p.parquet")
    )
    for a, b in zip(buffer.trajectories, back.trajectories, strict=True):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.params, b.params)
    with pytest.raises(ValueError, match="NaN"):
        bad = steps.copy()
        bad.loc[0, "reward"] = np.nan
        TrajectoryBuffer.from_frames(bad, policies)
    with pytest.raises(ValueError, match="no policy parameters"):
        TrajectoryBuffer.from_frames(steps, policies[policies.trajectory != 1])


def test_learning_curve_steps_to_threshold() -> None:
    curve = LearningCurve()
    for k, r in enumerate([10, 100, 100, 100, 100, 90, 100, 100, 100, 100, 100]):
        curve.add(100 * (k + 1), r)
    assert curve.smoothed()[4] == pytest.approx(82.0)
    assert curve.steps_to(95) == 600  # episodes 2-6 average 98
    assert curve.steps_to(101) is None
    np.testing.assert_allclose(curve.value_at(np.array([50.0, 500.0])), [np.nan, 82.0])


def test_environments_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="horizon must be at least 1"):
        make_env("cartpole", horizon=0)
    with pytest.raises(ValueError, match="unknown environment 'acrobot'"):
        make_env("acrobot")
    with pytest.raises(ValueError, match="'CartPole-v1' has a Discrete action space"):
        make_env("CartPole-v1")
    assert make_env("Pendulum-v1").spec.max_episode_steps == 200  # type: ignore[union-attr]
    env = make_env("swimmer")
    assert env.spec is None or env.spec.max_episode_steps in (None, 1000)
    env.reset(seed=0)
    steps = 0
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
        done = terminated or truncated
    assert steps == 1000


@pytest.mark.mujoco
def test_cartpole_lag_as_an_environment() -> None:
    env = make_env("cartpole-lag")
    observation, _ = env.reset(seed=3)
    assert observation.shape == (6,) and env.action_space.shape == (1,)
    rewards, done = [], False
    while not done:  # full pushes one way: the cart leaves the 0.3 m limit within the horizon
        observation, reward, terminated, truncated, _ = env.step(np.array([3.0]))
        rewards.append(reward)
        done = terminated or truncated
    assert terminated and not truncated and len(rewards) < 500
    assert max(rewards) <= 1.0


def test_reward_to_go_and_linear_baseline() -> None:
    rewards = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(reward_to_go(rewards, 0.5), [1 + 1 + 0.75, 2 + 1.5, 3])
    states = np.random.default_rng(0).standard_normal((50, 2))
    features = LinearFeatureBaseline.features(states)
    w = np.arange(features.shape[1], dtype=float)
    baseline = LinearFeatureBaseline(ridge=1e-10)
    np.testing.assert_array_equal(baseline.predict(states), np.zeros(50))
    baseline.fit([states], [features @ w])
    np.testing.assert_allclose(baseline.predict(states), features @ w, atol=1e-6)


@pytest.mark.mujoco
@pytest.mark.usefixtures("one_thread")
def test_a_saved_learner_is_restored_exactly(tmp_path: Path) -> None:
    """After a few iterations the saved learner is restored exactly, and a corrupt file is
    named (learning itself: the slow test below)."""
    agent = Ddopg.fresh(make_env("cartpole"), DdopgConfig(), seed=11)
    for _ in range(5):
        agent.iterate()
    folder = save_ddopg(SavedDdopg.of(agent, "cartpole", 100), tmp_path / "ddopg")
    saved = load_ddopg(folder)
    torch.testing.assert_close(saved.params, agent.params, rtol=0, atol=0)
    assert len(saved.buffer) == len(agent.buffer) == 5 and saved.total_steps == agent.total_steps
    assert saved.curve.returns == agent.curve.returns
    for kept, trajectory in zip(saved.buffer.trajectories, agent.buffer.trajectories, strict=True):
        np.testing.assert_array_equal(kept.actions, trajectory.actions)
    (folder / "params.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(ValueError, match=r"params\.safetensors: unreadable"):
        load_ddopg(folder)


@pytest.mark.slow
@pytest.mark.mujoco
@pytest.mark.usefixtures("one_thread")
def test_ddopg_learns_cartpole() -> None:
    """From a random MLP that drops the pole at once to a full episode of 100 within 80
    iterations (about a minute: `make test-slow`)."""
    agent = Ddopg.fresh(make_env("cartpole"), DdopgConfig(), seed=11)
    while len(agent.buffer) < 80 and agent.curve.steps_to(95) is None:
        agent.iterate()
    first = agent.curve.returns[0]
    assert first <= 10  # this seed's random MLP drops the pole at once
    assert max(agent.curve.returns) >= 95


@pytest.mark.mujoco
def test_refitted_pretraining_fits_models_and_the_real_surrogate_on_real_rollouts() -> None:
    from policies.ddopg import pretrained
    from policies.environments import plant_rollout
    from policies.plants.cartpole_lag import CartpoleLag

    seen: list[list[Trajectory]] = []

    def simulator(real: list[Trajectory]) -> gym.Env[Any, Any]:
        seen.append(real)
        return make_env("cartpole-lag", horizon=20)  # a stand-in simulator: short episodes

    config = DdopgConfig(optimizer_steps=2, hidden=(4,))
    real = make_env("cartpole-lag")
    practices, agent = pretrained(
        simulator,
        real, config, seed=3, steps=40, rounds=3, round_episodes=2,
    )  # fmt: skip
    assert [len(r) for r in seen] == [0, 2, 4]  # each refit sees the real rollouts so far
    assert len(practices) == 3 and all(p.total_steps >= 40 for p in practices)
    assert len(agent.buffer) == 4 and agent.total_steps == sum(len(t.states) for t in seen[-1])
    assert all(len(t.states) <= 20 for p in practices for t in p.buffer.trajectories)
    assert torch.equal(agent.params, practices[-1].params)  # the last practice's policy
    # a real episode as the plant's rollout: the measurements the policy saw, clipped commands
    rollout = plant_rollout(seen[-1][0], CartpoleLag())
    np.testing.assert_array_equal(rollout.y, seen[-1][0].states[:, :2])
    assert np.abs(rollout.u).max() <= 3.0 and np.allclose(np.diff(rollout.t), 0.01)
