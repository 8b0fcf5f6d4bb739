"""The PILCO-PID loop on a linear plant with known good PD controllers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from policies.pilco_pid import (
    HeldPlant,
    closed_loop_setup,
    default_config,
    optimize_gains,
    run_pilco_pid,
)
from policies.plants import make_plant

CONFIG = default_config("double-integrator", seed=1)


def test_the_loop_stabilizes_a_double_integrator_from_zero_gains() -> None:
    result = run_pilco_pid(make_plant("double-integrator", seed=1), CONFIG)
    assert result.success and len(result.iterations) <= 4
    kp, kd = result.iterations[-1].theta
    # u = Kp e + Kd de/dt with e = -x: x'' + Kd x' + Kp x = 0 is stable for Kp, Kd > 0
    assert kp > 0 and kd > 0
    final = result.iterations[-1].rollout
    assert not final.terminated and np.abs(final.y[-20:, 0]).max() < 0.1  # settled at 0
    assert result.interaction_seconds == sum(r.seconds for r in result.rollouts)
    assert len(result.rollouts) == 4 + len(result.iterations)
    assert result.iterations[-1].predicted_cost < 0.5


def test_a_non_finite_cost_keeps_the_best_finite_gains(monkeypatch: pytest.MonkeyPatch) -> None:
    import policies.pilco_pid as loop

    calls = {"n": 0}
    real = loop.predict

    def flaky(*args: object, **kwargs: object) -> object:
        calls["n"] += 1
        out = real(*args, **kwargs)  # type: ignore[arg-type]
        if calls["n"] > 3:  # the factorization "fails" after three evaluations
            return type(out)(out.y_mean, out.y_var, out.u_mean, out.u_var, out.cost * np.nan)
        return out

    no_iteration = dataclasses.replace(CONFIG, max_iterations=0)  # the random rollouts alone
    rollouts = run_pilco_pid(make_plant("double-integrator", seed=2), no_iteration).rollouts
    assert len(rollouts) == 4
    model = loop.fit_dynamics(rollouts, CONFIG)
    held = HeldPlant(make_plant("double-integrator"), 1)
    setup = closed_loop_setup(model, held, CONFIG)
    start = loop._start(rollouts, CONFIG)
    goal = torch.zeros(50, 1, dtype=torch.float64)
    monkeypatch.setattr(loop, "predict", flaky)
    theta, cost, note = optimize_gains(setup, torch.zeros(2, dtype=torch.float64), start, goal, 20)
    assert note is not None and "not finite" in note
    assert torch.isfinite(theta).all() and np.isfinite(cost)


def test_bayesian_optimization_baseline_counts_its_rollouts() -> None:
    from policies.bo_pid import tune_by_bayesian_optimization

    result = tune_by_bayesian_optimization(make_plant("double-integrator", 1), CONFIG, budget=12)
    assert result.rollouts_to_success is not None and result.rollouts_to_success <= 12
    assert len(result.evaluations) == result.rollouts_to_success
    assert result.evaluations[-1].success and result.evaluations[-1].cost < 0.6
    assert result.interaction_seconds == sum(e.rollout.seconds for e in result.evaluations)


@pytest.mark.mujoco
def test_bayesian_optimization_runs_until_both_budgets_are_spent() -> None:
    from policies.bo_pid import tune_by_bayesian_optimization
    from policies.pilco_pid import default_config

    config = default_config("cartpole-lag", 2)
    plant = make_plant("cartpole-lag", 2)
    result = tune_by_bayesian_optimization(plant, config, budget=2, seconds=5.0, max_rollouts=9)
    count, seconds = len(result.evaluations), result.interaction_seconds
    before = seconds - result.evaluations[-1].rollout.seconds
    # a few gains from the box do not balance the cart-pole: the budgets alone stop it
    assert result.rollouts_to_success is None and count < 9
    assert count >= 2 and seconds >= 5.0
    assert count == 2 or before < 5.0  # the first moment both were spent


@pytest.mark.mujoco
def test_the_held_plant_returns_the_mean_of_its_interval() -> None:
    from policies.plants.cartpole_lag import CartpoleLag

    held, twin = HeldPlant(CartpoleLag(seed=5), 4), CartpoleLag(seed=5)
    start = np.array([0.0, 0.05, 0.0, 0.0])
    held.reset(start), twin.reset(start)
    command = np.array([0.5])
    for _ in range(10):
        y, stop = held.step(command)
        expected = np.mean([twin.step(command)[0] for _ in range(4)], axis=0)
        np.testing.assert_allclose(y, expected, rtol=0, atol=1e-15)
        assert not stop
    # the sensor noise of the mean is half a single sample's (1 mm on the cart at rest)
    still = HeldPlant(CartpoleLag(seed=6), 4)
    samples = []
    for _ in range(300):
        still.reset(np.zeros(4))
        samples.append(still.step(np.zeros(1))[0][0])
    assert np.std(samples) == pytest.approx(0.0005, rel=0.15)


def test_msgp_in_the_loop_replays_each_rollout_under_its_pid_or_keeps_the_gp_narx(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``fit_dynamics(model="msgp")`` hands MSGP each PID rollout with the feedback that
    drove it (the random ones with none), and a diverged MSGP training leaves PILCO-PID's
    GP-NARX of all rollouts, saying so."""
    import policies.pilco_pid as loop
    from sysid.msgp import MSGP

    plant = HeldPlant(make_plant("double-integrator", seed=1), CONFIG.hold)
    rollouts = loop.random_rollouts(plant, CONFIG)
    gains = np.array([2.0, 1.5])
    controller = loop.PIDController(CONFIG.structure, gains, plant.dt, CONFIG.error_index)
    rollouts.append(loop.run_episode(plant, controller))
    feedbacks = [None] * (len(rollouts) - 1) + [
        loop.rollout_feedback(gains, CONFIG, plant.dt, 1, plant.command_limit)
    ]
    seen: dict[str, object] = {}

    def diverging(self: MSGP, recordings: list, *, policies: list, callback: object = None) -> None:
        seen["policies"] = policies
        raise FloatingPointError("MSGP training diverged at step 3")

    monkeypatch.setattr(MSGP, "fit", diverging)
    model = loop.fit_dynamics(rollouts, CONFIG, feedbacks, "msgp")
    handed = seen["policies"]
    assert isinstance(handed, list) and len(handed) == len(feedbacks)  # all long enough here
    assert all(a is b for a, b in zip(handed, feedbacks, strict=True))
    assert model.target == "change" and model.fit_note is not None
    assert "MSGP training failed (MSGP training diverged at step 3); gp-narx kept" in model.fit_note
    reference = loop.fit_dynamics(rollouts, CONFIG)  # the same GP-NARX, trained on all
    assert model.posterior is not None and reference.posterior is not None
    torch.testing.assert_close(model.posterior.beta, reference.posterior.beta)
    with pytest.raises(ValueError, match="unknown dynamics model 'arx'"):
        loop.fit_dynamics(rollouts, CONFIG, feedbacks, "arx")
