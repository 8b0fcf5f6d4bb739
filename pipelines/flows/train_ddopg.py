"""The ``ddopg`` flow: train a DD-OPG policy on one environment, or resume a registered one
with all its stored off-policy trajectories; log the run and register the learner.

Registered as ``<env>-ddopg``: ``models:/<env>-ddopg@latest`` is the newest version (MLflow
resolves the reserved alias itself), ``champion`` follows the highest final return (mean of
the last 5 episodes).

Pyfunc of a DD-OPG policy: one row per state with the observation columns ``obs.<k>`` ->
the deterministic actions ``action.<k>``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow

from pipelines.tracking.liveness import tracked_run
from pipelines.tracking.policy_registry import column_signature
from pipelines.tracking.registry import download_deft_artifact, log_deft_model, register
from pipelines.tracking.store import git_commit, use_tracking_store
from policies.ddopg import Ddopg, DdopgConfig, default_config
from policies.ddopg_persistence import SavedDdopg, load_ddopg, save_ddopg
from policies.environments import horizon_of, make_env

SCORE_TAG = "negative_return"
"""Registry score (lower is better): minus the final return."""


def registered_name(env: str) -> str:
    return f"{env}-ddopg"


def load_registered(model_uri: str) -> SavedDdopg:
    """Raises ``ValueError`` when the URI names no model or one that is not DD-OPG's."""
    return load_ddopg(download_deft_artifact(model_uri, "ddopg_policy", "a DD-OPG policy"))


@flow(name="ddopg")
def train_ddopg(
    env: str,
    steps: int,
    seed: int = 0,
    resume: str | None = None,
    config: DdopgConfig | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Collect ``steps`` more environment steps with DD-OPG; returns the outcome (with the
    ``curve``: every episode's return against the environment steps so far).

    Raises:
        ValueError: for a bad environment or budget, or a resume URI that is not a DD-OPG
            policy of ``env``.
    """
    import mlflow

    if steps < 1:
        raise ValueError(f"the step budget must be positive, got {steps}")
    environment = make_env(env)
    if resume is not None:
        saved = load_registered(resume)
        if saved.env != env:
            raise ValueError(f"'{resume}' is a DD-OPG policy of '{saved.env}', not of '{env}'")
        agent = Ddopg(
            environment, saved.config, saved.params, saved.buffer, seed, saved.curve,
            saved.total_steps,
        )  # fmt: skip
    else:
        agent = Ddopg.fresh(environment, config or default_config(env), seed)
    start_steps, start_iterations = agent.total_steps, len(agent.buffer)
    experiment = use_tracking_store("deft-policies")
    with tracked_run(experiment_id=experiment, run_name=f"ddopg-{env}") as run:
        mlflow.log_params(
            {"env": env, "seed": seed, "steps": steps, "resume": resume or "",
             "horizon": horizon_of(env), "git_commit": git_commit()}
            | {f"ddopg.{k}": v for k, v in agent.config.__dict__.items()}
        )  # fmt: skip

        def log(iteration: int, metrics: dict[str, float]) -> None:
            mlflow.log_metrics(metrics, step=iteration)

        curve = agent.train(steps, callback=log, progress=progress)
        new_returns = curve.returns[start_iterations:]
        final = float(np.mean(curve.returns[-5:]))
        mlflow.log_metrics({"final_return": final, "iterations": float(len(agent.buffer))})
        saved = SavedDdopg.of(agent, env, horizon_of(env))
        with tempfile.TemporaryDirectory(prefix="deft-ddopg-") as tmp:
            folder = save_ddopg(saved, Path(tmp) / "ddopg")
            columns = column_signature(
                [f"obs.{k}" for k in range(saved.shape.obs_dim)],
                [f"action.{k}" for k in range(saved.shape.act_dim)],
            )
            uri = log_deft_model("ddopg_policy", folder, columns, name="policy")
        name = registered_name(env)
        version, champion = register(uri, name, -final, run.info.run_id, score=SCORE_TAG)
    return {
        "env": env,
        "registered": f"models:/{name}/{version}",
        "champion": champion,
        "run_id": run.info.run_id,
        "first_return": new_returns[0],
        "final_return": final,
        "env_steps": agent.total_steps - start_steps,
        "total_env_steps": agent.total_steps,
        "trajectories": len(agent.buffer),
        "curve": {"steps": list(curve.steps), "returns": list(curve.returns)},
    }
