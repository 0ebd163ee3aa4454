"""Photo poses over several simulated worlds: the shipped gantry (``rigs/sim.toml``) with
other ``seed`` values, each captured, registered, merged and refined with the defaults
(``slf-reconstruct SESSION cameras``), then refined once more on the true mesh.

One world is one draw: the seed sets the kinematic and prior errors, the object's
placement and every noise (the blob and its paint are the same in every world).
``bench_cameras`` measures the modes and feature counts on the shipped seed (7); this
measures how much the default's errors move from world to world, which one seed cannot
show. Writes ``cameras_seeds.csv``.

Errors as in ``bench_cameras``: on the merged mesh in the anchor's frame and in the
merged mesh's own fitted frame, on the true mesh directly. About 9 minutes a seed on
2 cores; ``SLF_BENCH_SEEDS=11,12`` runs a subset.

``SLF_BENCH_SPECULAR=0`` captures the same worlds with another ``[sim.material]
specular`` (the shipped paint has 0.6) and writes ``cameras_seeds_specular-0.csv``: the
control that shows how much of the cameras' error the paint's highlights cause (they
move over the surface as the camera moves, and features near them move with them).
Give it its own ``--out``: its ``bench_cameras_seeds.json`` would replace the default's.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

SEEDS = [7, 11, 12, 13, 14]


def _session(folder: Path, seed: int, specular: str | None = None) -> Path:
    """The shipped gantry with ``seed`` (and ``specular``), captured, registered and
    merged once."""
    from tests.bench.bench_cameras import _session as session_of
    from tests.conftest import write_rig

    overrides = {"seed": str(seed)}
    folder = folder / f"seed-{seed}"
    if specular is not None:
        overrides["specular"] = specular
        folder = folder.with_name(f"{folder.name}-specular-{specular}")
    return session_of(folder, write_rig(folder / "rigs", "sim.toml", **overrides))


def _specular() -> str | None:
    text = os.environ.get("SLF_BENCH_SPECULAR", "").strip()
    if not text:
        return None
    try:
        if not 0.0 <= float(text) <= 1.0:
            raise ValueError
    except ValueError:
        raise SystemExit(
            f"SLF_BENCH_SPECULAR: expected a number in [0, 1], found {text!r}"
        ) from None
    return text


def _seeds() -> list[int]:
    text = os.environ.get("SLF_BENCH_SEEDS", "").strip()
    if not text:
        return SEEDS
    try:
        return [int(s) for s in text.split(",")]
    except ValueError:
        raise SystemExit(
            f"SLF_BENCH_SEEDS: expected comma-separated integers, found {text!r}"
        ) from None


def run(out: Path) -> dict:
    from capture import Session
    from reconstruct import CamerasConfig, run_cameras
    from rigs import load_rig
    from tests.bench.bench_cameras import _anchor_correction, _errors, _mesh_fit_correction
    from tests.bench.bench_estimate import _csv
    from tests.conftest import RIGS

    rows = []
    specular = _specular()
    # The paint's specular weight as captured: the override, or the shipped rig's.
    paint_specular = (
        load_rig(RIGS / "sim.toml").sim.material.specular if specular is None else float(specular)
    )
    paint = "" if specular is None else f", specular {specular}"
    print(f"cameras on the simulated gantry with other seeds (120 photos each{paint})")
    for seed in _seeds():
        session = Session.open(_session(out / "work" / "cameras-seeds", seed, specular))
        truth = json.loads(session.path("ground_truth/cameras.json").read_text())
        registration = json.loads(session.path("reconstruct/registration.json").read_text())
        correction = _anchor_correction(session)
        mesh_fit, turn_deg = _mesh_fit_correction(session, correction)
        row = {
            "seed": seed,
            "specular": paint_specular,
            "re_placed_scans": sum("re-placed" in s["how"] for s in registration["scans"]),
            "merged_mesh_turn_deg": round(turn_deg, 4),
        }
        for mesh in ("merged", "true"):
            t0 = time.perf_counter()
            result = run_cameras(
                session,
                CamerasConfig(mesh="ground_truth/mesh.ply" if mesh == "true" else None),
                force=True,
            )
            seconds = round(time.perf_counter() - t0, 1)
            solved = json.loads(session.path("reconstruct/cameras.json").read_text())
            if mesh == "merged":
                anchor = _errors(solved, truth, correction)
                fit = _errors(solved, truth, mesh_fit)
                row.update({
                    "registered": anchor["registered"],
                    "anchor_median_deg": anchor["median_deg"],
                    "anchor_median_mm": anchor["median_mm"],
                    "mesh_frame_median_deg": fit["median_deg"],
                    "mesh_frame_median_mm": fit["median_mm"],
                    "median_rms_px": anchor["median_rms_px"],
                    "formal_sigma_deg": anchor["median_sigma_deg"],
                    "contours": result.summary["contours"]["used"],
                    "seconds": seconds,
                })  # fmt: skip
            else:
                true = _errors(solved, truth, np.eye(4))
                row.update({
                    "true_mesh_median_deg": true["median_deg"],
                    "true_mesh_median_mm": true["median_mm"],
                    "true_mesh_contours": result.summary["contours"]["used"],
                    "true_mesh_seconds": seconds,
                })  # fmt: skip
        rows.append(row)
        print(" | ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    name = "cameras_seeds.csv" if specular is None else f"cameras_seeds_specular-{specular}.csv"
    _csv(out / name, rows)
    summary = {
        key: round(float(np.median([r[key] for r in rows])), 4)
        for key in ("anchor_median_deg", "mesh_frame_median_deg", "true_mesh_median_deg",
                    "anchor_median_mm", "median_rms_px")
    }  # fmt: skip
    print("median over the seeds:", summary)
    return {
        "benchmark": "cameras_seeds",
        "specular": paint_specular,
        "rows": rows,
        "median_over_seeds": summary,
    }
