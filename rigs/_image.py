"""Image files decoded with OpenCV, the native libraries' own messages caught.

libpng and libjpeg write their complaints straight to the process's standard error
(file descriptor 2), beside and in between our own messages: a cut-short PNG prints
``libpng error: Read Error`` and OpenCV's log adds ``[ERROR:0@0.05] global grfmt_png.cpp``.
Worse, a cut-short JPEG *decodes*: libjpeg warns "Premature end of JPEG file" and fills
the missing rows with grey, which a light field would take as photographed colour. So
every decode runs with file descriptor 2 redirected to a temporary file; what the
libraries said becomes part of our one error message (or, for a decode that succeeded
with a benign remark, a line of the session log), and a decode the library warned was
incomplete is refused.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ._errors import SlfError

__all__ = ["ImageError", "decode_image", "native_stderr", "read_image"]

log = logging.getLogger("slf.native")
_lock = threading.Lock()

# libjpeg's warnings that mean "the picture is not all there".
_INCOMPLETE = ("premature end", "corrupt jpeg data", "truncated", "bogus", "invalid")


class ImageError(SlfError):
    """An image file that is missing, cut short, or not an image."""


@contextmanager
def native_stderr() -> Iterator[list[str]]:
    """Collect what native code writes to file descriptor 2 while the block runs.

    Yields
    ------
    list of str
        Filled, once the block has finished, with the non-blank lines written.
    """
    lines: list[str] = []
    with _lock, tempfile.TemporaryFile() as sink:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode("utf-8", "replace")
            lines.extend(line.strip() for line in text.splitlines() if line.strip())


def decode_image(data: bytes, flags: int, *, source: str) -> np.ndarray:
    """Decode PNG or JPEG bytes with ``cv2.imdecode``, refusing a damaged picture.

    Parameters
    ----------
    data : bytes
        The file's contents.
    flags : int
        ``cv2.IMREAD_*``.
    source : str
        Named in messages (the file's path).

    Returns
    -------
    ndarray
        As ``cv2.imdecode`` returns it (BGR order for colour).

    Raises
    ------
    ImageError
        Nothing decodes, or the library said the data ended early or is corrupt.
    """
    import cv2

    with native_stderr() as said:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    reason = "; ".join(said)
    if image is None or any(word in reason.lower() for word in _INCOMPLETE):
        detail = f" ({_plain(reason)})" if reason else ""
        raise ImageError(
            f"{source}: cannot read as an image: expected a complete PNG or JPEG, found "
            f"{len(data)} bytes that do not decode{detail}; the file is cut short or "
            "damaged"
        )
    for line in said:
        log.info("%s: %s", source, line)
    return image


def read_image(path: str | Path, flags: int | None = None) -> np.ndarray:
    """Read an image file (``cv2.IMREAD_UNCHANGED`` unless ``flags``); see
    :func:`decode_image`. A missing or unreadable file is an :class:`ImageError`."""
    import cv2

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ImageError(f"{path}: image missing") from None
    except OSError as exc:
        raise ImageError(f"{path}: cannot read: {exc.strerror}") from None
    return decode_image(data, cv2.IMREAD_UNCHANGED if flags is None else flags, source=str(path))


def _plain(reason: str) -> str:
    """OpenCV's log prefix (``[ERROR:0@0.052] global grfmt_png.cpp:296 readHeader``) off."""
    out = []
    for part in reason.split("; "):
        if part.startswith("[") and "]" in part:
            part = part.split("]", 1)[1].strip()
            words = part.split(" ", 3)
            if len(words) == 4 and words[0] == "global":
                part = words[3]
        out.append(part)
    return "; ".join(out)
