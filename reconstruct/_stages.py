"""The geometry stages: ``register``, ``merge`` and ``basemesh`` (``cameras`` follows)."""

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
    atomic_write_json,
    read_jsonl,
    run_stage,
)
from capture import code_version as _code_version
from rigs._ply import encode_ply

from ._errors import ReconstructError
from ._merge import merge_scans
from ._mesh import base_mesh_quality, build_base_mesh, clean_mesh, encode_subdivision_npz
from ._register import RegistrationOptions, register_scans
from ._scans import load_scans

__all__ = ["BASE", "MERGED", "REGISTRATION", "SUBDIV", "run_basemesh", "run_merge", "run_register"]

REGISTRATION = "reconstruct/registration.json"
MERGED = "reconstruct/merged.ply"
BASE = "reconstruct/base.ply"
SUBDIV = "reconstruct/subdiv.npz"
SCANS = "capture/scans.jsonl"

Progress = Callable[[int, int, str], None]


def _code() -> str:
    return _code_version("rigs", "capture", "reconstruct")


def _scan_inputs(session: Session) -> list[str]:
    if not session.path(SCANS).exists():
        raise ReconstructError(
            f"{session.path(SCANS)}: no range scans (run slf-capture, or import them with "
            "slf-capture SESSION import-scans)"
        )
    records, _ = read_jsonl(session.path(SCANS))
    return [SCANS] + [r["file"] for r in records]


def run_register(
    session: Session,
    *,
    anchor: str | None = None,
    force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Register the session's range scans; writes ``reconstruct/registration.json``.

    Parameters
    ----------
    anchor : str, optional
        File (or its name, ``000.ply``) of the scan that keeps its prior pose; default
        the first scan.
    """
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
                raise ReconstructError(
                    f"--anchor: expected one of {', '.join(names)}, found {anchor!r}"
                )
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
        ok = [r for r in results if r.status == "ok"]
        summary = {
            "scans": len(results),
            "registered": len(ok),
            "failed": [r.name for r in results if r.status != "ok"],
            "median_inlier_rmse_mm": round(
                1000 * float(np.median([r.inlier_rmse_m for r in ok])), 4
            ),
            "seconds": round(time.perf_counter() - started, 1),
        }
        return StageOutput(outputs=[REGISTRATION], summary=summary)

    return run_stage(session, "register", config, inputs, body, force=force, code_version=_code())


def run_merge(
    session: Session,
    *,
    voxel_m: float | None = None,
    force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Merge the registered scans volumetrically; writes ``reconstruct/merged.ply``."""
    if not session.path(REGISTRATION).exists():
        raise ReconstructError(
            f"{session.path(REGISTRATION)}: not registered yet (run slf-reconstruct SESSION "
            "register)"
        )
    inputs = _scan_inputs(session) + [REGISTRATION]
    config = {"voxel_m": voxel_m}

    def body() -> StageOutput:
        started = time.perf_counter()
        registration = json.loads(session.path(REGISTRATION).read_text())
        poses = {e["file"]: e for e in registration["scans"]}
        scans, transforms, left_out = [], [], []
        for scan in load_scans(session):
            entry = poses.get(scan.name)
            if entry is None or entry["status"] != "ok":
                left_out.append(scan.name)  # never merged at a wrong pose
                continue
            scans.append(scan)
            transforms.append(np.array(entry["world_from_scan"], dtype=float))
        if not scans:
            raise ReconstructError(f"{session.path(REGISTRATION)}: no registered scan to merge")
        merged = merge_scans(scans, transforms, voxel_m=voxel_m, progress=progress)
        vertices, faces, report = clean_mesh(merged.vertices, merged.faces)
        atomic_write_bytes(
            session.path(MERGED),
            encode_ply(vertices, faces=faces, comment="merged surface, world frame, metres"),
        )
        summary = {
            "scans_merged": len(scans),
            "scans_left_out": left_out,
            "voxel_mm": round(1000 * merged.voxel_m, 4),
            "voxels_observed": merged.num_voxels_observed,
            "vertices": int(len(vertices)),
            "faces": int(len(faces)),
            **report,
            "seconds": round(time.perf_counter() - started, 1),
        }
        return StageOutput(outputs=[MERGED], summary=summary)

    return run_stage(session, "merge", config, inputs, body, force=force, code_version=_code())


def run_basemesh(
    session: Session,
    *,
    base_faces: int = 1000,
    levels: int = 4,
    force: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Base mesh K0 and its snapped subdivision levels; writes ``reconstruct/base.ply``
    and ``reconstruct/subdiv.npz``.

    Parameters
    ----------
    base_faces : int
        Target face count of K0 (quadric decimation, topology preserved).
    levels : int
        r, levels of 4-to-1 subdivision snapped onto the merged surface.
    """
    from rigs._ply import PlyError, read_ply

    if not session.path(MERGED).exists():
        raise ReconstructError(
            f"{session.path(MERGED)}: no merged mesh yet (run slf-reconstruct SESSION merge)"
        )
    config = {"base_faces": int(base_faces), "levels": int(levels)}

    def body() -> StageOutput:
        started = time.perf_counter()
        try:
            merged = read_ply(session.path(MERGED))
        except PlyError as exc:
            raise ReconstructError(str(exc)) from None
        if merged.faces is None or len(merged.faces) == 0:
            raise ReconstructError(f"{session.path(MERGED)}: expected a mesh, found no faces")
        faces = np.asarray(merged.faces, np.int64)
        if progress is not None:
            progress(0, 3, "step: decimate and subdivide")
        mesh = build_base_mesh(merged.vertices, faces, base_faces=base_faces, levels=levels)
        if progress is not None:
            progress(2, 3, "step: measure against the merged mesh")
        quality = base_mesh_quality(mesh, merged.vertices, faces)
        atomic_write_bytes(
            session.path(BASE),
            encode_ply(
                mesh.vertices[0], faces=mesh.faces[0], comment="base mesh K0, world frame, metres"
            ),
        )
        atomic_write_bytes(session.path(SUBDIV), encode_subdivision_npz(mesh))
        if progress is not None:
            progress(3, 3, "step: written")
        summary = {
            "base_faces": int(len(mesh.faces[0])),
            "levels": int(levels),
            "finest_faces": int(len(mesh.faces[-1])),
            "snapped_by_ray": mesh.snapped_by_ray,
            "snapped_by_closest": mesh.snapped_by_closest,
            **quality,
            "seconds": round(time.perf_counter() - started, 1),
        }
        return StageOutput(outputs=[BASE, SUBDIV], summary=summary)

    return run_stage(session, "basemesh", config, [MERGED], body, force=force, code_version=_code())
