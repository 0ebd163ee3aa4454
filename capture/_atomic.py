"""Crash-safe file primitives for session data.

Every file a session writes goes through one of these functions so that a crash, a power cut or
a Ctrl-C at any moment leaves either the old content or the new content on disk, never a mix.
Temporary files are created next to their target (``os.replace`` is only atomic within one file
system) and are named ``.tmp-<target>.<random>`` so that leftovers can be recognised and cleaned.

POSIX only: durability relies on ``os.fsync`` of directories and ``os.link``.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import secrets
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeAlias

from ._errors import CaptureError

__all__ = [
    "TMP_PREFIX",
    "WriteError",
    "append_jsonl",
    "atomic_write_bytes",
    "atomic_write_files",
    "atomic_write_json",
    "atomic_write_text",
    "plain_json",
    "read_json",
    "read_jsonl",
    "sha256_bytes",
    "sha256_file",
    "sha256_json",
    "write_new_bytes",
]

StrPath: TypeAlias = str | os.PathLike[str]

#: Prefix of every temporary file this module creates; anything starting with it is debris.
TMP_PREFIX = ".tmp-"

_BLOCK = 1 << 20  # 1 MiB: large enough to stream fast, small enough to never matter for memory
_O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_MAX_TMP_STEM = 200  # keeps ".tmp-<name>.<hex>" under the usual 255-byte NAME_MAX


class WriteError(OSError, CaptureError):
    """A session file could not be written (disk full, read-only, permissions...).

    An `OSError` (``errno``, ``filename`` as the failed call set them) and a
    `CaptureError`, so every command reports it as an error naming the file rather than
    with a traceback. The target keeps its previous content (or stays absent).
    """

    def __init__(self, target: Path, exc: OSError, kept: str) -> None:
        code = exc.errno
        name = errno.errorcode.get(code, "") if code is not None else ""
        why = exc.strerror or str(exc) or type(exc).__name__
        self.message = f"{target}: cannot write: {why}" + (f" ({name})" if name else "")
        self.message += f"; {kept}"
        super().__init__(code, self.message, str(target))

    def __str__(self) -> str:
        return self.message


def _write_error(target: Path, exc: OSError, others: int = 0) -> WriteError:
    kept = "its previous content is kept" if os.path.lexists(target) else "nothing was written"
    if others == 1:
        kept += ", and the file written with it was not replaced either"
    elif others:
        kept += f", and none of the {others} files written with it was replaced"
    return WriteError(target, exc, kept)


# --------------------------------------------------------------------------------------------
# JSON helpers
# --------------------------------------------------------------------------------------------


def _json_default(obj: Any) -> Any:
    # numpy scalars and arrays (and anything array-like) expose tolist(); accepting them here
    # spares every stage from converting its figures by hand, without importing numpy.
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def _dumps_compact(obj: Any, *, sort_keys: bool = False) -> str:
    return json.dumps(
        obj, separators=(",", ":"), sort_keys=sort_keys, allow_nan=False, default=_json_default
    )


def plain_json(obj: Any) -> Any:
    """Return a copy of `obj` made only of plain JSON values.

    Tuples become lists, numpy scalars and arrays become numbers and lists (via ``tolist()``).

    Parameters
    ----------
    obj : Any
        A JSON-able value.

    Returns
    -------
    Any
        ``json.loads(json.dumps(obj))``.

    Raises
    ------
    TypeError
        If `obj` holds something JSON cannot represent.
    ValueError
        If `obj` holds NaN or an infinity (JSON has no spelling for them).
    """
    return json.loads(_dumps_compact(obj))


# --------------------------------------------------------------------------------------------
# Low-level helpers
# --------------------------------------------------------------------------------------------


def _fsync_dir(directory: Path) -> None:
    # A rename or link is only durable once the directory entry itself reaches the disk.
    fd = os.open(directory, os.O_RDONLY | _O_CLOEXEC)
    try:
        # Some file systems (certain network mounts) refuse fsync on directories; the data
        # itself is already synced, so there is nothing better to do than carry on.
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def _makedirs(directory: Path) -> None:
    """Create `directory` and missing parents, syncing each new entry into its parent."""
    missing: list[Path] = []
    probe = directory
    while not probe.exists():
        missing.append(probe)
        if probe.parent == probe:
            break
        probe = probe.parent
    for new_dir in reversed(missing):
        with contextlib.suppress(FileExistsError):  # another process may race us; that is fine
            new_dir.mkdir()
        _fsync_dir(new_dir.parent)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


def _remove_quietly(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


def _write_temp(directory: Path, name: str, data: bytes) -> Path:
    """Write `data` to a new synced temporary file in `directory` and return its path."""
    stem = name[:_MAX_TMP_STEM]
    while True:
        tmp = directory / f"{TMP_PREFIX}{stem}.{secrets.token_hex(4)}"
        try:
            # 0o666 rather than mkstemp's 0o600 so the final file honours the user's umask
            # like any ordinarily created file.
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_CLOEXEC, 0o666)
        except FileExistsError:
            continue
        break
    try:
        try:
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
    except BaseException:
        _remove_quietly(tmp)
        raise
    return tmp


# --------------------------------------------------------------------------------------------
# Whole-file writes
# --------------------------------------------------------------------------------------------


def atomic_write_bytes(path: StrPath, data: bytes) -> None:
    """Replace the file at `path` with `data`, atomically and durably.

    The data goes to a temporary file in the same directory, which is synced and then renamed
    onto the target; the directory is synced last. Parent directories are created as needed.

    Parameters
    ----------
    path : str or os.PathLike
        Target file. Any existing file there is replaced.
    data : bytes
        New content.

    Raises
    ------
    WriteError
        If the data cannot be written (a full disk, say): names the file; the target keeps
        its previous content.

    Notes
    -----
    On any exception (including KeyboardInterrupt) the temporary file is removed and the
    target keeps its previous content.
    """
    atomic_write_files([(path, data)])


def atomic_write_files(items: Sequence[tuple[StrPath, bytes]]) -> None:
    """Replace several files together: all of them, or (on an error) none.

    Every file's data is written and synced to a temporary file first; only when all of
    them are on disk are they renamed onto their targets. A stage whose outputs belong
    together (a mesh and its subdivision, a light field and its report) so never leaves a
    new one beside an old one when the disk fills or the process is stopped while writing.
    (A crash between two of the renames, which need no space, can still leave a mix.)

    Parameters
    ----------
    items : sequence of (path, bytes)
        Targets (distinct) and their new content; parents are created as needed.

    Raises
    ------
    WriteError
        Naming the file that could not be written; no target has been replaced.
    """
    targets = [Path(path) for path, _ in items]
    if len(set(targets)) != len(targets):
        raise ValueError(f"atomic_write_files: the same target twice in {targets}")
    temps: list[Path] = []
    try:
        for target, (_, data) in zip(targets, items, strict=True):
            try:
                _makedirs(target.parent)
                temps.append(_write_temp(target.parent, target.name, data))
            except OSError as exc:
                raise _write_error(target, exc, len(items) - 1) from exc
        for target, tmp in zip(targets, temps, strict=True):
            try:
                os.replace(tmp, target)
            except OSError as exc:
                raise _write_error(target, exc, len(items) - 1) from exc
    except BaseException:
        for tmp in temps:
            _remove_quietly(tmp)
        raise
    for directory in dict.fromkeys(target.parent for target in targets):
        _fsync_dir(directory)


def atomic_write_text(path: StrPath, text: str) -> None:
    """Replace the file at `path` with `text` encoded as UTF-8; see `atomic_write_bytes`."""
    atomic_write_bytes(path, text.encode("utf-8"))


def read_json(path: StrPath, error: type[Exception], *, rerun: str = "") -> Any:
    """The JSON document at ``path``; a missing, unreadable, truncated or corrupted file
    raises ``error`` naming the file and, with ``rerun``, the command that writes it
    again (``"slf-estimate SESSION --force"``)."""
    hint = f"; write it again with {rerun}" if rerun else ""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: not found{hint}") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise error(f"{path}: cannot read as JSON, damaged or cut short ({exc}){hint}") from None


def atomic_write_json(path: StrPath, obj: Any) -> None:
    """Replace the file at `path` with `obj` as indented JSON plus a trailing newline.

    Parameters
    ----------
    path : str or os.PathLike
        Target file.
    obj : Any
        JSON-able value (numpy scalars and arrays are accepted via ``tolist()``).

    Raises
    ------
    ValueError
        If `obj` contains NaN or an infinity; the file is left untouched.
    TypeError
        If `obj` is not JSON-able; the file is left untouched.
    """
    # Serialise first so a bad value never costs the existing file.
    text = json.dumps(obj, indent=2, allow_nan=False, default=_json_default) + "\n"
    atomic_write_text(path, text)


def write_new_bytes(path: StrPath, data: bytes) -> None:
    """Create the file at `path` with `data`, refusing to overwrite anything.

    Used for captured data, which must never be replaced once written. The data is written
    and synced to a temporary file which is then hard-linked to the target; ``link`` fails if
    the target exists, so two racing writers cannot both succeed and a crash never leaves a
    partial target.

    Parameters
    ----------
    path : str or os.PathLike
        Target file; must not exist.
    data : bytes
        Content.

    Raises
    ------
    FileExistsError
        If `path` already exists (checked before writing and again, race-free, by the link).
    WriteError
        If the data cannot be written (a full disk), or the file system does not support
        hard links (e.g. FAT/exFAT); nothing is left at `path`.
    """
    target = Path(path)
    if os.path.lexists(target):
        raise FileExistsError(_exists_message(target))
    try:
        _makedirs(target.parent)
        tmp = _write_temp(target.parent, target.name, data)
    except OSError as exc:
        raise _write_error(target, exc) from exc
    try:
        os.link(tmp, target)
    except FileExistsError:
        raise FileExistsError(_exists_message(target)) from None
    except OSError as exc:
        raise _write_error(target, exc) from exc
    finally:
        _remove_quietly(tmp)
    _fsync_dir(target.parent)


def _exists_message(target: Path) -> str:
    return f"{target}: refusing to overwrite an existing file (captured data is write-once)"


# --------------------------------------------------------------------------------------------
# JSON Lines
# --------------------------------------------------------------------------------------------


def _parse_line(raw: bytes) -> tuple[dict[str, Any] | None, str]:
    """Parse one JSONL line; return ``(record, "")`` or ``(None, why it is not a record)``."""
    try:
        value = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        return None, "invalid UTF-8"
    except json.JSONDecodeError as exc:
        return None, f"invalid JSON ({exc.msg} at column {exc.colno})"
    if not isinstance(value, dict):
        return None, f"expected a JSON object, found {type(value).__name__}"
    return value, ""


def _last_line_start(fd: int, size: int) -> int:
    """Offset just after the last newline in the first `size` bytes of `fd` (0 if none)."""
    pos = size
    while pos > 0:
        n = min(_BLOCK, pos)
        pos -= n
        i = os.pread(fd, n, pos).rfind(b"\n")
        if i >= 0:
            return pos + i + 1
    return 0


def _repair_torn_tail(fd: int) -> None:
    # A crash mid-append can leave a last line without its newline. Appending straight after
    # it would glue the new record onto the fragment and turn it into a bad *middle* line,
    # which read_jsonl rejects. So: a complete record missing only its newline gets one; a
    # fragment (which read_jsonl would ignore anyway) is cut off.
    size = os.fstat(fd).st_size
    if size == 0 or os.pread(fd, 1, size - 1) == b"\n":
        return
    start = _last_line_start(fd, size)
    record, _ = _parse_line(os.pread(fd, size - start, start))
    if record is not None:
        _write_all(fd, b"\n")
    else:
        os.ftruncate(fd, start)


def append_jsonl(path: StrPath, obj: Mapping[str, Any]) -> None:
    """Append `obj` to the JSON Lines file at `path` as one compact line, durably.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.jsonl`` file; created (with parents) if missing.
    obj : Mapping
        One record. Must be a JSON object so that `read_jsonl` can read it back.

    Raises
    ------
    TypeError
        If `obj` is not a mapping or is not JSON-able.
    ValueError
        If `obj` contains NaN or an infinity.
    WriteError
        If the line cannot be written (names the file; earlier records are kept).

    Notes
    -----
    The line is written with a single ``write`` on an ``O_APPEND`` descriptor and synced
    before returning. A torn last line left by an earlier crash is repaired first (see
    `read_jsonl`): a fragment that is not a complete record is truncated away.
    """
    if not isinstance(obj, Mapping):
        raise TypeError(f"{path}: expected a mapping to append, found {type(obj).__name__}")
    line = (_dumps_compact(dict(obj)) + "\n").encode("utf-8")
    target = Path(path)
    created = not os.path.lexists(target)
    try:
        _makedirs(target.parent)
        fd = os.open(target, os.O_RDWR | os.O_APPEND | os.O_CREAT | _O_CLOEXEC, 0o666)
        try:
            _repair_torn_tail(fd)
            _write_all(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        # A part of the line may be on disk: a torn last line, which read_jsonl ignores
        # and the next append cuts off.
        raise WriteError(
            target, exc, "the records before this one are kept (a torn last line is ignored)"
        ) from exc
    if created:
        _fsync_dir(target.parent)


def read_jsonl(path: StrPath) -> tuple[list[dict[str, Any]], int]:
    """Read a JSON Lines file written by `append_jsonl`.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.jsonl`` file.

    Returns
    -------
    records : list of dict
        Every valid record, in file order. Blank lines are skipped.
    ignored : int
        Number of invalid lines at the end of the file that were ignored. A crash during an
        append can leave a partial last line; it is not data, so it is dropped here.

    Raises
    ------
    FileNotFoundError
        If `path` does not exist.
    ValueError
        If an invalid line is followed by a valid one: that is corruption, not a torn write.
        The message names the file and the (1-based) line number.
    """
    source = Path(path)
    records: list[dict[str, Any]] = []
    pending_bad: list[tuple[int, str]] = []  # invalid lines not (yet) followed by a valid one
    for lineno, raw in enumerate(source.read_bytes().split(b"\n"), start=1):
        if not raw.strip():
            continue
        record, why = _parse_line(raw)
        if record is None:
            pending_bad.append((lineno, why))
            continue
        if pending_bad:
            bad_lineno, bad_why = pending_bad[0]
            raise ValueError(
                f"{source}: line {bad_lineno}: {bad_why}; only a torn last line is tolerated, "
                f"but valid records follow it (line {lineno})"
            )
        records.append(record)
    return records, len(pending_bad)


# --------------------------------------------------------------------------------------------
# Hashing
# --------------------------------------------------------------------------------------------


def sha256_bytes(data: bytes) -> str:
    """Return ``"sha256:<hex>"`` of `data`."""
    return "sha256:" + hashlib.sha256(data).hexdigest()


def sha256_file(path: StrPath) -> str:
    """Return ``"sha256:<hex>"`` of the file at `path`, streamed in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_BLOCK):
            digest.update(block)
    return "sha256:" + digest.hexdigest()


def sha256_json(obj: Any) -> str:
    """Return ``"sha256:<hex>"`` of the canonical JSON form of `obj`.

    Canonical means sorted keys and ``(",", ":")`` separators, so equal values hash equally
    whatever their key order; tuples hash like lists.

    Raises
    ------
    TypeError, ValueError
        As `plain_json`.
    """
    return sha256_bytes(_dumps_compact(obj, sort_keys=True).encode("utf-8"))
