"""The system-identification benchmark flow: train and free-simulate a grid of (dataset,
model, seed), track every run in MLflow, write JSON, a Table 2 style table and plotly HTML.

The grid runs on a Prefect task runner: one job at a time in the flow's process
(``sequential``) or on Dask (``dask``: a local cluster, or an existing scheduler). Every job
seeds itself and runs on one torch thread, so the runner does not change the numbers. The
flow's process records the results (one parent MLflow run, a nested run per job), so
workers never write to the tracking store.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture
from prefect.task_runners import ThreadPoolTaskRunner

from pipelines.flows.benchmark import LiveStatus, publish, run_jobs
from pipelines.flows.partial import resumable_run
from pipelines.flows.preflight import require_test_data
from pipelines.flows.runners import Runner, task_runner
from pipelines.flows.training import BenchmarkRow, TrainingResult, train_and_evaluate
from pipelines.reports.figures import dataset_units, prediction_figure, write_html
from pipelines.tracking.liveness import mark_stale_runs
from pipelines.tracking.runs import record_training
from pipelines.tracking.store import git_commit, use_tracking_store
from sysid.data import Dataset, read_dataset, stored_sha256


@task(task_run_name="train-{dataset.name}-{model_name}-seed{seed}", cache_policy=NO_CACHE)
def train_job(
    dataset: Dataset,
    model_name: str,
    seed: int,
    options: dict[str, Any] | None,
    live: str | None = None,
) -> TrainingResult:
    """One (dataset, model, seed) job; see :func:`pipelines.flows.training.train_and_evaluate`.
    Its training steps go to the status file ``live`` (:class:`LiveStatus`)."""
    return train_and_evaluate(dataset, model_name, seed, options, on_step=LiveStatus(live))


def summarize(rows: list[BenchmarkRow]) -> list[dict[str, Any]]:
    """Mean and std (numpy, ddof=0) of each metric per (dataset, model)."""
    groups: dict[tuple[str, str], list[BenchmarkRow]] = {}
    for row in rows:
        groups.setdefault((row.dataset, row.model), []).append(row)
    summary = []
    for (dataset, model), group in groups.items():
        entry: dict[str, Any] = {
            "dataset": dataset,
            "model": model,
            "seeds": [r.seed for r in group],
        }
        entry["diverged"] = sum(r.failure is not None for r in group)
        for key in ("rmse", "nll", "coverage95", "train_seconds", "predict_seconds"):
            raw = [getattr(r, key) for r in group]
            if None in raw:  # a mean over the seeds that did not diverge would flatter
                entry[f"{key}_mean"] = entry[f"{key}_std"] = None
                continue
            values = np.array(raw)
            entry[f"{key}_mean"], entry[f"{key}_std"] = float(values.mean()), float(values.std())
        entry["per_output"] = _per_output_summary(group)
        entry["scored_from"] = next((r.scored_from for r in group if r.scored_from), None)
        summary.append(entry)
    return summary


def mean_std(scores: dict[str, Any], metric: str) -> str:
    """``mean (std)`` of ``metric`` from a summary's ``<metric>_mean`` and ``<metric>_std``."""
    return f"{scores[f'{metric}_mean']:.3f} ({scores[f'{metric}_std']:.3f})"


OUTPUT_METRICS = ("rmse", "nrmse", "nll", "coverage95")
"""Per-output scores of a row (:class:`sysid.evaluate.OutputMetrics`)."""


def _per_output_summary(group: list[BenchmarkRow]) -> dict[str, dict[str, float]] | None:
    """Output -> ``<metric>_mean``, ``<metric>_std`` over the seeds (``None`` when a seed
    diverged or the rows predate per-output scores)."""
    if any(r.per_output is None for r in group):
        return None
    outputs = list(group[0].per_output or {})
    return {
        o: {
            f"{k}_{stat}": float(getattr(np, stat)([(r.per_output or {})[o][k] for r in group]))
            for k in OUTPUT_METRICS
            for stat in ("mean", "std")
        }
        for o in outputs
    }


def per_output_markdown(summary: list[dict[str, Any]]) -> str:
    """For datasets with several outputs: one row per (dataset, output, model) with RMSE
    (original units), NRMSE (by the output's training std), NLL and coverage, ``mean
    (std)``; the lowest NRMSE per output in bold. Empty when every dataset has one output."""
    multi = [s for s in summary if s.get("per_output") and len(s["per_output"]) > 1]
    if not multi:
        return ""
    lines = [
        "| dataset | output | model | RMSE | NRMSE | NLL | coverage95 |",
        "|---|---|---|---|---|---|---|",
    ]
    for dataset in dict.fromkeys(s["dataset"] for s in multi):
        entries = [s for s in multi if s["dataset"] == dataset]
        for output in entries[0]["per_output"]:
            best = min(entries, key=lambda s: s["per_output"][output]["nrmse_mean"])
            for s in entries:
                scores = s["per_output"][output]
                cells = [mean_std(scores, k) for k in OUTPUT_METRICS]
                if s is best:
                    cells[1] = f"**{cells[1]}**"
                lines.append(f"| {dataset} | {output} | {s['model']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def markdown_table(summary: list[dict[str, Any]], metric: str = "rmse") -> str:
    """Datasets as rows, models as columns, ``mean (std)``; the best (lowest) per row in bold."""
    datasets = list(dict.fromkeys(s["dataset"] for s in summary))
    models = list(dict.fromkeys(s["model"] for s in summary))
    cell = {(s["dataset"], s["model"]): s for s in summary}
    lines = ["| dataset | " + " | ".join(models) + " |", "|---" * (len(models) + 1) + "|"]
    for d in datasets:
        scored = [m for m in models if (d, m) in cell and cell[d, m][f"{metric}_mean"] is not None]
        best = min(scored, key=lambda m: cell[d, m][f"{metric}_mean"], default=None)
        cells = []
        for m in models:
            if (d, m) not in cell:
                cells.append("n.a.")
                continue
            if cell[d, m][f"{metric}_mean"] is None:
                cells.append(
                    f"diverged ({cell[d, m]['diverged']}/{len(cell[d, m]['seeds'])} seeds)"
                )
                continue
            text = mean_std(cell[d, m], metric)
            cells.append(f"**{text}**" if m == best else text)
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def benchmark_markdown(summary: list[dict[str, Any]]) -> str:
    """:func:`markdown_table` of the pooled RMSE, then :func:`per_output_markdown` where a
    dataset has several outputs."""
    per_output = per_output_markdown(summary)
    return (
        markdown_table(summary)
        + scored_from_line(summary)
        + (f"\nPer output:\n\n{per_output}" if per_output else "")
    )


def scored_from_line(summary: list[dict[str, Any]]) -> str:
    """Which predictive distribution each model's NLL and coverage come from."""
    kinds: dict[str, list[str]] = {}
    for s in summary:
        if s.get("scored_from") and s["model"] not in kinds.get(s["scored_from"], []):
            kinds.setdefault(s["scored_from"], []).append(s["model"])
    if not kinds:
        return ""
    parts = "; ".join(f"{kind} ({', '.join(models)})" for kind, models in kinds.items())
    return f"\nNLL and coverage95 come from each model's predictive distribution: {parts}.\n"


def comparison_html(summary: list[dict[str, Any]], metric: str = "rmse") -> str:
    """The Table 2 layout as an HTML page: ``mean (std)`` per dataset and model."""
    cells: dict[str, dict[str, str]] = {}
    for s in summary:
        diverged = s[f"{metric}_mean"] is None
        text = f"diverged ({s['diverged']})" if diverged else mean_std(s, metric)
        cells.setdefault(s["dataset"], {})[s["model"]] = text
    table = pd.DataFrame(cells).T.fillna("n.a.").to_html(border=0)
    rows = [
        {"dataset": s["dataset"], "output": o, "model": s["model"]}
        | {k: mean_std(v, k) for k in OUTPUT_METRICS}
        for s in summary
        if s.get("per_output") and len(s["per_output"]) > 1
        for o, v in s["per_output"].items()
    ]
    per_output = (
        "<h2>Per output (datasets with several), mean (std) over seeds; NRMSE: RMSE over the "
        f"output's training std</h2>{pd.DataFrame(rows).to_html(border=0, index=False)}"
        if rows else ""
    )  # fmt: skip
    return (
        f"<html><body><h2>Free-simulation {metric}, mean (std) over seeds</h2>{table}"
        f"{per_output}</body></html>"
    )


def _job_line(row: BenchmarkRow) -> str:
    """What a finished job printed: its scores and its training time."""
    scores = (
        f"RMSE {row.rmse:.4g}, NLL {row.nll:.3g}, coverage {row.coverage95:.2f}"
        if row.rmse is not None and row.nll is not None and row.coverage95 is not None
        else f"diverged ({row.failure})"
    )
    return f"{scores}; trained in {row.train_seconds:.1f} s ({row.iterations} iterations)"


# one job at a time unless a caller picks another runner: torch's thread count is global
@flow(name="bench-sysid", task_runner=ThreadPoolTaskRunner(max_workers=1))
def bench_sysid(
    datasets: list[str],
    models: list[str],
    seeds: list[int],
    out_json: str,
    store: str,
    options: dict[str, dict[str, Any]] | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Run the grid, record it in MLflow, write ``out_json``, ``<stem>.md``/``.html`` and
    ``<stem>-figures/*.html`` (the first seed of each pair) beside it.

    Each finished row goes to ``<stem>.partial.jsonl`` (:mod:`pipelines.flows.partial`) with its
    MLflow run and registered version, so an interrupted run keeps it.

    Args:
        datasets: names in the Parquet ``store``.
        models: names of :data:`sysid.models.MODEL_NAMES`.
        seeds: one job per seed.
        out_json: benchmark JSON path.
        store: Parquet store folder.
        options: per model name, constructor arguments that replace the benchmark's.
        resume: skip the jobs a previous, interrupted run of the same configuration (and
            the same dataset contents) finished; their rows come from its partial file.
            The new parent run is tagged ``resumed_from`` with the previous one.

    Raises:
        DataError: for a dataset without test data, or a partial file of another
            configuration to resume.
    """
    import mlflow

    out = Path(out_json)
    require_test_data(store, datasets)
    loaded = [read_dataset(store, name) for name in datasets]
    digests = {d.name: stored_sha256(store, d.name) for d in loaded}
    config = {"datasets": datasets, "models": models, "seeds": seeds, "options": options or {}}
    identity = config | {"dataset_sha256": digests}  # what a resumed run must share
    experiment_id = use_tracking_store()
    mark_stale_runs()
    commit = git_commit()
    figure_dir = out.parent / f"{out.stem}-figures"
    by_name = {d.name: d for d in loaded}
    grid = [(d.name, m, s) for d in loaded for m in models for s in seeds]
    with resumable_run(
        out, identity, ("dataset", "model", "seed"), resume=resume,
        experiment_id=experiment_id, run_name=f"bench-{out.stem}",
    ) as bench:  # fmt: skip
        mlflow.log_params({k: json.dumps(v) for k, v in config.items()} | {"git_commit": commit})

        def submit(
            key: tuple[str, str, int], _: object, live: str
        ) -> PrefectFuture[TrainingResult]:
            dataset, model, seed = by_name[key[0]], key[1], key[2]
            return train_job.submit(dataset, model, seed, (options or {}).get(model), live)

        def record(key: tuple[str, str, int], result: TrainingResult) -> dict[str, Any]:
            dataset, model, seed = by_name[key[0]], key[1], key[2]
            units = dataset_units(dataset)
            recorded = record_training(
                result, digests[dataset.name], commit, experiment_id,
                parent_run_id=bench.parent.info.run_id, store=Path(store), figure_units=units,
            )  # fmt: skip
            if seed == seeds[0] and result.predictions is not None:
                title = (
                    f"{dataset.name}: {model} free simulation (seed {seed}), "
                    f"RMSE {result.row.rmse:.4g}"
                )
                outputs = [c.column for c in dataset.outputs]
                figure = prediction_figure(title, result.predictions, outputs, **units)
                write_html(figure, figure_dir / f"{dataset.name}-{model}.html")
            return {
                "row": asdict(result.row), "run_id": recorded.run_id,
                "registered_model": recorded.registered_model,
                "registered_version": recorded.version,
            }  # fmt: skip

        records = run_jobs(
            bench, grid, submit, record,
            describe=lambda key: f"{key[0]} / {key[1]} / seed {key[2]}",
            outcome=lambda r: _job_line(BenchmarkRow(**r["row"])),
        )  # fmt: skip
        summary = summarize([BenchmarkRow(**r["row"]) for r in records])
        rows = [r["row"] | {k: v for k, v in r.items() if k != "row"} for r in records]
        result_json = {"rows": rows, "summary": summary, "config": config}
        pages = {".md": benchmark_markdown(summary), ".html": comparison_html(summary)}
        publish(out, result_json, pages)
        mean_rmse = [s["rmse_mean"] for s in summary if s["rmse_mean"] is not None]
        if mean_rmse:
            mlflow.log_metric("mean_rmse", float(np.mean(mean_rmse)))
    return result_json


def run_benchmark(
    datasets: list[str],
    models: list[str],
    seeds: list[int],
    out_json: Path,
    store: Path,
    *,
    runner: Runner = "sequential",
    workers: int = 2,
    dask_address: str | None = None,
    options: dict[str, dict[str, Any]] | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """:func:`bench_sysid` on the chosen task runner."""
    configured = bench_sysid.with_options(task_runner=task_runner(runner, workers, dask_address))
    result: dict[str, Any] = configured(
        datasets, models, seeds, str(out_json), str(store), options, resume
    )
    return result
