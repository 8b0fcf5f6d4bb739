"""The plant-model benchmark: PILCO-PID's GP-NARX one-step error against its free-simulation
error per plant and seed (:func:`policies.model_check.prediction_errors`), as JSON, an HTML
figure and one MLflow run.
"""

from __future__ import annotations

import dataclasses
import statistics
from pathlib import Path
from typing import Any

import plotly.graph_objects as go
from rich.progress import Progress
from rich.table import Table

from pipelines.flows.bench_speed import machine_facts
from pipelines.flows.benchmark import publish
from pipelines.reports.figures import figure_html
from pipelines.tracking.liveness import mark_stale_runs, tracked_run
from pipelines.tracking.store import use_tracking_store
from policies.model_check import TEST_SEED_OFFSET, prediction_errors
from policies.plants import PLANTS

EXPERIMENT = "deft-plant-model"


def _summary(plant: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and std over the seeds per output, and the free-simulation to one-step ratio."""
    outputs = [s.name for s in PLANTS[plant].outputs]
    out: dict[str, Any] = {"plant": plant, "seeds": len(rows)}
    for k, name in enumerate(outputs):
        for key in ("one_step_rmse", "free_simulation_rmse"):
            values = [r[key][k] for r in rows]
            spread = statistics.stdev(values) if len(values) > 1 else 0.0
            out[f"{key}/{name}"] = {"mean": statistics.fmean(values), "std": spread}
        ratios = [r["free_simulation_rmse"][k] / r["one_step_rmse"][k] for r in rows]
        out[f"ratio/{name}"] = {"mean": statistics.fmean(ratios), "min": min(ratios),
                                "max": max(ratios)}  # fmt: skip
    return out


def measure(plants: list[str], seeds: list[int]) -> dict[str, Any]:
    """:func:`prediction_errors` for every plant and seed, with a summary per plant."""
    rows = []
    with Progress(transient=True) as progress:
        bar = progress.add_task("fitting", total=len(plants) * len(seeds))
        for plant in plants:
            for seed in seeds:
                progress.update(bar, description=f"{plant}, seed {seed}")
                errors = prediction_errors(plant, seed)
                rows.append({"plant": plant, "seed": seed} | dataclasses.asdict(errors))
                progress.update(bar, advance=1)
    summary = [_summary(p, [r for r in rows if r["plant"] == p]) for p in plants]
    config = {"test_seed_offset": TEST_SEED_OFFSET, "plants": plants, "seeds": seeds}
    return {"machine": machine_facts(), "config": config, "rows": rows, "summary": summary}


def errors_figure(summary: list[dict[str, Any]]) -> go.Figure:
    """One-step and free-simulation RMSE per plant and output (mean over seeds, bars: std)."""
    figure = go.Figure()
    for key, label in (("one_step_rmse", "one step"), ("free_simulation_rmse", "free simulation")):
        x, y, spread = [], [], []
        for entry in summary:
            for signal in PLANTS[entry["plant"]].outputs:
                x.append(f"{entry['plant']}<br>{signal.name} ({signal.unit})")
                y.append(entry[f"{key}/{signal.name}"]["mean"])
                spread.append(entry[f"{key}/{signal.name}"]["std"])
        figure.add_trace(go.Bar(x=x, y=y, name=label, error_y={"type": "data", "array": spread}))
    figure.update_layout(
        title="PILCO-PID's GP-NARX on held-out white-noise rollouts: RMSE, mean (std) over seeds",
        barmode="group", template="plotly_white", yaxis={"type": "log", "title": "RMSE"},
    )  # fmt: skip
    return figure


def errors_table(summary: list[dict[str, Any]]) -> Table:
    """One row per plant and output: mean (std) RMSEs and the ratio."""
    table = Table(title="One-step against free-simulation RMSE (mean (std) over seeds)")
    for header in ("plant", "output", "one step", "free simulation", "ratio (min-max)"):
        table.add_column(header, no_wrap=header in ("plant", "output"))
    for entry in summary:
        for signal in PLANTS[entry["plant"]].outputs:
            one, free = (
                entry[f"one_step_rmse/{signal.name}"],
                entry[f"free_simulation_rmse/{signal.name}"],
            )
            ratio = entry[f"ratio/{signal.name}"]
            table.add_row(
                entry["plant"], f"{signal.name} ({signal.unit})",
                f"{one['mean']:.4g} ({one['std']:.2g})", f"{free['mean']:.4g} ({free['std']:.2g})",
                f"{ratio['mean']:.1f} ({ratio['min']:.1f}-{ratio['max']:.1f})",
            )  # fmt: skip
    return table


def bench_plant_model(plants: list[str], seeds: list[int], out_json: Path) -> dict[str, Any]:
    """:func:`measure`, then one MLflow run (experiment :data:`EXPERIMENT`) with the JSON and
    its HTML figure as artifacts.

    Returns:
        The JSON's content (with the run id).
    """
    import mlflow

    result = measure(plants, seeds)
    experiment = use_tracking_store(EXPERIMENT)
    mark_stale_runs()
    with tracked_run(experiment_id=experiment, run_name=f"bench-{out_json.stem}") as run:
        result["run_id"] = run.info.run_id
        mlflow.log_params({"plants": ",".join(plants), "seeds": ",".join(map(str, seeds)),
                           "git_commit": result["machine"]["git_commit"]})  # fmt: skip
        for entry in result["summary"]:
            mlflow.log_metrics({
                f"{entry['plant']}/{key}": value["mean"]
                for key, value in entry.items() if isinstance(value, dict)
            })  # fmt: skip
        publish(out_json, result, {".html": figure_html(errors_figure(result["summary"]))})
    return result
