"""Rollouts as sysid data: every episode a policy run collects becomes an Experiment of a
dataset in the Parquet store, so PILCO-PID's interaction data is benchmark data too."""

from __future__ import annotations

import hashlib

import numpy as np

from policies.plants.base import Plant, Rollout, white_noise_rollouts
from sysid.data import Channel, Dataset, Experiment, Protocol, Provenance


def rollouts_dataset(
    name: str, plant: Plant, rollouts: list[Rollout], history: tuple[int, int], description: str
) -> Dataset:
    """One experiment per rollout (``rollout-000``, ...), the plant's channels and period,
    the model's history as the protocol. The newest rollout is the test split when there
    are several (``deft bench sysid`` then scores a model trained on the earlier ones by how
    it predicts the newest controller's rollout); the plant's name is in ``info``."""
    inputs = tuple(Channel(s.name, "input", s.unit) for s in plant.inputs)
    outputs = tuple(Channel(s.name, "output", s.unit) for s in plant.outputs)
    experiments = []
    for k, r in enumerate(rollouts):
        digest = hashlib.sha256(np.ascontiguousarray(np.hstack([r.u, r.y])).tobytes()).hexdigest()
        experiments.append(
            Experiment(
                name=f"rollout-{k:03d}",
                t=r.t,
                u=r.u,
                y=r.y,
                inputs=inputs,
                outputs=outputs,
                dt=float(r.t[1] - r.t[0]) if len(r.t) > 1 else plant.dt,
                split="test" if k == len(rollouts) - 1 > 0 else "train",
                provenance=Provenance(f"{plant.name} rollout {k} ({description})", digest),
            )
        )
    return Dataset(
        name=name,
        experiments=tuple(experiments),
        protocol=Protocol(history_u=history[1], history_y=history[0]),
        description=description,
        info={"plant": plant.name},
    )


def white_noise_dataset(
    plant: Plant, episodes: int, command_std: float, seed: int, history: int
) -> tuple[Dataset, list[Rollout]]:
    """``<plant>-noise-seed<seed>``: white-noise episodes of ``plant`` at its own period
    (:func:`policies.plants.base.white_noise_rollouts`), ``history`` samples of inputs and
    outputs as its protocol; and the rollouts.

    Raises:
        ValueError: for fewer than 2 episodes (a train and a test split), or a std or
            history that is not positive.
    """
    if episodes < 2:
        raise ValueError(f"a rollouts dataset needs 2 episodes or more (train, test): {episodes}")
    if command_std <= 0 or history < 1:
        raise ValueError(f"command std {command_std} and history {history} must be positive")
    rollouts = white_noise_rollouts(plant, episodes, command_std, seed)
    description = f"white-noise rollouts, command std {command_std}, seed {seed}"
    name = f"{plant.name}-noise-seed{seed}"
    return rollouts_dataset(name, plant, rollouts, (history, history), description), rollouts
