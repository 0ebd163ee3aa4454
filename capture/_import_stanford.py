"""Import Stanford range scans into a session: the ``.conf`` parser and writer, the stage.

**Stanford range scans** (``bun.conf`` + ``*.ply`` range grids): stage ``import-scans``
writes ``capture/scans/NNN.ply`` and ``capture/scans.jsonl`` exactly as the capture stage
does, plus ``capture/import-scans.json`` (original names -> indices). The parser is pure
(text in, frozen dataclasses out) and the writer its inverse, so that tests and benchmarks
can make perturbed copies; the refusals, superseding and resuming the stage shares with
the photo import are in ``_import_common.py``.

Conventions
-----------
Stanford ``bmesh FILE tx ty tz qx qy qz qw``: a scan point ``p`` (scanner frame) lies at
``R(q)^T p + t`` in the world, ``R(q)`` being the rotation of the quaternion read as
(x, y, z, w) (scipy's ``Rotation.from_quat``). So ``world_from_scan = [[R(q)^T, t], [0, 1]]``.
The ``camera`` line is scanalyze's viewing camera; it does not place any scan and is kept
only for the record. Stanford scans are in metres.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from rigs import PlyError, encode_ply, read_ply

from ._atomic import atomic_write_json, plain_json, sha256_bytes, sha256_file
from ._config import ImportScansConfig
from ._errors import CaptureError
from ._import_common import (
    _SCANS,
    IMPORT_SCANS,
    SCANS_DIR,
    _check_rigid,
    _frozen,
    _Item,
    _matrix,
    _num,
    _number,
    _run_import,
)
from ._session import Session, StageResult

__all__ = [
    "StanfordConf",
    "StanfordScan",
    "import_scans_stanford",
    "parse_stanford_conf",
    "run_import_scans",
    "write_stanford_conf",
]

QUATERNION_NORM_TOL = 1e-3  # bun.conf's quaternions are unit to 4e-7; 1e-3 catches typos

_STANFORD_FIELDS = ("tx", "ty", "tz", "qx", "qy", "qz", "qw")


# --------------------------------------------------------------------------------------------
# Stanford bun.conf: parser and writer
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StanfordScan:
    """One ``bmesh`` line of a Stanford ``.conf`` file.

    Attributes
    ----------
    file : str
        The scan's file name as written (relative to the conf file's folder unless absolute).
    world_from_scan : (4, 4) float64, read-only
        Maps scan (scanner-frame) points to the world frame, metres:
        ``[[R(q)^T, t], [0, 0, 0, 1]]``.
    line : int
        1-based line number in the conf file (0 for entries made in code).
    """

    file: str
    world_from_scan: np.ndarray
    line: int = 0


@dataclass(frozen=True)
class StanfordConf:
    """A parsed Stanford ``.conf`` file.

    Attributes
    ----------
    source : str
        Where the text came from (for messages).
    camera_line : str or None
        The ``camera ...`` line, stripped, as written (scanalyze's viewing camera; it places
        no scan, so it is only kept for the record).
    scans : tuple of StanfordScan
        In file order.
    """

    source: str
    camera_line: str | None
    scans: tuple[StanfordScan, ...]


def _stanford_pose(values: Sequence[float], *, source: str, line: int) -> np.ndarray:
    t = np.asarray(values[:3], dtype=np.float64)
    q = np.asarray(values[3:], dtype=np.float64)  # (x, y, z, w)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise CaptureError(
            f"{source}: line {line}: quaternion (qx qy qz qw) of 'bmesh': expected a unit "
            f"quaternion (norm 1 within {QUATERNION_NORM_TOL:g}), found norm {norm:.6g}"
        )
    world_from_scan = np.eye(4)
    # world = R(q)^T p + t: the convention the data's README checked (the other 7 sign and
    # order combinations leave the scans centimetres apart).
    world_from_scan[:3, :3] = Rotation.from_quat(q / norm).as_matrix().T
    world_from_scan[:3, 3] = t
    return world_from_scan


def parse_stanford_conf(text: str, *, source: str) -> StanfordConf:
    """Parse a Stanford scanalyze ``.conf`` file (e.g. the bunny's ``bun.conf``).

    Parameters
    ----------
    text : str
        The file's content: ``camera tx ty tz qx qy qz qw`` (at most one) and
        ``bmesh FILE tx ty tz qx qy qz qw`` lines; blank lines and ``#`` comments are
        ignored.
    source : str
        The file's path, used in error messages.

    Returns
    -------
    StanfordConf
        The camera line and the scans with ``world_from_scan`` (4, 4), in file order.

    Raises
    ------
    CaptureError
        Naming `source`, the line number and the field: an unknown keyword, a wrong number
        of values, a value that is not a finite number, a quaternion that is not unit
        (within 1e-3), a second ``camera`` line, a scan listed twice, or no scan at all.
    """
    camera_line: str | None = None
    camera_at = 0
    scans: list[StanfordScan] = []
    first_seen: dict[str, int] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        words = raw.split()
        if not words or words[0].startswith("#"):
            continue
        keyword = words[0]
        if keyword == "camera":
            if camera_line is not None:
                raise CaptureError(
                    f"{source}: line {number}: expected at most one 'camera' line, found a "
                    f"second one (the first is on line {camera_at})"
                )
            if len(words) != 8:
                raise CaptureError(
                    f"{source}: line {number}: 'camera' expects 7 fields (tx ty tz qx qy qz "
                    f"qw), found {len(words) - 1}"
                )
            for word, name in zip(words[1:], _STANFORD_FIELDS, strict=True):
                _number(word, source=source, line=number, field=name, what="'camera'")
            camera_line, camera_at = raw.strip(), number
        elif keyword == "bmesh":
            if len(words) != 9:
                raise CaptureError(
                    f"{source}: line {number}: 'bmesh' expects 8 fields (a file name, then tx "
                    f"ty tz qx qy qz qw), found {len(words) - 1}"
                )
            file = words[1]
            if file in first_seen:
                raise CaptureError(
                    f"{source}: line {number}: scan {file!r} is listed twice (first on line "
                    f"{first_seen[file]})"
                )
            values = [
                _number(word, source=source, line=number, field=name, what=f"'bmesh {file}'")
                for word, name in zip(words[2:], _STANFORD_FIELDS, strict=True)
            ]
            pose = _stanford_pose(values, source=source, line=number)
            scans.append(StanfordScan(file, _frozen(pose), number))
            first_seen[file] = number
        else:
            raise CaptureError(
                f"{source}: line {number}: expected a 'camera' or 'bmesh' line, found "
                f"keyword {keyword!r}"
            )
    if not scans:
        raise CaptureError(f"{source}: expected at least one 'bmesh' line, found none")
    return StanfordConf(source=source, camera_line=camera_line, scans=tuple(scans))


def write_stanford_conf(
    entries: Iterable[StanfordScan | tuple[str, np.ndarray]], camera_line: str | None = None
) -> str:
    """The text of a Stanford ``.conf`` file; the inverse of `parse_stanford_conf`.

    Parameters
    ----------
    entries : iterable of StanfordScan or (file, world_from_scan (4, 4)) pairs
        Scans in order; ``world_from_scan`` must be rigid (rotation within 1e-4).
    camera_line : str or None
        A ``camera ...`` line written first, as given (e.g. ``StanfordConf.camera_line``).

    Returns
    -------
    str
        ``camera`` line (if any), then one ``bmesh FILE tx ty tz qx qy qz qw`` line per
        scan, numbers written to round-trip exactly.

    Raises
    ------
    ValueError
        If a transform is not rigid or a file name contains white space.
    """
    lines = [camera_line.strip()] if camera_line else []
    for entry in entries:
        if isinstance(entry, StanfordScan):
            file, world_from_scan = entry.file, entry.world_from_scan
        else:
            file, world_from_scan = entry
        if not file or any(c.isspace() for c in file):
            raise ValueError(f"scan file name {file!r}: expected a name without white space")
        m = _check_rigid(world_from_scan, f"scan {file!r}: world_from_scan")
        # world_from_scan's rotation is R(q)^T, so q is the quaternion of its transpose.
        q = Rotation.from_matrix(m[:3, :3].T).as_quat()
        numbers = " ".join(_num(v) for v in (*m[:3, 3], *q))
        lines.append(f"bmesh {file} {numbers}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Stage: import-scans (Stanford)
# --------------------------------------------------------------------------------------------


def _scan_source(scans_dir: Path, scan: StanfordScan) -> Path:
    name = Path(scan.file)
    return name if name.is_absolute() else scans_dir / name


def import_scans_stanford(
    session_root: str | Path,
    conf_path: str | Path,
    *,
    scans_dir: str | Path | None = None,
    force: bool = False,
) -> StageResult:
    """Import Stanford range scans and their ``.conf`` poses (the ``import-scans`` stage).

    Each scan's range grid is re-encoded as binary PLY into ``capture/scans/NNN.ply`` (conf
    order, from 000): vertices unchanged in the scanner frame (float32, i.e. within 4 nm at
    10 cm), the ``range_grid`` and every ``obj_info`` kept. ``capture/scans.jsonl`` gets one
    record per scan as the capture stage writes them (``index``, ``file``, ``sha256``,
    ``world_from_scan_prior`` from the conf, ``grid`` ``[rows, cols]``, ``num_points``,
    ``time_utc``) plus ``source`` (the original file). ``capture/import-scans.json`` maps the
    original names to indices and keeps the conf's ``camera`` line.

    Parameters
    ----------
    session_root : path
        Session folder; created when missing.
    conf_path : path
        The ``.conf`` file (e.g. ``bunny/data/bun.conf``).
    scans_dir : path, optional
        Where relative ``bmesh`` file names are found; default: the conf file's folder (a
        perturbed copy of a conf elsewhere can point back at the original scans).
    force : bool
        Import again even when up to date; an earlier *import* is moved to
        ``superseded/<UTC>/`` first. Captured scans are never moved.

    Returns
    -------
    StageResult
        ``skipped`` when the session already holds this import, unchanged.

    Raises
    ------
    CaptureError
        A malformed conf (file, line, field), a missing or unreadable scan (naming it and the
        conf line), a scan without a range grid, or a session that already holds other scans
        (captured ones, or another import without `force`).
    """
    conf_path = Path(conf_path).expanduser().resolve()
    try:
        raw = conf_path.read_bytes()
    except OSError as exc:
        raise CaptureError(f"{conf_path}: cannot read the conf file: {exc.strerror}") from None
    conf = parse_stanford_conf(raw.decode("utf-8", "replace"), source=str(conf_path))
    folder = Path(scans_dir).expanduser().resolve() if scans_dir is not None else conf_path.parent
    sources = [_scan_source(folder, scan) for scan in conf.scans]
    hashes = {}
    for scan, path in zip(conf.scans, sources, strict=True):
        if not path.is_file():
            raise CaptureError(
                f"{conf_path}: line {scan.line}: scan {scan.file!r}: expected a PLY file at "
                f"{path}, found nothing"
            )
        hashes[scan.file] = sha256_file(path)
    # Inputs of a stage must be session files, so the outside files' hashes go in the config:
    # an edited conf or scan makes the import "not current" and is refused, never mixed in.
    config = {
        "conf_path": str(conf_path),
        "conf_sha256": sha256_bytes(raw),
        "scans_dir": str(folder),
        "scans_sha256": hashes,
    }

    def build() -> list[_Item]:
        items = []
        for index, (scan, path) in enumerate(zip(conf.scans, sources, strict=True)):
            try:
                ply = read_ply(path)
            except PlyError as exc:
                raise CaptureError(f"{conf_path}: line {scan.line}: {exc}") from None
            if ply.grid_index is None or ply.grid_shape is None:
                raise CaptureError(
                    f"{conf_path}: line {scan.line}: scan {path}: expected a range grid "
                    "(element 'range_grid' with obj_info num_rows / num_cols), found none"
                )
            data = encode_ply(
                ply.vertices,
                grid_index=ply.grid_index,
                grid_shape=ply.grid_shape,
                obj_info=ply.obj_info,  # the Cyberware's own header lines, kept as they were
                comment=f"slf range scan imported from {path.name}, scanner frame, metres",
            )
            rel = f"{SCANS_DIR}/{index:03d}.ply"
            record = {
                "index": index,
                "file": rel,
                "sha256": sha256_bytes(data),
                "world_from_scan_prior": _matrix(scan.world_from_scan),
                "grid": list(ply.grid_shape),
                "num_points": int(len(ply.vertices)),
                # The Cyberware 3030 sweeps its stripe along x (0.5 mm per column): its
                # lines of sight are parallel, towards +z of the scan frame.
                "sensor": {"model": "orthographic", "direction_scan": [0.0, 0.0, 1.0]},
                "source": str(path),
            }
            items.append(_Item(rel, data, plain_json(record)))
        return items

    def finish(session: Session, items: list[_Item]) -> list[str]:
        atomic_write_json(
            session.path(IMPORT_SCANS),
            {
                "schema": 1,
                "format": "stanford-conf",
                "source": str(conf_path),
                "sha256": config["conf_sha256"],
                "camera": conf.camera_line,
                "index_of": {scan.file: i for i, scan in enumerate(conf.scans)},
                "scans": [
                    {"index": i, "name": scan.file, "line": scan.line, "file": item.rel}
                    for i, (scan, item) in enumerate(zip(conf.scans, items, strict=True))
                ],
            },
        )
        return [IMPORT_SCANS]

    return _run_import(session_root, _SCANS, config, build, finish, force=force)


def run_import_scans(
    session_root: str | Path, config: ImportScansConfig, *, force: bool = False
) -> StageResult:
    """The ``import-scans`` stage from its config (one source format so far: Stanford's
    ``.conf`` layout, :func:`import_scans_stanford`)."""
    return import_scans_stanford(
        session_root, config.stanford_conf, scans_dir=config.scans_dir, force=force
    )
