"""The project's one exception base, and the ``rigs`` package's own.

Every error the pipeline raises on purpose (bad input, a device that does not answer, a
result that is not as expected) is a :class:`SlfError`, through one subclass per package
(``RigError``, ``CaptureError``, ``ReconstructError``, ``EstimateError``,
``RenderError``); its message names the file, field or shot, what was expected and what
was found. The commands catch this one class and print the message instead of a
traceback; anything else is a bug and keeps its traceback. Expected failures of a part
of the work (a photo whose pose fails, a scan left out) are fields of the stage's
result, not exceptions.
"""

from __future__ import annotations

__all__ = ["RigError", "SlfError"]


class SlfError(Exception):
    """Base of every error the pipeline raises on purpose; see the module docstring."""


class RigError(SlfError):
    """A rig file, device or simulated-world error.

    Parameters
    ----------
    message : str
        Says what, where (file, key, device), what was expected and what was found.
    file, key : str, optional
        The rig file and dotted key at fault, for programs that want them.
    """

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None):
        super().__init__(message)
        self.file = file
        self.key = key
