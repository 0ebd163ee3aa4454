"""Skip what is not needed, measured: for each skip the pipeline makes, the time or bytes
saved and that the result did not change.

- unchanged stages: a small simulated session (scans and 60 photos at 320 x 240) through
  register, merge, basemesh and estimate (PFA q2, true geometry), then every stage again
  with nothing changed: each rerun is an up-to-date check, and every output file keeps
  its sha256;
- reused gather: PFA q2 on the same small session gathering afresh
  (``--no-gather-cache``), then storing its gather, then starting from it
  (``estimate._gather_cache``, what a run with another method does); ``slf.npz`` is
  compared by sha256;
- culled cameras: the data lumispheres of the default gantry (``bench_estimate``'s
  session, 105 photos, true mesh) chunk by chunk with and without dropping the cameras
  that see a whole chunk from behind (:func:`estimate._gather.backfacing_cameras`); the
  lumispheres are compared bit for bit;
- diffuse points: ``bench_estimate``'s diffuse material with and without the median-only
  path (read from its ``estimate.json``, not rerun);
- LOD on small meshes: frame time (640 x 480, 12-frame orbit, PFA q2) of the uniform mesh
  against LOD at 4,000 to 256,000 finest faces: whether skipping LOD on a small mesh
  would pay (on an idle machine it did not: LOD was faster at every size, so no such
  skip is made; under load the two were even at 4,000 and 16,000 faces);
- convex objects' occlusion test: not a skip the pipeline makes (the depth images also
  guard silhouettes, which a convex object has too); their share of the estimate's time
  on the gantry is reported, which bounds what such a skip could save.

Writes ``skip.csv`` (one row per skip) and ``skip_lod.csv``. Times are wall seconds on a
shared machine (the 1-minute load average is recorded).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

SMALL_RIG = {
    "width": "320",
    "height": "240",
    "fx": "700.0",
    "fy": "700.0",
    "cx": "159.5",
    "cy": "119.5",
    "num_shots": "60",
    "grid_cols": "160",
    "grid_rows": "120",
}
LOD_LEVELS = [1, 2, 3, 4]  # 1000 base faces: 4,000 to 256,000 finest faces
LOD_FRAMES = 12
CULL_CHUNKS = 8  # of the 32 chunks, evenly spread


def _write_csv(path: Path, rows: list[dict]) -> None:
    # The csv module: the detail column holds commas.
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _small_session(folder: Path) -> Path:
    """``rigs/sim.toml`` at 320 x 240 with 60 photos and its scans, captured once."""
    from capture import CaptureConfig, run_capture
    from rigs import load_rig
    from tests.conftest import write_rig

    session = folder / "session"
    if not (session / "ground_truth" / "cameras.json").is_file():
        rig = write_rig(folder / "rigs", "sim.toml", **SMALL_RIG)
        print(f"capturing {session} ...", flush=True)
        run_capture(session, load_rig(rig), CaptureConfig(scans=True))
    return session


def _unchanged_stages(session_path: Path) -> list[dict]:
    from capture import Session
    from estimate import EstimateConfig, run_estimate
    from reconstruct import run_basemesh, run_merge, run_register

    session = Session.open(session_path)
    stages = [
        ("register", lambda force: run_register(session, force=force)),
        ("merge", lambda force: run_merge(session, force=force)),
        ("basemesh", lambda force: run_basemesh(session, force=force)),
        (
            "estimate",
            lambda force: run_estimate(
                session,
                EstimateConfig(geometry="ground-truth", workers=1, gather_cache=False),
                force=force,
            ),
        ),
    ]
    rows = []
    for name, call in stages:
        first = call(True)  # forced: the time of a real run
        before = {rel: _sha(session.path(rel)) for rel in first.outputs}
        again = call(False)
        after = {rel: _sha(session.path(rel)) for rel in first.outputs}
        rows.append({
            "skip": f"unchanged stage: {name}",
            "status_rerun": again.status,
            "run_s": round(first.seconds, 2),
            "skipped_s": round(again.seconds, 3),
            "saved_s": round(first.seconds - again.seconds, 2),
            "result_changed": before != after,
            "detail": f"{len(before)} output files, sha256 unchanged"
            if before == after else "outputs changed",
            "load_avg_1min": _load(),
        })  # fmt: skip
        print(rows[-1], flush=True)
    return rows


def _reused_gather(session_path: Path) -> dict:
    """PFA q2 gathering afresh, storing its gather, and reusing it: seconds and sha256."""
    from capture import Session
    from estimate import EstimateConfig, run_estimate

    session = Session.open(session_path)
    runs = {}
    for label, cache in (("fresh", False), ("store", True), ("reuse", True)):
        result = run_estimate(
            session,
            EstimateConfig(geometry="ground-truth", workers=1, gather_cache=cache),
            force=True,
        )
        slf = session.path(f"estimate/{result.summary['run']}/slf.npz")
        runs[label] = (result.seconds, _sha(slf), result.summary["gather_cache"])
    if [r[2] for r in runs.values()] != ["off", "stored", "reused"]:
        raise RuntimeError(f"reused gather: expected off, stored, reused; found {runs}")
    same = len({r[1] for r in runs.values()}) == 1
    row = {
        "skip": "reused gather (another run, same geometry and photos)",
        "status_rerun": runs["reuse"][2],
        "run_s": round(runs["fresh"][0], 2),
        "skipped_s": round(runs["reuse"][0], 2),
        "saved_s": round(runs["fresh"][0] - runs["reuse"][0], 2),
        "result_changed": not same,
        "detail": f"slf.npz sha256 {'identical' if same else 'DIFFERENT'} in all three; "
        f"storing the gather cost {runs['store'][0] - runs['fresh'][0]:+.2f} s",
        "load_avg_1min": _load(),
    }
    print(row, flush=True)
    return row


def _culled_cameras(gantry: Path) -> tuple[dict, dict]:
    """The gather with and without the back-facing camera cull; the depth images' time."""
    from capture import Session
    from estimate import grid_points
    from estimate._gather import (
        backfacing_cameras,
        default_depth_tolerance,
        depth_images,
        gather,
        load_photo,
    )
    from estimate._stages import GT_CAMERAS, GT_MESH, _read_mesh, scene_occluders
    from reconstruct import build_base_mesh, read_cameras

    session = Session.open(gantry)
    cameras, images, _, _ = read_cameras(session, GT_CAMERAS)
    report = json.loads(next((gantry / "estimate").glob("pfa-q2-*-gt/report.json")).read_text())
    held = {v["shot"] for v in report["views"]}
    keep = [k for k in range(len(cameras)) if k not in held][: report["num_photos_used"]]
    used = [cameras[k] for k in keep]
    mesh = build_base_mesh(*_read_mesh(session.path(GT_MESH)), base_faces=1000, levels=4)
    occluders = scene_occluders(session, "ground-truth", mesh.vertices[-1])
    grid = grid_points(mesh, cameras=used, max_spacing_px=1.0)
    t0 = time.perf_counter()
    depths = depth_images(used, [(mesh.vertices[-1], mesh.faces[-1]), *occluders])
    depth_s = time.perf_counter() - t0
    tolerance = default_depth_tolerance(grid, used)
    photos = [load_photo(session.path(images[k]), cameras[k][0]) for k in keep]
    m0 = len(mesh.faces[0])
    per = int(np.ceil(m0 / 32))
    firsts = np.linspace(0, 31, CULL_CHUNKS).round().astype(int) * per
    centres = np.array([w[:3, 3] for _, w in used])
    seconds = {True: 0.0, False: 0.0}
    culled = pairs = 0
    identical = True
    for first in firsts:
        p0, p1 = grid.point_range(first, min(m0, first + per))
        out = {}
        for cull in (False, True, False, True):  # alternated: load drifts evenly
            t = time.perf_counter()
            out[cull] = gather(grid, used, photos.__getitem__, depths, depth_tolerance_m=tolerance,
                               point_range=(p0, p1), cull_cameras=cull)  # fmt: skip
            seconds[cull] += (time.perf_counter() - t) / 2
        a, b = out[False], out[True]
        identical &= all(
            np.array_equal(getattr(a[0], k), getattr(b[0], k))
            for k in ("offsets", "directions", "colors", "photo_ids")
        ) and all(np.array_equal(getattr(a[1], k), getattr(b[1], k))
                  for k in ("backfacing", "frustum", "edge", "occluded", "kept"))  # fmt: skip
        culled += int(backfacing_cameras(grid.positions[p0:p1], grid.normals[p0:p1], centres).sum())
        pairs += len(used)
    cull_row = {
        "skip": "culled cameras (whole chunk back-facing)",
        "status_rerun": f"{culled}/{pairs} chunk-camera pairs culled",
        "run_s": round(seconds[False], 2),
        "skipped_s": round(seconds[True], 2),
        "saved_s": round(seconds[False] - seconds[True], 2),
        "result_changed": not identical,
        "detail": f"gather of {CULL_CHUNKS} of 32 chunks, {len(used)} photos; lumispheres "
        + ("bit-identical" if identical else "DIFFER"),
        "load_avg_1min": _load(),
    }
    convex_row = {
        "skip": "convex objects' occlusion test (not made)",
        "status_rerun": "not a skip the pipeline makes",
        "run_s": round(depth_s, 2),
        "skipped_s": None,
        "saved_s": None,
        "result_changed": None,
        "detail": f"depth images of {len(used)} photos: {depth_s:.1f} s of the estimate's "
        f"{report['seconds']['total_s']} s (an upper bound on what a convex skip could save; "
        "the same images also mark silhouettes)",
        "load_avg_1min": _load(),
    }
    print(cull_row, convex_row, sep="\n", flush=True)
    return cull_row, convex_row


def _diffuse(out: Path) -> list[dict]:
    path = out / "estimate.json"
    if not path.is_file():
        return [{"skip": "diffuse points", "status_rerun": "bench_estimate not run",
                 "run_s": None, "skipped_s": None, "saved_s": None, "result_changed": None,
                 "detail": "", "load_avg_1min": _load()}]  # fmt: skip
    skip = json.loads(path.read_text())["skip"]
    rows = []
    for method in ("fair", "pfa"):
        on = next(r for r in skip if r["label"] == f"{method} skip")
        off = next(r for r in skip if r["label"] == f"{method} no skip")
        rows.append({
            "skip": f"diffuse points ({method})",
            "status_rerun": f"{off['fitted_points'] - on['fitted_points']} points median-only",
            "run_s": off["total_s"],
            "skipped_s": on["total_s"],
            "saved_s": round(off["total_s"] - on["total_s"], 1),
            "result_changed": abs(on["psnr_truth_db"] - off["psnr_truth_db"]) > 0.1,
            "detail": f"bytes {off['bytes_color']} -> {on['bytes_color']}; PSNR vs truth "
            f"{off['psnr_truth_db']} -> {on['psnr_truth_db']} dB",
            "load_avg_1min": None,
        })  # fmt: skip
    return rows


def _lod_small(session_path: Path, out: Path) -> list[dict]:
    from capture import Session
    from estimate._stages import GT_CAMERAS, scene_occluders
    from reconstruct import read_cameras
    from render import SlfScene
    from render._lod import LodOptions
    from render._views import orbit_poses, resized
    from tests.bench.bench_estimate import _estimate
    from tests.bench.bench_slf_render import _psnr

    session = Session.open(session_path)
    cameras, _, _, world_from_rig = read_cameras(session, GT_CAMERAS)
    intrinsics = resized(cameras[0][0], 640, 480)
    up = world_from_rig[:3, 2]
    rows = []
    for levels in LOD_LEVELS:
        run = _estimate(session_path, ["--method", "pfa", "--levels", str(levels)])["run"]
        scene = SlfScene.load(session.path(f"estimate/{run}/slf.npz"))
        scene.occluders = scene_occluders(session, "ground-truth", scene.vertices)
        centre, _ = scene.centre_and_radius()
        distance = float(np.median([np.linalg.norm(w[:3, 3] - centre) for _, w in cameras]))
        poses = orbit_poses(centre, up, LOD_FRAMES, 25.0, distance)
        scene.render(intrinsics, poses[0])  # warm-up (numba)
        t0 = time.perf_counter()
        state = scene.lod_state(LodOptions(0.5, 0.2, 4))
        build_s = time.perf_counter() - t0  # includes the hierarchy, built once per scene
        for _ in range(4):
            state.update(intrinsics, poses[0])
        uniform = [scene.render(intrinsics, p) for p in poses]
        lod = [scene.render(intrinsics, p, state) for p in poses]
        rows.append({
            "finest_faces": len(scene.faces[-1]),
            "uniform_frame_ms": round(statistics.median(
                1000 * (f.pass1_s + f.pass2_s) for f in uniform), 1),
            "lod_frame_ms": round(statistics.median(
                1000 * (f.lod_s + f.pass1_s + f.pass2_s) for f in lod), 1),
            "lod_update_ms": round(statistics.median(1000 * f.lod_s for f in lod), 1),
            "lod_faces": int(statistics.median(f.faces_shown for f in lod)),
            "hierarchy_s": round(build_s, 2),
            "lod_vs_uniform_db_min": round(min(
                _psnr(a, b) for a, b in zip(lod, uniform, strict=True)), 2),
            "load_avg_1min": _load(),
        })  # fmt: skip
        print("LOD", rows[-1], flush=True)
    _write_csv(out / "skip_lod.csv", rows)
    return rows


def run(out: Path) -> dict:
    from tests.bench.bench_estimate import _capture, _estimate

    small = _small_session(out / "work" / "skip-small")
    gantry = _capture(out / "work" / "gantry")
    if not list((gantry / "estimate").glob("pfa-q2-*-gt/report.json")):
        _estimate(gantry, ["--method", "pfa", "--dim", "2"])
    rows = _unchanged_stages(small)
    rows.append(_reused_gather(small))
    rows += list(_culled_cameras(gantry))
    rows += _diffuse(out)
    lod = _lod_small(small, out)
    for r in lod[:2]:  # the small meshes: what skipping LOD there would change
        rows.append({
            "skip": f"LOD on a small mesh ({r['finest_faces']} faces; not made)",
            "status_rerun": "LOD faster" if r["lod_frame_ms"] < r["uniform_frame_ms"]
            else "uniform faster or even",
            "run_s": round(r["lod_frame_ms"] / 1000, 4),
            "skipped_s": round(r["uniform_frame_ms"] / 1000, 4),
            "saved_s": round((r["lod_frame_ms"] - r["uniform_frame_ms"]) / 1000, 4),
            "result_changed": None,
            "detail": f"per 640 x 480 frame, LOD {r['lod_vs_uniform_db_min']} dB against "
            f"uniform, hierarchy {r['hierarchy_s']} s once",
            "load_avg_1min": r["load_avg_1min"],
        })  # fmt: skip
    _write_csv(out / "skip.csv", rows)
    print("\nskips: time saved, result unchanged")
    for r in rows:
        print(f"  {r['skip']:<48} {r['run_s']} -> {r['skipped_s']} s  changed={r['result_changed']}"
              f"  {r['detail']}")  # fmt: skip
    return {"benchmark": "skip", "skips": rows, "lod_small": lod}
