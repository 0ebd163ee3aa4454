"""Every gallery object (``tests/gallery.py``) through the whole chain, at two sizes.

Each object goes through the default gantry as a user runs it: capture (photos and range
scans), register, merge, basemesh, cameras, estimate (the defaults, every 8th
photo held out) and render (the held-out views), each stage on the one before's output.
Per stage it writes its seconds and its error against the simulator's truth:

- register: each scan's pose relative to the anchor against the true one, the largest
  rotation (degrees) and shift at the scan's samples (mm); for the torus after each
  scan's best turn about its axis of symmetry, which no overlap fixes;
- merge: the merged surface against the true one (through the anchor's frame), median
  and 90th percentile (mm) over what the scans saw (vertices within one voxel of a
  sample), and the part of the area that no scan saw and the merge filled;
- basemesh: finest faces within 60 degrees of the merged surface's normals, and flipped;
- cameras: photos registered, median rotation (degrees) and centre (mm) error in the
  merged mesh's frame (the torus's after the photos' best common turn about its axis),
  median reprojection RMS (px);
- estimate: held-out PSNR over the rendered object pixels (the report's), against the
  noise-free truth too;
- render: over the held-out views, the coverage (true object pixels the render draws)
  and the PSNR over the union of the true object's pixels and the rendered ones (a pixel
  the render misses counts as error).

Sizes: ``default`` is ``rigs/sim.toml`` (120 photos at 640 x 480, ten 320 x 240 scans,
K0 of 1000 faces, r = 4); ``half`` has half the photos, half the scan samples
(226 x 170) and K0 of 500 faces. From the two, each stage's exponent of its time against
its input's size: photos (capture, cameras), scan samples (register, merge), merged faces
(basemesh), photos used times grid points (estimate), pixels drawn (render).

Writes ``gallery.csv`` (a row per object, size and stage), ``gallery_exponents.csv``,
``gallery.md`` (the tables) and ``gallery-<object>.png`` (photo | render | difference of
one held-out view). Sessions are kept in ``bench-results/work/gallery/``; a captured one
is reused and its capture's seconds read from its manifest.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

SIZES = {
    "default": ({}, 1000),
    "half": ({"num_shots": "60", "grid_cols": "226", "grid_rows": "170"}, 500),
}
STAGES = ["capture", "register", "merge", "basemesh", "cameras", "estimate", "render"]


def _truth_of(session):
    """(registered world -> true world through the anchor, true scan poses by file)."""
    from reconstruct import REGISTRATION
    from tests.system.test_sim_reconstruct import _anchor_correction

    registration = json.loads(session.path(REGISTRATION).read_text())
    truth = json.loads(session.path("ground_truth/scans.json").read_text())
    truth = {e["file"]: np.array(e["world_from_scan"]) for e in truth["scans"]}
    return registration, truth, _anchor_correction(registration, truth)


# Objects with an axis of symmetry (the true frame's z through the bounding box's centre):
# no scan or photo can fix a turn about it, so errors are read after the best such turn.
SYMMETRIC = {"torus"}


def _true_axis(session) -> np.ndarray:
    """The true mesh's bounding-box centre (3,): its axis of symmetry runs along z."""
    from rigs import read_mesh

    vertices, _ = read_mesh(session.path("ground_truth/mesh.ply"))
    return (vertices.min(axis=0) + vertices.max(axis=0)) / 2


def _about_axis(estimate: np.ndarray, truth: np.ndarray, centre) -> np.ndarray:
    """``estimate`` (n, 4, 4), true frame, after the best turn about the symmetry axis."""
    from tests.bench.bench_cameras_turntable import turn_about_axis

    return turn_about_axis(estimate, truth, centre, np.array([0.0, 0.0, 1.0]))[1]


def _register_errors(session, symmetric: bool = False) -> dict:
    from rigs import read_ply, rotation_angle_deg

    registration, truth, correction = _truth_of(session)
    centre = _true_axis(session) if symmetric else None
    rotation, shift = [], []
    for entry in registration["scans"]:
        if entry.get("world_from_scan") is None or entry["file"] == registration["anchor"]:
            continue
        estimate = correction @ np.array(entry["world_from_scan"])
        true = truth[entry["file"]]
        if symmetric:  # each scan may slide about the axis on its own
            estimate = _about_axis(estimate[None], true[None], centre)[0]
        centroid = read_ply(session.path(entry["file"])).vertices.mean(axis=0)
        error = estimate - true
        shift.append(1000 * float(np.linalg.norm(error[:3, :3] @ centroid + error[:3, 3])))
        rotation.append(rotation_angle_deg(estimate, true))
    placed = sum(e.get("world_from_scan") is not None for e in registration["scans"])
    return {
        "scans_placed": f"{placed}/{len(registration['scans'])}",
        # None: no scan but the anchor placed, no error to give.
        "max_rotation_deg": round(max(rotation), 4) if rotation else None,
        "max_shift_mm": round(max(shift), 4) if shift else None,
    }


def _merge_errors(session, summary: dict) -> dict:
    from reconstruct import MERGED
    from rigs import read_mesh
    from tests.truth import distance_to_truth, seen_by_scans

    _, _, correction = _truth_of(session)
    vertices, _ = read_mesh(session.path(MERGED))
    seen = seen_by_scans(session, vertices, within_m=summary["voxel_mm"] / 1000)
    d = 1000 * distance_to_truth(session, vertices, correction)
    return {
        "seen_median_mm": round(float(np.median(d[seen])), 4),
        "seen_p90_mm": round(float(np.percentile(d[seen], 90)), 4),
        "filled_area_pct": summary["filled_area_pct"],
        "filled_median_mm": round(float(np.median(d[~seen])), 3) if np.any(~seen) else None,
    }


def _camera_errors(session, symmetric: bool = False) -> dict:
    from tests.bench.bench_cameras import _errors, _mesh_fit_correction

    _, _, correction = _truth_of(session)
    mesh_fit, _ = _mesh_fit_correction(session, correction)
    solved = json.loads(session.path("reconstruct/cameras.json").read_text())
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    if symmetric:  # the photos together, after their best common turn about the axis
        true = {s["index"]: np.asarray(s["world_from_cam"]) for s in truth["shots"]}
        ok = [s for s in solved["shots"] if s["world_from_cam"] is not None]
        estimate = np.array([mesh_fit @ np.asarray(s["world_from_cam"]) for s in ok])
        turned = _about_axis(estimate, np.array([true[s["index"]] for s in ok]),
                             _true_axis(session))  # fmt: skip
        for s, pose in zip(ok, turned, strict=True):
            s["world_from_cam"] = pose.tolist()
        mesh_fit = np.eye(4)
    e = _errors(solved, truth, mesh_fit)
    return {
        "registered": e["registered"],
        "median_deg": e["median_deg"],
        "median_mm": e["median_mm"],
        "median_rms_px": e["median_rms_px"],
    }


def _render_errors(session, run: str, picture: Path | None) -> dict:
    """Coverage and union PSNR over the held-out views of ``run``; the first view's
    photo | render | difference into ``picture``."""
    from scipy import ndimage

    from estimate import load_photo, to_srgb8
    from estimate._stages import CAMERAS, _truth_camera, scene_occluders
    from reconstruct import read_cameras
    from render import SlfScene
    from render._views import _report_of, find_slf

    name, slf = find_slf(session, run)
    report = _report_of(session, slf)
    scene = SlfScene.load(slf)
    scene.occluders = scene_occluders(session, "reconstruct", scene.vertices)
    cameras, images, shots, _ = read_cameras(session, CAMERAS)
    truth, _ = _truth_camera(session)
    covered = truth_px = union_px = 0
    sq = 0.0
    sheet = None
    for view in report.get("views", []):
        k = shots.index(view["shot"])
        intrinsics, world_from_cam = cameras[k]
        frame = scene.render(intrinsics, world_from_cam, None)
        render8 = to_srgb8(frame.linear)
        photo8 = to_srgb8(load_photo(session.path(images[k]), intrinsics))
        _, truth_mask = truth(view["shot"], intrinsics)
        drawn = frame.object_mask
        covered += int(np.sum(drawn & truth_mask))
        truth_px += int(truth_mask.sum())
        union = ndimage.binary_erosion(drawn | truth_mask, np.ones((3, 3), bool), border_value=1)
        d = render8[union].astype(np.float64) - photo8[union].astype(np.float64)
        sq += float(np.sum(d**2)) / 3.0
        union_px += int(union.sum())
        if sheet is None:
            sheet = (photo8, render8, drawn | truth_mask, view["shot"])
    if picture is not None and sheet is not None:
        _picture(*sheet, picture)
    return {
        "coverage_pct": round(100 * covered / max(truth_px, 1), 2),
        "psnr_union_db": round(
            float(10 * np.log10(255.0**2 / max(sq / max(union_px, 1), 1e-12))), 3
        ),
        "render_run": name,
    }


def _picture(photo8, render8, union: np.ndarray, shot: int, path: Path) -> None:
    """Photo | render | difference over the union of the true and rendered object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    diff = np.abs(render8.astype(np.float64) - photo8.astype(np.float64)).mean(axis=2)
    diff = np.where(union, diff, np.nan)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.9))
    axes[0].imshow(photo8)
    axes[0].set_title(f"held-out photo (shot {shot})")
    axes[1].imshow(render8)
    axes[1].set_title("render of the light field")
    shown = axes[2].imshow(diff, cmap="magma", vmin=0, vmax=64)
    axes[2].set_title("|render - photo|, true or rendered object")
    fig.colorbar(shown, ax=axes[2], fraction=0.046, label="8-bit levels")
    for ax in axes:
        ax.axis("off")
    fig.suptitle(f"{path.stem.replace('gallery-', '')}: whole chain, default gantry")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _seconds(session, stage: str) -> float:
    record = json.loads(session.path("session.json").read_text())["stages"][stage]
    return round(float(record["seconds"]), 1)


def _chain(folder: Path, name: str, size: str, out: Path) -> list[dict]:
    """The whole chain on one object at one size: a row per stage. A stage that fails
    ends the chain with a row holding its error (a result, not a crash of the bench)."""
    from capture import CaptureConfig, Session, run_capture
    from rigs import load_rig
    from tests.gallery import gallery_rig

    overrides, base_faces = SIZES[size]
    path = folder / "session"
    if not (path / "ground_truth" / "cameras.json").is_file():
        print(f"gallery: capturing {name} ({size}) ...", flush=True)
        rig = gallery_rig(folder / "rigs", name, **overrides)
        run_capture(path, load_rig(rig), CaptureConfig())
    session = Session.open(path)
    capture = json.loads(session.path("session.json").read_text())["stages"]["capture"]
    rows = {"capture": {"n": capture["summary"]["num_shots"]}}
    seconds = {"capture": round(float(capture["seconds"]), 1)}
    context = {"session": session, "name": name, "size": size, "out": out,
               "base_faces": base_faces, "symmetric": name in SYMMETRIC}  # fmt: skip
    failed = None
    for stage in STAGES[1:]:
        t0 = time.perf_counter()
        try:
            rows[stage] = _STAGE_RUNS[stage](context)
        except Exception as exc:  # noqa: BLE001 - a stage that fails is this row's result
            failed = {"stage": stage, "seconds": round(time.perf_counter() - t0, 1),
                      "error": f"{type(exc).__name__}: {exc}"[:300]}  # fmt: skip
            break
        record = f"estimate:{context['run']}" if stage == "estimate" else stage
        seconds[stage] = context.pop("render_s") if stage == "render" else _seconds(session, record)
    out_rows = [{"object": name, "size": size, "stage": stage, "seconds": seconds[stage],
                 **rows[stage]} for stage in rows]  # fmt: skip
    if failed is not None:
        out_rows.append({"object": name, "size": size, **failed})
    (folder / "rows.json").write_text(json.dumps(out_rows, indent=1) + "\n")
    return out_rows


def _register(c: dict) -> dict:
    from reconstruct import load_scans, run_register

    run_register(c["session"], force=True)
    c["samples"] = sum(len(s.points_scan) for s in load_scans(c["session"]))
    return {"n": c["samples"], **_register_errors(c["session"], c["symmetric"])}


def _merge(c: dict) -> dict:
    from reconstruct import run_merge

    c["merge"] = run_merge(c["session"], force=True).summary
    return {"n": c["samples"], **_merge_errors(c["session"], c["merge"])}


def _basemesh(c: dict) -> dict:
    from reconstruct import BasemeshConfig, run_basemesh

    basemesh = run_basemesh(
        c["session"], BasemeshConfig(base_faces=c["base_faces"]), force=True
    ).summary
    return {"n": c["merge"]["faces"], "finest_faces": basemesh["finest_faces"],
            "normals_within_pct": basemesh["normals_within_pct"],
            "flipped_faces": basemesh["flipped_faces"]}  # fmt: skip


def _cameras(c: dict) -> dict:
    from reconstruct import run_cameras

    run_cameras(c["session"], force=True)
    shots = json.loads(c["session"].path("session.json").read_text())
    photos = shots["stages"]["capture"]["summary"]["num_shots"]
    return {"n": photos, **_camera_errors(c["session"], c["symmetric"])}


def _estimate(c: dict) -> dict:
    from estimate import EstimateConfig, run_estimate

    result = run_estimate(c["session"], EstimateConfig(method="pfa"), force=True)
    report = json.loads(c["session"].path(result.outputs[-1]).read_text())
    c["run"] = result.outputs[-1].split("/")[1]
    return {"n": report["num_photos_used"] * report["num_grid_points"],
            "grid_points": report["num_grid_points"],
            "psnr_heldout_db": report["psnr_heldout_db"],
            "psnr_truth_db": report["psnr_truth_db"],
            "unseen_points": report["points"]["unseen"]}  # fmt: skip


def _render(c: dict) -> dict:
    from render import RenderConfig
    from render._views import render_session

    t0 = time.perf_counter()
    rendered = render_session(c["session"], RenderConfig(slf=c["run"], heldout=True))
    c["render_s"] = round(time.perf_counter() - t0, 1)
    pixels = sum(int(np.prod(rendered["size"])) for _ in rendered["images"])
    picture = c["out"] / f"gallery-{c['name']}.png" if c["size"] == "default" else None
    return {"n": pixels, **_render_errors(c["session"], c["run"], picture)}


_STAGE_RUNS = {"register": _register, "merge": _merge, "basemesh": _basemesh,
               "cameras": _cameras, "estimate": _estimate, "render": _render}  # fmt: skip


def _exponents(rows: list[dict]) -> list[dict]:
    """Per object and stage: log(t_default / t_half) / log(n_default / n_half)."""
    out = []
    by = {(r["object"], r["size"], r["stage"]): r for r in rows if "error" not in r}
    for (name, size, stage), big in by.items():
        small = by.get((name, "half", stage))
        if size != "default" or small is None:
            continue
        ratio_n = big["n"] / small["n"]
        exponent = (
            np.log(max(big["seconds"], 0.05) / max(small["seconds"], 0.05)) / np.log(ratio_n)
            # The render's pixels drawn differ by a few per cent between the sizes: an
            # exponent over so short a span is the machine's noise (2.4 on the torus).
            if ratio_n > 1.5
            else None
        )
        out.append({
            "object": name, "stage": stage, "n_half": small["n"], "n_default": big["n"],
            "seconds_half": small["seconds"], "seconds_default": big["seconds"],
            "exponent": None if exponent is None else round(float(exponent), 2),
        })  # fmt: skip
    return out


def _markdown(rows: list[dict], exponents: list[dict]) -> str:
    """The two tables of the README: the chain per object (default size), the times
    relative to the blob, and the exponents."""
    default = [r for r in rows if r["size"] == "default"]
    names = list(dict.fromkeys(r["object"] for r in default))
    get = {(r["object"], r["stage"]): r for r in default}
    blob = {r["stage"]: r["seconds"] for r in default if r["object"] == "blob"}

    def cell(stage, name):
        r = get.get((name, stage))
        if r is None:
            return "-"
        if "error" in r:
            return f"**failed** after {r['seconds']} s: {r['error'][:160]}"
        ratio = r["seconds"] / max(blob.get(stage, r["seconds"]), 0.05)
        # Lambdas: only the stage's own entry is formatted (its row has only its keys).
        figures = {
            "capture": lambda: "",
            "register": lambda: (
                f"{r['scans_placed']} placed, {r['max_rotation_deg']} deg / {r['max_shift_mm']} mm"
            ),
            "merge": lambda: (
                f"{r['seen_median_mm']} / {r['seen_p90_mm']} mm, filled {r['filled_area_pct']} %"
            ),
            "basemesh": lambda: (
                f"{r['normals_within_pct']} % within 60 deg, {r['flipped_faces']} flipped"
            ),
            "cameras": lambda: f"{r['registered']}, {r['median_deg']} deg / {r['median_mm']} mm",
            "estimate": lambda: f"{r['psnr_heldout_db']} dB held out",
            "render": lambda: f"{r['coverage_pct']} % covered, {r['psnr_union_db']} dB union",
        }[stage]()
        return f"{r['seconds']} s ({ratio:.1f}x){'; ' + figures if figures else ''}"

    lines = ["| stage | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for stage in STAGES:
        lines.append(f"| {stage} | " + " | ".join(cell(stage, n) for n in names) + " |")
    lines += ["", "| stage | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    exp = {(e["object"], e["stage"]): e["exponent"] for e in exponents}
    for stage in STAGES:
        lines.append(
            f"| {stage} | " + " | ".join(str(exp.get((n, stage), "-")) for n in names) + " |"
        )
    return "\n".join(lines) + "\n"


def run(out: Path, names: list[str] | None = None, sizes: list[str] | None = None) -> dict:
    from tests.bench.bench_estimate import _csv
    from tests.gallery import GALLERY

    for name in names or list(GALLERY):
        for size in sizes or list(SIZES):
            started = time.perf_counter()
            stage_rows = _chain(out / "work" / "gallery" / f"{name}-{size}", name, size, out)
            print(f"gallery: {name} ({size}) in {time.perf_counter() - started:.0f} s", flush=True)
            for r in stage_rows:
                shown = {k: v for k, v in r.items() if k not in ("object", "size")}
                print("  " + " | ".join(f"{k} {v}" for k, v in shown.items()), flush=True)
    # The tables take every object and size measured so far (a run of some of them
    # keeps the others' rows, written by the same code or not: see each folder's
    # rows.json and the run's fingerprint in gallery.json).
    rows = []
    for name in GALLERY:
        for size in SIZES:
            saved = out / "work" / "gallery" / f"{name}-{size}" / "rows.json"
            if saved.is_file():
                rows += json.loads(saved.read_text())
    exponents = _exponents(rows)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    _csv(out / "gallery.csv", [{k: r.get(k, "") for k in keys} for r in rows])
    if exponents:
        _csv(out / "gallery_exponents.csv", exponents)
    (out / "gallery.md").write_text(_markdown(rows, exponents))
    print(_markdown(rows, exponents))
    return {"benchmark": "gallery", "rows": rows, "exponents": exponents}


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench-results")
    parser.add_argument("--objects", nargs="*")
    parser.add_argument("--sizes", nargs="*", choices=list(SIZES))
    args = parser.parse_args()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    run(Path(args.out), args.objects, args.sizes)
