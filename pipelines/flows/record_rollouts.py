"""The ``record-rollouts`` flow: white-noise episodes of a plant at its own period, stored as a
rollouts dataset that ``deft bench sysid`` trains on (for example the PR-SSM behind a learned
simulator, ``deft ddopg --pretrain-model``). Re-running with the same arguments rewrites the
same dataset."""

from __future__ import annotations

from typing import Any

from prefect import flow

from policies.plants import make_plant
from policies.recording import white_noise_dataset
from sysid.data import write_dataset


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
    dataset, rollouts = white_noise_dataset(
        make_plant(plant, seed), episodes, command_std, seed, history
    )
    written = write_dataset(dataset, store)
    return {
        "dataset": dataset.name,
        "episodes": episodes,
        "steps": sum(len(r.t) for r in rollouts),
        "seconds": float(sum(r.seconds for r in rollouts)),
        "sha256": written.sha256,
    }
