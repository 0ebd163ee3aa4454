"""Photos-only pose refinement (``cameras --no-mesh``) on the REAL Middlebury templeRing:
the published calibration perturbed by 1 degree and 10 mm per view (all but the first),
imported, refined, then similarity-aligned (Umeyama on the camera centres) to the
published poses; rotation errors per view. Writes ``photos_only.csv``.
Issue 5 asks for a median of 0.2 degrees over 90 % of the views, and every view more
than 1 degree off reported (``over_1_deg`` counts the registered views that are not)."""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
TEMPLE = ROOT.parent / "shared" / "data" / "middlebury-templeRing"


def _umeyama_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation of the similarity that best maps points ``a`` onto ``b`` (n, 3)."""
    h = (a - a.mean(0)).T @ (b - b.mean(0))
    u, _, vt = np.linalg.svd(h)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    return vt.T @ d @ u.T


def _published_turns(views) -> dict[str, int]:
    """Quarter turns of each stored templeRing file relative to the *published*
    calibration (``detect_image_turns``: epipolar residuals of matched features)."""
    import cv2

    from capture._import_middlebury import detect_image_turns

    images = [cv2.imread(str(TEMPLE / v.name), cv2.IMREAD_GRAYSCALE) for v in views]
    found = detect_image_turns(views, images)
    return {v.name: int(k) for v, k in zip(views, found.turns, strict=True)}


def run(out: Path) -> dict:
    if not (TEMPLE / "templeR_par.txt").is_file():
        print(f"\nbench_photos_only: skipped, {TEMPLE} not present")
        return {"benchmark": "photos_only", "skipped": f"{TEMPLE} not present"}
    from capture import (
        Session,
        import_photos_middlebury,
        parse_middlebury_par,
        perturb_poses,
        write_middlebury_par,
    )
    from reconstruct import CamerasConfig, run_cameras
    from rigs import rotation_angle_deg

    views = parse_middlebury_par((TEMPLE / "templeR_par.txt").read_text(), source="par")
    published = [v.world_from_cam for v in views]
    priors = perturb_poses(published, rotation_deg=1.0, translation_m=0.01, seed=7, keep=(0,))
    with tempfile.TemporaryDirectory(prefix="bench-temple-") as tmp:
        par = Path(tmp) / "templeR_par.txt"
        par.write_text(write_middlebury_par(
            [dataclasses.replace(v, world_from_cam=p) for v, p in zip(views, priors, strict=True)]
        ))  # fmt: skip
        # The stored files are turned relative to their calibration (a quarter turn one
        # way for the first 31 views, the other way for the rest). The perturbed
        # calibration defeats the epipolar orientation check, so the turns are measured
        # once from the published one and given.
        turns = _published_turns(views)
        import_photos_middlebury(Path(tmp) / "s", par, images_dir=TEMPLE, image_turns=turns)
        session = Session.open(Path(tmp) / "s")
        t0 = time.perf_counter()
        result = run_cameras(session, CamerasConfig(photos_only=True), force=True)
        seconds = time.perf_counter() - t0
        solved = json.loads(session.path("reconstruct/cameras.json").read_text())
    poses = [None if s["world_from_cam"] is None else np.asarray(s["world_from_cam"])
             for s in solved["shots"]]  # fmt: skip
    ok = [k for k, p in enumerate(poses) if p is not None]
    rotation = _umeyama_rotation(np.array([poses[k][:3, 3] for k in ok]),
                                 np.array([published[k][:3, 3] for k in ok]))  # fmt: skip
    errors = []
    for k in ok:
        aligned = np.eye(4)
        aligned[:3, :3] = rotation @ poses[k][:3, :3]
        errors.append(rotation_angle_deg(aligned, published[k]))
    prior_errors = [rotation_angle_deg(p, q) for p, q in zip(priors, published, strict=True)]
    row = {
        "views": len(poses),
        "registered": len(ok),
        "median_deg": round(float(np.median(errors)), 3),
        "max_deg": round(float(np.max(errors)), 3),
        "over_1_deg": int(np.sum(np.array(errors) > 1.0)),
        "prior_median_deg": round(float(np.median(prior_errors)), 3),
        "median_rms_px": result.summary.get("median_rms_px"),
        "features_s": result.summary.get("features_s"),
        "matching_s": result.summary.get("matching_s"),
        "refine_s": result.summary.get("refine_s"),
        "seconds": round(seconds, 1),
    }
    print("\nphotos-only, templeRing, priors 1 deg / 10 mm off:")
    print(" | ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    keys = list(row)
    (out / "photos_only.csv").write_text(
        ",".join(keys) + "\n" + ",".join(str(row[k]) for k in keys) + "\n"
    )
    return {"benchmark": "photos_only", **row, "per_view_deg": [round(e, 3) for e in errors]}
