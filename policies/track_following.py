"""PILCO-PID on a race track (thesis Sec. 4.2.3-4.2.4 and 4.3.2): the race car's coupled PID
structure, its errors in the frame of the target, the training targets, and the frames the
model sees.

The car measures ``y = (x, y, heading, speed)``. Against a target point ``(x_d, y_d,
psi_d, v_d)`` its errors are ``e = (lateral, heading, speed)``:
``e_lat = n . (p_d - p)`` with ``n = (-sin psi_d, cos psi_d)`` the target's left normal,
``e_head = psi_d - psi`` and ``e_speed = v_d - v``. Each is linear in ``y`` with a map fixed
by the target, ``e_t = g_t - P_t y_t`` (:func:`target_errors`), so the PID of a time-varying
target stays a linear feedback and the closed loop Gaussian up to the clip
(:func:`policies.pid.pid_feedback`'s ``error_map``).

The training targets are ``K`` random 3 s sub-trajectories of the track's target
trajectory, each started with an offset ``N(0, 0.2^2)`` m in ``x`` and ``y`` (thesis). Each
pair is expressed in its own frame: moved and turned so that its target starts at the
origin heading along ``+x`` (the thesis: "the car is placed at the origin"). The errors do
not change under such a move, and the model then has to be right only where one 3 s window
goes: :func:`frame_windows` cuts the recorded rollouts into windows in their own starting
frames, the data the GP-NARX is trained on, so an unwrapped heading that grows by ``2 pi``
per lap never leaves the range the model has seen.

Shapes: ``K`` pairs, ``H`` steps, ``Dy = 4`` outputs, ``Du = 2`` commands
(throttle, steering), ``De = 3`` errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from policies.pid import GainSchedule, PIDStructure
from policies.plants.base import Rollout
from policies.plants.race_track import RaceTrack, TargetTrajectory


def racecar_structure() -> PIDStructure:
    """Coupled PID of the race car (thesis Sec. 4.3.2): PID on the lateral error and PD on
    the heading error to the steering angle, PI on the speed error to the throttle, and two
    cross terms (the speed error to the steering, the heading error to the throttle), all
    starting at zero.

    Columns of ``K``: ``e_lat, e_head, e_speed``, then their integrals, then their
    derivatives; rows: throttle, steering."""
    entries = (
        ("Kp_lat", 1, 0),
        ("Ki_lat", 1, 3),
        ("Kd_lat", 1, 6),
        ("Kp_head", 1, 1),
        ("Kd_head", 1, 7),
        ("Kp_speed", 0, 2),
        ("Ki_speed", 0, 5),
        ("Kp_speed_to_steering", 1, 2),
        ("Kp_head_to_throttle", 0, 1),
    )
    return PIDStructure(2, 3, entries)


def speed_schedule(track: RaceTrack) -> GainSchedule:
    """Gains affine in the measured speed (thesis eq. 57), ``sigma`` from -1 at the track's
    slowest target speed to +1 at its fastest."""
    low, high = float(track.speed.min()), float(track.speed.max())
    return GainSchedule(output=3, reference=(low + high) / 2, scale=(high - low) / 2)


def target_errors(target: TargetTrajectory) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The goal ``g`` ``(H, 3)`` and map ``P`` ``(H, 3, 4)`` with ``e_t = g_t - P_t y_t``
    (module docstring)."""
    normal = np.stack([-np.sin(target.heading), np.cos(target.heading)], -1)  # (H, 2)
    error_map = np.zeros((len(target.t), 3, 4))
    error_map[:, 0, :2] = normal
    error_map[:, 1, 2] = 1.0
    error_map[:, 2, 3] = 1.0
    lateral_goal = np.einsum("hi,hi->h", normal, np.stack([target.x, target.y], -1))
    return np.stack([lateral_goal, target.heading, target.speed], -1), error_map


def in_frame(y: NDArray[np.float64], origin: tuple[float, float, float]) -> NDArray[np.float64]:
    """Measurements ``(T, 4)`` in the frame at ``origin = (x, y, heading)``: moved and turned
    so that the origin is at ``(0, 0)`` heading along ``+x``; the speed unchanged."""
    x0, y0, heading = origin
    c, s = np.cos(heading), np.sin(heading)
    dx, dy = y[:, 0] - x0, y[:, 1] - y0
    return np.stack([c * dx + s * dy, -s * dx + c * dy, y[:, 2] - heading, y[:, 3]], -1)


def target_in_frame(target: TargetTrajectory) -> TargetTrajectory:
    """``target`` in the frame of its own first point."""
    y = in_frame(np.stack([target.x, target.y, target.heading, target.speed], -1),
                 (float(target.x[0]), float(target.y[0]), float(target.heading[0])))  # fmt: skip
    return TargetTrajectory(target.t, target.s, y[:, 0], y[:, 1], y[:, 2], y[:, 3])


@dataclass(frozen=True)
class TrainingPairs:
    """``K`` pairs of a start distribution and a target, each in its own frame: the
    arguments of :func:`policies.propagation.predict`."""

    y_window: NDArray[np.float64]
    """Start means held over the model's window, ``(K, L_y, 4)``."""
    u_window: NDArray[np.float64]
    """``(K, L_u - 1, 2)``, zero."""
    window_var: NDArray[np.float64]
    """``(K, 4)``."""
    goal: NDArray[np.float64]
    """``(K, H, 3)``."""
    error_map: NDArray[np.float64]
    """``(K, H, 3, 4)``."""
    targets: tuple[TargetTrajectory, ...]
    """The targets themselves, in their frames."""


def training_pairs(
    track: RaceTrack,
    count: int,
    rng: np.random.Generator,
    *,
    seconds: float = 3.0,
    dt: float = 0.02,
    offset_std: float = 0.2,
    sensor_var: NDArray[np.float64] | None = None,
    history_y: int = 2,
    history_u: int = 2,
) -> TrainingPairs:
    """``count`` random ``seconds``-long sub-trajectories of ``track``'s target trajectory
    from uniformly drawn arc lengths, the car starting on each target's first point
    at its speed, ``N(0, offset_std^2)`` off in ``x`` and ``y`` (``sensor_var`` ``(4,)``
    adds the sensors' variances to all four outputs)."""
    noise = np.zeros(4) if sensor_var is None else np.asarray(sensor_var, dtype=np.float64)
    targets = tuple(
        target_in_frame(track.target(float(s), seconds, dt))
        for s in rng.uniform(0.0, track.length, count)
    )
    goals, maps = zip(*(target_errors(target) for target in targets), strict=True)
    start = np.array([[0.0, 0.0, 0.0, target.speed[0]] for target in targets])
    return TrainingPairs(
        y_window=np.repeat(start[:, None], history_y, 1),
        u_window=np.zeros((count, history_u - 1, 2)),
        window_var=np.tile(noise + np.array([offset_std**2, offset_std**2, 0.0, 0.0]), (count, 1)),
        goal=np.stack(goals),
        error_map=np.stack(maps),
        targets=targets,
    )


def frame_windows(rollouts: list[Rollout], seconds: float = 3.0) -> list[Rollout]:
    """Each rollout cut into windows of ``seconds`` (every half window a new one; a shorter
    rollout is one window), each in the frame of its own first measurement."""
    windows = []
    for rollout in rollouts:
        steps = len(rollout.t)
        length = min(steps, max(2, round(seconds / (rollout.t[1] - rollout.t[0]))))
        for first in range(0, steps - length + 1, max(1, length // 2)):
            part = slice(first, first + length)
            y = rollout.y[part]
            windows.append(Rollout(
                t=rollout.t[part] - rollout.t[first], u=rollout.u[part],
                y=in_frame(y, (float(y[0, 0]), float(y[0, 1]), float(y[0, 2]))),
                terminated=rollout.terminated and first + length == steps,
            ))  # fmt: skip
    return windows
