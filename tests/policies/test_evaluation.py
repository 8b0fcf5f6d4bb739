"""The shared evaluation protocol: when it evaluates, what it evaluates, and that it leaves
the training untouched."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numpy.typing import NDArray

from policies.ddopg import Ddopg, default_config
from policies.environments import make_env
from policies.evaluation import EvaluationProtocol, Evaluator, episode_return
from policies.reinforce import ReinforceConfig, train_reinforce
from policies.sb3_baseline import TUNED, Sb3Config, train_sb3


def _still(observation: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.zeros(1)


def test_evaluations_fall_at_step_zero_each_multiple_passed_and_the_end() -> None:
    evaluator = Evaluator("cartpole", EvaluationProtocol(every_steps=500, episodes=2))
    for steps in (0, 120, 480, 510, 990, 1600):
        evaluator.maybe_evaluate(steps, lambda: _still)
    assert evaluator.curve.steps == [0, 510, 1600]  # 1000 and 1500 both passed by 1600
    evaluator.finish(1600, lambda: _still)  # just evaluated
    evaluator.finish(1700, lambda: _still)
    assert evaluator.curve.steps == [0, 510, 1600, 1700]


def test_an_evaluation_is_the_mean_return_from_the_fixed_evaluation_seeds() -> None:
    protocol = EvaluationProtocol(every_steps=1, episodes=3, seed=77)
    evaluator = Evaluator("cartpole", protocol)
    first = evaluator.evaluate(0, _still)
    env = make_env("cartpole")
    expected = np.mean([episode_return(env, _still, 77 + k) for k in range(3)])
    assert first == expected == evaluator.evaluate(1, _still)  # the same starts every time
    pushed = evaluator.evaluate(2, lambda observation: np.full(1, 3.0))
    assert pushed < first  # a full push topples the pole sooner: the policy is what counts


def _ddopg(evaluator: Evaluator | None) -> list[float]:
    config = dataclasses.replace(default_config("cartpole"), optimizer_steps=5)
    agent = Ddopg.fresh(make_env("cartpole"), config, seed=3)
    return agent.train(200, evaluator=evaluator).returns


@pytest.mark.parametrize(
    "train",
    [
        _ddopg,
        lambda evaluator: (
            train_reinforce(
                make_env("cartpole"), 3, 400, ReinforceConfig(batch_steps=200), evaluator=evaluator
            ).returns
        ),
        lambda evaluator: (
            train_sb3(
                lambda: make_env("cartpole"), Sb3Config("ppo"), 3, 64, evaluator=evaluator
            ).returns
        ),
        lambda evaluator: (
            train_sb3(
                lambda: make_env("cartpole"), TUNED["ppo", "cartpole"], 3, 300, evaluator=evaluator
            ).returns
        ),
    ],
    ids=["ddopg", "reinforce", "ppo", "ppo-tuned-normalized"],
)
def test_evaluating_leaves_the_training_as_it_was(train) -> None:  # type: ignore[no-untyped-def]
    evaluator = Evaluator("cartpole", EvaluationProtocol(every_steps=100, episodes=2))
    assert train(evaluator) == train(None)
    assert len(evaluator.curve.steps) >= 2 and evaluator.curve.steps[0] == 0
