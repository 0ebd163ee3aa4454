"""Manual photo registration (``cameras --correspondences``) on the default simulated
gantry: 8 picks per photo of visible true-mesh vertices with 0.5 px click noise, rig and
free mode, errors against the true poses. Writes ``manual.csv``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

NOISE_PX = 0.5
PICKS = 8


def run(out: Path) -> dict:
    import open3d as o3d

    from capture import Session
    from reconstruct._stages import run_cameras
    from rigs import CameraIntrinsics, rotation_angle_deg
    from rigs._ply import read_ply
    from tests.bench.bench_estimate import _capture

    session = Session.open(_capture(out / "work" / "gantry"))
    mesh = read_ply(session.path("ground_truth/mesh.ply"))
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    intrinsics = CameraIntrinsics.from_json(truth["intrinsics"])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))  # fmt: skip
    rng = np.random.default_rng(2)
    shots = []
    for shot in truth["shots"]:
        pose = np.asarray(shot["world_from_cam"])
        cam = (mesh.vertices - pose[:3, 3]) @ pose[:3, :3]
        pixels = intrinsics.project(cam)
        limit = [intrinsics.width - 6, intrinsics.height - 6]
        inside = (cam[:, 2] > 0) & np.all((pixels > 5) & (pixels < limit), axis=1)
        to_point = mesh.vertices - pose[:3, 3]
        distance = np.linalg.norm(to_point, axis=1)
        rays = np.hstack(
            [np.broadcast_to(pose[:3, 3], to_point.shape), to_point / distance[:, None]]
        )
        hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        chosen = rng.choice(
            np.flatnonzero(inside & (np.abs(hit - distance) < 1e-4)), PICKS, replace=False
        )
        noisy = pixels[chosen] + rng.normal(0, NOISE_PX, (PICKS, 2))
        pairs = np.hstack([noisy, mesh.vertices[chosen]]).tolist()
        shots.append({"index": shot["index"], "pairs": pairs})
    picks = (out / "work" / "manual-picks.json").resolve()
    picks.write_text(json.dumps({"schema": 1, "shots": shots}))
    rows = []
    print(f"\nmanual mode, {PICKS} picks a photo, {NOISE_PX} px noise, {len(shots)} photos")
    for mode in ("rig", "free"):
        t0 = time.perf_counter()
        run_cameras(session, mode=mode, correspondences=str(picks), force=True)
        seconds = time.perf_counter() - t0
        solved = json.loads(session.path("reconstruct/cameras.json").read_text())
        pairs = [(np.asarray(a["world_from_cam"]), np.asarray(b["world_from_cam"]))
                 for a, b in zip(solved["shots"], truth["shots"], strict=True)
                 if a["world_from_cam"] is not None]  # fmt: skip
        rot = [rotation_angle_deg(a, b) for a, b in pairs]
        mm = [1000 * float(np.linalg.norm(a[:3, 3] - b[:3, 3])) for a, b in pairs]
        row = {
            "mode": mode,
            "registered": len(pairs),
            "median_deg": round(float(np.median(rot)), 4),
            "max_deg": round(float(np.max(rot)), 4),
            "median_mm": round(float(np.median(mm)), 3),
            "seconds": round(seconds, 2),
        }
        rows.append(row)
        print(" | ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    keys = list(rows[0])
    (out / "manual.csv").write_text(
        "\n".join([",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]) + "\n"
    )
    return {"benchmark": "manual", "rows": rows}
