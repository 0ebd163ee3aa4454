"""The one exception base of the ``capture`` package."""

from __future__ import annotations

from rigs import SlfError

__all__ = ["CaptureError"]


class CaptureError(SlfError):
    """A capture, session or import error; the message says what, where, what was
    expected and what was found, and how to go on when that is known."""
