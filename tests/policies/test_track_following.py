"""The race car's tracking errors, training targets and model frames."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from policies.pid import PIDController
from policies.plants.base import Rollout, run_episode
from policies.plants.race_track import RaceTrack, TargetTrajectory
from policies.plants.racecar import RaceCar
from policies.track_following import (
    frame_windows,
    in_frame,
    racecar_structure,
    target_errors,
    target_in_frame,
    training_pairs,
)


@pytest.fixture(scope="module")
def track() -> RaceTrack:
    return RaceTrack()


def test_errors_are_lateral_heading_and_speed_in_the_targets_frame(track: RaceTrack) -> None:
    target = track.target(9.0, 1.0, 0.02)  # into the tight hairpin
    goal, error_map = target_errors(target)
    on_target = np.stack([target.x, target.y, target.heading, target.speed], -1)
    np.testing.assert_allclose(goal - np.einsum("hij,hj->hi", error_map, on_target), 0.0,
                               atol=1e-12)  # fmt: skip
    normal = np.stack([-np.sin(target.heading), np.cos(target.heading)], -1)
    tangent = normal[:, ::-1] * [1.0, -1.0]
    for shift, lateral in ((0.3 * normal, -0.3), (0.5 * tangent, 0.0)):
        moved = on_target + np.concatenate([shift, [[0.1, -0.2]] * len(shift)], 1)
        errors = goal - np.einsum("hij,hj->hi", error_map, moved)
        np.testing.assert_allclose(errors, [[lateral, -0.1, 0.2]] * len(shift), atol=1e-12)
    # the same errors in the target's own frame
    local = target_in_frame(target)
    local_goal, local_map = target_errors(local)
    origin = (float(target.x[0]), float(target.y[0]), float(target.heading[0]))
    moved_local = in_frame(moved, origin)
    np.testing.assert_allclose(local_goal - np.einsum("hij,hj->hi", local_map, moved_local),
                               errors, atol=1e-12)  # fmt: skip
    assert local.x[0] == pytest.approx(0.0, abs=1e-12) and local.heading[0] == 0.0


def _hand_tuned_drive(
    car: RaceCar, track: RaceTrack, seconds: float
) -> tuple[TargetTrajectory, Rollout]:
    """``seconds`` of the track's target from its start under a PD on the lateral and
    heading errors and a P on the speed error."""
    target = track.target(0.0, seconds, car.dt)
    goal, error_map = target_errors(target)
    structure = racecar_structure()
    theta = np.zeros(structure.num_parameters)
    theta[[structure.names.index(n) for n in ("Kp_lat", "Kp_head", "Kp_speed")]] = 1.5, 2.0, 1.0
    controller = PIDController(structure, theta, car.dt, (0, 2, 3),
                               goal=lambda t: goal[round(t / car.dt)],
                               error_map=lambda t: error_map[round(t / car.dt)])  # fmt: skip
    return target, run_episode(car, controller, seconds=seconds)


def test_a_hand_tuned_pid_on_these_errors_follows_the_track(track: RaceTrack) -> None:
    """The signs fit the plant: positive steering turns left toward a target on the left,
    positive throttle speeds up. A PD on lateral and heading errors with a P on speed
    follows 6 s of the track's target (the straight and the tight hairpin) without leaving
    the track (measured: 0.50 m at most, the time-bound target running ahead in the hairpin)."""
    car = RaceCar(2, start_offset_std=0.0)
    target, rollout = _hand_tuned_drive(car, track, 6.0)
    _, lateral = track.project(rollout.y[:, 0], rollout.y[:, 1])
    assert not rollout.terminated and np.abs(lateral).max() < track.half_width
    assert np.abs(rollout.y[:, 3] - target.speed).max() < 1.0


def test_training_pairs_start_at_the_origin_of_their_frames(track: RaceTrack) -> None:
    pairs = training_pairs(track, 5, np.random.default_rng(0), seconds=3.0, dt=0.02,
                           sensor_var=np.full(4, 1e-4), history_y=2, history_u=3)  # fmt: skip
    assert pairs.goal.shape == (5, 150, 3) and pairs.error_map.shape == (5, 150, 3, 4)
    assert pairs.y_window.shape == (5, 2, 4) and pairs.u_window.shape == (5, 2, 2)
    np.testing.assert_allclose(pairs.window_var, [[0.0401, 0.0401, 1e-4, 1e-4]] * 5)
    for target, y0 in zip(pairs.targets, pairs.y_window[:, 0], strict=True):
        np.testing.assert_allclose([target.x[0], target.y[0], target.heading[0]], 0.0,
                                   atol=1e-12)  # fmt: skip
        assert y0[3] == target.speed[0] and 3.3 <= y0[3] <= 5.0
    # the car on its target start has no error
    start_errors = pairs.goal[:, 0] - np.einsum("kij,kj->ki", pairs.error_map[:, 0],
                                                pairs.y_window[:, 0])  # fmt: skip
    np.testing.assert_allclose(start_errors, 0.0, atol=1e-12)


def test_rollouts_become_windows_in_their_own_frames(track: RaceTrack) -> None:
    car = RaceCar(3)
    _, rollout = _hand_tuned_drive(car, track, 10.0)
    windows = frame_windows([rollout], seconds=3.0)
    assert len(windows) == (500 - 150) // 75 + 1
    for k, window in enumerate(windows):
        np.testing.assert_allclose(window.y[0, :3], 0.0, atol=1e-12)
        part = rollout.y[75 * k : 75 * k + 150]
        # moves and turns keep distances, heading changes and speeds
        steps, original = np.diff(window.y[:, :2], axis=0), np.diff(part[:, :2], axis=0)
        np.testing.assert_allclose(np.hypot(*steps.T), np.hypot(*original.T), atol=1e-12)
        np.testing.assert_allclose(np.diff(window.y[:, 2]), np.diff(part[:, 2]), atol=1e-12)
        np.testing.assert_array_equal(window.y[:, 3], part[:, 3])
        np.testing.assert_array_equal(window.u, rollout.u[75 * k : 75 * k + 150])
    assert math.isclose(windows[0].t[1], car.dt)


def test_the_structure_has_nine_gains_from_zero() -> None:
    structure = racecar_structure()
    assert structure.num_parameters == 9
    gains = structure.gain_matrix(torch.arange(1.0, 10.0, dtype=torch.float64))
    assert gains.shape == (2, 9) and int((gains != 0).sum()) == 9
