"""The training-mean baseline: its prediction and its scores in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sysid.data import build_dataset, load_catalog
from sysid.evaluate import metrics, predict_test, training_recordings
from sysid.mean_baseline import TrainingMean
from tests.conftest import CATALOG, RAW


def test_the_prediction_is_the_training_mean_and_variance_after_the_given_outputs() -> None:
    g = torch.Generator().manual_seed(0)
    recordings = [
        (torch.randn(n, 1, generator=g, dtype=torch.float64),
         3.0 + 2.0 * torch.randn(n, 2, generator=g, dtype=torch.float64))
        for n in (40, 60)
    ]  # fmt: skip
    model = TrainingMean(history_u=2, history_y=3)
    (loss,) = model.fit(recordings)
    pooled = torch.cat([y for _, y in recordings])
    u, y_init = torch.zeros(10, 1, dtype=torch.float64), pooled[:3]
    pred = model.simulate(u, y_init)
    assert pred.mean.shape == pred.var.shape == (10, 2)
    torch.testing.assert_close(pred.mean[:3], y_init, rtol=0, atol=0)
    assert torch.equal(pred.var[:3], torch.zeros(3, 2, dtype=torch.float64))
    torch.testing.assert_close(pred.mean[3:], pooled.mean(0).expand(7, 2), rtol=1e-14, atol=0)
    var = pooled.var(0, correction=0)
    torch.testing.assert_close(pred.var[3:], var.expand(7, 2), rtol=1e-14, atol=0)
    assert loss == pytest.approx(float(var.mean()), rel=1e-14)


def test_its_scores_on_a_dataset_are_those_of_the_constant_prediction() -> None:
    dataset = build_dataset("synthetic3", load_catalog(CATALOG)["synthetic3"], RAW)
    model = TrainingMean(2, 2)
    model.fit(training_recordings(dataset))
    scores = metrics(predict_test(model, dataset))
    train_y = np.concatenate([e.y for e in dataset.split("train")])
    mean, std = train_y.mean(0), train_y.std(0)
    test = [e.y[model.lag :] for e in dataset.split("test")]
    error = np.concatenate(test) - mean
    assert scores.rmse == pytest.approx(math.sqrt(float((error**2).mean())), rel=1e-9)
    z = error / std
    nll = float((0.5 * z**2 + np.log(std) + 0.5 * math.log(2 * math.pi)).sum(1).mean())
    assert scores.nll == pytest.approx(nll, rel=1e-9)
    assert scores.coverage95 == pytest.approx(float((np.abs(z) <= 1.96).mean()), abs=1e-12)
