"""PR-SSM: closed forms against Monte Carlo, Kalman prediction, shapes, determinism, learning."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch.distributions import kl_divergence

from sysid.prssm import PRSSM, default_latent_dim, stratified_picks


def _small(window: int = 2, **overrides: object) -> PRSSM:
    config: dict[str, object] = {
        "num_samples": 8,
        "batch_size": 4,
        "subtrajectory_length": 20,
        "num_steps": 3,
        "seed": 3,
    }
    config.update(overrides)
    return PRSSM(window, **config)  # type: ignore[arg-type]


def _recordings(count: int = 2, steps: int = 40, du: int = 1, dy: int = 1, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return [
        (
            torch.randn(steps, du, generator=g, dtype=torch.float64),
            torch.randn(steps, dy, generator=g, dtype=torch.float64),
        )
        for _ in range(count)
    ]


def test_inducing_kl_closed_form_equals_monte_carlo() -> None:
    model = _small()
    model.build(input_dim=2, output_dim=1)
    prior_model, guide = model._parts()
    g = torch.Generator().manual_seed(0)
    guide.z_loc = 0.3 * torch.randn(guide.z_loc.shape, generator=g, dtype=torch.float64)
    guide.z_scale = 0.05 + 0.2 * torch.rand(guide.z_scale.shape, generator=g, dtype=torch.float64)
    with torch.no_grad():
        q, p = guide.q_z(), prior_model.prior_z(prior_model.factor())
        closed = kl_divergence(q, p).sum()
        z = q.sample((100_000,))
        log_ratio = (q.log_prob(z) - p.log_prob(z)).sum(-1)
    mc, stderr = log_ratio.mean(), log_ratio.std() / math.sqrt(log_ratio.numel())
    assert closed > 0
    assert abs(float(mc - closed)) < 4 * float(stderr), (float(closed), float(mc), float(stderr))


def test_linear_kernel_samples_match_kalman_prediction() -> None:
    """A linear kernel with as many inducing inputs as input dimensions makes the GP
    transition exactly linear: ``x_{t+1} = x_t + Z [x_t; u_t] + eps`` with ``Z`` the inducing
    outputs (inducing inputs = identity). With ``q(z)`` collapsed to a point, free simulation
    is the open-loop Kalman prediction."""
    dx, du, dy, steps, samples = 2, 1, 1, 12, 40_000
    model = PRSSM(1, latent_dim=dx, num_inducing=dx + du, kernel="linear", seed=0)
    model.build(input_dim=du, output_dim=dy)
    transition, guide = model._parts()
    transition.inducing = torch.eye(dx + du, dtype=torch.float64).expand(dx, -1, -1).clone()
    transition.kernel.weight = torch.tensor([[0.5, 1.0, 2.0], [1.5, 0.7, 1.0]], dtype=torch.float64)
    transition.process_noise = torch.tensor([0.01, 0.02], dtype=torch.float64)
    transition.obs_noise = torch.tensor([0.05], dtype=torch.float64)
    z = torch.tensor([[-0.1, 0.2, 0.5], [-0.3, -0.2, 0.3]], dtype=torch.float64)
    guide.z_loc = z
    guide.z_scale = torch.full_like(z, 1e-12)
    # recognition output: constant offset from [y_1, 0] with a fixed std
    last = guide.recognition.output_layer
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(
            torch.tensor([0.1, -0.2, math.log(math.expm1(0.3)), math.log(math.expm1(0.2))])
        )
    model.predict_samples = samples
    u = torch.sin(0.7 * torch.arange(steps, dtype=torch.float64))[:, None]
    y_init = torch.tensor([[0.4]], dtype=torch.float64)
    pred = model.sample(u[None], y_init[None])

    a = torch.eye(dx, dtype=torch.float64) + z[:, :dx]
    b = z[:, dx:]
    mean = torch.tensor([0.5, -0.2], dtype=torch.float64)
    cov = torch.diag(torch.tensor([0.3, 0.2], dtype=torch.float64) ** 2)
    for t in range(steps):
        y_mean, y_var = mean[0], cov[0, 0] + 0.05
        std_err = math.sqrt(float(y_var) / samples)
        assert abs(float(pred.mean[0, t, 0] - y_mean)) < 4 * std_err, t
        assert abs(float(pred.std[0, t, 0] ** 2 / y_var) - 1) < 0.04, t
        # the sampled observations (with sensor noise) have the same moments
        assert abs(float(pred.samples[:, 0, t, 0].var() / y_var) - 1) < 0.04, t
        mean = a @ mean + b @ u[t]
        cov = a @ cov @ a.T + torch.diag(torch.tensor([0.01, 0.02], dtype=torch.float64))


def test_mimo_shapes() -> None:
    model = _small(window=3)
    model.fit(_recordings(du=2, dy=3))
    assert model.latent_dim == default_latent_dim(3) == 6
    u = torch.randn(5, 15, 2, dtype=torch.float64)
    y_init = torch.randn(5, 3, 3, dtype=torch.float64)
    pred = model.sample(u, y_init, num_samples=7)
    assert pred.samples.shape == (7, 5, 15, 3)
    assert pred.mean.shape == pred.std.shape == (5, 15, 3)
    assert pred.quantile(torch.tensor([0.05, 0.5, 0.95])).shape == (3, 5, 15, 3)
    single = model.simulate(u[0], y_init[0])
    assert single.mean.shape == single.var.shape == (15, 3)
    assert single.samples is not None and single.noise_var is not None
    assert single.samples.shape == (model.predict_samples, 15, 3)  # noise-free, the mixture's
    torch.testing.assert_close(single.var, single.samples.var(0, unbiased=False) + single.noise_var)
    assert torch.isfinite(pred.samples).all() and (pred.std > 0).all()


def test_same_seed_same_elbo_trace() -> None:
    recordings = _recordings()
    seen: list[dict[str, float]] = []
    first = _small(num_steps=6).fit(recordings, callback=lambda s, m: seen.append(m))
    second = _small(num_steps=6).fit(recordings)
    other = _small(num_steps=6, seed=4).fit(recordings)
    assert first == second
    assert first != other
    assert len(seen) == 6 and {"loss", "elbo", "train_rmse"} <= set(seen[0])


def test_learns_free_response_of_linear_two_state_system() -> None:
    """A damped oscillator (two states, one measured) driven by a random step input."""
    g = torch.Generator().manual_seed(1)
    a = torch.tensor([[0.9, 0.2], [-0.2, 0.9]], dtype=torch.float64)
    b = torch.tensor([0.0, 0.1], dtype=torch.float64)

    def experiment(steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        levels = torch.randn(steps // 20 + 1, generator=g, dtype=torch.float64)
        u = levels.repeat_interleave(20)[:steps, None]
        x = torch.zeros(2, dtype=torch.float64)
        ys = []
        for t in range(steps):
            ys.append(x[0] + 0.02 * torch.randn((), generator=g, dtype=torch.float64))
            x = a @ x + b * u[t, 0]
        y = torch.stack(ys)[:, None]
        return u, y

    train = [experiment(300) for _ in range(2)]
    test_u, test_y = experiment(200)
    scale = train[0][1].std()
    train = [(u, y / scale) for u, y in train]
    test_y = test_y / scale
    model = PRSSM(4, subtrajectory_length=40, num_steps=200, num_samples=10, seed=0)
    model.fit(train)
    pred = model.simulate(test_u, test_y[:4])
    rmse = float(((pred.mean[4:] - test_y[4:]) ** 2).mean().sqrt())
    # predicting the mean scores 1.0; the trained model about 0.13
    assert rmse < 0.25 * float(test_y[4:].std()), rmse


def test_bad_configurations_fail_before_training() -> None:
    recordings = _recordings(dy=3)
    with pytest.raises(ValueError, match="Dx=2 is smaller than the output dimension Dy=3"):
        _small(latent_dim=2).fit(recordings)
    with pytest.raises(ValueError, match="T_sub=50 is longer than every training recording"):
        _small(subtrajectory_length=50).fit(recordings)
    with pytest.raises(ValueError, match="must exceed the recognition window"):
        _small(window=20).fit(recordings)
    with pytest.raises(ValueError, match="Du=2"):
        _small().fit([_recordings()[0], _recordings(du=2)[0]])


def test_refit_derives_the_latent_dimension_again() -> None:
    model = _small()
    model.fit(_recordings(dy=1))
    assert model.latent_dim == 4
    model.fit(_recordings(dy=3))
    assert model.latent_dim == 6 and model.requested_latent_dim is None


def test_stratified_picks_cover_every_stratum_and_are_uniform() -> None:
    g = torch.Generator().manual_seed(0)
    count, batch, draws = 23, 5, 40_000
    picks = torch.stack([stratified_picks(count, batch, g) for _ in range(draws)])
    edges = torch.linspace(0, count, batch + 1)
    assert ((picks >= edges[:-1].floor()) & (picks < edges[1:].ceil())).all()
    frequency = torch.bincount(picks.flatten(), minlength=count).double() / (draws * batch)
    # each window has probability 1/count (strata of 4.6 windows share their edge windows);
    # binomial standard error of a frequency near 1/23 over 200k picks: 4.5e-4
    assert (frequency - 1 / count).abs().max() < 5 * 4.5e-4


def _unconstrained(model: PRSSM) -> dict[str, torch.Tensor]:
    parts = model._parts()
    return {
        f"{i}.{k}": v.detach().clone() for i, m in enumerate(parts) for k, v in m.named_parameters()
    }


def test_the_model_is_the_mean_of_the_last_iterates() -> None:
    """Averaging does not change the path, only what is returned: the mean of the
    (unconstrained) parameters over the last half of the same run without averaging."""
    recordings = _recordings()
    plain = _small(num_steps=6, average_fraction=0.0)
    snapshots: list[dict[str, torch.Tensor]] = []
    plain.fit(recordings, callback=lambda step, metrics: snapshots.append(_unconstrained(plain)))
    averaged = _small(num_steps=6, average_fraction=0.5)
    averaged.fit(recordings)
    final = _unconstrained(averaged)
    assert set(final) == set(snapshots[-1])
    for name, value in final.items():
        expected = torch.stack([s[name] for s in snapshots[3:]]).mean(0)
        torch.testing.assert_close(value, expected, rtol=1e-12, atol=1e-12)
    noise = "0.process_noise_unconstrained"
    assert not torch.equal(final[noise], snapshots[-1][noise])
    with pytest.raises(ValueError, match="average_fraction"):
        PRSSM(2, average_fraction=1.5)


def test_stepping_a_function_draw_by_hand_is_the_rollout_of_that_draw() -> None:
    """:class:`SampledDynamics` steps the same transition as the batched rollout: from the
    same initial state, function draw and noise, the states agree to rounding."""
    model = _small(window=2)
    model.fit(_recordings(du=1, dy=2))
    dynamics = model.draw_dynamics(torch.Generator().manual_seed(5))
    u = torch.linspace(-1, 1, 12, dtype=torch.float64)[:, None]
    y0 = torch.zeros(2, 2, dtype=torch.float64)
    x = dynamics.initial_state(u[:2], y0)
    x1 = x.clone()
    replay = torch.Generator().manual_seed(9)
    dynamics = dataclasses.replace(dynamics, generator=torch.Generator().manual_seed(9))
    states = [x]
    for t in range(11):
        states.append(dynamics.step(states[-1], u[t]))
    dx = x.shape[0]
    eps = torch.stack(
        [torch.randn(1, 1, 1, dx, generator=replay, dtype=torch.float64) for _ in range(11)]
    ).reshape(1, 1, 11, dx)
    transition, _ = model._parts()
    with torch.no_grad():
        whole = transition.rollout(x1[None, None], dynamics.z, eps, u[None], dynamics.chol)[0, 0]
    torch.testing.assert_close(torch.stack(states), whole, rtol=1e-10, atol=1e-12)
    # a measurement is the first Dy states plus the sensor noise
    measured = torch.stack([dynamics.observe(states[-1]) for _ in range(4000)])
    noise_std = transition.obs_noise.detach().sqrt()
    within = float(4 * noise_std.max() / 4000**0.5)  # 4 standard errors of the mean
    torch.testing.assert_close(measured.mean(0), states[-1][:2], rtol=0, atol=within)
    torch.testing.assert_close(measured.std(0), noise_std, rtol=0.05, atol=0)
