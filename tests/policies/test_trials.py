"""The trial harness with a known good controller (discrete LQR gains mapped onto the PID
structure, 25 Hz): an impulse is rejected, a slow sine is tracked."""

from __future__ import annotations

import numpy as np
import pytest

from policies.pid import cartpole_structure
from policies.trials import impulse_trial, tracking_trial

pytestmark = pytest.mark.mujoco

# (Kp_x, Ki_x, Kd_x, Kp_theta, Kd_theta) of a discrete LQR on the linearized cart-pole with
# the 40 ms lag (Q = diag(25, 2500, 0.1, 0.1, 0.01), R = 6.25), 25 Hz
LQR = np.array([-1.51, 0.0, -2.75, -39.05, -7.27])


def test_an_impulse_on_the_pole_is_rejected() -> None:
    result = impulse_trial(cartpole_structure(), LQR, angular_velocity=0.5)
    assert result.survived
    assert result.error_rms[1] < np.radians(1.0)  # upright again after the push
    pushed = np.abs(result.rollout.y[50:60, 1]).max()
    assert pushed > np.radians(1.0)  # the push did move the pole


def test_a_slow_sine_is_tracked() -> None:
    result = tracking_trial(cartpole_structure(), LQR, amplitude=0.1, period=10.0)
    assert result.survived
    assert result.error_rms[0] < 0.05  # cart within 5 cm of its moving target
    assert np.ptp(result.rollout.y[:, 0]) > 0.15  # and it did move
