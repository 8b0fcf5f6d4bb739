"""The PILCO-PID benchmark flow: PILCO-PID and the Bayesian-optimization baseline per seed on
one plant, from zero gains; rows, figures (thesis Figs. 14 and 15) and MLflow runs.

Every rollout either method collects is stored in the Parquet store as a dataset
``<plant>-<method>-seed<k>`` (one experiment per rollout), so it is sysid data too.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots
from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture
from prefect.task_runners import ThreadPoolTaskRunner

from pipelines.flows.benchmark import publish, run_jobs
from pipelines.flows.partial import resumable_run
from pipelines.flows.runners import Runner, task_runner
from pipelines.tracking.liveness import mark_stale_runs, tracked_run
from pipelines.tracking.policy_registry import dynamics_layout, register_iteration
from pipelines.tracking.store import git_commit, log_dataset_input, use_tracking_store
from policies.bo_pid import tune_by_bayesian_optimization
from policies.persistence import SavedDynamics, SavedPolicy
from policies.pilco_pid import PilcoPidConfig, PilcoPidResult, default_config, run_pilco_pid
from policies.plants import make_plant
from policies.recording import rollouts_dataset
from policies.trials import largest_push, tracking_trial
from sysid.data import write_dataset
from sysid.reproducible import one_torch_thread

METHODS = ("pilco-pid", "bayes-opt")
BO_BOUND = 1.0
"""Bayesian optimization's box, +/- this many natural gain units (:func:`gain_scale`): it
contains every PILCO-PID solution of the cartpole-lag benchmark (the largest, seed 3's
``Kd_x``, at 0.51), where the former +/- 2 left 2^5 = 32 times the volume to search."""


@dataclass(frozen=True)
class PidRow:
    method: str
    seed: int
    success: bool
    iterations: int | None
    """Policy iterations after the random rollouts up to success (``None``: none)."""
    rollouts_to_success: int | None
    rollouts: int
    """Rollouts the method ran (its budget when it did not succeed)."""
    interaction_seconds: float
    """Plant time of all rollouts the method ran."""
    final_cost: float
    """Experienced cost per step of the last rollout."""
    final_gains: dict[str, float]
    seconds: float
    """Wall time of the method's run."""
    largest_push: float | None = None
    """Largest impulse on the pole (rad/s) the final controller balances through
    (:func:`policies.trials.largest_push`; cartpole-lag only)."""
    tracking_cart_rms: float | None = None
    """RMS cart error (m) of the final controller following a 0.1 m, 10 s sine over the
    second half of 20 s (:func:`policies.trials.tracking_trial`); ``None`` if it fell."""
    budget_rollouts: int | None = None
    """Bayesian optimization: the rollouts it was given (PILCO-PID's on the same seed)."""
    budget_seconds: float | None = None
    """Bayesian optimization: the plant seconds it was given (PILCO-PID's on the same seed)."""
    model: str | None = None
    """PILCO-PID's dynamics model (``gp-narx`` or ``msgp``); ``None`` for Bayesian
    optimization, which has none."""


def _pilco_row(result: PilcoPidResult, config: PilcoPidConfig, seed: int, seconds: float) -> PidRow:
    last = result.iterations[-1]
    n = len(result.iterations)
    return PidRow(
        "pilco-pid",
        seed,
        result.success,
        n if result.success else None,
        config.random_rollouts + n if result.success else None,
        len(result.rollouts),
        result.interaction_seconds,
        last.experienced_cost,
        dict(zip(config.structure.names, last.theta, strict=True)),
        seconds,
        model=config.model,
    )


def rollouts_name(plant: str, method: str, seed: int, model: str | None) -> str:
    """The rollouts dataset of one job: ``<plant>-<method>-seed<k>``, with ``-msgp`` after
    the method for PILCO-PID on MSGP."""
    tag = f"-{model}" if model not in (None, "gp-narx") else ""
    return f"{plant}-{method}{tag}-seed{seed}"


@task(task_run_name="{method}-{model}-{plant}-seed{seed}", cache_policy=NO_CACHE)
def tune_job(
    plant: str, method: str, seed: int, store: str, max_iterations: int,
    budget: tuple[int, float] | None = None, model: str | None = "gp-narx",
) -> dict[str, Any]:  # fmt: skip
    """One (method, model, seed): the row, the per-iteration curve and what the figures need.
    ``budget``, the rollouts and plant seconds PILCO-PID used on the same seed, is Bayesian
    optimization's (default: PILCO-PID's largest rollout budget); ``model`` PILCO-PID's
    dynamics model.

    Runs on one torch thread (:func:`sysid.reproducible.one_torch_thread`), so the numbers do
    not depend on the runner."""
    with one_torch_thread():
        return _tune(plant, method, seed, store, max_iterations, budget, model)


def _tune(
    plant: str, method: str, seed: int, store: str, max_iterations: int,
    budget: tuple[int, float] | None = None, model: str | None = "gp-narx",
) -> dict[str, Any]:  # fmt: skip
    import time

    config = default_config(plant, seed)
    config = dataclasses.replace(config, max_iterations=max_iterations)
    name = rollouts_name(plant, method, seed, model if method == "pilco-pid" else None)
    start = time.perf_counter()
    if method == "pilco-pid":
        config = dataclasses.replace(config, model=model or "gp-narx")
        result = run_pilco_pid(make_plant(plant, seed), config)
        row = _pilco_row(result, config, seed, time.perf_counter() - start)
        rollouts = result.rollouts
        curve = [
            {"iteration": k + 1, "predicted_cost": it.predicted_cost,
             "experienced_cost": it.experienced_cost, "success": it.success, "note": it.note}
            for k, it in enumerate(result.iterations)
        ]  # fmt: skip
        hand_over = hand_over_models(plant, seed, config, result, name)
        bands = [
            {"iteration": k + 1, "mean": it.prediction.y_mean.tolist(),
             "std": it.prediction.y_var.sqrt().tolist(), "y": it.rollout.y.tolist(),
             "dt": float(it.rollout.t[1] - it.rollout.t[0])}
            for k, it in enumerate(result.iterations)
        ]  # fmt: skip
    elif method == "bayes-opt":
        given, seconds = budget or (config.random_rollouts + max_iterations, 0.0)
        bo = tune_by_bayesian_optimization(
            make_plant(plant, seed), config, budget=given, seconds=seconds, bound=BO_BOUND
        )
        last = bo.evaluations[-1]
        n = bo.rollouts_to_success
        row = PidRow(
            "bayes-opt",
            seed,
            n is not None,
            None,
            n,
            len(bo.evaluations),
            bo.interaction_seconds,
            last.cost,
            dict(zip(config.structure.names, last.theta, strict=True)),
            time.perf_counter() - start,
            budget_rollouts=given,
            budget_seconds=seconds,
        )
        rollouts = [e.rollout for e in bo.evaluations]
        curve = [
            {"iteration": k + 1, "experienced_cost": e.cost, "success": e.success}
            for k, e in enumerate(bo.evaluations)
        ]
        bands = []
        hand_over = []
    else:
        raise ValueError(f"unknown method '{method}' (known: {', '.join(METHODS)})")
    if plant == "cartpole-lag":
        row = with_trials(row, config)
    dataset = rollouts_dataset(
        name,
        make_plant(plant, seed),
        rollouts,
        (config.history_y, config.history_u),
        f"{method} rollouts on {plant}, seed {seed}"
        + (f" (dynamics model {config.model})" if method == "pilco-pid" else ""),
    )
    written = write_dataset(dataset, store)
    return {
        "row": asdict(row), "curve": curve, "bands": bands, "config": _config_params(config),
        "hand_over": hand_over, "dataset": {"name": dataset.name, "sha256": written.sha256},
    }  # fmt: skip


def with_trials(row: PidRow, config: PilcoPidConfig) -> PidRow:
    """The row with the final controller's impulse and tracking trials."""
    theta = np.array([row.final_gains[n] for n in config.structure.names])
    tracking = tracking_trial(config.structure, theta, hold=config.hold)
    return dataclasses.replace(
        row,
        largest_push=largest_push(config.structure, theta, hold=config.hold),
        tracking_cart_rms=float(tracking.error_rms[0]) if tracking.survived else None,
    )


def hand_over_models(
    plant: str, seed: int, config: PilcoPidConfig, result: PilcoPidResult, dataset: str
) -> list[tuple[SavedDynamics, SavedPolicy, float, int]]:
    """Each iteration's dynamics model (an MSGP as its one-step GP-NARX in units) and
    controller, ready to register, and the number of rollouts the model was trained on."""
    held_dt = make_plant(plant, seed).dt * config.hold
    layout = dynamics_layout(
        plant, (config.history_y, config.history_u), config.hold, held_dt, dataset
    )  # fmt: skip
    limit = make_plant(plant, seed).command_limit
    out = []
    before = len(result.rollouts) - len(result.iterations)  # the random ones
    for k, it in enumerate(result.iterations):
        policy = SavedPolicy(
            config.structure, np.array(it.theta), held_dt, config.error_index, limit
        )
        out.append((SavedDynamics(it.model, layout), policy, it.experienced_cost, before + k))
    return out


def _config_params(config: PilcoPidConfig) -> dict[str, str]:
    fields = {
        k: getattr(config, k) for k in config.__dataclass_fields__
    }  # shallow: keep the structure
    params = {k: str(v) for k, v in fields.items() if k != "structure"}
    params["structure"] = ",".join(config.structure.names)
    return params


def cost_figure(jobs: list[dict[str, Any]]) -> go.Figure:
    """Predicted against experienced cost per iteration (thesis Fig. 14), one line per seed."""
    figure = go.Figure()
    for job in jobs:
        if job["row"]["method"] != "pilco-pid":
            continue
        k = [c["iteration"] for c in job["curve"]]
        label = f"{job['row'].get('model') or 'gp-narx'} seed {job['row']['seed']}"
        figure.add_trace(
            go.Scatter(
                x=k,
                y=[c["predicted_cost"] for c in job["curve"]],
                name=f"{label} predicted",
                line={"dash": "dash"},
            )
        )
        figure.add_trace(
            go.Scatter(
                x=k,
                y=[c["experienced_cost"] for c in job["curve"]],
                name=f"{label} experienced",
            )
        )
    figure.update_layout(
        title="PILCO-PID: expected cost per step, predicted and experienced",
        xaxis_title="iteration",
        yaxis_title="cost per step",
        template="plotly_white",
    )
    return figure


def model_cost_figure(jobs: list[dict[str, Any]]) -> go.Figure:
    """Thesis Fig. 24's layout: predicted and experienced cost per iteration, mean and std
    over seeds, per dynamics model. A seed that succeeded keeps its last costs after it
    stopped (it is done, at that cost), so every iteration averages every seed."""
    figure = go.Figure()
    pilco = [j for j in jobs if j["row"]["method"] == "pilco-pid" and j["curve"]]
    for model in dict.fromkeys(j["row"].get("model") or "gp-narx" for j in pilco):
        curves = [j["curve"] for j in pilco if (j["row"].get("model") or "gp-narx") == model]
        length = max(len(c) for c in curves)
        for kind, dash in (("predicted_cost", "dash"), ("experienced_cost", None)):
            values = np.array([[c[min(k, len(c) - 1)][kind] for k in range(length)]
                               for c in curves])  # fmt: skip
            figure.add_trace(go.Scatter(
                x=list(range(1, length + 1)), y=values.mean(0),
                error_y={"type": "data", "array": values.std(0), "visible": True},
                name=f"{model} {kind.split('_')[0]} ({len(curves)} seeds)",
                line={"dash": dash},
            ))  # fmt: skip
    figure.update_layout(
        title="PILCO-PID per dynamics model: cost per step, mean and std over seeds",
        xaxis_title="iteration", yaxis_title="cost per step", template="plotly_white",
    )  # fmt: skip
    return figure


def band_figure(job: dict[str, Any], outputs: list[str]) -> go.Figure:
    """Predicted band (mean +/- 2 std) against the rollout for the first, middle and final
    iteration (thesis Fig. 15)."""
    bands = job["bands"]
    picks = sorted({0, len(bands) // 2, len(bands) - 1})
    titles = [f"iteration {bands[p]['iteration']}: {o}" for p in picks for o in outputs]
    figure = make_subplots(rows=len(picks), cols=len(outputs), subplot_titles=titles)
    for row, p in enumerate(picks, start=1):
        band = bands[p]
        mean, std, y = np.array(band["mean"]), np.array(band["std"]), np.array(band["y"])
        with np.errstate(invalid="ignore"):  # a lost prediction is inf: a gap, not a warning
            upper, lower = mean + 2 * std, mean - 2 * std
        t_pred = band["dt"] * np.arange(len(mean))
        t_roll = band["dt"] * np.arange(len(y))
        for col in range(len(outputs)):
            show = row == 1 and col == 0
            figure.add_trace(
                go.Scatter(x=t_pred, y=upper[:, col], line={"width": 0}, showlegend=False),
                row=row,
                col=col + 1,
            )
            figure.add_trace(
                go.Scatter(
                    x=t_pred,
                    y=lower[:, col],
                    fill="tonexty",
                    line={"width": 0},
                    name="predicted +/- 2 std",
                    showlegend=show,
                ),
                row=row,
                col=col + 1,
            )
            figure.add_trace(
                go.Scatter(
                    x=t_roll, y=y[:, col], name="rollout", showlegend=show, line={"color": "black"}
                ),
                row=row,
                col=col + 1,
            )
    figure.update_layout(
        title=f"PILCO-PID seed {job['row']['seed']}",
        template="plotly_white",
        height=300 * len(picks),
    )
    return figure


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per method and dynamics model, over every seed: successes and the success rate, and
    mean/std of the rollouts and interaction seconds each seed used, a seed that never
    succeeded counted with all it ran (its budget)."""
    out = []
    for method, model in dict.fromkeys((r["method"], r.get("model")) for r in rows):
        group = [r for r in rows if r["method"] == method and r.get("model") == model]
        successes = sum(bool(r["success"]) for r in group)
        entry: dict[str, Any] = {
            "method": method, "model": model, "seeds": len(group), "successes": successes,
            "success_rate": successes / len(group),
        }  # fmt: skip
        for key in ("rollouts", "interaction_seconds"):
            values = np.array([r[key] for r in group], dtype=float)
            entry[f"{key}_mean"], entry[f"{key}_std"] = float(values.mean()), float(values.std())
        out.append(entry)
    return out


def _job_line(record: dict[str, Any]) -> str:
    """What a finished job printed: success, the rollouts and plant seconds it used."""
    row = record["row"]
    return (
        f"{'succeeded' if row['success'] else 'did not succeed'} after {row['rollouts']} "
        f"rollouts, {row['interaction_seconds']:.1f} s on the plant; final cost "
        f"{row['final_cost']:.3g}"
    )


def _record_job(
    plant: str, experiment: str, parent_run_id: str, job: dict[str, Any], store: str
) -> str:
    """One job as a nested run named as its rollouts dataset, with each iteration's models
    registered; its id."""
    import mlflow

    row = job["row"]
    with tracked_run(
        experiment_id=experiment, run_name=job["dataset"]["name"], nested=True,
        parent_run_id=parent_run_id,
        tags={"plant": plant, "method": row["method"], "model": row.get("model") or "none"},
    ) as child:  # fmt: skip
        mlflow.log_params(job["config"] | {"method": row["method"]})
        for c in job["curve"]:
            scores = {k: float(c[k]) for k in ("predicted_cost", "experienced_cost") if k in c}
            mlflow.log_metrics(scores, step=c["iteration"])
        final = {
            "success": float(row["success"]),
            "interaction_seconds": row["interaction_seconds"],
            "final_cost": row["final_cost"],
        }
        if row["rollouts_to_success"] is not None:
            final["rollouts_to_success"] = float(row["rollouts_to_success"])
        mlflow.log_metrics(final)
        dataset = job["dataset"]
        log_dataset_input(store, dataset["name"], dataset["sha256"], "rollouts")
        for k, (dynamics, policy, cost, used) in enumerate(job["hand_over"], start=1):
            lineage = {"dataset": dataset["name"], "dataset_sha256": dataset["sha256"],
                       "rollouts": str(used),
                       "trained_as": row.get("model") or "gp-narx"}  # fmt: skip
            registered = register_iteration(
                make_plant(plant), dynamics, policy, cost, child.info.run_id, k, lineage
            )
            mlflow.set_tags({f"registered.{n}.{k}": v for n, (v, _) in registered.items()})
        return str(child.info.run_id)


# one job at a time unless a caller picks another runner (:func:`run_benchmark`)
@flow(name="bench-pilco-pid", task_runner=ThreadPoolTaskRunner(max_workers=1))
def bench_pilco_pid(
    plant: str, seeds: list[int], out_json: str, store: str, methods: list[str],
    max_iterations: int = 8, resume: bool = False, models: list[str] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Run every (method, model, seed), write ``out_json`` and ``<stem>-figures/``, track in
    MLflow. PILCO-PID runs once per dynamics model in ``models`` (default ``gp-narx``),
    Bayesian optimization once per seed, with the budget PILCO-PID on GP-NARX (or the first
    model) used on that seed.

    Each finished job is recorded (nested run, registered models) as it finishes and kept in
    ``<stem>.partial.jsonl`` (:mod:`pipelines.flows.partial`); ``resume`` skips the ones an
    interrupted run of the same configuration finished.
    """
    import mlflow

    models = models or ["gp-narx"]
    out = Path(out_json)
    config = {"plant": plant, "seeds": seeds, "methods": methods, "models": models}
    experiment = use_tracking_store()
    mark_stale_runs()
    grid: list[tuple[str, str | None, int]] = [
        (method, model, seed)
        for method in methods
        for model in (models if method == "pilco-pid" else [None])
        for seed in seeds
    ]
    budget_model = "gp-narx" if "gp-narx" in models else models[0]
    with resumable_run(
        out, config | {"max_iterations": max_iterations}, ("method", "model", "seed"),
        resume=resume, experiment_id=experiment, run_name=f"bench-pilco-pid-{out.stem}",
    ) as bench:  # fmt: skip
        mlflow.log_params({"plant": plant, "seeds": json.dumps(seeds), "git_commit": git_commit()})
        # Bayesian optimization gets PILCO-PID's budget on the same seed: it is submitted
        # once that seed's PILCO-PID job is recorded (every PILCO-PID job is submitted first)
        order = sorted(grid, key=lambda k: k[0] != "pilco-pid")

        def submit(
            key: tuple[str, str | None, int], done: dict[Any, dict[str, Any]], _: str
        ) -> PrefectFuture[dict[str, Any]] | None:
            method, model, seed = key
            if method == "bayes-opt" and ("pilco-pid", budget_model, seed) in grid:
                pilco = done.get(("pilco-pid", budget_model, seed))
                if pilco is None:
                    return None
                budget = (pilco["row"]["rollouts"], pilco["row"]["interaction_seconds"])
                return tune_job.submit(plant, method, seed, store, max_iterations, budget, None)
            return tune_job.submit(plant, method, seed, store, max_iterations, None, model)

        def record(_: tuple[str, str | None, int], job: dict[str, Any]) -> dict[str, Any]:
            run_id = _record_job(plant, experiment, bench.parent.info.run_id, job, store)
            return {k: v for k, v in job.items() if k != "hand_over"} | {"run_id": run_id}

        in_order = run_jobs(
            bench, order, submit, record,
            describe=lambda key: " / ".join([key[0], *([key[1]] if key[1] else []),
                                             f"seed {key[2]}"]),
            outcome=_job_line,
        )  # fmt: skip
        records = [in_order[order.index(key)] for key in grid]
        rows = [r["row"] | {"run_id": r["run_id"]} for r in records]
        result = {
            "rows": rows,
            "summary": summarize(rows),
            "curves": [r["curve"] for r in records],
            "config": config,
        }
        outputs = [s.name for s in make_plant(plant).outputs]
        figures = {
            "cost.html": cost_figure(records),
            "cost-by-model.html": model_cost_figure(records),
        }
        pilco = [r for r in records if r["row"]["method"] == "pilco-pid" and r["bands"]]
        if pilco:
            figures["prediction.html"] = band_figure(pilco[0], outputs)
        publish(out, result, figures=figures)
    return result


def run_benchmark(
    plant: str, seeds: list[int], out_json: str, store: str, methods: list[str],
    max_iterations: int = 8, *, runner: Runner = "sequential", workers: int = 2,
    resume: bool = False, models: list[str] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """:func:`bench_pilco_pid` on the chosen task runner."""
    configured = bench_pilco_pid.with_options(task_runner=task_runner(runner, workers))
    result: dict[str, Any] = configured(
        plant, seeds, out_json, store, methods, max_iterations, resume, models
    )
    return result
