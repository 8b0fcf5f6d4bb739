"""The trial harness with a known good controller (discrete LQR gains mapped onto the PID
structure, 25 Hz): an impulse is rejected, a slow sine is tracked."""

from __future__ import annotations

import numpy as np
import pytest

from policies.pid import cartpole_structure
from policies.trials import impulse_trial, largest_push, tracking_trial

pytestmark = pytest.mark.mujoco

# (Kp_x, Ki_x, Kd_x, Kp_theta, Kd_theta): 0.8 times a discrete LQR on the linearized cart-pole
# with the 40 ms lag (state x, theta, x', theta', a; Q = diag(25, 2500, 0.1, 0.1, 0.01),
# R = 12.5), 25 Hz. The full LQR gains (-1.09, 0, -2.1, -34.1, -6.52) saturate the plant's
# clip at 3 m/s^2 11 % of the time after a 0.5 rad/s push and then ring at 1.3 deg RMS;
# R = 6.25 (-1.51, -2.75, -39.07, -7.27) is stiffer still
LQR = 0.8 * np.array([-1.09, 0.0, -2.1, -34.1, -6.52])


def test_an_impulse_on_the_pole_is_rejected() -> None:
    result = impulse_trial(cartpole_structure(), LQR, angular_velocity=0.5)
    assert result.survived
    assert result.error_rms[1] < np.radians(1.0)  # upright again after the push
    pushed = np.abs(result.rollout.y[50:60, 1]).max()
    assert pushed > np.radians(1.0)  # the push did move the pole


def test_a_slow_sine_is_tracked() -> None:
    result = tracking_trial(cartpole_structure(), LQR, amplitude=0.1, period=10.0)
    assert result.survived
    assert result.error_rms[0] < 0.07  # cart within 7 cm of its 10 cm moving target
    assert np.ptp(result.rollout.y[:, 0]) > 0.15  # and it did move


def test_the_largest_survived_push() -> None:
    push = largest_push(cartpole_structure(), LQR)
    assert 0.5 <= push < 1.0  # 0.5 rad/s is rejected (above), 1.0 rad/s is not
    assert largest_push(cartpole_structure(), np.zeros(5)) == 0.0  # no control: falls
