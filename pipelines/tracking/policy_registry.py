"""PILCO-PID's hand-over through MLflow: each iteration's dynamics model and the tuned PID
as pyfunc models (:class:`pipelines.tracking.registry.DeftModel`), registered as
``<plant>-gp-narx`` and ``<plant>-pid``; ``champion`` follows the lowest experienced cost.

Pyfunc of a policy: one row per controller period with the measured outputs ``y.<name>``
(each the mean of the plant's samples over the period, as in training; optionally also the
goals ``goal.<name>`` of the controlled ones) -> the clipped commands ``u.<name>`` of a
PID started fresh at the first row.

Pyfunc of a dynamics model: one row per period of a recorded trajectory (``u.*``, ``y.*``)
-> the one-step prediction ``mean.y.*``, ``std.y.*`` of the next outputs from each row's
history (the first ``L - 1`` rows, without a history, are NaN).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from pipelines.tracking.predictors import prefixed
from pipelines.tracking.registry import log_deft_model, register
from policies.persistence import (
    SavedDynamics,
    SavedPolicy,
    save_dynamics,
    save_policy,
)
from policies.plants.base import Plant

COST_TAG = "experienced_cost"


def column_signature(inputs: list[str], outputs: list[str], optional: tuple[str, ...] = ()) -> Any:
    """A pyfunc signature of named double columns (``optional`` ones may be absent)."""
    from mlflow.models import ModelSignature
    from mlflow.types import ColSpec, Schema, TensorSpec

    cols: list[ColSpec | TensorSpec] = [ColSpec("double", c) for c in inputs]
    cols += [ColSpec("double", c, required=False) for c in optional]
    outs: list[ColSpec | TensorSpec] = [ColSpec("double", c) for c in outputs]
    return ModelSignature(inputs=Schema(cols), outputs=Schema(outs))


def dynamics_layout(
    plant: str, history: tuple[int, int], hold: int, dt: float, dataset: str
) -> dict[str, Any]:
    """What a PILCO-PID dynamics model needs beside its weights: the plant, the NARX
    ``history`` ``(L_y, L_u)``, the controller's ``hold`` and period ``dt``, and the dataset
    of the rollouts it was trained on."""
    return {
        "plant": plant, "history_y": history[0], "history_u": history[1], "hold": hold,
        "dt": dt, "rollouts_dataset": dataset,
    }  # fmt: skip


def register_dynamics(
    plant: Plant, dynamics: SavedDynamics, experienced_cost: float | None, run_id: str,
    iteration: int, lineage: dict[str, str],
) -> tuple[str, bool]:  # fmt: skip
    """Log and register a dynamics model as ``<plant>-gp-narx`` (in the active run); without
    ``experienced_cost`` (no controller was tuned on it yet) it never becomes champion.

    Returns:
        (version, became champion).
    """
    inputs, outputs = [s.name for s in plant.inputs], [s.name for s in plant.outputs]
    layout = dynamics.layout | {"inputs": inputs, "outputs": outputs}
    with tempfile.TemporaryDirectory(prefix="deft-dynamics-") as folder:
        saved = save_dynamics(SavedDynamics(dynamics.model, layout), Path(folder) / "dynamics")
        y_cols, u_cols = prefixed(outputs, "y"), prefixed(inputs, "u")
        signature = column_signature(
            u_cols + y_cols, [f"{k}.{c}" for k in ("mean", "std") for c in y_cols]
        )
        uri = log_deft_model(
            "pilco_dynamics", saved, signature, name=f"dynamics-iteration-{iteration}"
        )
    name = f"{plant.name}-gp-narx"
    return register(uri, name, experienced_cost, run_id, score=COST_TAG, lineage=lineage)


def register_iteration(
    plant: Plant,
    dynamics: SavedDynamics,
    policy: SavedPolicy,
    experienced_cost: float,
    run_id: str,
    iteration: int,
    lineage: dict[str, str],
) -> dict[str, tuple[str, bool]]:
    """Log and register one iteration's dynamics model and controller (in the active run).

    ``lineage`` (the rollouts ``dataset``, its ``dataset_sha256``, the number of
    ``rollouts`` the model was trained on, a ``source_model`` it started from) is recorded
    on both versions; the controller's also names the dynamics model version it was tuned
    on (``dynamics_model``, a ``models:/`` URI).

    Returns:
        Registered name -> (version, became champion).
    """
    import json

    dyn_name, pol_name = f"{plant.name}-gp-narx", f"{plant.name}-pid"
    registered = {
        dyn_name: register_dynamics(plant, dynamics, experienced_cost, run_id, iteration, lineage)
    }
    inputs, outputs = [s.name for s in plant.inputs], [s.name for s in plant.outputs]
    with tempfile.TemporaryDirectory(prefix="deft-pid-") as folder:
        pol_folder = save_policy(policy, Path(folder) / "policy")
        (pol_folder / "channels.json").write_text(
            json.dumps({"inputs": inputs, "outputs": outputs})
        )
        controlled = [outputs[k] for k in policy.error_index]
        pol_sig = column_signature(
            prefixed(outputs, "y"), prefixed(inputs, "u"), tuple(prefixed(controlled, "goal"))
        )
        pol_uri = log_deft_model(
            "policy", pol_folder, pol_sig, name=f"policy-iteration-{iteration}"
        )
        tuned_on = {"dynamics_model": f"models:/{dyn_name}/{registered[dyn_name][0]}"}
        registered[pol_name] = register(
            pol_uri, pol_name, experienced_cost, run_id, score=COST_TAG,
            lineage=lineage | tuned_on,
        )  # fmt: skip
    return registered
