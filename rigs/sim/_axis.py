"""Device-level simulated axes: trapezoidal motion, limits and settle time on a clock."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from .._config import AxisConfig
from .._errors import RigError

__all__ = ["SimAxis", "VirtualClock", "WallClock"]

_EPSILON_S = 1e-9


class VirtualClock:
    """A clock that advances only when slept on: simulated sessions run as fast as the
    rendering allows, while the motion timeline stays that of the real rig."""

    def __init__(self, start: float = 0.0):
        self._now = float(start)

    def now(self) -> float:
        return self._now

    def sleep(self, seconds: float) -> None:
        self._now += max(0.0, float(seconds))


class WallClock:
    """The real clock (hardware, or a simulated rig run in real time)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds))


@dataclass
class _Move:
    start_time: float
    start_rad: float
    target_rad: float
    accel_time: float
    cruise_time: float

    @property
    def duration(self) -> float:
        return 2 * self.accel_time + self.cruise_time


def move_duration_s(distance_rad: float, speed_rad_s: float, accel_rad_s2: float) -> float:
    """Duration of a rest-to-rest trapezoidal (or triangular) move."""
    d = abs(distance_rad)
    if d * accel_rad_s2 <= speed_rad_s**2:  # never reaches full speed
        return 2 * math.sqrt(d / accel_rad_s2)
    return d / speed_rad_s + speed_rad_s / accel_rad_s2


def _phases(distance: float, speed: float, accel: float) -> tuple[float, float]:
    """Seconds of acceleration (as many of braking) and of cruise of a rest-to-rest move
    over ``abs(distance)``."""
    d = abs(distance)
    if d * accel <= speed**2:
        return math.sqrt(d / accel), 0.0
    accel_time = speed / accel
    return accel_time, (d - speed * accel_time) / speed


def move_distance(t: float, distance: float, speed: float, accel: float) -> float:
    """How far (>= 0, the units of ``distance``) a rest-to-rest trapezoidal move over
    ``abs(distance)`` has gone ``t`` seconds after it started."""
    d = abs(distance)
    accel_time, cruise_time = _phases(d, speed, accel)
    duration = 2 * accel_time + cruise_time
    if t >= duration:
        return d
    if t <= 0:
        return 0.0
    if t < accel_time:
        return 0.5 * accel * t * t
    if t < accel_time + cruise_time:
        return 0.5 * accel * accel_time**2 + accel * accel_time * (t - accel_time)
    remaining = duration - t
    return d - 0.5 * accel * remaining * remaining


class SimAxis:
    """A simulated rotary axis implementing :class:`rigs.Axis`.

    Parameters
    ----------
    name : str
    config : AxisConfig
        Limits, profile speed and acceleration, settle time.
    clock : VirtualClock or WallClock
    initial_rad : float
        Start angle (clipped into the limits).
    """

    def __init__(self, name: str, config: AxisConfig, clock, *, initial_rad: float = 0.0):
        self.name = name
        self.config = config
        self.clock = clock
        self._min = math.radians(config.min_deg)
        self._max = math.radians(config.max_deg)
        self._speed = math.radians(config.max_speed_deg_s)
        self._accel = math.radians(config.max_accel_deg_s2)
        start = min(max(initial_rad, self._min), self._max)
        self._move = _Move(clock.now() - 1e9, start, start, 0.0, 0.0)
        self.enabled = True
        self.num_moves = 0

    def move_to(self, angle_rad: float) -> None:
        if not self.enabled:
            raise RigError(f"axis '{self.name}': move while torque is off")
        if not self._min - 1e-9 <= angle_rad <= self._max + 1e-9:
            raise RigError(
                f"axis '{self.name}': target {math.degrees(angle_rad):.3f} deg outside the "
                f"limits [{self.config.min_deg}, {self.config.max_deg}] deg"
            )
        start = self.position()
        accel_time, cruise_time = _phases(angle_rad - start, self._speed, self._accel)
        self._move = _Move(self.clock.now(), start, angle_rad, accel_time, cruise_time)
        self.num_moves += 1

    def position(self) -> float:
        m = self._move
        t = self.clock.now() - m.start_time
        sign = 1.0 if m.target_rad >= m.start_rad else -1.0
        if t >= m.duration:
            return m.target_rad
        distance = move_distance(t, m.target_rad - m.start_rad, self._speed, self._accel)
        return m.start_rad + sign * distance

    def is_moving(self) -> bool:
        return self.clock.now() - self._move.start_time < self._move.duration

    def is_settled(self) -> bool:
        # A tolerance far below any real timing, so that sleeping time_to_settle() always
        # lands on a settled axis despite floating-point rounding.
        return self.time_to_settle() <= _EPSILON_S

    def time_to_settle(self) -> float:
        """Seconds until :meth:`is_settled` turns true (0 if it is)."""
        elapsed = self.clock.now() - self._move.start_time
        remaining = self._move.duration + self.config.settle_s - elapsed
        return 0.0 if remaining <= _EPSILON_S else remaining

    def stop(self) -> None:
        here = self.position()
        self._move = _Move(self.clock.now() - 1e9, here, here, 0.0, 0.0)

    def disable(self) -> None:
        self.stop()
        self.enabled = False
