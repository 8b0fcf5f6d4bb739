"""DD-OPG's trajectory replay buffer: every deterministic rollout with the policy parameters
that produced it, prioritized selection by the softmax over normalized returns (thesis
eq. 115), padding into batched tensors, and a Parquet form (one row per step, one row per
policy) so the buffer travels with a registered policy."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
from numpy.typing import NDArray
from torch import Tensor


@dataclass(frozen=True)
class Trajectory:
    """One deterministic rollout."""

    states: NDArray[np.float64]
    """Observations the policy acted on, shape ``(T, Ds)``."""
    actions: NDArray[np.float64]
    """Actions taken, shape ``(T, Du)``."""
    rewards: NDArray[np.float64]
    """Rewards, shape ``(T,)``."""
    params: NDArray[np.float64]
    """Flat policy parameters, shape ``(P,)``."""

    @property
    def ret(self) -> float:
        """Undiscounted return."""
        return float(self.rewards.sum())


@dataclass(frozen=True)
class Batch:
    """Selected trajectories, padded to the longest."""

    states: Tensor
    """``(N, T, Ds)``."""
    actions: Tensor
    """``(N, T, Du)``."""
    mask: Tensor
    """Real steps, ``(N, T)``."""
    returns: Tensor
    """``(N,)``."""
    params: Tensor
    """Behaviour policies, ``(N, P)``."""


@dataclass
class TrajectoryBuffer:
    """All rollouts collected so far, oldest first."""

    trajectories: list[Trajectory] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.trajectories)

    def add(self, trajectory: Trajectory) -> None:
        if len(trajectory.states) < 1:
            raise ValueError("a trajectory needs at least one step")
        if self.trajectories:
            first = self.trajectories[0]
            if (
                trajectory.states.shape[1:] != first.states.shape[1:]
                or trajectory.actions.shape[1:] != first.actions.shape[1:]
                or trajectory.params.shape != first.params.shape
            ):
                raise ValueError("trajectory shapes differ from the buffer's")
        self.trajectories.append(trajectory)

    @property
    def returns(self) -> NDArray[np.float64]:
        return np.array([t.ret for t in self.trajectories])

    def select(self, n_max: int, temperature: float, generator: np.random.Generator) -> list[int]:
        """Indices of up to ``n_max`` trajectories for this iteration's surrogate.

        The newest rollout is always kept (the surrogate must see what the current policy
        did); the others are drawn without replacement from the softmax over returns
        normalized to [0, 1] (eq. 115), so ``temperature`` is relative to the return range.
        """
        n = len(self.trajectories)
        if n <= n_max:
            return list(range(n))
        returns = self.returns[:-1]
        spread = returns.max() - returns.min()
        normalized = (returns - returns.min()) / spread if spread > 0 else np.zeros_like(returns)
        logits = normalized / temperature
        probs = np.exp(logits - logits.max())
        probs /= probs.sum()
        # more positive probabilities than draws are needed for sampling without replacement
        probs = np.maximum(probs, 1e-300)
        probs /= probs.sum()
        chosen = generator.choice(n - 1, size=n_max - 1, replace=False, p=probs)
        return [*sorted(int(i) for i in chosen), n - 1]

    def batch(self, indices: list[int]) -> Batch:
        """Pad the trajectories ``indices`` into float64 tensors."""
        chosen = [self.trajectories[i] for i in indices]
        length = max(len(t.states) for t in chosen)
        ds, du = chosen[0].states.shape[1], chosen[0].actions.shape[1]
        states = np.zeros((len(chosen), length, ds))
        actions = np.zeros((len(chosen), length, du))
        mask = np.zeros((len(chosen), length))
        for k, t in enumerate(chosen):
            states[k, : len(t.states)] = t.states
            actions[k, : len(t.states)] = t.actions
            mask[k, : len(t.states)] = 1.0
        return Batch(
            states=torch.from_numpy(states),
            actions=torch.from_numpy(actions),
            mask=torch.from_numpy(mask),
            returns=torch.tensor([t.ret for t in chosen], dtype=torch.float64),
            params=torch.from_numpy(np.stack([t.params for t in chosen])),
        )

    def to_frames(self) -> tuple[pd.DataFrame, pd.DataFrame]:
        """``steps`` (trajectory, step, s.k, a.k, reward) and ``policies`` (trajectory, p.k)."""
        steps, policies = [], []
        for k, t in enumerate(self.trajectories):
            frame = pd.DataFrame(t.states, columns=[f"s.{i}" for i in range(t.states.shape[1])])
            frame[[f"a.{i}" for i in range(t.actions.shape[1])]] = t.actions
            frame["reward"] = t.rewards
            frame.insert(0, "step", np.arange(len(t.states)))
            frame.insert(0, "trajectory", k)
            steps.append(frame)
            row = pd.DataFrame([t.params], columns=[f"p.{i}" for i in range(len(t.params))])
            row.insert(0, "trajectory", k)
            policies.append(row)
        return pd.concat(steps, ignore_index=True), pd.concat(policies, ignore_index=True)

    @classmethod
    def from_frames(cls, steps: pd.DataFrame, policies: pd.DataFrame) -> TrajectoryBuffer:
        """Inverse of :meth:`to_frames`.

        Raises:
            ValueError: for missing columns, NaN, or trajectories without a policy row.
        """
        s_cols = [c for c in steps.columns if c.startswith("s.")]
        a_cols = [c for c in steps.columns if c.startswith("a.")]
        p_cols = [c for c in policies.columns if c.startswith("p.")]
        if not s_cols or not a_cols or not p_cols or "reward" not in steps:
            raise ValueError(
                "trajectory frames need s.*, a.*, reward (steps) and p.* (policies) columns"
            )
        if (
            steps[s_cols + a_cols + ["reward"]].isna().any().any()
            or policies[p_cols].isna().any().any()
        ):
            raise ValueError("trajectory frames contain NaN")
        policy_rows = policies.set_index("trajectory")[p_cols]
        buffer = cls()
        for k, part in steps.groupby("trajectory", sort=True):
            if k not in policy_rows.index:
                raise ValueError(f"trajectory {k} has no policy parameters")
            part = part.sort_values("step")
            buffer.add(
                Trajectory(
                    states=part[s_cols].to_numpy(np.float64),
                    actions=part[a_cols].to_numpy(np.float64),
                    rewards=part["reward"].to_numpy(np.float64),
                    params=policy_rows.loc[k].to_numpy(np.float64),
                )
            )
        return buffer
