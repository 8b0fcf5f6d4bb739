"""The MuJoCo plants: hidden servo lag, sensor noise, safety limits, the common interface."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policies.plants import make_plant, plant_variant, run_episode
from policies.plants.cartpole_lag import CartpoleLag
from policies.plants.cartpole_latent import CartpoleLatent

pytestmark = pytest.mark.mujoco


def test_the_realized_acceleration_lags_the_command() -> None:
    plant = CartpoleLag(seed=0)
    plant.reset(np.zeros(4))
    velocities = [0.0]
    for _ in range(30):  # a 1 m/s^2 step held for 0.3 s
        plant.step(np.array([1.0]))
        velocities.append(plant.state[2])
    acceleration = np.diff(velocities) / plant.dt
    # the lag and the slide's Coulomb friction (a dead band until the servo force exceeds
    # it) hold the cart back for the first periods, then it follows the command
    assert acceleration[:3].max() < 0.2
    assert 0.3 < acceleration[3] < 0.9
    assert 0.95 < acceleration[-5:].mean() < 1.05


def test_the_latent_drive_waits_out_its_delay_then_overshoots() -> None:
    """A 1 m/s^2 step: nothing moves for the 40 ms dead time, the underdamped drive (5 Hz,
    damping 0.15: 62 % overshoot in theory) then overshoots the command, and it settles on
    the command within 3 s."""
    plant = make_plant("cartpole-latent", seed=0)
    plant.reset(np.zeros(4))
    assert isinstance(plant, CartpoleLatent)
    velocities = [0.0]
    for _ in range(300):
        plant.step(np.array([1.0]))
        velocities.append(plant.state[2])
    acceleration = np.diff(velocities) / plant.dt
    assert np.abs(acceleration[:4]).max() < 1e-6  # 4 periods of 10 ms: the delay
    assert acceleration[5] > 1e-3
    assert 1.5 < acceleration.max() < 1.7
    assert 0.97 < acceleration[-50:].mean() < 1.03


def test_the_latent_drive_refuses_impossible_parameters() -> None:
    with pytest.raises(ValueError, match=r"multiple of the 0\.001 s physics step"):
        CartpoleLatent(delay_seconds=0.0625)
    with pytest.raises(ValueError, match="positive natural frequency and damping"):
        CartpoleLatent(damping=0.0)


def test_a_variant_names_a_plant_and_its_numeric_parameters() -> None:
    assert plant_variant("cartpole-lag") == ("cartpole-lag", {})
    name = "cartpole-latent[delay_seconds=0.06, damping=0.3]"
    assert plant_variant(name) == ("cartpole-latent", {"delay_seconds": 0.06, "damping": 0.3})
    plant = make_plant(name, seed=2)
    assert isinstance(plant, CartpoleLatent)
    assert (plant.delay_steps, plant.damping, plant.omega) == (60, 0.3, 2 * np.pi * 5.0)
    for bad, message in [
        ("cartpole-latent[damping=0.3", r"a variant is written cartpole-latent\[key=value"),
        ("cartpole-latent[lag=1]", "has no parameter 'lag' .*natural_frequency"),
        ("cartpole-latent[damping=low]", "damping='low' is not a number"),
        ("racecar[track=1]", "racecar has no parameter 'track'"),  # not a number
        ("moon[x=1]", "unknown plant 'moon'"),
    ]:
        with pytest.raises(ValueError, match=message):
            make_plant(bad)


def test_sensor_noise_and_clipping() -> None:
    plant = CartpoleLag(seed=3)
    measured = np.array([plant.reset(np.zeros(4)) for _ in range(2000)])
    std = measured.std(0)
    assert std[0] == pytest.approx(0.001, rel=0.1)
    assert std[1] == pytest.approx(math.radians(0.3), rel=0.1)
    rollout = run_episode(plant, lambda t, y: np.array([10.0]), seconds=0.2)
    assert rollout.u.max() == 3.0  # commands clipped to +/- 3 m/s^2


def test_safety_limits_end_the_episode() -> None:
    plant = make_plant("cartpole-lag", seed=1)
    rollout = run_episode(plant, lambda t, y: np.zeros(1))
    assert rollout.terminated and rollout.seconds < 5  # the pole falls past 30 deg
    assert rollout.y.shape == (len(rollout.t), 2) and rollout.u.shape == (len(rollout.t), 1)


def test_gymnasium_pendulum_behind_the_same_interface() -> None:
    plant = make_plant("inverted-pendulum", seed=1)
    assert plant.dt == pytest.approx(0.04) and plant.episode_seconds == pytest.approx(40.0)
    rollout = run_episode(plant, lambda t, y: np.zeros(1))
    assert rollout.terminated and rollout.y.shape[1] == 2


def test_bad_names_and_commands_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown plant 'nope'"):
        make_plant("nope")
    with pytest.raises(ValueError, match="is not a finite vector of shape"):
        run_episode(make_plant("cartpole-lag"), lambda t, y: np.array([np.nan]))
    with pytest.raises(ValueError, match="is not a finite vector of shape"):
        run_episode(make_plant("cartpole-lag"), lambda t, y: np.zeros(2))
