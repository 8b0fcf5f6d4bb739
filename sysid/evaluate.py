"""Free-simulation evaluation on a dataset's test experiments, in original units.

Each test experiment is simulated from its first ``L = max(L_u, L_y)`` measured outputs
with the model's own predictions fed back; inputs and outputs are normalized with the
training statistics and predictions un-normalized. Metrics pool the predicted samples
(``t >= L``) of all test experiments:

- ``rmse``: root mean squared error over samples and outputs;
- ``nll``: negative log predictive density of the output vector per sample;
- ``coverage95``: share of (sample, output) pairs inside the central 95 % interval;
- per output (:class:`OutputMetrics`): the same three, and ``nrmse``, the output's RMSE
  divided by its training std, so outputs in different units compare (a pooled RMSE in
  original units is ruled by the output with the largest numbers).

Density and interval are those of the model's predictive distribution
(:mod:`sysid.predictive_density`): Gaussian for the moment-matched models (with the outputs' joint
covariance where the model gives one), the mixture of its
samples for PR-SSM. Where the test output is recorded noise-free
(:attr:`sysid.data.Dataset.test_measurement_std`), NLL and coverage score a measurement of
it, in expectation over the measurement noise; the RMSE stays against the noise-free output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sysid.data import Dataset, Experiment, Normalization
from sysid.predictive_density import Kind, Marginals, expected_under_measurement, scores
from sysid.simulate import Predictive, Recording


class Simulator(Protocol):
    """What evaluation needs of a model."""

    @property
    def lag(self) -> int: ...

    def simulate(self, u: Tensor, y_init: Tensor) -> Predictive: ...


@dataclass(frozen=True)
class OutputMetrics:
    """One output's scores over the predicted samples."""

    rmse: float
    """Original units."""
    nrmse: float
    """RMSE divided by the output's training std."""
    nll: float
    coverage95: float


@dataclass(frozen=True)
class Metrics:
    rmse: float
    nll: float
    coverage95: float
    per_output: tuple[OutputMetrics, ...] = ()
    """In the dataset's output order."""
    predictive: Kind = "gaussian"
    """What NLL and coverage were computed from."""
    noise_free_target: bool = False
    """NLL and coverage score a measurement of a noise-free test output (in expectation)."""


@dataclass(frozen=True)
class ExperimentPrediction:
    """One test experiment's prediction in original units."""

    experiment: str
    t: NDArray[np.float64]
    """Time, shape ``(T,)``."""
    y: NDArray[np.float64]
    """Measured outputs, shape ``(T, Dy)``."""
    mean: NDArray[np.float64]
    """Predictive mean, shape ``(T, Dy)``."""
    std: NDArray[np.float64]
    """Predictive standard deviation, shape ``(T, Dy)``."""
    lag: int
    """Rows before ``lag`` are the given initial outputs."""
    samples: NDArray[np.float64] | None = None
    """A sample-based model's noise-free output samples, shape ``(S, T, Dy)``."""
    noise_std: NDArray[np.float64] | None = None
    """Their sensor noise std, shape ``(Dy,)``."""
    cov: NDArray[np.float64] | None = None
    """A Gaussian prediction's joint covariance of the outputs, shape ``(T, Dy, Dy)``."""

    def marginals(self, start: int = 0) -> Marginals:
        """The predictive distribution from row ``start`` on."""
        samples = None if self.samples is None else self.samples[:, start:]
        cov = None if self.cov is None else self.cov[start:]
        return Marginals(self.mean[start:], self.std[start:], samples, self.noise_std, cov)


def normalized(experiment: Experiment, norm: Normalization) -> Recording:
    """Inputs ``(T, Du)`` and outputs ``(T, Dy)``, float64, in training-normalized units."""
    u = (experiment.u - norm.u_mean) / norm.u_std
    y = (experiment.y - norm.y_mean) / norm.y_std
    return torch.as_tensor(u, dtype=torch.float64), torch.as_tensor(y, dtype=torch.float64)


def _require_history(dataset: Dataset, experiment: Experiment, lag: int) -> None:
    if experiment.num_samples <= lag:
        raise ValueError(
            f"dataset '{dataset.name}': {experiment.split} experiment '{experiment.name}' has "
            f"{experiment.num_samples} samples, too few for the history {lag}"
        )


def check_test_history(dataset: Dataset, lag: int) -> None:
    """Fail before training when a test experiment is too short for the model's ``lag``.

    Raises:
        ValueError: naming the dataset and the experiment.
    """
    for e in dataset.split("test"):
        _require_history(dataset, e, lag)


def training_recordings(dataset: Dataset) -> list[Recording]:
    """The dataset's training experiments, normalized, checked for length."""
    norm = dataset.normalization
    lag = max(dataset.protocol.history_u, dataset.protocol.history_y)
    recordings = []
    for e in dataset.split("train"):
        _require_history(dataset, e, lag)
        recordings.append(normalized(e, norm))
    return recordings


def predict_test(model: Simulator, dataset: Dataset) -> list[ExperimentPrediction]:
    """Free simulation of every test experiment."""
    norm = dataset.normalization
    predictions = []
    for e in dataset.split("test"):
        _require_history(dataset, e, model.lag)
        try:
            marginals = predict_in_units(model, norm, e.u, e.y[: model.lag])
        except FloatingPointError as error:
            raise FloatingPointError(f"dataset '{dataset.name}', '{e.name}': {error}") from None
        predictions.append(
            ExperimentPrediction(
                e.name, e.t, e.y, marginals.mean, marginals.std, model.lag,
                marginals.samples, marginals.noise_std, marginals.cov,
            )
        )  # fmt: skip
    return predictions


def predict_in_units(
    model: Simulator, norm: Normalization, u: NDArray[np.float64], y_init: NDArray[np.float64]
) -> Marginals:
    """Free simulation in original units: ``u (T, Du)``, ``y_init (L, Dy)`` -> the predictive
    distribution at every step ``(T, Dy)``.

    Raises:
        FloatingPointError: when the simulation leaves the floating-point range.
    """
    u_norm = torch.as_tensor((u - norm.u_mean) / norm.u_std, dtype=torch.float64)
    y_norm = torch.as_tensor((y_init - norm.y_mean) / norm.y_std, dtype=torch.float64)
    with torch.no_grad():
        pred = model.simulate(u_norm, y_norm)
    mean, var = pred.mean.numpy(), pred.var.numpy()
    if not (np.isfinite(mean).all() and np.isfinite(var).all() and (var >= 0).all()):
        raise FloatingPointError("non-finite prediction")
    std = np.sqrt(var) * norm.y_std
    if pred.samples is None or pred.noise_var is None:
        cov = None
        if pred.cov is not None and mean.shape[1] > 1:
            cov = pred.cov.numpy() * np.outer(norm.y_std, norm.y_std)
            if not np.isfinite(cov).all():
                raise FloatingPointError("non-finite prediction")
        return Marginals(mean * norm.y_std + norm.y_mean, std, cov=cov)
    samples = pred.samples.numpy() * norm.y_std + norm.y_mean
    noise_std = np.sqrt(pred.noise_var.numpy()) * norm.y_std
    return Marginals(mean * norm.y_std + norm.y_mean, std, samples, noise_std)


def pooled_rmse(pairs: list[tuple[Tensor, Tensor]]) -> float:
    """RMSE over all elements of several ``(prediction, target)`` pairs of equal shapes."""
    sq, count = 0.0, 0
    for prediction, target in pairs:
        err = prediction - target
        sq, count = sq + float((err**2).sum()), count + err.numel()
    return math.sqrt(sq / count)


def metrics(
    predictions: list[ExperimentPrediction],
    train_std: NDArray[np.float64] | None = None,
    measurement_std: NDArray[np.float64] | None = None,
) -> Metrics:
    """RMSE, NLL per sample and 95 % coverage over the predicted samples, pooled and per
    output (``train_std``, shape ``(Dy,)``, scales the per-output ``nrmse``; 1 without it).
    With ``measurement_std`` ``(Dy,)`` the outputs are noise-free and NLL and coverage are
    expectations over a measurement of them."""
    y = np.concatenate([p.y[p.lag :] for p in predictions])
    mean = np.concatenate([p.mean[p.lag :] for p in predictions])
    parts = [p.marginals(p.lag) for p in predictions]
    if measurement_std is None:
        point = [scores(m, p.y[p.lag :]) for m, p in zip(parts, predictions, strict=True)]
    else:
        point = [
            expected_under_measurement(m, p.y[p.lag :], measurement_std)
            for m, p in zip(parts, predictions, strict=True)
        ]
    nll = -np.concatenate([s.log_density for s in point])
    joint_nll = -np.concatenate([s.joint_log_density for s in point])
    inside = np.concatenate([s.inside for s in point])
    err = y - mean
    rmse = np.sqrt(np.mean(err**2, axis=0))
    scale = np.ones(y.shape[1]) if train_std is None else np.asarray(train_std, np.float64)
    per_output = tuple(
        OutputMetrics(
            float(rmse[k]),
            float(rmse[k] / scale[k]),
            float(nll[:, k].mean()),
            float(inside[:, k].mean()),
        )
        for k in range(y.shape[1])
    )
    return Metrics(
        rmse=float(np.sqrt(np.mean(err**2))),
        nll=float(joint_nll.mean()),
        coverage95=float(np.mean(inside)),
        per_output=per_output,
        predictive=parts[0].kind,
        noise_free_target=measurement_std is not None,
    )
