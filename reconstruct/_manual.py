"""Manual photo registration, as in the paper (Wood et al. 2000, Sec. 3): hand-picked
2D-3D correspondences per photo, solved by PnP.

The correspondence file (``slf-reconstruct SESSION cameras --correspondences FILE``)::

    {"schema": 1,
     "shots": [{"index": 0, "pairs": [[u, v, x, y, z], ...]}, ...]}

``u, v`` in pixels of the photo (pixel centres at integers, as the intrinsics), ``x, y,
z`` in metres in the mesh's frame (the frame the estimate works in). A photo without an
entry, with fewer than ``MIN_PICKS`` pairs, or whose solution leaves a pick further than
``max_error_px`` off is reported with its status and gets no pose.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rigs import CameraIntrinsics

from ._errors import ReconstructError

__all__ = ["MIN_PICKS", "ManualPose", "read_correspondences", "solve_manual", "solve_manual_rig"]

MIN_PICKS = 6


@dataclass
class ManualPose:
    """One photo's manual registration.

    Attributes
    ----------
    world_from_cam : (4, 4) float64 or None
    rms_px : float, reprojection RMS of the picks (nan without a pose)
    max_px : float, the worst pick's reprojection error
    picks : int
    status : str, "ok", "no-picks", "too-few-picks (n)" or "inconsistent-picks"
    """

    world_from_cam: np.ndarray | None
    rms_px: float
    max_px: float
    picks: int
    status: str


def read_correspondences(path: str | Path) -> dict[int, np.ndarray]:
    """Shot index -> (k, 5) float64 pairs [u, v, x, y, z]; errors name the file and entry."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ReconstructError(f"{path}: cannot read as JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("schema") != 1:
        found = data.get("schema") if isinstance(data, dict) else type(data).__name__
        raise ReconstructError(f"{path}: schema: expected 1, found {found}")
    shots = data.get("shots")
    if not isinstance(shots, list):
        raise ReconstructError(f"{path}: shots: expected a list, found {type(shots).__name__}")
    out: dict[int, np.ndarray] = {}
    for k, entry in enumerate(shots):
        where = f"{path}: shots[{k}]"
        if not isinstance(entry, dict) or "index" not in entry or "pairs" not in entry:
            raise ReconstructError(f"{where}: expected {{'index', 'pairs'}}, found {entry!r:.80}")
        try:
            pairs = np.asarray(entry["pairs"], np.float64).reshape(-1, 5)
        except (TypeError, ValueError):
            raise ReconstructError(
                f"{where}.pairs: expected [[u, v, x, y, z], ...] numbers, found "
                f"{entry['pairs']!r:.80}"
            ) from None
        if not np.all(np.isfinite(pairs)):
            raise ReconstructError(f"{where}.pairs: expected finite numbers, found NaN or inf")
        index = int(entry["index"])
        if index in out:
            raise ReconstructError(f"{where}: shot {index} appears twice")
        out[index] = pairs
    return out


def solve_manual(
    pairs: np.ndarray, intrinsics: CameraIntrinsics, *, max_error_px: float = 5.0
) -> ManualPose:
    """The camera pose from one photo's picks: EPnP, then Levenberg-Marquardt on all
    picks (a human's picks have no outliers to reject, but a wrong one is reported:
    any pick further than ``max_error_px`` off marks the photo inconsistent).

    Parameters
    ----------
    pairs : (k, 5) float, [u, v, x, y, z] (pixels, metres)
    intrinsics : CameraIntrinsics (distortion included)
    """
    pairs = np.asarray(pairs, np.float64).reshape(-1, 5)
    k = len(pairs)
    nan = float("nan")
    if k < MIN_PICKS:
        return ManualPose(None, nan, nan, k, "no-picks" if k == 0 else f"too-few-picks ({k})")
    image = np.ascontiguousarray(pairs[:, :2])
    world = np.ascontiguousarray(pairs[:, 2:])
    matrix, dist = intrinsics.matrix, np.asarray(intrinsics.dist, np.float64)
    ok, rvec, tvec = cv2.solvePnP(world, image, matrix, dist, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return ManualPose(None, nan, nan, k, "inconsistent-picks")
    rvec, tvec = cv2.solvePnPRefineLM(world, image, matrix, dist, rvec, tvec)
    projected, _ = cv2.projectPoints(world, rvec, tvec, matrix, dist)
    errors = np.linalg.norm(projected.reshape(-1, 2) - image, axis=1)
    rotation, _ = cv2.Rodrigues(rvec)
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3], cam_from_world[:3, 3] = rotation, tvec.ravel()
    in_front = (world @ rotation.T + tvec.ravel())[:, 2] > 0
    rms, worst = float(np.sqrt(np.mean(errors**2))), float(errors.max())
    if not in_front.all() or worst > max_error_px:
        return ManualPose(None, rms, worst, k, "inconsistent-picks")
    return ManualPose(np.linalg.inv(cam_from_world), rms, worst, k, "ok")


def solve_manual_rig(
    picks: list[np.ndarray],
    intrinsics: CameraIntrinsics,
    model,
    rig_from_cam_priors: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rig mode: the few kinematic parameters and the placement from every photo's picks
    at once, so all poses stay mutually consistent (a photo without picks gets its pose
    from the rig).

    Each photo with enough consistent picks gives a PnP pose, hence a guess of
    ``world_from_rig``; their chordal mean starts a robust (Huber, 2 px) least-squares
    fit of ``model``'s parameters to all picks' reprojections.

    Parameters
    ----------
    picks : list of (k_i, 5) arrays, per photo (k_i may be 0)
    model : reconstruct._poses.PoseModel in rig mode
    rig_from_cam_priors : (n, 4, 4)

    Returns
    -------
    world_from_cams : (n, 4, 4)
    rms_px : (n,) per photo (nan without picks)
    params : the fitted model parameters

    Raises
    ------
    ReconstructError
        When no photo's picks give a pose to start from.
    """
    from scipy.optimize import least_squares

    n = len(picks)
    guesses = []
    for k, pairs in enumerate(picks):
        solved = solve_manual(pairs, intrinsics)
        if solved.status == "ok":
            guesses.append(solved.world_from_cam @ np.linalg.inv(rig_from_cam_priors[k]))
    if not guesses:
        raise ReconstructError(
            f"correspondences: no photo has {MIN_PICKS} or more consistent picks to place "
            "the rig from"
        )
    u, _, vt = np.linalg.svd(sum(g[:3, :3] for g in guesses))
    start = np.eye(4)
    start[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    start[:3, 3] = np.mean([g[:3, 3] for g in guesses], axis=0)
    owner = np.concatenate([np.full(len(p), k) for k, p in enumerate(picks)]).astype(int)
    pairs = np.concatenate([p for p in picks if len(p)]) if len(owner) else np.zeros((0, 5))

    def residuals(params):
        poses = model.world_from_cams(params, n)
        cam_from_world = np.linalg.inv(poses)[owner]
        cam = (
            np.einsum("kij,kj->ki", cam_from_world[:, :3, :3], pairs[:, 2:])
            + cam_from_world[:, :3, 3]
        )
        return (intrinsics.project(cam) - pairs[:, :2]).ravel()

    fit = least_squares(residuals, model.initial(start, None), loss="huber", f_scale=2.0,
                        x_scale="jac")  # fmt: skip
    poses = model.world_from_cams(fit.x, n)
    err = np.linalg.norm(residuals(fit.x).reshape(-1, 2), axis=1)
    rms = np.full(n, np.nan)
    for k in range(n):
        mine = err[owner == k]
        if len(mine):
            rms[k] = float(np.sqrt(np.mean(mine**2)))
    return poses, rms, fit.x
