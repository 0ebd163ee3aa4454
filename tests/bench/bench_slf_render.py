"""Frame time of the two-pass renderer (``slf-render``) on the default simulated object.

The estimates of ``bench_estimate`` (``bench-results/work/gantry/session``, true
geometry: 1000 base faces, r = 4, 256,000 finest faces) are rendered along a 24-frame
orbit at 640 x 480 (the photos' intrinsics), after one warm-up frame (numba compiles on
first use). Pass 1 (rasterise the finest mesh: face ids and barycentrics) and pass 2
(evaluate the field per pixel, numba) are timed separately, as the paper's Fig. 9 table;
pass 2 with the numpy reference engine (the arithmetic of the estimate's report) once
for comparison. Missing estimates are run first. Writes ``render_frames.csv``.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

RUNS = [
    ("fq 256", ["--method", "fq", "--codewords", "256"]),
    ("fq 1024", ["--method", "fq", "--codewords", "1024"]),
    ("pfa q2", ["--method", "pfa", "--dim", "2"]),
    ("pfa q5", ["--method", "pfa", "--dim", "5"]),
    ("hybrid 8 x q2", ["--method", "hybrid", "--codewords", "8", "--dim", "2"]),
]
FRAMES = 24
# Wood et al. 2000, Fig. 9 (elephant, 450 MHz Pentium III): seconds per frame.
PAPER = {"uniform mesh": 0.59, "LOD": 0.31}


def _run_name(args: list[str]) -> str:
    """The run folder ``bench_estimate`` left for these arguments (to reuse it)."""
    from estimate._stages import DEFAULT_LAMBDA, run_name

    method = args[args.index("--method") + 1]
    settings = {
        "method": method,
        "codewords": int(args[args.index("--codewords") + 1]) if "--codewords" in args else 256,
        "dim": int(args[args.index("--dim") + 1]) if "--dim" in args else 2,
        "lambda": DEFAULT_LAMBDA[method],
        "subdivision": 3,
        "spacing_px": 1.0,
        "training_size": 10000,
        "diffuse_rms": 0.004,
        "geometry": "ground-truth",
    }
    return run_name(method, settings)


def run(out: Path) -> dict:
    from capture import Session
    from estimate._stages import GT_CAMERAS, _cameras, scene_occluders
    from render import SlfScene
    from render._views import orbit_poses
    from tests.bench.bench_estimate import _capture, _estimate

    session_path = _capture(out / "work" / "gantry")
    session = Session.open(session_path)
    cameras, _, _, world_from_rig = _cameras(session, GT_CAMERAS)
    intrinsics = cameras[0][0]
    rows = []
    print(f"\nslf-render frame time, {intrinsics.width} x {intrinsics.height}, {FRAMES} frames")
    print("method | faces | object px | pass 1 ms | pass 2 ms | frame ms | numpy pass 2 ms")
    for label, args in RUNS:
        name = _run_name(args)
        if not session.path(f"estimate/{name}/slf.npz").is_file():
            name = _estimate(session_path, args)["run"]  # the stage names its run
        scene = SlfScene.load(session.path(f"estimate/{name}/slf.npz"))
        scene.occluders = scene_occluders(session, "ground-truth", scene.vertices)
        centre, _ = scene.centre_and_radius()
        distance = float(np.median([np.linalg.norm(w[:3, 3] - centre) for _, w in cameras]))
        poses = orbit_poses(centre, world_from_rig[:3, 2], FRAMES, 25.0, distance)
        scene.render(intrinsics, poses[0])  # warm-up: numba compiles or loads its cache
        frames = [scene.render(intrinsics, pose) for pose in poses]
        fragments = scene.pass1(intrinsics, poses[0])
        t0 = time.perf_counter()
        scene.pass2(fragments, intrinsics, poses[0], engine="numpy")
        numpy_ms = 1000 * (time.perf_counter() - t0)
        p1 = statistics.median(f.pass1_s for f in frames) * 1000
        p2 = statistics.median(f.pass2_s for f in frames) * 1000
        row = {
            "label": label,
            "run": name,
            "faces": len(scene.faces[-1]),
            "object_pixels": int(statistics.median(f.object_mask.sum() for f in frames)),
            "pass1_ms": round(p1, 1),
            "pass2_ms": round(p2, 1),
            "frame_ms": round(p1 + p2, 1),
            "numpy_pass2_ms": round(numpy_ms, 1),
        }
        rows.append(row)
        print(" | ".join(str(row[k]) for k in ("label", "faces", "object_pixels", "pass1_ms",
                                                 "pass2_ms", "frame_ms", "numpy_pass2_ms")),
              flush=True)  # fmt: skip
    keys = list(rows[0])
    (out / "render_frames.csv").write_text(
        "\n".join([",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]) + "\n"
    )
    return {"benchmark": "slf_render", "frames": FRAMES, "rows": rows, "paper_s": PAPER}
