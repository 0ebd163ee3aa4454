"""Photo-to-mesh pose refinement (``slf-reconstruct SESSION cameras``) on the default
simulated gantry (``rigs/sim.toml``: 120 photos, seeded kinematic errors, the object's
placement unknown), captured with its range scans, registered and merged: run time
against pose error for the modes (rig, free, photos-only) and SIFT feature counts, on
the merged mesh and on the true one. Writes ``cameras.csv`` and ``cameras.png``.

Errors are against the simulator's true camera poses (``ground_truth/cameras.json``):
- on the true mesh, directly (the mesh's frame is the true world);
- on the merged mesh, through the anchor scan's correction (the registered world is the
  anchor's prior frame; ``tests/system/test_sim_reconstruct.py``), as the README reports;
- photos-only, after the similarity (Umeyama on the camera centres) that best maps the
  estimate onto the truth, since its frame is fixed only by the priors.
Issue 5 asks for 0.05 degrees, 0.5 mm and 0.5 px (medians) on the simulated gantry.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

# (label, mesh, mode, features): the default first; feature counts in rig mode on the
# merged mesh, where the targets apply; then the other modes.
RUNS = [
    ("rig, merged mesh, 4000 features (default)", "merged", "rig", 4000),
    ("rig, merged mesh, 2000 features", "merged", "rig", 2000),
    ("rig, merged mesh, 1000 features", "merged", "rig", 1000),
    ("rig, merged mesh, 8000 features", "merged", "rig", 8000),
    ("rig, true mesh, 4000 features", "true", "rig", 4000),
    ("free, merged mesh, 4000 features", "merged", "free", 4000),
    ("photos-only, 4000 features", "none", None, 4000),
]


def _session(folder: Path, rig: Path | None = None) -> Path:
    """The session of ``rig`` (default: the shipped gantry) in ``folder``, with scans,
    captured once, registered and merged."""
    from capture import CaptureConfig, Session, run_capture
    from reconstruct import run_merge, run_register
    from rigs import load_rig

    session = folder / "session"
    if not (session / "ground_truth" / "cameras.json").is_file():
        print(f"capturing {session} (photos and scans) ...", flush=True)
        rig = rig or Path(__file__).resolve().parents[2] / "rigs/sim.toml"
        run_capture(session, load_rig(rig), CaptureConfig())
    opened = Session.open(session)
    run_register(opened)
    run_merge(opened)
    return session


def _anchor_correction(session) -> np.ndarray:
    """Registered world -> true world (the simulator test's correction, through the
    anchor scan)."""
    from tests.system.test_sim_reconstruct import _anchor_correction as correction

    registration = json.loads(session.path("reconstruct/registration.json").read_text())
    truth = json.loads(session.path("ground_truth/scans.json").read_text())
    return correction(
        registration, {e["file"]: np.array(e["world_from_scan"]) for e in truth["scans"]}
    )


def fit_mesh_frame(
    source_m: np.ndarray,
    target_m: np.ndarray,
    target_faces: np.ndarray,
    start: np.ndarray,
    *,
    reach_m: float = 1e-3,
    max_iterations: int = 100,
) -> np.ndarray:
    """target_from_source (4, 4) that best lays the points ``source_m`` (n, 3) on the
    mesh ``target_m`` (m, 3), ``target_faces`` (f, 3), from ``start`` (4, 4).

    Gauss-Newton on the distances to the closest points of the mesh's faces (not of its
    vertices: on a 20,000-face ellipsoid, tangent planes at the vertices biased the fit
    by 0.007 degrees, started at the answer), Tukey-weighted over ``reach_m``, rotations
    about the source's centroid; stops when a step turns less than 1e-9 rad and moves
    less than 1e-10 m.
    """
    from scipy.spatial.transform import Rotation

    from reconstruct._tracks import MeshSurface

    surface = MeshSurface(target_m, target_faces)
    transform = np.array(start, dtype=float)
    for _ in range(max_iterations):
        moved = source_m @ transform[:3, :3].T + transform[:3, 3]
        closest, normals, distance = surface.closest(moved)
        keep = distance < reach_m
        if keep.sum() < 6:
            raise ValueError(f"fit_mesh_frame: {int(keep.sum())} points within {reach_m} m")
        centre = moved[keep].mean(axis=0)
        p, n = moved[keep] - centre, normals[keep]
        residual = np.einsum("ij,ij->i", moved[keep] - closest[keep], n)
        weight = (1.0 - (residual / reach_m) ** 2) ** 2
        jac = np.hstack([np.cross(p, n), n])
        step = np.linalg.solve(
            (jac * weight[:, None]).T @ jac, -(jac * weight[:, None]).T @ residual
        )
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_rotvec(step[:3]).as_matrix()
        turn[:3, 3] = centre + step[3:] - turn[:3, :3] @ centre  # about the centroid
        transform = turn @ transform
        if np.linalg.norm(step[:3]) < 1e-9 and np.linalg.norm(step[3:]) < 1e-10:
            break
    return transform


def _mesh_fit_correction(session, correction: np.ndarray) -> tuple[np.ndarray, float]:
    """Registered world -> true world that best lays the merged mesh on the true one.

    The anchor's correction puts the merged mesh where the anchor scan's registration
    puts it; the merged mesh averages every scan, so it sits a little turned against the
    truth even in that frame. :func:`fit_mesh_frame` of the merged mesh's vertices (60,000
    of them) onto the true mesh, from the anchor's correction, takes that turn out:
    cameras compared in this frame are judged against the mesh they were refined on,
    which is what the lumispheres see. Returns the correction and the angle (degrees)
    between the two frames.
    """
    from reconstruct import MERGED
    from rigs import read_mesh, rotation_angle_deg

    true_v, true_f = read_mesh(session.path("ground_truth/mesh.ply"))
    merged_v, _ = read_mesh(session.path(MERGED))
    source = merged_v[np.random.default_rng(0).permutation(len(merged_v))[:60000]]
    fitted = fit_mesh_frame(source, true_v, true_f, correction)
    return fitted, float(rotation_angle_deg(fitted, correction))


def _similarity_rotation(estimate: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation and scale of the similarity that best maps the centres ``estimate`` onto
    ``truth`` (n, 3): the rotation is bench_photos_only's Umeyama; the scale is then the
    least-squares one, which is Umeyama's."""
    from tests.bench.bench_photos_only import _umeyama_rotation

    rotation = _umeyama_rotation(estimate, truth)
    a, b = estimate - estimate.mean(0), truth - truth.mean(0)
    return rotation, float(np.sum(b * (a @ rotation.T)) / np.sum(a**2))


def _errors(solved: dict, truth: dict, correction: np.ndarray | None) -> dict:
    """Median and max rotation (degrees), median centre error (mm), median RMS (px), and
    the median of the shots' formal rotation standard deviations (degrees)."""
    true = {s["index"]: np.asarray(s["world_from_cam"]) for s in truth["shots"]}
    shots = [s for s in solved["shots"] if s["world_from_cam"] is not None]
    est = np.array([np.asarray(s["world_from_cam"]) for s in shots])
    ref = np.array([true[s["index"]] for s in shots])
    if correction is None:  # photos-only: the best similarity onto the truth
        rotation, scale = _similarity_rotation(est[:, :3, 3], ref[:, :3, 3])
        centres = est[:, :3, 3] - est[:, :3, 3].mean(0)
        est = est.copy()
        est[:, :3, 3] = scale * centres @ rotation.T + ref[:, :3, 3].mean(0)
        est[:, :3, :3] = rotation @ est[:, :3, :3]
    else:
        est = correction @ est
    from rigs import rotation_angle_deg

    rot = np.array([rotation_angle_deg(e, t) for e, t in zip(est, ref, strict=True)])
    mm = 1000 * np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=1)
    rms = [s["reprojection_rms_px"] for s in shots]
    # The stage's own formal standard deviation (rig mode and photos-only), to set
    # beside the error: None where the stage does not write it.
    sigma = [s.get("rotation_sigma_deg") for s in shots]
    known = [x for x in sigma if x is not None]
    return {
        "registered": f"{len(shots)}/{len(solved['shots'])}",
        "median_deg": round(float(np.median(rot)), 4),
        "max_deg": round(float(np.max(rot)), 4),
        "median_mm": round(float(np.median(mm)), 3),
        "median_rms_px": round(float(np.median(rms)), 3),
        "median_sigma_deg": round(float(np.median(known)), 4) if known else None,
    }


def run(out: Path) -> dict:
    from capture import Session
    from reconstruct import CamerasConfig, run_cameras

    session = Session.open(_session(out / "work" / "gantry-scans"))
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    correction = _anchor_correction(session)
    mesh_fit, mesh_turn_deg = _mesh_fit_correction(session, correction)
    print(f"merged mesh against the truth in the anchor's frame: turned {mesh_turn_deg:.4f} deg")
    rows = []
    print("\ncameras on the simulated gantry (120 photos), errors against the true poses")
    for label, mesh, mode, features in RUNS:
        t0 = time.perf_counter()
        config = CamerasConfig(
            mode=mode,
            mesh="ground_truth/mesh.ply" if mesh == "true" else None,
            photos_only=mesh == "none",
            max_features=features,
        )
        result = run_cameras(session, config, force=True)
        seconds = time.perf_counter() - t0
        solved = json.loads(session.path("reconstruct/cameras.json").read_text())
        frame = None if mesh == "none" else np.eye(4) if mesh == "true" else correction
        row = {"label": label, "mesh": mesh, "mode": mode or "photos-only",
               "features": features, **_errors(solved, truth, frame),
               "seconds": round(seconds, 1)}  # fmt: skip
        if mesh == "merged":  # the same poses judged in the merged mesh's best frame
            fit = _errors(solved, truth, mesh_fit)
            row["mesh_frame_median_deg"] = fit["median_deg"]
            row["mesh_frame_median_mm"] = fit["median_mm"]
        for key in ("features_s", "matching_s"):
            if key in result.summary:
                row[key] = result.summary[key]
        if "contours" in result.summary:
            row["contours"] = result.summary["contours"]["used"]
        rows.append(row)
        print(" | ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    (out / "cameras.csv").write_text(
        "\n".join([",".join(keys)] + [",".join(str(r.get(k, "")) for k in keys) for r in rows])
        + "\n"
    )
    _plot(rows, out / "cameras.png")
    return {"benchmark": "cameras", "rows": rows}


def _plot(rows: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for row in rows:
        ax.scatter(row["seconds"], row["median_deg"], s=30)
        ax.annotate(row["label"], (row["seconds"], row["median_deg"]), fontsize=7,
                    xytext=(4, 2), textcoords="offset points")  # fmt: skip
    ax.axhline(0.05, color="grey", lw=0.8, ls="--")
    ax.text(ax.get_xlim()[0], 0.05, " issue 5 target", va="bottom", fontsize=7, color="grey")
    ax.set_xlabel("run time (s)")
    ax.set_ylabel("median rotation error (degrees)")
    ax.set_yscale("log")
    ax.set_title("cameras: simulated gantry, 120 photos")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
