"""The one exception base of the ``reconstruct`` package."""

from __future__ import annotations

from rigs import SlfError

__all__ = ["ReconstructError"]


class ReconstructError(SlfError):
    """A reconstruction input or result is not as expected; the message names the file,
    scan or photo, what was expected and what was found."""
