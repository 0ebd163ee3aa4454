"""Camera calibration: intrinsics from ChArUco board photos, and the arm's hand-eye.

Intrinsics: ChArUco corners are detected in every photo (OpenCV 5's
``cv2.aruco.CharucoDetector``, then a tighter sub-pixel pass), the 5-coefficient OpenCV
model is fitted with ``cv2.calibrateCamera``, and views that do not fit (a knocked
focus ring, a bent board, motion blur) are dropped one at a time, worst first.

Hand-eye: the board stands still in the rig frame while the arm moves. The arm frame
sits at the rotation centre, turned by the azimuth and elevation readings
(``rig_from_arm = T(0, 0, h) Rz(az) Ry(-el)``, the first half of
:class:`rigs._kinematics.RigKinematics`' chain); the camera is a constant
``arm_from_cam`` away from it, which absorbs the arm length, the elevation offset and the
camera mount. An azimuth-offset error is a constant rotation on the base side and ends up
in the (unknown, and not needed) board placement instead. ``cv2.calibrateHandEye``
solves ``rig_from_arm_i @ arm_from_cam @ cam_from_board_i = const``.

Conventions: pixel centres at integers (as :class:`rigs.CameraIntrinsics` and OpenCV's
corner detectors); board frame with its origin at the board's top-left corner, x right,
y down, z into the board (OpenCV's ``CharucoBoard`` object points).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from rigs import CameraIntrinsics, RigKinematics, make_transform, rot_y, rot_z

from ._errors import CaptureError

__all__ = [
    "HandEyeCalibration",
    "IntrinsicsCalibration",
    "board_pose",
    "calibrate_hand_eye",
    "calibrate_intrinsics",
    "charuco_board",
    "detect_charuco",
    "rig_from_arm",
]

# Sub-pixel window half-size as a fraction of the distance to the nearest detected
# corner (about one foreshortened square): the markers start 1/8 of a square from each
# chessboard corner, and a window that reaches their edges pulls the corner towards them.
_SUBPIX_WINDOW_FRACTION = 0.12
_SUBPIX_WINDOW_PX = (2, 10)
# The detector stops its own sub-pixel iteration at 0.1 px steps; the final pass
# converges properly.
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
# A corner further than this from where its grid neighbours put it is a false one: with
# one neighbour marker, the interpolated start can be nearer a marker corner (1/8 square
# diagonally away) than the chessboard corner, and the sub-pixel search locks onto it. The
# limit is a fraction of the local square size, so it stays well above the lens
# distortion's curvature over a neighbourhood, and has a floor at a few noise sigmas.
_NEIGHBOUR_TOLERANCE_FRACTION = 0.06
_NEIGHBOUR_TOLERANCE_MIN_PX = 0.75
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-12)
# A view within this RMS is never called an outlier for being far above the median:
# that is corner-detection noise, however clean the other views are.
_MIN_OUTLIER_RMS_PX = 0.25

_HAND_EYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
_HAND_EYE_FALLBACKS = ("tsai", "park", "daniilidis")


# -- the board ---------------------------------------------------------------------------


def charuco_board(
    squares_x: int = 10,
    squares_y: int = 7,
    square_m: float = 0.02,
    marker_m: float = 0.015,
    dictionary: int = cv2.aruco.DICT_5X5_100,
) -> cv2.aruco.CharucoBoard:
    """The calibration board: a ChArUco board of ``squares_x`` by ``squares_y`` squares.

    Parameters
    ----------
    squares_x, squares_y : int
        Squares along the board's x (right) and y (down) axes.
    square_m, marker_m : float
        Side of a chessboard square and of an ArUco marker, metres.
    dictionary : int
        A ``cv2.aruco.DICT_*`` constant.

    Returns
    -------
    cv2.aruco.CharucoBoard
        Its printable image is ``board.generateImage((w, h), marginSize=0)``, whose
        top-left corner is the board frame's origin; the physical size is
        ``(squares_x * square_m, squares_y * square_m)``.
    """
    return cv2.aruco.CharucoBoard(
        (squares_x, squares_y),
        square_m,
        marker_m,
        cv2.aruco.getPredefinedDictionary(dictionary),
    )


def _grey(image: np.ndarray, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise CaptureError(
            f"{name}: expected an (h, w, 3) uint8 RGB image, found {image.dtype} "
            f"of shape {image.shape}"
        )
    if image.ndim == 2:
        return image
    if image.shape[2] != 3:
        raise CaptureError(f"{name}: expected 3 colour channels (RGB), found {image.shape[2]}")
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def _refine_corners(grey: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Sub-pixel chessboard corners, each with a window scaled to its local square size.

    Parameters
    ----------
    grey : (h, w) uint8
    corners : (n, 2) float64, pixels
        Initial corners (n >= 2).

    Returns
    -------
    (n, 2) float64, pixels
    """
    gaps = np.linalg.norm(corners[:, None, :] - corners[None, :, :], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    nearest = gaps.min(axis=1)
    lo, hi = _SUBPIX_WINDOW_PX
    halves = np.clip(np.floor(_SUBPIX_WINDOW_FRACTION * nearest), lo, hi).astype(int)
    refined = corners.copy()
    for half in np.unique(halves):
        chosen = halves == half
        points = corners[chosen].astype(np.float32).reshape(-1, 1, 2)
        points = cv2.cornerSubPix(grey, points, (int(half), int(half)), (-1, -1), _SUBPIX_CRITERIA)
        refined[chosen] = points.reshape(-1, 2)
    return refined


def _has_general_position(points: np.ndarray) -> bool:
    """Whether 4 or more (n, 2) points include 4 with no 3 on a line (a homography fits)."""
    if len(points) >= 5:
        # Points of a 3x3 grid ring hold at most 3 on a line, and any 5 of them include
        # 4 in general position.
        return True
    if len(points) < 4:
        return False
    for skip in range(4):
        a, b, c = np.delete(points, skip, axis=0)
        (bx, by), (cx, cy) = b - a, c - a
        if abs(bx * cy - by * cx) < 1e-9:
            return False
    return True


def _false_corners(grid: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Corners that disagree with the homography through their grid neighbours.

    Parameters
    ----------
    grid : (n, 2) int
        Corner (column, row) on the board.
    corners : (n, 2) float64, pixels

    Returns
    -------
    (n,) bool
        True for corners to drop. Worst first, one at a time, so that one false corner
        does not condemn its neighbours. Corners with too few neighbours to check are
        kept.
    """
    n = len(grid)
    false = np.zeros(n, dtype=bool)
    gaps = np.linalg.norm(corners[:, None, :] - corners[None, :, :], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    tolerance = np.maximum(
        _NEIGHBOUR_TOLERANCE_MIN_PX, _NEIGHBOUR_TOLERANCE_FRACTION * gaps.min(axis=1)
    )
    ring = np.abs(grid[:, None, :] - grid[None, :, :]).max(axis=-1) == 1

    def excess(i: int) -> float:
        """Distance from the neighbours' prediction, in tolerances (0: unchecked)."""
        neighbours = np.flatnonzero(ring[i] & ~false)
        src = grid[neighbours].astype(np.float64)
        if not _has_general_position(src):
            return 0.0
        homography, _ = cv2.findHomography(src, corners[neighbours], 0)
        if homography is None:
            return 0.0
        predicted = cv2.perspectiveTransform(
            grid[i].astype(np.float64).reshape(1, 1, 2), homography
        ).reshape(2)
        return float(np.linalg.norm(predicted - corners[i]) / tolerance[i])

    excesses = np.array([excess(i) for i in range(n)])
    while True:
        worst = int(np.argmax(excesses))
        if excesses[worst] <= 1.0:
            return false
        false[worst] = True
        excesses[worst] = 0.0
        for i in np.flatnonzero(ring[worst] & ~false):
            excesses[i] = excess(i)


def detect_charuco(
    image: np.ndarray, board: cv2.aruco.CharucoBoard, *, name: str = "image"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ChArUco corners in a photo, matched to the board.

    Parameters
    ----------
    image : (h, w, 3) uint8 RGB, or (h, w) uint8 grey
    board : cv2.aruco.CharucoBoard
    name : str
        What to call the image in error messages.

    Returns
    -------
    object_points : (n, 3) float64, metres
        Corners in the board frame (z = 0).
    image_points : (n, 2) float64, pixels
        The same corners in the photo, pixel centres at integers.
    ids : (n,) int32
        ChArUco corner ids. All three are empty (n = 0) when no corner is found.
    """
    grey = _grey(image, name)
    detector_params = cv2.aruco.DetectorParameters()
    # Sub-pixel marker corners give the corner interpolation a better start.
    detector_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    charuco_params = cv2.aruco.CharucoParameters()
    # One detected neighbour marker is enough to interpolate a corner: with the default
    # two, no corner within about a square of the image border is found, and those
    # corners are the ones that pin the distortion down.
    charuco_params.minMarkers = 1
    detector = cv2.aruco.CharucoDetector(board, charuco_params, detector_params)
    corners, ids, _, _ = detector.detectBoard(grey)
    if ids is None or len(ids) == 0:
        return np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, dtype=np.int32)
    ids = ids.reshape(-1).astype(np.int32)
    corners = corners.reshape(-1, 2).astype(np.float64)
    if len(corners) >= 2:
        corners = _refine_corners(grey, corners)
        columns = board.getChessboardSize()[0] - 1
        grid = np.stack([ids % columns, ids // columns], axis=1)
        keep = ~_false_corners(grid, corners)
        corners, ids = corners[keep], ids[keep]
    object_points, image_points = board.matchImagePoints(
        corners.reshape(-1, 1, 2).astype(np.float32), ids
    )
    return (
        object_points.reshape(-1, 3).astype(np.float64),
        image_points.reshape(-1, 2).astype(np.float64),
        ids,
    )


def _unusable_reason(
    board: cv2.aruco.CharucoBoard, ids: np.ndarray, min_corners: int
) -> str | None:
    if len(ids) < min_corners:
        return f"too few ChArUco corners: expected at least {min_corners}, found {len(ids)}"
    if board.checkCharucoCornersCollinear(ids.reshape(-1, 1)):
        # All on one line: the pose (and any intrinsics from it) is undetermined.
        return f"the {len(ids)} ChArUco corners found lie on one line"
    return None


# -- intrinsics ----------------------------------------------------------------------


@dataclass(frozen=True)
class IntrinsicsCalibration:
    """Result of :func:`calibrate_intrinsics`.

    Attributes
    ----------
    intrinsics : CameraIntrinsics
        The fitted camera, 5-coefficient distortion ``(k1, k2, p1, p2, k3)``.
    rms_px : float
        Reprojection RMS over all corners of the used views, pixels.
    per_view_rms_px : dict of str to float
        Reprojection RMS of each used view, pixels.
    used : tuple of str
        Names of the views the final fit used, in input order.
    rejected : dict of str to str
        Names of the views left out, with the reason.
    """

    intrinsics: CameraIntrinsics
    rms_px: float
    per_view_rms_px: dict[str, float]
    used: tuple[str, ...]
    rejected: dict[str, str] = field(default_factory=dict)


def _fit_intrinsics(
    views: dict[str, tuple[np.ndarray, np.ndarray]], size: tuple[int, int]
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """One ``cv2.calibrateCamera`` run: (rms, K, dist (5,), per-view RMS (n,))."""
    object_points = [v[0].astype(np.float32) for v in views.values()]
    image_points = [v[1].astype(np.float32) for v in views.values()]
    try:
        rms, matrix, dist, _, _, _, _, per_view = cv2.calibrateCameraExtended(
            object_points, image_points, size, None, None, criteria=_CALIB_CRITERIA
        )
    except cv2.error as exc:
        raise CaptureError(
            f"intrinsic calibration of views {', '.join(views)}: OpenCV failed: {str(exc).strip()}"
        ) from exc
    return float(rms), matrix, dist.reshape(-1)[:5], per_view.reshape(-1)


def _format_rejected(rejected: dict[str, str]) -> str:
    if not rejected:
        return "none"
    return "; ".join(f"{name} ({reason})" for name, reason in rejected.items())


def calibrate_intrinsics(
    images: Sequence[np.ndarray],
    board: cv2.aruco.CharucoBoard,
    *,
    image_names: Sequence[str] | None = None,
    min_corners: int = 8,
    outlier_rms_px: float = 1.0,
    outlier_factor: float = 3.0,
) -> IntrinsicsCalibration:
    """Calibrate the camera from photos of a ChArUco board.

    Parameters
    ----------
    images : sequence of (h, w, 3) uint8 RGB
        Board photos, all the same size.
    board : cv2.aruco.CharucoBoard
    image_names : sequence of str, optional
        One name per image for the result and messages (default ``"image <i>"``).
    min_corners : int
        Views with fewer ChArUco corners are rejected.
    outlier_rms_px : float
        Views whose reprojection RMS exceeds this are rejected.
    outlier_factor : float
        So are views whose RMS exceeds this multiple of the median view's (and
        0.25 px).

    Returns
    -------
    IntrinsicsCalibration

    Raises
    ------
    CaptureError
        If an image is malformed or of another size, or fewer than 3 usable views
        remain; the message names the views and why each was rejected.

    Notes
    -----
    Outliers go one at a time, worst first, re-fitting after each: a single bad view
    inflates every other view's RMS, so removing all views above the limit at once
    could throw out good ones.
    """
    names = [f"image {i}" for i in range(len(images))] if image_names is None else image_names
    names = [str(n) for n in names]
    if len(names) != len(images):
        raise CaptureError(
            f"intrinsic calibration: expected one name per image, found {len(names)} "
            f"names for {len(images)} images"
        )
    if len(set(names)) != len(names):
        raise CaptureError(f"intrinsic calibration: image names are not unique: {names}")

    rejected: dict[str, str] = {}
    views: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    size: tuple[int, int] | None = None
    for name, image in zip(names, images, strict=True):
        grey = _grey(image, name)
        height, width = grey.shape
        if size is None:
            size = (width, height)
        elif size != (width, height):
            raise CaptureError(
                f"{name}: expected a {size[0]}x{size[1]} image like {names[0]}, found "
                f"{width}x{height}"
            )
        object_points, image_points, ids = detect_charuco(grey, board, name=name)
        reason = _unusable_reason(board, ids, min_corners)
        if reason is None:
            views[name] = (object_points, image_points)
        else:
            rejected[name] = reason

    def too_few() -> CaptureError:
        return CaptureError(
            f"intrinsic calibration: expected at least 3 usable board views, found "
            f"{len(views)} ({', '.join(views) or 'none'}); rejected: "
            f"{_format_rejected(rejected)}"
        )

    if len(views) < 3:
        raise too_few()
    assert size is not None
    while True:
        rms, matrix, dist, per_view = _fit_intrinsics(views, size)
        median = float(np.median(per_view))
        limit = min(outlier_rms_px, max(outlier_factor * median, _MIN_OUTLIER_RMS_PX))
        worst = int(np.argmax(per_view))
        if per_view[worst] <= limit:
            break
        name = list(views)[worst]
        rejected[name] = (
            f"reprojection RMS {per_view[worst]:.3f} px above the limit {limit:.3f} px "
            f"(median of the views {median:.3f} px)"
        )
        del views[name]
        if len(views) < 3:
            raise too_few()

    intrinsics = CameraIntrinsics(
        width=size[0],
        height=size[1],
        fx=float(matrix[0, 0]),
        fy=float(matrix[1, 1]),
        cx=float(matrix[0, 2]),
        cy=float(matrix[1, 2]),
        dist=tuple(float(d) for d in dist),
    )
    return IntrinsicsCalibration(
        intrinsics=intrinsics,
        rms_px=rms,
        per_view_rms_px={n: float(r) for n, r in zip(views, per_view, strict=True)},
        used=tuple(views),
        rejected=rejected,
    )


def board_pose(
    image: np.ndarray,
    board: cv2.aruco.CharucoBoard,
    intrinsics: CameraIntrinsics,
    *,
    min_corners: int = 6,
) -> np.ndarray | None:
    """The board's pose in one photo, by PnP on its ChArUco corners.

    Parameters
    ----------
    image : (h, w, 3) uint8 RGB
    board : cv2.aruco.CharucoBoard
    intrinsics : CameraIntrinsics
        The calibrated camera.
    min_corners : int
        Fewer corners (or collinear ones) give ``None``.

    Returns
    -------
    (4, 4) float64 or None
        ``cam_from_board`` (metres), or ``None`` when the board is not seen well enough.
    """
    object_points, image_points, ids = detect_charuco(image, board)
    if _unusable_reason(board, ids, min_corners) is not None:
        return None
    matrix = intrinsics.matrix
    dist = np.asarray(intrinsics.dist, dtype=np.float64)
    # IPPE is the exact planar solution (no local minimum from a bad start); LM then
    # refines it to the least-squares pose.
    ok, rvec, tvec = cv2.solvePnP(
        object_points, image_points, matrix, dist, flags=cv2.SOLVEPNP_IPPE
    )
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, matrix, dist, rvec, tvec)
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.reshape(3))


# -- hand-eye ------------------------------------------------------------------------


def rig_from_arm(
    kinematics: RigKinematics, horizontal_deg: float, elevation_deg: float
) -> np.ndarray:
    """The arm frame for axis readings: ``T(0, 0, h) Rz(az) Ry(-el)``.

    The first half of :meth:`RigKinematics.rig_from_cam`: the frame at the rotation
    centre after the azimuth and elevation rotations, with the kinematics' axis offsets.

    Parameters
    ----------
    kinematics : RigKinematics
        Usually the rig file's nominal kinematics.
    horizontal_deg, elevation_deg : float
        Axis readings, degrees.

    Returns
    -------
    (4, 4) float64
        ``rig_from_arm``; ``rig_from_cam = rig_from_arm @ arm_from_cam``.
    """
    azimuth, elevation = kinematics.camera_angles_rad(horizontal_deg, elevation_deg)
    return make_transform(
        rot_z(azimuth) @ rot_y(-elevation), np.array([0.0, 0.0, kinematics.center_height_m])
    )


@dataclass(frozen=True)
class HandEyeCalibration:
    """Result of :func:`calibrate_hand_eye`.

    Attributes
    ----------
    arm_from_cam : (4, 4) float64
        The camera in the arm frame, metres.
    method : str
        The ``cv2.calibrateHandEye`` method whose result was taken.
    rig_from_board : (4, 4) float64
        The board pose in the rig frame that the views agree on (their mean).
    residual_rotation_deg : float
        RMS angle between each view's prediction of ``rig_from_board`` and the mean.
    residual_translation_m : float
        RMS distance between each view's predicted board origin and the mean.
    failed : dict of str to str
        Methods tried before ``method``, with why they were not taken.
    """

    arm_from_cam: np.ndarray
    method: str
    rig_from_board: np.ndarray
    residual_rotation_deg: float
    residual_translation_m: float
    failed: dict[str, str] = field(default_factory=dict)


def _board_spread(
    rig_from_arms: Sequence[np.ndarray],
    arm_from_cam: np.ndarray,
    cam_from_boards: Sequence[np.ndarray],
) -> tuple[np.ndarray, float, float]:
    """Mean ``rig_from_board`` over the views and the RMS spread (deg, m) about it."""
    predicted = np.stack(
        [a @ arm_from_cam @ b for a, b in zip(rig_from_arms, cam_from_boards, strict=True)]
    )
    # Chordal mean of the rotations: the rotation nearest to their sum.
    u, _, vt = np.linalg.svd(predicted[:, :3, :3].sum(axis=0))
    mean_rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    mean_translation = predicted[:, :3, 3].mean(axis=0)
    relative = np.einsum("ji,njk->nik", mean_rotation, predicted[:, :3, :3])
    cos_angles = np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rotation_rms = float(np.sqrt(np.mean(np.degrees(np.arccos(cos_angles)) ** 2)))
    offsets = predicted[:, :3, 3] - mean_translation
    translation_rms = float(np.sqrt(np.mean(np.sum(offsets**2, axis=1))))
    return make_transform(mean_rotation, mean_translation), rotation_rms, translation_rms


def calibrate_hand_eye(
    rig_from_arms: Sequence[np.ndarray],
    cam_from_boards: Sequence[np.ndarray],
    *,
    method: str = "tsai",
    max_residual_deg: float = 0.5,
    max_residual_m: float = 0.005,
) -> HandEyeCalibration:
    """Solve for the camera's pose on the arm from views of a board fixed in the rig.

    Parameters
    ----------
    rig_from_arms : sequence of (4, 4) float64
        Arm poses from the axis readings, :func:`rig_from_arm`, one per view.
    cam_from_boards : sequence of (4, 4) float64
        Board poses in the same views, e.g. from :func:`board_pose`.
    method : {"tsai", "park", "horaud", "andreff", "daniilidis"}
        The ``cv2.calibrateHandEye`` method to try first. Should it raise, give a
        non-finite or improper rotation, or a result under which the views disagree on
        the board pose by more than ``max_residual_deg`` / ``max_residual_m`` (RMS),
        Tsai, Park and Daniilidis are tried in turn.
    max_residual_deg, max_residual_m : float
        The consistency limits.

    Returns
    -------
    HandEyeCalibration

    Raises
    ------
    CaptureError
        If the inputs do not match, there are fewer than 3 views, or every method fails
        (each one's reason is given).

    Notes
    -----
    The views must turn the arm about at least two non-parallel axes (both azimuth and
    elevation must vary), else part of ``arm_from_cam`` is undetermined.
    """
    if method not in _HAND_EYE_METHODS:
        raise CaptureError(
            f"hand-eye calibration: expected a method among {sorted(_HAND_EYE_METHODS)}, "
            f"found {method!r}"
        )
    if len(rig_from_arms) != len(cam_from_boards):
        raise CaptureError(
            f"hand-eye calibration: expected one board pose per arm pose, found "
            f"{len(cam_from_boards)} board poses for {len(rig_from_arms)} arm poses"
        )
    if len(rig_from_arms) < 3:
        raise CaptureError(
            f"hand-eye calibration: expected at least 3 views, found {len(rig_from_arms)}"
        )
    arms = [np.asarray(a, dtype=np.float64) for a in rig_from_arms]
    boards = [np.asarray(b, dtype=np.float64) for b in cam_from_boards]
    for i, (a, b) in enumerate(zip(arms, boards, strict=True)):
        if a.shape != (4, 4) or b.shape != (4, 4):
            raise CaptureError(
                f"hand-eye calibration, view {i}: expected 4x4 transforms, found "
                f"rig_from_arm {a.shape} and cam_from_board {b.shape}"
            )

    order = [method] + [m for m in _HAND_EYE_FALLBACKS if m != method]
    failed: dict[str, str] = {}
    for name in order:
        try:
            rotation, translation = cv2.calibrateHandEye(
                [a[:3, :3] for a in arms],
                [a[:3, 3].reshape(3, 1) for a in arms],
                [b[:3, :3] for b in boards],
                [b[:3, 3].reshape(3, 1) for b in boards],
                method=_HAND_EYE_METHODS[name],
            )
        except cv2.error as exc:
            failed[name] = f"OpenCV raised: {str(exc).strip()}"
            continue
        rotation = np.asarray(rotation, dtype=np.float64)
        translation = np.asarray(translation, dtype=np.float64).reshape(-1)
        if not (np.all(np.isfinite(rotation)) and np.all(np.isfinite(translation))):
            failed[name] = "non-finite result"
            continue
        if not (
            np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) and np.linalg.det(rotation) > 0
        ):
            failed[name] = "the rotation is not a proper rotation matrix"
            continue
        arm_from_cam = make_transform(rotation, translation)
        rig_from_board, spread_deg, spread_m = _board_spread(arms, arm_from_cam, boards)
        if spread_deg > max_residual_deg or spread_m > max_residual_m:
            failed[name] = (
                f"inconsistent: the views' board poses spread by {spread_deg:.3f} deg and "
                f"{spread_m * 1000:.2f} mm RMS, expected at most {max_residual_deg} deg "
                f"and {max_residual_m * 1000:.2f} mm"
            )
            continue
        return HandEyeCalibration(
            arm_from_cam=arm_from_cam,
            method=name,
            rig_from_board=rig_from_board,
            residual_rotation_deg=spread_deg,
            residual_translation_m=spread_m,
            failed=failed,
        )
    raise CaptureError(
        f"hand-eye calibration of {len(arms)} views: every method failed: "
        + "; ".join(f"{m}: {r}" for m, r in failed.items())
    )
