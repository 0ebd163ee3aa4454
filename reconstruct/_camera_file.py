"""``reconstruct/cameras.json``, the cameras stage's output, and its one reader.

The file is written by ``run_cameras`` (and, for simulated sessions, in the same schema
by the capture as ``ground_truth/cameras.json``). Every stage that needs the photos'
poses (estimate, render, the viewer, the benchmarks) reads it through
:func:`read_cameras`, so that what counts as a usable pose is decided once: a photo
whose pose failed is left out, never used with a wrong pose.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture import Session
from capture.layout import CAMERAS
from rigs import CameraIntrinsics

from ._errors import ReconstructError

__all__ = ["CameraSet", "heldout_positions", "read_cameras"]


@dataclass(frozen=True)
class CameraSet:
    """The usable cameras of a cameras.json, in file order.

    Unpacks as ``cameras, images, indices, world_from_rig = read_cameras(...)``.

    Attributes
    ----------
    cameras : list of (CameraIntrinsics, (4, 4) float64 world_from_cam)
    images : list of str, each photo relative to the session folder
    indices : list of int, the shot indices
    world_from_rig : (4, 4) float64 or None, the rig frame (platform top) where known
    """

    cameras: list
    images: list
    indices: list
    world_from_rig: np.ndarray | None

    def __iter__(self):
        return iter((self.cameras, self.images, self.indices, self.world_from_rig))


def read_cameras(session: Session | str | Path, rel: str = CAMERAS) -> CameraSet:
    """The usable cameras of ``rel`` in ``session`` (default ``reconstruct/cameras.json``).

    Parameters
    ----------
    session : Session, or the session folder
    rel : str, the file relative to the session (``layout.GT_CAMERAS`` for the truth)

    Raises
    ------
    ReconstructError
        The file is missing or unreadable, has another schema, bad intrinsics, a pose
        that is not a finite 4x4 matrix, or no registered shot.
    """
    path = session.path(rel) if isinstance(session, Session) else Path(session) / rel
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ReconstructError(f"{path}: cannot read ({exc})") from None
    if data.get("schema") != 1:
        raise ReconstructError(f"{path}: schema: expected 1, found {data.get('schema')}")
    try:
        intrinsics = CameraIntrinsics.from_json(data.get("intrinsics"), f"{path}: intrinsics")
    except ValueError as exc:
        raise ReconstructError(str(exc)) from None
    cameras, images, indices = [], [], []
    for shot in data.get("shots", []):
        # Photos that could not be registered are excluded, never used with a wrong pose.
        if shot.get("status", "ok") != "ok" or shot.get("world_from_cam") is None:
            continue
        try:
            world_from_cam = np.asarray(shot["world_from_cam"], np.float64)
        except (TypeError, ValueError):
            world_from_cam = np.full((1,), np.nan)
        if world_from_cam.shape != (4, 4) or not np.all(np.isfinite(world_from_cam)):
            raise ReconstructError(
                f"{path}: shot {shot.get('index')}: world_from_cam: expected a finite 4x4 "
                f"matrix, found {np.round(world_from_cam, 6).tolist()}"
            )
        cameras.append((intrinsics, world_from_cam))
        images.append(shot["image"])
        indices.append(int(shot["index"]))
    if not cameras:
        raise ReconstructError(f"{path}: expected registered shots, found none")
    wfr = data.get("world_from_rig")
    return CameraSet(cameras, images, indices, None if wfr is None else np.asarray(wfr, np.float64))


def heldout_positions(num: int, every: int) -> np.ndarray:
    """Which of ``num`` placed photos (in :func:`read_cameras`' order) are held out of
    fitting: positions 0, ``every``, 2 ``every``, ... (none for 0). The estimate scores
    these, and photo-mesh leaves them out of the geometry, by the same rule.

    Returns
    -------
    (num,) bool
    """
    return np.zeros(num, bool) if every == 0 else np.arange(num) % every == 0
