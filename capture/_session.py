"""The session folder, its manifest, and incremental stage execution.

A session folder holds everything about one capture::

    SESSION/session.json   manifest (this module)
    SESSION/rig.toml       frozen copy of the rig file
    SESSION/capture/       raw captured data (write-once)
    SESSION/reconstruct/   geometry
    SESSION/estimate/      surface light field
    SESSION/render/        renders
    SESSION/ground_truth/  simulator only

The manifest records, for every pipeline stage, the config, the hashes of the input and output
files and the code version of its latest run. `run_stage` uses that record to skip a stage whose
config, inputs, outputs and code are unchanged, and says why whenever it does run one.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import importlib.metadata
import importlib.util
import json
import logging
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ._atomic import (
    TMP_PREFIX,
    StrPath,
    atomic_write_json,
    plain_json,
    read_jsonl,
    sha256_file,
    sha256_json,
    write_new_bytes,
)
from ._errors import CaptureError

__all__ = [
    "LOCK_NAME",
    "MANIFEST_NAME",
    "SESSION_SCHEMA",
    "Session",
    "SessionError",
    "StageOutput",
    "StageResult",
    "code_version",
    "package_version",
    "read_records",
    "run_stage",
    "stage_status",
]

_log = logging.getLogger("slf")

SESSION_SCHEMA = 1
MANIFEST_NAME = "session.json"
LOCK_NAME = ".lock"

_DIST_NAME = "slf"
_UNKNOWN_VERSION = "0.0.0+unknown"
_HINT = "run slf-capture first to create a session"
_SHORT = 40  # longest value shown in a reason or an error before it is cut
_MAX_LISTED = 4  # most keys or files named in one reason


def read_records(session: Session, rel: str, error: type[Exception]) -> list[dict[str, Any]]:
    """The records of one of the session's JSON Lines files (shots, scans), for a stage
    that reads them.

    While a capture runs, a torn last line is a crash's leftover and is ignored. Once the
    stage that wrote the file has finished, a torn last line means the file was cut short
    afterwards, and the records after the cut would be silently missing: that is an
    ``error`` naming the file, as is a damaged line with records after it.
    """
    path = session.path(rel)
    try:
        records, torn = read_jsonl(path)
    except FileNotFoundError:
        raise error(f"{path}: not found") from None
    except ValueError as exc:  # a damaged line with records after it (names the line)
        raise error(f"{exc}; restore the file from a backup") from None
    writer = session.writer_of(rel) if torn else None
    if writer is not None:
        raise error(
            f"{path}: its last line is cut short, though {writer} finished writing the file: "
            f"records after the cut are missing ({len(records)} complete); restore the file "
            "from a backup"
        )
    return records


class SessionError(CaptureError):
    """A session folder, its manifest or a stage's files are missing or not as expected."""


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------


def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _short(value: Any) -> str:
    """Compact JSON rendering of `value`, cut to `_SHORT` characters."""
    try:
        text = json.dumps(value, sort_keys=True, ensure_ascii=False)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= _SHORT else text[: _SHORT - 3] + "..."


def _found(value: Any) -> str:
    kinds = {dict: "an object", list: "an array", str: "a string", bool: "a boolean"}
    kind = kinds.get(type(value), "a number" if isinstance(value, int | float) else "null")
    return f"{kind} {_short(value)}" if value is not None else "null"


def _listed(items: Sequence[str]) -> str:
    shown = ", ".join(items[:_MAX_LISTED])
    more = len(items) - _MAX_LISTED
    return f"{shown} (+{more} more)" if more > 0 else shown


# --------------------------------------------------------------------------------------------
# Manifest validation
# --------------------------------------------------------------------------------------------

_FIELDS: tuple[tuple[str, type, str], ...] = (
    ("package_version", str, "a string"),
    ("created_utc", str, "a string"),
    ("stages", dict, "an object"),
    ("history", list, "an array"),
)


def _check_schema(path: Path, doc: dict[str, Any]) -> None:
    if "schema" not in doc:
        raise SessionError(
            f"{path}: field 'schema': expected {SESSION_SCHEMA}, found nothing (field missing)"
        )
    schema = doc["schema"]
    if type(schema) is not int:  # bool is an int subclass; true must not pass for 1
        raise SessionError(
            f"{path}: field 'schema': expected {SESSION_SCHEMA}, found {_found(schema)}"
        )
    if schema > SESSION_SCHEMA:
        raise SessionError(
            f"{path}: field 'schema': expected {SESSION_SCHEMA}, found {schema} "
            "(written by a newer version?)"
        )
    if schema < SESSION_SCHEMA:
        raise SessionError(
            f"{path}: field 'schema': expected {SESSION_SCHEMA}, found {schema} "
            "(written by an older version; no migration is available)"
        )


def _check_rig(path: Path, rig: Any) -> None:
    expected = "null or an object with string fields 'name' and 'sha256'"
    if rig is None:
        return
    if not isinstance(rig, dict):
        raise SessionError(f"{path}: field 'rig': expected {expected}, found {_found(rig)}")
    for key in ("name", "sha256"):
        if not isinstance(rig.get(key), str):
            found = _found(rig[key]) if key in rig else "nothing (field missing)"
            raise SessionError(f"{path}: field 'rig.{key}': expected a string, found {found}")


def _validate_manifest(path: Path, doc: Any) -> dict[str, Any]:
    """Check the structure of a parsed manifest; return it or raise `SessionError`."""
    if not isinstance(doc, dict):
        raise SessionError(f"{path}: expected a JSON object at top level, found {_found(doc)}")
    # Schema first: a newer schema may legitimately lack or rename the other fields.
    _check_schema(path, doc)
    for name, kind, described in _FIELDS:
        if name not in doc:
            raise SessionError(
                f"{path}: field '{name}': expected {described}, found nothing (field missing)"
            )
        if not isinstance(doc[name], kind):
            raise SessionError(
                f"{path}: field '{name}': expected {described}, found {_found(doc[name])}"
            )
    if "rig" not in doc:
        raise SessionError(
            f"{path}: field 'rig': expected null or an object, found nothing (field missing)"
        )
    _check_rig(path, doc["rig"])
    for stage, record in doc["stages"].items():
        if not isinstance(record, dict):
            raise SessionError(
                f"{path}: field 'stages.{stage}': expected an object, found {_found(record)}"
            )
    for i, record in enumerate(doc["history"]):
        if not isinstance(record, dict):
            raise SessionError(
                f"{path}: field 'history[{i}]': expected an object, found {_found(record)}"
            )
    return doc


# --------------------------------------------------------------------------------------------
# Locking
# --------------------------------------------------------------------------------------------


def _read_holder(fd: int) -> tuple[int | None, str]:
    """The lock file's pid (None if unreadable) and what the holder said it is doing."""
    try:
        first, _, purpose = os.pread(fd, 256, 0).decode("utf-8").strip().partition("\n")
        return int(first), purpose.strip()
    except (OSError, ValueError, UnicodeDecodeError):
        return None, ""  # holder has not written its pid yet, or the file is junk


def _acquire_lock(lock_path: Path, root: Path, purpose: str = "") -> int:
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid, doing = _read_holder(fd)
        os.close(fd)
        who = "another Session in this process" if pid == os.getpid() else "another process"
        raise SessionError(
            f"session {root} is in use by {who} (pid {pid if pid is not None else 'unknown'}"
            + (f", {doing}" if doing else "")
            + f"); run this again when it has finished; lock file {lock_path}"
        ) from None
    except OSError as exc:
        os.close(fd)
        raise SessionError(f"{lock_path}: cannot lock the session: {exc.strerror}") from exc
    # The pid and purpose are only hints for the error message above; failing to write
    # them is harmless.
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n{purpose}\n".encode(), 0)
    return fd


def _release_lock(fd: int) -> None:
    # Truncate rather than delete: unlinking a flock'ed file lets a third process lock a new
    # inode while a second still holds the old one.
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
    try:
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------
# Session
# --------------------------------------------------------------------------------------------


def _is_debris(name: str) -> bool:
    # Files this module may leave behind in a folder that never became a session.
    return name == LOCK_NAME or name.startswith(TMP_PREFIX)


def _create_session(root: Path) -> None:
    manifest_path = root / MANIFEST_NAME
    if root.exists() and not root.is_dir():
        raise SessionError(f"{root}: expected a session folder, found a file")
    if manifest_path.exists():
        return  # already a session: open it as it is
    if root.is_dir() and any(not _is_debris(p.name) for p in root.iterdir()):
        # Refuse to turn an arbitrary folder (a home directory, a photo dump) into a session.
        raise SessionError(
            f"{root}: expected an empty folder or an existing session, "
            f"found a non-empty folder without {MANIFEST_NAME}"
        )
    initial = {
        "schema": SESSION_SCHEMA,
        "package_version": package_version(),
        "created_utc": _utc_now(),
        "rig": None,
        "stages": {},
        "history": [],
    }
    data = (json.dumps(initial, indent=2) + "\n").encode("utf-8")
    # write-once so two processes creating the same session cannot clobber each other.
    with contextlib.suppress(FileExistsError):
        write_new_bytes(manifest_path, data)


class Session:
    """A session folder and its manifest.

    Create instances with `Session.open`. An instance is not thread-safe.

    Attributes
    ----------
    root : Path
        Absolute, resolved path of the session folder.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self._lock_fd: int | None = None

    def __repr__(self) -> str:
        return f"Session({str(self.root)!r})"

    @classmethod
    def open(cls, root: StrPath, *, create: bool = False) -> Session:
        """Open the session folder at `root`, optionally creating it.

        Parameters
        ----------
        root : str or os.PathLike
            The session folder.
        create : bool, default False
            Create the folder and an initial manifest if there is none. An existing session
            is opened unchanged; a non-empty folder that is not a session is refused.

        Returns
        -------
        Session

        Raises
        ------
        SessionError
            If the folder or its manifest is missing (without `create`), or the manifest is
            invalid JSON, has another schema, or lacks or mistypes a field.
        """
        path = Path(root).expanduser().resolve()
        if create:
            _create_session(path)
        elif not path.is_dir():
            raise SessionError(f"{path}: session folder not found ({_HINT})")
        elif not (path / MANIFEST_NAME).is_file():
            raise SessionError(
                f"{path / MANIFEST_NAME}: not found, so {path} is not a session folder ({_HINT})"
            )
        session = cls(path)
        session.manifest()  # validate now rather than at the first stage
        return session

    @property
    def manifest_path(self) -> Path:
        """Path of ``session.json``."""
        return self.root / MANIFEST_NAME

    def path(self, rel: StrPath) -> Path:
        """Absolute path of the session-relative path `rel`.

        Raises
        ------
        SessionError
            If `rel` is absolute or climbs out of the session with ``..``.
        """
        text = os.fspath(rel)
        if os.path.isabs(text):
            raise SessionError(
                f"{self.root}: path {text!r}: expected a path relative to the session folder, "
                "found an absolute path"
            )
        norm = os.path.normpath(text)
        if norm == os.pardir or norm.startswith(os.pardir + os.sep):
            raise SessionError(
                f"{self.root}: path {text!r}: expected a path inside the session folder, "
                "found one that escapes it with '..'"
            )
        return self.root if norm == os.curdir else self.root / norm

    def rel(self, path: StrPath) -> str:
        """Session-relative POSIX form of `path`.

        A relative `path` is taken as session-relative (not relative to the working
        directory); an absolute one must lie inside the session.

        Raises
        ------
        SessionError
            If `path` lies outside the session.
        """
        given = Path(path)
        if not given.is_absolute():
            return self.path(given).relative_to(self.root).as_posix()
        # Lexical first so a symlink inside the session keeps its own name; resolved second
        # so a path spelled through a symlinked parent of the session still matches.
        for candidate in (Path(os.path.normpath(given)), given.resolve()):
            with contextlib.suppress(ValueError):
                return candidate.relative_to(self.root).as_posix()
        raise SessionError(
            f"{given}: expected a path inside session {self.root}, found one outside it"
        )

    def manifest(self) -> dict[str, Any]:
        """Read and validate ``session.json`` afresh.

        Raises
        ------
        SessionError
            If it is missing, not valid JSON, or not a valid manifest.
        """
        path = self.manifest_path
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise SessionError(f"{path}: not found ({_HINT})") from None
        try:
            doc = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise SessionError(
                f"{path}: expected a JSON manifest, found invalid UTF-8 at byte {exc.start}"
            ) from None
        except json.JSONDecodeError as exc:
            raise SessionError(
                f"{path}: expected a JSON manifest, found invalid JSON "
                f"({exc.msg} at line {exc.lineno} column {exc.colno})"
            ) from None
        return _validate_manifest(path, doc)

    def stage_record(self, name: str) -> dict[str, Any] | None:
        """Latest record of stage `name` (whatever its status), or None if it never ran."""
        return self.manifest()["stages"].get(name)

    def missing_hint(self, rel: str) -> str:
        """The one step to take when ``rel`` is missing (``capture.layout.missing_hint``
        over what this session holds)."""
        from .layout import missing_hint

        return missing_hint(lambda r: self.path(r).exists(), rel)

    def writer_of(self, rel: str) -> str | None:
        """The finished stage whose recorded outputs include ``rel``, or None."""
        for name, record in self.manifest()["stages"].items():
            if record.get("status") == "ok" and rel in (record.get("outputs") or {}):
                return name
        return None

    def set_rig(self, name: str, sha256: str) -> None:
        """Record the rig (its name and the hash of the frozen ``rig.toml``) in the manifest."""
        if not isinstance(name, str) or not isinstance(sha256, str):
            raise TypeError("set_rig: expected string name and sha256")
        self._update_manifest(lambda doc: doc.__setitem__("rig", {"name": name, "sha256": sha256}))

    @contextlib.contextmanager
    def lock(self, purpose: str = "") -> Iterator[None]:
        """Hold an exclusive lock on the session for the duration of the ``with`` block.
        ``purpose`` (say, ``"stage estimate"``) is what another holder's refusal names.

        Re-entrant for this object, so manifest updates can be made from inside a stage body
        that `run_stage` is running. Another `Session` object for the same folder (in this
        process or another) is refused rather than made to wait.

        Raises
        ------
        SessionError
            If another holder has the lock; the message includes its pid.
        """
        if self._lock_fd is not None:
            yield
            return
        fd = _acquire_lock(self.root / LOCK_NAME, self.root, purpose)
        self._lock_fd = fd
        try:
            yield
        finally:
            self._lock_fd = None
            _release_lock(fd)

    def _update_manifest(self, mutate: Callable[[dict[str, Any]], object]) -> dict[str, Any]:
        """Read the manifest, let `mutate` change it in place, and write it back atomically."""
        with self.lock():
            doc = self.manifest()
            mutate(doc)
            _validate_manifest(self.manifest_path, doc)  # never write a manifest we can't read
            atomic_write_json(self.manifest_path, doc)
            return doc

    def _record_stage(self, record: dict[str, Any]) -> None:
        def mutate(doc: dict[str, Any]) -> None:
            doc["history"].append(record)
            doc["stages"][record["stage"]] = record

        self._update_manifest(mutate)


# --------------------------------------------------------------------------------------------
# Versions
# --------------------------------------------------------------------------------------------


def package_version() -> str:
    """Installed version of the ``slf`` distribution, or ``"0.0.0+unknown"``."""
    try:
        return importlib.metadata.version(_DIST_NAME)
    except importlib.metadata.PackageNotFoundError:
        return _UNKNOWN_VERSION


def _package_sources(name: str) -> list[tuple[str, bytes]]:
    spec = importlib.util.find_spec(name)
    if spec is None:
        raise ValueError(f"code_version: package {name!r} not found")
    if spec.submodule_search_locations is None:
        raise ValueError(f"code_version: expected a package, found module {name!r}")
    prefix = name.replace(".", "/")
    sources: list[tuple[str, bytes]] = []
    for location in spec.submodule_search_locations:
        base = Path(location)
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames[:] = [d for d in dirnames if d != "__pycache__" and not d.startswith(".")]
            for filename in filenames:
                if filename.endswith(".py"):
                    file = Path(dirpath, filename)
                    rel = f"{prefix}/{file.relative_to(base).as_posix()}"
                    sources.append((rel, file.read_bytes()))
    return sources


@functools.cache
def code_version(*package_names: str) -> str:
    """Version string that changes whenever the source of the given packages changes.

    Parameters
    ----------
    *package_names : str
        Importable packages (e.g. ``"reconstruct"``); they are located, not imported.

    Returns
    -------
    str
        ``"<package_version>+<12 hex>"``, the hex being the start of a SHA-256 over the sorted
        relative paths and bytes of every ``.py`` file in the packages. Cached per argument
        tuple for the life of the process.

    Raises
    ------
    ValueError
        If no name is given, or a name is not an importable package.
    """
    if not package_names:
        raise ValueError("code_version: expected at least one package name")
    sources = sorted(item for name in sorted(set(package_names)) for item in _package_sources(name))
    digest = hashlib.sha256()
    for rel, data in sources:
        # Length-prefixed so that no shuffling of bytes between path and content collides.
        digest.update(f"{rel}\0{len(data)}\0".encode())
        digest.update(data)
    return f"{package_version()}+{digest.hexdigest()[:12]}"


# --------------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageResult:
    """What `run_stage` did.

    Attributes
    ----------
    name : str
        Stage name.
    status : str
        ``"ran"`` or ``"skipped"`` (a failed body re-raises instead of returning ``"failed"``).
    outputs : tuple of str
        Session-relative output files (for a skip: those of the recorded run).
    summary : dict
        The stage's figures (for a skip: those of the recorded run).
    seconds : float
        Wall time of this call (for a skip: just the up-to-date check).
    reason : str
        Why the stage ran or was skipped, for humans.
    """

    name: str
    status: str
    outputs: tuple[str, ...]
    summary: dict[str, Any]
    seconds: float
    reason: str


@dataclass(frozen=True)
class StageOutput:
    """What a stage body returns.

    Attributes
    ----------
    outputs : sequence of str or Path
        Files the body wrote: absolute inside the session, or session-relative. Directories
        are not allowed; list the files they contain.
    summary : dict
        JSON-able figures (numpy scalars are accepted; NaN and infinities are not).
    """

    outputs: Sequence[str | Path]
    summary: dict[str, Any] = field(default_factory=dict)


def _check_path_list(name: str, what: str, items: object) -> None:
    # A bare string is a Sequence too; iterating it would hash one file per character.
    if isinstance(items, str | os.PathLike):
        raise SessionError(
            f"stage '{name}': {what}: expected a sequence of paths, found a single path {items!r}"
        )


def _normalise_config(name: str, config: Mapping[str, Any]) -> tuple[dict[str, Any], str]:
    try:
        plain = plain_json(dict(config))
    except (TypeError, ValueError) as exc:
        raise SessionError(f"stage '{name}': config: expected JSON-able values, {exc}") from exc
    return plain, sha256_json(plain)


def _hash_inputs(session: Session, name: str, inputs: Sequence[StrPath]) -> dict[str, str]:
    _check_path_list(name, "inputs", inputs)
    hashes: dict[str, str] = {}
    for item in inputs:
        rel = session.rel(item)
        if rel in hashes:
            continue
        file = session.path(rel)
        if file.is_dir():
            raise SessionError(
                f"stage '{name}': input '{rel}': expected a file, found a directory "
                "(list the files it contains)"
            )
        if not file.is_file():
            raise SessionError(
                f"stage '{name}': input '{rel}': expected a file, found nothing at {file} "
                "(run the stage that produces it first)"
            )
        hashes[rel] = sha256_file(file)
    return dict(sorted(hashes.items()))


def _hash_outputs(session: Session, name: str, produced: object) -> tuple[dict[str, str], dict]:
    if not isinstance(produced, StageOutput):
        raise SessionError(
            f"stage '{name}': body: expected a StageOutput, found {type(produced).__name__}"
        )
    _check_path_list(name, "outputs", produced.outputs)
    hashes: dict[str, str] = {}
    for item in produced.outputs:
        rel = session.rel(item)
        file = session.path(rel)
        if file.is_dir():
            raise SessionError(
                f"stage '{name}': output '{rel}': expected a file, found a directory "
                "(list the files it contains)"
            )
        if not file.is_file():
            raise SessionError(
                f"stage '{name}': output '{rel}': expected a file written by the stage, "
                f"found nothing at {file}"
            )
        hashes.setdefault(rel, sha256_file(file))
    try:
        summary = plain_json(dict(produced.summary))
    except (TypeError, ValueError) as exc:
        raise SessionError(
            f"stage '{name}': summary: expected JSON-able values (no NaN or infinity), {exc}"
        ) from exc
    return hashes, summary


_MISSING = object()


def _config_diff(old: Any, new: dict[str, Any]) -> str:
    """Name the top-level config keys that differ, with old -> new values."""
    if not isinstance(old, dict):
        return "config changed (no previous config recorded)"

    def canon(value: Any) -> str:
        return "" if value is _MISSING else json.dumps(value, sort_keys=True)

    def show(value: Any) -> str:
        return "(unset)" if value is _MISSING else _short(value)

    changes = [
        f"{key} {show(old.get(key, _MISSING))} -> {show(new.get(key, _MISSING))}"
        for key in sorted(set(old) | set(new))
        if canon(old.get(key, _MISSING)) != canon(new.get(key, _MISSING))
    ]
    if not changes:
        return "config changed"
    more = len(changes) - _MAX_LISTED
    text = "; ".join(changes[:_MAX_LISTED])
    return f"config changed: {text}" + (f" (+{more} more)" if more > 0 else "")


def _current(
    session: Session,
    record: dict[str, Any] | None,
    config: dict[str, Any],
    config_sha: str,
    inputs: dict[str, str],
    code: str | None,
) -> tuple[bool, str]:
    """Decide from precomputed hashes whether `record` is still current; say why not."""
    if record is None:
        return False, "first run"
    status = record.get("status")
    if status != "ok":
        error = record.get("error")
        return False, f"previous run {status}" + (f" ({error})" if error else "")
    if record.get("config_sha256") != config_sha:
        return False, _config_diff(record.get("config"), config)
    if code is not None and record.get("code_version") != code:
        return False, f"code changed: {record.get('code_version')} -> {code}"
    old_inputs = record.get("inputs") or {}
    added = [rel for rel in inputs if rel not in old_inputs]
    removed = [rel for rel in old_inputs if rel not in inputs]
    if added or removed:
        parts = ([f"added {_listed(added)}"] if added else []) + (
            [f"removed {_listed(removed)}"] if removed else []
        )
        return False, "inputs changed: " + "; ".join(parts)
    changed = [rel for rel, sha in inputs.items() if old_inputs[rel] != sha]
    if changed:
        return False, f"input changed: {_listed(changed)}"
    for rel, sha in (record.get("outputs") or {}).items():
        file = session.path(rel)
        if not file.is_file():
            return False, f"output missing: {rel}"
        if sha256_file(file) != sha:
            return False, f"output modified: {rel}"
    if code is None:
        return True, "up to date (config and inputs unchanged)"
    return True, "up to date (config, inputs and code unchanged)"


def stage_status(
    session: Session,
    name: str,
    config: Mapping[str, Any],
    inputs: Sequence[StrPath],
    *,
    code_version: str | None,
) -> tuple[bool, str]:
    """Whether stage `name` is up to date, and why (not).

    Parameters
    ----------
    session : Session
    name : str
        Stage name.
    config : Mapping
        The stage's JSON-able configuration.
    inputs : sequence of str or Path
        Input files, absolute inside the session or session-relative.
    code_version : str or None
        Current code version of the stage; None to ignore code changes (for data
        acquisition, which must never be redone just because the code changed).

    Returns
    -------
    is_current : bool
        True iff the latest record is "ok" with the same config hash, code version, input set
        and input hashes, and every recorded output still exists with its recorded hash.
    reason : str
        E.g. ``"first run"``, ``"config changed: num_shots 100 -> 120"``,
        ``"input changed: capture/shots.jsonl"``, ``"output missing: reconstruct/merged.ply"``,
        ``"code changed: ..."`` or ``"up to date (...)"``.

    Raises
    ------
    SessionError
        If an input is missing, is a directory or lies outside the session, or the config is
        not JSON-able.
    """
    plain, config_sha = _normalise_config(name, config)
    hashes = _hash_inputs(session, name, inputs)
    return _current(session, session.stage_record(name), plain, config_sha, hashes, code_version)


def _stage_record(
    *,
    name: str,
    status: str,
    config: dict[str, Any],
    config_sha: str,
    code: str | None,
    inputs: dict[str, str],
    outputs: dict[str, str],
    started: str,
    seconds: float,
    summary: dict[str, Any],
    reason: str,
) -> dict[str, Any]:
    return {
        "stage": name,
        "status": status,
        "config": config,
        "config_sha256": config_sha,
        "code_version": code,
        "inputs": inputs,
        "outputs": outputs,
        "started_utc": started,
        "finished_utc": _utc_now(),
        "seconds": round(seconds, 3),
        "summary": summary,
        "reason": reason,
    }


def run_stage(
    session: Session,
    name: str,
    config: Mapping[str, Any],
    inputs: Sequence[StrPath],
    body: Callable[[], StageOutput],
    *,
    force: bool = False,
    code_version: str | None = None,
) -> StageResult:
    """Run stage `name` unless it is up to date, and record the run in the manifest.

    Parameters
    ----------
    session : Session
    name : str
        Stage name, the key in the manifest's ``stages``.
    config : Mapping
        The stage's JSON-able configuration; part of the up-to-date check.
    inputs : sequence of str or Path
        Files the stage reads (absolute inside the session, or session-relative).
    body : callable
        Does the work and returns a `StageOutput` naming the files it wrote. Called with the
        session lock held; it may use this `session` object (the lock is re-entrant) but not
        another `Session` opened on the same folder.
    force : bool, default False
        Run even if up to date.
    code_version : str or None, default None
        See `stage_status`. Pass `code_version(...)` for computing stages.

    Returns
    -------
    StageResult
        ``status="skipped"`` (body not called) or ``status="ran"``.

    Raises
    ------
    SessionError
        Before anything runs: if the session is locked or an input is missing. After the body:
        if it returned something other than a `StageOutput`, a missing file or a directory,
        or an unserialisable summary (recorded as a failed run).
    BaseException
        Whatever the body raised, re-raised after recording a ``"failed"`` (or, for
        KeyboardInterrupt, ``"interrupted"``) record with an ``"error"`` field.
    """
    t0 = time.perf_counter()
    with session.lock(f"running its {name} stage since {_utc_now()}"):
        plain, config_sha = _normalise_config(name, config)
        inputs_sha = _hash_inputs(session, name, inputs)
        if force:
            reason = "forced (--force)"
        else:
            record = session.stage_record(name)
            current, reason = _current(session, record, plain, config_sha, inputs_sha, code_version)
            if reason.startswith(("output modified", "output missing")):
                # Changed or removed behind the manifest's back: say so before replacing it.
                _log.warning(
                    "%s: %s since the stage wrote it (its hash differs from the manifest's); "
                    "the stage runs again and replaces it",
                    name, reason.replace("output modified", "modified").replace(
                        "output missing", "missing"),
                )  # fmt: skip
            if current and record is not None:
                _log.info("%s: skipped, up to date", name)
                return StageResult(
                    name=name,
                    status="skipped",
                    outputs=tuple(record.get("outputs") or {}),
                    summary=dict(record.get("summary") or {}),
                    seconds=time.perf_counter() - t0,
                    reason=reason,
                )
        common = {
            "name": name,
            "config": plain,
            "config_sha": config_sha,
            "code": code_version,
            "inputs": inputs_sha,
            "reason": reason,
        }
        started = _utc_now()
        t_start = time.perf_counter()
        _log.info("%s: runs (%s)", name, reason)
        try:
            outputs_sha, summary = _hash_outputs(session, name, body())
        except BaseException as exc:
            status = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
            failed = _stage_record(
                status=status,
                outputs={},
                started=started,
                seconds=time.perf_counter() - t_start,
                summary={},
                **common,
            )
            failed["error"] = f"{type(exc).__name__}: {exc}"
            _log.info("%s: %s: %s", name, status, failed["error"])
            try:
                session._record_stage(failed)
            except Exception as record_exc:  # never let bookkeeping hide the real error
                exc.add_note(f"also failed to record this in {session.manifest_path}: {record_exc}")
            raise
        seconds = time.perf_counter() - t_start
        _log.info("%s: done in %.1f s: %s", name, seconds, json.dumps(plain_json(summary)))
        session._record_stage(
            _stage_record(
                status="ok",
                outputs=outputs_sha,
                started=started,
                seconds=seconds,
                summary=summary,
                **common,
            )
        )
        return StageResult(
            name=name,
            status="ran",
            outputs=tuple(outputs_sha),
            summary=summary,
            seconds=seconds,
            reason=reason,
        )
