"""The system-identification benchmark: free simulation on test data over a grid of
(dataset, model, seed), written as JSON, a Table 2 style markdown table and plotly HTML."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyro
import torch

from pipelines.figures import prediction_figure, write_html
from sysid.data import Dataset
from sysid.evaluate import check_test_history, metrics, predict_test, training_recordings
from sysid.models import make_model


@dataclass(frozen=True)
class BenchmarkRow:
    """One trained and evaluated model."""

    dataset: str
    model: str
    seed: int
    rmse: float | None
    """Free-simulation RMSE on the test data, original units (``None``: diverged)."""
    nll: float | None
    """Gaussian negative log predictive density per sample, original units."""
    coverage95: float | None
    """Share of test samples inside the 95 % predictive interval."""
    train_seconds: float
    predict_seconds: float
    iterations: int
    """Optimizer iterations of the training (0 for closed-form fits)."""
    seconds_per_1000_iterations: float | None
    failure: str | None = None
    """Why the free simulation has no metrics (it left the floating-point range)."""


def run_one(dataset: Dataset, model_name: str, seed: int, figure_dir: Path | None) -> BenchmarkRow:
    """Train one model on the training split and evaluate it on the test split.

    Runs on one torch thread: the sums of a multi-threaded kernel change with the thread
    count, and L-BFGS amplifies the last bits, so one thread keeps results identical
    whether the grid runs sequentially or in parallel.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run_one(dataset, model_name, seed, figure_dir)
    finally:
        torch.set_num_threads(threads)


def _run_one(dataset: Dataset, model_name: str, seed: int, figure_dir: Path | None) -> BenchmarkRow:
    pyro.set_rng_seed(seed)  # seeds torch, numpy and random
    model = make_model(
        model_name, dataset.protocol.history_u, dataset.protocol.history_y, seed=seed
    )
    recordings = training_recordings(dataset)
    check_test_history(dataset, model.lag)
    start = time.perf_counter()
    iterations = len(model.fit(recordings))
    train_seconds = time.perf_counter() - start
    start = time.perf_counter()
    speed = 1000 * train_seconds / iterations if iterations else None
    try:
        predictions = predict_test(model, dataset)
    except FloatingPointError as error:  # an unstable model's free simulation diverged
        seconds = time.perf_counter() - start
        return BenchmarkRow(
            dataset.name, model_name, seed, None, None, None, train_seconds, seconds,
            iterations, speed, str(error),
        )  # fmt: skip
    predict_seconds = time.perf_counter() - start
    score = metrics(predictions)
    if figure_dir is not None:
        outputs = [c.column for c in dataset.outputs]
        title = f"{dataset.name}: {model_name} free simulation (seed {seed}), RMSE {score.rmse:.4g}"
        write_html(
            prediction_figure(title, predictions, outputs),
            figure_dir / f"{dataset.name}-{model_name}.html",
        )
    return BenchmarkRow(
        dataset.name, model_name, seed, score.rmse, score.nll, score.coverage95,
        train_seconds, predict_seconds, iterations, speed,
    )  # fmt: skip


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
        summary.append(entry)
    return summary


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
            text = f"{cell[d, m][f'{metric}_mean']:.3f} ({cell[d, m][f'{metric}_std']:.3f})"
            cells.append(f"**{text}**" if m == best else text)
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_benchmark(
    datasets: list[Dataset],
    models: list[str],
    seeds: list[int],
    out_json: Path,
    *,
    workers: int = 1,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the grid and write ``out_json``, ``<stem>.md`` and ``<stem>-figures/*.html`` beside it.

    Figures show the first seed of each (dataset, model). With ``workers > 1`` the runs go to
    a process pool, one torch thread each; every run seeds itself, so results do not depend
    on the number of workers.
    """
    figure_dir = out_json.parent / f"{out_json.stem}-figures"
    jobs = [
        (dataset, model, seed, figure_dir if seed == seeds[0] else None)
        for dataset in datasets
        for model in models
        for seed in seeds
    ]
    rows: list[BenchmarkRow] = []
    if workers <= 1:
        for job in jobs:
            if progress is not None:
                progress(f"{job[0].name} / {job[1]} / seed {job[2]} ({len(rows) + 1}/{len(jobs)})")
            rows.append(run_one(*job))
    else:
        with ProcessPoolExecutor(workers) as pool:
            futures = [pool.submit(run_one, *job) for job in jobs]
            for done, future in enumerate(as_completed(futures), start=1):
                if progress is not None:
                    progress(f"{done}/{len(jobs)} runs done")
                future.result()
            rows = [f.result() for f in futures]
    summary = summarize(rows)
    result = {
        "rows": [asdict(r) for r in rows],
        "summary": summary,
        "config": {"datasets": [d.name for d in datasets], "models": models, "seeds": seeds},
    }
    out_json.parent.mkdir(parents=True, exist_ok=True)
    for path, text in (
        (out_json, json.dumps(result, indent=2)),
        (out_json.with_suffix(".md"), markdown_table(summary)),
    ):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return result
