"""Gantry and turntable kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from rigs import KinematicsConfig, RigKinematics, invert_transform, rotation_angle_deg

NOMINAL = KinematicsConfig(arm_length_m=0.55, center_height_m=0.05)


def _is_rotation(r):
    return np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(r), 1.0)


@pytest.mark.parametrize("kind", ["gantry", "turntable"])
def test_ideal_camera_looks_at_the_rotation_centre_from_arm_length(kind):
    k = RigKinematics.from_config(kind, NOMINAL)
    centre = np.array([0.0, 0.0, 0.05])
    for h, e in [(0, 0), (37, 12), (-150, 60), (179, 85), (90, -20)]:
        rig_from_cam = k.rig_from_cam(h, e)
        assert _is_rotation(rig_from_cam[:3, :3])
        position, axis = rig_from_cam[:3, 3], rig_from_cam[:3, 2]
        assert np.linalg.norm(position - centre) == pytest.approx(0.55, abs=1e-12)
        assert np.allclose(position + 0.55 * axis, centre, atol=1e-12)
        # Image "down" (+y) has no component along rig +z above the horizon: up is up.
        if e < 80:
            assert rig_from_cam[2, 1] < 0


def test_gantry_elevation_and_azimuth_are_where_they_say():
    k = RigKinematics.from_config("gantry", NOMINAL)
    top = k.rig_from_cam(0, 90)[:3, 3]
    assert np.allclose(top, [0, 0, 0.6], atol=1e-12)
    side = k.rig_from_cam(90, 0)[:3, 3]
    assert np.allclose(side, [0, 0.55, 0.05], atol=1e-12)


def test_turntable_turns_the_object_under_the_camera():
    k = RigKinematics.from_config("turntable", NOMINAL)
    # Turning the table by +30 degrees moves the camera by -30 degrees in the table frame.
    camera = k.rig_from_cam(30, 0)[:3, 3]
    angle = np.degrees(np.arctan2(camera[1], camera[0]))
    assert angle == pytest.approx(-30.0, abs=1e-9)


@pytest.mark.parametrize("kind", ["gantry", "turntable"])
def test_axis_readings_invert_camera_angles_with_offsets(kind):
    cfg = KinematicsConfig(
        arm_length_m=0.5, azimuth_offset_deg=3.5, elevation_offset_deg=-1.25, center_height_m=0
    )
    k = RigKinematics.from_config(kind, cfg)
    for h, e in [(10.0, 20.0), (-120.0, 70.0)]:
        az, el = k.camera_angles_rad(h, e)
        assert k.axes_for_camera_deg(az, el) == pytest.approx((h, e), abs=1e-12)


def test_hand_eye_is_applied_in_the_camera_frame():
    offset = KinematicsConfig(arm_length_m=0.55, hand_eye_xyz_m=(0.01, 0.0, 0.0))
    turned = KinematicsConfig(arm_length_m=0.55, hand_eye_rpy_deg=(0.0, 0.0, 2.0))
    base = RigKinematics.from_config("gantry", KinematicsConfig(arm_length_m=0.55))
    a = base.rig_from_cam(20, 30)
    b = RigKinematics.from_config("gantry", offset).rig_from_cam(20, 30)
    c = RigKinematics.from_config("gantry", turned).rig_from_cam(20, 30)
    # A 1 cm offset along the camera's x axis, and a 2 degree roll about its optical axis.
    assert np.allclose(invert_transform(a) @ b[:, 3], [0.01, 0, 0, 1], atol=1e-12)
    assert rotation_angle_deg(a, c) == pytest.approx(2.0, abs=1e-9)
    assert np.allclose(a[:3, 2], c[:3, 2], atol=1e-12)
