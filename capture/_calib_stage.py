"""Calibration stages: camera intrinsics from ChArUco photos, and the gantry's hand-eye.

``calibrate-intrinsics`` reads board photos from a folder and writes
``capture/calib/intrinsics.json``; ``calibrate-hand-eye`` reads a session's shots of a
board standing on the platform (their axis readings and photos) and writes
``capture/calib/hand_eye.json``. Both are stages: unchanged inputs are skipped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rigs import CameraIntrinsics, ImageError, RigKinematics, load_rig, read_image

from ._atomic import atomic_write_json, sha256_file
from ._calib import (
    board_pose,
    calibrate_hand_eye,
    calibrate_intrinsics,
    charuco_board,
    rig_from_arm,
)
from ._config import HandEyeConfig, IntrinsicsConfig
from ._errors import CaptureError
from ._session import Session, StageOutput, StageResult, code_version, read_records, run_stage
from .layout import HAND_EYE, INTRINSICS, SHOTS

__all__ = ["BoardSpec", "run_calibrate_hand_eye", "run_calibrate_intrinsics"]


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``SXxSY:SQUARE_M:MARKER_M[:DICT]``, e.g. ``10x7:0.02:0.015``."""

    squares_x: int = 10
    squares_y: int = 7
    square_m: float = 0.02
    marker_m: float = 0.015
    dictionary: str = "DICT_5X5_100"

    @classmethod
    def parse(cls, text: str) -> BoardSpec:
        try:
            parts = text.split(":")
            sx, sy = (int(v) for v in parts[0].lower().split("x"))
            spec = cls(sx, sy, float(parts[1]), float(parts[2]), *(parts[3:4] or []))
        except (ValueError, IndexError):
            raise CaptureError(
                f"board: expected SXxSY:SQUARE_M:MARKER_M[:DICT] (e.g. 10x7:0.02:0.015), "
                f"found {text!r}"
            ) from None
        if not hasattr(cv2.aruco, spec.dictionary):
            raise CaptureError(f"board: unknown ArUco dictionary {spec.dictionary!r}")
        if not 0 < spec.marker_m < spec.square_m:
            raise CaptureError(
                f"board: expected 0 < marker ({spec.marker_m}) < square ({spec.square_m})"
            )
        return spec

    def board(self):
        return charuco_board(
            self.squares_x,
            self.squares_y,
            self.square_m,
            self.marker_m,
            getattr(cv2.aruco, self.dictionary),
        )

    def to_json(self) -> dict:
        return dict(self.__dict__)


def _read_rgb(path: Path) -> np.ndarray:
    try:
        image = read_image(path, cv2.IMREAD_COLOR)
    except ImageError as exc:
        raise CaptureError(str(exc)) from None
    return image[:, :, ::-1]


def run_calibrate_intrinsics(
    session_root: str | Path, config: IntrinsicsConfig, *, force: bool = False
) -> StageResult:
    """Calibrate the camera from the ChArUco photos (PNG or JPEG) in ``config.images``."""
    session = Session.open(session_root, create=True)
    board = BoardSpec.parse(config.board)
    folder = Path(config.images)
    paths = sorted(p for p in folder.glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not paths:
        raise CaptureError(f"{folder}: no PNG or JPEG board photos found")
    settings = {
        "board": board.to_json(),
        "images": {p.name: sha256_file(p) for p in paths},
    }

    def body() -> StageOutput:
        result = calibrate_intrinsics(
            [_read_rgb(p) for p in paths], board.board(), image_names=[p.name for p in paths]
        )
        atomic_write_json(
            session.path(INTRINSICS),
            {
                "schema": 1,
                "source": f"ChArUco calibration of {folder}",
                "intrinsics": result.intrinsics.to_json(),
                "rms_px": result.rms_px,
                "per_view_rms_px": result.per_view_rms_px,
                "rejected": result.rejected,
                "board": board.to_json(),
            },
        )
        summary = {
            "rms_px": round(result.rms_px, 4),
            "views_used": len(result.used),
            "views_rejected": len(result.rejected),
            "fx": round(result.intrinsics.fx, 3),
            "fy": round(result.intrinsics.fy, 3),
        }
        return StageOutput(outputs=[INTRINSICS], summary=summary)

    return run_stage(
        session,
        "calibrate-intrinsics",
        settings,
        [],
        body,
        force=force,
        code_version=code_version("rigs", "capture"),
    )


def run_calibrate_hand_eye(
    session_root: str | Path, config: HandEyeConfig | None = None, *, force: bool = False
) -> StageResult:
    """Hand-eye calibration from a session's photos of a board fixed on the platform."""
    config = HandEyeConfig() if config is None else config
    board, method = BoardSpec.parse(config.board), config.method
    session = Session.open(session_root)
    rig = load_rig(session.path("rig.toml"))
    shots_path = session.path(SHOTS)
    if not shots_path.exists():
        raise CaptureError(f"{shots_path}: no shots; capture photos of the board first")
    if not session.path(INTRINSICS).exists():
        raise CaptureError(f"{session.path(INTRINSICS)}: no intrinsics; calibrate them first")

    def body() -> StageOutput:
        try:
            document = json.loads(session.path(INTRINSICS).read_text())
        except (OSError, ValueError) as exc:
            raise CaptureError(f"{session.path(INTRINSICS)}: cannot read ({exc})") from None
        try:
            intrinsics = CameraIntrinsics.from_json(
                document.get("intrinsics"), f"{session.path(INTRINSICS)}: intrinsics"
            )
        except ValueError as exc:
            raise CaptureError(str(exc)) from None
        kinematics = RigKinematics.from_config(rig.rig.kind, rig.kinematics)
        records = read_records(session, SHOTS, CaptureError)
        names = rig.axis_names()
        arms, boards, used, missed = [], [], [], []
        for record in records:
            pose = board_pose(_read_rgb(session.path(record["image"])), board.board(), intrinsics)
            if pose is None:
                missed.append(record["index"])
                continue
            readings = [record["axes_deg"][n] for n in names]
            arms.append(rig_from_arm(kinematics, *readings))
            boards.append(pose)
            used.append(record["index"])
        if len(used) < 3:
            raise CaptureError(
                f"{shots_path}: the board was found in {len(used)} photos ({used}); hand-eye "
                "calibration needs at least 3 views from different arm poses"
            )
        result = calibrate_hand_eye(arms, boards, method=method)
        atomic_write_json(
            session.path(HAND_EYE),
            {
                "schema": 1,
                "arm_from_cam": result.arm_from_cam.tolist(),
                "rig_from_board": result.rig_from_board.tolist(),
                "method": result.method,
                "residual_rotation_deg": result.residual_rotation_deg,
                "residual_translation_m": result.residual_translation_m,
                "shots_used": used,
                "shots_without_board": missed,
            },
        )
        return StageOutput(
            outputs=[HAND_EYE],
            summary={
                "method": result.method,
                "views": len(used),
                "residual_rotation_deg": round(result.residual_rotation_deg, 4),
                "residual_translation_mm": round(1000 * result.residual_translation_m, 3),
            },
        )

    return run_stage(
        session,
        "calibrate-hand-eye",
        {"board": board.to_json(), "method": method},
        ["capture/shots.jsonl", INTRINSICS, "rig.toml"],
        body,
        force=force,
        code_version=code_version("rigs", "capture"),
    )
