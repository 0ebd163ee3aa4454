"""The whole pipeline on the default simulated gantry: what the light field loses when
it is estimated on the session's own geometry (registered scans, merged mesh, base mesh,
refined camera poses) instead of the simulator's true mesh and cameras.

One capture of ``rigs/sim.toml`` with its range scans (shared with ``bench_cameras``),
registered, merged, its base mesh built (1000 faces, r = 4) and its photos' poses
refined (``slf-reconstruct SESSION cameras``, the defaults). Then PFA q = 2 and
pointwise fairing (the defaults, 15 photos held out), each six times:

- ``true geometry``: ``--geometry ground-truth`` (the true mesh and cameras);
- ``reconstructed``: the session's base mesh and refined cameras, as a user runs it;
- ``reconstructed mesh + true cameras (mesh's frame)``: the true poses mapped into
  the registered world through the frame that best lays the merged mesh on the true one
  (``bench_cameras._mesh_fit_correction``): what the mesh alone costs;
- ``reconstructed mesh + true cameras (anchor's frame)``: the same through the
  anchor scan's correction, the frame in which issue 5's anchor figures are judged;
- the mesh's frame again, each camera turned 0.05 and 0.2 degrees about its centre at
  random: what an independent error per photo of that size costs.

The last four run on copies of the session whose ``reconstruct/cameras.json`` holds
those poses. Each row's PSNR is over the held-out photos (``psnr_heldout_db``, against
the photos, noise included) and against the noise-free true image at the true pose
(``psnr_truth_db``): a pose error misplaces the rendered image, so it shows in both.
Writes ``pipeline.csv``.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

# (label, slf-estimate arguments): the default compression, and pointwise fairing (no
# compression: the most sensitive to misplaced samples).
METHODS = [("pfa q2", ["--method", "pfa", "--dim", "2"]), ("fair", ["--method", "fair"])]


def _true_cameras_in(
    session: Path, copy: Path, registered_from_true: np.ndarray, turn_deg: float = 0.0
) -> None:
    """A copy of ``session`` whose ``reconstruct/cameras.json`` holds the true poses
    mapped into the registered world (``registered_from_true``, (4, 4)), each camera
    then turned ``turn_deg`` about its own centre, about an axis drawn at random (seed 0)."""
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(session, copy, ignore=shutil.ignore_patterns("estimate"))
    truth = json.loads((session / "ground_truth" / "cameras.json").read_text())
    solved = json.loads((session / "reconstruct" / "cameras.json").read_text())
    true = {s["index"]: np.asarray(s["world_from_cam"]) for s in truth["shots"]}
    rng = np.random.default_rng(0)
    for shot in solved["shots"]:
        pose = registered_from_true @ true[shot["index"]]
        axis = rng.normal(size=3)
        turn = Rotation.from_rotvec(np.radians(turn_deg) * axis / np.linalg.norm(axis))
        pose[:3, :3] = turn.as_matrix() @ pose[:3, :3]
        shot["world_from_cam"] = pose.tolist()
        shot["status"] = "ok"
    (copy / "reconstruct" / "cameras.json").write_text(json.dumps(solved))


def run(out: Path) -> dict:
    from capture import Session
    from reconstruct._stages import run_basemesh, run_cameras
    from tests.bench.bench_cameras import (
        _anchor_correction,
        _errors,
        _mesh_fit_correction,
        _session,
    )
    from tests.bench.bench_estimate import _csv, _estimate, _print

    folder = _session(out / "work" / "gantry-scans")
    session = Session.open(folder)
    t0 = time.perf_counter()
    run_basemesh(session)
    basemesh_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_cameras(session)  # the defaults (skipped when up to date)
    cameras_s = time.perf_counter() - t0
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    solved = json.loads(session.path("reconstruct/cameras.json").read_text())
    anchor = _anchor_correction(session)
    mesh, mesh_turn_deg = _mesh_fit_correction(session, anchor)
    poses = {
        "anchor": _errors(solved, truth, anchor),
        "mesh": _errors(solved, truth, mesh),
        "merged_mesh_turn_deg": round(mesh_turn_deg, 4),
        "basemesh_s": round(basemesh_s, 1),
        "cameras_s": round(cameras_s, 1),
    }
    print("refined poses:", json.dumps(poses), flush=True)

    copies = {}
    for frame, correction, turn in (("mesh's", mesh, 0.0), ("anchor's", anchor, 0.0),
                                    ("mesh's", mesh, 0.05), ("mesh's", mesh, 0.2)):  # fmt: skip
        label = f"reconstructed mesh + true cameras ({frame} frame)"
        if turn:
            label += f" each turned {turn} degrees at random"
        copies[label] = out / "work" / f"pipeline-true-cameras-{frame[:-2]}-{turn}"
        _true_cameras_in(folder, copies[label], np.linalg.inv(correction), turn)
    rows = []
    for method, args in METHODS:
        runs = [
            ("true geometry", folder, "ground-truth"),
            ("reconstructed", folder, "reconstruct"),
            *((label, where, "reconstruct") for label, where in copies.items()),
        ]  # fmt: skip
        for label, where, geometry in runs:
            row = {"method": method, "label": label, **_estimate(where, args, geometry=geometry)}
            rows.append(row)
            print(f"{method}, {label}: {row['psnr_heldout_db']} dB", flush=True)
    keys = ["method", "label", "grid_points", "photos_used", "psnr_heldout_db", "psnr_truth_db",
            "bytes_color", "total_s"]  # fmt: skip
    _csv(out / "pipeline.csv", rows)
    _print("the simulated gantry: true against reconstructed geometry", rows, keys)
    return {"benchmark": "pipeline", "poses": poses, "rows": rows}
