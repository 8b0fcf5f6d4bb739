"""One training job: fit a model on a dataset's training split, free-simulate its test split.

Pure computation (no tracking, no files), so it runs the same in the flow's process, in a
thread or on a Dask worker; the caller records the result.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

from torch import Tensor

from sysid.data import Dataset
from sysid.evaluate import (
    ExperimentPrediction,
    Metrics,
    check_test_history,
    metrics,
    predict_test,
    training_recordings,
)
from sysid.gp.sparse import Callback
from sysid.models import model_configuration
from sysid.persistence import ModelSpec, TrainedModel
from sysid.reproducible import one_torch_thread, seeded


@dataclass(frozen=True)
class BenchmarkRow:
    """One trained and evaluated model."""

    dataset: str
    model: str
    seed: int
    rmse: float | None
    """Free-simulation RMSE on the test data, original units (``None``: diverged)."""
    nll: float | None
    """Negative log predictive density of the output vector per sample, original units."""
    coverage95: float | None
    """Share of test samples inside the central 95 % predictive interval."""
    train_seconds: float
    predict_seconds: float
    iterations: int
    """Optimizer iterations of the training (0 for closed-form fits)."""
    seconds_per_1000_iterations: float | None
    failure: str | None = None
    """Why the free simulation has no metrics (it left the floating-point range)."""
    note: str | None = None
    """What the training had to recover from (a GP fit restarted after a non-finite
    evaluation), if anything."""
    per_output: dict[str, dict[str, float]] | None = None
    """Output column -> its ``rmse``, ``nrmse`` (by the training std), ``nll`` and
    ``coverage95`` (:class:`sysid.evaluate.OutputMetrics`); ``None``: diverged."""
    scored_from: str | None = None
    """What NLL and coverage were computed from: the ``gaussian`` prediction or the
    ``sample mixture`` (:mod:`sysid.predictive_density`), with ``, expected over measurement
    noise`` where the test output is noise-free."""


@dataclass
class TrainingResult:
    """What a training job produced: metrics, the model and its learning curve."""

    row: BenchmarkRow
    spec: ModelSpec
    configuration: dict[str, Any]
    """Every constructor argument of the model."""
    state: dict[str, Tensor]
    """The trained model's ``state_tensors``."""
    curve: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    """``(step, metrics)`` as the model's callback reported them."""
    predictions: list[ExperimentPrediction] | None = None
    """Test predictions in original units (``None``: diverged)."""
    started: float | None = None
    """When the job began, epoch seconds (the run is dated from it)."""

    def trained_model(self) -> TrainedModel:
        """The model rebuilt from :attr:`state`."""
        model = self.spec.build()
        model.load_state_tensors(self.state, len(self.spec.inputs), len(self.spec.outputs))
        return TrainedModel(self.spec, model)


def train_and_evaluate(
    dataset: Dataset,
    model_name: str,
    seed: int,
    options: dict[str, Any] | None = None,
    on_step: Callback | None = None,
) -> TrainingResult:
    """Train one model on the training split and evaluate it on the test split.

    Runs on one torch thread (:func:`sysid.reproducible.one_torch_thread`), so results are
    identical whether the grid runs sequentially, in parallel or on Dask. ``on_step(step,
    metrics)`` sees every training step the model reports (its learning curve).

    Raises:
        ValueError: for an unknown model or option, or test experiments shorter than the
            model's history (before training starts).
    """
    with one_torch_thread(), seeded(seed):
        return _train_and_evaluate(dataset, model_name, seed, options, on_step)


def _train_and_evaluate(
    dataset: Dataset,
    model_name: str,
    seed: int,
    options: dict[str, Any] | None,
    on_step: Callback | None,
) -> TrainingResult:
    started = time.time()
    spec = ModelSpec.for_dataset(dataset, model_name, seed, options)
    protocol = dataset.protocol
    configuration = model_configuration(
        model_name, protocol.history_u, protocol.history_y, seed=seed, options=options
    )
    model = spec.build()
    recordings = training_recordings(dataset)
    check_test_history(dataset, model.lag)
    curve: list[tuple[int, dict[str, float]]] = []

    def step_done(step: int, values: dict[str, float]) -> None:
        curve.append((step, values))
        if on_step is not None:
            on_step(step, values)

    start = time.perf_counter()
    iterations = len(model.fit(recordings, callback=step_done))
    train_seconds = time.perf_counter() - start
    speed = 1000 * train_seconds / iterations if iterations else None
    start = time.perf_counter()
    predictions: list[ExperimentPrediction] | None = None
    failure = None
    try:
        predictions = predict_test(model, dataset)
    except FloatingPointError as error:  # an unstable model's free simulation diverged
        failure = str(error)
    predict_seconds = time.perf_counter() - start
    train_std = spec.normalization.y_std  # the training split's, as the model was normalized
    score = (
        metrics(predictions, train_std, dataset.test_measurement_std)
        if predictions is not None else None
    )  # fmt: skip
    per_output = (
        {c.column: asdict(m) for c, m in zip(dataset.outputs, score.per_output, strict=True)}
        if score else None
    )  # fmt: skip
    row = BenchmarkRow(
        dataset.name, model_name, seed,
        score.rmse if score else None, score.nll if score else None,
        score.coverage95 if score else None,
        train_seconds, predict_seconds, iterations, speed, failure, model.fit_note, per_output,
        _scored_from(score),
    )  # fmt: skip
    return TrainingResult(
        row, spec, configuration, model.state_tensors(), curve, predictions, started
    )


def _scored_from(score: Metrics | None) -> str | None:
    if score is None:
        return None
    noise = ", expected over measurement noise" if score.noise_free_target else ""
    return score.predictive + noise
