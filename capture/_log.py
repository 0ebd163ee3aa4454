"""The session log: what every command did to a session, and what the libraries said.

The terminal gets our own messages only: a stage's summary, its warnings, an error in one
line. Everything else a run produces (Python warnings from numpy or scipy, the remarks
libpng makes about a photo, the stages' start, skip and finish lines) goes to
``SESSION/log.txt``, appended, one line per record with the time and the command, so
that an operator reprocessing a session can see afterwards what ran and why, and a bug
report can carry the file.

A command that creates its session (a first capture) has no folder to write to at first:
its records wait in memory and are written once the folder holds a manifest.
"""

from __future__ import annotations

import json
import logging
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from ._session import SESSION_SCHEMA
from .layout import LOG, MANIFEST

__all__ = ["session_log"]

# Loggers whose warnings are ours and belong on the terminal.
_OURS = ("slf", "rigs", "capture", "reconstruct", "estimate", "render")
_QUIET = ("slf.native",)  # ours, but library chatter: the log only


class _Ours(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        top = record.name.split(".")[0]
        return top in _OURS and not record.name.startswith(_QUIET)


class _SessionFile(logging.Handler):
    """Appends records to ``SESSION/log.txt`` once the session exists; until then keeps
    them (a first capture creates its folder)."""

    def __init__(self, root: Path, prog: str):
        super().__init__(logging.INFO)
        self.root = root
        self.prog = prog
        self.pending: list[str] = []
        self.known: bool | None = None  # whether the folder is a session to write to
        self.setFormatter(logging.Formatter("%(message)s"))

    def line(self, level: str, text: str) -> None:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime())
        self.pending.append(f"{stamp}Z {self.prog} {level}: {text}\n")
        self.flush()

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record).replace("\n", "\n    ")
            self.line(record.levelname.lower(), f"{record.name}: {text}")
        except Exception:  # noqa: BLE001 - logging must never stop a run
            self.handleError(record)

    def writable(self) -> bool:
        """The folder is a session of this version (a folder refused as another
        version's, or as no session at all, is not written to)."""
        if self.known is None and (self.root / MANIFEST).is_file():
            try:
                doc = json.loads((self.root / MANIFEST).read_text())
                self.known = isinstance(doc, dict) and doc.get("schema") == SESSION_SCHEMA
            except (OSError, ValueError):
                self.known = False
        return bool(self.known)

    def flush(self) -> None:
        if not self.pending or not self.writable():
            return
        try:
            with open(self.root / LOG, "a", encoding="utf-8") as out:
                out.writelines(self.pending)
            self.pending.clear()
        except OSError:
            pass  # a full disk or a read-only folder: the run's own files matter more


@contextmanager
def session_log(
    prog: str, session: str | Path | None, argv: Sequence[str]
) -> Iterator[Callable[[str, str], None]]:
    """Route logging for one command run: our warnings to the terminal as
    ``PROG: warning: ...``; every record at INFO and above, Python warnings included, to
    the session's log (when ``session`` is given).

    Yields
    ------
    callable(level, text)
        Writes one line to the session's log only (the command's outcome, its error
        message). The log's first line is the command as given.
    """
    root = logging.getLogger()
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(logging.WARNING)
    console.addFilter(_Ours())
    console.setFormatter(logging.Formatter(f"{prog}: warning: %(message)s"))
    handlers: list[logging.Handler] = [console]
    file = _SessionFile(Path(session), prog) if session is not None else None
    if file is not None:
        handlers.append(file)
        file.line("info", " ".join([prog, *map(str, argv)]))
    old_level = root.level
    root.setLevel(logging.INFO)
    for handler in handlers:
        root.addHandler(handler)
    logging.captureWarnings(True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")  # each distinct warning once, into the log
            yield file.line if file is not None else (lambda level, text: None)
    finally:
        logging.captureWarnings(False)
        for handler in handlers:
            root.removeHandler(handler)
        root.setLevel(old_level)
        if file is not None:
            file.flush()
