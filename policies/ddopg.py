"""Model-free DD-OPG (thesis Alg. 3, Sec. 10.4): one deterministic rollout per iteration, the
rollout joins the trajectory buffer, a prioritized selection of up to ``N_max`` trajectories
builds the surrogate return model, and its penalized lower bound is fully optimized with Adam.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor
from tqdm import tqdm

from policies.evaluation import Act, Evaluator
from policies.learning_curve import LearningCurve
from policies.mlp_policy import MlpShape, actions, initial_parameters
from policies.surrogate import (
    lower_bound,
    surrogate_log_weights,
    trajectory_log_likelihood,
    weighted_estimate,
)
from policies.trajectory_buffer import Batch, Trajectory, TrajectoryBuffer

Callback = Callable[[int, dict[str, float]], None]


@dataclass(frozen=True)
class DdopgConfig:
    """Thesis Table 10 defaults (temperature, penalty, N_max); ``sigma`` is relative to half
    each action range, and it and the Adam settings were chosen on cartpole seeds
    (docs/policies.md)."""

    temperature: float = 0.1
    penalty: float = 0.05
    n_max: int = 50
    sigma: float = 1.0
    """Evaluation-policy std as a fraction of half the action range (Sigma of eq. 107)."""
    hidden: tuple[int, ...] = (16, 16)
    learning_rate: float = 0.002
    optimizer_steps: int = 100
    """Adam steps per iteration ("fully optimized" surrogate)."""

    def __post_init__(self) -> None:
        if self.temperature <= 0 or self.sigma <= 0 or self.penalty < 0:
            raise ValueError(f"temperature and sigma must be > 0, penalty >= 0: {self}")
        if self.n_max < 1 or self.optimizer_steps < 1:
            raise ValueError(f"n_max and optimizer_steps must be >= 1: {self}")


SIGMA_BY_ENVIRONMENT = {"swimmer": 3.0}
"""Relative Sigma where the default 1.0 is too sharp: a trajectory's likelihood multiplies
over the horizon, so Swimmer's 1000 steps need a wider evaluation policy than cartpole's 100
(measured: 1.0 collapsed to a single dominant trajectory, 3.0 learned)."""


def default_config(env: str) -> DdopgConfig:
    """The defaults with the action-space lengthscale for ``env``."""
    return DdopgConfig(sigma=SIGMA_BY_ENVIRONMENT.get(env, DdopgConfig.sigma))


def policy_shape(env: gym.Env[Any, Any], hidden: tuple[int, ...]) -> MlpShape:
    """The MLP for ``env``'s flat observation and action boxes."""
    obs, act = env.observation_space, env.action_space
    if not isinstance(act, gym.spaces.Box) or obs.shape is None or len(obs.shape) != 1:
        raise ValueError("DD-OPG needs a flat observation vector and a continuous action box")
    return MlpShape(
        obs_dim=obs.shape[0],
        act_dim=act.shape[0],
        hidden=hidden,
        action_low=tuple(float(v) for v in act.low),
        action_high=tuple(float(v) for v in act.high),
    )


def rollout(
    env: gym.Env[Any, Any], shape: MlpShape, params: Tensor, seed: int | None = None
) -> Trajectory:
    """One episode of the deterministic policy ``params`` (until termination or the
    environment's time limit)."""
    observation, _ = env.reset(seed=seed)
    states, taken, rewards = [], [], []
    done = False
    while not done:
        state = np.asarray(observation, dtype=np.float64)
        with torch.no_grad():
            action = actions(shape, params, torch.from_numpy(state)).numpy()
        observation, reward, terminated, truncated, _ = env.step(action)
        states.append(state)
        taken.append(action)
        rewards.append(float(reward))
        done = terminated or truncated
    return Trajectory(np.array(states), np.array(taken), np.array(rewards), params.numpy().copy())


def evaluation_std(shape: MlpShape, config: DdopgConfig) -> Tensor:
    """Sigma of eq. 107 as a standard deviation per action dimension, shape ``(Du,)``."""
    return config.sigma * shape.half_range().to(torch.float64)


def surrogate_objective(
    shape: MlpShape, config: DdopgConfig, behaviour: Tensor, batch: Batch, params: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """The penalized lower bound at ``params`` ``(P,)`` and its surrogate return and ESS.

    Args:
        behaviour: log likelihood of trajectory ``i`` under behaviour policy ``j``, ``(N, N)``.
        batch: the selected trajectories.
    """
    target = trajectory_log_likelihood(
        batch.actions,
        actions(shape, params, batch.states),
        batch.mask,
        evaluation_std(shape, config),
    )
    estimate = weighted_estimate(surrogate_log_weights(target, behaviour), batch.returns)
    bound = lower_bound(estimate, batch.returns, config.penalty)
    return bound, estimate.expected_return, estimate.ess


class Ddopg:
    """The DD-OPG learner: policy parameters, the trajectory buffer and its learning curve.

    Start fresh with :meth:`fresh`, or resume from a stored policy, buffer and curve.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        config: DdopgConfig,
        params: Tensor,
        buffer: TrajectoryBuffer,
        seed: int,
        curve: LearningCurve | None = None,
        total_steps: int = 0,
    ) -> None:
        self.env = env
        self.config = config
        self.shape = policy_shape(env, config.hidden)
        if params.shape != (self.shape.num_params,):
            raise ValueError(
                f"policy has {tuple(params.shape)} parameters, the environment's MLP needs "
                f"({self.shape.num_params},)"
            )
        self.params = params.to(torch.float64)
        self.buffer = buffer
        self.curve = curve or LearningCurve()
        self.total_steps = total_steps
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._reset_seed: int | None = seed + len(buffer)

    @classmethod
    def fresh(cls, env: gym.Env[Any, Any], config: DdopgConfig, seed: int) -> Ddopg:
        shape = policy_shape(env, config.hidden)
        generator = torch.Generator().manual_seed(seed)
        return cls(env, config, initial_parameters(shape, generator), TrajectoryBuffer(), seed)

    def iterate(self) -> dict[str, float]:
        """Collect one rollout with the current policy, then improve the policy."""
        trajectory = rollout(self.env, self.shape, self.params, seed=self._reset_seed)
        self._reset_seed = None  # seed once; later resets continue the environment's RNG
        self.buffer.add(trajectory)
        self.total_steps += len(trajectory.states)
        self.curve.add(self.total_steps, trajectory.ret)
        surrogate, ess = self.improve()
        return {
            "return": trajectory.ret,
            "env_steps": float(self.total_steps),
            "surrogate_return": surrogate,
            "ess": ess,
        }

    def improve(self) -> tuple[float, float]:
        """Fully optimize the penalized surrogate on this iteration's selection; returns its
        surrogate return and ESS at the new parameters."""
        cfg = self.config
        batch = self.buffer.batch(self.buffer.select(cfg.n_max, cfg.temperature, self.rng))
        n = len(batch.returns)
        with torch.no_grad():  # the behaviour mixture is fixed during the optimization
            means = actions(self.shape, batch.params, batch.states.expand(n, *batch.states.shape))
            sigma = evaluation_std(self.shape, cfg)
            behaviour = trajectory_log_likelihood(batch.actions, means, batch.mask, sigma)
        params = self.params.clone().requires_grad_(True)
        optimizer = torch.optim.Adam([params], lr=cfg.learning_rate)
        for _ in range(cfg.optimizer_steps):
            optimizer.zero_grad()
            objective, _, _ = surrogate_objective(self.shape, cfg, behaviour, batch, params)
            (-objective).backward()  # type: ignore[no-untyped-call]
            optimizer.step()
        with torch.no_grad():
            _, surrogate, ess = surrogate_objective(self.shape, cfg, behaviour, batch, params)
            if not torch.isfinite(params).all():
                raise FloatingPointError("DD-OPG: the policy parameters became non-finite")
        self.params = params.detach()
        return float(surrogate), float(ess)

    def act(self) -> Act:
        """The current deterministic policy."""
        shape, params = self.shape, self.params

        def policy(observation: NDArray[np.float64]) -> NDArray[np.float64]:
            with torch.no_grad():
                return actions(shape, params, torch.from_numpy(observation)).numpy()

        return policy

    def train(
        self,
        steps: int,
        callback: Callback | None = None,
        progress: bool = False,
        evaluator: Evaluator | None = None,
    ) -> LearningCurve:
        """Iterate until ``steps`` more environment steps are collected (``evaluator``: the
        policy after each update where an evaluation is due, and the final one)."""
        target = self.total_steps + steps
        bar = tqdm(total=steps, desc="DD-OPG", unit="step", disable=not progress, leave=False)
        iteration = len(self.buffer)
        if evaluator is not None:
            evaluator.maybe_evaluate(self.total_steps, self.act)
        while self.total_steps < target:
            before = self.total_steps
            metrics = self.iterate()
            if evaluator is not None:
                evaluator.maybe_evaluate(self.total_steps, self.act)
            bar.update(self.total_steps - before)
            bar.set_postfix(ret=f"{metrics['return']:.1f}")
            if callback is not None:
                callback(iteration, metrics)
            iteration += 1
        if evaluator is not None:
            evaluator.finish(self.total_steps, self.act)
        bar.close()
        return self.curve


Simulator = Callable[[list[Trajectory]], gym.Env[Any, Any]]
"""``real rollouts so far -> a learned simulator`` (a model fitted on them and on whatever
data it started from)."""


def pretrained(
    simulator: Simulator,
    real: gym.Env[Any, Any],
    config: DdopgConfig,
    seed: int,
    steps: int,
    callback: Callback | None = None,
    progress: bool = False,
    rounds: int = 1,
    round_episodes: int = 5,
) -> tuple[list[Ddopg], Ddopg]:
    """DD-OPG on a learned simulator (``simulator([])``) for ``steps`` simulated steps, then
    a learner on the real environment that starts from the simulator's policy.

    With ``rounds`` > 1 (Dyna-style refits) ``simulator`` builds a simulator from the real
    rollouts so far: the real learner runs ``round_episodes`` iterations from the practised
    policy, the model is refitted with them, and the practice starts again from the real
    learner's policy on the new simulator, ``rounds`` practices in all (white-noise data
    alone does not show the model how the closed loop behaves).

    The simulated trajectories stay in the simulators' learners (the first of the pair, one
    per round): the real learner's surrogate is built from real rollouts only, so a model
    error never weights the estimate of the real return.
    """
    if rounds < 1 or round_episodes < 1:
        raise ValueError(f"rounds {rounds} and round_episodes {round_episodes} must be >= 1")
    agent = Ddopg.fresh(real, config, seed)
    practices = []
    for round_index in range(rounds):
        if round_index:
            for _ in range(round_episodes):
                agent.iterate()
        env = simulator(list(agent.buffer.trajectories))
        practice = Ddopg(env, config, agent.params.clone(), TrajectoryBuffer(), seed + round_index)
        practice.train(steps, callback=callback, progress=progress)
        practices.append(practice)
        agent.params = practice.params.clone()
    return practices, agent
