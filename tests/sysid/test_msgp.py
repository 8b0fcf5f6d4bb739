"""MSGP: the Pyro program's structure, determinism and learning on a tiny problem."""

from __future__ import annotations

from typing import Any

import pyro
import pyro.poutine as poutine
import pytest
import torch

from sysid.msgp import MSGP
from sysid.narx import GPNARX
from tests.sysid.test_narx import linear_system


def small_model(seed: int = 0, steps: int = 5, **options: Any) -> MSGP:
    options = {"lr": 0.01, "validation_fraction": 0.0} | options
    return MSGP(1, 1, num_inducing=15, num_steps=steps, init_steps=20, seed=seed, **options)


def test_program_observes_every_trajectory_under_its_marginals() -> None:
    data = [linear_system(40, 0, noise=0.05), linear_system(30, 1, noise=0.05)]
    model = small_model()
    model.initialize(data)
    trace = poutine.trace(model).get_trace(data)
    sites = {name: site for name, site in trace.nodes.items() if site["type"] == "sample"}
    assert sites["y_0"]["is_observed"] and sites["y_0"]["value"].shape == (39, 1)
    assert sites["y_1"]["fn"].batch_shape == (29,)
    assert "complexity" in sites  # pyro.factor is a sample site with an observed unit value
    names = {n for n, _ in model.named_parameters()}
    assert "inducing" in dict(model.named_buffers())  # fixed, as in appendix B.1.1 (v)
    assert {
        "targets_unconstrained",
        "process_noise_unconstrained",
        "obs_noise_unconstrained",
        "kernel.lengthscale_unconstrained",
    } <= names
    # the log-likelihood equals the sum of the marginals' log densities
    post = model.posterior()
    u, y = data[0]
    pred = model._open_loop(post, u, y[:1])
    manual = torch.distributions.Normal(pred.mean[1:], pred.var[1:].sqrt()).log_prob(y[1:]).sum()
    torch.testing.assert_close(trace.nodes["y_0"]["fn"].log_prob(y[1:]).sum(), manual)


def test_same_seed_same_numbers() -> None:
    data = [linear_system(60, 2, noise=0.05)]
    runs = []
    for _ in range(2):
        pyro.set_rng_seed(4)
        model = small_model(seed=4)
        losses = model.fit(data)
        runs.append((losses, model.simulate(*_head(data[0])).mean))
    assert runs[0][0] == runs[1][0]
    torch.testing.assert_close(runs[0][1], runs[1][1], rtol=0, atol=0)


def _head(recording: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    u, y = recording
    return u, y[:1]


def test_training_lowers_the_trajectory_loss_and_improves_free_simulation() -> None:
    pyro.set_rng_seed(5)
    train = [linear_system(150, 3, noise=0.1)]
    model = small_model(seed=5, steps=20)
    losses = model.fit(train)
    assert losses[-1] < losses[0]
    u, y = linear_system(100, 4)
    pred = model.simulate(u, y[:1])
    assert (pred.mean[1:] - y[1:]).pow(2).mean().sqrt() < 0.15


def test_closed_loop_trajectories_enter_the_likelihood_through_the_policy() -> None:
    from sysid.closed_loop import LinearFeedback

    policy = LinearFeedback.static(
        torch.tensor([[-0.5]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
    )
    g = torch.Generator().manual_seed(6)
    y = torch.zeros(60, 1, dtype=torch.float64)
    u = torch.zeros(60, 1, dtype=torch.float64)
    y[0] = 1.0
    for t in range(1, 60):  # the plant under the policy, with measurement noise
        y[t] = (
            0.9 * y[t - 1]
            + 0.5 * u[t - 1]
            + 0.02 * torch.randn(1, generator=g, dtype=torch.float64)
        )
        u[t] = -0.5 * y[t]
    model = small_model(seed=6, steps=3)
    losses = model.fit([(u, y)], policies=[policy])
    assert len(losses) == 3 and all(torch.isfinite(torch.tensor(losses)))
    # closed loop, the inputs after the first L come from the predicted outputs: recorded
    # ones that are scrambled change the open-loop likelihood only
    scrambled = u.clone()
    scrambled[model.lag :] = torch.randn(60 - model.lag, 1, generator=g, dtype=torch.float64)

    def log_prob(inputs: torch.Tensor, policies: list[LinearFeedback] | None) -> float:
        trace = poutine.trace(model).get_trace([(inputs, y)], policies)
        trace.compute_log_prob()
        return float(trace.nodes["y_0"]["log_prob_sum"])

    assert log_prob(scrambled, [policy]) == log_prob(u, [policy])
    assert abs(log_prob(scrambled, None) - log_prob(u, None)) > 1.0
    # and the observations are scored under the closed-loop free simulation
    site = poutine.trace(model).get_trace([(u, y)], [policy]).nodes["y_0"]["fn"]
    pred = model.simulate(u, y[: model.lag], policy=policy)
    torch.testing.assert_close(site.base_dist.loc, pred.mean[model.lag :], rtol=1e-12, atol=0)
    # a feedback that commands zero is the open loop over zero inputs after the first L
    silent = LinearFeedback.static(torch.zeros(1, 1, dtype=torch.float64), torch.zeros(1))
    zero = u.clone()
    zero[model.lag :] = 0.0
    closed, opened = (
        model.simulate(u, y[: model.lag], policy=silent),
        model.simulate(zero, y[: model.lag]),
    )
    # the open loop runs the fused simulation: the same algebra rounded in another order, and
    # the variance is a difference of O(1) second moments
    torch.testing.assert_close(closed.mean, opened.mean, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(closed.var, opened.var, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize(
    ("data_seeds", "lr"),
    [((7, 8), 0.01), ((7,), 0.01), ((3, 4, 5), 0.2)],
    ids=["two-recordings", "one-recording", "three-recordings-fast"],
)
def test_validation_keeps_the_best_of_gp_narx_and_msgp_on_held_out_training_data(
    data_seeds: tuple[int, ...], lr: float
) -> None:
    data = [linear_system(60 - 10 * k, s, noise=0.1) for k, s in enumerate(data_seeds)]
    curve: list[tuple[int, dict[str, float]]] = []
    options = {"validation_fraction": 0.25, "check_every": 3, "patience": 2, "lr": lr}
    pyro.set_rng_seed(7)
    model = small_model(seed=7, steps=24, **options)
    losses = model.fit(data, callback=lambda step, metrics: curve.append((step, metrics)))
    first = next(m for _, m in curve if "validation_rmse_start" in m)
    checks = [(step, m["validation_rmse"]) for step, m in curve if "validation_rmse" in m]
    selection = [m["selection_loss"] for _, m in curve if "selection_loss" in m]
    final = [m["loss"] for _, m in curve if "loss" in m]
    assert [step for step, _ in checks] == [2 + 3 * k for k in range(len(checks))]
    # candidates in order: the initialization (0 steps), then each check; the first minimum
    candidates = [(first["validation_rmse_start"], 0)] + [(r, s + 1) for s, r in checks]
    best = min(range(len(candidates)), key=lambda k: candidates[k][0])
    assert len(checks) == min(best + 2, 8)  # stops `patience` checks after its best
    narx_wins = first["validation_rmse_gp_narx"] <= candidates[best][0]
    assert model.selected == ("gp-narx" if narx_wins else "msgp")
    assert model.fit_note is not None and f"validation chose {model.selected} (" in model.fit_note
    u, y = data[0]
    if narx_wins:  # the model is the GP-NARX trained afresh on all of the data
        narx = GPNARX(1, 1, num_inducing=15, num_steps=20, seed=7)
        narx_losses = narx.fit(data)
        assert losses == selection + narx_losses and final == narx_losses
        expected = narx.simulate(u, y[:1]).mean
    else:  # MSGP trained afresh on all of the data for the chosen count
        assert model.selected_steps == candidates[best][1]
        assert len(final) == model.selected_steps and losses == selection + final
        pyro.set_rng_seed(7)
        again = small_model(seed=7, steps=model.selected_steps, lr=lr)
        assert again.fit(data) == final
        expected = again.simulate(u, y[:1]).mean
    torch.testing.assert_close(model.simulate(u, y[:1]).mean, expected, rtol=0, atol=0)
    reloaded = small_model(seed=7)  # what persistence does: the state tensors say which model
    reloaded.load_state_tensors(model.state_tensors(), 1, 1)
    assert reloaded.selected == model.selected
    torch.testing.assert_close(reloaded.simulate(u, y[:1]).mean, expected, rtol=0, atol=0)


def test_whole_recordings_are_held_out_when_there_are_several() -> None:
    data = [linear_system(n, s) for n, s in ((40, 1), (30, 2), (20, 3), (50, 4))]
    heads, tails = small_model(validation_fraction=0.3)._split(data, None)
    assert [r for r, _ in heads] == data[:3] and [r for r, _ in tails] == data[3:]
    heads, tails = small_model(validation_fraction=0.2)._split(data[:1], None)
    (_, y), _ = tails[0]
    assert y.shape[0] == 8 + 1 and torch.equal(y, data[0][1][31:])  # the tail, after L = 1


def test_validation_needs_a_recording_long_enough_to_split() -> None:
    model = small_model(validation_fraction=0.2)
    with pytest.raises(ValueError, match="long enough to hold out 20%"):
        model.fit([linear_system(2, 0)])
    with pytest.raises(ValueError, match="validation_fraction"):
        small_model(validation_fraction=1.0)


def test_the_initial_noise_split() -> None:
    data = [linear_system(40, 0, noise=0.05)]
    model = small_model(process_noise_fraction=0.25)
    model.initialize(data)
    total = model.process_noise + model.obs_noise
    torch.testing.assert_close(model.process_noise, 0.25 * total)
    with pytest.raises(ValueError, match="process_noise_fraction"):
        small_model(process_noise_fraction=1.0)


def _coupled_system(steps: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Two outputs driven by one input and by each other, with process noise."""
    g = torch.Generator().manual_seed(seed)
    a = torch.tensor([[0.6, 0.3], [0.4, 0.5]], dtype=torch.float64)
    b = torch.tensor([0.5, -0.3], dtype=torch.float64)
    u = torch.rand(steps, 1, generator=g, dtype=torch.float64) * 2 - 1
    y = torch.zeros(steps, 2, dtype=torch.float64)
    for t in range(1, steps):
        w = 0.1 * torch.randn(2, generator=g, dtype=torch.float64)
        y[t] = a @ y[t - 1] + b * u[t - 1, 0] + w
    return u, y


def test_several_outputs_are_scored_under_their_joint_covariance() -> None:
    """Eq. 65 with Dy = 2: the trajectory's log-likelihood is that of the joint Gaussian with
    the moment-matched cross-output covariance; ``output_covariance=False`` is the product of
    the marginals, and the two differ."""
    from sysid.closed_loop import LinearFeedback

    data = [_coupled_system(80, 9)]
    (u, y) = data[0]
    model = small_model(seed=9)
    model.initialize(data)
    pred = model._open_loop(model.posterior(), u, y[:1])
    assert pred.cov is not None and pred.cov.shape == (80, 2, 2)
    joint = torch.distributions.MultivariateNormal(pred.mean[1:], pred.cov[1:])
    marginals = torch.distributions.Normal(pred.mean[1:], pred.var[1:].sqrt())
    expected = {
        True: joint.log_prob(y[1:]).sum(),
        False: marginals.log_prob(y[1:]).sum(),
    }
    for output_covariance, want in expected.items():
        model.output_covariance = output_covariance
        trace = poutine.trace(model).get_trace(data)
        trace.compute_log_prob()
        torch.testing.assert_close(trace.nodes["y_0"]["log_prob_sum"], want, rtol=1e-10, atol=0)
    assert abs(float(expected[True] - expected[False])) > 0.1
    # the closed loop's covariance is the same quantity: a feedback commanding zero is the
    # open loop over zero inputs
    silent = LinearFeedback.static(torch.zeros(1, 2, dtype=torch.float64), torch.zeros(1))
    zero = u.clone()
    zero[1:] = 0.0
    closed = model.simulate(u, y[:1], policy=silent)
    opened = model.simulate(zero, y[:1])
    assert closed.cov is not None and opened.cov is not None
    torch.testing.assert_close(closed.cov, opened.cov, rtol=1e-10, atol=1e-12)
