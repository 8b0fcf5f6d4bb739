"""Evaluation in original units and its bad-input errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from sysid.data import Channel, DataError, Dataset, Protocol
from sysid.evaluate import ExperimentPrediction, metrics, predict_test, training_recordings
from sysid.simulate import Predictive
from tests.conftest import make_experiment


def test_metrics_closed_form() -> None:
    y = np.array([[0.0], [1.0], [2.0], [3.0]])
    mean = np.array([[0.0], [1.0], [2.5], [2.0]])
    std = np.array([[1.0], [1.0], [1.0], [0.5]])
    score = metrics([ExperimentPrediction("e", np.arange(4.0), y, mean, std, lag=1)])
    assert math.isclose(score.rmse, math.sqrt((0 + 0.25 + 1) / 3))
    nll = [
        0.5 * (e**2 / s**2 + math.log(2 * math.pi * s**2)) for e, s in ((0, 1), (0.5, 1), (1, 0.5))
    ]
    assert math.isclose(score.nll, sum(nll) / 3)
    assert math.isclose(score.coverage95, 2 / 3)  # the last error is 2 std


def test_per_output_metrics_closed_form() -> None:
    """Two outputs in units a factor 1000 apart: the pooled RMSE sees only the large one,
    the per-output NRMSE (by the training std) ranks both alike."""
    y = np.array([[0.0, 0.0], [1.0, 1000.0], [2.0, 2000.0]])
    mean = np.array([[0.0, 0.0], [1.5, 1000.0], [2.0, 3000.0]])
    std = np.array([[1.0, 1000.0], [0.25, 1000.0], [1.0, 100.0]])
    prediction = ExperimentPrediction("e", np.arange(3.0), y, mean, std, lag=1)
    small, large = metrics([prediction], train_std=np.array([0.5, 1000.0])).per_output
    assert math.isclose(small.rmse, math.sqrt(0.25 / 2)) and math.isclose(
        large.rmse, math.sqrt(1e6 / 2)
    )
    assert math.isclose(small.nrmse, small.rmse / 0.5) and math.isclose(
        large.nrmse, large.rmse / 1000
    )
    assert (small.coverage95, large.coverage95) == (0.5, 0.5)  # 2 std and 10 std outside
    gauss = lambda e, s: 0.5 * (e**2 / s**2 + math.log(2 * math.pi * s**2))  # noqa: E731
    assert math.isclose(small.nll, (gauss(0.5, 0.25) + gauss(0.0, 1.0)) / 2)
    assert math.isclose(large.nll, (gauss(0.0, 1000.0) + gauss(1000.0, 100.0)) / 2)
    pooled = metrics([prediction])
    assert math.isclose(pooled.rmse**2, (small.rmse**2 + large.rmse**2) / 2)
    assert math.isclose(pooled.nll, small.nll + large.nll)  # summed over outputs
    assert pooled.per_output[0].nrmse == pooled.per_output[0].rmse  # no std given: 1


class Persistence:
    """Predicts the last given output forever, with unit variance (normalized units)."""

    lag = 2

    def simulate(self, u: torch.Tensor, y_init: torch.Tensor) -> Predictive:
        mean = y_init[-1:].expand(u.shape[0], -1).clone()
        mean[: self.lag] = y_init
        return Predictive(mean=mean, var=torch.ones_like(mean))


def test_predictions_are_in_original_units(small_dataset: Dataset) -> None:
    (pred,) = predict_test(Persistence(), small_dataset)
    test = small_dataset.split("test")[0]
    norm = small_dataset.normalization
    np.testing.assert_allclose(pred.mean[2:, 0], test.y[1, 0])
    np.testing.assert_allclose(pred.std[:, 0], norm.y_std[0])


class TwoSamples:
    """A sample-based model: two trajectories, the last given output plus and minus 1, with
    sensor noise std 0.5 (normalized units)."""

    lag = 2

    def simulate(self, u: torch.Tensor, y_init: torch.Tensor) -> Predictive:
        base = y_init[-1:].expand(u.shape[0], -1)
        samples = torch.stack([base + 1, base - 1])  # (S, T, Dy)
        noise_var = torch.full((y_init.shape[1],), 0.25, dtype=torch.float64)
        return Predictive(base.clone(), torch.full_like(base, 1.25), samples, noise_var)


def test_a_sample_based_prediction_is_scored_by_its_mixture_in_original_units(
    small_dataset: Dataset,
) -> None:
    (pred,) = predict_test(TwoSamples(), small_dataset)
    test, norm = small_dataset.split("test")[0], small_dataset.normalization
    scale, last = norm.y_std[0], test.y[1, 0]
    assert pred.samples is not None and pred.noise_std is not None
    np.testing.assert_allclose(pred.samples[:, 0, 0], [last + scale, last - scale])
    np.testing.assert_allclose(pred.noise_std, [0.5 * scale])
    score = metrics([pred])
    assert score.predictive == "sample mixture"
    y = test.y[2:, 0]
    density = 0.5 * (  # the mixture's, not the Gaussian's of std sqrt(1.25) scale
        norm_pdf(y, last + scale, 0.5 * scale) + norm_pdf(y, last - scale, 0.5 * scale)
    )
    assert math.isclose(score.nll, float(-np.log(density).mean()), rel_tol=1e-12)
    gaussian = metrics([dataclasses.replace(pred, samples=None, noise_std=None)])
    assert gaussian.predictive == "gaussian" and not math.isclose(gaussian.nll, score.nll)


def norm_pdf(y: np.ndarray, mean: float, std: float) -> np.ndarray:
    return np.exp(-0.5 * ((y - mean) / std) ** 2) / math.sqrt(2 * math.pi * std**2)


def test_a_noise_free_test_output_is_scored_as_a_measurement_of_it() -> None:
    y, mean, std = np.array([[0.0], [1.0], [2.0]]), np.array([[0.0], [1.0], [2.4]]), 0.5
    prediction = ExperimentPrediction("e", np.arange(3.0), y, mean, np.full((3, 1), std), lag=1)
    score = metrics([prediction], measurement_std=np.array([0.3]))
    errors = np.array([0.0, 0.4])
    expected = np.mean((errors**2 + 0.09) / (2 * std**2) + 0.5 * math.log(2 * math.pi * std**2))
    assert math.isclose(score.nll, expected, rel_tol=1e-12) and score.noise_free_target
    assert math.isclose(score.rmse, math.sqrt(0.16 / 2))  # against the noise-free output
    assert 0.9 < score.coverage95 < 1.0 == metrics([prediction]).coverage95


def test_too_few_samples_for_the_history_is_refused(small_dataset: Dataset) -> None:
    short = Dataset("short", small_dataset.experiments, Protocol(history_u=25, history_y=1))
    with pytest.raises(ValueError, match="'train' has 20 samples, too few for the history 25"):
        training_recordings(short)


def test_nan_inputs_and_mismatched_channels_are_refused_at_the_dataset() -> None:
    with pytest.raises(DataError, match="NaN/Inf"):
        dataclasses.replace(make_experiment(), u=np.full((20, 2), np.nan))
    train = make_experiment()
    test = dataclasses.replace(
        make_experiment("test", "test"), inputs=train.inputs[:1], u=np.zeros((20, 1))
    )
    with pytest.raises(DataError, match="channels/period"):
        Dataset("d", (train, test), Protocol(1, 1))


class CorrelatedPersistence:
    """Two outputs: the last given ones, with unit variances and correlation 0.8 (normalized)."""

    lag = 2

    def simulate(self, u: torch.Tensor, y_init: torch.Tensor) -> Predictive:
        mean = y_init[-1:].expand(u.shape[0], -1).clone()
        cov = torch.tensor([[1.0, 0.8], [0.8, 1.0]], dtype=torch.float64).expand(u.shape[0], 2, 2)
        return Predictive(mean=mean, var=torch.ones_like(mean), cov=cov)


def test_a_joint_gaussian_is_scored_by_its_covariance_in_original_units() -> None:
    from scipy.stats import multivariate_normal

    outputs = (Channel("angle", "output", "rad"), Channel("rate", "output", "rad/s"))
    rng = np.random.default_rng(3)
    parts = [
        dataclasses.replace(
            make_experiment(name, name, seed=seed),
            outputs=outputs,
            y=rng.standard_normal((20, 2)) * [1.0, 30.0],
        )
        for name, seed in (("train", 0), ("test", 1))
    ]
    dataset = Dataset("two", tuple(parts), Protocol(history_u=1, history_y=2))
    (pred,) = predict_test(CorrelatedPersistence(), dataset)
    s = dataset.normalization.y_std
    assert pred.cov is not None
    cross = 0.8 * s[0] * s[1]
    np.testing.assert_allclose(pred.cov[5], [[s[0] ** 2, cross], [cross, s[1] ** 2]])
    y = parts[1].y[2:]
    want = multivariate_normal(pred.mean[2], pred.cov[2]).logpdf(y)
    assert math.isclose(metrics([pred]).nll, float(-want.mean()), rel_tol=1e-12)
    independent = metrics([dataclasses.replace(pred, cov=None)]).nll
    assert not math.isclose(independent, metrics([pred]).nll, rel_tol=1e-3)
