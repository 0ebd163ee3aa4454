"""Camera calibration (capture/_calib.py) on simulated ChArUco photos (rigs/sim/_board.py).

Intrinsics: 20 photos of a board at 0.35-0.6 m, tilted up to 45 degrees and placed so
that its corners reach into the image corners, plus two bad photos, through the default
rig's camera. Hand-eye: a board standing at the gantry's rotation centre, photographed
by the camera at the TRUE (seeded-error) kinematics of the default simulated rig, solved
from the NOMINAL axis readings.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture import (
    CaptureError,
    board_pose,
    calibrate_hand_eye,
    calibrate_intrinsics,
    charuco_board,
    detect_charuco,
    rig_from_arm,
)
from rigs import (
    KinematicsConfig,
    RigKinematics,
    invert_transform,
    linear_to_srgb,
    load_rig,
    make_transform,
    rot_x,
    rot_z,
    rotation_angle_deg,
    srgb_to_linear,
)
from rigs.sim import sample_truth
from rigs.sim._board import render_board_photo

ROOT = Path(__file__).resolve().parents[2]
SIM = ROOT / "rigs" / "sim.toml"

# The intrinsics board: the default board's size (0.196 x 0.14 m) with 14 mm squares. The
# lens sees only 26 x 19 degrees, where the principal point trades off against the
# tangential distortion; the 54 corners of 20 mm squares pin it to about +-1 px (one
# sigma) over 20 views, the 117 of this board to about +-0.6 px.
CALIB_BOARD = charuco_board(14, 10, 0.014, 0.0105)
CALIB_SIZE_M = (14 * 0.014, 10 * 0.014)
# 50 texels per square: the texture's bilinear ramps are about a pixel wide at 0.5 m,
# which with 3x3 supersampling keeps edge aliasing (and with it corner noise) low.
CALIB_TEXTURE = CALIB_BOARD.generateImage((14 * 50, 10 * 50), marginSize=0)

HAND_EYE_BOARD = charuco_board()  # the default 10 x 7 board of 20 mm squares
HAND_EYE_SIZE_M = (0.2, 0.14)
HAND_EYE_TEXTURE = HAND_EYE_BOARD.generateImage((10 * 50, 7 * 50), marginSize=0)

GOOD_VIEWS = [f"calib-{i:02d}" for i in range(20)]
ROLLING = "calib-rolling-shutter"
BLURRED = "calib-blurred"


def _axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * (k @ k)


def _calibration_poses(intrinsics, n: int = 20, seed: int = 0) -> list[np.ndarray]:
    """``cam_from_board`` of n views spread over the image, corners included."""
    rng = np.random.default_rng(seed)
    # Board centres aimed near the image corners (the board reaches past them), nearer
    # the middle, and at the centre.
    targets = [(0.12, 0.12), (0.88, 0.12), (0.12, 0.88), (0.88, 0.88), (0.5, 0.5)]
    targets += [(0.3, 0.3), (0.7, 0.3), (0.3, 0.7), (0.7, 0.7), (0.5, 0.5)]
    centre = np.array([CALIB_SIZE_M[0] / 2, CALIB_SIZE_M[1] / 2, 0.0])
    poses = []
    for i in range(n):
        distance = rng.uniform(0.35, 0.6)
        tilt = np.radians(rng.uniform(10.0, 45.0))
        tilt_axis = rng.uniform(0.0, 2.0 * np.pi)
        rotation = _axis_angle([np.cos(tilt_axis), np.sin(tilt_axis), 0.0], tilt)
        rotation = rotation @ rot_z(np.radians(rng.uniform(-25.0, 25.0)))
        fu, fv = targets[i % len(targets)]
        pixel = np.array([[fu * (intrinsics.width - 1), fv * (intrinsics.height - 1)]])
        ray = intrinsics.pixel_rays(pixel)[0]
        poses.append(make_transform(rotation, ray / ray[2] * distance - rotation @ centre))
    return poses


def _calib_photo(intrinsics, cam_from_board, seed, samples_per_pixel=9):
    return render_board_photo(
        intrinsics,
        cam_from_board,
        CALIB_TEXTURE,
        CALIB_SIZE_M,
        samples_per_pixel=samples_per_pixel,
        rng=np.random.default_rng(seed),
    )


def _rolling_shutter_photo(intrinsics, cam_from_board):
    """A hand-held board turning 1 degree and moving 2 mm during the rows' readout.

    Four bands of rows, each exposed at its own board pose: no single pose fits them all.
    """
    height = intrinsics.height
    edges = np.linspace(0, height, 5).astype(int)
    photo = np.zeros((height, intrinsics.width, 3), dtype=np.uint8)
    for band in range(4):
        step = band / 3
        motion = make_transform(rot_z(np.radians(1.0 * step)), np.array([0.002 * step, 0, 0]))
        band_photo = _calib_photo(intrinsics, cam_from_board @ motion, 100 + band, 4)
        photo[edges[band] : edges[band + 1]] = band_photo[edges[band] : edges[band + 1]]
    return photo


def _blurred_photo(intrinsics, cam_from_board):
    """Heavy defocus (Gaussian, sigma 3 px, in linear light): no marker is readable."""
    photo = _calib_photo(intrinsics, cam_from_board, 200)
    linear = cv2.GaussianBlur(srgb_to_linear(photo / 255.0), (0, 0), 3.0)
    return np.clip(np.rint(linear_to_srgb(linear) * 255.0), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def rig():
    return load_rig(SIM)


@pytest.fixture(scope="module")
def intrinsics(rig):
    return rig.intrinsics()


@pytest.fixture(scope="module")
def calib_set(intrinsics):
    """(names, photos, cam_from_board or None) of the good views and the two bad ones."""
    poses = _calibration_poses(intrinsics)
    photos = [_calib_photo(intrinsics, pose, i) for i, pose in enumerate(poses)]
    tilted = _axis_angle([1.0, 1.0, 0.0], np.radians(30.0))
    centre = np.array([CALIB_SIZE_M[0] / 2, CALIB_SIZE_M[1] / 2, 0.0])
    bad_pose = make_transform(tilted, np.array([0.0, 0.0, 0.45]) - tilted @ centre)
    photos += [_rolling_shutter_photo(intrinsics, bad_pose), _blurred_photo(intrinsics, bad_pose)]
    return GOOD_VIEWS + [ROLLING, BLURRED], photos, poses + [None, None]


@pytest.fixture(scope="module")
def calibration(calib_set):
    names, photos, _ = calib_set
    return calibrate_intrinsics(photos, CALIB_BOARD, image_names=names)


# -- the simulated photo and the detector ------------------------------------------------


def test_detected_corners_land_on_the_true_projections(calib_set, intrinsics):
    names, photos, poses = calib_set
    errors, found = [], []
    for photo, pose in zip(photos[:20], poses[:20], strict=True):
        object_points, image_points, ids = detect_charuco(photo, CALIB_BOARD)
        assert len(ids) == len(object_points) == len(image_points)
        expected = CALIB_BOARD.getChessboardCorners()[ids]
        assert np.allclose(object_points, expected)
        truth = intrinsics.project(object_points @ pose[:3, :3].T + pose[:3, 3])
        errors.append(image_points - truth)
        found.append(image_points)
    errors = np.concatenate(errors)
    rms = np.sqrt(np.mean(np.sum(errors**2, axis=1)))
    assert rms < 0.15, rms
    assert np.max(np.linalg.norm(errors, axis=1)) < 0.6
    # No bias: the renderer and the detector agree on pixel centres at integers.
    assert np.all(np.abs(errors.mean(axis=0)) < 0.03), errors.mean(axis=0)
    # The set covers the image corners, where the distortion shows.
    found = np.concatenate(found)
    w, h = intrinsics.width - 1, intrinsics.height - 1
    for corner in [(0, 0), (w, 0), (0, h), (w, h)]:
        assert np.min(np.linalg.norm(found - corner, axis=1)) < 50, corner


def test_board_photo_from_behind_or_off_view_is_background(intrinsics):
    behind = make_transform(rot_x(np.pi), np.array([-0.1, 0.07, 0.5]))  # back side facing
    aside = make_transform(np.eye(3), np.array([1.0, 0.0, 0.5]))  # outside the view
    for pose in (behind, aside):
        photo = render_board_photo(
            intrinsics, pose, CALIB_TEXTURE, CALIB_SIZE_M, samples_per_pixel=1, noise_sigma=0
        )
        assert photo.shape == (intrinsics.height, intrinsics.width, 3)
        assert photo.dtype == np.uint8
        level = np.rint(linear_to_srgb(0.18) * 255)
        assert np.all(photo == level)


def test_board_photo_orientation_matches_the_board_frame(intrinsics):
    # Frontal board: its top-left square (black in a ChArUco board) is at the image's
    # top-left, where project() puts the board's origin.
    pose = make_transform(np.eye(3), np.array([-0.098, -0.07, 0.6]))
    photo = render_board_photo(
        intrinsics, pose, CALIB_TEXTURE, CALIB_SIZE_M, samples_per_pixel=4, noise_sigma=0
    )
    inside = intrinsics.project(np.array([[0.007, 0.007, 0.0]]) + pose[:3, 3])[0]
    # Square (1, 0) is white, its marker inset by 1.75 mm: look at the white inset.
    white = intrinsics.project(np.array([[0.0149, 0.007, 0.0]]) + pose[:3, 3])[0]
    u, v = np.rint(inside).astype(int)
    assert photo[v, u, 0] < 10
    u, v = np.rint(white).astype(int)
    assert photo[v, u, 0] > 200
    _, _, ids = detect_charuco(photo, CALIB_BOARD)
    assert len(ids) == 13 * 9  # every inner corner of the frontal board


# -- intrinsics -------------------------------------------------------------------


def test_intrinsics_calibration_recovers_the_camera(calibration, intrinsics):
    found = calibration.intrinsics
    assert (found.width, found.height) == (intrinsics.width, intrinsics.height)
    assert len(found.dist) == 5
    assert calibration.rms_px <= 0.3
    assert abs(found.fx / intrinsics.fx - 1) < 0.005
    assert abs(found.fy / intrinsics.fy - 1) < 0.005
    assert abs(found.cx - intrinsics.cx) < 2.0
    assert abs(found.cy - intrinsics.cy) < 2.0
    assert abs(found.dist[0] - intrinsics.dist[0]) < 0.02
    # What matters downstream: the fitted camera's rays. Over the image they agree with
    # the truth's to a fraction of a pixel (0.29 px RMS, 0.48 px at worst when written;
    # most of it the 0.07 % focal length error at the image edge).
    v, u = np.mgrid[0 : intrinsics.height : 16, 0 : intrinsics.width : 16]
    pixels = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    misses = np.linalg.norm(intrinsics.project(found.pixel_rays(pixels)) - pixels, axis=1)
    assert np.sqrt(np.mean(misses**2)) < 0.5
    assert np.max(misses) < 1.0


def test_outlier_views_are_rejected_and_named(calibration):
    assert calibration.used == tuple(GOOD_VIEWS)
    assert set(calibration.rejected) == {ROLLING, BLURRED}
    assert "reprojection RMS" in calibration.rejected[ROLLING]
    assert "too few ChArUco corners" in calibration.rejected[BLURRED]
    assert set(calibration.per_view_rms_px) == set(GOOD_VIEWS)
    assert max(calibration.per_view_rms_px.values()) < 0.25


def test_fewer_than_three_usable_views_is_an_error(calib_set):
    names, photos, _ = calib_set
    with pytest.raises(CaptureError) as info:
        calibrate_intrinsics(
            [photos[0], photos[1], photos[-1]],
            CALIB_BOARD,
            image_names=[names[0], names[1], names[-1]],
        )
    message = str(info.value)
    assert "at least 3" in message
    for name in (names[0], names[1], names[-1]):
        assert name in message
    assert "too few ChArUco corners" in message


def test_calibration_images_must_share_one_size(calib_set):
    _, photos, _ = calib_set
    with pytest.raises(CaptureError, match=r"second: expected a 640x480 image"):
        calibrate_intrinsics(
            [photos[0], photos[1][:240], photos[2]],
            CALIB_BOARD,
            image_names=["first", "second", "third"],
        )


# -- hand-eye -------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["gantry", "turntable"])
def test_rig_from_arm_is_the_first_half_of_the_kinematic_chain(kind):
    config = KinematicsConfig(
        arm_length_m=0.55,
        center_height_m=0.05,
        azimuth_offset_deg=1.5,
        elevation_offset_deg=-0.7,
        hand_eye_rpy_deg=(0.3, -0.2, 0.5),
        hand_eye_xyz_m=(0.002, -0.001, 0.003),
    )
    kinematics = RigKinematics.from_config(kind, config)
    readings = [(0, 0), (37, 12), (-150, 60), (90, 85)]
    arm_from_cams = [
        invert_transform(rig_from_arm(kinematics, h, e)) @ kinematics.rig_from_cam(h, e)
        for h, e in readings
    ]
    for arm_from_cam in arm_from_cams[1:]:
        assert np.allclose(arm_from_cam, arm_from_cams[0], atol=1e-12)
    # The arm frame sits at the rotation centre.
    assert np.allclose(rig_from_arm(kinematics, 37, 12)[:3, 3], [0, 0, 0.05])


@pytest.fixture(scope="module")
def hand_eye_set(rig, intrinsics):
    """Photos of a board fixed in the rig, by the true camera, with nominal readings."""
    truth = sample_truth(rig, np.array([0.0, 0.0, 0.06]))
    nominal = RigKinematics.from_config(rig.rig.kind, rig.kinematics)
    # The board stands at the rotation centre, facing the camera at azimuth 0 and
    # elevation 30 (board z, into the board, points away from it); board x is rig +y.
    elevation = np.radians(30.0)
    z = -np.array([np.cos(elevation), 0.0, np.sin(elevation)])
    x = np.array([0.0, 1.0, 0.0])
    rotation = np.stack([x, np.cross(z, x), z], axis=1)
    centre = np.array([HAND_EYE_SIZE_M[0] / 2, HAND_EYE_SIZE_M[1] / 2, 0.0])
    rig_from_board = make_transform(
        rotation, np.array([0.0, 0.0, nominal.center_height_m]) - rotation @ centre
    )
    readings = [(h, e) for h in (-40, -20, 0, 20, 40) for e in (10, 23, 36, 50)]
    photos = []
    for i, (h, e) in enumerate(readings):
        cam_from_board = invert_transform(truth.kinematics.rig_from_cam(h, e)) @ rig_from_board
        photos.append(
            render_board_photo(
                intrinsics,
                cam_from_board,
                HAND_EYE_TEXTURE,
                HAND_EYE_SIZE_M,
                rng=np.random.default_rng([300, i]),
            )
        )
    # The truth, derived independently of calibrate_hand_eye: the nominal arm chain with
    # the true azimuth offset, undone from the true camera pose. The azimuth-offset error
    # is what the nominal readings cannot see; it turns the board's apparent placement.
    with_true_azimuth = dataclasses.replace(
        nominal, azimuth_offset_rad=truth.kinematics.azimuth_offset_rad
    )
    expected = [
        invert_transform(rig_from_arm(with_true_azimuth, h, e))
        @ truth.kinematics.rig_from_cam(h, e)
        for h, e in readings
    ]
    for other in expected[1:]:
        assert np.allclose(other, expected[0], atol=1e-12)
    delta = truth.kinematics.azimuth_offset_rad - nominal.azimuth_offset_rad
    apparent_rig_from_board = make_transform(rot_z(delta), np.zeros(3)) @ rig_from_board
    return {
        "readings": readings,
        "photos": photos,
        "rig_from_arms": [rig_from_arm(nominal, h, e) for h, e in readings],
        "arm_from_cam": expected[0],
        "rig_from_board": apparent_rig_from_board,
    }


def _errors(result_arm_from_cam, expected):
    rotation = rotation_angle_deg(result_arm_from_cam, expected)
    translation = float(np.linalg.norm(result_arm_from_cam[:3, 3] - expected[:3, 3]))
    return rotation, translation


@pytest.fixture(scope="module")
def board_poses(hand_eye_set, intrinsics):
    poses = [board_pose(p, HAND_EYE_BOARD, intrinsics) for p in hand_eye_set["photos"]]
    assert all(p is not None for p in poses)
    return poses


def test_hand_eye_recovers_the_true_arm_from_cam(hand_eye_set, board_poses):
    result = calibrate_hand_eye(hand_eye_set["rig_from_arms"], board_poses)
    assert result.method == "tsai"
    assert result.failed == {}
    rotation_deg, translation_m = _errors(result.arm_from_cam, hand_eye_set["arm_from_cam"])
    assert rotation_deg < 0.2
    assert translation_m < 0.001
    assert result.residual_rotation_deg < 0.1
    assert result.residual_translation_m < 0.0005
    # The board placement absorbed the azimuth-offset error, as derived.
    rotation_deg, translation_m = _errors(result.rig_from_board, hand_eye_set["rig_from_board"])
    assert rotation_deg < 0.2
    assert translation_m < 0.001


def test_hand_eye_with_the_calibrated_intrinsics(hand_eye_set, calibration):
    # End to end: board poses through the camera calibrated above, not the truth.
    poses = [board_pose(p, HAND_EYE_BOARD, calibration.intrinsics) for p in hand_eye_set["photos"]]
    result = calibrate_hand_eye(hand_eye_set["rig_from_arms"], poses, method="park")
    assert result.method == "park"
    rotation_deg, translation_m = _errors(result.arm_from_cam, hand_eye_set["arm_from_cam"])
    assert rotation_deg < 0.2
    assert translation_m < 0.001


_REAL_HAND_EYE = cv2.calibrateHandEye


def _failing_tsai(failure):
    def fake(*args, method=cv2.CALIB_HAND_EYE_TSAI, **kwargs):
        rotation, translation = _REAL_HAND_EYE(*args, method=method, **kwargs)
        if method != cv2.CALIB_HAND_EYE_TSAI:
            return rotation, translation
        if failure == "raise":
            raise cv2.error("simulated failure")
        if failure == "nan":
            return rotation * np.nan, translation
        return rot_x(np.radians(5.0)) @ rotation, translation  # finite but wrong

    return fake


@pytest.mark.parametrize(
    ("failure", "reason"),
    [("raise", "OpenCV raised"), ("nan", "non-finite"), ("wrong", "inconsistent")],
)
def test_hand_eye_falls_back_when_tsai_fails(
    monkeypatch, hand_eye_set, board_poses, failure, reason
):
    monkeypatch.setattr(cv2, "calibrateHandEye", _failing_tsai(failure))
    result = calibrate_hand_eye(hand_eye_set["rig_from_arms"], board_poses, method="tsai")
    assert result.method == "park"
    assert list(result.failed) == ["tsai"]
    assert reason in result.failed["tsai"]
    rotation_deg, translation_m = _errors(result.arm_from_cam, hand_eye_set["arm_from_cam"])
    assert rotation_deg < 0.2
    assert translation_m < 0.001


def test_hand_eye_falls_back_to_daniilidis_and_then_gives_up(
    monkeypatch, hand_eye_set, board_poses
):
    def only_daniilidis(*args, method=cv2.CALIB_HAND_EYE_TSAI, **kwargs):
        if method != cv2.CALIB_HAND_EYE_DANIILIDIS:
            raise cv2.error("simulated failure")
        return _REAL_HAND_EYE(*args, method=method, **kwargs)

    monkeypatch.setattr(cv2, "calibrateHandEye", only_daniilidis)
    result = calibrate_hand_eye(hand_eye_set["rig_from_arms"], board_poses)
    assert result.method == "daniilidis"
    assert list(result.failed) == ["tsai", "park"]

    def always_fails(*args, **kwargs):
        raise cv2.error("simulated failure")

    monkeypatch.setattr(cv2, "calibrateHandEye", always_fails)
    with pytest.raises(CaptureError, match=r"every method failed: tsai: .*park: .*daniilidis"):
        calibrate_hand_eye(hand_eye_set["rig_from_arms"], board_poses)


def test_hand_eye_input_errors(hand_eye_set, board_poses):
    arms = hand_eye_set["rig_from_arms"]
    with pytest.raises(CaptureError, match="one board pose per arm pose"):
        calibrate_hand_eye(arms, board_poses[:-1])
    with pytest.raises(CaptureError, match="at least 3 views"):
        calibrate_hand_eye(arms[:2], board_poses[:2])
    with pytest.raises(CaptureError, match="expected a method among"):
        calibrate_hand_eye(arms, board_poses, method="magic")


def test_board_pose_is_none_without_a_board(intrinsics):
    blank = np.full((intrinsics.height, intrinsics.width, 3), 46, dtype=np.uint8)
    assert board_pose(blank, HAND_EYE_BOARD, intrinsics) is None


# -- the calibration stages ---------------------------------------------------------------


def test_calibrate_intrinsics_stage_writes_the_result_and_skips_a_rerun(
    tmp_path, calib_set, intrinsics
):
    import json

    from capture import IntrinsicsConfig, run_calibrate_intrinsics

    names, photos, _ = calib_set
    folder = tmp_path / "board-photos"
    folder.mkdir()
    for name, photo in zip(names, photos, strict=True):
        cv2.imwrite(str(folder / f"{name}.png"), photo[:, :, ::-1])
    spec = IntrinsicsConfig(images=str(folder), board="14x10:0.014:0.0105")
    result = run_calibrate_intrinsics(tmp_path / "session", spec)
    assert result.status == "ran"
    data = json.loads((tmp_path / "session/capture/calib/intrinsics.json").read_text())
    assert data["schema"] == 1 and data["rms_px"] <= 0.3
    assert abs(data["intrinsics"]["fx"] / intrinsics.fx - 1) < 0.005
    assert set(data["rejected"]) == {f"{ROLLING}.png", f"{BLURRED}.png"}
    again = run_calibrate_intrinsics(tmp_path / "session", spec)
    assert again.status == "skipped"


def test_calibrate_hand_eye_stage_from_a_session_of_board_photos(
    tmp_path, hand_eye_set, intrinsics
):
    import json
    import shutil

    from capture import Session, append_jsonl, atomic_write_json, run_calibrate_hand_eye

    session = Session.open(tmp_path / "session", create=True)
    shutil.copyfile(SIM, session.path("rig.toml"))
    atomic_write_json(
        session.path("capture/calib/intrinsics.json"),
        {"schema": 1, "intrinsics": intrinsics.to_json()},
    )
    for i, ((h, e), photo) in enumerate(
        zip(hand_eye_set["readings"], hand_eye_set["photos"], strict=True)
    ):
        rel = f"capture/images/{i:04d}.png"
        session.path(rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(session.path(rel)), photo[:, :, ::-1])
        append_jsonl(
            session.path("capture/shots.jsonl"),
            {"index": i, "image": rel, "axes_deg": {"azimuth": h, "elevation": e}},
        )
    result = run_calibrate_hand_eye(session.root)
    assert result.status == "ran" and result.summary["views"] == 20
    data = json.loads(session.path("capture/calib/hand_eye.json").read_text())
    rotation_deg, translation_m = _errors(
        np.array(data["arm_from_cam"]), hand_eye_set["arm_from_cam"]
    )
    assert rotation_deg < 0.2 and translation_m < 0.001


def test_board_spec_errors_name_the_field_and_the_flag(tmp_path, capsys):
    from capture import HandEyeConfig, IntrinsicsConfig
    from capture._cli import main

    with pytest.raises(CaptureError, match="board: expected SXxSY"):
        HandEyeConfig(board="10by7")
    with pytest.raises(CaptureError, match="unknown ArUco dictionary"):
        IntrinsicsConfig(images="photos", board="10x7:0.02:0.015:DICT_NOPE")
    argv = [str(tmp_path), "calibrate-intrinsics", "--images", "x", "--board", "10by7"]
    assert main(argv) == 2
    assert "slf-capture: --board: expected SXxSY" in capsys.readouterr().err
