"""Device interfaces (DESIGN.md section 6). Real drivers and simulated twins implement them."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Axis", "Camera", "Clock", "RangeScanner"]


@runtime_checkable
class Clock(Protocol):
    """Time source: the wall clock for hardware, a virtual clock for simulated rigs."""

    def now(self) -> float:
        """Seconds since an arbitrary origin."""

    def sleep(self, seconds: float) -> None:
        """Wait (or, for a virtual clock, advance) ``seconds``."""


@runtime_checkable
class Axis(Protocol):
    """A rotary axis. Angles in radians."""

    name: str

    def move_to(self, angle_rad: float) -> None:
        """Start a move to an absolute angle; returns at once. Out of limits: RigError."""

    def position(self) -> float:
        """Present angle, radians."""

    def is_settled(self) -> bool:
        """Motion finished and the settle time has elapsed."""

    def stop(self) -> None:
        """Stop as soon as possible."""

    def disable(self) -> None:
        """Torque off; safe to touch."""


@runtime_checkable
class Camera(Protocol):
    """A camera whose exposure, gain and white balance are locked for a session."""

    def configure(self, **settings: Any) -> dict[str, Any]:
        """Apply and lock settings; returns the values actually in force."""

    def capture(self, *, exposure_stops: float = 0.0) -> tuple[np.ndarray, dict[str, Any]]:
        """One photo and its metadata.

        The photo is (h, w, 3) in RGB order: ``uint8`` sRGB (``metadata["encoding"]``
        ``"srgb8"``, the default when absent) or ``uint16`` linear (``"linear16"``:
        proportional to radiance times exposure time, black level off, the sensor's
        white at ``metadata["white_level"]``). ``exposure_stops`` asks for the locked
        exposure times ``2**stops`` (a bracket); the camera takes the nearest it can,
        records it in ``exposure_s`` / ``exposure_stops``, and restores the locked one.
        A camera that cannot bracket raises ``RigError`` naming ``exposure_stops``.
        """


@runtime_checkable
class RangeScanner(Protocol):
    """A range scanner that returns a range grid and its own pose prior."""

    def scan(self) -> Any:
        """One scan: a :class:`rigs.sim.RangeScan`-like record."""
