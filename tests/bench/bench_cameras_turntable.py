"""Photo poses on the shipped turntable (``rigs/sim-turntable.toml``: 90 photos of a torus
of marble, six range scans), captured, registered, merged and refined with the defaults
(``slf-reconstruct SESSION cameras``), then refined once more on the true mesh. Writes
``cameras_turntable.csv``.

The torus is symmetric about its axis (the world's z through its centre), so no mesh can
fix the camera set's turn about it; the errors are given as they are and after the turn
about that axis that best lays the cameras on the truth (:func:`turn_about_axis`), which
is what the issue's "within 2x" (0.1 degrees, 1 mm, 1 px) can be judged on. Beside them:
the stage's own formal standard deviations and how many axes of the common turn it
reports as weakly pinned. Merged-mesh errors through the anchor scan's correction, as in
``bench_cameras``. About 8 minutes on 2 cores.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def turn_about_axis(
    estimate: np.ndarray, truth: np.ndarray, centre: np.ndarray, axis: np.ndarray
) -> tuple[float, np.ndarray]:
    """The turn about ``axis`` (3,) through ``centre`` (3,) that best lays the rotations
    of ``estimate`` on those of ``truth`` (both (n, 4, 4) world_from_cam), and the turned
    estimate.

    Closed form: with K the cross-product matrix of the unit axis and M the sum of
    ``R_est R_true^T``, the trace of ``R(theta) M`` (Frobenius fit of the rotations) is
    maximal at theta = atan2(tr(K M), -tr(K^2 M)).

    Returns
    -------
    angle_rad : float
    turned : (n, 4, 4)
    """
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.einsum("nij,nkj->ik", estimate[:, :3, :3], truth[:, :3, :3])
    angle = float(np.arctan2(np.trace(k @ m), -np.trace(k @ k @ m)))
    turn = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)
    turned = np.array(estimate, dtype=float)
    turned[:, :3, :3] = turn @ estimate[:, :3, :3]
    turned[:, :3, 3] = (estimate[:, :3, 3] - centre) @ turn.T + centre
    return angle, turned


def _errors(solved: dict, truth: dict, correction: np.ndarray, centre: np.ndarray) -> dict:
    """``bench_cameras``' figures of the poses as they are, and the median rotation and
    centre errors after the best turn about the torus's axis (the world's z through
    ``centre``)."""
    from rigs import rotation_angle_deg
    from tests.bench.bench_cameras import _errors as as_is

    true = {s["index"]: np.asarray(s["world_from_cam"]) for s in truth["shots"]}
    shots = [s for s in solved["shots"] if s["world_from_cam"] is not None]
    est = correction @ np.array([np.asarray(s["world_from_cam"]) for s in shots])
    ref = np.array([true[s["index"]] for s in shots])
    angle, turned = turn_about_axis(est, ref, centre, np.array([0.0, 0.0, 1.0]))
    rot = [rotation_angle_deg(e, t) for e, t in zip(turned, ref, strict=True)]
    mm = 1000 * np.linalg.norm(turned[:, :3, 3] - ref[:, :3, 3], axis=1)
    raw = as_is(solved, truth, correction)
    return {
        "registered": raw["registered"],
        "as_is_median_deg": raw["median_deg"],
        "as_is_median_mm": raw["median_mm"],
        "axis_turn_deg": round(float(np.degrees(angle)), 3),
        "median_deg": round(float(np.median(rot)), 4),
        "median_mm": round(float(np.median(mm)), 3),
        "median_rms_px": raw["median_rms_px"],
        "median_sigma_deg": raw["median_sigma_deg"],
        "weakly_pinned_axes": len(solved.get("weakly_pinned", [])),
    }


def run(out: Path) -> dict:
    from capture import Session
    from reconstruct import CamerasConfig, run_cameras
    from rigs import read_mesh
    from tests.bench.bench_cameras import _anchor_correction, _session
    from tests.bench.bench_estimate import _csv
    from tests.conftest import RIGS

    session = Session.open(_session(out / "work" / "turntable", RIGS / "sim-turntable.toml"))
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    true_vertices, _ = read_mesh(session.path("ground_truth/mesh.ply"))
    centre = (true_vertices.min(axis=0) + true_vertices.max(axis=0)) / 2
    frames = {"merged": _anchor_correction(session), "true": np.eye(4)}
    rows = []
    print("cameras on the simulated turntable (90 photos of a torus)")
    for mesh in ("merged", "true"):
        t0 = time.perf_counter()
        result = run_cameras(
            session,
            CamerasConfig(mesh="ground_truth/mesh.ply" if mesh == "true" else None),
            force=True,
        )
        solved = json.loads(session.path("reconstruct/cameras.json").read_text())
        row = {
            "mesh": mesh,
            **_errors(solved, truth, frames[mesh], centre),
            "tracks_on_mesh": result.summary["tracks_on_mesh"],
            # Whether the stage fitted the outlines (its default: where the features
            # leave a turn weakly pinned).
            "contours": result.summary["contours"]["used"],
            "seconds": round(time.perf_counter() - t0, 1),
        }
        rows.append(row)
        print(" | ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    _csv(out / "cameras_turntable.csv", rows)
    return {"benchmark": "cameras_turntable", "rows": rows}
