"""The up of a session without a rig file: the axis of its photos' ring."""

from __future__ import annotations

import numpy as np

from render._views import look_at, orbit_distance, photos_up
from rigs import CameraIntrinsics


def _ring(up: np.ndarray, elevation_deg: float, n: int = 12, tilt_image_deg: float = 0.0):
    """Cameras on a ring about ``up`` through the origin, looking at it, their image up
    turned by ``tilt_image_deg`` about the optical axis (a file stored turned)."""
    up = up / np.linalg.norm(up)
    e1 = np.cross(up, [0.3, 0.5, 0.8])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    el, poses = np.radians(elevation_deg), []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = 0.5 * (np.cos(el) * (np.cos(a) * e1 + np.sin(a) * e2) + np.sin(el) * up)
        pose = look_at(eye, np.zeros(3), up)
        t = np.radians(tilt_image_deg)
        turn = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
        pose[:3, :3] = pose[:3, :3] @ turn
        poses.append(pose)
    return np.array(poses)


def test_the_ring_axis_points_to_the_side_the_cameras_look_down_from():
    up = np.array([0.02, 0.99, -0.04])  # templeRing's ring is about world y
    for tilt in (0.0, 90.0):  # the image up agrees, or says nothing (files turned)
        for sign in (1.0, -1.0):
            found = photos_up(_ring(sign * up, 30.0, tilt_image_deg=tilt), np.zeros(3))
            cosine = sign * found @ up / np.linalg.norm(up)
            assert np.degrees(np.arccos(min(cosine, 1.0))) < 0.01


def test_a_ring_level_with_the_object_takes_the_image_up():
    up = np.array([1.0, 0.0, 0.0])
    assert photos_up(_ring(up, 0.0), np.zeros(3)) @ up > 0.999


def test_photos_on_no_ring_keep_world_z():
    z = np.array([0.0, 0.0, 1.0])
    assert np.array_equal(photos_up(_ring(z, 20.0)[:2], np.zeros(3)), z)
    rng = np.random.default_rng(0)
    eyes = rng.normal(size=(40, 3))
    sphere = np.array([look_at(e, np.zeros(3), z) for e in eyes])
    assert np.array_equal(photos_up(sphere, np.zeros(3)), z)


def test_the_orbit_steps_back_until_the_object_fits_the_frame():
    camera = CameraIntrinsics(640, 480, 1000.0, 1000.0, 319.5, 239.5, (0.0,) * 5)
    # From 0.5 m a 0.05 m sphere spans 200 px of the 480: the photos' distance stands.
    assert orbit_distance(0.5, 0.05, camera) == 0.5
    # From 0.2 m a 0.1 m sphere would overflow it: back to where it fills 95 %.
    distance = orbit_distance(0.2, 0.1, camera)
    half_height = 1000.0 * np.tan(np.arcsin(0.1 / distance))
    assert 0.9 * 240 < half_height < 240
