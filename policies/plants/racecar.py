"""``racecar``: a 1:6 RC race car on a closed track, driven at the tires' friction limit
(thesis Sec. 4.3.2).

The car is a rigid body in the plane (MuJoCo: ``racecar.xml``, 6 kg, yaw inertia
0.27 kg m^2, wheelbase 0.45 m with the centre of mass 0.20 m behind the front axle, track
0.30 m; a 1:6 scale of a 2.7 m-wheelbase car, as the thesis' platform). The tire forces are
those of the single-track model (each axle's two tires lumped; no load transfer, so the
track width enters only the geometry), computed every 2 ms physics step and applied as
generalized forces:

- **lateral**: Pacejka's magic formula ``F_y = D sin(C atan(B alpha))`` on each axle's slip
  angle ``alpha``, ``B = 10``, ``C = 1.5`` (the force peaks at ``alpha`` = 10 deg and
  falls beyond: crossing it the car slides);
- **longitudinal**: four-wheel drive (as most 1:6 RC cars), ``throttle * 30 N`` in all
  (5 m/s^2; negative throttle brakes) split between the axles by their loads, each axle's
  share clipped at its ``mu F_z`` (wheel spin, locked wheels);
- **coupled** through the friction ellipse: each axle's lateral peak is
  ``D = sqrt((mu F_z)^2 - F_x^2)``, so throttle or braking in a corner costs grip;
  ``mu = 0.8`` (rubber on a sealed hall floor);
- rolling resistance (2 % of the weight) and air drag (0.05 N s^2/m^2).

The commands are the throttle in ``[-1, 1]`` and the steering angle in ``[-0.5, 0.5]``
rad (29 deg), realized through actuator lags: a 50 ms first-order steering servo and a
100 ms motor. Measured at 50 Hz: position ``x, y`` (1 cm noise, an indoor positioning
system), heading (unwrapped, 0.01 rad) and speed over ground (0.02 m/s). An episode ends
when the car is more than 2 m from the centre line (it left the hall's track area).

Slip angles need forward motion: below 0.5 m/s they are computed as at 0.5 m/s, which
keeps the forces finite at a standstill without changing anything at driving speeds.

References:
    Doerr (2021), Sec. 4.3.2; Pacejka, "Tire and Vehicle Dynamics" (3rd ed., 2012),
    Sec. 4.3.2 and 1.3.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import NDArray

from policies.plants.base import Signal
from policies.plants.race_track import RaceTrack

MODEL_FILE = Path(__file__).with_name("racecar.xml")
GRAVITY = 9.81


class RaceCar:
    """The MuJoCo plant (see the module docstring).

    Args:
        seed: seeds the sensor noise and the start's offset.
        track: the track (default :class:`RaceTrack`).
        friction: ``mu``.
        start_offset_std: std of the start's offset from the centre line in ``x`` and
            ``y``, m (the thesis' 0.2 m).
    """

    name: str = "racecar"
    dt: float = 0.02
    episode_seconds: float = 30.0
    inputs: tuple[Signal, ...] = (Signal("throttle", "1"), Signal("steering_angle", "rad"))
    outputs: tuple[Signal, ...] = (
        Signal("position_x", "m"),
        Signal("position_y", "m"),
        Signal("heading", "rad"),
        Signal("speed", "m/s"),
    )
    front_axle = 0.20
    """Centre of mass to front axle, m."""
    rear_axle = 0.25
    track_width = 0.30
    drive_force = 30.0
    """Force of all four wheels at full throttle, N."""
    steering_lag = 0.05
    throttle_lag = 0.10
    stop_distance = 2.0
    """Distance from the centre line that ends an episode, m."""

    def __init__(
        self,
        seed: int = 0,
        *,
        track: RaceTrack | None = None,
        friction: float = 0.8,
        start_offset_std: float = 0.2,
    ) -> None:
        self.model = mujoco.MjModel.from_xml_path(str(MODEL_FILE))
        self.data = mujoco.MjData(self.model)
        self.substeps = round(self.dt / self.model.opt.timestep)
        self.mass = float(self.model.body_mass[1])
        self.track = track or RaceTrack()
        self.friction = friction
        self.start_offset_std = start_offset_std
        self.noise = np.array([0.01, 0.01, 0.01, 0.02])
        self.command_limit = np.array([1.0, 0.5])
        wheelbase = self.front_axle + self.rear_axle
        # static loads (front, rear): no load transfer in the single-track model
        self.axle_load = self.mass * GRAVITY * np.array([self.rear_axle, self.front_axle])
        self.axle_load /= wheelbase
        self.rng = np.random.default_rng(seed)
        self.actuators = np.zeros(2)  # realized throttle and steering angle

    @property
    def state(self) -> NDArray[np.float64]:
        """True ``(x, y, heading, v_x, v_y, yaw rate)`` (velocities in the world frame)."""
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)

    def body_velocity(self) -> NDArray[np.float64]:
        """``(forward, leftward)`` velocity in the car's frame, m/s."""
        heading = float(self.data.qpos[2])
        c, s = math.cos(heading), math.sin(heading)
        vx, vy = float(self.data.qvel[0]), float(self.data.qvel[1])
        return np.array([c * vx + s * vy, -s * vx + c * vy])

    def _measure(self) -> NDArray[np.float64]:
        speed = float(np.hypot(*self.data.qvel[:2]))
        true = np.array([*self.data.qpos, speed], dtype=np.float64)
        return true + self.noise * self.rng.standard_normal(4)

    def reset(self, initial_state: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """At the track's start, heading along it at its target speed, offset by
        ``N(0, start_offset_std^2)`` in ``x`` and ``y``; or ``initial_state`` ``(x, y,
        heading, v_x, v_y, yaw rate)`` (world-frame velocities); actuators at rest."""
        mujoco.mj_resetData(self.model, self.data)
        if initial_state is None:
            offset = self.start_offset_std * self.rng.standard_normal(2)
            heading = float(self.track.heading[0])
            speed = float(self.track.speed[0])
            initial_state = np.array([
                self.track.x[0] + offset[0], self.track.y[0] + offset[1], heading,
                speed * math.cos(heading), speed * math.sin(heading), 0.0,
            ])  # fmt: skip
        self.data.qpos[:] = initial_state[:3]
        self.data.qvel[:] = initial_state[3:]
        self.actuators = np.zeros(2)
        mujoco.mj_forward(self.model, self.data)
        return self._measure()

    def tire_forces(self, throttle: float, steering: float) -> NDArray[np.float64]:
        """Body-frame force ``(F_x, F_y)`` and yaw moment on the car at its present
        velocity for realized ``throttle`` and ``steering`` (module docstring)."""
        forward, left = self.body_velocity()
        yaw_rate = float(self.data.qvel[2])
        rolling = max(forward, 0.5)
        alpha_front = steering - math.atan2(left + self.front_axle * yaw_rate, rolling)
        alpha_rear = -math.atan2(left - self.rear_axle * yaw_rate, rolling)
        grip = self.friction * self.axle_load  # (front, rear)
        # four-wheel drive and brakes, split by the axle loads: each axle's force within its
        # grip, the rest of the grip (friction ellipse) left for cornering
        drive = np.clip(throttle * self.drive_force * self.axle_load / self.axle_load.sum(),
                        -grip, grip)  # fmt: skip
        peak = np.sqrt(np.maximum(grip**2 - drive**2, 0.0))
        lateral_front = float(peak[0]) * _magic_formula(alpha_front)
        lateral_rear = float(peak[1]) * _magic_formula(alpha_rear)
        resistance = (0.02 * self.mass * GRAVITY + 0.05 * forward**2) * math.tanh(forward / 0.1)
        c, s = math.cos(steering), math.sin(steering)
        front, rear = float(drive[0]), float(drive[1])
        return np.array([
            front * c + rear - lateral_front * s - resistance,
            lateral_rear + lateral_front * c + front * s,
            self.front_axle * (lateral_front * c + front * s) - self.rear_axle * lateral_rear,
        ])  # fmt: skip

    def step(self, command: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        """Hold the (clipped) command for one period of 10 physics steps."""
        target = np.clip(np.asarray(command, dtype=np.float64), -self.command_limit,
                         self.command_limit)  # fmt: skip
        h = self.model.opt.timestep
        decay = np.exp(-h / np.array([self.throttle_lag, self.steering_lag]))
        for _ in range(self.substeps):
            self.actuators = target + (self.actuators - target) * decay
            fx, fy, moment = self.tire_forces(*self.actuators)
            heading = float(self.data.qpos[2])
            c, s = math.cos(heading), math.sin(heading)
            self.data.qfrc_applied[:] = (c * fx - s * fy, s * fx + c * fy, moment)
            mujoco.mj_step(self.model, self.data)
        _, lateral = self.track.project(self.data.qpos[:1], self.data.qpos[1:2])
        return self._measure(), bool(abs(lateral[0]) > self.stop_distance)


def _magic_formula(alpha: float, b: float = 10.0, c: float = 1.5) -> float:
    """Pacejka's ``sin(C atan(B alpha))``: the lateral force per unit peak."""
    return math.sin(c * math.atan(b * alpha))
