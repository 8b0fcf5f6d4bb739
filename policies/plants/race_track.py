"""A closed race track for the ``racecar`` plant: centre line, width, and a target speed
profile that reaches the tires' friction limit in the tight hairpins (thesis Fig. 18).

The centre line is a chain of straights and circular arcs, so its curvature is exact and
piecewise constant (:data:`HAIRPIN_TRACK`). The target speed at arc length ``s`` is the
largest speed the tires allow there, ``sqrt(a_lat / |kappa(s)|)`` capped at ``v_max``, then
lowered by a forward pass (the motor's acceleration ``a_accel``) and a backward pass (the
brakes' ``a_brake``), each scaled by what the friction circle leaves beside the lateral
acceleration ``v^2 kappa`` there, so that it can be followed: the usual minimum-time profile
of a point mass. With ``a_lat`` at 95 % of ``mu g`` the car corners at the friction limit wherever
the profile is curvature-bound.

Shapes: ``N`` samples along the centre line, ``T`` time steps.

References:
    Doerr (2021), Sec. 4.3.2 (Fig. 18); the profile as in Kapania, Subosits and Gerdes,
    "A sequential two-step algorithm for fast generation of vehicle racing trajectories"
    (2016), Sec. 3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Segment = tuple[float, float]
"""``(length m, curvature 1/m)``: a straight (curvature 0) or an arc (left turns positive)."""

# 8 m straight, a 1.5 m hairpin, a right-left chicane of 1.5 m arcs, and a wide 3.5 m
# hairpin back to the start: 34.4 m in a 13 m x 7 m hall
HAIRPIN_TRACK: tuple[Segment, ...] = (
    (8.0, 0.0),
    (1.5 * math.pi, 1 / 1.5),
    (2.0, 0.0),
    (1.5 * math.pi / 2, -1 / 1.5),
    (1.0, 0.0),
    (1.5 * math.pi / 2, 1 / 1.5),
    (3.0, 0.0),
    (3.5 * math.pi, 1 / 3.5),
)


@dataclass(frozen=True)
class TargetTrajectory:
    """The centre line driven at the target speed, sampled every ``dt`` s."""

    t: NDArray[np.float64]
    """``(T,)``, s."""
    s: NDArray[np.float64]
    """Arc length, unwrapped over laps, ``(T,)``."""
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    heading: NDArray[np.float64]
    """Unwrapped (``2 pi`` more per lap), rad."""
    speed: NDArray[np.float64]


class RaceTrack:
    """The track of the module docstring.

    Args:
        segments: the centre line from the start at the origin heading along +x; it must
            close (end where it starts, one full turn).
        half_width: distance from the centre line to the edge, m.
        lateral_acceleration: ``a_lat`` of the speed profile, m/s^2.
        max_speed: ``v_max``, m/s.
        acceleration: ``a_accel``, m/s^2.
        deceleration: ``a_brake``, m/s^2.
        resolution: spacing of the samples along the centre line, m.

    Raises:
        ValueError: when the segments do not close.
    """

    def __init__(
        self,
        segments: tuple[Segment, ...] = HAIRPIN_TRACK,
        *,
        half_width: float = 0.6,
        lateral_acceleration: float = 0.95 * 0.8 * 9.81,
        max_speed: float = 5.0,
        acceleration: float = 2.5,
        deceleration: float = 4.0,
        resolution: float = 0.01,
    ) -> None:
        self.segments = segments
        self.half_width = half_width
        self.lateral_acceleration = lateral_acceleration
        self.length = float(sum(length for length, _ in segments))
        n = math.ceil(self.length / resolution)
        self.s = np.linspace(0.0, self.length, n, endpoint=False)
        self.curvature, self.heading, self.x, self.y = self._centre_line(self.s)
        end = self._centre_line(np.array([self.length]))
        gap = math.hypot(float(end[2][0]), float(end[3][0]))
        if gap > 1e-9 or abs(float(end[1][0]) - 2 * math.pi) > 1e-9:
            raise ValueError(
                f"the track's segments do not close: they end {gap:.3g} m from the start "
                f"with heading {math.degrees(float(end[1][0])):.1f} deg (360 needed)"
            )
        self.speed = self._speed_profile(max_speed, acceleration, deceleration)

    def _centre_line(self, s: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Curvature, heading and position at arc lengths ``s`` in ``[0, length]``: exact
        on each straight and arc."""
        kappa, heading = np.zeros_like(s), np.zeros_like(s)
        x, y = np.zeros_like(s), np.zeros_like(s)
        start, h0, x0, y0 = 0.0, 0.0, 0.0, 0.0
        for i, (length, k) in enumerate(self.segments):
            last = i == len(self.segments) - 1
            inside = (s >= start) & ((s <= start + length) if last else (s < start + length))
            kappa[inside] = k
            heading[inside] = h0 + k * (s[inside] - start)
            x[inside], y[inside] = _along(x0, y0, h0, k, s[inside] - start)
            x0, y0 = (float(v) for v in _along(x0, y0, h0, k, np.array(length)))
            start, h0 = start + length, h0 + k * length
        return kappa, heading, x, y

    def _speed_profile(
        self, max_speed: float, acceleration: float, deceleration: float
    ) -> NDArray[np.float64]:
        curvature = np.maximum(np.abs(self.curvature), 1e-12)
        speed = np.minimum(max_speed, np.sqrt(self.lateral_acceleration / curvature))
        ds = self.length / len(self.s)

        def longitudinal(v: float, k: float, most: float) -> float:
            # what the friction circle leaves for speeding up or braking at lateral v^2 k
            used = min(v * v * k / self.lateral_acceleration, 1.0)
            return most * math.sqrt(1.0 - used * used)

        # two laps of each pass: the profile of a closed track has no free start
        n = len(speed)
        for _ in range(2):
            for i in range(1, 2 * n + 1):
                j, v = i % n, speed[(i - 1) % n]
                a = longitudinal(v, curvature[(i - 1) % n], acceleration)
                speed[j] = min(speed[j], math.sqrt(v * v + 2 * a * ds))
            for i in range(2 * n, 0, -1):
                j, v = (i - 1) % n, speed[i % n]
                a = longitudinal(v, curvature[i % n], deceleration)
                speed[j] = min(speed[j], math.sqrt(v * v + 2 * a * ds))
        return speed

    def lap_time(self) -> float:
        """Seconds per lap at the target speed."""
        return float(np.sum((self.length / len(self.s)) / self.speed))

    def project(
        self, x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The nearest centre-line sample of points ``(T,)``: its arc length in
        ``[0, length)`` and the signed lateral distance to it (left of the direction of
        travel positive), m."""
        px, py = np.atleast_1d(x)[:, None], np.atleast_1d(y)[:, None]
        nearest = np.argmin((px - self.x) ** 2 + (py - self.y) ** 2, axis=1)
        h = self.heading[nearest]
        dx, dy = px[:, 0] - self.x[nearest], py[:, 0] - self.y[nearest]
        return self.s[nearest], -np.sin(h) * dx + np.cos(h) * dy

    def target(self, start: float, seconds: float, dt: float) -> TargetTrajectory:
        """The target trajectory from arc length ``start`` for ``seconds``: where a car on
        the centre line at the target speed is every ``dt`` s."""
        ds = self.length / len(self.s)
        first = round((start % self.length) / ds) % len(self.s)
        laps = math.ceil(seconds / self.lap_time()) + 1
        order = (first + np.arange(laps * len(self.s))) % len(self.s)
        elapsed = np.concatenate([[0.0], np.cumsum(ds / self.speed[order][:-1])])
        t = np.arange(round(seconds / dt), dtype=np.float64) * dt
        unwrapped = self.s[first] + np.interp(t, elapsed, np.arange(len(order))) * ds
        lap = np.floor(unwrapped / self.length)
        _, heading, x, y = self._centre_line(unwrapped - lap * self.length)
        return TargetTrajectory(
            t=t, s=unwrapped, x=x, y=y, heading=heading + 2 * math.pi * lap,
            speed=np.interp(unwrapped - lap * self.length, self.s, self.speed,
                            period=self.length),
        )  # fmt: skip


def _along(
    x0: float, y0: float, h0: float, k: float, d: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Position after ``d`` m along a straight (``k = 0``) or an arc of curvature ``k``
    entered at ``(x0, y0)`` with heading ``h0``."""
    if k == 0.0:
        return x0 + d * math.cos(h0), y0 + d * math.sin(h0)
    x = x0 + (np.sin(h0 + k * d) - math.sin(h0)) / k
    return x, y0 - (np.cos(h0 + k * d) - math.cos(h0)) / k
