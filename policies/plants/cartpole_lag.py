"""``cartpole-lag``: a pole balanced on a cart whose acceleration command passes a hidden servo.

The command is the desired cart acceleration (clipped to +/- 3 m/s^2). An inner servo
realizes it through a first-order lag (time constant 40 ms) feeding the velocity reference
of a velocity-controlled drive; Coulomb friction on the slide and the drive's finite gain
make the realized acceleration deviate further (as the Apollo robot's in the thesis'
Fig. 13). Only the cart position (1 mm noise) and the pole angle (0.3 deg noise) are
measured, at 100 Hz; ``|x| > 0.3 m`` or ``|theta| > 30 deg`` ends the episode.

References:
    Doerr (2021), Sec. 4.3.1.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import NDArray

from policies.plants.base import Signal

MODEL_FILE = Path(__file__).with_name("cartpole_lag.xml")


class CartpoleLag:
    """The MuJoCo plant (see the module docstring).

    Args:
        seed: seeds the sensor noise and the initial pole angle.
        lag_seconds: time constant of the acceleration servo.
        position_noise: std of the cart position sensor, m.
        angle_noise: std of the pole angle sensor, rad.
        initial_angle_std: std of the pole's initial angle, rad (cart at rest at 0).
    """

    name: str = "cartpole-lag"
    dt: float = 0.01
    episode_seconds: float = 20.0
    inputs: tuple[Signal, ...] = (Signal("cart_acceleration_command", "m/s^2"),)
    outputs: tuple[Signal, ...] = (Signal("cart_position", "m"), Signal("pole_angle", "rad"))
    position_limit = 0.3
    angle_limit = math.radians(30.0)

    def __init__(
        self,
        seed: int = 0,
        *,
        lag_seconds: float = 0.04,
        position_noise: float = 0.001,
        angle_noise: float = math.radians(0.3),
        initial_angle_std: float = math.radians(1.0),
    ) -> None:
        self.model = mujoco.MjModel.from_xml_path(str(MODEL_FILE))
        self.data = mujoco.MjData(self.model)
        self.substeps = round(self.dt / self.model.opt.timestep)
        self.lag_seconds = lag_seconds
        self.noise = np.array([position_noise, angle_noise])
        self.initial_angle_std = initial_angle_std
        self.command_limit = np.array([3.0])
        self.rng = np.random.default_rng(seed)
        self.acceleration = 0.0  # the servo's realized acceleration state
        self.velocity_reference = 0.0

    @property
    def state(self) -> NDArray[np.float64]:
        """True ``(x, theta, x_dot, theta_dot)``."""
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)

    def _measure(self) -> NDArray[np.float64]:
        return np.asarray(self.data.qpos, dtype=np.float64) + self.noise * self.rng.standard_normal(
            2
        )

    def reset(self, initial_state: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Cart at rest at 0 and a slightly tilted pole, or ``initial_state`` (x, theta,
        x_dot, theta_dot)."""
        mujoco.mj_resetData(self.model, self.data)
        if initial_state is None:
            initial_state = np.array(
                [0.0, self.initial_angle_std * self.rng.standard_normal(), 0, 0]
            )
        self.data.qpos[:] = initial_state[:2]
        self.data.qvel[:] = initial_state[2:]
        self.acceleration = 0.0
        self.velocity_reference = float(initial_state[2])
        mujoco.mj_forward(self.model, self.data)
        return self._measure()

    def push(self, angular_velocity: float) -> None:
        """An impulse disturbance on the pole: add ``angular_velocity`` rad/s to it."""
        self.data.qvel[1] += angular_velocity

    def _drive(self, target: float, h: float) -> None:
        """One physics step of the servo: the realized acceleration follows the target
        through the first-order lag."""
        self.acceleration = target + (self.acceleration - target) * math.exp(-h / self.lag_seconds)

    def step(self, command: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        """Hold the (clipped) command for one period of 10 physics steps."""
        target = float(np.clip(command[0], -self.command_limit[0], self.command_limit[0]))
        h = self.model.opt.timestep
        for _ in range(self.substeps):
            self._drive(target, h)
            self.velocity_reference += h * self.acceleration
            self.data.ctrl[0] = self.velocity_reference
            mujoco.mj_step(self.model, self.data)
        return self._measure(), self.outside_limits(np.asarray(self.data.qpos))

    def outside_limits(self, y: NDArray[np.float64]) -> bool:
        """Whether the true (noise-free) cart position and pole angle ``(2,)`` are outside
        the safety limits."""
        return bool(abs(y[0]) > self.position_limit or abs(y[1]) > self.angle_limit)
