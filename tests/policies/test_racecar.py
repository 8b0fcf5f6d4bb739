"""The race track's geometry and speed profile, and the race car's physics against closed
forms: the kinematic turning circle, the friction circle, the actuator lags, the sensors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policies.plants import make_plant
from policies.plants.base import run_episode
from policies.plants.race_track import HAIRPIN_TRACK, RaceTrack
from policies.plants.racecar import GRAVITY, RaceCar


@pytest.fixture(scope="module")
def track() -> RaceTrack:
    return RaceTrack()


def test_the_track_closes_and_its_profile_cornering_is_at_the_friction_limit(
    track: RaceTrack,
) -> None:
    assert track.length == pytest.approx(14.0 + 6.5 * math.pi, rel=1e-12)
    lateral = track.speed**2 * np.abs(track.curvature)
    assert lateral.max() <= track.lateral_acceleration * (1 + 1e-12)
    # the tight hairpin's apex (mid-arc) is driven at a_lat = 0.95 mu g
    apex = np.argmin(np.abs(track.s - (8.0 + 0.75 * math.pi)))
    assert lateral[apex] == pytest.approx(0.95 * 0.8 * GRAVITY, rel=1e-9)
    # speeding up and braking between samples within the motor's and the brakes' limits
    ds = track.length / len(track.s)
    change = (np.roll(track.speed, -1) ** 2 - track.speed**2) / (2 * ds)
    assert change.max() <= 2.5 + 1e-9 and change.min() >= -4.0 - 1e-9
    with pytest.raises(ValueError, match="do not close"):
        RaceTrack(HAIRPIN_TRACK[:-1])


def test_projection_gives_arc_length_and_signed_lateral_distance(track: RaceTrack) -> None:
    # 0.3 m left of the first straight at 4 m; 0.2 m outside the tight hairpin's apex
    # (its centre at (8, 1.5), radius 1.5: the apex (9.5, 1.5), right of travel outside)
    s, lateral = track.project(np.array([4.0, 9.7]), np.array([0.3, 1.5]))
    np.testing.assert_allclose(s, [4.0, 8.0 + 0.75 * math.pi], atol=0.011)
    np.testing.assert_allclose(lateral, [0.3, -0.2], atol=1e-3)


def test_the_target_trajectory_runs_the_centre_line_at_the_target_speed(
    track: RaceTrack,
) -> None:
    dt = 0.02
    target = track.target(5.0, 3 * track.lap_time(), dt)
    ground_speed = np.hypot(np.diff(target.x), np.diff(target.y)) / dt
    np.testing.assert_allclose(ground_speed, target.speed[:-1], rtol=0.02, atol=0.05)
    # three laps: the heading turns three times, unwrapped
    assert target.heading[-1] - target.heading[0] == pytest.approx(6 * math.pi, abs=0.1)
    assert target.s[-1] - target.s[0] == pytest.approx(3 * track.length, rel=0.002)
    _, lateral = track.project(target.x, target.y)
    assert np.abs(lateral).max() < 0.01


def _hold_speed(car: RaceCar, speed: float, steering: float, steps: int) -> np.ndarray:
    """Drive with a fixed steering angle, throttle holding the speed; true states."""
    states = []
    for _ in range(steps):
        v = float(np.hypot(*car.data.qvel[:2]))
        car.step(np.array([np.clip(2.0 * (speed - v), -1.0, 1.0), steering]))
        states.append(car.state)
    return np.array(states)


def test_slowly_the_car_turns_on_the_kinematic_circle() -> None:
    """At 1 m/s (lateral acceleration 0.05 g) the tires barely slip: radius L / tan(delta),
    within 4 % (measured 3 % less: the front wheels' share of the drive force that overcomes
    the rolling resistance points into the turn)."""
    car = RaceCar(0)
    car.reset(np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]))
    states = _hold_speed(car, 1.0, 0.2, 1500)[500:]
    x, y = states[:, 0], states[:, 1]  # a least-squares circle x^2 + y^2 + a x + b y + c = 0
    (a, b, _), *_ = np.linalg.lstsq(np.stack([x, y, np.ones_like(x)], 1), -(x**2 + y**2),
                                    rcond=None)  # fmt: skip
    radius = np.hypot(x + a / 2, y + b / 2)
    wheelbase = car.front_axle + car.rear_axle
    assert radius.mean() == pytest.approx(wheelbase / math.tan(0.2), rel=0.04)
    assert radius.std() < 0.02


def test_cornering_saturates_at_the_friction_limit() -> None:
    """Faster with more steering, the car's acceleration (over each 20 ms period) rises to
    near mu g and never beyond it and the drag; and every tire force stays inside the
    friction circle."""
    car = RaceCar(0)
    limit = car.friction * GRAVITY
    peaks = []
    for steering in (0.1, 0.2, 0.3):
        car.reset(np.array([0.0, 0.0, 0.0, 4.0, 0.0, 0.0]))
        states = _hold_speed(car, 4.0, steering, 150)
        acceleration = np.hypot(*(np.diff(states[:, 3:5], axis=0) / car.dt).T)
        peaks.append(acceleration.max())
    drag = 0.02 * GRAVITY + 0.05 * 4.0**2 / car.mass
    assert max(peaks) > 0.9 * limit and max(peaks) < limit + drag
    rng = np.random.default_rng(0)
    for _ in range(200):
        car.data.qvel[:] = rng.normal(0.0, [3.0, 3.0, 2.0])
        car.data.qpos[2] = rng.uniform(-math.pi, math.pi)
        throttle, steering = rng.uniform(-1, 1), rng.uniform(-0.5, 0.5)
        fx, fy, _ = car.tire_forces(throttle, steering)
        forward = car.body_velocity()[0]
        rolling = (0.02 * car.mass * GRAVITY + 0.05 * forward**2) * math.tanh(forward / 0.1)
        # the friction ellipse: drive and cornering together within mu m g
        assert math.hypot(fx + rolling, fy) <= car.friction * car.mass * GRAVITY * (1 + 1e-9)


def test_the_actuators_follow_their_lags_and_the_sensors_their_noise() -> None:
    car = make_plant("racecar", seed=3)
    assert isinstance(car, RaceCar)
    car.reset(np.array([0.0, 0.0, 0.0, 2.0, 0.0, 0.0]))
    car.step(np.array([0.6, 0.3]))
    lags = np.array([car.throttle_lag, car.steering_lag])
    np.testing.assert_allclose(car.actuators, [0.6, 0.3] * (1 - np.exp(-car.dt / lags)),
                               rtol=1e-12)  # fmt: skip
    state = np.array([1.0, 2.0, 0.5, 1.0, 0.5, 0.0])
    errors = []
    for _ in range(4000):
        y = car.reset(state)
        errors.append(y - np.array([1.0, 2.0, 0.5, math.hypot(1.0, 0.5)]))
    sd = np.std(errors, axis=0)
    np.testing.assert_allclose(sd, car.noise, rtol=4 * math.sqrt(1 / 8000) + 0.01)


def test_leaving_the_track_area_ends_the_episode_and_seeds_repeat() -> None:
    """Straight on at the first hairpin: the car leaves the track and the episode ends
    once it is 2 m from the centre line."""

    def straight(t: float, y: np.ndarray) -> np.ndarray:
        return np.array([0.2, 0.0])

    rollouts = [run_episode(RaceCar(7), straight) for _ in range(2)]
    assert rollouts[0].terminated and len(rollouts[0].t) < 200
    car = RaceCar(7)
    _, lateral = car.track.project(rollouts[0].y[-1:, 0], rollouts[0].y[-1:, 1])
    assert 1.5 < abs(lateral[0]) < 2.5
    np.testing.assert_array_equal(rollouts[0].y, rollouts[1].y)
