"""``cartpole-latent``: the cart-pole of ``cartpole-lag`` behind a drive with more hidden state.

The acceleration command reaches the drive after a transport delay (a fieldbus and a
low-level controller's cycle), and the drive realizes it through a second-order,
underdamped acceleration loop (natural frequency ``omega``, damping ``zeta``) feeding the
velocity reference of the same velocity-controlled servo, with the slide's Coulomb friction
of ``cartpole-lag``. The realized acceleration therefore differs from the command by a dead
time, an overshoot and the friction: three hidden states and a delay line that no
measurement sees (the thesis' Fig. 13 robot, where commanded and actual acceleration differ
through friction, gear and a low-level controller). Measured as ``cartpole-lag``: cart
position (1 mm noise) and pole angle (0.3 deg noise) at 100 Hz; the same limits end an
episode.

The defaults (40 ms dead time, a 5 Hz drive with damping 0.15, 62 % overshoot to a step)
are those of a belt-driven cart under a PC in the loop: USB or fieldbus latency and a
low-level controller's cycles give dead times of 20-100 ms, a compliant belt a lightly
damped resonance of a few hertz; the pole (0.6 m) falls with a time constant of about
0.2 s. They were chosen by ``deft bench plant-model`` (docs/policies.md): of the drives
measured, the only one whose every plant seed some random PIDs of the thesis' structure
balance (3.8 % of them, 2.8-5.0 % per seed; cartpole-lag: 16.7 %). At 40 ms and 4 Hz it is
1.1 %, at 60 ms and 4 Hz 0.3 %, at 100 ms and 3 Hz none: there the one-step GP-NARX's
free-simulation error is 7-8 times cartpole-lag's, at the defaults about the same (1.3 times
on the cart position, 0.4 times on the pole angle).

References:
    Doerr (2021), Sec. 4.3.1 and 7.1.4 (Fig. 13 and 24).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

from policies.plants.cartpole_lag import CartpoleLag


class CartpoleLatent(CartpoleLag):
    """The MuJoCo plant (see the module docstring).

    Args:
        seed: seeds the sensor noise and the initial pole angle.
        delay_seconds: dead time between command and drive (a multiple of the 1 ms
            physics step).
        natural_frequency: the drive's acceleration loop, Hz.
        damping: its damping ratio.
        position_noise: std of the cart position sensor, m.
        angle_noise: std of the pole angle sensor, rad.
        initial_angle_std: std of the pole's initial angle, rad (cart at rest at 0).
    """

    name: str = "cartpole-latent"

    def __init__(
        self,
        seed: int = 0,
        *,
        delay_seconds: float = 0.04,
        natural_frequency: float = 5.0,
        damping: float = 0.15,
        position_noise: float = 0.001,
        angle_noise: float = math.radians(0.3),
        initial_angle_std: float = math.radians(1.0),
    ) -> None:
        super().__init__(
            seed, position_noise=position_noise, angle_noise=angle_noise,
            initial_angle_std=initial_angle_std,
        )  # fmt: skip
        h = self.model.opt.timestep
        self.delay_steps = round(delay_seconds / h)
        if self.delay_steps < 0 or not math.isclose(self.delay_steps * h, delay_seconds):
            raise ValueError(
                f"delay {delay_seconds} s is not a non-negative multiple of the {h} s physics step"
            )
        if natural_frequency <= 0 or damping <= 0:
            raise ValueError(
                f"the drive needs a positive natural frequency and damping, got "
                f"{natural_frequency} Hz and {damping}"
            )
        self.omega, self.damping = 2 * math.pi * natural_frequency, damping
        self.jerk = 0.0
        self.pending: deque[float] = deque()

    def reset(self, initial_state: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """As :meth:`CartpoleLag.reset`, with the drive at rest and nothing in the delay line."""
        self.jerk = 0.0
        self.pending = deque([0.0] * self.delay_steps)
        return super().reset(initial_state)

    def _drive(self, target: float, h: float) -> None:
        """One physics step of the drive: the target enters the delay line, and the
        realized acceleration follows what leaves it, by semi-implicit Euler of
        ``a'' = omega^2 (u - a) - 2 zeta omega a'``."""
        self.pending.append(target)
        delayed = self.pending.popleft()
        omega, zeta = self.omega, self.damping
        self.jerk += h * (omega**2 * (delayed - self.acceleration) - 2 * zeta * omega * self.jerk)
        self.acceleration += h * self.jerk
