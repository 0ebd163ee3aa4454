"""The geometry stages: ``register``, ``merge`` and ``basemesh`` (``cameras`` follows;
``photo-mesh`` is the geometry of a session without scans)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import numpy as np

from capture import (
    Session,
    StageOutput,
    StageResult,
    atomic_write_bytes,
    atomic_write_files,
    atomic_write_json,
    read_photo8,
    read_records,
    run_stage,
)
from capture import code_version as _code_version
from capture.layout import (
    BASE,
    CAMERAS,
    INTRINSICS,
    MERGED,
    REGISTRATION,
    SCANS,
    SHOTS,
    SUBDIV,
)
from rigs import ImageError, encode_ply

from ._config import BasemeshConfig, CamerasConfig, MergeConfig, PhotoMeshConfig, RegisterConfig
from ._errors import ReconstructError
from ._merge import merge_scans
from ._mesh import base_mesh_quality, build_base_mesh, clean_mesh, encode_subdivision_npz
from ._register import RegistrationOptions, register_scans
from ._scans import load_scans, smooth_ranges
from ._solve import solve_cameras, weak_turns

__all__ = [
    "BASE", "HULL", "MERGED", "REGISTRATION", "SUBDIV", "run_basemesh", "run_merge",
    "run_photo_mesh", "run_register",
]  # fmt: skip

# The photo-mesh stage's visual hull, beside the merged mesh it refines.
HULL = "reconstruct/hull.ply"

# A photo is captured data: it is restored, never rewritten by a stage.
_RESTORE = "restore it from a backup (the shot's sha256 is in capture/shots.jsonl)"


Progress = Callable[[int, int, str], None]


def _code() -> str:
    return _code_version("rigs", "capture", "reconstruct")


def _scan_inputs(session: Session) -> list[str]:
    if not session.path(SCANS).exists():
        raise ReconstructError(
            f"{session.path(SCANS)}: no range scans ({session.missing_hint(SCANS)})"
        )
    records = read_records(session, SCANS, ReconstructError)
    return [SCANS] + [r["file"] for r in records]


def run_register(
    session: Session,
    config: RegisterConfig | None = None,
    *,
    force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Register the session's range scans; writes ``reconstruct/registration.json``.

    ``config.anchor``: the file (or its name, ``000.ply``) of the scan that keeps its
    prior pose; default the first scan.
    """
    anchor = (RegisterConfig() if config is None else config).anchor
    inputs = _scan_inputs(session)
    options = RegistrationOptions()
    config = {"anchor": anchor, "options": options.__dict__}

    def body() -> StageOutput:
        started = time.perf_counter()
        scans = load_scans(session)
        names = [s.name for s in scans]
        if anchor is None:
            index = 0
        else:
            matches = [i for i, n in enumerate(names) if n == anchor or n.endswith("/" + anchor)]
            if not matches:
                exc = ReconstructError(
                    f"anchor: expected one of {', '.join(names)}, found {anchor!r}"
                )
                exc.field, exc.flag = "anchor", "--anchor"
                raise exc
            index = matches[0]
        results = register_scans(scans, anchor=index, options=options, progress=progress)
        document = {
            "schema": 1,
            "anchor": names[index],
            "scans": [
                {
                    "file": r.name,
                    "world_from_scan": None
                    if r.world_from_scan is None
                    else np.asarray(r.world_from_scan).tolist(),
                    "fitness": round(r.fitness, 4),
                    "inlier_rmse_m": None if not np.isfinite(r.inlier_rmse_m) else r.inlier_rmse_m,
                    "status": r.status,
                    "how": r.how,
                }
                for r in results
            ],
        }
        atomic_write_json(session.path(REGISTRATION), document)
        ok = [r for r in results if r.world_from_scan is not None]
        summary = {
            "scans": len(results),
            "registered": len(ok),
            "failed": [r.name for r in results if r.world_from_scan is None],
            # Placed, but a direction of the pose is not fixed by the geometry (a plane,
            # a surface of revolution): the status in registration.json names it.
            "ill_posed": [r.name for r in results if r.status.startswith("ill-posed")],
            "median_inlier_rmse_mm": round(
                1000 * float(np.median([r.inlier_rmse_m for r in ok])), 4
            ),
            "seconds": round(time.perf_counter() - started, 1),
        }
        return StageOutput(outputs=[REGISTRATION], summary=summary)

    return run_stage(session, "register", config, inputs, body, force=force, code_version=_code())


def run_merge(
    session: Session,
    config: MergeConfig | None = None,
    *,
    force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Merge the registered scans volumetrically; writes ``reconstruct/merged.ply``.

    ``smooth_cells``: each scan's ranges are first fitted by a local quadric over
    (2 smooth_cells + 1)^2 grid cells (``smooth_ranges``), 0 for the raw ranges.
    ``fill_holes``: what no scan saw is filled by volumetric diffusion (a closed
    surface; ``filled_area_pct`` in the summary says how much)."""
    config = MergeConfig() if config is None else config
    voxel_m, smooth_cells, fill_holes = config.voxel_m, config.smooth_cells, config.fill_holes
    if not session.path(REGISTRATION).exists():
        raise ReconstructError(
            f"{session.path(REGISTRATION)}: not registered yet "
            f"({session.missing_hint(REGISTRATION)})"
        )
    inputs = _scan_inputs(session) + [REGISTRATION]
    _refuse_foreign_merged(session, "merge", force)
    config = {"voxel_m": voxel_m, "smooth_cells": int(smooth_cells), "fill_holes": bool(fill_holes)}

    def body() -> StageOutput:
        started = time.perf_counter()
        poses = _read_registration(session.path(REGISTRATION))
        moved = []
        scans, transforms, left_out, ill_posed = [], [], [], []
        for scan in load_scans(session):
            entry = poses.get(scan.name)
            if entry is None or entry[0] is None:
                left_out.append(scan.name)  # never merged at a wrong pose
                continue
            # An ill-posed scan is merged: along the directions its overlaps leave
            # unfixed, moving it does not move its surface (it slides within itself).
            if entry[1].startswith("ill-posed"):
                ill_posed.append(scan.name)
            scan, moved_m = smooth_ranges(scan, smooth_cells)
            moved.append(moved_m)
            scans.append(scan)
            transforms.append(entry[0])
        if not scans:
            raise ReconstructError(f"{session.path(REGISTRATION)}: no registered scan to merge")
        merged = merge_scans(
            scans, transforms, voxel_m=voxel_m, fill_holes=fill_holes, progress=progress
        )
        vertices, faces, report = clean_mesh(merged.vertices, merged.faces)
        atomic_write_bytes(
            session.path(MERGED),
            encode_ply(vertices, faces=faces, comment="merged surface, world frame, metres"),
        )
        summary = {
            "scans_merged": len(scans),
            "scans_left_out": left_out,
            "scans_ill_posed": ill_posed,
            "voxel_mm": round(1000 * merged.voxel_m, 4),
            "smooth_cells": int(smooth_cells),
            "smoothing_moved_rms_mm": round(1000 * float(np.sqrt(np.mean(np.square(moved)))), 4),
            "voxels_observed": merged.num_voxels_observed,
            "filled_area_pct": round(100 * merged.filled_fraction, 2),
            "vertices": int(len(vertices)),
            "faces": int(len(faces)),
            **report,
            "seconds": round(time.perf_counter() - started, 1),
        }
        return StageOutput(outputs=[MERGED], summary=summary)

    return run_stage(session, "merge", config, inputs, body, force=force, code_version=_code())


def _read_registration(path) -> dict[str, tuple[np.ndarray | None, str]]:
    """``registration.json``: scan file -> (world_from_scan or None, status).

    Raises
    ------
    ReconstructError
        Naming the file and the field that is not as ``run_register`` writes it.
    """
    try:
        document = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReconstructError(
            f"{path}: expected registration JSON, cannot read it ({exc})"
        ) from None
    if not isinstance(document, dict) or document.get("schema") != 1:
        found = document.get("schema") if isinstance(document, dict) else type(document).__name__
        raise ReconstructError(
            f"{path}: field 'schema': expected 1, found {found!r} (written by another "
            "version: rerun slf-reconstruct SESSION register --force)"
        )
    if not isinstance(document.get("scans"), list):
        raise ReconstructError(
            f"{path}: field 'scans': expected a list, found {document.get('scans')!r}"
        )
    poses = {}
    for k, entry in enumerate(document["scans"]):
        status = entry.get("status") if isinstance(entry, dict) else None
        if not isinstance(status, str) or not isinstance(entry.get("file"), str):
            raise ReconstructError(
                f"{path}: scans[{k}]: expected an object with string 'file' and 'status', "
                f"found {entry!r:.80}"
            )
        matrix = None
        if status == "ok" or status.startswith("ill-posed"):
            try:
                matrix = np.array(entry.get("world_from_scan"), dtype=float)
            except (TypeError, ValueError):
                matrix = None
            if matrix is None or matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
                raise ReconstructError(
                    f"{path}: scans[{k}] ({entry['file']}): field 'world_from_scan': expected "
                    f"a finite 4 x 4 matrix for status {status[:9]!r}, found "
                    f"{entry.get('world_from_scan')!r:.80}"
                )
        poses[entry["file"]] = (matrix, status)
    return poses


def run_basemesh(
    session: Session,
    config: BasemeshConfig | None = None,
    *,
    force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Base mesh K0 and its snapped subdivision levels; writes ``reconstruct/base.ply``
    and ``reconstruct/subdiv.npz``.

    ``config.base_faces``: the target face count of K0 (quadric decimation, topology
    preserved); ``config.levels``: r, levels of 4-to-1 subdivision snapped onto the
    merged surface.
    """
    config = BasemeshConfig() if config is None else config
    base_faces, levels = config.base_faces, config.levels
    from rigs import PlyError, read_mesh

    if not session.path(MERGED).exists():
        raise ReconstructError(
            f"{session.path(MERGED)}: no merged mesh yet ({session.missing_hint(MERGED)})"
        )
    config = {"base_faces": int(base_faces), "levels": int(levels)}

    def body() -> StageOutput:
        started = time.perf_counter()
        try:
            merged_vertices, faces = read_mesh(session.path(MERGED))
        except PlyError as exc:
            raise ReconstructError(str(exc)) from None
        if progress is not None:
            progress(0, 3, "step: decimate and subdivide")
        mesh = build_base_mesh(merged_vertices, faces, base_faces=base_faces, levels=levels)
        if progress is not None:
            progress(2, 3, "step: measure against the merged mesh")
        quality = base_mesh_quality(mesh, merged_vertices, faces)
        # Together: a new K0 must never sit beside the old subdivision (a full disk).
        atomic_write_files(
            [
                (
                    session.path(BASE),
                    encode_ply(
                        mesh.vertices[0],
                        faces=mesh.faces[0],
                        comment="base mesh K0, world frame, metres",
                    ),
                ),
                (session.path(SUBDIV), encode_subdivision_npz(mesh)),
            ]
        )
        if progress is not None:
            progress(3, 3, "step: written")
        summary = {
            "base_faces": int(len(mesh.faces[0])),
            "levels": int(levels),
            "finest_faces": int(len(mesh.faces[-1])),
            "snapped_by_ray": mesh.snapped_by_ray,
            "snapped_by_closest": mesh.snapped_by_closest,
            "left_at_midpoints": mesh.repairs["midpoints"],
            "base_folds_mended": mesh.repairs["base"]["folded_before"]
            - mesh.repairs["base"]["folded_after"],
            **quality,
            "seconds": round(time.perf_counter() - started, 1),
        }
        return StageOutput(outputs=[BASE, SUBDIV], summary=summary)

    return run_stage(session, "basemesh", config, [MERGED], body, force=force, code_version=_code())


def _photo_inputs(session: Session) -> tuple[list[dict], list[str]]:
    if not session.path(SHOTS).exists():
        raise ReconstructError(
            f"{session.path(SHOTS)}: no photos (run slf-capture, or import them with "
            "slf-capture SESSION import-photos)"
        )
    records = read_records(session, SHOTS, ReconstructError)
    if not records:
        raise ReconstructError(f"{session.path(SHOTS)}: no photo records")
    for k, record in enumerate(records):
        if not isinstance(record.get("image"), str) or "index" not in record:
            raise ReconstructError(
                f"{session.path(SHOTS)}: record {k + 1}: expected 'index' and 'image', found "
                f"{sorted(record)}"
            )
    return records, [SHOTS, INTRINSICS] + [r["image"] for r in records]


def _run_manual(session, records, inputs, intrinsics, correspondences, mode, force) -> StageResult:
    """``cameras --correspondences FILE``: hand-picked pairs. Rig mode (the default with
    axis readings and a rig file) fits the kinematics to every photo's picks at once;
    free mode solves each photo by PnP alone."""
    from pathlib import Path

    from rigs import RigKinematics, load_rig

    from ._manual import ManualPose, read_correspondences, solve_manual, solve_manual_rig
    from ._poses import PoseModel
    from ._tracks import _transform as _transform_rv

    def _transform_of(params):
        return _transform_rv(params[0:3], params[3:6])  # world_from_rig of rig-mode params

    path = Path(correspondences)
    path = path if path.is_absolute() else session.path(str(path))
    if not path.exists():
        raise ReconstructError(f"{path}: no correspondence file")
    picks = read_correspondences(path)
    known = {int(r["index"]) for r in records}
    unknown = sorted(set(picks) - known)
    if unknown:
        raise ReconstructError(
            f"{path}: shots {unknown[:5]} are not photos of {session.path(SHOTS)}"
        )
    # The stage's inputs live in the session: a file from elsewhere is recorded as
    # reconstruct/correspondences.json (what this run used), which is then the input.
    copy_rel = "reconstruct/correspondences.json"
    try:
        rel = str(path.resolve().relative_to(session.root.resolve()))
    except ValueError:
        atomic_write_bytes(session.path(copy_rel), path.read_bytes())
        rel = copy_rel
    has_axes = all(r.get("axes_deg") for r in records)
    rig = load_rig(session.path("rig.toml")) if session.path("rig.toml").exists() else None
    if mode is None:
        mode = "rig" if has_axes and rig is not None else "free"
    if mode == "rig" and (not has_axes or rig is None):
        raise ReconstructError(
            f"{session.path(SHOTS)}: rig mode needs every photo's axes_deg and the session's "
            "rig.toml (use --mode free)"
        )
    config = {"mode": f"manual-{mode}", "correspondences": rel}

    def body() -> StageOutput:
        started = time.perf_counter()
        per_photo = [picks.get(int(r["index"]), np.zeros((0, 5))) for r in records]
        solved = [solve_manual(p, intrinsics) for p in per_photo]
        world_from_rig = None
        if mode == "rig":
            names = list(rig.axis_names())
            axes = np.array([[r["axes_deg"][a] for a in names] for r in records], dtype=float)
            model = PoseModel("rig", RigKinematics.from_config(rig.rig.kind, rig.kinematics), axes)
            priors = np.array([r["rig_from_cam_prior"] for r in records], dtype=float)
            poses, rms, params = solve_manual_rig(per_photo, intrinsics, model, priors)
            world_from_rig = _transform_of(params)
            # Every photo's pose follows from the fitted rig, photos without picks too.
            solved = [
                ManualPose(poses[k], float(rms[k]), float("nan"), p.picks, "ok")
                for k, p in enumerate(solved)
            ]
        shots = [
            {
                "index": int(r["index"]),
                "image": r["image"],
                "world_from_cam": None if p.world_from_cam is None else p.world_from_cam.tolist(),
                "reprojection_rms_px": None if not np.isfinite(p.rms_px) else round(p.rms_px, 4),
                "inliers": p.picks if p.status == "ok" else 0,
                "status": p.status,
            }
            for r, p in zip(records, solved, strict=True)
        ]
        document = {
            "schema": 1,
            "mode": f"manual-{mode}",
            "intrinsics": intrinsics.to_json(),
            "world_from_rig": None if world_from_rig is None else world_from_rig.tolist(),
            "shots": shots,
        }
        atomic_write_json(session.path(CAMERAS), document)
        ok = [p for p in solved if p.status == "ok"]
        summary = {
            "photos": len(records),
            "registered": len(ok),
            "failed": [
                f"{r['image']}: {p.status}"
                for r, p in zip(records, solved, strict=True)
                if p.status != "ok"
            ],  # fmt: skip
            "mode": f"manual-{mode}",
            "median_rms_px": round(float(np.nanmedian([p.rms_px for p in ok])), 4) if ok else None,
            "seconds": round(time.perf_counter() - started, 2),
        }
        return StageOutput(outputs=[CAMERAS], summary=summary)

    return run_stage(
        session, "cameras", config, inputs + [rel], body, force=force, code_version=_code()
    )


def _rounded(value: float) -> float | None:
    return round(float(value), 4) if np.isfinite(value) else None


def _shot_entry(record: dict, k: int, result, **extra: float) -> dict:
    """One shot of ``cameras.json``: its pose only when its status is "ok"; ``extra``
    figures (rounded, null when not finite) go before the status."""
    entry = {
        "index": int(record["index"]),
        "image": record["image"],
        "world_from_cam": result.world_from_cams[k].tolist() if result.status[k] == "ok" else None,
        "reprojection_rms_px": _rounded(result.rms_px[k]),
        "inliers": int(result.inliers[k]),
    }
    entry.update({key: _rounded(value) for key, value in extra.items()})
    entry["status"] = result.status[k]
    return entry


def _sigmas(result, k: int) -> dict:
    """Rig mode: the shot's formal rotation and centre standard deviations (null for a
    failed shot, which has no pose to qualify)."""
    u = result.uncertainty
    if u is None:
        return {}
    if result.status[k] != "ok":
        return {"rotation_sigma_deg": np.nan, "centre_sigma_mm": np.nan}
    return {"rotation_sigma_deg": u.rotation_sigma_deg[k], "centre_sigma_mm": u.centre_sigma_mm[k]}


def _median_sigma(result, ok: list) -> float | None:
    u = result.uncertainty
    if u is None or not ok:
        return None
    return round(float(np.median(u.rotation_sigma_deg[ok])), 4)


def _photos_only_output(session, records, intrinsics, solved, timings, started) -> StageOutput:
    """``cameras.json`` and the summary of a bundle adjustment without a mesh."""
    result, tracks, n = solved.result, solved.tracks, len(records)
    document = {
        "schema": 1,
        "mode": "photos-only",
        "intrinsics": intrinsics.to_json(),
        "world_from_rig": None,
        "shots": [
            _shot_entry(r, k, result, rotation_sigma_deg=result.rotation_sigma_deg[k])
            for k, r in enumerate(records)
        ],
        "rounds": result.history,
    }
    # Photos the features alone left unsolved and the outlines solved: the weakest.
    contours = dict(solved.contours)
    weak = [
        f"{records[k]['image']}: solved through {via} (rotation sigma "
        f"{result.rotation_sigma_deg[k]:.3f} degrees); the features alone: {alone}"
        for k, alone, via in contours.pop("by_outlines", [])
    ]
    document["weakly_pinned"] = weak
    atomic_write_json(session.path(CAMERAS), document)
    ok = [k for k in range(n) if result.status[k] == "ok"]
    summary = {
        "photos": n,
        "registered": len(ok),
        "failed": [f"{records[k]['image']}: {result.status[k]}" for k in range(n) if k not in ok],
        "weakly_pinned": weak,
        "mode": "photos-only",
        "tracks": int(tracks.num_tracks),
        "tracks_used": int(np.isfinite(result.points).all(axis=1).sum()),
        "contours": contours,
        "median_rms_px": round(float(np.nanmedian(result.rms_px[ok])), 4) if ok else None,
        **timings,
        "seconds": round(time.perf_counter() - started, 1),
    }
    return StageOutput(outputs=[CAMERAS], summary=summary)


def _run_priors(session, records, inputs, intrinsics, force) -> StageResult:
    """``cameras.json`` of the shots' prior poses, unchanged (``--mode priors``): for a
    data set whose published calibration is to be used as it stands, or a sparse ring
    whose photos do not pin every pose. Refuses a shot without a prior pose."""
    missing = [r["image"] for r in records if r.get("rig_from_cam_prior") is None]
    if missing:
        raise ReconstructError(
            f"--mode priors: {len(missing)} shot(s) have no prior pose in shots.jsonl "
            f"(first: {missing[0]}); expected rig_from_cam_prior on every shot"
        )

    def body() -> StageOutput:
        document = {
            "schema": 1,
            "mode": "priors",
            "intrinsics": intrinsics.to_json(),
            "world_from_rig": None,
            "shots": [
                {
                    "index": int(r["index"]),
                    "image": r["image"],
                    "world_from_cam": np.asarray(r["rig_from_cam_prior"], float).tolist(),
                    "status": "ok",
                }
                for r in records
            ],
        }
        atomic_write_json(session.path(CAMERAS), document)
        summary = {"photos": len(records), "registered": len(records), "mode": "priors"}
        return StageOutput(outputs=[CAMERAS], summary=summary)

    settings = {"mode": "priors"}
    return run_stage(session, "cameras", settings, inputs, body, force=force, code_version=_code())


def run_cameras(
    session: Session,
    config: CamerasConfig | None = None,
    *,
    force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Refine the photos' poses against the mesh; writes ``reconstruct/cameras.json``.

    The settings (:class:`CamerasConfig`): the pose model (``mode``: default ``rig``
    when every photo has axis readings and the session has a rig file with kinematics,
    else ``free``); the mesh (default ``reconstruct/merged.ply``), or ``photos_only``
    bundle adjustment against the pose priors; ``remeasure``: after a first
    refinement, re-measure the object's observations by aligning mesh-warped patches
    (:func:`remeasure_on_mesh`), in rig mode the platform's too through its plane
    (:func:`platform_tracks`), and refine again; ``contours``: in rig mode with a mesh,
    add the mesh's occluding contours against the photos' dark background to the final
    refinement (``reconstruct._contours``; auto: when the features-only refinement
    leaves a turn of the camera set weakly pinned and at least 5 % of the pixels are
    background); ``correspondences``: the paper's manual mode, hand-picked 2D-3D pairs
    per photo (``reconstruct._manual``) solved by PnP.
    """
    config = CamerasConfig() if config is None else config
    mode, mesh, no_mesh = config.mode, config.mesh, config.photos_only
    max_features, neighbours, remeasure = config.max_features, config.neighbours, config.remeasure
    correspondences, contours = config.correspondences, config.contours_choice
    background_level = config.background_level
    import cv2

    from rigs import CameraIntrinsics, PlyError, RigKinematics, load_rig, read_mesh

    from ._features import extract_features
    from ._tracks import MeshSurface

    records, inputs = _photo_inputs(session)
    if not session.path(INTRINSICS).exists():
        raise ReconstructError(
            f"{session.path(INTRINSICS)}: no intrinsics (slf-capture writes them; or run "
            "slf-capture SESSION calibrate-intrinsics)"
        )
    try:
        intrinsics_doc = json.loads(session.path(INTRINSICS).read_text())
    except (OSError, ValueError) as exc:
        raise ReconstructError(f"{session.path(INTRINSICS)}: cannot read ({exc})") from None
    if intrinsics_doc.get("intrinsics") is None:
        raise ReconstructError(
            f"{session.path(INTRINSICS)}: intrinsics: expected one set shared by every photo, "
            "found per-view intrinsics (not supported yet)"
        )
    try:
        intrinsics = CameraIntrinsics.from_json(
            intrinsics_doc["intrinsics"], source=f"{session.path(INTRINSICS)}: intrinsics"
        )
    except ValueError as exc:
        raise ReconstructError(str(exc)) from None
    if correspondences is not None:
        return _run_manual(session, records, inputs, intrinsics, correspondences, mode, force)
    if mode == "priors":
        return _run_priors(session, records, inputs, intrinsics, force)
    # A session of photos only (no scans, no merged mesh, none named): bundle adjustment
    # against the priors, as --photos-only asks, instead of stopping for want of a mesh.
    auto_photos_only = (
        not no_mesh and mesh is None and config.mode != "rig"
        and not session.path(MERGED).exists() and not session.path(SCANS).exists()
    )  # fmt: skip
    no_mesh = no_mesh or auto_photos_only
    has_axes = all(r.get("axes_deg") for r in records)
    rig = load_rig(session.path("rig.toml")) if session.path("rig.toml").exists() else None
    if mode is None:
        mode = "rig" if has_axes and rig is not None and not no_mesh else "free"
    if mode == "rig" and (not has_axes or rig is None):
        raise ReconstructError(
            f"{session.path(SHOTS)}: rig mode needs every photo's axes_deg and the session's "
            "rig.toml (imported photos have neither: use --mode free)"
        )
    mesh_path = None
    if not no_mesh:
        from pathlib import Path

        if mesh is None:
            mesh_path = session.path(MERGED)
        else:  # a mesh of this session (relative) or any file (absolute)
            mesh_path = Path(mesh) if Path(mesh).is_absolute() else session.path(mesh)
        if not mesh_path.exists():
            raise ReconstructError(
                f"{mesh_path}: no mesh (run slf-reconstruct SESSION merge, or --photos-only "
                "for bundle adjustment without a mesh)"
            )
        inputs = inputs + [str(mesh_path)]
    settings = {
        "mode": mode,
        "mesh": None if mesh_path is None else str(mesh),
        "no_mesh": no_mesh,
        "max_features": max_features,
        "neighbours": neighbours,
        "remeasure": bool(remeasure),
        "contours": contours,
        "background_level": background_level,
    }
    if no_mesh:  # the photos-only tangencies' level (no change for sessions with a mesh)
        settings["outline_level"] = config.outline_level

    def body() -> StageOutput:
        started = time.perf_counter()
        timings = {}
        n = len(records)
        surface = None
        if mesh_path is not None:
            # Read before the minutes of feature matching, so a bad mesh fails at once.
            try:
                surface = MeshSurface(*read_mesh(mesh_path))
            except PlyError as exc:
                raise ReconstructError(str(exc)) from None
            except ValueError as exc:  # MeshSurface: nothing left once degenerate faces go
                raise ReconstructError(f"{mesh_path}: {exc}") from None
        features = []
        grey = np.zeros((n, intrinsics.height, intrinsics.width), np.float32)
        for k, record in enumerate(records):
            # A linear photo (raw shot) is tone-mapped to 8-bit sRGB grey (capture._hdr).
            try:
                image = read_photo8(session.path(record["image"]), cv2.IMREAD_GRAYSCALE)
            except ImageError as exc:
                raise ReconstructError(f"{exc}; {_RESTORE}") from None
            if image.shape != (intrinsics.height, intrinsics.width):
                raise ReconstructError(
                    f"{session.path(record['image'])}: expected {intrinsics.width}x"
                    f"{intrinsics.height} (the intrinsics), found {image.shape[1]}x{image.shape[0]}"
                )
            features.append(extract_features(image, max_features=max_features))
            grey[k] = image
            if progress is not None:
                progress(k + 1, n, f"features {k}")
        timings["features_s"] = round(time.perf_counter() - started, 1)
        priors = np.array([r["rig_from_cam_prior"] for r in records], dtype=float)
        axes = kinematics = None
        if mode == "rig":
            names = list(rig.axis_names())
            axes = np.array([[r["axes_deg"][a] for a in names] for r in records], dtype=float)
            kinematics = RigKinematics.from_config(rig.rig.kind, rig.kinematics)
        solved = solve_cameras(
            grey, features, priors, intrinsics, config, mode=mode, surface=surface, axes=axes,
            kinematics=kinematics, has_axes=has_axes, has_scans=session.path(SCANS).exists(),
            progress=progress, where=str(session.path(SHOTS)),
        )  # fmt: skip
        timings.update(solved.timings)
        if solved.mode == "photos-only":
            output = _photos_only_output(session, records, intrinsics, solved, timings, started)
            if auto_photos_only:
                output.summary["photos_only"] = "the session has no scans or mesh"
            return output
        result, model, tracks = solved.result, solved.model, solved.tracks
        document = {
            "schema": 1,
            "mode": mode,
            "intrinsics": intrinsics.to_json(),
            "world_from_rig": np.asarray(result.params_world_from_rig(model)).tolist()
            if mode == "rig"
            else None,
            "shots": [
                _shot_entry(r, k, result, **_sigmas(result, k)) for k, r in enumerate(records)
            ],
            "rounds": result.history,
        }
        weak = []
        if result.uncertainty is not None:
            u = result.uncertainty
            document["placement_turn_sigma"] = {
                "sigma_deg": [round(float(x), 5) for x in u.turn_sigma_deg],
                "axes_world": np.round(u.turn_axes_world, 4).tolist(),
                "noise_px": round(u.noise_px, 4),
            }
            weak = weak_turns(u)
            document["weakly_pinned"] = weak
        atomic_write_json(session.path(CAMERAS), document)
        ok = [k for k in range(n) if result.status[k] == "ok"]
        summary = {
            "photos": n,
            "registered": len(ok),
            "failed": [records[k]["image"] for k in range(n) if result.status[k] != "ok"],
            "mode": document["mode"],
            "tracks": int(tracks.num_tracks),
            "tracks_on_mesh": int(result.on_mesh.sum()),
            "placement_fitness": None
            if solved.placement_fitness is None
            else round(solved.placement_fitness, 3),
            "remeasured": solved.remeasured,
            "contours": solved.contours,
            "median_rms_px": round(float(np.nanmedian(result.rms_px[ok])), 4) if ok else None,
            "median_rotation_sigma_deg": _median_sigma(result, ok),
            "weakly_pinned": weak,
            **timings,
            "seconds": round(time.perf_counter() - started, 1),
        }
        return StageOutput(outputs=[CAMERAS], summary=summary)

    return run_stage(session, "cameras", settings, inputs, body, force=force, code_version=_code())


def _photo_mesh_floor(session: Session, floor: str) -> bool:
    """Whether the photo-mesh cuts at a platform: ``auto`` for a rig file of a turntable
    or gantry (its rig frame's z = 0 is the platform's top)."""
    if floor == "off" or not session.path("rig.toml").exists():
        return False
    from rigs import load_rig

    return load_rig(session.path("rig.toml")).rig.kind in ("turntable", "gantry")


def _refuse_foreign_merged(session: Session, stage: str, force: bool) -> None:
    """``merge`` and ``photo-mesh`` both write ``reconstruct/merged.ply``: neither
    replaces the other's without ``--force``."""
    writer = session.writer_of(MERGED)
    if writer is not None and writer != stage and not force:
        raise ReconstructError(
            f"{session.path(MERGED)}: written by the {writer} stage; {stage} would replace it "
            f"(rerun with --force to replace it, or run {writer} again to keep its geometry)"
        )


def run_photo_mesh(
    session: Session,
    config: PhotoMeshConfig | None = None,
    *,
    force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Geometry from the placed photos (``reconstruct._photo_mesh``); writes
    ``reconstruct/merged.ply`` (so basemesh, estimate and render run unchanged) and
    ``reconstruct/hull.ply``.

    Silhouettes over ``backdrop_level``, a visual hull carved coarse to fine
    (``hull_levels``, ``photo_voxel_mm``), then unless ``refine`` is off plane-sweep
    depth maps (``sweep_neighbours``, ``depth_step_mm``, ``max_depth_mm``, ``min_ncc``)
    fused by the scans' volumetric merge inside the hull. ``floor``: cut at the
    platform's top. ``heldout_every``: the photos the estimate holds out are left out
    (their shots are in the summary, and the estimate's report names any held-out
    photo the surface was made from). Refuses to replace a ``merged.ply`` the
    ``merge`` stage wrote unless ``force``.
    """
    import cv2

    from ._camera_file import heldout_positions, read_cameras
    from ._photo_mesh import PhotoMeshOptions, photo_mesh

    config = PhotoMeshConfig() if config is None else config
    if not session.path(CAMERAS).exists():
        raise ReconstructError(
            f"{session.path(CAMERAS)}: no cameras yet (run slf-reconstruct SESSION cameras "
            "first: photo-mesh needs the photos placed)"
        )
    _refuse_foreign_merged(session, "photo-mesh", force)
    cameras, images, shots, world_from_rig = read_cameras(session)
    # The estimate's held-out photos (the same positions among the placed photos) are
    # left out: a surface carved and swept from a photo would be scored against it.
    every = config.heldout_every
    held = heldout_positions(len(cameras), every)
    heldout_shots = [shots[k] for k in np.flatnonzero(held)]
    cameras = [c for c, h in zip(cameras, held, strict=True) if not h]
    images = [m for m, h in zip(images, held, strict=True) if not h]
    if len(cameras) < 3:
        n = len(heldout_shots)
        raise ReconstructError(
            f"{session.path(CAMERAS)}: {len(cameras)} placed photos"
            + (f" besides the {n} held out (--heldout-every {every})" if n else "")
            + ", photo-mesh needs at least 3 (see the cameras stage's failures there"
            + (", or --heldout-every 0 to use every photo)" if n else ")")
        )
    floor = _photo_mesh_floor(session, config.floor)
    settings = {**config.__dict__, "floor_used": floor}
    inputs = [CAMERAS] + list(images)

    def body() -> StageOutput:
        started = time.perf_counter()
        intrinsics = cameras[0][0]
        # The platform's top is the rig frame's z = 0: work there, and come back.
        rig = np.eye(4) if world_from_rig is None else np.asarray(world_from_rig, float)
        rig_from_cam = np.array([np.linalg.inv(rig) @ T for _, T in cameras])
        grey = []
        for rel in images:
            try:
                image = read_photo8(session.path(rel), cv2.IMREAD_GRAYSCALE)
            except ImageError as exc:
                raise ReconstructError(f"{exc}; {_RESTORE}") from None
            grey.append(image)
        options = PhotoMeshOptions(
            background_level=config.backdrop_level, voxel_m=config.photo_voxel_mm / 1000,
            hull_levels=config.hull_levels, floor_z=0.0 if floor else None,
            refine=config.refine, neighbours=config.sweep_neighbours,
            depth_step_m=config.depth_step_mm / 1000, max_depth_m=config.max_depth_mm / 1000,
            min_ncc=config.min_ncc, holes_pct=config.silhouette_holes_pct,
            smooth_px=config.silhouette_median_px, max_misses=config.hull_misses,
            tolerance_px=config.hull_tolerance_px, hull_weight=config.hull_weight,
            agree_m=config.depth_agree_mm / 1000, smooth_cells=config.depth_smooth_cells,
        )  # fmt: skip
        result = photo_mesh(np.array(grey), images, intrinsics, rig_from_cam, options, progress)
        from rigs import transform_points

        # As the scans' merge: the largest piece (carving leaves floaters where few
        # photos frame the box: 1,800 pieces on templeRing), small holes closed.
        vertices, faces, cleaned = clean_mesh(transform_points(rig, result.vertices), result.faces)
        hull_vertices = transform_points(rig, result.hull_vertices)
        atomic_write_files([
            (session.path(MERGED), encode_ply(
                vertices, faces=faces,
                comment="photo-mesh surface (geometry from photos), world frame, metres")),
            (session.path(HULL), encode_ply(
                hull_vertices, faces=result.hull_faces,
                comment="visual hull of the photos' silhouettes, world frame, metres")),
        ])  # fmt: skip
        summary = {
            "geometry_source": "photos" if config.refine else "photos (visual hull only)",
            "photos": len(images),
            # The shots the geometry never saw: the estimate's report checks its own
            # held-out photos against these.
            "heldout_shots": heldout_shots,
            "floor": floor,
            "hull_voxels": result.hull.num_occupied,
            "hull_faces": int(len(result.hull_faces)),
            "depth_samples": result.depth_samples,
            # With the hull as the fusion's prior, what no depth map saw is the hull's
            # surface, not a guess.
            (
                "hull_area_pct" if config.refine and config.hull_weight > 0 else "filled_area_pct"
            ): round(100 * result.filled_fraction, 2),
            "vertices": int(len(vertices)),
            "faces": int(len(faces)),
            "pieces_dropped": cleaned.get("components_removed"),
            **result.timings,
            "seconds": round(time.perf_counter() - started, 1),
        }
        return StageOutput(outputs=[MERGED, HULL], summary=summary)

    return run_stage(
        session, "photo-mesh", settings, inputs, body, force=force, code_version=_code()
    )
