"""Frame time of the two-pass renderer (``slf-render``) on the default simulated object,
uniform mesh against view-dependent level of detail (Wood et al. 2000, Fig. 9).

The estimates of ``bench_estimate`` (``bench-results/work/gantry/session``, true
geometry: 1000 base faces, r = 4, 256,000 finest faces) are rendered along a 24-frame
orbit at 640 x 480 (the photos' intrinsics), after one warm-up frame (numba compiles on
first use), on the uniform finest mesh and with LOD (0.5 px, 0.2 px at the silhouette,
geomorphs over 4 frames, one state along the orbit). Pass 1 (rasterise: face ids and
barycentrics), pass 2 (evaluate the field per pixel, numba) and the LOD update are
timed separately, as the paper's Fig. 9 table; pass 2 with the numpy reference engine
(the arithmetic of the estimate's report) once for comparison; the LOD frames' PSNR
against the uniform ones (8-bit sRGB, whole image). Then a Fig. 9 style close-up (PFA
q2, 8 views at 0.4 of the orbit's distance, the object filling the frame) and frame
time against image size. Missing estimates are run first. Writes
``render_frames.csv``, ``render_closeup.csv`` and ``render_sizes.csv``.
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
CLOSEUP_VIEWS = 8
CLOSEUP_DISTANCE = 0.4  # of the orbit's (the photos') distance
SIZES = [(320, 240), (640, 480), (1280, 960)]
# Wood et al. 2000, Fig. 9 (elephant, 450 MHz Pentium III): seconds per frame.
PAPER = {"uniform mesh": 0.59, "LOD": 0.31}


def _run_name(args: list[str]) -> str:
    """The run folder ``bench_estimate`` left for these arguments (to reuse it)."""
    from estimate import DEFAULT_LAMBDA
    from estimate._stages import run_name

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


def _psnr(a, b) -> float:
    from estimate import psnr_db, to_srgb8

    return psnr_db(to_srgb8(a.linear), to_srgb8(b.linear), np.ones(a.object_mask.shape, bool))[0]


def _median(values) -> float:
    return round(float(statistics.median(values)), 1)


def _write_csv(path: Path, rows: list) -> None:
    keys = list(rows[0])
    path.write_text(
        "\n".join([",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]) + "\n"
    )


def run(out: Path) -> dict:
    from capture import Session
    from estimate._stages import GT_CAMERAS, scene_occluders
    from reconstruct import read_cameras
    from render import SlfScene
    from render._lod import LodOptions
    from render._views import orbit_poses, resized, view_pose
    from tests.bench.bench_estimate import _capture, _estimate

    session_path = _capture(out / "work" / "gantry")
    session = Session.open(session_path)
    cameras, _, _, world_from_rig = read_cameras(session, GT_CAMERAS)
    intrinsics = cameras[0][0]
    up = world_from_rig[:3, 2]
    lod_options = LodOptions(0.5, 0.2, 4)
    rows = []
    size = f"{intrinsics.width} x {intrinsics.height}"
    print(f"\nslf-render frame time, {size}, {FRAMES} frames")
    print("method | object px | uniform: faces, pass 1, pass 2, frame ms | LOD: faces, update, "
          "pass 1, pass 2, frame ms | LOD vs uniform dB (min) | numpy pass 2 ms")  # fmt: skip
    closeup_scene = None
    for label, args in RUNS:
        name = _run_name(args)
        if not session.path(f"estimate/{name}/slf.npz").is_file():
            name = _estimate(session_path, args)["run"]  # the stage names its run
        scene = SlfScene.load(session.path(f"estimate/{name}/slf.npz"))
        scene.occluders = scene_occluders(session, "ground-truth", scene.vertices)
        centre, _ = scene.centre_and_radius()
        distance = float(np.median([np.linalg.norm(w[:3, 3] - centre) for _, w in cameras]))
        poses = orbit_poses(centre, up, FRAMES, 25.0, distance)
        scene.render(intrinsics, poses[0])  # warm-up: numba compiles or loads its cache
        state = scene.lod_state(lod_options)
        for _ in range(lod_options.geomorph_frames):  # settled at the first view
            state.update(intrinsics, poses[0])
        uniform, lod = [], []
        for pose in poses:
            uniform.append(scene.render(intrinsics, pose))
            lod.append(scene.render(intrinsics, pose, state))
        psnr = min(_psnr(a, b) for a, b in zip(lod, uniform, strict=True))
        fragments = scene.pass1(intrinsics, poses[0])
        t0 = time.perf_counter()
        scene.pass2(fragments, intrinsics, poses[0], engine="numpy")
        numpy_ms = 1000 * (time.perf_counter() - t0)
        row = {
            "label": label,
            "run": name,
            "object_pixels": int(statistics.median(f.object_mask.sum() for f in uniform)),
            "faces": len(scene.faces[-1]),
            "pass1_ms": _median(1000 * f.pass1_s for f in uniform),
            "pass2_ms": _median(1000 * f.pass2_s for f in uniform),
            "frame_ms": _median(1000 * (f.pass1_s + f.pass2_s) for f in uniform),
            "lod_faces": int(statistics.median(f.faces_shown for f in lod)),
            "lod_update_ms": _median(1000 * f.lod_s for f in lod),
            "lod_pass1_ms": _median(1000 * f.pass1_s for f in lod),
            "lod_pass2_ms": _median(1000 * f.pass2_s for f in lod),
            "lod_frame_ms": _median(1000 * (f.lod_s + f.pass1_s + f.pass2_s) for f in lod),
            "lod_vs_uniform_db_min": round(psnr, 2),
            "numpy_pass2_ms": round(numpy_ms, 1),
        }
        rows.append(row)
        print(" | ".join(str(row[k]) for k in row if k != "run"), flush=True)
        if label == "pfa q2":
            closeup_scene, closeup_distance = scene, distance
    _write_csv(out / "render_frames.csv", rows)

    # Fig. 9 style close-up: the object fills the frame; LOD culls what is out of view.
    scene = closeup_scene
    centre = scene.centre_and_radius()[0]
    near = CLOSEUP_DISTANCE * closeup_distance
    views = [view_pose(centre, up, 360.0 * k / CLOSEUP_VIEWS + 10, 25.0, near)
             for k in range(CLOSEUP_VIEWS)]  # fmt: skip
    closeup = []
    for pose in views:
        u = min((scene.render(intrinsics, pose) for _ in range(3)), key=lambda f: f.pass1_s)
        still = LodOptions(0.5, 0.2, 0)
        v = min((scene.render(intrinsics, pose, scene.lod_state(still)) for _ in range(3)),
                key=lambda f: f.pass1_s)  # fmt: skip
        closeup.append({
            "object_pixels": int(u.object_mask.sum()),
            "uniform_faces": u.faces_shown, "uniform_drawn": u.faces_drawn,
            "uniform_pass1_ms": round(1000 * u.pass1_s, 1),
            "uniform_pass2_ms": round(1000 * u.pass2_s, 1),
            "lod_faces": v.faces_shown, "lod_drawn": v.faces_drawn,
            "lod_update_ms": round(1000 * v.lod_s, 1),
            "lod_pass1_ms": round(1000 * v.pass1_s, 1),
            "lod_pass2_ms": round(1000 * v.pass2_s, 1),
            "psnr_db": round(_psnr(v, u), 2),
        })  # fmt: skip
    _write_csv(out / "render_closeup.csv", closeup)
    faces_ratio = statistics.median(c["uniform_faces"] / c["lod_faces"] for c in closeup)
    pass1_ratio = statistics.median(c["uniform_pass1_ms"] / c["lod_pass1_ms"] for c in closeup)
    summary_closeup = {
        "views": CLOSEUP_VIEWS,
        "object_pixels": int(statistics.median(c["object_pixels"] for c in closeup)),
        "uniform_faces": closeup[0]["uniform_faces"],
        "lod_faces_median": int(statistics.median(c["lod_faces"] for c in closeup)),
        "faces_ratio_median": round(faces_ratio, 1),
        "uniform_pass1_ms_median": _median(c["uniform_pass1_ms"] for c in closeup),
        "lod_pass1_ms_median": _median(c["lod_pass1_ms"] for c in closeup),
        "pass1_ratio_median": round(pass1_ratio, 2),
        "lod_update_ms_median": _median(c["lod_update_ms"] for c in closeup),
        "psnr_db_min": min(c["psnr_db"] for c in closeup),
    }
    print("close-up (PFA q2, 640 x 480):", summary_closeup, flush=True)

    # Frame time against image size (PFA q2, the orbit's first 8 poses).
    sizes = []
    poses = orbit_poses(centre, up, 8, 25.0, closeup_distance)
    for width, height in SIZES:
        cam = resized(intrinsics, width, height)
        scene.render(cam, poses[0])
        state = scene.lod_state(LodOptions(0.5, 0.2, 0))
        u = [scene.render(cam, p) for p in poses]
        v = [scene.render(cam, p, state) for p in poses]
        sizes.append({
            "size": f"{width}x{height}",
            "uniform_pass1_ms": _median(1000 * f.pass1_s for f in u),
            "uniform_pass2_ms": _median(1000 * f.pass2_s for f in u),
            "lod_faces": int(statistics.median(f.faces_shown for f in v)),
            "lod_update_ms": _median(1000 * f.lod_s for f in v),
            "lod_pass1_ms": _median(1000 * f.pass1_s for f in v),
            "lod_pass2_ms": _median(1000 * f.pass2_s for f in v),
        })  # fmt: skip
        print("size", sizes[-1], flush=True)
    _write_csv(out / "render_sizes.csv", sizes)
    return {
        "benchmark": "slf_render",
        "frames": FRAMES,
        "rows": rows,
        "closeup": summary_closeup,
        "sizes": sizes,
        "paper_s": PAPER,
    }
