"""The plant-model benchmark: PILCO-PID's GP-NARX one-step error against its free-simulation
error per plant and seed (:func:`policies.model_check.prediction_errors`) and, on the
cart-poles, the share of random PIDs that balance (:func:`policies.model_check.pid_reach`),
as JSON, an HTML figure and one MLflow run. Plants may be variants
(``cartpole-latent[delay_seconds=0.06]``, :func:`policies.plants.plant_variant`).
"""

from __future__ import annotations

import dataclasses
import re
import statistics
from pathlib import Path
from typing import Any

import plotly.graph_objects as go
from plotly.subplots import make_subplots
from rich.console import Group
from rich.markup import escape
from rich.progress import Progress
from rich.table import Table

from pipelines.flows.bench_speed import machine_facts
from pipelines.flows.benchmark import publish
from pipelines.reports.figures import figure_html
from pipelines.tracking.liveness import mark_stale_runs, tracked_run
from pipelines.tracking.store import use_tracking_store
from policies.model_check import (
    CARTPOLES,
    REACH_BOX,
    TEST_SEED_OFFSET,
    pid_reach,
    prediction_errors,
)
from policies.plants import PLANTS, plant_variant

EXPERIMENT = "deft-plant-model"


def _outputs(plant: str) -> tuple[Any, ...]:
    return PLANTS[plant_variant(plant)[0]].outputs


def _summary(plant: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and std over the seeds per output, the free-simulation to one-step ratio, and the
    share of random PIDs that balanced."""
    outputs = [s.name for s in _outputs(plant)]
    out: dict[str, Any] = {"plant": plant, "seeds": len(rows)}
    for k, name in enumerate(outputs):
        for key in ("one_step_rmse", "free_simulation_rmse"):
            values = [r[key][k] for r in rows]
            spread = statistics.stdev(values) if len(values) > 1 else 0.0
            out[f"{key}/{name}"] = {"mean": statistics.fmean(values), "std": spread}
        ratios = [r["free_simulation_rmse"][k] / r["one_step_rmse"][k] for r in rows]
        out[f"ratio/{name}"] = {"mean": statistics.fmean(ratios), "min": min(ratios),
                                "max": max(ratios)}  # fmt: skip
    if all(r["pid_reach"] for r in rows):
        shares = [r["pid_reach"]["balanced"] / r["pid_reach"]["samples"] for r in rows]
        out["pid_balanced_share"] = {"mean": statistics.fmean(shares), "min": min(shares),
                                     "max": max(shares)}  # fmt: skip
    return out


def measure(plants: list[str], seeds: list[int], pid_samples: int = 400) -> dict[str, Any]:
    """:func:`prediction_errors` for every plant and seed, :func:`pid_reach` with
    ``pid_samples`` (0: none) on the cart-poles, and a summary per plant."""
    rows = []
    with Progress(transient=True) as progress:
        bar = progress.add_task("fitting", total=len(plants) * len(seeds))
        for plant in plants:
            for seed in seeds:
                progress.update(bar, description=f"{plant}, seed {seed}")
                errors = prediction_errors(plant, seed)
                reach = None
                if pid_samples and plant_variant(plant)[0] in CARTPOLES:
                    reach = dataclasses.asdict(pid_reach(plant, seed, pid_samples))
                row = {"plant": plant, "seed": seed} | dataclasses.asdict(errors)
                rows.append(row | {"pid_reach": reach})
                progress.update(bar, advance=1)
    summary = [_summary(p, [r for r in rows if r["plant"] == p]) for p in plants]
    config = {"test_seed_offset": TEST_SEED_OFFSET, "plants": plants, "seeds": seeds,
              "pid_samples": pid_samples, "pid_box": REACH_BOX}  # fmt: skip
    return {"machine": machine_facts(), "config": config, "rows": rows, "summary": summary}


def errors_figure(summary: list[dict[str, Any]]) -> go.Figure:
    """Above: one-step and free-simulation RMSE per plant and output (mean over seeds, bars:
    std); below, where measured: the share of random PIDs that balanced (bars: min-max)."""
    reach = [e for e in summary if "pid_balanced_share" in e]
    rows = 2 if reach else 1
    figure = make_subplots(rows=rows, cols=1, vertical_spacing=0.2, subplot_titles=(
        "RMSE on held-out white-noise rollouts, mean (std) over seeds",
        "random PIDs that balance the episode, mean (min-max) over seeds",
    )[:rows])  # fmt: skip
    for key, label in (("one_step_rmse", "one step"), ("free_simulation_rmse", "free simulation")):
        x, y, spread = [], [], []
        for entry in summary:
            for signal in _outputs(entry["plant"]):
                x.append(f"{entry['plant']}<br>{signal.name} ({signal.unit})")
                y.append(entry[f"{key}/{signal.name}"]["mean"])
                spread.append(entry[f"{key}/{signal.name}"]["std"])
        bar = go.Bar(x=x, y=y, name=label, error_y={"type": "data", "array": spread})
        figure.add_trace(bar, row=1, col=1)
    figure.update_yaxes(type="log", title_text="RMSE", row=1, col=1)
    if reach:
        share = [e["pid_balanced_share"] for e in reach]
        figure.add_trace(go.Bar(
            x=[e["plant"] for e in reach], y=[s["mean"] for s in share], name="balancing PIDs",
            error_y={"type": "data", "symmetric": False,
                     "array": [s["max"] - s["mean"] for s in share],
                     "arrayminus": [s["mean"] - s["min"] for s in share]},
        ), row=2, col=1)  # fmt: skip
        figure.update_yaxes(tickformat=".0%", title_text="share", row=2, col=1)
    figure.update_layout(
        title="PILCO-PID's GP-NARX and the PID structure on each plant",
        barmode="group", template="plotly_white", height=450 * rows,
    )  # fmt: skip
    return figure


def errors_table(summary: list[dict[str, Any]]) -> Group:
    """Per plant a table, one row per output: mean (std) RMSEs and the ratio; its caption
    the share of random PIDs that balanced (mean (min-max) over seeds)."""
    tables = []
    for entry in summary:
        share = entry.get("pid_balanced_share")
        caption = (
            f"random PIDs that balance: {share['mean']:.1%} ({share['min']:.1%}-{share['max']:.1%})"
            if share else None
        )  # fmt: skip
        table = Table(title=f"{escape(entry['plant'])}: one-step against free-simulation RMSE "
                      "(mean (std) over seeds)", caption=caption)  # fmt: skip
        for header in ("output", "one step", "free simulation", "ratio (min-max)"):
            table.add_column(header, no_wrap=True)
        for signal in _outputs(entry["plant"]):
            one, free = (
                entry[f"one_step_rmse/{signal.name}"],
                entry[f"free_simulation_rmse/{signal.name}"],
            )
            ratio = entry[f"ratio/{signal.name}"]
            table.add_row(
                f"{signal.name} ({signal.unit})",
                f"{one['mean']:.4g} ({one['std']:.2g})", f"{free['mean']:.4g} ({free['std']:.2g})",
                f"{ratio['mean']:.1f} ({ratio['min']:.1f}-{ratio['max']:.1f})",
            )  # fmt: skip
        tables.append(table)
    return Group(*tables)


def bench_plant_model(
    plants: list[str], seeds: list[int], out_json: Path, pid_samples: int = 400
) -> dict[str, Any]:
    """:func:`measure`, then one MLflow run (experiment :data:`EXPERIMENT`) with the JSON and
    its HTML figure as artifacts.

    Returns:
        The JSON's content (with the run id).
    """
    import mlflow

    result = measure(plants, seeds, pid_samples)
    experiment = use_tracking_store(EXPERIMENT)
    mark_stale_runs()
    with tracked_run(experiment_id=experiment, run_name=f"bench-{out_json.stem}") as run:
        result["run_id"] = run.info.run_id
        mlflow.log_params({"plants": ",".join(plants), "seeds": ",".join(map(str, seeds)),
                           "pid_samples": pid_samples,
                           "git_commit": result["machine"]["git_commit"]})  # fmt: skip
        for entry in result["summary"]:
            plant = re.sub(r"[^\w\-./ ]", "_", entry["plant"])  # MLflow's key characters
            mlflow.log_metrics({
                f"{plant}/{key}": value["mean"]
                for key, value in entry.items() if isinstance(value, dict)
            })  # fmt: skip
        publish(out_json, result, {".html": figure_html(errors_figure(result["summary"]))})
    return result
