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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from prefect import flow

from pipelines.tracking.liveness import tracked_run
from pipelines.tracking.policy_registry import column_signature
from pipelines.tracking.registry import (
    download_deft_artifact,
    download_deft_artifacts,
    log_deft_model,
    register,
)
from pipelines.tracking.store import git_commit, log_dataset_input, use_tracking_store
from policies.ddopg import Ddopg, DdopgConfig, default_config, pretrained
from policies.ddopg_persistence import SavedDdopg, load_ddopg, save_ddopg
from policies.environments import horizon_of, learned_env, make_env
from sysid.data import read_dataset
from sysid.data.store import stored_sha256
from sysid.persistence import load_model

SCORE_TAG = "negative_return"
"""Registry score (lower is better): minus the final return."""


def registered_name(env: str) -> str:
    return f"{env}-ddopg"


def load_registered(model_uri: str) -> SavedDdopg:
    """Raises ``ValueError`` when the URI names no model or one that is not DD-OPG's."""
    return load_ddopg(download_deft_artifact(model_uri, "ddopg_policy", "a DD-OPG policy"))


@dataclass(frozen=True)
class Pretraining:
    """A registered PR-SSM to practise on first, and for how many simulated steps."""

    model_uri: str
    steps: int
    store: str
    """The Parquet store holding the model's training dataset (its rollouts)."""


def load_simulator(pretraining: Pretraining, env: str) -> tuple[gym.Env[Any, Any], dict[str, Any]]:
    """The learned simulator of ``env`` from the registered PR-SSM, and its lineage: the
    dataset it was trained on, its sha256 and its environment steps (``data_steps``), which
    count against the real-interaction budget.

    Raises:
        ValueError: for a URI that names no sysid model, a model that is not a PR-SSM of
            the environment's plant at its period, or an environment without a plant.
    """
    uri = pretraining.model_uri
    if pretraining.steps < 1:
        raise ValueError(f"the pretraining budget must be positive, got {pretraining.steps}")
    artifacts = download_deft_artifacts(uri)
    if "model" not in artifacts:
        raise ValueError(f"model URI '{uri}' is not a sysid model")
    trained = load_model(artifacts["model"])
    name = trained.spec.dataset
    dataset = read_dataset(pretraining.store, name)
    simulator = learned_env(env, trained, dataset.experiments[0].dt, f"model '{uri}'")
    lineage = {
        "dataset": name,
        "dataset_sha256": stored_sha256(pretraining.store, name),
        "data_steps": sum(len(e.t) for e in dataset.experiments),
    }
    return simulator, lineage


@flow(name="ddopg")
def train_ddopg(
    env: str,
    steps: int,
    seed: int = 0,
    resume: str | None = None,
    config: DdopgConfig | None = None,
    progress: bool = True,
    pretraining: Pretraining | None = None,
) -> dict[str, Any]:
    """Collect ``steps`` more environment steps with DD-OPG; returns the outcome (with the
    ``curve``: every episode's return against the environment steps so far). With
    ``pretraining``, DD-OPG first practises on the registered PR-SSM as a learned simulator
    (:func:`policies.ddopg.pretrained`) and the real learner starts from that policy; the
    outcome then counts the model's data in ``real_steps_with_data``.

    Raises:
        ValueError: for a bad environment or budget, a resume URI that is not a DD-OPG
            policy of ``env``, both a resume and a pretraining, or a model unfit to
            simulate ``env``.
    """
    import mlflow

    if steps < 1:
        raise ValueError(f"the step budget must be positive, got {steps}")
    if resume is not None and pretraining is not None:
        raise ValueError("give a resumed policy or a pretraining model, not both")
    environment = make_env(env)
    lineage: dict[str, Any] = {}
    if pretraining is not None:
        simulator, lineage = load_simulator(pretraining, env)
        (practice,), agent = pretrained(
            lambda _: simulator, environment, config or default_config(env), seed,
            pretraining.steps, progress=progress,
        )  # fmt: skip
        lineage |= {"pretrain_final_return": float(np.mean(practice.curve.returns[-5:]))}
    elif resume is not None:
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
        if pretraining is not None:
            mlflow.log_params(
                {"pretrain_model": pretraining.model_uri, "pretrain_steps": pretraining.steps,
                 "model_data_steps": lineage["data_steps"]}
            )  # fmt: skip
            mlflow.log_metric("pretrain_final_return", lineage["pretrain_final_return"])
            log_dataset_input(
                pretraining.store, lineage["dataset"], lineage["dataset_sha256"], "simulator"
            )
            mlflow.set_tag("source_model", pretraining.model_uri)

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
    } | (
        {
            "pretrain_final_return": lineage["pretrain_final_return"],
            "model_data_steps": lineage["data_steps"],
            "real_steps_with_data": agent.total_steps + lineage["data_steps"],
        }
        if pretraining is not None
        else {}
    )
