"""A normalized GP-NARX or MSGP as a GP-NARX in its dataset's units: the same moments, exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sysid.data import Channel, Dataset, Experiment, Protocol, Provenance
from sysid.evaluate import training_recordings
from sysid.in_units import narx_in_units, regressor_statistics
from sysid.narx import gp_step
from sysid.persistence import ModelSpec, TrainedModel

F64 = torch.float64


def _dataset() -> Dataset:
    """Two inputs and two outputs with means and scales far from 0 and 1, history (2, 3)."""
    rng = np.random.default_rng(0)
    steps, x = 160, np.zeros(2)
    u = rng.normal([5.0, -3.0], [2.0, 0.1], (steps, 2))
    y = np.empty((steps, 2))
    for t in range(steps):
        x = np.array([0.8 * x[0] + 0.3 * np.tanh(x[1]) + 0.2 * (u[t, 0] - 5),
                      0.6 * x[1] - 2.0 * (u[t, 1] + 3.0)])  # fmt: skip
        y[t] = [100.0 + 20.0 * x[0], 0.01 * x[1]]
    inputs = (Channel("force", "input", "N"), Channel("valve", "input", "1"))
    outputs = (Channel("height", "output", "mm"), Channel("flow", "output", "m3/s"))
    experiment = Experiment(
        "run", np.arange(steps) * 0.1, u, y, inputs, outputs, 0.1, "train",
        Provenance("generated in the test", "0" * 64),
    )  # fmt: skip
    return Dataset("units", (experiment,), Protocol(history_u=2, history_y=3), "test data")


@pytest.mark.parametrize(
    ("name", "options"),
    [("gp-narx", {"num_steps": 20, "num_inducing": 15}),
     ("gp-narx", {"num_steps": 20, "num_inducing": 15, "target": "change", "linear": True}),
     ("msgp", {"num_steps": 3, "num_inducing": 15, "validation_fraction": 0.0})],
)  # fmt: skip
def test_one_step_moments_equal_the_normalized_model_mapped_to_units(
    name: str, options: dict[str, object]
) -> None:
    dataset = _dataset()
    spec = ModelSpec.for_dataset(dataset, name, 1, options)
    model = spec.build()
    model.fit(training_recordings(dataset))
    physical = narx_in_units(TrainedModel(spec, model))

    norm = spec.normalization
    y_mean, y_std, u_mean, u_std = (torch.as_tensor(v) for v in
                                    (norm.y_mean, norm.y_std, norm.u_mean, norm.u_std))  # fmt: skip
    mu, sigma = regressor_statistics(y_mean, y_std, u_mean, u_std, 2, 3)
    generator = torch.Generator().manual_seed(1)
    mean = mu + sigma * torch.randn(4, mu.shape[0], generator=generator, dtype=F64)
    root = torch.randn(4, mu.shape[0], mu.shape[0], generator=generator, dtype=F64)
    cov = 0.05 * (root @ root.mT) * sigma[:, None] * sigma  # (B, D, D), in units
    if name == "msgp":
        posterior = model.posterior().detached()
        normalized_step = gp_step(posterior)
    else:
        normalized_step = model.step()
    out_n, cov_n, gain_n = normalized_step((mean - mu) / sigma, cov / (sigma[:, None] * sigma))
    out, out_cov, gain = physical.step()(mean, cov)
    torch.testing.assert_close(out, y_mean + y_std * out_n, rtol=1e-10, atol=0)
    torch.testing.assert_close(out_cov, cov_n * y_std[:, None] * y_std, rtol=1e-9, atol=0)
    # Cov(r, y) = cov gain: the normalized gain maps as sigma_r^-1 G_n sigma_y
    torch.testing.assert_close(cov @ gain, (cov / sigma) @ gain_n * y_std, rtol=1e-9, atol=1e-12)
    fed_back = model.process_noise if name == "msgp" else model.posterior.noise
    torch.testing.assert_close(physical.posterior.noise, fed_back.detach() * y_std**2)


def test_free_simulation_equals_the_benchmark_prediction_in_units() -> None:
    dataset = _dataset()
    spec = ModelSpec.for_dataset(dataset, "gp-narx", 1, {"num_steps": 20, "num_inducing": 15})
    model = spec.build()
    model.fit(training_recordings(dataset))
    trained = TrainedModel(spec, model)
    (experiment,) = dataset.experiments
    mean, std = trained.predict(experiment.u, experiment.y[:3])
    pred = narx_in_units(trained).simulate(torch.as_tensor(experiment.u),
                                           torch.as_tensor(experiment.y[:3]))  # fmt: skip
    np.testing.assert_allclose(pred.mean.numpy(), mean, rtol=1e-9)
    np.testing.assert_allclose(pred.var.sqrt().numpy(), std, rtol=1e-7)


def test_a_model_without_a_one_step_gp_is_refused() -> None:
    dataset = _dataset()
    spec = ModelSpec.for_dataset(dataset, "arx", 1)
    model = spec.build()
    model.fit(training_recordings(dataset))
    with pytest.raises(
        ValueError, match="model of dataset 'units' is arx; a closed loop takes gp-narx or msgp"
    ):
        narx_in_units(TrainedModel(spec, model))
