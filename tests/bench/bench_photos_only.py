"""Photos-only pose refinement (``cameras --no-mesh``) on the REAL Middlebury rings:
templeRing (47 views, textured) and dinoSparseRing (16 views, textureless plaster on
black). The published calibration is perturbed by 1 degree about a random axis and
10 mm per view (all but the first), imported, refined, then similarity-aligned
(Umeyama on the camera centres) to the published poses; rotation errors per view and
centre errors (mm, the published frame's metres). Writes ``photos_only.csv``, one row
per data set. Issue 32 asks for 16 of 16 dinosaur views at a median of at most 0.25
degrees and 47 of 47 temple views at most 0.1 degrees; every registered view more than
1 degree off is counted (``over_1_deg``). Each set runs twice: ``--contours off`` (the
features alone) and the default ``auto`` (the outlines' epipolar tangencies where the
features leave photos unsolved, ``reconstruct._tangency``)."""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data"
TEMPLE = DATA / "middlebury-templeRing"
# (name, folder, par file, stored files turned relative to their calibration)
SETS = (
    ("templeRing", TEMPLE, "templeR_par.txt", True),
    ("dinoSparseRing", DATA / "middlebury-dinoSparseRing", "dinoSR_par.txt", False),
)


def umeyama(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``b ~ s R a + t`` that best maps points ``a`` onto ``b`` (n, 3)
    in least squares: (s, R (3, 3), t (3,))."""
    ma, mb = a.mean(0), b.mean(0)
    h = (a - ma).T @ (b - mb)
    u, sv, vt = np.linalg.svd(h)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rotation = vt.T @ d @ u.T
    scale = float(np.trace(np.diag(sv) @ d) / np.sum((a - ma) ** 2))
    return scale, rotation, mb - scale * rotation @ ma


def pose_errors(poses: list, published: list) -> dict:
    """Registered count and errors of ``poses`` (world_from_cam (4, 4), None where not
    registered) after the similarity (on the camera centres) to ``published``: rotation
    (degrees) per view, centre (mm in the published frame's units, metres)."""
    from rigs import rotation_angle_deg

    ok = [k for k, p in enumerate(poses) if p is not None]
    if len(ok) < 3:
        return {"registered": len(ok), "rotation_deg": [], "centre_mm": []}
    a = np.array([poses[k][:3, 3] for k in ok])
    b = np.array([published[k][:3, 3] for k in ok])
    s, rotation, t = umeyama(a, b)
    rot, centre = [], []
    for k in ok:
        aligned = np.eye(4)
        aligned[:3, :3] = rotation @ poses[k][:3, :3]
        rot.append(rotation_angle_deg(aligned, published[k]))
        centre.append(1000 * float(np.linalg.norm(s * rotation @ poses[k][:3, 3] + t
                                                  - published[k][:3, 3])))  # fmt: skip
    return {"registered": len(ok), "rotation_deg": rot, "centre_mm": centre}


def summary_row(name: str, views: int, errors: dict, seconds: float) -> dict:
    rot, centre = np.array(errors["rotation_deg"]), np.array(errors["centre_mm"])
    some = len(rot) > 0
    return {
        "data": name,
        "views": views,
        "registered": errors["registered"],
        "median_deg": round(float(np.median(rot)), 3) if some else None,
        "max_deg": round(float(np.max(rot)), 3) if some else None,
        "over_1_deg": int(np.sum(rot > 1.0)),
        "median_centre_mm": round(float(np.median(centre)), 2) if some else None,
        "seconds": round(seconds, 1),
    }


def published_turns(folder: Path, views) -> dict[str, int]:
    """Quarter turns of each stored file relative to the *published* calibration
    (``detect_image_turns``: epipolar residuals of matched features)."""
    import cv2

    from capture._import_middlebury import detect_image_turns

    images = [cv2.imread(str(folder / v.name), cv2.IMREAD_GRAYSCALE) for v in views]
    found = detect_image_turns(views, images)
    return {v.name: int(k) for v, k in zip(views, found.turns, strict=True)}


def perturbed_session(tmp: Path, folder: Path, par_name: str, turned: bool):
    """Import ``folder``'s photos with priors 1 degree / 10 mm off (seed 7, the first
    view kept): (session, published world_from_cams, priors)."""
    from capture import (
        Session,
        import_photos_middlebury,
        parse_middlebury_par,
        perturb_poses,
        write_middlebury_par,
    )

    views = parse_middlebury_par((folder / par_name).read_text(), source="par")
    published = [v.world_from_cam for v in views]
    priors = perturb_poses(published, rotation_deg=1.0, translation_m=0.01, seed=7, keep=(0,))
    par = tmp / par_name
    par.write_text(write_middlebury_par(
        [dataclasses.replace(v, world_from_cam=p) for v, p in zip(views, priors, strict=True)]
    ))  # fmt: skip
    # The stored templeRing files are turned relative to their calibration (a quarter
    # turn one way for the first 31 views, the other way for the rest). The perturbed
    # calibration defeats the epipolar orientation check, so the turns are measured once
    # from the published one and given. The dinosaur's files are stored as calibrated.
    turns = published_turns(folder, views) if turned else 0
    import_photos_middlebury(tmp / "s", par, images_dir=folder, image_turns=turns)
    return Session.open(tmp / "s"), published, priors


def run_one(name: str, folder: Path, par_name: str, turned: bool, contours: str = "auto") -> dict:
    from reconstruct import CamerasConfig, run_cameras
    from rigs import rotation_angle_deg

    with tempfile.TemporaryDirectory(prefix=f"bench-{name}-") as tmp:
        session, published, priors = perturbed_session(Path(tmp), folder, par_name, turned)
        t0 = time.perf_counter()
        config = CamerasConfig(photos_only=True, contours=contours)
        result = run_cameras(session, config, force=True)
        seconds = time.perf_counter() - t0
        solved = json.loads(session.path("reconstruct/cameras.json").read_text())
    poses = [None if s["world_from_cam"] is None else np.asarray(s["world_from_cam"])
             for s in solved["shots"]]  # fmt: skip
    errors = pose_errors(poses, published)
    prior_errors = [rotation_angle_deg(p, q) for p, q in zip(priors, published, strict=True)]
    row = summary_row(name, len(poses), errors, seconds)
    row.update({
        "outlines": contours,
        "prior_median_deg": round(float(np.median(prior_errors)), 3),
        "median_rms_px": result.summary.get("median_rms_px"),
        "outlines_used": (result.summary.get("contours") or {}).get("used"),
        "weakly_pinned": len(result.summary.get("weakly_pinned") or []),
        "features_s": result.summary.get("features_s"),
        "matching_s": result.summary.get("matching_s"),
        "refine_s": result.summary.get("refine_s"),
        "outlines_s": result.summary.get("outlines_s"),
    })  # fmt: skip
    print(" | ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    row["failed"] = result.summary.get("failed")
    row["per_view_deg"] = [round(e, 3) for e in errors["rotation_deg"]]
    return row


def run(out: Path) -> dict:
    print("\nphotos-only, priors 1 deg / 10 mm off:")
    rows = []
    for name, folder, par_name, turned in SETS:
        if not (folder / par_name).is_file():
            print(f"bench_photos_only: {name} skipped, {folder} not present")
            continue
        # Side by side: the features alone, and the default (the outlines' epipolar
        # tangencies where the features leave photos unsolved).
        for contours in ("off", "auto"):
            rows.append(run_one(name, folder, par_name, turned, contours))
    if not rows:
        return {"benchmark": "photos_only", "skipped": f"{DATA} not present"}
    keys = [k for k in rows[0] if k not in ("failed", "per_view_deg")]
    (out / "photos_only.csv").write_text(
        ",".join(keys) + "\n"
        + "".join(",".join(str(r.get(k)) for k in keys) + "\n" for r in rows)
    )  # fmt: skip
    return {"benchmark": "photos_only", "rows": rows}
