"""Where to look from: photo poses, orbits, azimuth/elevation views, and the images and
video ``slf-render`` writes.

Pure helpers (poses, image sizes, the comparison sheet) are separate from
:func:`render_session`, the thin stage that reads a session and writes ``render/<run>/``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from capture import (
    Session,
    StageOutput,
    StageResult,
    atomic_write_bytes,
    atomic_write_json,
    code_version,
    read_json,
    run_stage,
)
from capture.layout import CAMERAS, GT_CAMERAS
from estimate import interior_mask, load_photo, psnr_db, scene_occluders, to_srgb8
from reconstruct import read_cameras
from rigs import CameraIntrinsics

from ._config import RenderConfig
from ._lod import LodOptions
from ._scene import RenderError, SlfScene

__all__ = [
    "look_at", "orbit_distance", "orbit_poses", "photos_up", "render_session", "resized",
    "run_render", "sheet",
]  # fmt: skip


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_from_cam (4, 4) of an OpenCV camera (x right, y down, z forward) at ``eye``
    looking at ``target`` with ``up`` pointing up in the image.

    Raises
    ------
    RenderError
        When the view direction is parallel to ``up``.
    """
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise RenderError("view: looking straight along the up axis; choose |elevation| < 90")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def view_pose(centre, up, azimuth_deg: float, elevation_deg: float, distance_m: float):
    """world_from_cam of a camera on a sphere around ``centre``: azimuth about ``up``
    from the frame's x axis (projected), elevation above the plane normal to ``up``."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - up * (ref @ up)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    direction = np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * up
    return look_at(np.asarray(centre) + distance_m * direction, centre, up)


def photos_up(poses_world_from_cam: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The up of a session without a rig file (imported photos): the axis of the photos'
    ring, the normal of the plane their centres lie nearest, pointing to the side the
    cameras look down from (and, for a ring level with the object, the photos' image
    up). World z when the centres span no ring (fewer than 3, in a line, or a sphere
    around the object, whose nearest plane says nothing).

    Parameters
    ----------
    poses_world_from_cam : (n, 4, 4) float64
    centre : (3,) float64, metres: the object's centre
    """
    z = np.array([0.0, 0.0, 1.0])
    poses = np.asarray(poses_world_from_cam, np.float64).reshape(-1, 4, 4)
    if len(poses) < 3:
        return z
    centres = poses[:, :3, 3]
    _, spread, axes = np.linalg.svd(centres - centres.mean(axis=0))
    if spread[1] < 1e-3 * spread[0] or spread[2] > 0.25 * spread[1]:
        return z
    normal = axes[2]
    offset = float(normal @ (centres.mean(axis=0) - np.asarray(centre, np.float64)))
    image_up = float(normal @ -poses[:, :3, 1].mean(axis=0))  # camera y points down
    side = offset / max(spread[0] / np.sqrt(len(poses)), 1e-12) + image_up
    return normal if side >= 0 else -normal


def orbit_distance(photo_distance_m: float, radius_m: float, intrinsics) -> float:
    """The orbit's distance: the photos' (``photo_distance_m``), or farther where the
    object's bounding sphere (``radius_m``) would not fit the frame from there. Photos
    taken close (templeRing's, the temple lying across the frame) would cut the object
    off once the orbit stands it upright."""
    half_fov = np.arctan(0.5 * min(intrinsics.width / intrinsics.fx,
                                   intrinsics.height / intrinsics.fy))  # fmt: skip
    return max(float(photo_distance_m), 1.05 * radius_m / np.sin(half_fov))


def orbit_poses(centre, up, frames: int, elevation_deg: float, distance_m: float) -> list:
    """``frames`` poses evenly around ``up`` at one elevation."""
    return [
        view_pose(centre, up, 360.0 * k / frames, elevation_deg, distance_m) for k in range(frames)
    ]


def resized(intrinsics: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    """The same camera at another image size (pixel centres at integers kept aligned)."""
    sx, sy = width / intrinsics.width, height / intrinsics.height
    return replace(
        intrinsics,
        width=int(width),
        height=int(height),
        fx=intrinsics.fx * sx,
        fy=intrinsics.fy * sy,
        cx=(intrinsics.cx + 0.5) * sx - 0.5,
        cy=(intrinsics.cy + 0.5) * sy - 0.5,
    )


def sheet(
    photo8: np.ndarray,
    render8: np.ndarray,
    mask: np.ndarray,
    gain: float = 4.0,
    labels: tuple[str, str, str] | None = None,
):
    """photo | render | difference (``gain`` times |render - photo| over ``mask``), 8-bit.

    ``labels``: a caption over each panel, and under the difference a scale bar from 0
    to 255 / ``gain`` levels of |render - photo|, so that the sheet reads on its own.
    """
    diff = np.abs(render8.astype(np.int16) - photo8.astype(np.int16)) * gain
    diff = np.where(mask[..., None], np.clip(diff, 0, 255), 0).astype(np.uint8)
    panels = [photo8, render8, diff]
    if labels is None:
        return np.concatenate(panels, axis=1)
    h, w = photo8.shape[:2]
    band = 22
    out = []
    for k, (panel, text) in enumerate(zip(panels, labels, strict=True)):
        top = np.full((band, w, 3), 32, np.uint8)
        cv2.putText(top, text, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (235, 235, 235), 1,
                    cv2.LINE_AA)  # fmt: skip
        bottom = np.full((band, w, 3), 32, np.uint8)
        if k == 2:  # the difference's scale: grey levels 0 .. 255/gain
            ramp = np.linspace(0, 255, w // 2).astype(np.uint8)
            bottom[6:16, 4 : 4 + len(ramp)] = ramp[None, :, None]
            scale = f"0 .. {255 / gain:.0f} levels"
            cv2.putText(bottom, scale, (w // 2 + 10, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                        (235, 235, 235), 1, cv2.LINE_AA)  # fmt: skip
        out.append(np.concatenate([top, panel, bottom], axis=0))
    return np.concatenate(out, axis=1)


def _png(rgb8: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RenderError("cannot encode a PNG")
    return data.tobytes()


def find_slf(session: Session, run: str | None) -> tuple[str, Path]:
    """The run folder name and its ``slf.npz``: ``run`` (a folder of ``estimate/``), or
    the newest one."""
    if run:
        path = session.path(f"estimate/{run}/slf.npz")
        if not path.is_file():
            known = sorted(p.parent.name for p in session.path("estimate").glob("*/slf.npz"))
            raise RenderError(f"{path}: not found (runs in this session: {known or 'none'})")
        return run, path
    found = sorted(session.path("estimate").glob("*/slf.npz"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise RenderError(
            f"{session.path('estimate')}: no estimate/<run>/slf.npz ({_estimate_hint(session)})"
        )
    return found[-1].parent.name, found[-1]


def _estimate_hint(session: Session) -> str:
    """Run the estimate, or first the step that makes what the estimate needs."""
    from capture.layout import CAMERAS, SUBDIV

    for rel in (SUBDIV, CAMERAS):
        if not session.path(rel).exists():
            return session.missing_hint(rel)
    return "run slf-estimate SESSION first"


def _report_of(session: Session, slf_path: Path) -> dict:
    """The run's report.json; an edited run (``edit.json``) has its source's."""
    folder = slf_path.parent
    rerun = f"slf-estimate {session.root} --force"
    if (folder / "report.json").is_file():
        return read_json(folder / "report.json", RenderError, rerun=rerun)
    if (folder / "edit.json").is_file():
        edit = read_json(folder / "edit.json", RenderError, rerun="slf-render SESSION edit --force")
        source = edit.get("source") if isinstance(edit, dict) else None
        path = session.path(f"estimate/{source}/report.json")
        if source and path.is_file():
            return read_json(path, RenderError, rerun=rerun)
    return {}


def run_render(
    session: Session,
    config: RenderConfig | None = None,
    *,
    force: bool = False,
    progress: Callable[[int, int, str], None] | None = None,
) -> StageResult:
    """The render stage: :func:`render_session` through the session's manifest, as
    ``render:<run>``. Skipped when the light field, its report, the cameras, the view
    spec and the code are those of the last run and its images are still there;
    ``force`` renders again. A video outside the session folder is written but not
    recorded as an output (a deleted one is not noticed)."""
    spec = RenderConfig() if config is None else config
    name, slf_path = find_slf(session, spec.slf)
    folder = slf_path.parent
    report = _report_of(session, slf_path)
    geometry = report.get("settings", {}).get("geometry", "reconstruct")
    inputs = [slf_path, GT_CAMERAS if geometry == "ground-truth" else CAMERAS]
    inputs += [folder / f for f in ("report.json", "edit.json") if (folder / f).is_file()]
    settings = {"run": name, **spec.manifest_settings()}

    def body() -> StageOutput:
        summary = render_session(session, replace(spec, slf=name), progress=progress)
        files = [e[key] for e in summary["images"] for key in ("file", "sheet") if key in e]
        files.append(f"render/{name}/render.json")
        if spec.video and Path(spec.video).resolve().is_relative_to(session.root.resolve()):
            files.append(Path(spec.video).resolve())
        psnr = {str(e["shot"]): e["psnr_db"] for e in summary["images"] if "psnr_db" in e}
        return StageOutput(files, {"run": name, "images": len(summary["images"]),
                                   "psnr_db": psnr, "video": spec.video})  # fmt: skip

    code = code_version("rigs", "capture", "reconstruct", "estimate", "render")
    return run_stage(session, f"render:{name}", settings, inputs, body, force=force,
                     code_version=code)  # fmt: skip


def render_session(
    session: Session,
    spec: RenderConfig,
    *,
    progress: Callable[[int, int, str], None] | None = None,
) -> dict:
    """Render ``spec`` from an estimate of ``session`` into ``render/<run>/``, outside
    the manifest (:func:`run_render` records it).

    Returns
    -------
    dict : the summary also written as ``render/<run>/render.json``: per image its file,
        pose source, pass 1, pass 2 and level-of-detail milliseconds, faces shown and
        drawn, and for photo poses the
        PSNR against the photo over its interior object pixels (8-bit sRGB, as the
        estimate's report)
    """
    name, slf_path = find_slf(session, spec.slf)
    report = _report_of(session, slf_path)
    geometry = report.get("settings", {}).get("geometry", "reconstruct")
    scene = SlfScene.load(slf_path)
    scene.occluders = scene_occluders(session, geometry, scene.vertices)
    cameras_rel = GT_CAMERAS if geometry == "ground-truth" else CAMERAS
    cameras, images, shots, world_from_rig = read_cameras(session, cameras_rel)
    out = f"render/{name}"
    centre, radius = scene.centre_and_radius()
    if world_from_rig is not None:
        up = world_from_rig[:3, 2]
    else:
        up = photos_up(np.array([w for _, w in cameras]), centre)
    distances = [np.linalg.norm(w[:3, 3] - centre) for _, w in cameras]
    default_distance = float(np.median(distances)) if distances else 4.0 * radius
    base_intrinsics = cameras[0][0] if cameras else None
    if base_intrinsics is None:
        raise RenderError(f"{session.path(cameras_rel)}: no usable camera to take intrinsics from")
    size = spec.size or (base_intrinsics.width, base_intrinsics.height)
    intrinsics = resized(base_intrinsics, *size)

    jobs = []  # (file stem, intrinsics, world_from_cam, photo index or None)
    shot_list = list(spec.cameras)
    if spec.heldout:
        shot_list += [v["shot"] for v in report.get("views", [])]
    for shot in dict.fromkeys(shot_list):
        if shot not in shots:
            raise RenderError(
                f"camera: shot {shot} is not a usable photo of {session.path(cameras_rel)} "
                f"(shots {min(shots)}..{max(shots)})"
            )
        k = shots.index(shot)
        cam = cameras[k][0] if spec.size is None else resized(cameras[k][0], *size)
        jobs.append((f"camera-{shot:04d}", cam, cameras[k][1], k if spec.size is None else None))
    for view in spec.views:
        az, el = view[0], view[1]
        dist = view[2] if len(view) > 2 else default_distance
        pose = view_pose(centre, up, az, el, dist)
        jobs.append((f"view-az{az:g}-el{el:g}-d{dist:g}", intrinsics, pose, None))
    distance = orbit_distance(default_distance, radius, intrinsics)
    orbit = orbit_poses(centre, up, spec.orbit, spec.elevation_deg, distance)
    for k, pose in enumerate(orbit):
        jobs.append((f"orbit-{k:04d}", intrinsics, pose, None))
    if not jobs:
        raise RenderError(
            "nothing to render: the report has no held-out views; ask for cameras, views or "
            "an orbit"
        )

    writer = None
    if spec.video:
        video_path = Path(spec.video)
        video_path.parent.mkdir(parents=True, exist_ok=True)
        writer = cv2.VideoWriter(
            str(video_path), cv2.VideoWriter_fourcc(*"mp4v"), float(spec.fps), tuple(size)
        )
        if not writer.isOpened():
            raise RenderError(f"{video_path}: OpenCV cannot open an mp4v video writer here")
    entries = []
    lod_options = None
    if spec.lod:
        # The silhouette's tolerance is 0.4 of the interior's (measured: LOD against
        # uniform at 0.5 px stays above 47 dB on the default object).
        lod_options = LodOptions(spec.lod_tolerance_px, 0.4 * spec.lod_tolerance_px)
    orbit_lod = None
    started = time.perf_counter()
    try:
        for n, (stem, cam, pose, photo_k) in enumerate(jobs):
            lod = None
            if lod_options is not None and stem.startswith("orbit-"):
                # One state over the orbit: splits and merges geomorph from frame to
                # frame. It starts settled at the first frame's view.
                if orbit_lod is None:
                    orbit_lod = scene.lod_state(lod_options)
                    for _ in range(lod_options.geomorph_frames):
                        orbit_lod.update(cam, pose)
                lod = orbit_lod
            elif lod_options is not None and photo_k is None and stem.startswith("view-"):
                # A still: settled at once. Photo poses stay on the uniform mesh, so
                # their PSNR is the report's.
                lod = scene.lod_state(replace(lod_options, geomorph_frames=0))
            frame = scene.render(cam, pose, lod)
            render8 = to_srgb8(frame.linear)
            entry = {
                "file": f"{out}/{stem}.png",
                "pass1_ms": round(1000 * frame.pass1_s, 1),
                "pass2_ms": round(1000 * frame.pass2_s, 1),
                "lod_ms": round(1000 * frame.lod_s, 1),
                "faces_shown": frame.faces_shown,
                "faces_drawn": frame.faces_drawn,
                "object_pixels": int(frame.object_mask.sum()),
            }
            image = render8
            if photo_k is not None:
                photo8 = to_srgb8(load_photo(session.path(images[photo_k]), cam))
                mask = interior_mask(frame.object_mask)
                psnr, rms = psnr_db(render8, photo8, mask)
                entry.update(
                    shot=shots[photo_k],
                    photo=images[photo_k],
                    psnr_db=round(psnr, 3),
                    rms=round(rms, 3),
                    pixels=int(mask.sum()),
                    sheet=f"{out}/{stem}-sheet.png",
                )
                labels = (
                    f"photo, shot {shots[photo_k]}",
                    f"render, {name}",
                    f"|render - photo| x4: {psnr:.2f} dB over {int(mask.sum())} px",
                )
                image_sheet = sheet(photo8, render8, mask, labels=labels)
                atomic_write_bytes(session.path(entry["sheet"]), _png(image_sheet))
            atomic_write_bytes(session.path(entry["file"]), _png(image))
            if writer is not None and stem.startswith("orbit-"):
                writer.write(cv2.cvtColor(render8, cv2.COLOR_RGB2BGR))
            entries.append(entry)
            if progress is not None:
                progress(n + 1, len(jobs), f"render {stem}")
    finally:
        if writer is not None:
            writer.release()
    summary = {
        "schema": 1,
        "run": name,
        "slf": str(slf_path.relative_to(session.root)),
        "method": scene.field.method,
        "faces": int(len(scene.faces[-1])),
        "lod": None
        if lod_options is None
        else {
            "tolerance_px": lod_options.tolerance_px,
            "silhouette_tolerance_px": lod_options.silhouette_tolerance_px,
            "geomorph_frames": lod_options.geomorph_frames,
        },
        "size": list(size),
        "images": entries,
        "video": spec.video,
        "seconds": round(time.perf_counter() - started, 2),
    }
    atomic_write_json(session.path(f"{out}/render.json"), summary)
    return summary
