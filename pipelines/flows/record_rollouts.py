"""The ``record-rollouts`` flow: white-noise episodes of a plant at its own period, stored as a
rollouts dataset that ``deft bench sysid`` trains on (for example the PR-SSM behind a learned
simulator, ``deft ddopg --pretrain-model``). Re-running with the same arguments rewrites the
same dataset."""

from __future__ import annotations

from typing import Any

from prefect import flow

from policies.plants import make_plant
from policies.plants.base import white_noise_rollouts
from policies.recording import rollouts_dataset
from sysid.data import write_dataset


def dataset_name(plant: str, seed: int) -> str:
    return f"{plant}-noise-seed{seed}"


@flow(name="record-rollouts")
def record_rollouts(
    plant: str,
    store: str,
    episodes: int = 10,
    command_std: float = 1.0,
    seed: int = 0,
    history: int = 4,
) -> dict[str, Any]:
    """Record ``episodes`` white-noise episodes of ``plant`` into ``<plant>-noise-seed<seed>``
    (the newest episode is its test split; ``history`` samples of inputs and outputs are
    its protocol).

    Returns:
        ``dataset``, ``episodes``, ``steps`` (environment steps, the interaction spent) and
        ``seconds`` on the plant, ``sha256``.

    Raises:
        ValueError: for an unknown plant, fewer than 2 episodes, or a std or history that is
            not positive.
    """
    if episodes < 2:
        raise ValueError(
            f"a rollouts dataset needs at least 2 episodes (train, test), got {episodes}"
        )
    if command_std <= 0 or history < 1:
        raise ValueError(f"command std {command_std} and history {history} must be positive")
    target = make_plant(plant, seed)
    rollouts = white_noise_rollouts(target, episodes, command_std, seed)
    name = dataset_name(plant, seed)
    description = f"white-noise rollouts, command std {command_std}, seed {seed}"
    written = write_dataset(
        rollouts_dataset(name, target, rollouts, (history, history), description), store
    )
    return {
        "dataset": name,
        "episodes": episodes,
        "steps": sum(len(r.t) for r in rollouts),
        "seconds": float(sum(r.seconds for r in rollouts)),
        "sha256": written.sha256,
    }
