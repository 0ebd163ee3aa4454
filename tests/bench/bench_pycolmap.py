"""pycolmap's incremental mapper beside this project's photos-only cameras stage, on the
same REAL Middlebury photos (templeRing, dinoSparseRing) with the same known
intrinsics: each session is imported with priors 1 degree / 10 mm off (as
``bench_photos_only``), and pycolmap (SIFT, exhaustive matching, the incremental
mapper) is run on its photos with the published K held fixed (camera model PINHOLE,
focal length, principal point and extra parameters not refined), once without priors
and once with the priors' camera centres as position priors (10 mm standard deviation,
Cartesian). pycolmap's pose priors hold positions (and a gravity direction) only, no
rotations, so the 1 degree rotation priors cannot be given. Its largest model is scored
like ours: registered views, rotation and centre errors after a similarity (Umeyama on
the camera centres) to the published poses, seconds. Writes ``photos_only_pycolmap.md``
(and the rows in ``bench_pycolmap.json``). One thread for pycolmap, as our stage uses one
core."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from tests.bench.bench_photos_only import SETS, perturbed_session, pose_errors, summary_row

PRIOR_SIGMA_M = 0.01


def _colmap(session, *, priors: bool, work: Path) -> tuple[list, float]:
    """pycolmap on the session's photos: world_from_cam per shot (None: not registered)
    and the seconds it took (features, matching, mapping)."""
    import pycolmap

    text = session.path("capture/shots.jsonl").read_text()
    records = [json.loads(line) for line in text.splitlines() if line.strip()]
    k = json.loads(session.path("capture/calib/intrinsics.json").read_text())["intrinsics"]
    images = session.path("capture/images")
    names = [Path(r["image"]).name for r in records]
    database = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(str(k[key]) for key in ("fx", "fy", "cx", "cy"))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    t0 = time.perf_counter()
    pycolmap.extract_features(
        database,
        images,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    if priors:
        db = pycolmap.Database.open(database)
        by_name = {image.name: image for image in db.read_all_images()}
        for name, record in zip(names, records, strict=True):
            prior = pycolmap.PosePrior()
            prior.corr_data_id = by_name[name].data_id
            prior.position = np.asarray(record["rig_from_cam_prior"], float)[:3, 3]
            prior.position_covariance = PRIOR_SIGMA_M**2 * np.eye(3)
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            db.write_pose_prior(prior)
        db.close()
    pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = 1
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.use_prior_position = priors
    models = pycolmap.incremental_mapping(database, images, work / "sparse", options=options)
    seconds = time.perf_counter() - t0
    poses = [None] * len(names)
    if models:
        best = max(models.values(), key=lambda m: m.num_reg_images())
        index = {name: i for i, name in enumerate(names)}
        for image in best.images.values():
            if image.has_pose:
                cam_from_world = image.cam_from_world
                cam_from_world = cam_from_world() if callable(cam_from_world) else cam_from_world
                poses[index[image.name]] = np.linalg.inv(_homogeneous(cam_from_world.matrix()))
    return poses, seconds


def _homogeneous(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: m.shape[0], :] = m
    return out


def _ours(session) -> tuple[list, float, dict]:
    from reconstruct import CamerasConfig, run_cameras

    t0 = time.perf_counter()
    result = run_cameras(session, CamerasConfig(photos_only=True), force=True)
    seconds = time.perf_counter() - t0
    solved = json.loads(session.path("reconstruct/cameras.json").read_text())
    poses = [None if s["world_from_cam"] is None else np.asarray(s["world_from_cam"])
             for s in solved["shots"]]  # fmt: skip
    return poses, seconds, result.summary


def _markdown(rows: list[dict]) -> str:
    keys = ["data", "method", "views", "registered", "median_deg", "max_deg",
            "median_centre_mm", "seconds"]  # fmt: skip
    lines = [
        "# Photos-only poses: this project against pycolmap's incremental mapper",
        "",
        "Real Middlebury photos, the published intrinsics held fixed; priors: each "
        "published pose turned 1 degree about a random axis and moved 10 mm (seed 7, the "
        "first view kept). Errors after a similarity (Umeyama on the camera centres) to the "
        "published poses; centre errors in mm of the published frame. pycolmap's pose "
        "priors are positions only (no rotation priors exist in its API). Written by "
        "`tests/bench/bench_pycolmap.py`.",
        "",
        "| " + " | ".join(keys) + " |",
        "|" + "---|" * len(keys),
    ]
    lines += ["| " + " | ".join(str(r.get(k)) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def run(out: Path) -> dict:
    import pycolmap

    rows = []
    for name, folder, par_name, turned in SETS:
        if not (folder / par_name).is_file():
            print(f"bench_pycolmap: {name} skipped, {folder} not present")
            continue
        with tempfile.TemporaryDirectory(prefix=f"bench-colmap-{name}-") as tmp:
            tmp = Path(tmp)
            session, published, _ = perturbed_session(tmp, folder, par_name, turned)
            n = len(published)
            poses, seconds, _ = _ours(session)
            rows.append({**summary_row(name, n, pose_errors(poses, published), seconds),
                         "method": "this project, priors 1 deg / 10 mm"})  # fmt: skip
            for priors in (False, True):
                work = tmp / f"colmap-{int(priors)}"
                work.mkdir()
                poses, seconds = _colmap(session, priors=priors, work=work)
                method = f"pycolmap {pycolmap.__version__}" + (
                    ", position priors 10 mm" if priors else ", no priors"
                )
                rows.append({**summary_row(name, n, pose_errors(poses, published), seconds),
                             "method": method})  # fmt: skip
        for row in rows[-3:]:
            print(" | ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    if not rows:
        return {"benchmark": "pycolmap", "skipped": "no data"}
    (out / "photos_only_pycolmap.md").write_text(_markdown(rows))
    return {"benchmark": "pycolmap", "pycolmap": pycolmap.__version__, "rows": rows}
