"""The learned simulator: a PR-SSM of cartpole-lag's white-noise rollouts in the plant's place."""

from __future__ import annotations

import numpy as np
import pytest

from policies.environments import learned_env, make_env
from policies.plants import run_episode
from policies.plants.cartpole_lag import CartpoleLag
from policies.plants.learned import LearnedPlant, check_model_fits
from policies.recording import rollouts_dataset
from sysid.evaluate import training_recordings
from sysid.persistence import ModelSpec, TrainedModel

FAST = {"num_steps": 5, "num_samples": 4, "batch_size": 4, "subtrajectory_length": 20}


def _trained(model: str = "prssm", **options: object) -> TrainedModel:
    plant = CartpoleLag(seed=1)
    rng = np.random.default_rng(1)
    rollouts = [
        run_episode(plant, lambda t, y: rng.normal(0.0, 1.0, 1), seconds=0.6) for _ in range(3)
    ]
    dataset = rollouts_dataset("cartpole-lag-noise", plant, rollouts, (2, 2), "white noise")
    spec = ModelSpec.for_dataset(dataset, model, 1, {**FAST, **options} if model == "prssm" else {})
    built = spec.build()
    built.fit(training_recordings(dataset))
    return TrainedModel(spec, built)


@pytest.fixture(scope="module")
def trained() -> TrainedModel:
    return _trained()


def test_an_episode_keeps_the_plant_interface_and_is_seeded(trained: TrainedModel) -> None:
    runs = []
    for _ in range(2):
        simulator = LearnedPlant(trained, CartpoleLag(seed=4), seed=4)
        first = simulator.reset()
        np.testing.assert_array_equal(first, CartpoleLag(seed=4).reset())  # the plant's reset
        steps = [simulator.step(np.array([0.5]))[0] for _ in range(20)]
        runs.append(np.array(steps))
    assert runs[0].shape == (20, 2) and np.isfinite(runs[0]).all()
    np.testing.assert_array_equal(runs[0], runs[1])
    other = LearnedPlant(trained, CartpoleLag(seed=4), seed=5)
    other.reset()
    assert not np.array_equal(other.step(np.array([0.5]))[0], runs[0][0])


def test_the_plant_limits_end_an_episode_on_the_predicted_outputs(trained: TrainedModel) -> None:
    plant = CartpoleLag(seed=2)
    plant.position_limit = -1.0  # every cart position is outside
    simulator = LearnedPlant(trained, plant, seed=2)
    simulator.reset()
    assert simulator.step(np.array([0.0]))[1]
    limits = CartpoleLag().outside_limits
    assert not limits(np.array([0.29, 0.5])) and limits(np.array([0.31, 0.0]))
    assert limits(np.array([0.0, np.radians(31)]))


def test_the_environment_sees_the_simulator_through_the_real_interface(
    trained: TrainedModel,
) -> None:
    env, real = learned_env("cartpole-lag", trained, 0.01), make_env("cartpole-lag")
    assert env.observation_space == real.observation_space
    assert env.action_space == real.action_space
    assert env.spec is None or env.spec.max_episode_steps == real.spec.max_episode_steps  # type: ignore[union-attr]
    observation, _ = env.reset(seed=3)
    assert observation.shape == (6,)
    steps, done = 0, False
    while not done:
        observation, reward, terminated, truncated, _ = env.step(np.array([0.0]))
        y = observation[:2]
        assert reward == pytest.approx(1.0 - float(y[0] ** 2 / 0.09 + y[1] ** 2 / 0.25) / 2)
        steps, done = steps + 1, terminated or truncated
    assert 1 <= steps <= 500
    with pytest.raises(ValueError, match="only cartpole-lag"):
        learned_env("cartpole", trained, 0.01)
    with pytest.raises(ValueError, match=r"model 'm' was trained on data sampled every 0\.02 s"):
        learned_env("cartpole-lag", trained, 0.02, "model 'm'")


def test_a_model_that_does_not_fit_the_plant_is_refused(trained: TrainedModel) -> None:
    plant = CartpoleLag()
    check_model_fits(trained, plant, 0.01)
    period = "sampled every 0.04 s; plant 'cartpole-lag' is sampled every 0.01 s"
    with pytest.raises(ValueError, match=period):
        check_model_fits(trained, plant, 0.04, "model 'm'")
    arx = _trained("arx")
    with pytest.raises(ValueError, match="is 'arx', not a PR-SSM; the learned simulator needs one"):
        check_model_fits(arx, plant, 0.01)
    trained.spec.outputs.reverse()
    try:
        with pytest.raises(ValueError, match="plant 'cartpole-lag' has inputs"):
            check_model_fits(trained, plant, 0.01)
    finally:
        trained.spec.outputs.reverse()
