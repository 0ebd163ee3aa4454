"""The capture stage: move, settle, shoot, scan; every shot written safely and recorded.

Order of writes for every shot: the image file is complete on disk (temp file, fsync,
rename; never over an existing file) before its line is appended to ``shots.jsonl``
(append, fsync). A shot therefore counts only once both exist, and a crash can leave at
worst an unrecorded image, which ``--resume`` removes and retakes.
"""

from __future__ import annotations

import functools
import math
import shutil
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

from rigs import PlyError, RigConfig, RigDevices, RigError, encode_ply, open_rig

from . import _hdr
from ._atomic import (
    append_jsonl,
    atomic_write_bytes,
    atomic_write_json,
    read_json,
    read_jsonl,
    sha256_bytes,
    sha256_file,
    write_new_bytes,
)
from ._checks import ShotChecks, checks_summary
from ._config import CaptureConfig
from ._contact import contact_sheet
from ._errors import CaptureError
from ._plan import CapturePlan, PlannedShot, plan_capture
from ._session import Session, StageOutput, StageResult, run_stage, stage_status
from .layout import CONTACT_SHEET, INTRINSICS, PLAN, SCANS, SHOTS

__all__ = ["CaptureConfig", "CapturePaused", "CaptureStopped", "Progress", "run_capture"]

Progress = Callable[[int, int, str], None]

POLL_S = 0.02


class CaptureStopped(KeyboardInterrupt):
    """The operator asked the run to stop; it did, cleanly, after a complete shot."""


class CapturePaused(CaptureError):
    """A device fault or an out-of-band reading paused the run; ``--resume`` continues."""


def _utc() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _matrix(m: np.ndarray) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(m)]


def _wait_settled(devices: RigDevices, names: list[str], timeout_s: float) -> None:
    clock = devices.clock
    deadline = clock.now() + timeout_s
    axes = devices.axes
    while True:
        pending = [n for n in names if not axes[n].is_settled()]
        if not pending:
            return
        if clock.now() > deadline:
            raise RigError(f"axis '{pending[0]}' did not settle within {timeout_s:.0f} s")
        # Simulated axes know when they will settle; hardware is polled.
        waits = [axes[n].time_to_settle() for n in pending if hasattr(axes[n], "time_to_settle")]
        clock.sleep(max(min(waits), 1e-6) if len(waits) == len(pending) else POLL_S)


def _check_health(devices: RigDevices, safety) -> None:
    """Raise RigError for a device error, or a temperature or voltage out of band."""
    for reading in devices.health():
        if reading.error:
            raise RigError(f"{reading.device}: {reading.error}")
        if reading.temperature_c is not None and reading.temperature_c > safety.max_temperature_c:
            raise RigError(
                f"{reading.device}: temperature {reading.temperature_c:.0f} C is above "
                f"safety.max_temperature_c = {safety.max_temperature_c:.0f} C; let it cool"
            )
        if reading.voltage_v is not None and not (
            safety.min_voltage_v <= reading.voltage_v <= safety.max_voltage_v
        ):
            raise RigError(
                f"{reading.device}: supply voltage {reading.voltage_v:.1f} V is outside "
                f"[{safety.min_voltage_v}, {safety.max_voltage_v}] V (safety.*_voltage_v)"
            )


def _read_records(path: Path) -> list[dict]:
    """The records of a JSONL file; a damaged line inside it is a CaptureError naming the
    file and line (a torn last line, a crash's leftover, is ignored)."""
    try:
        return read_jsonl(path)[0]
    except ValueError as exc:  # a damaged line with records after it
        raise CaptureError(f"{exc}; restore the file from a backup") from None


def _verified_records(session: Session, jsonl: str, key: str) -> dict[int, dict]:
    """Records already in a JSONL file whose files exist with the recorded hash."""
    path = session.path(jsonl)
    if not path.exists():
        return {}
    records = _read_records(path)
    done: dict[int, dict] = {}
    for record in records:
        index = int(record["index"])
        if index in done:
            raise CaptureError(f"{path}: index {index} is recorded twice")
        file = session.path(record[key])
        if not file.exists() or sha256_file(file) != record["sha256"]:
            raise CaptureError(
                f"{path}: index {index}: {record[key]} is missing or differs from its recorded "
                f"hash {record['sha256'][:19]}...; the captured file was changed after capture. "
                "Restore it from a backup, or start a new session folder"
            )
        done[index] = record
    return done


def _remove_unrecorded(folder: Path, recorded: set[str], session: Session) -> int:
    """Delete files a crash left without a record (they are not captured data yet)."""
    removed = 0
    if not folder.exists():
        return 0
    for path in folder.iterdir():
        if path.is_file() and session.rel(path) not in recorded:
            path.unlink()
            removed += 1
    return removed


def _encode_png(image_rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image_rgb[:, :, ::-1]))
    if not ok:
        raise CaptureError("PNG encoding failed")
    return data.tobytes()


def _take_shots(
    session: Session,
    rig: RigConfig,
    devices: RigDevices,
    plan: CapturePlan,
    done: dict[int, dict],
    options: CaptureConfig,
    rig_started: float,
    progress: Progress | None,
) -> dict[int, dict]:
    names = list(plan.shots[0].axes_deg)
    nominal = devices.kinematics
    records = dict(done)
    total = len(plan.shots)
    checks = None  # [checks]: sharpness and repeated pose (capture/_checks.py)
    if rig.checks is not None:
        settle = functools.partial(_wait_settled, devices, timeout_s=rig.safety.settle_timeout_s)
        checks = ShotChecks(
            session, rig, devices, plan, records, settle, accept=options.accept_checks
        )
    bracket = rig.camera.bracket
    _hdr.rig_response(rig)  # a bad response file fails before anything moves
    for shot in plan.shots:
        if shot.index in records:
            continue
        if options.should_stop is not None and options.should_stop():
            raise CaptureStopped(f"stopped after {len(records)} of {total} shots")
        if checks is not None:
            checks.before_shot(records)
        try:
            _check_health(devices, rig.safety)
            devices.begin_shot(shot.index, records)
            devices.move_together({n: math.radians(shot.axes_deg[n]) for n in names})
            _wait_settled(devices, names, rig.safety.settle_timeout_s)
            read_deg = {n: math.degrees(devices.axes[n].position()) for n in names}
            if bracket is None:
                image, metadata = devices.camera.capture()
                original = _hdr.take_original(devices.camera)
            else:  # every exposure of the bracket; the locked one is the shot's image
                exposures = _hdr.take_bracket(devices.camera, bracket)
                image, metadata = exposures.locked
                original = exposures.originals.get(0.0)
        except RigError as exc:
            raise CapturePaused(
                f"capture paused at shot {shot.index} ({len(records)} of {total} shots "
                f"recorded): {exc}. Nothing captured is lost; fix the cause, then continue "
                f"with: slf-capture {session.root} --rig {rig.source} --resume"
            ) from exc
        original = _hdr.store_original(session, f"{shot.index:04d}", original)  # RAW, JPEG
        rel = f"capture/images/{shot.index:04d}.png"
        data = _hdr.encode_shot_png(image, metadata)  # 8-bit as before; linear16 tagged
        checked = {} if checks is None else checks.check_shot(shot, image, metadata, data, records)
        write_new_bytes(session.path(rel), data)
        record = {
            "index": shot.index,
            "image": rel,
            "sha256": sha256_bytes(data),
            "axes_deg": {n: round(v, 6) for n, v in read_deg.items()},
            "rig_from_cam_prior": _matrix(nominal.rig_from_cam(*[read_deg[n] for n in names])),
            "camera": metadata,
            "time_utc": _utc(),
            "rig_time_s": round(devices.clock.now() - rig_started, 3),
            **checked,
            **original,
        }
        if bracket is not None:  # the other exposures and the merge, before the record
            record.update(_hdr.write_bracket(session, shot.index, exposures, rig, rel))
        append_jsonl(session.path(SHOTS), record)
        records[shot.index] = record
        if checks is not None:
            checks.after_shot(records)
        if progress is not None:
            progress(len(records), total, f"shot {shot.index}")
    return records


def _take_scans(
    session: Session,
    devices: RigDevices,
    done: dict[int, dict],
    options: CaptureConfig,
    progress: Progress | None,
) -> dict[int, dict]:
    records = dict(done)
    scanner = devices.scanner
    for index in range(scanner.num_views):
        if index in records:
            continue
        if options.should_stop is not None and options.should_stop():
            raise CaptureStopped(f"stopped after {len(records)} of {scanner.num_views} scans")
        scan = scanner.scan(index)
        rel = f"capture/scans/{index:03d}.ply"
        try:
            data = encode_ply(
                scan.points_scan,
                grid_index=scan.grid_index,
                grid_shape=scan.grid_shape,
                comment="slf range scan, scanner frame (looks down +z), metres",
            )
        except PlyError as exc:
            # A scanner marks what it did not see with -1 in its grid, never with NaN.
            raise CaptureError(
                f"{session.path(rel)}: scan {index} from the scanner: {exc}; nothing was "
                "written for it (the scans before it are kept)"
            ) from None
        write_new_bytes(session.path(rel), data)
        record = {
            "index": index,
            "file": rel,
            "sha256": sha256_bytes(data),
            "world_from_scan_prior": _matrix(scan.world_from_scan_prior),
            "grid": list(scan.grid_shape),
            "num_points": int(len(scan.points_scan)),
            "sensor": {"model": "perspective", "position_scan": [0.0, 0.0, 0.0]},
            "time_utc": _utc(),
        }
        append_jsonl(session.path(SCANS), record)
        records[index] = record
        if progress is not None:
            progress(len(records), scanner.num_views, f"scan {index}")
    return records


def _write_ground_truth(
    session: Session,
    rig: RigConfig,
    devices: RigDevices,
    shots: dict[int, dict],
    scans: dict[int, dict],
) -> list[str]:
    gt = devices.ground_truth
    world, truth = gt.world, gt.truth
    names = list(rig.axis_names())
    cameras = {
        "schema": 1,
        "intrinsics": devices.intrinsics.to_json(),
        "world_from_rig": _matrix(truth.world_from_rig),
        "shots": [
            {
                "index": i,
                "image": shots[i]["image"],
                "world_from_cam": _matrix(
                    gt.world_from_cam(
                        *[shots[i]["axes_deg"][n] for n in names], slip_deg=gt.slip_deg(i)
                    )
                ),
            }
            for i in sorted(shots)
        ],
    }
    scan_truth = {
        "schema": 1,
        "scans": [
            {"file": scans[i]["file"], "world_from_scan": _matrix(truth.world_from_scan[i])}
            for i in sorted(scans)
        ],
    }
    k = truth.kinematics
    sim = rig.sim
    description = {
        "schema": 1,
        "rig": rig.rig.name,
        "seed": sim.seed,
        "object": sim.object,
        "object_size_m": sim.object_size_m,
        "material": {
            "albedo": sim.material.albedo,
            "specular": sim.material.specular,
            "roughness": sim.material.roughness,
        },
        "lights": [
            {"position_m": list(li.position_m), "color": list(li.color)} for li in sim.lights
        ],
        "ambient": sim.ambient,
        "platform_radius_m": sim.platform_radius_m if sim.platform else None,
        "world_from_rig": _matrix(truth.world_from_rig),
        "true_kinematics": {
            "arm_length_m": k.arm_length_m,
            "center_height_m": k.center_height_m,
            "azimuth_offset_deg": math.degrees(k.azimuth_offset_rad),
            "elevation_offset_deg": math.degrees(k.elevation_offset_rad),
            "ideal_cam_from_cam": _matrix(k.ideal_cam_from_cam),
        },
    }
    vertices, faces, normals = world.object_mesh
    written = ["ground_truth/cameras.json", "ground_truth/scans.json", "ground_truth/world.json"]
    atomic_write_json(session.path(written[0]), cameras)
    atomic_write_json(session.path(written[1]), scan_truth)
    atomic_write_json(session.path(written[2]), description)
    atomic_write_bytes(
        session.path("ground_truth/mesh.ply"),
        encode_ply(
            vertices, faces=faces, normals=normals, double=True, comment="object, world frame"
        ),
    )
    written.append("ground_truth/mesh.ply")
    if world.platform_mesh is not None:
        pv, pf = world.platform_mesh
        atomic_write_bytes(
            session.path("ground_truth/platform.ply"),
            encode_ply(pv, faces=pf, double=True, comment="platform, world frame"),
        )
        written.append("ground_truth/platform.ply")
    return written


def _supersede(session: Session) -> str | None:
    """Move an earlier capture aside (nothing captured is ever deleted)."""
    moved = [p for p in ("capture", "ground_truth") if session.path(p).exists()]
    if not moved:
        return None
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    target = session.path(f"superseded/{stamp}")
    target.mkdir(parents=True, exist_ok=False)
    for name in moved:
        shutil.move(str(session.path(name)), str(target / name))
    return session.rel(target)


def _freeze_rig(session: Session, rig: RigConfig) -> None:
    frozen = session.path("rig.toml")
    text = Path(rig.source).read_bytes()
    if frozen.exists():
        if frozen.read_bytes() == text:
            return
        if session.path(SHOTS).exists() or session.path(SCANS).exists():
            raise CaptureError(
                f"{frozen}: this session was captured with a different rig file than "
                f"{rig.source}; use a new session folder, or --force to supersede the old "
                "capture (it is moved to superseded/, not deleted)"
            )
    atomic_write_bytes(frozen, text)
    session.set_rig(rig.rig.name, rig.sha256)


def run_capture(
    session_root: str | Path,
    rig: RigConfig,
    options: CaptureConfig | None = None,
    *,
    progress: Progress | None = None,
    open_devices: Callable[[RigConfig, CaptureConfig], RigDevices] | None = None,
) -> StageResult:
    """Plan and run a capture into a session folder (the ``capture`` stage).

    Parameters
    ----------
    session_root : path
        Session folder; created when missing.
    rig : RigConfig
        Validated rig file (``rigs.load_rig``).
    options : CaptureConfig
    progress : callable(done, total, message), optional
    open_devices : callable(rig, options) -> RigDevices, optional
        Opens the rig (default ``rigs.open_rig``); tests pass devices they inspect.

    Returns
    -------
    StageResult
        ``skipped`` when the session already holds this capture, complete.

    Raises
    ------
    CaptureError
        Partial capture without ``--resume``, a different rig, a failed axis, ...
    """
    options = CaptureConfig() if options is None else options
    session = Session.open(session_root, create=True)
    superseded = None
    if options.force:
        with session.lock():
            superseded = _supersede(session)
    _freeze_rig(session, rig)
    config = {
        "rig_sha256": rig.sha256,
        "num_shots": options.num_shots,
        "scans": options.scans and rig.scanner is not None,
    }

    previous = session.stage_record("capture")
    if not options.force and previous is not None and previous.get("status") == "ok":
        current, reason = stage_status(session, "capture", config, ["rig.toml"], code_version=None)
        if not current:
            raise CaptureError(
                f"{session.root}: holds a finished capture that does not match this run "
                f"({reason}); captured data is never overwritten: use a new session folder, "
                "or --force to retake it (the old capture is moved to superseded/, not deleted)"
            )

    def body() -> StageOutput:
        started = time.perf_counter()
        shots_path = session.path(SHOTS)
        for jsonl in (SHOTS, SCANS):
            if session.path(jsonl).exists():
                records = _read_records(session.path(jsonl))
                if any("source" in r or "source_name" in r for r in records):
                    raise CaptureError(
                        f"{session.path(jsonl)}: holds imported data; a capture cannot be "
                        "added to an import session: use a new session folder"
                    )
        if shots_path.exists() and not options.resume:
            records = _read_records(shots_path)
            raise CaptureError(
                f"{session.root}: holds a partial capture ({len(records)} shots recorded in "
                f"{SHOTS}); continue it with --resume, or use --force to start over (the "
                "partial capture is moved to superseded/, not deleted)"
            )
        plan = plan_capture(rig, num_shots=options.num_shots)
        plan_json = plan.to_json()
        plan_path = session.path(PLAN)
        if plan_path.exists():
            try:
                old = read_json(plan_path, CaptureError)
            except CaptureError as exc:
                raise CaptureError(
                    f"{exc}; restore it from a backup, or start over with --force (the partial "
                    "capture is moved to superseded/, not deleted)"
                ) from None
            if old.get("shots") != plan_json["shots"]:
                raise CaptureError(
                    f"{plan_path}: the capture being resumed was planned differently "
                    "(another --shots?); resume with the same options, or use a new session"
                )
        else:
            atomic_write_json(plan_path, plan_json)
        if not session.path(INTRINSICS).exists():
            # A calibration made in this session (calibrate-intrinsics) is kept as it is.
            atomic_write_json(
                session.path(INTRINSICS),
                {"schema": 1, "source": rig.source, "intrinsics": rig.intrinsics().to_json()},
            )
        devices = (open_devices or _open)(rig, options)
        rig_started = devices.clock.now()
        try:
            done = _verified_records(session, SHOTS, "image")
            for record in done.values():
                _hdr.verify_bracket(session, record, session.path(SHOTS))
            kept = {f for r in done.values() for f in [r["image"], *_hdr.bracket_files(r)]}
            _remove_unrecorded(session.path("capture/images"), kept, session)
            _remove_unrecorded(session.path("capture/originals"), kept, session)
            devices.camera.configure()
            shots = _take_shots(session, rig, devices, plan, done, options, rig_started, progress)
            scans: dict[int, dict] = {}
            if config["scans"]:
                done_scans = _verified_records(session, SCANS, "file")
                _remove_unrecorded(
                    session.path("capture/scans"), {r["file"] for r in done_scans.values()}, session
                )
                scans = _take_scans(session, devices, done_scans, options, progress)
        finally:
            devices.close()
        outputs = [PLAN, INTRINSICS, SHOTS]
        outputs += [
            f for i in sorted(shots) for f in [shots[i]["image"], *_hdr.bracket_files(shots[i])]
        ]
        if scans:
            outputs += [SCANS] + [scans[i]["file"] for i in sorted(scans)]
        if devices.ground_truth is not None:
            outputs += _write_ground_truth(session, rig, devices, shots, scans)
        photos = [
            _hdr.read_photo8(session.path(shots[i]["image"]))[:, :, ::-1] for i in sorted(shots)
        ]
        atomic_write_bytes(
            session.path(CONTACT_SHEET),
            _encode_png(contact_sheet(photos, [str(i) for i in sorted(shots)])),
        )
        outputs.append(CONTACT_SHEET)
        summary = {
            "num_shots": len(shots),
            "num_scans": len(scans),
            "rig_motion_s_planned": round(plan.motion_s, 1),
            "rig_time_s": round(devices.clock.now() - rig_started, 1),
            "resumed_shots": len(done),
            "comm_retries": devices.comm_retries(),
            "seconds": round(time.perf_counter() - started, 2),
            "superseded": superseded,
        }
        if rig.checks is not None:
            summary.update(checks_summary(session))
        return StageOutput(outputs=outputs, summary=summary)

    try:
        return run_stage(
            session,
            "capture",
            config,
            ["rig.toml"],
            body,
            force=options.force,
            code_version=None,  # a capture is data: never redone because the code changed
        )
    except RigError as exc:
        raise CaptureError(str(exc)) from exc


def _open(rig: RigConfig, options: CaptureConfig) -> RigDevices:
    return open_rig(rig, real_time=options.real_time)


def plan_only(rig: RigConfig, *, num_shots: int | None = None) -> CapturePlan:
    """The plan, checked against every axis limit, without moving anything."""
    plan = plan_capture(rig, num_shots=num_shots)
    for shot in plan.shots:
        _check_limits(rig, shot)
    return plan


def _check_limits(rig: RigConfig, shot: PlannedShot) -> None:
    for name, value in shot.axes_deg.items():
        axis = rig.axes[name]
        if not axis.min_deg - 1e-9 <= value <= axis.max_deg + 1e-9:
            raise CaptureError(
                f"{rig.source}: shot {shot.index}: axis '{name}' target {value:.3f} deg is "
                f"outside [{axis.min_deg}, {axis.max_deg}]"
            )
