"""The ``tune-pid`` flow: PILCO-PID started from a registered dynamics model, and the
``identify-plant`` flow that registers such a model from white-noise rollouts.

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

from pipelines.tracking.liveness import tracked_run
from pipelines.tracking.policy_registry import (
    dynamics_layout,
    register_dynamics,
    register_iteration,
)
from pipelines.tracking.registry import download_deft_artifacts
from pipelines.tracking.store import git_commit, log_dataset_input, use_tracking_store
from policies.persistence import SavedDynamics, SavedPolicy, load_dynamics
from policies.pilco_pid import (
    HeldPlant,
    default_config,
    fit_dynamics,
    random_rollouts,
    run_pilco_pid,
)
from policies.plants import make_plant
from policies.plants.base import Plant, Rollout
from policies.recording import rollouts_dataset
from sysid.data import read_dataset, write_dataset
from sysid.in_units import narx_in_units
from sysid.persistence import load_model


def load_registered_dynamics(model_uri: str, store: str) -> SavedDynamics:
    """Download a registered dynamics model for PILCO-PID: one of its own, or a GP-NARX or
    MSGP that ``deft bench sysid`` trained on a plant's rollouts dataset in ``store`` (as a
    GP-NARX in the plant's units, :func:`sysid.in_units.narx_in_units`; its layout is read
    from that dataset).

    Raises:
        ValueError: when the URI names no model, a model of neither kind, or a sysid model
            of another family or of a dataset that holds no plant's rollouts.
    """
    artifacts = download_deft_artifacts(model_uri)
    if "pilco_dynamics" in artifacts:
        return load_dynamics(artifacts["pilco_dynamics"])
    if "model" not in artifacts:
        raise ValueError(f"model URI '{model_uri}' is not a dynamics model")
    trained = load_model(artifacts["model"])
    try:
        model = narx_in_units(trained)
    except ValueError as error:
        raise ValueError(f"model '{model_uri}': {error}") from None
    name = trained.spec.dataset
    dataset = read_dataset(store, name)
    plant = dataset.info.get("plant")
    if plant is None:
        raise ValueError(
            f"model '{model_uri}' was trained on dataset '{name}', which holds no plant's "
            "rollouts (no 'plant' in its info)"
        )
    layout = {
        "plant": plant, "inputs": [c.name for c in dataset.inputs],
        "outputs": [c.name for c in dataset.outputs], "history_y": trained.spec.history_y,
        "history_u": trained.spec.history_u, "hold": default_config(plant).hold,
        "dt": dataset.experiments[0].dt, "rollouts_dataset": name,
    }  # fmt: skip
    return SavedDynamics(model, layout)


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


@flow(name="identify-plant")
def identify_plant(plant: str, store: str, seed: int = 0) -> dict[str, Any]:
    """PILCO-PID's random rollouts of the plant (stored as ``<plant>-random-seed<seed>``) and
    its GP-NARX fitted on them, registered as ``<plant>-gp-narx`` without a score (no
    controller was tuned on it yet, so it never becomes champion).

    Returns:
        ``model_uri`` (the new version), ``dataset``, ``rollouts``, ``interaction_seconds``.
    """
    import mlflow

    experiment = use_tracking_store()
    config = default_config(plant, seed)
    target = make_plant(plant, seed)
    rollouts = random_rollouts(HeldPlant(target, config.hold), config)
    name = f"{plant}-random-seed{seed}"
    history = (config.history_y, config.history_u)
    written = write_dataset(
        rollouts_dataset(name, target, rollouts, history, f"white-noise rollouts, seed {seed}"),
        store,
    )
    model = fit_dynamics(rollouts, config)
    layout = dynamics_layout(plant, history, config.hold, target.dt * config.hold, name)
    with tracked_run(experiment_id=experiment, run_name=f"identify-{plant}") as run:
        mlflow.log_params({"plant": plant, "seed": seed, "git_commit": git_commit(),
                           "rollouts": len(rollouts)})  # fmt: skip
        log_dataset_input(store, name, written.sha256, "rollouts")
        lineage = {"dataset": name, "dataset_sha256": written.sha256,
                   "rollouts": str(len(rollouts))}  # fmt: skip
        version, _ = register_dynamics(
            target, SavedDynamics(model, layout), None, run.info.run_id, 0, lineage
        )
    return {
        "model_uri": f"models:/{plant}-gp-narx/{version}", "dataset": name,
        "rollouts": len(rollouts), "interaction_seconds": float(sum(r.seconds for r in rollouts)),
    }  # fmt: skip


@flow(name="tune-pid")
def tune_pid(
    plant: str, model_uri: str, store: str, max_iterations: int = 8, seed: int = 0
) -> dict[str, Any]:
    """Optimize, run and refit from the registered model.

    Returns:
        ``success``, ``iterations``, ``new_rollouts``, ``interaction_seconds`` (of the new
        rollouts), ``final_gains``, ``curve`` (per iteration: predicted and experienced
        cost, success) and ``controller`` (the last iteration's registered PID, a URI).
    """
    import mlflow

    experiment = use_tracking_store()  # before the download: the URI resolves in this store
    saved = load_registered_dynamics(model_uri, store)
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
            registered = register_iteration(
                target, SavedDynamics(it.model, layout), policy, it.experienced_cost,
                run.info.run_id, k, lineage,
            )  # fmt: skip
        seconds = float(sum(r.seconds for r in new))
        gains = dict(zip(config.structure.names, result.iterations[-1].theta, strict=True))
        outcome = {
            "success": result.success, "iterations": len(result.iterations),
            "new_rollouts": len(new), "interaction_seconds": seconds, "final_gains": gains,
            "curve": [
                {"iteration": k, "predicted_cost": it.predicted_cost,
                 "experienced_cost": it.experienced_cost, "success": it.success}
                for k, it in enumerate(result.iterations, start=1)
            ],
            "controller": f"models:/{plant}-pid/{registered[f'{plant}-pid'][0]}",
        }  # fmt: skip
        mlflow.log_metrics({"success": float(result.success), "interaction_seconds": seconds})
    return outcome
