"""The estimate's gathered data, kept between runs: grid points, per-point medians and the
fitted points' residual samples.

Every estimate of a session starts with the same work whatever the method: grid points,
depth images, and the data lumispheres gathered from every photo (on the default gantry
about 60 % of a PFA run). That work depends only on the geometry, the photos used, their
cameras, the grid spacing and the diffuse threshold, so a run with another method,
dimension, lambda or lumisphere resolution can start from it. An entry lives in
``estimate/.gather/<key>/``, its key a sha256 over exactly those inputs and the code
version; an entry that is damaged or does not match is ignored (and removed), never
trusted. The newest ``KEEP`` entries are kept (each is roughly the size of the residual
samples: 430 MB for the default gantry). Removing ``estimate/.gather/`` is always safe.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import pickle
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture import sha256_file

log = logging.getLogger(__name__)

FORMAT = 1
KEEP = 3
FOLDER = ".gather"


@dataclass
class Gathered:
    """What the gather step hands to the fit and the report.

    Attributes
    ----------
    grid : GridPoints
    tolerance : float, metres, the depth tolerance used
    medians : (n, 3) float32, linear RGB
    counts : (n,) int64, samples per grid point
    diffuse : (n,) bool, median-only by the skip test
    fitted_parts : list of (k_c,) int64, the fitted points of chunk c (global rows)
    totals : dict, visibility totals (pair counts by outcome)
    """

    grid: object
    tolerance: float
    medians: np.ndarray
    counts: np.ndarray
    diffuse: np.ndarray
    fitted_parts: list
    totals: dict | None


def gather_key(
    *,
    code: str,
    mesh,
    occluders: list,
    cameras: list,
    photo_paths: list[Path],
    spacing_px: float,
    diffuse_rms: float,
) -> str:
    """sha256 (hex) over everything the grid and the data lumispheres depend on.

    Parameters
    ----------
    code : str, the estimate's code version
    mesh : SubdivisionMesh, every level's vertices and faces
    occluders : list of (vertices, faces), metres
    cameras : list of (CameraIntrinsics, (4, 4) world_from_cam), the photos used, in order
    photo_paths : list of Path, their files (hashed by content)
    spacing_px, diffuse_rms : float
    """
    h = hashlib.sha256()

    def add(tag: str, data: bytes) -> None:
        h.update(tag.encode() + len(data).to_bytes(8, "little") + data)

    add("format", str(FORMAT).encode())
    add("code", code.encode())
    for level, (v, f) in enumerate(zip(mesh.vertices, mesh.faces, strict=True)):
        add(f"v{level}", np.ascontiguousarray(v, np.float64).tobytes())
        add(f"f{level}", np.ascontiguousarray(f, np.int64).tobytes())
    for k, (v, f) in enumerate(occluders):
        add(f"ov{k}", np.ascontiguousarray(v, np.float64).tobytes())
        add(f"of{k}", np.ascontiguousarray(f, np.int64).tobytes())
    for (intrinsics, world_from_cam), path in zip(cameras, photo_paths, strict=True):
        add("intrinsics", json.dumps(intrinsics.to_json(), sort_keys=True).encode())
        add("pose", np.ascontiguousarray(world_from_cam, np.float64).tobytes())
        add("photo", sha256_file(path).encode())
    add("spacing_px", repr(float(spacing_px)).encode())
    add("diffuse_rms", repr(float(diffuse_rms)).encode())
    return h.hexdigest()


def load(estimate_dir: Path, key: str, spill_folder: Path) -> Gathered | None:
    """The entry ``key``, its chunk files linked into ``spill_folder``; None when there
    is none or it is damaged (then it is removed and the run gathers again)."""
    entry = Path(estimate_dir) / FOLDER / key
    if not entry.is_dir():
        return None
    try:
        meta = json.loads((entry / "meta.json").read_text())
        if meta.get("format") != FORMAT or meta.get("key") != key:
            raise ValueError(f"format/key {meta.get('format')}/{meta.get('key')}")
        grid = pickle.loads((entry / "grid.pkl").read_bytes())
        with np.load(entry / "state.npz") as z:
            medians, counts, diffuse = z["medians"], z["counts"], z["diffuse"]
            fitted, sizes = z["fitted"], z["sizes"]
        n = grid.num_points
        if not (len(medians) == len(counts) == len(diffuse) == n and sizes.sum() == len(fitted)):
            raise ValueError(f"{n} grid points against {len(medians)} medians")
        chunks = int(meta["chunks"])
        if len(sizes) != chunks:
            raise ValueError(f"{chunks} chunks against {len(sizes)} sizes")
        for c in range(chunks):
            _link(entry / f"{c:04d}.npz", Path(spill_folder) / f"{c:04d}.npz")
    except Exception as exc:  # noqa: BLE001 - any damage: gather again, never trust it
        log.warning("%s: damaged gather cache entry (%s); removed, gathering again", entry, exc)
        for c in Path(spill_folder).glob("[0-9][0-9][0-9][0-9].npz"):
            c.unlink()
        shutil.rmtree(entry, ignore_errors=True)
        return None
    os.utime(entry)  # the newest used survives eviction
    parts = np.split(fitted, np.cumsum(sizes)[:-1]) if len(sizes) else []
    return Gathered(grid, float(meta["tolerance"]), medians, counts, diffuse, parts, meta["totals"])


def prepare(estimate_dir: Path, key: str, spill_folder: Path, gathered: Gathered) -> Path | None:
    """Write entry ``key`` aside (``.gather/.tmp-*``; the chunk files in ``spill_folder``
    hard-linked, the rest written): :func:`commit` puts it in place once the run's own
    outputs are written, :func:`discard` drops it, so a run that fails adds nothing.
    None (and a warning) when it cannot be written: the run goes on without it."""
    root = Path(estimate_dir) / FOLDER
    tmp = None
    try:
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=root))
        tmp.chmod(0o755)  # as the session's other folders (mkdtemp makes it private)
        sizes = np.array([len(p) for p in gathered.fitted_parts], np.int64)
        for c in range(len(sizes)):
            _link(Path(spill_folder) / f"{c:04d}.npz", tmp / f"{c:04d}.npz")
        fitted = np.concatenate(gathered.fitted_parts) if len(sizes) else np.zeros(0, np.int64)
        np.savez(
            tmp / "state.npz",
            medians=gathered.medians,
            counts=gathered.counts,
            diffuse=gathered.diffuse,
            fitted=fitted,
            sizes=sizes,
        )
        (tmp / "grid.pkl").write_bytes(
            pickle.dumps(gathered.grid, protocol=pickle.HIGHEST_PROTOCOL)
        )
        meta = {
            "format": FORMAT,
            "key": key,
            "chunks": len(sizes),
            "tolerance": gathered.tolerance,
            "totals": gathered.totals,
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    except OSError as exc:
        log.warning("%s: cannot keep the gathered data (%s); going on without", root, exc)
        discard(tmp, estimate_dir)
        return None
    except BaseException:
        discard(tmp, estimate_dir)
        raise
    return tmp


def commit(tmp: Path, key: str) -> Path:
    """Rename a prepared entry into place (an entry is whole or absent); older entries
    beyond ``KEEP`` are removed. Returns the entry's folder."""
    entry = tmp.parent / key
    if entry.exists():  # the same key, stored by a run beside this one
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        os.rename(tmp, entry)
    _evict(tmp.parent)
    return entry


def discard(tmp: Path | None, estimate_dir: Path) -> None:
    """Drop a prepared entry (and ``.gather/`` itself when that leaves it empty)."""
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    root = Path(estimate_dir) / FOLDER
    with contextlib.suppress(OSError):
        root.rmdir()  # only when empty


def _link(src: Path, dst: Path) -> None:
    """A hard link (both sides stay valid when the other is removed); a copy where the
    file system has none."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _evict(root: Path, keep: int = KEEP) -> None:
    entries = [p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")]
    entries.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    for old in entries[keep:]:
        shutil.rmtree(old, ignore_errors=True)
