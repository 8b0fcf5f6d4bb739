"""A policy search seeds its own draws and leaves the caller's global generators alone."""

from __future__ import annotations

import random
from collections.abc import Callable

import numpy as np
import pytest
import torch

from policies.environments import make_env
from policies.plants import make_plant
from policies.reinforce import ReinforceConfig, train_reinforce
from policies.sb3_baseline import Sb3Config, train_sb3


def _bayes_opt() -> None:
    from policies.bo_pid import tune_by_bayesian_optimization
    from policies.pilco_pid import default_config

    config = default_config("double-integrator", seed=1)
    tune_by_bayesian_optimization(make_plant("double-integrator", 1), config, budget=2)


@pytest.mark.parametrize(
    "search",
    [
        lambda: train_sb3(lambda: make_env("cartpole"), Sb3Config("ppo"), 3, 64),
        lambda: train_reinforce(make_env("cartpole"), 3, 200, ReinforceConfig(batch_steps=100)),
        _bayes_opt,
    ],
    ids=["ppo", "reinforce", "bayes-opt"],
)
def test_the_callers_draws_are_what_they_would_have_been(search: Callable[[], object]) -> None:
    def draws() -> tuple[float, float, float]:
        return float(torch.rand(())), float(np.random.rand()), random.random()  # noqa: NPY002

    torch.manual_seed(11)
    np.random.seed(11)  # noqa: NPY002 -- the legacy global generator is what must stay
    random.seed(11)
    search()
    after = draws()
    torch.manual_seed(11)
    np.random.seed(11)  # noqa: NPY002
    random.seed(11)
    assert after == draws()
