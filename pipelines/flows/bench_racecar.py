"""The race-car tracking benchmark (thesis Sec. 4.3.2): per seed and controller (static or
speed-scheduled PID), PILCO-PID from zero gains and, with the same interaction time,
Bayesian optimization of the same gains; each run's best controller (by drive cost) driven
in the 3-lap test on a fresh car; rows, figures (thesis Figs. 14, 18 and 20) and MLflow
runs; thesis Fig. 19's predicted positions over a batch of targets.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import plotly.graph_objects as go
from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture
from prefect.task_runners import ThreadPoolTaskRunner

from pipelines.flows.benchmark import publish, run_jobs
from pipelines.flows.partial import resumable_run
from pipelines.flows.runners import Runner, task_runner
from pipelines.tracking.liveness import mark_stale_runs, tracked_run
from pipelines.tracking.store import git_commit, use_tracking_store
from policies.pilco_pid_tracking import (
    TrackingConfig,
    lap_test,
    predicted_paths,
    run_tracking,
    tune_tracking_by_bayesian_optimization,
)
from policies.plants.race_track import RaceTrack
from policies.plants.racecar import RaceCar
from sysid.reproducible import one_torch_thread

METHODS = ("pilco-pid", "bayes-opt")
CONTROLLERS = ("pid", "scheduled-pid")
BANDS_SEED = 2000
"""Seeds the batch of targets every iteration's prediction is drawn on (Fig. 19)."""
LAP_TEST_SEED = 1000
"""The lap test's car is seeded ``LAP_TEST_SEED + seed``: its start offset and sensor noise
are not those of any training drive."""


@dataclass(frozen=True)
class TrackingRow:
    """One seed of one method and controller: the learning run and the lap test of its best
    controller."""

    method: str
    controller: str
    seed: int
    iterations: int
    rollouts: int
    interaction_seconds: float
    best_iteration: int
    success: bool
    """The lap test's 3 laps completed without leaving the track."""
    laps: float
    laps_completed: int
    lateral_rms: float
    lateral_max: float
    seconds_off_track: float
    lap_time: float | None
    final_cost: float
    """The best iteration's drive cost."""
    final_gains: list[float]
    seconds: float
    budget_seconds: float | None = None
    """Bayesian optimization: the interaction time it was given (PILCO-PID's)."""


def _config(
    seed: int, controller: str, iterations: int, overrides: dict[str, Any]
) -> TrackingConfig:
    return dataclasses.replace(
        TrackingConfig(seed=seed), max_iterations=iterations,
        scheduled=controller == "scheduled-pid", **overrides,
    )  # fmt: skip


@task(task_run_name="racecar-{method}-{controller}-seed{seed}", cache_policy=NO_CACHE)
def track_job(
    method: str, controller: str, seed: int, iterations: int, overrides: dict[str, Any],
    budget_seconds: float | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One learning run on one torch thread (one job per core keeps runs fair): PILCO-PID
    for ``iterations``, or Bayesian optimization for ``budget_seconds`` on the car."""
    start = time.perf_counter()
    config = _config(seed, controller, iterations, overrides)
    with one_torch_thread():
        if method == "pilco-pid":
            result = run_tracking(RaceCar(seed), config)
            thetas = [it.theta for it in result.iterations]
            costs = [it.experienced_cost for it in result.iterations]
            rollouts, interaction = len(result.rollouts), result.interaction_seconds
            curve = [
                {"iteration": i, "predicted_cost": it.predicted_cost,
                 "experienced_cost": it.experienced_cost, "drive_lateral_rms": it.lateral_rms}
                for i, it in enumerate(result.iterations)
            ]  # fmt: skip
            learned = result.iterations
        elif method == "bayes-opt" and budget_seconds is not None:
            bo = tune_tracking_by_bayesian_optimization(RaceCar(seed), config, budget_seconds)
            thetas = [e.theta for e in bo.evaluations]
            costs = [e.cost for e in bo.evaluations]
            rollouts, interaction = len(bo.evaluations), bo.interaction_seconds
            curve = [{"iteration": i, "experienced_cost": c} for i, c in enumerate(costs)]
            learned = []
        else:
            raise ValueError(f"unknown method '{method}' or no budget (known: {METHODS})")
    k = int(np.argmin(costs))
    # the best controller's lap test, and the driven paths of the first, a middle and the
    # final iteration (Fig. 20): each iteration driven once
    picks = sorted({0, len(thetas) // 2, len(thetas) - 1})
    laps = {p: lap_test(np.array(thetas[p]), config, LAP_TEST_SEED + seed) for p in {*picks, k}}
    test = laps[k][0]
    paths = {str(p): laps[p][1].y[:, :2].tolist() for p in picks}
    with one_torch_thread():  # PILCO-PID's predictions over one batch of targets (Fig. 19)
        bands = {
            str(p): _listed(asdict(predicted_paths(learned[p], RaceCar(seed), config,
                                                   seed=BANDS_SEED)))
            for p in picks if learned
        }  # fmt: skip
    row = TrackingRow(
        method=method, controller=controller, seed=seed, iterations=len(thetas),
        rollouts=rollouts, interaction_seconds=interaction, best_iteration=k,
        success=test.completed == 3 and test.seconds_off_track == 0.0, laps=test.laps,
        laps_completed=test.completed, lateral_rms=test.lateral_rms,
        lateral_max=test.lateral_max, seconds_off_track=test.seconds_off_track,
        lap_time=test.lap_time, final_cost=costs[k], final_gains=thetas[k],
        seconds=time.perf_counter() - start, budget_seconds=budget_seconds,
    )  # fmt: skip
    params = {f.name: str(getattr(config, f.name)) for f in dataclasses.fields(config)}
    return {"row": asdict(row), "curve": curve, "paths": paths, "bands": bands,
            "config": params}  # fmt: skip


def _listed(arrays: dict[str, Any]) -> dict[str, Any]:
    """Arrays as JSON lists, ``inf`` (a lost prediction) as ``None``."""
    return {k: np.where(np.isfinite(v), v, np.nan).tolist() for k, v in arrays.items()}


def band_figure(job: dict[str, Any]) -> go.Figure:
    """Thesis Fig. 19: one run's predicted positions (mean and 2 sd) over a batch of
    targets, each in its own frame, at the first, a middle and the final iteration."""
    from plotly.subplots import make_subplots

    bands = job["bands"]
    figure = make_subplots(rows=1, cols=len(bands), shared_yaxes=True,
                           subplot_titles=[f"iteration {k}" for k in bands])  # fmt: skip
    for col, band in enumerate(bands.values(), start=1):
        for k in range(len(band["target_x"])):
            first = col == 1 and k == 0
            figure.add_trace(go.Scatter(
                x=band["target_x"][k], y=band["target_y"][k], mode="lines",
                line={"color": "grey", "dash": "dot"}, name="target", showlegend=first,
            ), row=1, col=col)  # fmt: skip
            figure.add_trace(go.Scatter(
                x=band["mean_x"][k], y=band["mean_y"][k], mode="lines+markers",
                marker={"size": 3}, name="predicted mean, 2 sd", showlegend=first,
                error_x={"array": [2 * v if v is not None else None for v in band["std_x"][k]],
                         "thickness": 0.5},
                error_y={"array": [2 * v if v is not None else None for v in band["std_y"][k]],
                         "thickness": 0.5},
            ), row=1, col=col)  # fmt: skip
    row = job["row"]
    figure.update_layout(
        title=f"racecar {row['method']} ({row['controller']}), seed {row['seed']}: predicted "
        "positions over a batch of 3 s targets, each in its own frame",
        template="plotly_white",
    )  # fmt: skip
    figure.update_xaxes(title_text="x (m)")
    figure.update_yaxes(title_text="y (m)", row=1, col=1)
    return figure


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per method and controller over its seeds: successes (3 laps on the track), mean and
    std of the interaction seconds, and of the lateral RMS and lap time of the successful
    lap tests."""
    out = []
    for method, controller in dict.fromkeys((r["method"], r["controller"]) for r in rows):
        group = [r for r in rows if (r["method"], r["controller"]) == (method, controller)]
        passed = [r for r in group if r["success"]]
        entry: dict[str, Any] = {
            "method": method, "controller": controller, "seeds": len(group),
            "successes": len(passed),
        }  # fmt: skip
        for key, among in (("interaction_seconds", group), ("lateral_rms", passed),
                           ("lap_time", passed)):  # fmt: skip
            values = np.array([r[key] for r in among], dtype=float)
            entry[f"{key}_mean"] = float(values.mean()) if len(values) else None
            entry[f"{key}_std"] = float(values.std()) if len(values) else None
        out.append(entry)
    return out


def cost_figure(jobs: list[dict[str, Any]]) -> go.Figure:
    """Drive cost per iteration (Bayesian optimization: per evaluation), per method,
    controller and seed; PILCO-PID's predicted cost dashed (thesis Fig. 14)."""
    figure = go.Figure()
    for job in jobs:
        row, curve = job["row"], job["curve"]
        name = f"{row['method']} ({row['controller']}) seed {row['seed']}"
        k = [c["iteration"] for c in curve]
        figure.add_trace(go.Scatter(x=k, y=[c["experienced_cost"] for c in curve],
                                    name=f"{name} driven"))  # fmt: skip
        if row["method"] == "pilco-pid":
            predicted = [c["predicted_cost"] for c in curve]
            figure.add_trace(go.Scatter(x=k, y=predicted, name=f"{name} predicted",
                                        line={"dash": "dash"}))  # fmt: skip
    figure.update_layout(
        title="racecar: cost per step of each iteration's drive, and PILCO-PID's prediction",
        xaxis_title="iteration (Bayesian optimization: evaluation)",
        yaxis_title="cost per step", template="plotly_white",
    )  # fmt: skip
    return figure


def track_figure(track: RaceTrack, job: dict[str, Any] | None) -> go.Figure:
    """The track and its target speed (thesis Fig. 18) with one seed's lap-test paths at
    the first, a middle and the final iteration (Fig. 20)."""
    figure = go.Figure()
    normal = np.stack([-np.sin(track.heading), np.cos(track.heading)], -1)
    for side in (1, -1):
        edge = np.stack([track.x, track.y], -1) + side * track.half_width * normal
        figure.add_trace(go.Scatter(x=edge[:, 0], y=edge[:, 1], mode="lines", showlegend=False,
                                    line={"color": "grey", "width": 1}))  # fmt: skip
    figure.add_trace(go.Scatter(
        x=track.x, y=track.y, mode="markers", name="target speed (m/s)",
        marker={"color": track.speed, "colorscale": "Viridis", "size": 4, "showscale": True,
                "colorbar": {"title": {"text": "m/s"}}},
    ))  # fmt: skip
    label = "" if job is None else f"{job['row']['method']} ({job['row']['controller']}), "
    for iteration, path in (job or {}).get("paths", {}).items():
        xy = np.array(path)
        figure.add_trace(go.Scatter(x=xy[:, 0], y=xy[:, 1], mode="lines",
                                    name=f"{label}iteration {iteration}: 3-lap test"))  # fmt: skip
    figure.update_layout(
        title="racecar: the track, its target speed and the driven laps",
        xaxis_title="x (m)", yaxis_title="y (m)", template="plotly_white",
        yaxis={"scaleanchor": "x"}, legend={"orientation": "h", "y": -0.15},  # clear of the scale
    )  # fmt: skip
    return figure


def _job_line(record: dict[str, Any]) -> str:
    row = record["row"]
    return (
        f"{'3 laps on the track' if row['success'] else 'lap test failed'}: "
        f"{row['laps']:.2f} laps, lateral RMS {row['lateral_rms']:.2f} m, "
        f"{row['seconds_off_track']:.2f} s off; {row['interaction_seconds']:.1f} s on the car"
    )


def _record_job(experiment: str, parent_run_id: str, job: dict[str, Any]) -> str:
    import mlflow

    row = job["row"]
    with tracked_run(
        experiment_id=experiment,
        run_name=f"racecar-{row['method']}-{row['controller']}-seed{row['seed']}", nested=True,
        parent_run_id=parent_run_id,
        tags={"plant": "racecar", "method": row["method"], "controller": row["controller"]},
    ) as child:  # fmt: skip
        mlflow.log_params(job["config"])
        for c in job["curve"]:
            mlflow.log_metrics({k: float(v) for k, v in c.items() if k != "iteration"},
                               step=c["iteration"])  # fmt: skip
        mlflow.log_metrics({
            k: float(row[k]) for k in ("success", "interaction_seconds", "laps", "lateral_rms",
                                       "lateral_max", "seconds_off_track", "final_cost")
        })  # fmt: skip
        return str(child.info.run_id)


@flow(name="bench-racecar", task_runner=ThreadPoolTaskRunner(max_workers=1))
def bench_racecar(
    seeds: list[int], out_json: str, iterations: int = 30,
    overrides: dict[str, Any] | None = None, resume: bool = False,
    methods: tuple[str, ...] = ("pilco-pid",), controllers: tuple[str, ...] = ("pid",),
) -> dict[str, Any]:  # fmt: skip
    """Every method, controller and seed; ``out_json`` and ``<stem>-figures/``, MLflow runs;
    each finished run kept in ``<stem>.partial.jsonl`` for ``resume``. Bayesian
    optimization runs only beside PILCO-PID, with the interaction time of PILCO-PID's run of
    the same seed and controller. ``overrides``: :class:`TrackingConfig` fields (a test's
    small budget)."""
    import mlflow

    if unknown := [m for m in methods if m not in METHODS]:
        raise ValueError(f"unknown methods {unknown} (known: {', '.join(METHODS)})")
    if unknown := [c for c in controllers if c not in CONTROLLERS]:
        raise ValueError(f"unknown controllers {unknown} (known: {', '.join(CONTROLLERS)})")
    if "bayes-opt" in methods and "pilco-pid" not in methods:
        raise ValueError("bayes-opt gets PILCO-PID's interaction time: run it beside pilco-pid")
    out = Path(out_json)
    extra = overrides or {}
    config = {"plant": "racecar", "seeds": seeds, "methods": list(methods),
              "controllers": list(controllers)}  # fmt: skip
    experiment = use_tracking_store()
    mark_stale_runs()
    # every PILCO-PID job first: Bayesian optimization waits for its seed's budget
    keys = [(m, c, seed) for m in methods for c in controllers for seed in seeds]
    with resumable_run(
        out, config | {"max_iterations": iterations, "overrides": extra},
        ("method", "controller", "seed"), resume=resume, experiment_id=experiment,
        run_name=f"bench-racecar-{out.stem}",
    ) as bench:  # fmt: skip
        mlflow.log_params({"plant": "racecar", "seeds": json.dumps(seeds),
                           "git_commit": git_commit()})  # fmt: skip

        def submit(
            key: tuple[str, str, int], done: dict[tuple[str, str, int], dict[str, Any]], _: str
        ) -> PrefectFuture[dict[str, Any]] | None:
            method, controller, seed = key
            if method == "pilco-pid":
                return track_job.submit(method, controller, seed, iterations, extra)
            pilco = done.get(("pilco-pid", controller, seed))
            if pilco is None:
                return None
            budget = float(pilco["row"]["interaction_seconds"])
            return track_job.submit(method, controller, seed, iterations, extra, budget)

        def record(_: tuple[str, str, int], job: dict[str, Any]) -> dict[str, Any]:
            return job | {"run_id": _record_job(experiment, bench.parent.info.run_id, job)}

        records = run_jobs(
            bench, keys, submit, record,
            describe=lambda key: f"racecar / {key[0]} / {key[1]} / seed {key[2]}",
            outcome=_job_line,
        )  # fmt: skip
        rows = [r["row"] | {"run_id": r["run_id"]} for r in records]
        result = {"rows": rows, "summary": summarize(rows),
                  "curves": [r["curve"] for r in records], "config": config}  # fmt: skip
        figures = {
            "cost.html": cost_figure(records),
            "track.html": track_figure(RaceTrack(), records[0] if records else None),
        }
        if banded := [r for r in records if r.get("bands")]:
            figures["prediction.html"] = band_figure(banded[0])
        publish(out, result, figures=figures)
    return result


def run_benchmark(
    seeds: list[int], out_json: str, iterations: int = 30, *, runner: Runner = "sequential",
    workers: int = 2, resume: bool = False, overrides: dict[str, Any] | None = None,
    methods: tuple[str, ...] = ("pilco-pid",), controllers: tuple[str, ...] = ("pid",),
) -> dict[str, Any]:  # fmt: skip
    """:func:`bench_racecar` on the chosen task runner."""
    configured = bench_racecar.with_options(task_runner=task_runner(runner, workers))
    result: dict[str, Any] = configured(
        seeds, out_json, iterations, overrides, resume, methods, controllers
    )
    return result
