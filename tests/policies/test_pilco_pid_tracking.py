"""PILCO-PID's tracking loop on the race car: the lap test and the loop's bookkeeping."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from policies.pilco_pid import HeldPlant
from policies.pilco_pid_tracking import (
    TrackingConfig,
    drive_cost,
    follow,
    lap_test,
    predicted_paths,
    run_tracking,
    tune_tracking_by_bayesian_optimization,
)
from policies.plants.racecar import RaceCar

LEARNED = np.array([0.573, 0.024, 0.053, 1.443, 0.074, 1.299, 0.12, -0.13, 1.088])
"""Gains :func:`run_tracking` found from zero with the defaults on seed 1 in its sixth
iteration (2026-12-17), rounded to 3 digits."""


def test_zero_gains_leave_the_track_at_the_first_hairpin() -> None:
    test, _ = lap_test(np.zeros(9), TrackingConfig(), seed=5)
    assert test.terminated and test.completed == 0 and test.laps < 0.5
    assert test.seconds_off_track > 0 and test.lap_time is None


def test_learned_gains_drive_three_laps_on_the_track() -> None:
    """The controller of a short learning run completes the acceptance's 3 laps without
    leaving the track, at the target's lap time (measured on seed 11: lateral RMS 0.17 m,
    largest 0.54 m, lap time 8.26 s against the target's 8.21; on seed 12 none off the track
    either, on seed 13 0.4 s: the start offset is random)."""
    config = TrackingConfig()
    test, _ = lap_test(LEARNED, config, seed=11)
    lap = RaceCar(11).track.lap_time()
    assert test.completed == 3 and not test.terminated and test.seconds_off_track == 0.0
    assert test.lateral_rms < 0.25 and test.lateral_max < 0.6
    assert test.lap_time == pytest.approx(lap, rel=0.05)


def test_a_drive_that_stops_early_costs_one_per_missing_step() -> None:
    config = TrackingConfig()
    car = RaceCar(5)
    plant = HeldPlant(car, config.hold)
    target = car.track.target(0.0, 10.0, plant.dt)
    rollout = follow(plant, config.structure, np.zeros(9), target)
    n, total = len(rollout.t), len(target.t)
    assert rollout.terminated and n < total
    cost = drive_cost(rollout, target, config)
    assert (total - n) / total < cost <= 1.0
    good = follow(plant, config.structure, LEARNED, target)
    assert not good.terminated and drive_cost(good, target, config) < cost


def test_the_loop_records_each_iteration_and_its_data() -> None:
    """Two iterations on a tiny budget: the bookkeeping, not the learning."""
    config = dataclasses.replace(
        TrackingConfig(seed=3), pairs=2, horizon_seconds=1.0, drive_seconds=2.0,
        random_rollouts=2, max_iterations=2, num_inducing=20, gp_steps=5, policy_steps=2,
    )  # fmt: skip
    seen: list[int] = []
    result = run_tracking(RaceCar(3), config, callback=lambda k, it: seen.append(k))
    assert seen == [0, 1] and len(result.rollouts) == 2 + 2
    for iteration in result.iterations:
        assert np.isfinite(iteration.theta).all() and 0.0 <= iteration.predicted_cost <= 1.0
        assert 0.0 <= iteration.experienced_cost <= 1.0 and iteration.rollout.seconds <= 2.0
    assert result.best.experienced_cost == min(i.experienced_cost for i in result.iterations)
    assert math.isclose(result.interaction_seconds, sum(r.seconds for r in result.rollouts))
    # Fig. 19's prediction: each target in its own frame, from the origin, 0.2 m offsets
    paths = predicted_paths(result.iterations[-1], RaceCar(3), config, count=3, seed=1)
    assert paths.mean_x.shape == paths.target_x.shape == (3, round(1.0 / 0.04))
    assert np.all(paths.target_x[:, 0] == 0.0) and np.all(paths.mean_y[:, 0] == 0.0)
    np.testing.assert_allclose(paths.std_x[:, 0], 0.2, rtol=1e-3)


def test_the_scheduled_loop_learns_twice_the_gains_from_zero() -> None:
    """The speed-scheduled PID: 18 parameters from zero, the first 9 the gains at the
    schedule's reference speed; two tiny iterations for the bookkeeping."""
    config = dataclasses.replace(
        TrackingConfig(seed=3, scheduled=True), pairs=2, horizon_seconds=1.0,
        drive_seconds=2.0, random_rollouts=2, max_iterations=2, num_inducing=20, gp_steps=5,
        policy_steps=2,
    )  # fmt: skip
    schedule = config.schedule(RaceCar(3).track)
    assert schedule is not None and schedule.output == 3
    assert 3.0 < schedule.reference - schedule.scale < schedule.reference + schedule.scale <= 5.0
    result = run_tracking(RaceCar(3), config)
    for iteration in result.iterations:
        assert len(iteration.theta) == 18 and np.isfinite(iteration.theta).all()
        assert 0.0 <= iteration.predicted_cost <= 1.0
    test, _ = lap_test(np.array(result.best.theta), config, seed=4)
    assert 0.0 <= test.laps <= 3.0


def test_bayesian_optimization_spends_the_interaction_time_it_is_given() -> None:
    """The baseline drives candidates until its drives have used the budget (one drive may
    end it past it), never stopping on a drive's success: the lap test judges."""
    config = dataclasses.replace(TrackingConfig(seed=2), drive_seconds=2.0, random_rollouts=3)
    bo = tune_tracking_by_bayesian_optimization(RaceCar(2), config, seconds=9.0)
    seconds = [e.rollout.seconds for e in bo.evaluations]
    assert sum(seconds) >= 9.0 and sum(seconds[:-1]) < 9.0
    assert len(bo.evaluations) >= 5  # past the 3 Sobol points: the GP's candidates
    assert all(len(e.theta) == 9 and 0.0 <= e.cost <= 1.0 for e in bo.evaluations)
