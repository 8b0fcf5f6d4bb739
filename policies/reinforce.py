"""REINFORCE baseline (thesis Sec. 10.1, 11.2): Gaussian MLP policy, fixed-size batches of
environment steps, reward-to-go and a linear feature baseline (as in rllab/garage: features
of the observation and of time, ridge regression, fitted after predicting so the prediction
never saw the batch it is subtracted from), normalized advantages, one Adam step per batch.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from tqdm import tqdm

from policies.evaluation import Act, Evaluator
from policies.learning_curve import LearningCurve
from sysid.reproducible import generators_restored

Callback = Callable[[int, dict[str, float]], None]


@dataclass(frozen=True)
class ReinforceConfig:
    """Thesis Table 9: batch 5000 steps, step size 0.03 (Adam here); discount as garage."""

    batch_steps: int = 5000
    learning_rate: float = 0.03
    discount: float = 0.99
    hidden: tuple[int, ...] = (16, 16)
    initial_std: float = 1.0
    """Initial policy std as a fraction of half the action range."""


class LinearFeatureBaseline:
    """V(s_t) ~ w . [s, s^2, t/100, (t/100)^2, (t/100)^3, 1] by ridge regression."""

    def __init__(self, ridge: float = 1e-5) -> None:
        self.ridge = ridge
        self.weights: NDArray[np.float64] | None = None

    @staticmethod
    def features(states: NDArray[np.float64]) -> NDArray[np.float64]:
        """Features of one path's states ``(T, Ds)`` -> ``(T, 2 Ds + 4)``."""
        s = np.clip(states, -10, 10)
        t = np.arange(len(states))[:, None] / 100.0
        return np.hstack([s, s**2, t, t**2, t**3, np.ones_like(t)])

    def predict(self, states: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.weights is None:
            return np.zeros(len(states))
        return np.asarray(self.features(states) @ self.weights)

    def fit(self, paths: list[NDArray[np.float64]], targets: list[NDArray[np.float64]]) -> None:
        x = np.vstack([self.features(s) for s in paths])
        y = np.concatenate(targets)
        gram = x.T @ x + self.ridge * np.eye(x.shape[1])
        self.weights = np.asarray(np.linalg.solve(gram, x.T @ y), dtype=np.float64)


def reward_to_go(rewards: NDArray[np.float64], discount: float) -> NDArray[np.float64]:
    """sum_{k >= t} discount^(k - t) r_k for each ``t``, shape ``(T,)``."""
    out = np.zeros_like(rewards)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + discount * running
        out[t] = running
    return out


class GaussianMlpPolicy(nn.Module):
    """N(a | MLP(s), diag(exp(log_std))^2), the MLP with tanh hidden layers."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], initial_std: NDArray[np.float64]
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        sizes = [obs_dim, *hidden]
        for n_in, n_out in itertools.pairwise(sizes):
            layers += [nn.Linear(n_in, n_out), nn.Tanh()]
        layers.append(nn.Linear(sizes[-1], act_dim))
        self.mean = nn.Sequential(*layers).double()
        self.log_std = nn.Parameter(torch.log(torch.as_tensor(initial_std, dtype=torch.float64)))

    def distribution(self, states: torch.Tensor) -> torch.distributions.Normal:
        """Action distribution at states ``(B, Ds)``, batch shape ``(B, Du)``."""
        return torch.distributions.Normal(self.mean(states), self.log_std.exp())


# it seeds torch's global generator: the caller's state is put back
@generators_restored()
def train_reinforce(
    env: gym.Env[Any, Any],
    seed: int,
    steps: int,
    config: ReinforceConfig | None = None,
    callback: Callback | None = None,
    progress: bool = False,
    evaluator: Evaluator | None = None,
) -> LearningCurve:
    """Train for ``steps`` environment steps (whole batches; the last may be cut short);
    ``evaluator``: the mean action of the current policy where an evaluation is due."""
    cfg = config or ReinforceConfig()
    torch.manual_seed(seed)
    space = env.action_space
    if not isinstance(space, gym.spaces.Box) or env.observation_space.shape is None:
        raise ValueError("REINFORCE needs a flat observation vector and a continuous action box")
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    policy = GaussianMlpPolicy(
        env.observation_space.shape[0],
        space.shape[0],
        cfg.hidden,
        cfg.initial_std * (high - low) / 2,
    )
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.learning_rate)
    baseline = LinearFeatureBaseline()
    curve = LearningCurve()
    total, iteration = 0, 0
    observation, _ = env.reset(seed=seed)
    bar = tqdm(total=steps, desc="REINFORCE", unit="step", disable=not progress, leave=False)

    def mean_action() -> Act:
        def act(state: NDArray[np.float64]) -> NDArray[np.float64]:
            with torch.no_grad():
                mean = policy.mean(torch.from_numpy(state)).numpy()
            return np.asarray(np.clip(mean, low, high), dtype=np.float64)

        return act

    while total < steps:
        if evaluator is not None:  # the policy changes only between batches
            evaluator.maybe_evaluate(total, mean_action)
        paths: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]] = []
        collected = 0
        states, taken, rewards = [], [], []
        while collected < min(cfg.batch_steps, steps - total):
            state = np.asarray(observation, dtype=np.float64)
            with torch.no_grad():
                action = policy.distribution(torch.from_numpy(state)).sample().numpy()  # type: ignore[no-untyped-call]
            observation, reward, terminated, truncated, _ = env.step(np.clip(action, low, high))
            states.append(state)
            taken.append(action)
            rewards.append(float(reward))
            collected += 1
            if terminated or truncated:
                curve.add(total + collected, sum(rewards))
                paths.append((np.array(states), np.array(taken), np.array(rewards)))
                states, taken, rewards = [], [], []
                observation, _ = env.reset()
        if states:  # a path cut by the batch end still trains (its reward-to-go is truncated)
            paths.append((np.array(states), np.array(taken), np.array(rewards)))
            states, taken, rewards = [], [], []
            observation, _ = env.reset()
        total += collected
        bar.update(collected)
        targets = [reward_to_go(r, cfg.discount) for _, _, r in paths]
        advantages = np.concatenate(
            [g - baseline.predict(s) for (s, _, _), g in zip(paths, targets, strict=True)]
        )
        baseline.fit([s for s, _, _ in paths], targets)
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        batch_states = torch.from_numpy(np.vstack([s for s, _, _ in paths]))
        batch_actions = torch.from_numpy(np.vstack([a for _, a, _ in paths]))
        distribution = policy.distribution(batch_states)
        log_prob = distribution.log_prob(batch_actions).sum(-1)  # type: ignore[no-untyped-call]
        loss = -(log_prob * torch.from_numpy(advantages)).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if callback is not None and curve.returns:
            callback(iteration, {"return": curve.returns[-1], "env_steps": float(total)})
        iteration += 1
    if evaluator is not None:
        evaluator.finish(total, mean_action)
    bar.close()
    return curve
