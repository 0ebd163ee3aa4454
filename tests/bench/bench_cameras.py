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


def _session(folder: Path) -> Path:
    """The shipped gantry's session with scans, registered and merged once."""
    from capture import CaptureOptions, Session, run_capture
    from reconstruct._stages import run_merge, run_register
    from rigs import load_rig

    session = folder / "session"
    if not (session / "ground_truth" / "cameras.json").is_file():
        print(f"capturing {session} (photos and scans) ...", flush=True)
        run_capture(session, load_rig(Path(__file__).resolve().parents[2] / "rigs/sim.toml"),
                    CaptureOptions())  # fmt: skip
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


def _similarity_rotation(estimate: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation and scale of the similarity that best maps the centres ``estimate`` onto
    ``truth`` (n, 3): the rotation is bench_photos_only's Umeyama; the scale is then the
    least-squares one, which is Umeyama's."""
    from tests.bench.bench_photos_only import _umeyama_rotation

    rotation = _umeyama_rotation(estimate, truth)
    a, b = estimate - estimate.mean(0), truth - truth.mean(0)
    return rotation, float(np.sum(b * (a @ rotation.T)) / np.sum(a**2))


def _errors(solved: dict, truth: dict, correction: np.ndarray | None) -> dict:
    """Median and max rotation (degrees), median centre error (mm), median RMS (px)."""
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
    return {
        "registered": f"{len(shots)}/{len(solved['shots'])}",
        "median_deg": round(float(np.median(rot)), 4),
        "max_deg": round(float(np.max(rot)), 4),
        "median_mm": round(float(np.median(mm)), 3),
        "median_rms_px": round(float(np.median(rms)), 3),
    }


def run(out: Path) -> dict:
    from capture import Session
    from reconstruct._stages import run_cameras

    session = Session.open(_session(out / "work" / "gantry-scans"))
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    correction = _anchor_correction(session)
    rows = []
    print("\ncameras on the simulated gantry (120 photos), errors against the true poses")
    for label, mesh, mode, features in RUNS:
        t0 = time.perf_counter()
        result = run_cameras(
            session,
            mode=mode,
            mesh="ground_truth/mesh.ply" if mesh == "true" else None,
            no_mesh=mesh == "none",
            max_features=features,
            force=True,
        )
        seconds = time.perf_counter() - t0
        solved = json.loads(session.path("reconstruct/cameras.json").read_text())
        frame = None if mesh == "none" else np.eye(4) if mesh == "true" else correction
        row = {"label": label, "mesh": mesh, "mode": mode or "photos-only",
               "features": features, **_errors(solved, truth, frame),
               "seconds": round(seconds, 1)}  # fmt: skip
        for key in ("features_s", "matching_s"):
            if key in result.summary:
                row[key] = result.summary[key]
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
