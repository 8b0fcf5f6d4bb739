"""The ``tune-pid`` flow: PILCO-PID started from a registered dynamics model.

The model's layout names the Parquet dataset of the rollouts it was trained on; those are
the loop's data, so no random rollouts are run. New rollouts are stored as the dataset
``<plant>-tune-pid-<run>``; each iteration's models are registered as in the benchmark.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from prefect import flow

from pipelines.liveness import tracked_run
from pipelines.policy_registry import register_iteration
from pipelines.registry import download_deft_artifact
from pipelines.tracking import git_commit, log_dataset_input, use_tracking_store
from policies.persistence import SavedDynamics, SavedPolicy, load_dynamics
from policies.pilco_pid import default_config, run_pilco_pid
from policies.plants import make_plant
from policies.plants.base import Plant, Rollout
from policies.recording import rollouts_dataset
from sysid.data import read_dataset, write_dataset


def load_registered_dynamics(model_uri: str) -> SavedDynamics:
    """Download a registered PILCO-PID dynamics model.

    Raises:
        ValueError: when the URI names no model, or a model that is not one.
    """
    return load_dynamics(
        download_deft_artifact(model_uri, "pilco_dynamics", "a PILCO-PID dynamics model")
    )


def check_fits(model_uri: str, layout: dict[str, Any], plant: Plant, hold: int) -> None:
    """Refuse a model trained for another plant, other channels or another period.

    Raises:
        ValueError: naming what the model was trained on and what the plant has.
    """
    if layout.get("plant") != plant.name:
        raise ValueError(
            f"model '{model_uri}' was trained on plant '{layout.get('plant')}', not '{plant.name}'"
        )
    for kind, signals in (("inputs", plant.inputs), ("outputs", plant.outputs)):
        names = [s.name for s in signals]
        if layout.get(kind) != names:
            raise ValueError(
                f"model '{model_uri}' was trained with {kind} {layout.get(kind)}; plant "
                f"'{plant.name}' has {names}"
            )
    period = plant.dt * hold
    if not math.isclose(float(layout.get("dt", math.nan)), period, rel_tol=1e-9):
        raise ValueError(
            f"model '{model_uri}' was trained at a period of {layout.get('dt')} s; plant "
            f"'{plant.name}' is controlled every {period:g} s ({hold} x {plant.dt:g} s)"
        )


def stored_rollouts(store: str, name: str) -> list[Rollout]:
    """The rollouts of a dataset written by the benchmark (one experiment each)."""
    dataset = read_dataset(store, name)
    return [Rollout(e.t, e.u, e.y, terminated=False) for e in dataset.experiments]


@flow(name="tune-pid")
def tune_pid(
    plant: str, model_uri: str, store: str, max_iterations: int = 8, seed: int = 0
) -> dict[str, Any]:
    """Optimize, run and refit from the registered model; returns the outcome."""
    import mlflow

    experiment = use_tracking_store()  # before the download: the URI resolves in this store
    saved = load_registered_dynamics(model_uri)
    layout = saved.layout
    config = dataclasses.replace(
        default_config(plant, seed), history_y=layout["history_y"], history_u=layout["history_u"],
        hold=layout["hold"], max_iterations=max_iterations,
    )  # fmt: skip
    target = make_plant(plant, seed)
    check_fits(model_uri, layout, target, default_config(plant, seed).hold)
    earlier = stored_rollouts(store, saved.layout["rollouts_dataset"])
    with tracked_run(experiment_id=experiment, run_name=f"tune-pid-{plant}") as run:
        mlflow.log_params({"plant": plant, "model_uri": model_uri, "git_commit": git_commit(),
                           "earlier_rollouts": len(earlier)})  # fmt: skip
        result = run_pilco_pid(target, config, rollouts=earlier, model=saved.model)
        name = f"{plant}-tune-pid-{run.info.run_id[:8]}"
        new = result.rollouts[len(earlier) :]
        layout = saved.layout | {"rollouts_dataset": name}
        written = write_dataset(
            rollouts_dataset(name, target, result.rollouts, (config.history_y, config.history_u),
                             f"tune-pid rollouts on {plant} from {model_uri}"),
            store,
        )  # fmt: skip
        log_dataset_input(store, name, written.sha256, "rollouts")
        for k, it in enumerate(result.iterations, start=1):
            mlflow.log_metrics(
                {"predicted_cost": it.predicted_cost, "experienced_cost": it.experienced_cost},
                step=k,
            )
            policy = SavedPolicy(
                config.structure, np.array(it.theta), target.dt * config.hold,
                config.error_index, target.command_limit,
            )  # fmt: skip
            # iteration k's model: the given one, then refits on the rollouts so far
            lineage = {
                "dataset": name, "dataset_sha256": written.sha256,
                "rollouts": str(len(earlier) + k - 1), "source_model": model_uri,
            }  # fmt: skip
            register_iteration(
                target, SavedDynamics(it.model, layout), policy, it.experienced_cost,
                run.info.run_id, k, lineage,
            )  # fmt: skip
        seconds = float(sum(r.seconds for r in new))
        gains = dict(zip(config.structure.names, result.iterations[-1].theta, strict=True))
        outcome = {
            "success": result.success, "iterations": len(result.iterations),
            "new_rollouts": len(new), "interaction_seconds": seconds, "final_gains": gains,
        }  # fmt: skip
        mlflow.log_metrics({"success": float(result.success), "interaction_seconds": seconds})
    return outcome
