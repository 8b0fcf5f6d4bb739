"""What every training run records in MLflow, with the same names for every model family.

- params: ``model``, every constructor argument, ``dataset``, ``dataset_sha256``, ``seed``,
  ``git_commit`` (also as tags, with ``model``), ``options`` (JSON: the arguments that
  replaced the benchmark configuration); the stored dataset as the run's input; the run
  dated from the training's start;
- step metrics: the model's callback metrics as ``curve/<name>`` (``curve/loss`` for all);
- metrics: ``rmse``, ``nll``, ``coverage95`` (test data, original units; per output
  ``rmse/<output>``, ``nrmse/<output>``, ...),
  ``train_seconds``, ``predict_seconds``, ``iterations``; a diverged free simulation has
  none and a ``failure`` tag instead;
- artifacts: ``prediction.html`` (plotly), ``predictions.parquet``,
  ``learning_curve.parquet`` and ``learning_curve.html`` (self-contained), the pyfunc
  model named ``<dataset>-<model>``.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from pipelines.flows.training import TrainingResult
from pipelines.reports.figures import learning_curve_figure, prediction_figure, write_html
from pipelines.tracking.liveness import tracked_run
from pipelines.tracking.registry import log_pyfunc, register, registered_name
from pipelines.tracking.store import log_dataset_input
from sysid.evaluate import ExperimentPrediction
from sysid.persistence import save_model

METRIC_BATCH = 1000  # MLflow's log_batch limit


@dataclass(frozen=True)
class RecordedRun:
    run_id: str
    registered_model: str
    version: str
    champion: bool


def predictions_frame(predictions: list[ExperimentPrediction], outputs: list[str]) -> pd.DataFrame:
    """One row per test sample: experiment, t, measured ``y.*``, ``mean.y.*``, ``std.y.*``
    and the central 95 % interval ``lower95.y.*``, ``upper95.y.*``."""
    parts = []
    for p in predictions:
        columns = {"experiment": p.experiment, "t": p.t}
        lower, upper = p.marginals().interval()
        for k, c in enumerate(outputs):
            columns |= {c: p.y[:, k], f"mean.{c}": p.mean[:, k], f"std.{c}": p.std[:, k]}
            columns |= {f"lower95.{c}": lower[:, k], f"upper95.{c}": upper[:, k]}
        parts.append(pd.DataFrame(columns).assign(predicted=lambda f, lag=p.lag: f.index >= lag))
    return pd.concat(parts, ignore_index=True)


def curve_frame(curve: list[tuple[int, dict[str, float]]]) -> pd.DataFrame:
    """One row per step, one column per reported metric (NaN where a step did not report)."""
    return pd.DataFrame([{"step": step, **values} for step, values in curve])


def record_training(
    result: TrainingResult,
    dataset_sha256: str,
    git_commit: str,
    experiment_id: str,
    *,
    parent_run_id: str | None = None,
    store: Path | None = None,
    figure_units: dict[str, Any] | None = None,
) -> RecordedRun:
    """Log one training result as a (nested) run, dated from when the training began, and
    register its model (the dataset in ``store`` logged as the run's input)."""
    import mlflow
    from mlflow.entities import Metric

    row, spec = result.row, result.spec
    identity = {
        "dataset": row.dataset,
        "dataset_sha256": dataset_sha256,
        "seed": str(row.seed),
        "git_commit": git_commit,
    }
    with tracked_run(
        experiment_id=experiment_id,
        run_name=f"{row.dataset}-{row.model}-seed{row.seed}",
        parent_run_id=parent_run_id,
        nested=parent_run_id is not None,
        tags=identity | {"model": row.model},
        started=result.started,
    ) as run:
        run_id = run.info.run_id
        options = {"options": json.dumps(spec.options, sort_keys=True)}  # what retraining reuses
        params = {k: str(v) for k, v in result.configuration.items()} | identity | options
        mlflow.log_params(params | {"model": row.model})
        if store is not None:
            log_dataset_input(store, row.dataset, dataset_sha256, "training")
        now = int(time.time() * 1000)
        steps = [
            Metric(f"curve/{key}", float(value), now, step)
            for step, values in result.curve
            for key, value in values.items()
        ]
        client = mlflow.MlflowClient()
        for start in range(0, len(steps), METRIC_BATCH):
            client.log_batch(run_id, metrics=steps[start : start + METRIC_BATCH])
        scores = {
            "rmse": row.rmse, "nll": row.nll, "coverage95": row.coverage95,
            "train_seconds": row.train_seconds, "predict_seconds": row.predict_seconds,
            "iterations": float(row.iterations),
        }  # fmt: skip
        for output, values in (row.per_output or {}).items():  # rmse/y.yaw_rate, ...
            scores |= {f"{metric}/{output}": value for metric, value in values.items()}
        mlflow.log_metrics({k: v for k, v in scores.items() if v is not None})
        if row.failure is not None:
            mlflow.set_tag("failure", row.failure)
        if row.note is not None:
            mlflow.set_tag("note", row.note)
        if row.scored_from is not None:  # what nll and coverage95 were computed from
            mlflow.set_tag("scored_from", row.scored_from)
        with tempfile.TemporaryDirectory(prefix="deft-run-") as folder:
            tmp = Path(folder)
            title = f"{row.dataset}: {row.model} (seed {row.seed})"
            if result.predictions is not None:
                figure = prediction_figure(
                    f"{title} free simulation, RMSE {row.rmse:.4g}",
                    result.predictions,
                    spec.outputs,
                    **(figure_units or {}),
                )
                write_html(figure, tmp / "prediction.html")
                frame = predictions_frame(result.predictions, spec.outputs)
                frame.to_parquet(tmp / "predictions.parquet", index=False)
            curve = curve_frame(result.curve)
            curve.to_parquet(tmp / "learning_curve.parquet", index=False)
            write_html(learning_curve_figure(f"{title} learning curve", curve),
                       tmp / "learning_curve.html")  # fmt: skip
            mlflow.log_artifacts(str(tmp))
            model_folder = save_model(result.trained_model(), tmp / "model-files" / "model")
            name = registered_name(row.dataset, row.model)
            model_uri = log_pyfunc(model_folder, spec, name)
        description = (
            f"{row.model} dynamics model of the dataset '{row.dataset}' (outputs "
            f"{', '.join(spec.outputs)} from inputs {', '.join(spec.inputs)}): free simulation "
            f"from the first {max(spec.history_u, spec.history_y)} measured outputs; the champion "
            "alias follows the lowest test RMSE (tag rmse)."
        )
        version, champion = register(model_uri, name, row.rmse, run_id, description=description)
        mlflow.set_tags({"registered_model": name, "registered_version": version})
    return RecordedRun(run_id, name, version, champion)
