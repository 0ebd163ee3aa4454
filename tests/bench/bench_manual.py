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
    from capture import Session
    from reconstruct import CamerasConfig, run_cameras
    from rigs import rotation_angle_deg
    from tests.bench.bench_estimate import _capture
    from tests.reconstruct.test_manual import simulated_picks

    session = Session.open(_capture(out / "work" / "gantry"))
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    shots = simulated_picks(session, np.random.default_rng(2), count=PICKS, noise_px=NOISE_PX)
    picks = (out / "work" / "manual-picks.json").resolve()
    picks.write_text(json.dumps({"schema": 1, "shots": shots}))
    rows = []
    print(f"\nmanual mode, {PICKS} picks a photo, {NOISE_PX} px noise, {len(shots)} photos")
    for mode in ("rig", "free"):
        t0 = time.perf_counter()
        run_cameras(session, CamerasConfig(mode=mode, correspondences=str(picks)), force=True)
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
