"""Controllers and PILCO-PID dynamics round-trip through JSON and safetensors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.persistence import (
    SavedDynamics,
    SavedPolicy,
    load_dynamics,
    load_policy,
    save_dynamics,
    save_policy,
)
from policies.pid import cartpole_structure
from policies.pilco_pid import default_config, dynamics_model
from sysid.gp import GPPosterior

F64 = torch.float64


def test_policy_round_trip_gives_the_same_commands(tmp_path: Path) -> None:
    policy = SavedPolicy(
        cartpole_structure(),
        np.array([-2.0, 0.1, -3.0, -40.0, -7.0]),
        0.04,
        (0, 1),
        np.array([3.0]),
    )
    loaded = load_policy(save_policy(policy, tmp_path / "p"))
    y = np.random.default_rng(0).normal(0, 0.01, (20, 2))
    goal = np.zeros((20, 2))
    np.testing.assert_array_equal(loaded.commands(y, goal), policy.commands(y, goal))
    assert np.abs(loaded.commands(y * 100, goal)).max() <= 3.0


def test_dynamics_round_trip_and_corrupt_files(tmp_path: Path) -> None:
    g = torch.Generator().manual_seed(0)
    posterior = GPPosterior(
        inducing=torch.randn(4, 3, generator=g, dtype=F64),
        beta=torch.randn(2, 4, generator=g, dtype=F64),
        precision=torch.eye(4, dtype=F64).expand(2, 4, 4).clone(),
        lengthscale=torch.ones(2, 3, dtype=F64),
        variance=torch.ones(2, dtype=F64),
        noise=torch.full((2,), 0.01, dtype=F64),
    )
    # a strided view as bias: least-squares solutions come back column-major
    bias = torch.randn(2, 4, generator=g, dtype=F64)[:, 0]
    config = dataclasses.replace(default_config("cartpole-lag"), history_u=1, history_y=1)
    model = dynamics_model(config)  # Dy = 2, Du = 1: regressors of 3
    model.posterior, model.bias = posterior, bias
    model.linear_part, model.last_jitter = torch.randn(2, 3, generator=g, dtype=F64), 1e-6
    layout = {"plant": "p", "history_y": 1, "history_u": 1}
    loaded = load_dynamics(save_dynamics(SavedDynamics(model, layout), tmp_path / "d"))
    assert loaded.layout == layout and loaded.model.last_jitter == 1e-6
    u = torch.randn(6, 1, generator=g, dtype=F64)
    y = torch.randn(6, 2, generator=g, dtype=F64)
    want, got = model.predict_one_step(u, y), loaded.model.predict_one_step(u, y)
    torch.testing.assert_close(got.mean, want.mean, rtol=0, atol=0)
    torch.testing.assert_close(got.var, want.var, rtol=0, atol=0)
    assert loaded.model.gram_inverse is None and not loaded.model.linear_variance
    plain_var = want.var
    # with the linear part's coefficient variance: its Gram inverse travels too
    root = torch.randn(4, 4, generator=g, dtype=F64)
    model.gram_inverse, model.linear_variance = root @ root.T + torch.eye(4, dtype=F64), True
    loaded = load_dynamics(save_dynamics(SavedDynamics(model, layout), tmp_path / "dv"))
    assert loaded.model.linear_variance and loaded.model.gram_inverse is not None
    want, got = model.predict_one_step(u, y), loaded.model.predict_one_step(u, y)
    torch.testing.assert_close(got.var, want.var, rtol=0, atol=0)
    assert (want.var > plain_var).all()  # the coefficients' share
    folder = tmp_path / "d"
    (folder / "weights.safetensors").write_bytes(b"junk")
    with pytest.raises(ValueError, match=r"weights\.safetensors: unreadable"):
        load_dynamics(folder)
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "policy.json").write_text('{"format": "deft-pid-policy/1", "theta": [1]}')
    with pytest.raises(ValueError, match=r"policy\.json"):
        load_policy(tmp_path / "p")
