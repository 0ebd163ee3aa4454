"""The visual hull carving: against analytic silhouettes of spheres and a dumbbell."""

from __future__ import annotations

import numpy as np
import pytest

from reconstruct._hull import carve_visual_hull
from rigs import CameraIntrinsics

CAMERA = CameraIntrinsics(160, 120, 200.0, 200.0, 79.5, 59.5, (-0.08, 0.02, 0.0, 0.0, 0.0))


def _look_at(eye: np.ndarray) -> np.ndarray:
    """world_from_cam (4, 4) of a camera at ``eye`` looking at the origin (y down)."""
    forward = -eye
    forward /= np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, forward], axis=1)
    T[:3, 3] = eye
    return T


def _ring(n: int, radius: float, elevations=(-30.0, 10.0, 50.0)) -> np.ndarray:
    poses = []
    for e in np.radians(elevations):
        for a in np.linspace(0, 2 * np.pi, n, endpoint=False) + e:
            eye = radius * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            poses.append(_look_at(eye))
    return np.array(poses)


def _sphere_masks(poses, spheres):
    """Silhouettes (n, h, w) of the union of ``spheres`` [(centre (3,), radius)] through
    each pixel centre's ray (distortion included)."""
    h, w = CAMERA.height, CAMERA.width
    v, u = np.mgrid[0:h, 0:w]
    rays = CAMERA.pixel_rays(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
    masks = []
    for T in poses:
        d = rays @ T[:3, :3].T
        hit = np.zeros(len(d), bool)
        for centre, r in spheres:
            oc = centre - T[:3, 3]
            t = d @ oc
            hit |= (np.sum(oc * oc) - t * t <= r * r) & (t > 0)
        masks.append(hit.reshape(h, w))
    return np.array(masks)


BOUNDS = np.array([[-0.06, -0.06, -0.06], [0.06, 0.06, 0.06]])


def test_hull_of_a_sphere_encloses_it_tightly():
    poses = _ring(12, 0.4)
    masks = _sphere_masks(poses, [(np.zeros(3), 0.04)])
    hull = carve_visual_hull(masks, [CAMERA] * len(poses), poses, BOUNDS, voxel_m=0.002, levels=4)
    vertices, faces = hull.mesh()
    r = np.linalg.norm(vertices, axis=1)
    # The hull of 36 views exceeds the sphere by at most 1/cos(pi/12) - 1 of its radius
    # between views (1.4 mm), plus a pixel (0.2 mm at 0.4 m with f = 200 px: 2 mm).
    assert np.median(r) == pytest.approx(0.04, abs=0.001)
    assert r.min() > 0.04 - 0.001
    assert r.max() < 0.04 + 0.004
    # Outward winding: the signed volume is the sphere's, positive.
    tri = vertices[faces]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert volume == pytest.approx(4 / 3 * np.pi * 0.04**3, rel=0.08)


def test_coarse_to_fine_equals_carving_every_voxel():
    poses = _ring(8, 0.4)
    spheres = [(np.array([-0.025, 0.0, 0.0]), 0.02), (np.array([0.03, 0.0, 0.01]), 0.015)]
    masks = _sphere_masks(poses, spheres)
    flat = carve_visual_hull(masks, [CAMERA] * len(poses), poses, BOUNDS, voxel_m=0.003, levels=1)
    multi = carve_visual_hull(masks, [CAMERA] * len(poses), poses, BOUNDS, voxel_m=0.003, levels=4)
    assert flat.num_occupied > 1000
    np.testing.assert_array_equal(flat.occupancy, multi.occupancy)
    # And the two balls stay apart: the neck between them is carved.
    assert not multi.contains(np.array([[0.0075, 0.0, 0.005]]))[0]
    assert multi.contains(np.array([[-0.025, 0.0, 0.0], [0.03, 0.0, 0.01]])).all()


def test_views_that_do_not_see_a_voxel_do_not_carve_it():
    poses = _ring(8, 0.4)
    masks = _sphere_masks(poses, [(np.zeros(3), 0.04)])
    # One camera close up sees only the sphere's middle: what lies off its image stays.
    close = _look_at(np.array([0.0, -0.12, 0.0]))
    close_mask = np.zeros((CAMERA.height, CAMERA.width), bool)
    close_mask[40:80, 60:100] = True
    both = carve_visual_hull(
        list(masks) + [close_mask], [CAMERA] * 25, np.concatenate([poses, close[None]]),
        BOUNDS, voxel_m=0.003, levels=3,
    )  # fmt: skip
    alone = carve_visual_hull(masks, [CAMERA] * 24, poses, BOUNDS, voxel_m=0.003, levels=3)
    assert both.num_occupied < alone.num_occupied
    # The sphere's top, off the close camera's image, survives.
    assert both.contains(np.array([[0.0, 0.0, 0.0375]]))[0]
    # Its centre, seen by the close camera outside its square, is carved.
    assert not both.contains(np.array([[0.03, 0.0, 0.0]]))[0]
