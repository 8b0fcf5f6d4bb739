"""The race-car tracking benchmark: PILCO-PID from zero gains per seed on ``racecar``
(thesis Sec. 4.3.2); each seed's best controller (by drive cost) driven in the 3-lap test on
a fresh car, rows, figures (thesis Figs. 14, 18 and 20) and MLflow runs.

Not yet here (issue 23): the Bayesian-optimization baseline and the gain-scheduled PID.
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

from pipelines.flows.bench_pilco_pid import cost_figure, summarize
from pipelines.flows.benchmark import publish, run_jobs
from pipelines.flows.partial import resumable_run
from pipelines.flows.runners import Runner, task_runner
from pipelines.tracking.liveness import mark_stale_runs, tracked_run
from pipelines.tracking.store import git_commit, use_tracking_store
from policies.pilco_pid_tracking import TrackingConfig, lap_test, run_tracking
from policies.plants.race_track import RaceTrack
from policies.plants.racecar import RaceCar
from sysid.reproducible import one_torch_thread

LAP_TEST_SEED = 1000
"""The lap test's car is seeded ``LAP_TEST_SEED + seed``: its start offset and sensor noise
are not those of any training drive."""


@dataclass(frozen=True)
class TrackingRow:
    """One seed: the learning run and the lap test of its best controller."""

    method: str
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


def _config(seed: int, iterations: int, overrides: dict[str, Any]) -> TrackingConfig:
    return dataclasses.replace(TrackingConfig(seed=seed), max_iterations=iterations, **overrides)


@task(task_run_name="pilco-pid-racecar-seed{seed}", cache_policy=NO_CACHE)
def track_job(seed: int, iterations: int, overrides: dict[str, Any]) -> dict[str, Any]:
    """PILCO-PID on one seed, on one torch thread (one job per core keeps runs fair)."""
    start = time.perf_counter()
    config = _config(seed, iterations, overrides)
    with one_torch_thread():
        result = run_tracking(RaceCar(seed), config)
    best = result.best
    k = result.iterations.index(best)
    # the best controller's lap test, and the driven paths of the first, a middle and the
    # final iteration (Fig. 20): each iteration driven once
    picks = sorted({0, len(result.iterations) // 2, len(result.iterations) - 1})
    laps = {
        p: lap_test(np.array(result.iterations[p].theta), config, LAP_TEST_SEED + seed)
        for p in {*picks, k}
    }
    test = laps[k][0]
    paths = {str(p): laps[p][1].y[:, :2].tolist() for p in picks}
    row = TrackingRow(
        method="pilco-pid", seed=seed, iterations=len(result.iterations),
        rollouts=len(result.rollouts), interaction_seconds=result.interaction_seconds,
        best_iteration=k, success=test.completed == 3 and test.seconds_off_track == 0.0,
        laps=test.laps, laps_completed=test.completed, lateral_rms=test.lateral_rms,
        lateral_max=test.lateral_max, seconds_off_track=test.seconds_off_track,
        lap_time=test.lap_time, final_cost=best.experienced_cost, final_gains=best.theta,
        seconds=time.perf_counter() - start,
    )  # fmt: skip
    curve = [
        {"iteration": i, "predicted_cost": it.predicted_cost,
         "experienced_cost": it.experienced_cost, "drive_lateral_rms": it.lateral_rms}
        for i, it in enumerate(result.iterations)
    ]  # fmt: skip
    params = {f.name: str(getattr(config, f.name)) for f in dataclasses.fields(config)}
    return {"row": asdict(row), "curve": curve, "paths": paths, "config": params}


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
        marker={"color": track.speed, "colorscale": "Viridis", "size": 4, "showscale": True},
    ))  # fmt: skip
    for iteration, path in (job or {}).get("paths", {}).items():
        xy = np.array(path)
        figure.add_trace(go.Scatter(x=xy[:, 0], y=xy[:, 1], mode="lines",
                                    name=f"iteration {iteration}: 3-lap test"))  # fmt: skip
    figure.update_layout(
        title="racecar: the track, its target speed and the driven laps",
        xaxis_title="x (m)", yaxis_title="y (m)", template="plotly_white",
        yaxis={"scaleanchor": "x"},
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
        experiment_id=experiment, run_name=f"racecar-pilco-pid-seed{row['seed']}", nested=True,
        parent_run_id=parent_run_id, tags={"plant": "racecar", "method": row["method"]},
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
) -> dict[str, Any]:  # fmt: skip
    """Every seed, ``out_json`` and ``<stem>-figures/``, MLflow runs; each finished seed kept
    in ``<stem>.partial.jsonl`` for ``resume``. ``overrides``: :class:`TrackingConfig`
    fields (a test's small budget)."""
    import mlflow

    out = Path(out_json)
    extra = overrides or {}
    config = {"plant": "racecar", "seeds": seeds, "methods": ["pilco-pid"]}
    experiment = use_tracking_store()
    mark_stale_runs()
    keys = [("pilco-pid", seed) for seed in seeds]
    with resumable_run(
        out, config | {"max_iterations": iterations, "overrides": extra}, ("method", "seed"),
        resume=resume, experiment_id=experiment, run_name=f"bench-racecar-{out.stem}",
    ) as bench:  # fmt: skip
        mlflow.log_params({"plant": "racecar", "seeds": json.dumps(seeds),
                           "git_commit": git_commit()})  # fmt: skip

        def submit(
            key: tuple[str, int], done: dict[tuple[str, int], dict[str, Any]], _: str
        ) -> PrefectFuture[dict[str, Any]]:
            return track_job.submit(key[1], iterations, extra)

        def record(_: tuple[str, int], job: dict[str, Any]) -> dict[str, Any]:
            return job | {"run_id": _record_job(experiment, bench.parent.info.run_id, job)}

        records = run_jobs(
            bench, keys, submit, record,
            describe=lambda key: f"racecar / seed {key[1]}", outcome=_job_line,
        )  # fmt: skip
        rows = [r["row"] | {"run_id": r["run_id"]} for r in records]
        result = {"rows": rows, "summary": summarize(rows),
                  "curves": [r["curve"] for r in records], "config": config}  # fmt: skip
        figures = {
            "cost.html": cost_figure(records),
            "track.html": track_figure(RaceTrack(), records[0] if records else None),
        }
        publish(out, result, figures=figures)
    return result


def run_benchmark(
    seeds: list[int], out_json: str, iterations: int = 30, *, runner: Runner = "sequential",
    workers: int = 2, resume: bool = False, overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """:func:`bench_racecar` on the chosen task runner."""
    configured = bench_racecar.with_options(task_runner=task_runner(runner, workers))
    result: dict[str, Any] = configured(seeds, out_json, iterations, overrides, resume)
    return result
