"""The ``estimate`` stage: photos + cameras + subdivision mesh -> ``slf.npz``, ``report.json``.

Steps (Wood et al. 2000, Sec. 4): grid points spaced about a pixel apart in the photos;
data lumispheres from the photos that see each point (depth test against the mesh and
a conservative platform), chunk by chunk of base faces; median removal and reflection;
then the method: pointwise fairing, function quantization, principal function analysis
or the hybrid (a codebook of PFA subspaces); points whose median-removed samples are
within the noise store their median only. Every ``holdout``-th photo is kept out and
used for the report alone: the stored (quantised) field is rendered at its pose and
compared with it, and on simulated sessions with the exact radiance too.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import pickle
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture import (
    Session,
    StageOutput,
    StageResult,
    atomic_write_files,
    linear_images,
    run_stage,
)
from capture import code_version as _code_version
from capture.layout import CAMERAS, GT_CAMERAS, GT_MESH, GT_PLATFORM, MERGED, SUBDIV
from reconstruct import read_cameras
from rigs import CameraIntrinsics, PlyError, load_rig, read_mesh

from . import _gather_cache
from ._compress import (
    hybrid,
    principal_functions,
    project_codebook,
    project_hybrid,
    project_prototypes,
    quantize,
)
from ._config import DEFAULT_DIFFUSE_RMS, DEFAULT_LAMBDA, EstimateConfig
from ._data import DataLumispheres, _segment_sum, median_and_reflect
from ._evaluate import evaluate_faired, evaluate_fq, evaluate_hybrid, evaluate_pfa
from ._executor import ChunkExecutor, open_executor
from ._fairing import fair
from ._field import SurfaceLightField
from ._fill import fill_unseen
from ._gather import check_photos, default_depth_tolerance, depth_images, gather, load_photo
from ._grid import finest_face_parameters, grid_points
from ._heldout import _Footprint, heldout_photos, score_heldout
from ._lambda import select_lambda
from ._lumisphere import EstimateError, LumisphereBasis
from ._photograph import PHOTOGRAPH, encode_photograph, photograph_section_bytes
from ._views import ViewRenderer, to_srgb8

__all__ = ["run_estimate", "run_name"]

Progress = Callable[[int, int, str], None]

# The default executor (no --workers): a process pool with one worker per core from this
# many grid points, in-process below. Spawning the workers costs 1-4 s (imports, on a
# loaded 2-core machine); two workers save about 0.05 ms a grid point (measured on the
# gantry, docs/estimate.md), so the pool pays from some 60,000 points.
POOL_MIN_POINTS = 100_000


def _code() -> str:
    return _code_version("rigs", "capture", "reconstruct", "estimate")


def run_name(method: str, settings: dict) -> str:
    """``estimate/<run>/`` folder name, e.g. ``pfa-q2-l0.001-s3``."""
    parts = [method]
    if method == "fq":
        parts.append(f"k{settings['codewords']}")
    elif method == "pfa":
        parts.append(f"q{settings['dim']}")
    elif method == "hybrid":
        parts.append(f"k{settings['codewords']}-q{settings['dim']}")
    lam = settings["lambda"]
    parts.append("lauto" if lam == "auto" else f"l{lam:g}")
    parts.append(f"s{settings['subdivision']}")
    # Non-default settings name their own folder, so runs never overwrite each other.
    if settings["spacing_px"] != 1.0:
        parts.append(f"px{settings['spacing_px']:g}")
    if settings["training_size"] != 10000:
        parts.append(f"t{settings['training_size']}")
    if settings["diffuse_rms"] != DEFAULT_DIFFUSE_RMS:
        parts.append(f"d{settings['diffuse_rms']:g}")
    if settings.get("heldout_shots"):
        parts.append("h" + "_".join(str(k) for k in settings["heldout_shots"]))
    if settings.get("exclude_within_deg"):
        parts.append(f"x{settings['exclude_within_deg']:g}")
    if settings.get("fill_holes") is False:
        parts.append("nofill")
    if settings.get("backdrop_level") is not None:
        # Only the report's scores change, but a run scored at another level replaced
        # the first one's report in place.
        parts.append(f"bg{settings['backdrop_level']}")
    if settings["geometry"] == "ground-truth":
        # The true mesh's base mesh is a setting too (was unnamed: a run at other
        # levels replaced the default one's folder).
        if settings.get("base_faces", 1000) != 1000:
            parts.append(f"b{settings['base_faces']}")
        if settings.get("levels", 4) != 4:
            parts.append(f"r{settings['levels']}")
        parts.append("gt")
    return "-".join(parts)


def scene_occluders(session: Session, geometry: str, object_vertices: np.ndarray) -> list:
    """What hides the object besides itself, as ((v, 3), (f, 3)) meshes: the simulator's
    platform mesh with ``--geometry ground-truth``, otherwise a disc at the rig's
    platform top when cameras.json gives ``world_from_rig`` (none otherwise). The
    estimate's visibility and report, and the renderer, use the same."""
    if geometry == "ground-truth":
        if session.path(GT_PLATFORM).exists():
            return [_read_mesh(session.path(GT_PLATFORM))]
        return []
    world_from_rig = read_cameras(session, CAMERAS).world_from_rig
    if world_from_rig is None:
        return []
    size = float(np.linalg.norm(np.ptp(object_vertices, axis=0)))
    return [_platform_disc(world_from_rig, 3.0 * size)]


def _platform_disc(world_from_rig: np.ndarray, radius_m: float, segments: int = 64):
    """A disc at the rig frame's z = 0 (the platform's top): conservative occluder for
    sessions without the simulator's platform mesh."""
    angles = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius_m * np.cos(angles), radius_m * np.sin(angles), np.zeros(segments)], 1)
    vertices = np.vstack([[0.0, 0.0, 0.0], ring])
    vertices = vertices @ world_from_rig[:3, :3].T + world_from_rig[:3, 3]
    faces = np.array([[0, 1 + k, 1 + (k + 1) % segments] for k in range(segments)])
    return vertices, faces


def _read_mesh(path: Path):
    try:
        return read_mesh(path)
    except PlyError as exc:
        raise EstimateError(str(exc)) from None


def _concat(parts: list[DataLumispheres]) -> DataLumispheres:
    offsets = [np.zeros(1, np.int64)]
    total = 0
    for p in parts:
        offsets.append(p.offsets[1:] + total)
        total += int(p.offsets[-1])
    return DataLumispheres(
        np.concatenate(offsets),
        np.concatenate([p.directions for p in parts]),
        np.concatenate([p.colors for p in parts]),
        np.concatenate([p.photo_ids for p in parts]),
    )


class _Spill:
    """A scratch folder for one run's per-chunk residual samples, removed on exit
    (also on an error or Ctrl-C); beside the outputs, not in /tmp, which may be small."""

    def __init__(self, parent: Path):
        self.parent = parent

    def __enter__(self) -> _Spill:
        self.parent.mkdir(parents=True, exist_ok=True)
        self.folder = Path(tempfile.mkdtemp(prefix=".spill-", dir=self.parent))
        return self

    def __exit__(self, *exc) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)

    def put(self, chunk: int, lumis: DataLumispheres) -> None:
        _spill_put(self.folder, chunk, lumis)

    def get(self, chunk: int) -> DataLumispheres:
        return _spill_get(self.folder, chunk)

    def scratch_array(self, name: str, shape: tuple, dtype) -> np.ndarray:
        """A disk-backed array (a large output, such as the faired values). The mapping
        outlives the removal of the folder (POSIX), so the field may be used after it."""
        path = self.folder / f"{name}.npy"
        with _scratch_write(path):
            return np.lib.format.open_memmap(path, "w+", dtype, shape)


@contextlib.contextmanager
def _scratch_write(path: Path):
    """An OSError while writing scratch file ``path`` (a full disk) as an EstimateError
    naming it (a plain message: it crosses process boundaries from pool workers)."""
    try:
        yield
    except OSError as exc:
        code = errno.errorcode.get(exc.errno, "") if exc.errno is not None else ""
        why = (exc.strerror or str(exc) or type(exc).__name__) + (f" ({code})" if code else "")
        raise EstimateError(
            f"{path}: cannot write: {why}; this run's scratch folder is removed and "
            "nothing in the session was changed"
        ) from None


def _spill_put(folder, chunk: int, lumis: DataLumispheres) -> None:
    path = Path(folder) / f"{chunk:04d}.npz"
    with _scratch_write(path):
        np.savez(
            path,
            offsets=lumis.offsets,
            directions=lumis.directions,
            colors=lumis.colors,
            photo_ids=lumis.photo_ids,
        )


def _spill_get(folder, chunk: int) -> DataLumispheres:
    with np.load(Path(folder) / f"{chunk:04d}.npz") as z:
        return DataLumispheres(z["offsets"], z["directions"], z["colors"], z["photo_ids"])


# -- chunk tasks (estimate._executor runs them in-process, in a pool or on Dask) ----------


class _GridRows:
    """The grid points' positions and normals (all :func:`gather` reads of the grid)."""

    def __init__(self, positions: np.ndarray, normals: np.ndarray):
        self.positions, self.normals = positions, normals

    @property
    def num_points(self) -> int:
        return len(self.positions)


class _ChunkContext:
    """What every chunk task reads: the spill folder, the grid rows, the estimate's
    cameras, photos (linear) and depth images, the depth tolerance, the skip threshold
    and the lumisphere basis. In-process it holds the arrays; for worker processes
    :meth:`write` puts them in ``<spill>/context/`` (``.npy`` files the workers map,
    shared through the page cache) and the tasks get the folder's path."""

    def __init__(self, folder, grid, cameras, photo, depths, tolerance, diffuse_rms, basis):
        self.folder = str(folder)
        self.grid, self.cameras, self.photo, self.depths = grid, cameras, photo, depths
        self.tolerance, self.diffuse_rms, self.basis = tolerance, diffuse_rms, basis

    @staticmethod
    def write(folder, grid, cameras, photo_paths, depths, tolerance, diffuse_rms, basis) -> str:
        """Write the context for workers (photos decoded one at a time); its reference."""
        ctx = Path(folder) / "context"
        ctx.mkdir()

        def save(name: str, array: np.ndarray) -> None:
            with _scratch_write(ctx / name):
                np.save(ctx / name, array)

        save("positions.npy", grid.positions)
        save("normals.npy", grid.normals)
        for j, ((intrinsics, _), path) in enumerate(zip(cameras, photo_paths, strict=True)):
            save(f"photo-{j:04d}.npy", load_photo(path, intrinsics))
            save(f"depth-{j:04d}.npy", depths[j])
        meta = {
            "cameras": cameras,
            "tolerance": tolerance,
            "diffuse_rms": diffuse_rms,
            "basis": basis,
        }
        with _scratch_write(ctx / "meta.pkl"):
            (ctx / "meta.pkl").write_bytes(pickle.dumps(meta, protocol=pickle.HIGHEST_PROTOCOL))
        return str(folder)

    @staticmethod
    def write_fit_only(folder, basis) -> str:
        """A context for the fit's tasks alone (they read the spill's chunk files and the
        basis, no photos): what a run that reuses gathered data gives its workers."""
        ctx = Path(folder) / "context"
        ctx.mkdir()
        np.save(ctx / "positions.npy", np.zeros((0, 3)))
        np.save(ctx / "normals.npy", np.zeros((0, 3)))
        meta = {"cameras": [], "tolerance": None, "diffuse_rms": None, "basis": basis}
        (ctx / "meta.pkl").write_bytes(pickle.dumps(meta, protocol=pickle.HIGHEST_PROTOCOL))
        return str(folder)

    @staticmethod
    def read(folder: str) -> _ChunkContext:
        ctx = Path(folder) / "context"
        meta = pickle.loads((ctx / "meta.pkl").read_bytes())
        grid = _GridRows(
            np.load(ctx / "positions.npy", mmap_mode="r"),
            np.load(ctx / "normals.npy", mmap_mode="r"),
        )
        num = len(meta["cameras"])
        depths = [np.load(ctx / f"depth-{j:04d}.npy", mmap_mode="r") for j in range(num)]
        photos: dict[int, np.ndarray] = {}

        def photo(j: int) -> np.ndarray:
            if j not in photos:
                photos[j] = np.load(ctx / f"photo-{j:04d}.npy", mmap_mode="r")
            return photos[j]

        return _ChunkContext(
            folder, grid, meta["cameras"], photo, depths, meta["tolerance"],
            meta["diffuse_rms"], meta["basis"],
        )  # fmt: skip


# A worker's open contexts and models, by path (the newest few; a new run's replace them).
_WORKER_CACHE: dict = {}
_WORKER_LOCK = threading.Lock()


def _cached(key: tuple, load: Callable):
    with _WORKER_LOCK:
        if key not in _WORKER_CACHE:
            if len(_WORKER_CACHE) >= 4:
                _WORKER_CACHE.clear()
            _WORKER_CACHE[key] = load()
        return _WORKER_CACHE[key]


def _forget_worker_cache() -> None:
    """Unmap a finished run's files (a long-lived Dask worker would keep them)."""
    with _WORKER_LOCK:
        _WORKER_CACHE.clear()


def _context(ref) -> _ChunkContext:
    if isinstance(ref, _ChunkContext):
        return ref
    return _cached(("context", ref), lambda: _ChunkContext.read(ref))


def _gather_chunk(ctx_ref, chunk: int, p0: int, p1: int) -> dict:
    """Task: the data lumispheres of grid points ``p0:p1`` (chunk ``chunk``), median
    removal, reflection and the skip test; the fitted points' residual samples go to the
    spill folder. Returns the chunk's small per-point arrays and visibility totals."""
    ctx = _context(ctx_ref)
    lumis, stats = gather(
        ctx.grid,
        ctx.cameras,
        ctx.photo,
        ctx.depths,
        depth_tolerance_m=ctx.tolerance,
        point_range=(p0, p1),
    )
    medians, residual = median_and_reflect(lumis, ctx.grid.normals[p0:p1])
    diffuse = _residual_rms(residual) < ctx.diffuse_rms
    local = np.flatnonzero(~diffuse & (lumis.counts > 0))
    _spill_put(ctx.folder, chunk, residual.subset(local))
    return {
        "medians": medians,
        "counts": lumis.counts,
        "diffuse": diffuse,
        "local": local,
        "stats": stats.summary(),
    }


def _fair_chunk(ctx_ref, chunk: int, lam: float) -> np.ndarray:
    """Task: pointwise fairing of a chunk's fitted points, float16 as stored."""
    ctx = _context(ctx_ref)
    return fair(_spill_get(ctx.folder, chunk), ctx.basis, lam=lam).astype(np.float16)


def _project_chunk(ctx_ref, chunk: int, model_ref) -> dict:
    """Task: a chunk's fitted points projected onto the fitted model (codebook,
    prototypes or subspaces); ``model_ref``: (method, model, lam, mu) or a pickle of it."""
    ctx = _context(ctx_ref)
    if isinstance(model_ref, tuple):
        method, model, lam, mu = model_ref
    else:
        method, model, lam, mu = _cached(
            ("model", model_ref), lambda: pickle.loads(Path(model_ref).read_bytes())
        )
    return _project_part(method, model, _spill_get(ctx.folder, chunk), ctx.basis, lam, mu)


# Candidates of ``--lambda auto`` (half decades over the range where the measured optima
# of the four methods lie).
AUTO_LAMBDAS = (1e-3, 1e-2, 0.1, 0.3, 1.0, 3.0, 10.0)


def _fit_chunks(
    spill: _Spill,
    sizes: list[int],
    basis,
    *,
    method,
    codewords,
    dim,
    lam,
    mu,
    training_size,
    executor: ChunkExecutor | None = None,
    ctx_ref=None,
    timings: dict | None = None,
    step: Callable[[int, int, str], None] | None = None,
) -> tuple[dict, float, list[dict] | None]:
    """The method on the fitted points of every chunk in ``spill`` (``sizes[c]`` points
    in chunk c): codebooks and prototypes from a random training set drawn over all
    chunks (here), then every chunk projected (fair: faired) by a task on ``executor``
    (default in-process), the results taken in chunk order.

    Returns
    -------
    arrays : dict, the method's arrays; per-point arrays in chunk order
    lam : float, the lambda used (chosen by :func:`select_lambda` when ``lam`` is "auto")
    curve : the selection's validation curve, or None
    """
    executor = ChunkExecutor() if executor is None else executor
    timings = {} if timings is None else timings
    step = step or (lambda k, n, text: None)
    if ctx_ref is None:  # in-process: the spill folder is all the tasks read
        ctx_ref = _ChunkContext(spill.folder, None, None, None, None, None, None, basis)
    total = int(sum(sizes))
    nv = basis.num_vertices
    bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    chunks = [c for c in range(len(sizes)) if sizes[c]]
    if total == 0:  # every point diffuse or unseen: nothing to fit
        lam = DEFAULT_LAMBDA[method] if lam == "auto" else lam
        return _empty_fit(method, nv, dim), lam, None
    if method == "fair":
        _check_fair_fits(total, nv)
    t0 = time.perf_counter()
    train = None
    if method != "fair" or lam == "auto":
        # The training set: a random subset of all fitted points, gathered chunk by chunk.
        rng = np.random.default_rng(0)
        pick = (
            np.arange(total)
            if total <= training_size
            else np.sort(rng.choice(total, size=int(training_size), replace=False))
        )
        train = _concat(
            [
                spill.get(c).subset(pick[(pick >= bounds[c]) & (pick < bounds[c + 1])] - bounds[c])
                for c in chunks
            ]
        )
    curve = None
    if lam == "auto":
        lam, curve = select_lambda(
            train,
            lambda part, value, idx, dirs: _fit_model(
                method, part, basis, codewords, dim, value, mu
            )[1](part, idx, dirs),
            AUTO_LAMBDAS,
        )
    if method == "fair":
        timings["train_s"] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        values = spill.scratch_array("values", (total, nv, 3), np.float16)
        tasks = [(c, (ctx_ref, c, lam)) for c in chunks]
        results = executor.map(_fair_chunk, tasks, label="fairing")
        for k, (c, part) in enumerate(zip(chunks, results, strict=True)):
            values[bounds[c] : bounds[c + 1]] = part
            step(k + 1, len(chunks), f"fairing, chunk {k + 1}/{len(chunks)}")
        timings["project_s"] = round(time.perf_counter() - t0, 1)
        return {"values": values}, lam, curve
    step(0, len(chunks), f"fitting ({method}): training on {train.num_points} points")
    arrays, _, model = _fit_model(method, train, basis, codewords, dim, lam, mu)
    del train
    timings["train_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    model_ref = (method, model, lam, mu)
    if not isinstance(ctx_ref, _ChunkContext):  # workers read the model from the spill
        path = spill.folder / "model.pkl"
        path.write_bytes(pickle.dumps(model_ref, protocol=pickle.HIGHEST_PROTOCOL))
        model_ref = str(path)
    tasks = [(c, (ctx_ref, c, model_ref)) for c in chunks]
    parts = []
    for part in executor.map(_project_chunk, tasks, label="projection"):
        parts.append(part)
        step(
            len(parts),
            len(chunks),
            f"fitting ({method}): projection, chunk {len(parts)}/{len(chunks)}",
        )
    for name in parts[0]:
        arrays[name] = np.concatenate([p[name] for p in parts])
    timings["project_s"] = round(time.perf_counter() - t0, 1)
    return arrays, lam, curve


def _check_fair_fits(points: int, directions: int) -> None:
    """Refuse a faired field too large for this machine before hours of fitting: its
    values (float16) are kept on disk, but writing the 3D photograph copies them twice
    in memory (the byte planes, then the bytes deflated). On the real templeRing at 1 px
    spacing, 1,068,294 points x 1,026 directions (6.6 GB stored), and on dinoSparseRing,
    the stage was killed for memory in 24 GB."""
    stored = points * directions * 3 * 2
    try:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not a POSIX system: no check
        return
    if 3 * stored > available:
        raise EstimateError(
            f"fair: the faired field of {points:,} points x {directions} directions is "
            f"{stored / 1e9:.1f} GB stored and needs about {3 * stored / 1e9:.0f} GB of "
            f"memory to write, {available / 1e9:.0f} GB available: use a larger "
            "--spacing-px (2 keeps a quarter of the points) or a compressing method "
            "(--method hybrid, pfa or fq)"
        )


def _empty_fit(method: str, nv: int, dim: int) -> dict:
    if method == "fair":
        return {"values": np.zeros((0, nv, 3), np.float32)}
    if method == "fq":
        return {"codewords": np.zeros((1, nv, 3)), "indices": np.zeros(0, np.int64)}
    if method == "pfa":
        return {"prototypes": np.zeros((dim + 1, nv, 3)), "coefficients": np.zeros((0, dim + 1))}
    return {
        "prototypes": np.zeros((1, dim + 1, nv, 3)),
        "assignments": np.zeros(0, np.int64),
        "coefficients": np.zeros((0, dim + 1)),
    }


def _fit_model(method, train, basis, codewords, dim, lam, mu):
    """Fit the method's shared model to ``train``.

    Returns
    -------
    arrays : dict, the shared arrays (codewords or prototypes; empty for fair)
    predict : (lumis, point_idx, directions) -> (k, 3), the residual at the points of
        ``lumis`` after projecting them (fair: fitting them) onto the model
    model : the fitted model (None for fair), for :func:`_project_part`
    """
    zeros = lambda n: np.zeros((n, 3))  # noqa: E731  (residuals: no median added)
    if method == "fair":

        def predict(part, idx, dirs):
            return evaluate_faired(fair(part, basis, lam=lam), basis, idx, dirs)

        return {}, predict, None
    if method == "fq":
        model = quantize(train, basis, num_codewords=codewords, lam=lam, training_size=None)

        def predict(part, idx, dirs):
            k = _project_part(method, model, part, basis, lam, mu)["indices"]
            return evaluate_fq(zeros(len(k)), model, k, basis, idx, dirs)

        return {"codewords": model.codewords}, predict, model
    if method == "pfa":
        model = principal_functions(train, basis, dim=dim, lam=lam, mu=mu, training_size=None)

        def predict(part, idx, dirs):
            b = _project_part(method, model, part, basis, lam, mu)["coefficients"]
            return evaluate_pfa(zeros(len(b)), model, b, basis, idx, dirs)

        return {"prototypes": model.prototypes}, predict, model
    model = hybrid(
        train, basis, num_subspaces=codewords, dim=dim, lam=lam, mu=mu, training_size=None
    )

    def predict(part, idx, dirs):
        p = _project_part(method, model, part, basis, lam, mu)
        return evaluate_hybrid(
            zeros(len(p["assignments"])),
            model,
            p["assignments"],
            p["coefficients"],
            basis,
            idx,
            dirs,
        )

    return {"prototypes": model.prototypes}, predict, model


def _project_part(method, model, part, basis, lam, mu) -> dict:
    """Per-point arrays of ``part`` projected onto a fitted FQ, PFA or hybrid model."""
    if method == "fq":
        return {"indices": project_codebook(part, model, basis, lam=lam)[0]}
    if method == "pfa":
        return {"coefficients": project_prototypes(part, model, basis, lam=lam)[0]}
    a, c, _ = project_hybrid(part, model, basis, lam=lam, mu=mu)
    return {"assignments": a, "coefficients": c}


def _residual_rms(lumis: DataLumispheres) -> np.ndarray:
    """(n,) RMS over samples and channels of the median-removed colours (0: no samples)."""
    counts = np.diff(lumis.offsets)
    sq = _segment_sum(np.sum(lumis.colors.astype(np.float64) ** 2, axis=1), counts)
    return np.sqrt(sq / np.maximum(3 * counts, 1))


def _gather_data(
    mesh, occluders, used_cameras, photo_paths, basis, spill, key, spacing_px, diffuse_rms,
    executor_for, run_stack, pending, step, timings,
) -> tuple[_gather_cache.Gathered, ChunkExecutor, object, str, float]:  # fmt: skip
    """Grid points and data lumispheres (Wood et al. 2000, Sec. 4.1), or another run's
    from the gather cache (``key``; same geometry, photos, cameras, spacing and
    threshold). The executor it opens is entered on ``run_stack``; a gather to keep for
    later runs is added to ``pending`` (it goes into place once the run's outputs are
    written).

    Returns
    -------
    (Gathered, ChunkExecutor, context, str, float)
        The gather; the executor; the chunk tasks' context; the cache's state
        ("reused", "stored" or "off"); the ``perf_counter`` time the gather's timing
        starts from.
    """
    estimate_dir = spill.parent
    finest = (mesh.vertices[-1], mesh.faces[-1])
    t0 = time.perf_counter()
    cached = _gather_cache.load(estimate_dir, key, spill.folder) if key else None
    if cached is not None:
        # Another run's grid and data lumispheres (same geometry, photos, cameras,
        # spacing and threshold): the fit starts from its chunk files.
        cache_state = "reused"
        step(1, 4, "grid points and data lumispheres: reused (estimate/.gather/)")
        grid, tolerance = cached.grid, cached.tolerance
        medians, counts, diffuse = cached.medians, cached.counts, cached.diffuse
        fitted_parts, totals = cached.fitted_parts, cached.totals
        n = grid.num_points
        executor = executor_for(n)
        run_stack.enter_context(contextlib.closing(executor))
        executor.warm_up(__name__)
        ctx_ref = _ChunkContext(spill.folder, *[None] * 6, basis)
        if executor.kind != "in-process":
            ctx_ref = _ChunkContext.write_fit_only(spill.folder, basis)
        timings["gather_cache_s"] = round(time.perf_counter() - t0, 1)
    else:
        # Grid points and data lumispheres, chunk by chunk of base faces.
        t0 = time.perf_counter()
        step(0, 4, "grid points")
        grid = grid_points(mesh, cameras=used_cameras, max_spacing_px=spacing_px)
        # Workers start (and import) while the depth images are cast.
        executor = executor_for(grid.num_points)
        run_stack.enter_context(contextlib.closing(executor))
        executor.warm_up(__name__)
        step(1, 4, "depth images")
        depths = depth_images(used_cameras, [finest, *occluders])
        tolerance = default_depth_tolerance(grid, used_cameras)
        timings["grid_s"] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        n = grid.num_points
        m0 = len(mesh.faces[0])
        chunk_faces = max(1, int(np.ceil(m0 / 32)))
        ranges = [
            grid.point_range(first, min(m0, first + chunk_faces))
            for first in range(0, m0, chunk_faces)
        ]
        # Data lumispheres chunk by chunk of base faces, each chunk a task on the
        # executor: median removal, reflection and the skip test per chunk; only the
        # fitted points' residual samples are kept, on disk, so memory follows the
        # chunk, not the grid. Worker processes read the photos and depth images
        # from files in the spill folder (written once here, photo by photo).
        if executor.kind == "in-process":
            pairs = zip(photo_paths, used_cameras, strict=True)
            photos = [load_photo(path, camera[0]) for path, camera in pairs]
            ctx_ref = _ChunkContext(
                spill.folder, grid, used_cameras, photos.__getitem__, depths, tolerance,
                diffuse_rms, basis,
            )  # fmt: skip
            del photos
        else:
            t1 = time.perf_counter()
            ctx_ref = _ChunkContext.write(
                spill.folder, grid, used_cameras, photo_paths, depths, tolerance,
                diffuse_rms, basis,
            )  # fmt: skip
            timings["share_s"] = round(time.perf_counter() - t1, 1)
        del depths
        medians = np.zeros((n, 3), np.float32)
        diffuse = np.zeros(n, bool)
        counts = np.zeros(n, np.int64)
        fitted_parts, totals = [], None
        tasks = [(c, (ctx_ref, c, p0, p1)) for c, (p0, p1) in enumerate(ranges)]
        results = executor.map(_gather_chunk, tasks, label="data lumispheres")
        for (p0, p1), part in zip(ranges, results, strict=True):
            medians[p0:p1] = part["medians"]
            counts[p0:p1] = part["counts"]
            diffuse[p0:p1] = part["diffuse"]
            fitted_parts.append(p0 + part["local"])
            s = part["stats"]
            totals = s if totals is None else {k: totals[k] + s[k] for k in totals}
            step(p1, n, f"data lumispheres, grid points {p1}/{n}")
        del part, results
        if isinstance(ctx_ref, _ChunkContext):  # the photos are no longer needed
            ctx_ref = _ChunkContext(spill.folder, *[None] * 6, basis)
        cache_state = "off"
        cached = _gather_cache.Gathered(  # this run's, kept for later runs when keyed
            grid, tolerance, medians, counts, diffuse, fitted_parts, totals
        )
        if key is not None:
            tmp = _gather_cache.prepare(estimate_dir, key, spill.folder, cached)
            if tmp is not None:
                pending.append(tmp)
                cache_state = "stored"
    return cached, executor, ctx_ref, cache_state, t0


def _backdrop(session: Session, config: EstimateConfig):
    """The held-out photos' object pixels (the coverage and union scores' reference):
    ``(level, mask function)``. The photo-mesh stage's silhouettes when it made the
    geometry (a real backdrop is not the simulator's black: a cloth of grey 20 to 33
    behind templeRing); a ``backdrop_level`` setting overrides the level; None: not
    black."""
    from reconstruct import silhouette

    record = session.stage_record("photo-mesh")
    tidy = {}
    level = config.backdrop_level
    if record is not None and session.writer_of(MERGED) == "photo-mesh":
        settings = record.get("config", {})
        level = settings.get("backdrop_level", 0) if level is None else level
        tidy = {"holes_pct": settings.get("silhouette_holes_pct", 0.0),
                "smooth_px": settings.get("silhouette_median_px", 0)}  # fmt: skip
    if not level:
        return 0, None
    import cv2

    def mask(photo8: np.ndarray) -> np.ndarray:
        grey = cv2.cvtColor(np.ascontiguousarray(photo8), cv2.COLOR_RGB2GRAY)  # photo8 is RGB
        return silhouette(grey, int(level), **tidy)

    return int(level), mask


def recorded_settings(config: EstimateConfig) -> dict:
    """The settings a run records (manifest, ``report.json``, the field's file) and is
    named by (:func:`run_name`): the method's resolved defaults, and the optional ones
    only when they are not at their default, so older runs keep their names."""
    lam = config.thin_plate_weight
    settings = {
        "method": config.method,
        "codewords": config.codebook_size,
        "dim": int(config.dim),
        "lambda": lam if lam == "auto" else float(lam),
        "mu": float(config.mu),
        "subdivision": int(config.subdivision),
        "holdout": int(config.heldout_every),
        "geometry": config.geometry,
        "spacing_px": float(config.spacing_px),
        "diffuse_rms": float(config.diffuse_rms),
        "training_size": int(config.training_size),
        "max_heldout_views": int(config.max_heldout_views),
    }
    if config.heldout_shots:
        settings["heldout_shots"] = list(config.heldout_shots)
    if config.backdrop_level is not None:
        settings["backdrop_level"] = int(config.backdrop_level)
    if config.exclude_within_deg:
        settings["exclude_within_deg"] = float(config.exclude_within_deg)
    if not config.fill_holes:
        settings["fill_holes"] = False
    if config.geometry == "ground-truth":
        settings.update(base_faces=int(config.base_faces), levels=int(config.levels))
    return settings


def _seen_by_geometry(session: Session, heldout_shots: list) -> list:
    """The held-out shots the surface was made from: a ``merged.ply`` from photos
    (``photo-mesh``) records the shots it left out; a scanner's saw no photo."""
    if session.writer_of(MERGED) != "photo-mesh":
        return []
    summary = (session.stage_record("photo-mesh") or {}).get("summary") or {}
    left_out = set(summary.get("heldout_shots") or [])
    return [int(s) for s in heldout_shots if int(s) not in left_out]


def _scene_and_photos(session, config, cameras, images, shot_indices, cameras_path):
    """The run's geometry (the subdivision mesh, or the true mesh subdivided here), the
    occluders, and which photos are held out or left out of the fit.

    Returns
    -------
    (SubdivisionMesh, list, (k,) bool, (k,) bool): mesh, occluders, held, excluded
    """
    from reconstruct import build_base_mesh, read_subdivision_npz

    check_photos([session.path(p) for p in images], cameras)
    if config.geometry == "ground-truth":
        vertices, faces = _read_mesh(session.path(GT_MESH))
        mesh = build_base_mesh(vertices, faces, base_faces=config.base_faces, levels=config.levels)
    else:
        mesh = read_subdivision_npz(session.path(SUBDIV))
    occluders = scene_occluders(session, config.geometry, mesh.vertices[-1])
    held, excluded = heldout_photos(
        cameras, shot_indices, mesh.vertices[-1], config.heldout_every,
        list(config.heldout_shots) if config.heldout_shots else None,
        config.exclude_within_deg, cameras_path,
    )  # fmt: skip
    used = int(np.sum(~held & ~excluded))
    if used < 2:
        raise EstimateError(f"{cameras_path}: too few photos left ({used})")
    return mesh, occluders, held, excluded


@dataclass(frozen=True)
class _Run:
    """One estimate run's inputs, read by :func:`run_estimate` before the manifest's
    check: the settings, its name, the cameras and where they came from."""

    session: Session
    config: EstimateConfig
    settings: dict
    name: str
    cameras: list
    images: list
    shot_indices: list
    cameras_rel: str
    step: Callable[[int, int, str], None]


def _estimate_run(
    run: _Run, executor_for: Callable[[int], ChunkExecutor], pending: list
) -> StageOutput:
    """The estimate itself: geometry and photos, gather, fit, report, written together."""
    session, config, settings, name = run.session, run.config, run.settings, run.name
    cameras, images, shot_indices, cameras_rel = (
        run.cameras, run.images, run.shot_indices, run.cameras_rel
    )  # fmt: skip
    step, out_dir = run.step, f"estimate/{run.name}"
    method, dim, mu, subdivision = config.method, config.dim, config.mu, config.subdivision
    codewords, lam = config.codebook_size, config.thin_plate_weight
    spacing_px, diffuse_rms = config.spacing_px, config.diffuse_rms
    training_size, max_heldout_views = config.training_size, config.max_heldout_views
    started = time.perf_counter()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    mesh, occluders, held, excluded = _scene_and_photos(
        session, config, cameras, images, shot_indices, session.path(cameras_rel)
    )
    used = np.flatnonzero(~held & ~excluded)
    timings["geometry_s"] = round(time.perf_counter() - t0, 1)
    used_cameras = [cameras[k] for k in used]
    photo_paths = [session.path(images[k]) for k in used]
    finest = (mesh.vertices[-1], mesh.faces[-1])
    basis = LumisphereBasis.build(subdivision)
    estimate_dir = session.path("estimate")
    key = None
    if config.gather_cache:
        key = _gather_cache.gather_key(
            code=_code(), mesh=mesh, occluders=occluders, cameras=used_cameras,
            photo_paths=photo_paths, spacing_px=spacing_px, diffuse_rms=diffuse_rms,
        )  # fmt: skip
    # The executor closes first (on an error too): no task writes to a removed spill.
    with contextlib.ExitStack() as run_stack:
        spill = run_stack.enter_context(_Spill(estimate_dir))
        g, executor, ctx_ref, cache_state, t0 = _gather_data(
            mesh, occluders, used_cameras, photo_paths, basis, spill, key, spacing_px,
            diffuse_rms, executor_for, run_stack, pending, step, timings,
        )  # fmt: skip
        grid, tolerance, medians, counts = g.grid, g.tolerance, g.medians, g.counts
        diffuse, fitted_parts, totals = g.diffuse, g.fitted_parts, g.totals
        fitted = np.concatenate(fitted_parts)
        timings["gather_s"] = round(time.perf_counter() - t0, 1)

        t0 = time.perf_counter()
        step(2, 4, f"fitting ({method}, {len(fitted)} points)")
        fit_timings: dict[str, float] = {}
        fit, lam_used, lam_curve = _fit_chunks(
            spill,
            [len(f) for f in fitted_parts],
            basis,
            method=method,
            codewords=codewords,
            dim=dim,
            lam=lam,
            mu=mu,
            training_size=training_size,
            executor=executor,
            ctx_ref=ctx_ref,
            timings=fit_timings,
            step=step,
        )
        del ctx_ref
        executor_info = executor.describe()
        executor.broadcast(_forget_worker_cache)
        executor.close()  # before the report: the workers' memory is free again
        timings["fit_s"] = round(time.perf_counter() - t0, 1)
        timings.update(fit_timings)  # the training and the projection, within fit_s
        field, filled, median_only = _field_of_fit(
            method, basis, grid, medians, counts, diffuse, fit, settings, config.fill_holes
        )

    # The report: the stored field rendered at held-out poses.
    step(3, 4, "report: rendering held-out views")
    t0 = time.perf_counter()
    base_of, corner_bary = finest_face_parameters(mesh)
    renderer = ViewRenderer(finest[0], finest[1], base_of, corner_bary, grid, occluders)
    held_idx = np.flatnonzero(held)
    if len(held_idx) > max_heldout_views:
        pick = np.linspace(0, len(held_idx) - 1, max_heldout_views).round().astype(int)
        held_idx = held_idx[pick]
    world = world_linear = None
    if session.path("ground_truth/world.json").exists() and session.path("rig.toml").exists():
        world, world_linear = _truth_camera(session)
    footprint = _Footprint(finest[0], finest[1], occluders[0]) if occluders else None
    backdrop_level, backdrop = _backdrop(session, config)
    score = score_heldout(
        lambda intrinsics, pose: renderer.render(field, basis, intrinsics, pose),
        [(shot_indices[k], images[k], *cameras[k]) for k in held_idx],
        lambda image, intrinsics: to_srgb8(load_photo(session.path(image), intrinsics)),
        world,
        footprint,
        truth_linear=world_linear,
        backdrop=backdrop,
    )
    per_view = score.views
    timings["report_s"] = round(time.perf_counter() - t0, 1)

    geometry_arrays = _geometry_arrays(mesh, grid)
    photograph = encode_photograph(field, geometry_arrays)
    photo_bytes = int(sum(cameras[k][0].width * cameras[k][0].height * 3 for k in used))
    report = {
        "schema": 1,
        "method": method,
        "settings": settings,
        "lambda_used": lam_used,
        "lambda_selection": lam_curve,
        "num_grid_points": int(grid.num_points),
        "num_photos_used": int(len(used)),
        "num_photos_heldout": int(held.sum()),
        "num_photos_excluded": int(excluded.sum()),
        "num_heldout_rendered": len(per_view),
        "heldout_seen_by_geometry": []
        if config.geometry == "ground-truth"
        else _seen_by_geometry(session, [shot_indices[k] for k in np.flatnonzero(held)]),
        "backdrop_level": backdrop_level,
        **score.pooled,
        **_size_figures(field, geometry_arrays, photograph, basis, photo_bytes),
        "points": _point_figures(fitted, diffuse, counts, filled, median_only),
        "samples": int(counts.sum()),
        "visibility": totals,
        "depth_tolerance_m": tolerance,
        "views": per_view,
        "executor": executor_info,
        # "reused": the grid and data lumispheres of an earlier run (estimate/.gather/);
        # "stored": gathered here and kept; "off": --no-gather-cache.
        "gather_cache": cache_state,
        "seconds": {**timings, "total_s": round(time.perf_counter() - started, 1)},
    }
    # Together: a new slf.npz never sits beside an old report (a full disk).
    atomic_write_files(
        [
            (session.path(f"{out_dir}/slf.npz"), field.encode_npz(geometry_arrays)),
            (session.path(f"{out_dir}/{PHOTOGRAPH}"), photograph),
            (session.path(f"{out_dir}/report.json"), _report_bytes(report)),
        ]
    )
    while pending:
        _gather_cache.commit(pending.pop(), key)
    summary = {
        "run": name,
        "grid_points": report["num_grid_points"],
        "photos_used": report["num_photos_used"],
        "heldout": report["num_photos_heldout"],
        "heldout_seen_by_geometry": report["heldout_seen_by_geometry"],
        "psnr_heldout_db": report["psnr_heldout_db"],
        "psnr_truth_db": report["psnr_truth_db"],
        "coverage_pct": report.get("coverage_pct"),
        "psnr_union_db": report.get("psnr_union_db"),
        "bytes_file": report["bytes_file"],
        "bytes_color": report["bytes_color"],
        "compression_ratio": report["compression_ratio"],
        "diffuse_points": report["points"]["diffuse_median_only"],
        "unseen_points": report["points"]["unseen"],
        "gather_cache": cache_state,
        "seconds": report["seconds"]["total_s"],
    }
    return StageOutput(
        outputs=[f"{out_dir}/slf.npz", f"{out_dir}/{PHOTOGRAPH}", f"{out_dir}/report.json"],
        summary=summary,
    )


def run_estimate(
    session: Session,
    config: EstimateConfig | None = None,
    *,
    force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Estimate and compress the surface light field; write ``estimate/<run>/``.

    Parameters
    ----------
    session : Session
    config : EstimateConfig, optional
        The settings (default ``EstimateConfig()``; ``estimate.PRESETS`` names others).
    force : bool
        Rerun even if the manifest says the run is up to date.
    progress : callable(done, total, message), optional

    Returns
    -------
    StageResult
        ``skipped`` when up to date; else the summary of ``estimate/<run>/report.json``.
    """
    config = EstimateConfig() if config is None else config
    geometry, workers, scheduler = config.geometry, config.workers, config.scheduler
    settings = recorded_settings(config)
    if geometry == "ground-truth":
        inputs = [GT_CAMERAS, GT_MESH]
        if session.path(GT_PLATFORM).exists():
            inputs.append(GT_PLATFORM)
        cameras_rel = GT_CAMERAS
    else:
        inputs = [CAMERAS, SUBDIV]
        cameras_rel = CAMERAS
    for rel in inputs:
        if not session.path(rel).exists():
            raise EstimateError(f"{session.path(rel)}: not found ({session.missing_hint(rel)})")
    cameras, images, shot_indices, _ = read_cameras(session, cameras_rel)
    images = linear_images(session, images)  # a bracketed shot's HDR merge where it has one
    inputs += sorted(set(images))
    name = run_name(config.method, settings)

    def step(k, total, text):
        if progress is not None:
            progress(k, total, text)

    def body() -> StageOutput:
        with contextlib.ExitStack() as stack:
            # A scheduler first: one that cannot be reached fails before any work.
            cluster = stack.enter_context(open_executor(scheduler=scheduler)) if scheduler else None

            def executor_for(num_points: int) -> ChunkExecutor:
                if cluster is not None:
                    return cluster
                count = workers
                if count is None:  # small grids in-process: a pool's start costs more
                    count = (os.cpu_count() or 1) if num_points >= POOL_MIN_POINTS else 1
                return stack.enter_context(open_executor(count))

            # A gather kept for later runs goes into place only once this run's outputs
            # are written: a run that fails adds nothing to the session.
            pending: list = []
            try:
                run = _Run(session, config, settings, name, cameras, images, shot_indices,
                           cameras_rel, step)  # fmt: skip
                return _estimate_run(run, executor_for, pending)
            finally:
                for tmp in pending:
                    _gather_cache.discard(tmp, session.path("estimate"))

    return run_stage(
        session, f"estimate:{name}", settings, inputs, body, force=force, code_version=_code()
    )


def _field_of_fit(method, basis, grid, medians, counts, diffuse, fit, settings, fill_holes):
    """The light field from the fit's per-point arrays; unseen grid points filled
    (``estimate._fill``) unless ``fill_holes`` is False.

    Returns
    -------
    (SurfaceLightField, int, (n,) bool): the field, the points filled, the median-only
    points
    """
    filled = 0
    median_only = diffuse | (counts == 0)
    if fill_holes:
        names = [k for k in ("values", "indices", "coefficients", "assignments") if k in fit]
        holes = fill_unseen(
            grid.positions, counts > 0, medians, ~median_only, {k: fit[k] for k in names}
        )
        medians, median_only, filled = holes.medians, ~holes.active, holes.filled
        fit.update(holes.per_point)
    field = SurfaceLightField.from_fit(
        method, basis, grid.normals, medians, median_only, fit, settings
    )
    return field, filled, median_only


def _size_figures(field, geometry_arrays, photograph: bytes, basis, photo_bytes: int) -> dict:
    """The report's sizes: the deliverable (``estimate._photograph``) as coded, against
    the 8-bit RGB photos the estimate used; and the paper's measure (Wood et al. 2000,
    Sec. 4.7), the colour arrays as stored before entropy coding (``slf.npz``) against
    the faired field."""
    coded = photograph_section_bytes(photograph)
    bytes_color = field.color_bytes()
    bytes_faired = int(field.num_points * len(basis.directions) * 3)
    return {
        "file": PHOTOGRAPH,
        "bytes_file": len(photograph),
        "bytes_geometry": coded["geometry"],
        "bytes_color": coded["color"],
        "ratio_to_photos": round(photo_bytes / len(photograph), 1),
        "bytes_color_arrays": bytes_color,
        "bytes_geometry_arrays": int(
            sum(a.nbytes for a in geometry_arrays.values()) + field.normals.nbytes
        ),
        "bytes_faired": bytes_faired,
        "compression_ratio": round(bytes_faired / bytes_color, 2),
    }


def _point_figures(fitted, diffuse, counts, filled: int, median_only) -> dict:
    """The report's count of grid points by what they store."""
    return {
        "fitted": int(len(fitted)),
        "diffuse_median_only": int(np.sum(diffuse & (counts > 0))),
        "unseen": int(np.sum(counts == 0)),
        # Unseen points given a diffused median and their nearest seen point's
        # view-dependent part (0 with fill_holes off).
        "filled": int(filled),
        "filled_view_dependent": int(np.count_nonzero(~median_only & (counts == 0))),
        # Median-only points skip the fit and the projection (the time saved shows in
        # fit_s) and store 3 bytes and a bit (the bytes saved show in
        # bytes_color_arrays).
    }


def _report_bytes(report: dict) -> bytes:
    """``report.json`` as ``atomic_write_json`` writes it; a figure that has no value
    (a PSNR over no pixels is NaN) is written as null rather than failing the run."""

    def finite(value):
        if isinstance(value, float) and not np.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: finite(v) for k, v in value.items()}
        if isinstance(value, list):
            return [finite(v) for v in value]
        return value

    plain = json.loads(json.dumps(report, default=lambda o: o.tolist()))  # NaN kept
    return (json.dumps(finite(plain), indent=2, allow_nan=False) + "\n").encode()


def _truth_camera(session: Session):
    """Two functions of (shot, intrinsics) for a simulated session, at the true pose of
    that shot without noise: (exact 8-bit sRGB image at pixel centres, object mask), and
    the exact linear image (h, w, 3), unclipped, 1.0 the locked exposure's white (one
    render serves both)."""
    from rigs.sim import SimCamera, build_world

    rig = load_rig(session.path("rig.toml"))
    world, _ = build_world(rig)
    truth = json.loads(session.path(GT_CAMERAS).read_text())
    poses = {int(s["index"]): np.asarray(s["world_from_cam"], np.float64) for s in truth["shots"]}
    exposure = float(rig.camera.exposure)
    last: dict = {}

    def linear(shot: int, intrinsics: CameraIntrinsics):
        if last.get("key") != (shot, intrinsics):
            camera = SimCamera(world, intrinsics, samples_per_pixel=1, noise_sigma=0.0)
            result = camera.render_linear(poses[shot], pixel_centres=True)
            last.update(key=(shot, intrinsics), value=result)
        return last["value"].radiance * exposure

    def render(shot: int, intrinsics: CameraIntrinsics):
        exact = linear(shot, intrinsics)
        return to_srgb8(exact), last["value"].object_coverage > 0.5

    return render, linear


def _geometry_arrays(mesh, grid) -> dict:
    """Geometry stored beside the colour (and counted as ``bytes_geometry_arrays``): the base
    mesh, every level's new vertex positions and parents, the grid layout and normals."""
    out = {
        "base_vertices": np.asarray(mesh.vertices[0], np.float32),
        "base_faces": np.asarray(mesh.faces[0], np.int32),
        "levels": np.array(len(mesh.faces) - 1, np.int32),
        "face_resolution": np.asarray(grid.face_resolution, np.int32),
    }
    for level in range(1, len(mesh.faces)):
        born = slice(len(mesh.vertices[level - 1]), len(mesh.vertices[level]))
        out[f"vertices_{level}"] = np.asarray(mesh.vertices[level][born], np.float32)
        out[f"parents_{level}"] = np.asarray(mesh.parents[level - 1], np.int32)
    return out
