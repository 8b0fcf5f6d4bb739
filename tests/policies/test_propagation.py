"""The closed-loop moment propagation agrees with a simulation of the same loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from policies.pid import GainSchedule, cartpole_structure
from policies.propagation import ClosedLoopSetup, predict
from sysid.gp import SparseGP
from sysid.narx import GPNARX, gp_step
from sysid.simulate import regressors

F64 = torch.float64


def _fitted_posterior(seed: int) -> tuple[torch.Tensor, object]:
    """A GP on a smooth 2-output, 1-input difference map with history L_y = 2, L_u = 2."""
    rng = np.random.default_rng(seed)
    u = torch.as_tensor(rng.standard_normal((150, 1)))
    y = torch.zeros(150, 2, dtype=F64)
    for t in range(1, 150):
        y[t, 0] = 0.9 * y[t - 1, 0] + 0.1 * torch.tanh(u[t - 1, 0])
        y[t, 1] = 0.8 * y[t - 1, 1] - 0.05 * y[t - 1, 0] + 0.05 * u[t - 1, 0]
    x, target = regressors(u, y, 2, 2)
    delta = target - x[:, :2]
    gp = SparseGP(x[:40].clone(), 2, noise=1e-4, lengthscale=2.0)
    gp.fit(x, delta, num_steps=30)
    with torch.no_grad():
        return torch.full((2,), 1e-10, dtype=F64), gp.posterior(x, delta)


def _setup(noise: torch.Tensor, posterior: object) -> ClosedLoopSetup:
    return ClosedLoopSetup(
        step=gp_step(posterior, torch.eye(2, 6, dtype=F64)),  # type: ignore[arg-type]
        noise=noise,
        history_y=2,
        history_u=2,
        structure=cartpole_structure(),
        error_index=(0, 1),
        dt=0.04,
        limit=torch.tensor([3.0], dtype=F64),
        error_weight=torch.diag(torch.tensor([1 / 0.2**2, 1 / 0.02**2], dtype=F64)),
        command_weight=torch.tensor([[1 / 0.4**2]], dtype=F64),
    )


def test_without_uncertainty_the_moments_follow_the_deterministic_loop() -> None:
    noise, posterior = _fitted_posterior(0)
    setup = _setup(noise, posterior)
    theta = torch.tensor([0.5, 0.2, 0.05, -1.0, -0.02], dtype=F64)
    y_window = torch.tensor([[0.1, -0.05], [0.08, -0.04]], dtype=F64)
    u_window = torch.tensor([[0.3]], dtype=F64)
    goal = torch.tensor([[0.2, 0.0]], dtype=F64).repeat(30, 1)
    out = predict(setup, theta, y_window, u_window, goal, window_var=torch.zeros(2, dtype=F64))

    # the same loop by hand: PID (eq. 32), the clip, y_{t+1} = y_t + GP mean
    k = setup.structure.gain_matrix(theta)
    ys, us = [y_window[1], y_window[0]], [u_window[0]]
    previous, integral = goal[0] - ys[-1], torch.zeros(2, dtype=F64)
    for t in range(30):
        e = goal[t] - ys[-1]
        integral = integral + 0.04 * e
        u = k @ torch.cat([e, integral, (e - previous) / 0.04])
        u = u.clamp(-3.0, 3.0)
        previous = e
        x = torch.cat([ys[-1], ys[-2], u, us[-1]])[None]
        with torch.no_grad():
            delta, _ = posterior.predict(x)  # type: ignore[attr-defined]
        ys.append(ys[-1] + delta[0])
        us.append(u)
    np.testing.assert_allclose(out.y_mean[1:].detach(), torch.stack(ys[2:]), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(out.u_mean.detach(), torch.stack(us[1:]), rtol=1e-6, atol=1e-9)
    assert torch.all(out.y_var < 1e-6)


def test_gradients_flow_to_the_gains_and_the_cost_is_a_probability() -> None:
    _, posterior = _fitted_posterior(1)
    setup = _setup(torch.full((2,), 1e-4, dtype=F64), posterior)
    theta = torch.zeros(5, dtype=F64, requires_grad=True)
    y_window = torch.tensor([[0.05, 0.02], [0.05, 0.02]], dtype=F64)
    out = predict(
        setup, theta, y_window, torch.zeros(1, 1, dtype=F64), torch.zeros(20, 2, dtype=F64)
    )
    total = out.cost.sum()
    total.backward()
    assert theta.grad is not None and torch.isfinite(theta.grad).all()
    assert theta.grad.abs().sum() > 0
    assert torch.all((out.cost >= 0) & (out.cost <= 1))
    assert torch.all(out.y_var[1:] > 0)


def test_wrong_windows_are_refused() -> None:
    noise, posterior = _fitted_posterior(0)
    with pytest.raises(ValueError, match="do not fit"):
        predict(
            _setup(noise, posterior), torch.zeros(5, dtype=F64), torch.zeros(3, 2, dtype=F64),
            torch.zeros(1, 1, dtype=F64), torch.zeros(5, 2, dtype=F64),
        )  # fmt: skip


def test_a_diverging_prediction_costs_one_instead_of_nan() -> None:
    _, posterior = _fitted_posterior(0)
    setup = _setup(torch.full((2,), 1e-4, dtype=F64), posterior)
    growth = torch.zeros(2, 6, dtype=F64)
    growth[:, :2] = 0.5 * torch.eye(2, dtype=F64)  # y_{t+1} = 1.5 y_t + ...: unstable
    step = gp_step(posterior, torch.eye(2, 6, dtype=F64) + growth)  # type: ignore[arg-type]
    unstable = dataclasses.replace(setup, step=step)
    theta = torch.zeros(5, dtype=F64, requires_grad=True)
    y_window = torch.zeros(2, 2, dtype=F64)
    out = predict(unstable, theta, y_window, torch.zeros(1, 1, dtype=F64),
                  torch.zeros(400, 2, dtype=F64), max_var=1.0)  # fmt: skip
    assert torch.isfinite(out.cost).all() and float(out.cost[-1]) == 1.0
    assert torch.isinf(out.y_mean[-1]).all()  # reported lost, not NaN
    out.cost.sum().backward()
    assert theta.grad is not None and torch.isfinite(theta.grad).all()


def test_a_covariance_left_indefinite_costs_one_from_there() -> None:
    """Rounding in a long prediction can leave a step's covariance indefinite, where the
    expected cost's determinant is negative (NaN); found on cartpole-latent, where the
    policy search then stopped at once ("expected cost is not finite"). Here the model's
    covariance is pushed indefinite after 10 steps: the cost is 1 from there and its
    gradient finite."""
    noise, posterior = _fitted_posterior(0)
    setup = _setup(noise, posterior)
    calls = 0

    def indefinite_after_ten(mean: torch.Tensor, cov: torch.Tensor):  # type: ignore[no-untyped-def]
        nonlocal calls
        calls += 1
        out_mean, out_cov, gain = setup.step(mean, cov)
        if calls > 10:  # the cart position's variance negative: one negative eigenvalue
            out_cov = out_cov - 10.0 * torch.diag(torch.tensor([1.0, 0.0], dtype=F64))
        return out_mean, out_cov, gain

    broken = dataclasses.replace(setup, step=indefinite_after_ten)
    theta = torch.zeros(5, dtype=F64, requires_grad=True)
    out = predict(broken, theta, torch.zeros(2, 2, dtype=F64), torch.zeros(1, 1, dtype=F64),
                  torch.zeros(30, 2, dtype=F64))  # fmt: skip
    assert torch.isfinite(out.cost).all()
    assert (out.cost[10:] == 1.0).all() and (out.cost[:10] < 1e-3).all()
    out.cost.sum().backward()
    assert theta.grad is not None and torch.isfinite(theta.grad).all()


def _pairs() -> tuple[torch.Tensor, ...]:
    """Three pairs of a start and a goal trajectory over 60 steps: a sine on the first
    output, a fixed goal, and a start so wide that the loop is lost after two steps."""
    t = torch.arange(60, dtype=F64) * 0.04
    sine = torch.stack([0.3 * torch.sin(2 * t), torch.zeros(60, dtype=F64)], 1)
    goal = torch.stack([sine, torch.full((60, 2), 0.1, dtype=F64), sine])
    y_window = torch.tensor([[[0.1, -0.05]] * 2, [[0.0, 0.02]] * 2, [[0.1, -0.05]] * 2],
                            dtype=F64)  # fmt: skip
    u_window = torch.tensor([[[0.3]], [[0.0]], [[0.3]]], dtype=F64)
    var = torch.tensor([[1e-3, 1e-3], [1e-4, 2e-4], [0.1, 0.1]], dtype=F64)
    return y_window, u_window, goal, var


def test_pairs_propagate_together_as_each_alone() -> None:
    """Eqs. 51-54: K pairs of a start and a time-varying goal in one batched propagation.
    Each pair's moments and cost equal the pair's alone, and the gradient of the summed
    cost the sum of their gradients, also beside a pair that is lost. Equal to rounding:
    batched and single products can take different BLAS kernels, and the window covariance
    (every lag one draw, singular) amplifies their last bits to about 1e-8 relative
    (measured: 9e-11 absolute); a pair that leaked into another would be off by far more."""
    _, posterior = _fitted_posterior(0)
    setup = _setup(torch.full((2,), 1e-4, dtype=F64), posterior)
    gains = torch.tensor([1.5, 0.5, 0.15, -4.0, -0.4], dtype=F64)
    pairs = _pairs()
    theta = gains.clone().requires_grad_(True)
    together = predict(setup, theta, *pairs, max_var=1.0)
    together.cost.sum().backward()
    assert together.cost.shape == (3, 60) and together.y_mean.shape == (3, 61, 2)
    assert torch.isinf(together.y_mean[2, 3:]).all() and (together.cost[2, 2:] == 1.0).all()
    assert torch.isfinite(together.y_mean[:2]).all()
    gradient = torch.zeros(5, dtype=F64)
    for k in range(3):
        alone_theta = gains.clone().requires_grad_(True)
        alone = predict(setup, alone_theta, *(p[k] for p in pairs), max_var=1.0)
        alone.cost.sum().backward()
        gradient += alone_theta.grad  # type: ignore[operator]
        for field in ("y_mean", "y_var", "u_mean", "u_var", "cost"):
            np.testing.assert_allclose(
                getattr(together, field)[k].detach(), getattr(alone, field).detach(),
                rtol=1e-6, atol=1e-12,
            )  # fmt: skip
    assert theta.grad is not None and torch.isfinite(theta.grad).all()
    np.testing.assert_allclose(theta.grad, gradient, rtol=1e-6, atol=1e-12)


def test_k_identical_pairs_cost_k_times_one() -> None:
    """To rounding, as above (measured: 1e-9 relative)."""
    _, posterior = _fitted_posterior(1)
    setup = _setup(torch.full((2,), 1e-4, dtype=F64), posterior)
    theta = torch.tensor([0.5, 0.2, 0.05, -1.0, -0.02], dtype=F64)
    one = tuple(p[0] for p in _pairs())
    single = predict(setup, theta, *one).cost.sum()
    four = predict(setup, theta, *(p.expand(4, *p.shape) for p in one)).cost.sum()
    assert float(four) == pytest.approx(4 * float(single), rel=1e-7)


# --- against Monte Carlo rollouts of a learned cartpole-lag model under a fixed controller ---

GAINS = torch.tensor([-1.5, 0.0, -0.4, -21.0, -2.5], dtype=F64)  # near the benchmark's


@pytest.fixture(scope="module")
def cartpole_model() -> tuple[ClosedLoopSetup, tuple[torch.Tensor, ...], GPNARX]:
    """A GP-NARX fitted, as PILCO-PID fits it, on four white-noise rollouts of the plant."""
    from policies.pilco_pid import (
        HeldPlant,
        _start,
        closed_loop_setup,
        default_config,
        fit_dynamics,
    )
    from policies.plants import make_plant
    from policies.plants.base import run_episode

    config = dataclasses.replace(default_config("cartpole-lag", seed=3), num_inducing=50,
                                 gp_steps=40)  # fmt: skip
    held = HeldPlant(make_plant("cartpole-lag", seed=3), config.hold)
    rng = np.random.default_rng(3)
    rollouts = [run_episode(held, lambda t, y: rng.normal(0.0, 1.0, 1)) for _ in range(4)]
    model = fit_dynamics(rollouts, config)
    return closed_loop_setup(model, held, config), _start(rollouts, config), model


def _monte_carlo(
    setup: ClosedLoopSetup, model: GPNARX, theta: torch.Tensor, start: tuple[torch.Tensor, ...],
    goal: torch.Tensor, samples: int, seed: int, error_map: torch.Tensor | None = None,
    schedule: GainSchedule | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The loop the plant runs, on the learned model: one start draw ``y_0`` seen by every
    lag, the PID of eq. 32 with ``e_{-1} = e_0`` (errors ``g_t - P_t y_t`` with an
    ``error_map`` ``(H, De, Dy)``; with a ``schedule`` each draw's gains
    ``K_0 + sigma(y_t) K_1``), the plant's clip, and each step's
    ``y_t + W r + b + f(r)`` with ``f(r)`` drawn from the GP's predictive, plus sensor noise.

    Returns:
        Outputs ``(N, H + 1, Dy)`` and commands ``(N, H, Du)``.
    """
    g = torch.Generator().manual_seed(seed)
    y_window, u_window, var = start
    ly, dy = y_window.shape
    index = list(setup.error_index)
    y0 = y_window[0] + var.sqrt() * torch.randn(samples, dy, generator=g, dtype=F64)
    ys = [y0] * ly  # newest last
    us = [u_window[k].expand(samples, -1) for k in reversed(range(u_window.shape[0]))]
    count = setup.structure.num_parameters
    gains = setup.structure.gain_matrix(theta[:count])
    slope = None if schedule is None else setup.structure.gain_matrix(theta[count:])
    linear, bias = model.output_map()
    assert linear is not None and bias is not None

    def measured(y: torch.Tensor, t: int) -> torch.Tensor:
        return y[:, index] if error_map is None else y @ error_map[t].T

    previous, integral = goal[0] - measured(y0, 0), torch.zeros(samples, len(index), dtype=F64)
    commands = []
    for t in range(goal.shape[0]):
        error = goal[t] - measured(ys[-1], t)
        integral = integral + setup.dt * error
        pid = torch.cat([error, integral, (error - previous) / setup.dt], 1)
        previous = error
        u = pid @ gains.T
        if schedule is not None and slope is not None:
            sigma = (ys[-1][:, schedule.output] - schedule.reference) / schedule.scale
            u = u + sigma[:, None] * (pid @ slope.T)
        u = torch.minimum(torch.maximum(u, -setup.limit), setup.limit)
        commands.append(u)
        us.append(u)
        r = torch.cat(ys[::-1][:ly] + us[::-1][: setup.history_u], 1)
        f_mean, f_var = model.posterior.predict(r)  # type: ignore[union-attr]
        draw = f_mean + f_var.sqrt() * torch.randn(samples, dy, generator=g, dtype=F64)
        y_next = r @ linear.T + bias + draw
        ys.append(y_next + setup.noise.sqrt() * torch.randn(samples, dy, generator=g, dtype=F64))
    return torch.stack(ys[ly - 1 :], 1), torch.stack(commands, 1)


def _standard_errors(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Standard errors of the sample mean and the sample variance along dim 0."""
    n = x.shape[0]
    centred = x - x.mean(0)
    fourth = (centred**4).mean(0)
    return x.std(0) / n**0.5, ((fourth - x.var(0) ** 2) / n).sqrt()


def test_the_first_command_and_step_are_exact(cartpole_model) -> None:  # type: ignore[no-untyped-def]
    """The first command is linear in the start draw (no derivative kick: e_{-1} = e_0 moves
    with y_0) and the first GP step is moment matched exactly, so both agree with Monte Carlo
    to its sampling error. With e_{-1} fixed at its mean the first command's variance came
    out about 10 times too large, and with independent lags the first step's was wrong too
    (both checked to fail)."""
    setup, start, model = cartpole_model
    goal = torch.zeros(1, 2, dtype=F64)
    out = predict(setup, GAINS, start[0], start[1], goal, start[2])
    y, u = _monte_carlo(setup, model, GAINS, start, goal, 200_000, seed=0)
    for sample, mean, var in ((u[:, 0], out.u_mean[0], out.u_var[0]),
                              (y[:, 1], out.y_mean[1], out.y_var[1])):  # fmt: skip
        se_mean, se_var = _standard_errors(sample)
        assert torch.all((sample.mean(0) - mean).abs() < 4 * se_mean)
        assert torch.all((sample.var(0) - var).abs() < 4 * se_var)


def test_a_clipped_first_command_is_exact(cartpole_model) -> None:  # type: ignore[no-untyped-def]
    """Three times the gains from a start four times as wide: the plant's clip at 3 m/s^2
    bites on over half of the draws, and the first command's moments are still those of the
    clipped Gaussian."""
    setup, (y_window, u_window, var), model = cartpole_model
    start = (y_window, u_window, 16 * var)
    goal = torch.zeros(1, 2, dtype=F64)
    out = predict(setup, 3 * GAINS, start[0], start[1], goal, start[2])
    _, u = _monte_carlo(setup, model, 3 * GAINS, start, goal, 200_000, seed=1)
    assert float((u.abs() >= 3.0 - 1e-9).double().mean()) > 0.5
    se_mean, se_var = _standard_errors(u[:, 0])
    assert torch.all((u[:, 0].mean(0) - out.u_mean[0]).abs() < 4 * se_mean)
    assert torch.all((u[:, 0].var(0) - out.u_var[0]).abs() < 4 * se_var)


@pytest.mark.parametrize(
    ("scale", "mean_tolerance", "sd_tolerance"), [(1.0, 0.05, 0.15), (3.0, 0.2, 0.6)]
)
def test_the_closed_loop_follows_monte_carlo_over_ten_steps(  # type: ignore[no-untyped-def]
    cartpole_model, scale: float, mean_tolerance: float, sd_tolerance: float
) -> None:
    """Beyond the first step moment matching is an approximation. Over 10 steps (0.4 s) under
    gains near the benchmark's, the means agree within 0.05 predicted standard deviations and
    the standard deviations within 15 % (measured: 0.009 and 9 %). With three times the gains
    the clip bites on a third of the commands, the loop is far from Gaussian, and the spread
    is underestimated (measured: means within 0.12 sd, Monte Carlo sd up to 1.44 times the
    predicted)."""
    setup, start, model = cartpole_model
    goal = torch.zeros(10, 2, dtype=F64)
    out = predict(setup, scale * GAINS, start[0], start[1], goal, start[2])
    y, _ = _monte_carlo(setup, model, scale * GAINS, start, goal, 50_000, seed=2)
    sd = out.y_var.sqrt()
    error = (y.mean(0) - out.y_mean).abs()
    assert torch.all(error < mean_tolerance * sd + 4 * y.std(0) / 50_000**0.5)
    ratio = y[:, 1:].std(0) / sd[1:]
    assert torch.all((ratio - 1).abs() < sd_tolerance)


def test_a_time_varying_goal_follows_monte_carlo(cartpole_model) -> None:  # type: ignore[no-untyped-def]
    """The goal enters the augmented state per step (eqs. 33-40): a cart goal that moves
    as a 0.2 m sine at 1 Hz over 10 steps, and a start offset from it; the moments agree with
    Monte Carlo rollouts of the learned model under the same PID within the tolerances of the
    fixed-goal test (the command's means within 0.05 sd, its sd within 15 %), and the
    predicted commands differ from the fixed goal's by over 20 times that tolerance (so the
    goal's path through the loop is what is checked)."""
    setup, start, model = cartpole_model
    t = torch.arange(10, dtype=F64) * setup.dt
    goal = torch.stack([0.2 * torch.sin(2 * torch.pi * t), torch.zeros(10, dtype=F64)], 1)
    out = predict(setup, GAINS, start[0], start[1], goal, start[2])
    y, u = _monte_carlo(setup, model, GAINS, start, goal, 50_000, seed=3)
    for sample, mean, var in ((y, out.y_mean, out.y_var), (u, out.u_mean, out.u_var)):
        sd = var.sqrt()
        error = (sample.mean(0) - mean).abs()
        assert torch.all(error < 0.05 * sd + 4 * sample.std(0) / 50_000**0.5)
        ratio = sample[:, 1:].std(0) / sd[1:]
        assert torch.all((ratio - 1).abs() < 0.15)
    fixed = predict(setup, GAINS, start[0], start[1], torch.zeros_like(goal), start[2])
    assert float((fixed.u_mean - out.u_mean).abs().max()) > float(out.u_var.sqrt().max())


def _turning_frame(steps: int, turn: float) -> torch.Tensor:
    """Errors in a frame that turns by ``turn`` rad over the steps, ``(H, 2, 2)``."""
    angle = torch.linspace(0.0, turn, steps, dtype=F64)
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)


def test_an_error_map_of_the_selection_is_the_default() -> None:
    _, posterior = _fitted_posterior(0)
    setup = _setup(torch.full((2,), 1e-4, dtype=F64), posterior)
    theta = torch.tensor([1.5, 0.5, 0.15, -4.0, -0.4], dtype=F64)
    pairs = _pairs()
    default = predict(setup, theta, *pairs, max_var=1.0)
    selection = torch.eye(2, dtype=F64).expand(3, 60, 2, 2)
    mapped = predict(setup, theta, *pairs, max_var=1.0, error_map=selection)
    for field in ("y_mean", "y_var", "u_mean", "u_var", "cost"):  # to rounding (1.5e-7)
        torch.testing.assert_close(getattr(mapped, field), getattr(default, field), rtol=1e-6,
                                   atol=1e-12)  # fmt: skip
    with pytest.raises(ValueError, match="error map"):
        predict(setup, theta, *pairs, error_map=selection[:, :10])


def _agrees(y: torch.Tensor, u: torch.Tensor, out, mean_tolerance: float,  # type: ignore[no-untyped-def]
            sd_tolerance: float) -> bool:  # fmt: skip
    """Whether Monte Carlo outputs ``y`` and commands ``u`` agree with the prediction ``out``:
    means within ``mean_tolerance`` predicted sd (beyond 4 standard errors), sd within
    ``sd_tolerance`` of the predicted, at every step after the start."""
    for sample, mean, var in ((y, out.y_mean, out.y_var), (u, out.u_mean, out.u_var)):
        sd = var.sqrt()
        error = (sample.mean(0) - mean).abs()
        ratio = sample[:, 1:].std(0) / sd[1:]
        if not (torch.all(error < mean_tolerance * sd + 4 * sample.std(0) / len(sample) ** 0.5)
                and torch.all((ratio - 1).abs() < sd_tolerance)):  # fmt: skip
            return False
    return True


def test_errors_in_a_turning_frame_follow_monte_carlo(cartpole_model) -> None:  # type: ignore[no-untyped-def]
    """The errors of a frame that turns with the goal (``e_t = g_t - P_t y_t``, the race
    car's lateral and heading errors) enter the loop per step: under a frame turning by 1
    rad over 10 steps the moments agree with Monte Carlo within the fixed-frame tolerances,
    and the fixed frame's prediction does not."""
    setup, start, model = cartpole_model
    goal = torch.zeros(10, 2, dtype=F64)
    goal[:, 0] = 0.1
    frame = _turning_frame(10, 1.0)
    y, u = _monte_carlo(setup, model, GAINS, start, goal, 50_000, seed=4, error_map=frame)
    framed = predict(setup, GAINS, start[0], start[1], goal, start[2], error_map=frame)
    assert _agrees(y, u, framed, 0.05, 0.15)
    assert not _agrees(y, u, predict(setup, GAINS, start[0], start[1], goal, start[2]), 0.05, 0.15)


# --- gain-scheduled PID (eq. 57): gains affine in the measured pole angle ---


def _scheduled(setup: ClosedLoopSetup, start: tuple[torch.Tensor, ...]) -> ClosedLoopSetup:
    """Gains that scale with the pole angle, ``sigma`` one start standard deviation per unit
    (at the start ``sigma ~ N(0.17, 1)``: the command is far from Gaussian)."""
    spread = float(start[2][1].sqrt())
    return dataclasses.replace(setup, schedule=GainSchedule(1, 0.0, spread))


def test_a_schedule_without_slope_is_the_static_pid(cartpole_model) -> None:  # type: ignore[no-untyped-def]
    setup, start, _ = cartpole_model
    goal = torch.zeros(10, 2, dtype=F64)
    static = predict(setup, GAINS, start[0], start[1], goal, start[2])
    flat = torch.cat([GAINS, torch.zeros_like(GAINS)])
    scheduled = predict(_scheduled(setup, start), flat, start[0], start[1], goal, start[2])
    for field in ("y_mean", "y_var", "u_mean", "u_var", "cost"):
        torch.testing.assert_close(getattr(scheduled, field), getattr(static, field),
                                   rtol=1e-12, atol=1e-15)  # fmt: skip
    with pytest.raises(ValueError, match="scheduled gains"):
        predict(_scheduled(setup, start), GAINS, start[0], start[1], goal, start[2])


def test_a_scheduled_first_command_is_exact(cartpole_model) -> None:  # type: ignore[no-untyped-def]
    """The first command ``(K_0 + sigma K_1) z`` is a quadratic form of the Gaussian start:
    its mean and variance are exact (Isserlis), and agree with 200,000 draws to their
    sampling error, with a slope of half the gains that widens the command's sd by a third.
    Without the plant's clip: the product's tails are heavier than a Gaussian's,
    so at 3 m/s^2 0.5 % of the draws clip where the Gaussian of these moments would clip
    1e-5, and the clipped variance is 5 % below the prediction (measured)."""
    setup, start, model = cartpole_model
    scheduled = dataclasses.replace(_scheduled(setup, start),
                                    limit=torch.tensor([1e6], dtype=F64))  # fmt: skip
    goal = torch.zeros(1, 2, dtype=F64)
    theta = torch.cat([GAINS, 0.5 * GAINS])
    out = predict(scheduled, theta, start[0], start[1], goal, start[2])
    _, u = _monte_carlo(scheduled, model, theta, start, goal, 200_000, seed=5,
                        schedule=scheduled.schedule)  # fmt: skip
    se_mean, se_var = _standard_errors(u[:, 0])
    assert torch.all((u[:, 0].mean(0) - out.u_mean[0]).abs() < 4 * se_mean)
    assert torch.all((u[:, 0].var(0) - out.u_var[0]).abs() < 4 * se_var)
    static = predict(setup, GAINS, start[0], start[1], goal, start[2])
    assert float(out.u_var[0, 0]) > 1.2 * float(static.u_var[0, 0])


def test_a_scheduled_loop_follows_monte_carlo_over_ten_steps(cartpole_model) -> None:  # type: ignore[no-untyped-def]
    """After the first command the loop carries it as a Gaussian with its exact moments (the
    one approximation the schedule adds). Gains ``K_0 + sigma K_0 / 2`` with ``sigma`` near
    1 (the angle 10 start sd above the reference, 10 sd per unit, as a race car's speed sits
    in its schedule's range): over 10 steps the predicted means are within 0.2 sd of Monte
    Carlo and the sd within 35 % (measured: 0.13 and 28 %; the static PID with the mean
    gains ``1.5 K_0``, whose loop moment matching predicts less well than ``K_0``'s: 0.37 and
    37 %). A schedule whose variable is itself spread widely (``sigma ~ N(0.17, 1)`` on the
    controlled angle) makes the command's tails heavy and the fit poor (measured: sd 1.7
    times the predicted at step 10); the static ``K_0``'s prediction fails here by far."""
    setup, start, model = cartpole_model
    spread = float(start[2][1].sqrt())
    scheduled = dataclasses.replace(
        setup, schedule=GainSchedule(1, -10 * spread, 10 * spread)
    )  # fmt: skip
    goal = torch.zeros(10, 2, dtype=F64)
    theta = torch.cat([GAINS, 0.5 * GAINS])
    y, u = _monte_carlo(scheduled, model, theta, start, goal, 50_000, seed=6,
                        schedule=scheduled.schedule)  # fmt: skip
    assert _agrees(y, u, predict(scheduled, theta, start[0], start[1], goal, start[2]), 0.2, 0.35)
    assert not _agrees(y, u, predict(setup, GAINS, start[0], start[1], goal, start[2]), 0.2, 0.35)
