"""What the two imports of data captured elsewhere share: helpers, perturbation, machinery.

Two datasets can be imported into a session, each by a pure parser (text in, frozen
dataclasses out), its inverse writer (so tests and benchmarks can make perturbed copies,
with `perturb_poses`), and a thin stage: Stanford range scans (``_import_stanford.py``,
stage ``import-scans``) and Middlebury multi-view photos (``_import_middlebury.py``, stage
``import-photos``). This module holds what both use: the small parsing and writing
helpers, `perturb_poses` (scans and cameras alike), the session files the imports write,
and `_run_import`, which writes each file and its record the way the capture stage does.

Nothing captured is overwritten: an import refuses a session whose scans (or photos) came
from the capture stage or from a different import; ``force`` re-imports over an earlier
*import* only, after moving its files to ``superseded/<UTC>/``.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ._atomic import TMP_PREFIX, append_jsonl, read_jsonl, sha256_file, write_new_bytes
from ._errors import CaptureError
from ._run import INTRINSICS, SCANS, SHOTS
from ._session import Session, StageOutput, StageResult, run_stage, stage_status
from .layout import IMAGES_DIR, IMPORT_PHOTOS, IMPORT_SCANS, SCANS_DIR

__all__ = ["IMPORT_PHOTOS", "IMPORT_SCANS", "perturb_poses"]

#: Session files naming where imported data came from (original name -> index).


ROTATION_TOL = 1e-4  # max |R R^T - I| accepted from a par file (templeR: 7e-16)


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------


def _utc() -> str:
    # Same format as the capture stage's records.
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _matrix(m: np.ndarray) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(m)]


def _frozen(array: np.ndarray) -> np.ndarray:
    # Dataclasses below are frozen; make their arrays read-only too so that a caller cannot
    # change a parsed pose behind the dataclass's back.
    out = np.array(array, dtype=np.float64)
    out.flags.writeable = False
    return out


def _number(word: str, *, source: str, line: int, field: str, what: str) -> float:
    try:
        value = float(word)
    except ValueError:
        raise CaptureError(
            f"{source}: line {line}: field '{field}' of {what}: expected a number, found {word!r}"
        ) from None
    if not math.isfinite(value):
        raise CaptureError(
            f"{source}: line {line}: field '{field}' of {what}: expected a finite number, "
            f"found {word!r}"
        )
    return value


def _num(x: float) -> str:
    # Shortest text that reads back as the same float: writers round-trip exactly.
    return repr(float(x))


def _check_rigid(a_from_b: np.ndarray, what: str, tol: float = ROTATION_TOL) -> np.ndarray:
    m = np.asarray(a_from_b, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"{what}: expected a (4, 4) transform, found shape {m.shape}")
    r = m[:3, :3]
    err = float(np.abs(r @ r.T - np.eye(3)).max())
    if err > tol or np.linalg.det(r) <= 0 or not np.allclose(m[3], [0, 0, 0, 1]):
        raise ValueError(
            f"{what}: expected a rigid transform (rotation within {tol:g}, last row 0 0 0 1), "
            f"found max |R R^T - I| = {err:.3g}, det {np.linalg.det(r):.6g}, last row {m[3]}"
        )
    return m


# --------------------------------------------------------------------------------------------
# Perturbation (tests and benchmarks)
# --------------------------------------------------------------------------------------------


def perturb_poses(
    world_from_x: Sequence[np.ndarray],
    *,
    rotation_deg: float,
    translation_m: float,
    seed: int,
    keep: Iterable[int] = (0,),
) -> list[np.ndarray]:
    """Rigid poses each turned by an exact angle and shifted by an exact distance.

    Parameters
    ----------
    world_from_x : sequence of (4, 4) float
        Rigid poses (scans or cameras) in the world frame.
    rotation_deg : float
        Angle of each perturbation, about a random axis (uniform on the sphere).
    translation_m : float
        Length of each perturbation's shift, in a random direction, metres.
    seed : int
        Seed of `numpy.random.default_rng`; equal seeds give equal perturbations.
    keep : iterable of int
        Indices returned unchanged (default: the first, the usual reference frame).

    Returns
    -------
    list of (4, 4) float64
        ``[[dR R, t + dt], [0, 1]]``: the frame turns about its own origin (so the rotation
        part differs by exactly `rotation_deg` and the origin moves by exactly
        `translation_m`).
    """
    rng = np.random.default_rng(seed)
    kept = set(keep)
    out = []
    for i, pose in enumerate(world_from_x):
        m = np.array(pose, dtype=np.float64)
        # Draw for every index, kept or not, so the perturbation of scan i does not depend on
        # which other indices are kept.
        axis = rng.normal(size=3)
        direction = rng.normal(size=3)
        if i in kept:
            out.append(m)
            continue
        axis /= np.linalg.norm(axis)
        direction /= np.linalg.norm(direction)
        turn = Rotation.from_rotvec(math.radians(rotation_deg) * axis).as_matrix()
        m[:3, :3] = turn @ m[:3, :3]
        m[:3, 3] = m[:3, 3] + translation_m * direction
        out.append(m)
    return out


# --------------------------------------------------------------------------------------------
# The import machinery shared by scans and photos
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Kind:
    stage: str
    jsonl: str  # capture/scans.jsonl or capture/shots.jsonl
    folder: str  # capture/scans or capture/images
    key: str  # the record field naming the file: "file" or "image"
    marker: str  # a record field only imports write: "source" or "source_name"
    what: str  # "scans" or "photos"
    side_files: tuple[str, ...]  # other outputs, moved aside with the rest by force


_SCANS = _Kind("import-scans", SCANS, SCANS_DIR, "file", "source", "scans", (IMPORT_SCANS,))
_PHOTOS = _Kind(
    "import-photos", SHOTS, IMAGES_DIR, "image", "source_name", "photos",
    (IMPORT_PHOTOS, INTRINSICS),
)  # fmt: skip


@dataclass(frozen=True)
class _Item:
    """One file to import: its bytes, where it goes and its record (without ``time_utc``)."""

    rel: str
    data: bytes
    record: dict[str, Any]


def _existing_records(session: Session, kind: _Kind) -> list[dict[str, Any]]:
    path = session.path(kind.jsonl)
    if not path.exists():
        return []
    try:
        records, _torn = read_jsonl(path)
    except ValueError as exc:
        raise CaptureError(str(exc)) from None
    return records


def _refuse_foreign(session: Session, kind: _Kind, records: list[dict[str, Any]]) -> None:
    """Refuse a session whose scans or photos are not (all) from an import."""
    hint = (
        f"imported {kind.what} never replace captured data (not even with --force): import "
        "into a new session folder"
    )
    captured = [r for r in records if kind.marker not in r]
    if captured:
        raise CaptureError(
            f"{session.root}: holds captured {kind.what} ({len(captured)} records in "
            f"{kind.jsonl} without '{kind.marker}', so they come from the capture stage); {hint}"
        )
    capture = session.stage_record("capture")
    if capture is not None:
        # A finished capture owns the file if it recorded it; an unfinished one may still add
        # to it on --resume.
        owns = kind.jsonl in (capture.get("outputs") or {}) or capture.get("status") != "ok"
        if owns:
            raise CaptureError(
                f"{session.root}: the capture stage ran here (status "
                f"{capture.get('status')!r}) and owns {kind.jsonl}; {hint}"
            )


def _supersede(session: Session, rels: Sequence[str]) -> str | None:
    """Move an earlier import's files to ``superseded/<UTC>/`` (nothing is deleted)."""
    present = [rel for rel in rels if os.path.lexists(session.path(rel))]
    if not present:
        return None
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    target, n = session.path(f"superseded/{stamp}"), 1
    # Two imports superseded within a second (or a capture's --force) must not collide.
    while any(os.path.lexists(target / rel) for rel in present):
        n += 1
        target = session.path(f"superseded/{stamp}-{n}")
    for rel in present:
        destination = target / rel
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(session.path(rel)), str(destination))
    return session.rel(target)


def _same_record(recorded: dict[str, Any], expected: dict[str, Any]) -> bool:
    return {k: v for k, v in recorded.items() if k != "time_utc"} == expected


def _write_items(
    session: Session, kind: _Kind, items: list[_Item], records: list[dict[str, Any]]
) -> int:
    """Write the items not yet recorded; return how many were already there (a resume).

    Each file is complete on disk (write-once) before its line is appended, as in capture.
    """
    done: dict[int, dict[str, Any]] = {}
    for record in records:
        index = int(record["index"])
        if index in done:
            raise CaptureError(f"{session.path(kind.jsonl)}: index {index} is recorded twice")
        if index >= len(items) or not _same_record(record, items[index].record):
            raise CaptureError(
                f"{session.path(kind.jsonl)}: index {index}: the record of an earlier, "
                f"unfinished import does not match this import (another source or pose?); "
                f"rerun with --force to move it to superseded/ and import again"
            )
        file = session.path(record[kind.key])
        if not file.is_file() or sha256_file(file) != record["sha256"]:
            raise CaptureError(
                f"{session.path(kind.jsonl)}: index {index}: {record[kind.key]} is missing or "
                f"differs from its recorded hash; rerun with --force to move the earlier import "
                f"to superseded/ and import again"
            )
        done[index] = record
    # A crash between writing a file and appending its record leaves an unrecorded file; it
    # is our own debris (the original is still at its source), so it goes. (`_run_import`
    # has refused a folder of unrecorded files that no import claims.)
    folder = session.path(kind.folder)
    recorded = {r[kind.key] for r in done.values()}
    if folder.is_dir():
        for path in folder.iterdir():
            if path.is_file() and (session.rel(path) not in recorded):
                path.unlink()
    for index, item in enumerate(items):
        if index in done:
            continue
        write_new_bytes(session.path(item.rel), item.data)
        append_jsonl(session.path(kind.jsonl), {**item.record, "time_utc": _utc()})
    return len(done)


def _run_import(
    session_root: str | Path,
    kind: _Kind,
    config: dict[str, Any],
    build: Callable[[], list[_Item]],
    finish: Callable[[Session, list[_Item]], list[str]],
    *,
    force: bool,
) -> StageResult:
    session = Session.open(session_root, create=True)
    with session.lock():
        records = _existing_records(session, kind)
        _refuse_foreign(session, kind, records)
        previous = session.stage_record(kind.stage)
        current = False
        reason = "first run"
        if previous is not None:
            current, reason = stage_status(session, kind.stage, config, [], code_version=None)
        recorded = {r.get(kind.key) for r in records}
        unrecorded = [
            session.rel(p)
            for p in _files(session.path(kind.folder))
            if not p.name.startswith(TMP_PREFIX) and session.rel(p) not in recorded
        ]
        leftovers = bool(records or unrecorded)
        superseded = None
        if not force and unrecorded and not records and previous is None:
            # No record and no import stage claims these files: they are not our debris.
            raise CaptureError(
                f"{session.root}: holds files no record describes ({', '.join(unrecorded[:3])}"
                f"{' ...' if len(unrecorded) > 3 else ''}); they are left alone: use a new "
                f"session folder, or --force to move them to superseded/ and import"
            )
        if force:
            superseded = _supersede(session, [kind.jsonl, kind.folder, *kind.side_files])
            records = []
        elif leftovers and not current and previous is not None and previous.get("status") == "ok":
            raise CaptureError(
                f"{session.root}: holds imported {kind.what} that do not match this import "
                f"({reason}); imported data is never overwritten: use a new session folder, or "
                f"--force to import again (the earlier import is moved to superseded/, not "
                "deleted)"
            )

        def body() -> StageOutput:
            started = time.perf_counter()
            items = build()  # reads and checks every source before anything is written
            resumed = _write_items(session, kind, items, records)
            outputs = [kind.jsonl, *(item.rel for item in items), *finish(session, items)]
            summary = {
                f"num_{kind.what}": len(items),
                "resumed": resumed,
                "seconds": round(time.perf_counter() - started, 2),
                "superseded": superseded,
            }
            return StageOutput(outputs=outputs, summary=summary)

        return run_stage(session, kind.stage, config, [], body, force=force, code_version=None)


def _files(folder: Path) -> list[Path]:
    return sorted(folder.iterdir()) if folder.is_dir() else []
