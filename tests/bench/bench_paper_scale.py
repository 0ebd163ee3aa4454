"""A paper-scale simulated session (issue 8): about 600 photos at 640 x 480 of a mesh of
about 130,000 triangles, estimated with slf-estimate's defaults on this machine; peak memory
and the time of every phase.

The paper's fish: 165 photos (Sec. 4.7); its elephant 258; both meshes of roughly
100,000 faces at r = 4. Here: ``rigs/sim.toml`` with 600 shots and a 130,000-triangle
blob; the estimate on the true geometry with 500 base faces and r = 4 (128,000 finest
faces), in a child process (``--workers 1``: every byte in one process, so its peak
RSS is the whole estimate's). Writes ``paper_scale.csv``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

SHOTS = 600
TRIANGLES = 130_000
ARGS = ["--base-faces", "500", "--levels", "4", "--workers", "1"]


def run(out: Path) -> dict:
    from tests.bench.bench_estimate import _capture, _estimate

    folder = out / "work" / "paper-scale"
    t0 = time.perf_counter()
    fresh = not (folder / "session" / "ground_truth" / "cameras.json").is_file()
    session = _capture(folder, num_shots=str(SHOTS), object_triangles=str(TRIANGLES))
    capture_s = time.perf_counter() - t0 if fresh else None
    result = _estimate(session, ARGS, cache=False)  # every phase measured, nothing kept
    report = json.loads((session / "estimate" / result["run"] / "report.json").read_text())
    row = {
        "photos": SHOTS,
        "object_triangles": TRIANGLES,
        "finest_faces": 500 * 4**4,
        "photos_used": result["photos_used"],
        "grid_points": result["grid_points"],
        "fitted_points": result["fitted_points"],
        "bytes_color_arrays": result["bytes_color"],
        "bytes_file": result["bytes_file"],
        "psnr_heldout_db": result["psnr_heldout_db"],
        "psnr_union_db": result["psnr_union_db"],
        "psnr_truth_db": result["psnr_truth_db"],
        "capture_s": None if capture_s is None else round(capture_s, 1),
        "estimate_total_s": result["total_s"],
        "peak_rss_mb": result["peak_rss_mb"],
        "limit_mb": 24 * 1024,
    }
    phases = report.get("seconds", {})
    print(f"\npaper scale: {row}\nphases (s): {phases}", flush=True)
    keys = list(row)
    (out / "paper_scale.csv").write_text(
        ",".join(keys) + "\n" + ",".join(str(row[k]) for k in keys) + "\n"
    )
    return {"benchmark": "paper_scale", "rows": [row], "phases_s": phases}
