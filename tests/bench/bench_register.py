"""Registration and merge on the REAL Stanford bunny: run time against error.

Registration: the ICP of the final pairwise fits (``RegistrationOptions.fine_method``
and ``fine_schedule``) from priors perturbed by 10 degrees and 10 mm (all but bun000,
as in ``tests/reconstruct/test_bunny.py``); errors against the published alignment
(``bun.conf``) over the 9 non-anchor scans.

Registration weights: the default point-to-plane fit with Curless-Levoy confidence
weights (``RegistrationOptions.fine_weight_power``), against ``bun.conf`` on the bunny
and against the truth on the simulated gantry's ten scans (``register_sim.csv``), where
the pose errors are known: ``bun.conf`` is not ground truth at the 0.2 degree level.

Merge: voxel sizes of the Curless-Levoy merge plus the mesh clean-up, at the PUBLISHED
alignment (so the merge's error is not mixed with registration's); error is the distance
from the vertices of Stanford's zippered mesh (``bun_zipper.ply``) to the merged surface.

Range smoothing (``smooth_ranges``, the merge's default 7 x 7 cells) against the raw
ranges: on the bunny against ``bun_zipper.ply``, and on the simulated gantry's scans
merged at their true poses against the true mesh (``merge_sim.csv``).

Other simulated worlds: the shipped gantry with seeds 7 and 11-16, with and without the
re-check of every scan after the joint fit (``register_seeds.csv``).

Writes ``register.csv``, ``register.png``, ``register_sim.csv``, ``register_seeds.csv``,
``merge.csv``, ``merge.png``, ``merge_sim.csv``. Times are wall seconds of one run each
(they vary by some 10-30 % between runs on a shared machine).
"""

from __future__ import annotations

import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
BUNNY = ROOT.parent / "shared" / "data" / "stanford-bunny-scans"

# (label, fine_method, fine_schedule in sample spacings, other RegistrationOptions)
VARIANTS = [
    ("point-to-point single", "point-to-point", (1.0,), {}),
    ("point-to-point multi", "point-to-point", (2.0, 1.0), {}),
    ("point-to-point 3-level", "point-to-point", (4.0, 2.0, 1.0), {}),
    ("point-to-plane single", "point-to-plane", (1.0,), {}),
    ("point-to-plane multi", "point-to-plane", (2.0, 1.0), {}),
    ("point-to-plane (4, 2) (default)", "point-to-plane", (4.0, 2.0), {}),
    ("point-to-plane 3-level", "point-to-plane", (4.0, 2.0, 1.0), {}),
]
# The default fit with confidence weights, on the bunny and on the simulator.
WEIGHTED = [
    ("point-to-plane, weights c^2", "point-to-plane", (4.0, 2.0), {"fine_weight_power": 2.0}),
    ("point-to-plane, weights c^2, min_cos 0.1", "point-to-plane", (4.0, 2.0),
     {"fine_weight_power": 2.0, "min_cos": 0.1}),
]  # fmt: skip
VARIANTS += WEIGHTED
VOXELS_MM = [0.5, 0.7, 1.0, 1.5, 2.0, None]  # None: the merge's default (sample spacing)
# Range smoothing before the merge (``smooth_ranges``' half-width in cells); 0 = raw.
SMOOTH_CELLS = [0, 2, 3, 4, 6]


def _merge_sim_rows(folder: Path) -> list[dict]:
    """The simulated gantry's ten scans merged at their TRUE poses (relative to the
    anchor), with each range smoothing: the merged object's vertices against the true
    mesh, where the truth is known (``bun_zipper.ply`` keeps the Cyberware's noise)."""
    import open3d as o3d

    from capture import Session
    from reconstruct import DEFAULT_SMOOTH_CELLS, clean_mesh, load_scans, merge_scans, smooth_ranges
    from rigs import read_ply

    opened = Session.open(folder / "session")
    scans = load_scans(opened)
    truth = json.loads(opened.path("ground_truth/scans.json").read_text())["scans"]
    truth = [np.array(e["world_from_scan"]) for e in truth]
    mesh = read_ply(opened.path("ground_truth/mesh.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(mesh.faces.astype(np.uint32)),
    )
    rows = []
    for cells in SMOOTH_CELLS:
        start = time.perf_counter()
        smoothed = [smooth_ranges(scan, cells) for scan in scans]
        merged = merge_scans([a for a, _ in smoothed], truth)
        vertices, faces, _ = clean_mesh(merged.vertices, merged.faces)
        seconds = time.perf_counter() - start
        obj = vertices[vertices[:, 2] > 0.003]  # the object, not the platform's rim
        d = scene.compute_distance(o3d.core.Tensor(obj.astype(np.float32))).numpy()
        rows.append({
            "smooth_cells": cells,
            "default": cells == DEFAULT_SMOOTH_CELLS,
            "moved_rms_mm": round(1000 * float(np.sqrt(np.mean([m**2 for _, m in smoothed]))), 4),
            "voxel_mm": round(1000 * merged.voxel_m, 4),
            "seconds": round(seconds, 1),
            "faces": int(len(faces)),
            "median_mm": round(1000 * float(np.median(d)), 4),
            "p90_mm": round(1000 * float(np.percentile(d, 90)), 4),
        })  # fmt: skip
    return rows


def _code_version() -> dict:
    """The commit measured, and whether reconstruct/ had uncommitted edits at the time."""

    def git(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    return {
        "commit": git("rev-parse", "HEAD"),
        "reconstruct_dirty": bool(git("status", "--porcelain", "--", "reconstruct")),
    }


def _session(tmp: Path):
    """A session of the ten bunny scans, priors perturbed as in test_bunny.py."""
    from capture import (
        Session,
        import_scans_stanford,
        parse_stanford_conf,
        perturb_poses,
        write_stanford_conf,
    )

    conf = parse_stanford_conf((BUNNY / "data/bun.conf").read_text(), source="bun.conf")
    priors = perturb_poses(
        [s.world_from_scan for s in conf.scans],
        rotation_deg=10.0,
        translation_m=0.01,
        seed=7,
        keep=(0,),
    )
    path = tmp / "bun-priors.conf"
    path.write_text(
        write_stanford_conf(
            [(s.file, p) for s, p in zip(conf.scans, priors, strict=True)], conf.camera_line
        )
    )
    import_scans_stanford(tmp / "session", path, scans_dir=BUNNY / "data")
    return Session.open(tmp / "session"), conf


def _register_row(scans, published, label, method, schedule, extra) -> dict:
    from reconstruct import RegistrationOptions, register_scans
    from rigs import rotation_angle_deg

    options = RegistrationOptions(fine_method=method, fine_schedule=schedule, **extra)
    start = time.perf_counter()
    results = register_scans(scans, anchor=0, options=options)
    seconds = time.perf_counter() - start
    rotation, translation = [], []
    for k, r in enumerate(results):
        if k == 0 or r.world_from_scan is None:
            continue
        rotation.append(rotation_angle_deg(r.world_from_scan, published[k]))
        translation.append(
            1000 * float(np.linalg.norm(r.world_from_scan[:3, 3] - published[k][:3, 3]))
        )
    placed = sum(1 for k, r in enumerate(results) if k != 0 and r.status == "ok")
    nan = float("nan")
    return {
        "variant": label,
        "fine_method": method,
        "fine_schedule": list(schedule),
        "fine_weight_power": options.fine_weight_power,
        "min_cos": options.min_cos,
        "seconds": round(seconds, 1),
        "registered": placed,
        "of": len(results) - 1,
        "max_rotation_deg": round(max(rotation), 4) if rotation else nan,
        "median_rotation_deg": round(float(np.median(rotation)), 4) if rotation else nan,
        "max_translation_mm": round(max(translation), 4) if translation else nan,
        "median_translation_mm": round(float(np.median(translation)), 4) if translation else nan,
        "per_scan_rotation_deg": [round(x, 4) for x in rotation],
        "per_scan_translation_mm": [round(x, 4) for x in translation],
    }


def _errors_from_truth(results, truth, scans) -> tuple[list[float], list[float]]:
    """Each registered non-anchor scan's rotation error (degrees) and shift at its
    samples' centroid (mm) against the true poses ``truth`` (list of (4, 4)), relative
    to the anchor (scan 0)."""
    from rigs import rotation_angle_deg

    correction = truth[0] @ np.linalg.inv(results[0].world_from_scan)
    rotation, shift = [], []
    for k, r in enumerate(results[1:], start=1):
        if r.world_from_scan is None:
            continue
        error = correction @ r.world_from_scan - truth[k]
        centroid = scans[k].points_scan.mean(axis=0)
        shift.append(1000 * float(np.linalg.norm(error[:3, :3] @ centroid + error[:3, 3])))
        rotation.append(rotation_angle_deg(correction @ r.world_from_scan, truth[k]))
    return rotation, shift


def _sim_rows(folder: Path) -> list[dict]:
    """The shipped gantry's ten scans (small photos, 4 shots: only the scans count),
    registered by the default fit and by the weighted ones; each scan's pose relative to
    the anchor against the truth's, the shift at its samples' centroid (as in
    ``tests/system/test_sim_reconstruct.py``)."""
    from capture import CaptureConfig, Session, run_capture
    from reconstruct import RegistrationOptions, load_scans, register_scans
    from rigs import load_rig
    from tests.conftest import SMALL, write_rig

    session = folder / "session"
    if not (session / "ground_truth" / "scans.json").is_file():
        photos = {k: SMALL[k] for k in ("width", "height", "cx", "cy")}
        rig = write_rig(folder / "rigs", "sim.toml", **photos, num_shots="4")
        run_capture(session, load_rig(rig), CaptureConfig())
    opened = Session.open(session)
    scans = load_scans(opened)
    truth = json.loads(opened.path("ground_truth/scans.json").read_text())["scans"]
    truth = [np.array(e["world_from_scan"]) for e in truth]
    rows = []
    default = [v for v in VARIANTS if "(default)" in v[0]]
    for label, method, schedule, extra in default + WEIGHTED:
        options = RegistrationOptions(fine_method=method, fine_schedule=schedule, **extra)
        start = time.perf_counter()
        results = register_scans(scans, anchor=0, options=options)
        seconds = time.perf_counter() - start
        rotation, shift = _errors_from_truth(results, truth, scans)
        rows.append({
            "variant": label,
            "fine_weight_power": options.fine_weight_power,
            "min_cos": options.min_cos,
            "seconds": round(seconds, 1),
            "registered": len(rotation),
            "of": len(results) - 1,
            "max_rotation_deg": round(max(rotation), 4),
            "median_rotation_deg": round(float(np.median(rotation)), 4),
            "max_shift_mm": round(max(shift), 4),
            "median_shift_mm": round(float(np.median(shift)), 4),
        })  # fmt: skip
    return rows


# Other simulated worlds (the seed draws the placement, the prior errors and the noise;
# the blob's shape is the same in all).
SEEDS = [7, 11, 12, 13, 14, 15, 16]


def _seed_rows(folder: Path) -> list[dict]:
    """The shipped gantry's scans for each of ``SEEDS``, registered by the default fit
    with and without the re-check after the joint fit
    (``RegistrationOptions.recheck_through``); errors against the truth relative to
    the anchor. Seed 13 is the case the re-check is for."""
    from capture import CaptureConfig, Session, run_capture
    from reconstruct import RegistrationOptions, load_scans, register_scans
    from rigs import load_rig
    from tests.conftest import SMALL, write_rig

    photos = {k: SMALL[k] for k in ("width", "height", "cx", "cy")}
    rows = []
    for seed in SEEDS:
        session = folder / f"seed-{seed}"
        if not (session / "ground_truth" / "scans.json").is_file():
            rig = write_rig(folder / f"rigs-{seed}", "sim.toml", **photos, num_shots="4",
                            seed=str(seed))  # fmt: skip
            run_capture(session, load_rig(rig), CaptureConfig())
        opened = Session.open(session)
        scans = load_scans(opened)
        truth = json.loads(opened.path("ground_truth/scans.json").read_text())["scans"]
        truth = [np.array(e["world_from_scan"]) for e in truth]
        for recheck in (True, False):
            options = RegistrationOptions(recheck_through=0.02 if recheck else None)
            start = time.perf_counter()
            results = register_scans(scans, anchor=0, options=options)
            seconds = time.perf_counter() - start
            rotation, _ = _errors_from_truth(results, truth, scans)
            rows.append({
                "seed": seed,
                "recheck": recheck,
                "seconds": round(seconds, 1),
                "registered": len(rotation),
                "re_placed": sum("re-placed" in r.how for r in results),
                "max_rotation_deg": round(max(rotation), 4),
                "median_rotation_deg": round(float(np.median(rotation)), 4),
            })  # fmt: skip
    return rows


def _merge_row(scans, published, zipper_vertices, voxel_mm, smooth_cells) -> dict:
    import open3d as o3d

    from reconstruct import DEFAULT_SMOOTH_CELLS, clean_mesh, merge_scans, smooth_ranges

    start = time.perf_counter()
    scans = [smooth_ranges(scan, smooth_cells)[0] for scan in scans]
    merged = merge_scans(scans, published, voxel_m=None if voxel_mm is None else voxel_mm / 1000)
    vertices, faces, _ = clean_mesh(merged.vertices, merged.faces)
    seconds = time.perf_counter() - start
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    d = scene.compute_distance(o3d.core.Tensor(zipper_vertices.astype(np.float32))).numpy()
    return {
        "voxel_mm": round(1000 * merged.voxel_m, 4),
        "smooth_cells": smooth_cells,
        "default": voxel_mm is None and smooth_cells == DEFAULT_SMOOTH_CELLS,
        "seconds": round(seconds, 1),
        "faces": int(len(faces)),
        "median_mm": round(1000 * float(np.median(d)), 4),
        "p90_mm": round(1000 * float(np.percentile(d, 90)), 4),
    }


def _machine_note() -> str:
    from tests.bench.__main__ import machine

    m = machine()
    return f"{m['cpu']}, {m['cores']} cores, Python {m['python']}"


def _plot_register(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 6))
    panels = [
        ("max_rotation_deg", "median_rotation_deg", "rotation error (degrees)"),
        ("max_translation_mm", "median_translation_mm", "translation error (mm)"),
    ]
    for ax, (worst, median, name) in zip(axes, panels, strict=True):
        for r in rows:
            colour = "tab:blue" if r["fine_method"] == "point-to-point" else "tab:orange"
            if r["fine_weight_power"] > 0:
                colour = "tab:green"
            marker = {1: "o", 2: "s", 3: "^"}[len(r["fine_schedule"])]
            ax.scatter(
                r["seconds"], r[worst], color=colour, marker=marker, s=50,
                label=f"{r['variant']}, schedule {r['fine_schedule']}",
            )  # fmt: skip
            ax.scatter(r["seconds"], r[median], facecolors="none", edgecolors=colour, marker=marker)
        ax.set_xlabel("registration wall time (s)")
        ax.set_ylabel(name)
        ax.set_title(f"{name.split(' (')[0]}: max (filled), median (hollow) of 9 scans")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.suptitle("Bunny registration from 10 deg / 10 mm perturbed priors vs bun.conf")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8, bbox_to_anchor=(0.5, 0.03))
    fig.text(0.01, 0.01, f"measured on {_machine_note()}", fontsize=8)
    fig.tight_layout(rect=(0, 0.15, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_merge(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    default = next(r for r in rows if r["default"])
    rows = sorted(
        (r for r in rows if r["smooth_cells"] == default["smooth_cells"]),
        key=lambda r: r["voxel_mm"],
    )
    v = [r["voxel_mm"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    axes[0].plot(v, [r["seconds"] for r in rows], "o-", color="tab:blue")
    axes[0].set_ylabel("merge + clean-up wall time (s)")
    axes[0].set_title("time")
    axes[1].plot(v, [r["median_mm"] for r in rows], "o-", label="median")
    axes[1].plot(v, [r["p90_mm"] for r in rows], "s-", label="90th percentile")
    axes[1].set_ylabel("bun_zipper vertex to merged surface (mm)")
    axes[1].set_title("error against Stanford's zippered mesh")
    axes[1].legend()
    for ax in axes:
        ax.axvline(default["voxel_mm"], color="grey", ls=":", lw=1)
        ax.annotate(
            f"default {default['voxel_mm']:.2f} mm", (default["voxel_mm"], 0),
            xycoords=("data", "axes fraction"), xytext=(3, 5), textcoords="offset points",
            fontsize=8, color="grey",
        )  # fmt: skip
        ax.set_xlabel("voxel (mm)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.suptitle("Bunny merge (Curless-Levoy + clean-up) at the published alignment")
    fig.text(0.01, 0.01, f"measured on {_machine_note()}", fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _csv(path: Path, rows, keys) -> None:
    lines = [",".join(keys)]
    for r in rows:
        cells = []
        for k in keys:
            value = r[k]
            if isinstance(value, list):
                value = " ".join(str(x) for x in value)
            cells.append(f'"{value}"' if isinstance(value, str) and "," in value else str(value))
        lines.append(",".join(cells))
    path.write_text("\n".join(lines) + "\n")


def run(out: Path) -> dict:
    if not (BUNNY / "data/bun.conf").is_file():
        print(f"\nbench_register: skipped, {BUNNY} not present")
        return {"benchmark": "register", "skipped": f"{BUNNY} not present"}
    from reconstruct import load_scans
    from rigs import read_ply

    code = _code_version()
    with tempfile.TemporaryDirectory(prefix="bench-register-") as tmp:
        session, conf = _session(Path(tmp))
        scans = load_scans(session)
    published = [np.array(s.world_from_scan) for s in conf.scans]
    zipper = read_ply(BUNNY / "reconstruction/bun_zipper.ply").vertices

    print("\nbunny registration, priors perturbed 10 deg / 10 mm, errors vs bun.conf (9 scans)")
    print(f"{'variant':<32} {'s':>6} {'ok':>4} {'max deg':>8} {'med deg':>8} {'max mm':>7} "
          f"{'med mm':>7}")  # fmt: skip
    register = []
    for label, method, schedule, extra in VARIANTS:
        r = _register_row(scans, published, label, method, schedule, extra)
        register.append(r)
        print(
            f"{r['variant']:<32} {r['seconds']:>6.1f} {r['registered']:>2}/{r['of']} "
            f"{r['max_rotation_deg']:>8.3f} {r['median_rotation_deg']:>8.3f} "
            f"{r['max_translation_mm']:>7.3f} {r['median_translation_mm']:>7.3f}",
            flush=True,
        )

    print("\nsimulated gantry (10 scans), errors against the truth relative to the anchor")
    register_sim = _sim_rows(out / "work" / "register-sim")
    for r in register_sim:
        print(" | ".join(f"{k} {v}" for k, v in r.items()), flush=True)

    print("\nsimulated gantry, other seeds, with and without the re-check")
    register_seeds = _seed_rows(out / "work" / "register-seeds")
    for r in register_seeds:
        print(" | ".join(f"{k} {v}" for k, v in r.items()), flush=True)

    print("\nbunny merge at the published alignment, bun_zipper vertices to merged surface")
    print(f"{'voxel mm':>9} {'s':>6} {'faces':>8} {'median mm':>10} {'p90 mm':>7}")
    from reconstruct import DEFAULT_SMOOTH_CELLS

    merge = []
    cases = [(v, DEFAULT_SMOOTH_CELLS) for v in VOXELS_MM] + [(None, 0)]
    for voxel_mm, cells in cases:
        r = _merge_row(scans, published, zipper, voxel_mm, cells)
        merge.append(r)
        print(
            f"{r['voxel_mm']:>9.3f}{'*' if r['default'] else ' '}{r['seconds']:>5.1f} "
            f"{r['faces']:>8} {r['median_mm']:>10.4f} {r['p90_mm']:>7.4f}"
            + ("  (raw ranges)" if cells == 0 else ""),
            flush=True,
        )
    print("(* the default: voxel the median sample spacing, ranges smoothed over 7 x 7 cells)")
    merge.sort(key=lambda r: r["voxel_mm"])

    print("\nsimulated gantry merged at the true poses, object vertices to the true mesh")
    merge_sim = _merge_sim_rows(out / "work" / "register-sim")
    for r in merge_sim:
        print(" | ".join(f"{k} {v}" for k, v in r.items()), flush=True)

    _csv(
        out / "register.csv",
        register,
        ["variant", "fine_method", "fine_schedule", "fine_weight_power", "min_cos", "seconds",
         "registered", "of",
         "max_rotation_deg", "median_rotation_deg", "max_translation_mm",
         "median_translation_mm"],
    )  # fmt: skip
    _csv(out / "register_sim.csv", register_sim, list(register_sim[0]))
    _csv(out / "register_seeds.csv", register_seeds, list(register_seeds[0]))
    _csv(
        out / "merge.csv",
        merge,
        ["voxel_mm", "smooth_cells", "default", "seconds", "faces", "median_mm", "p90_mm"],
    )
    _csv(out / "merge_sim.csv", merge_sim, list(merge_sim[0]))
    _plot_register(register, out / "register.png")
    _plot_merge(merge, out / "merge.png")
    return {
        "benchmark": "register",
        "data": str(BUNNY),
        "priors": {"rotation_deg": 10.0, "translation_m": 0.01, "seed": 7, "keep": [0]},
        "code": code,
        "register": register,
        "register_sim": register_sim,
        "register_seeds": register_seeds,
        "merge": merge,
        "merge_sim": merge_sim,
    }
