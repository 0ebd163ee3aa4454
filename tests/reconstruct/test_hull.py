"""The visual hull carving: against analytic silhouettes of spheres and a dumbbell."""

from __future__ import annotations

import numpy as np
import pytest

from reconstruct import ReconstructError
from reconstruct._hull import carve_visual_hull, tidy_field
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


def test_a_shadow_in_one_view_carves_unless_that_view_may_miss():
    # A dark patch inside one silhouette (a shadow at the backdrop's level) carves a
    # tunnel along its rays through the strict hull; allowed one miss, the other views
    # keep it, and the hull stays as tight as the clean one but for where only one view
    # disagrees.
    poses = _ring(8, 0.4)
    masks = _sphere_masks(poses, [(np.zeros(3), 0.04)])
    clean = carve_visual_hull(masks, [CAMERA] * 24, poses, BOUNDS, voxel_m=0.003, levels=3)
    shadowed = masks.copy()
    shadowed[3, 52:68, 72:88] = False  # 16 px, about 12 mm at the sphere's centre
    centre = np.zeros((1, 3))
    strict = carve_visual_hull(shadowed, [CAMERA] * 24, poses, BOUNDS, voxel_m=0.003, levels=3)
    assert not strict.contains(centre)[0]
    lenient = carve_visual_hull(
        shadowed, [CAMERA] * 24, poses, BOUNDS, voxel_m=0.003, levels=3, max_misses=1
    )
    assert lenient.contains(centre)[0]
    assert clean.num_occupied <= lenient.num_occupied < 1.25 * clean.num_occupied
    with pytest.raises(ReconstructError, match="max_misses must be an integer from 0 to 23"):
        carve_visual_hull(masks, [CAMERA] * 24, poses, BOUNDS, voxel_m=0.003, max_misses=24)


def _euler(faces: np.ndarray) -> int:
    """V - E + F of a triangle mesh: 2 for each closed piece of genus 0."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return len(np.unique(faces)) - len(np.unique(edges, axis=0)) + len(faces)


def test_tidy_keeps_the_largest_piece_without_cavities_or_voxel_tunnels():
    # A ball of radius 10 voxels with what carving real photos leaves: a floating speck,
    # an inner cavity, and a one-voxel tunnel straight through it (genus 1).
    from scipy import ndimage
    from skimage.measure import marching_cubes

    voxel = 0.001
    grid = np.indices((32, 32, 32)).transpose(1, 2, 3, 0) - 15.5
    occupied = np.linalg.norm(grid, axis=-1) < 10
    occupied[2:4, 2:4, 2:4] = True  # the speck
    occupied[18:22, 10:14, 14:18] = False  # the cavity, off the tunnel
    occupied[15, 15, :] = False  # the tunnel
    inside = ndimage.distance_transform_edt(occupied)
    outside = ndimage.distance_transform_edt(~occupied)
    field = ((outside - inside) * voxel).astype(np.float32)
    raw = marching_cubes(np.pad(field, 1, constant_values=voxel), 0.0)[1]
    assert _euler(raw) == 2 + 2 + 2 - 2  # the ball, the speck, the cavity, the tunnel
    tidied, corner = tidy_field(occupied, field, voxel)
    vertices, faces = marching_cubes(np.pad(tidied, 1, constant_values=voxel), 0.0)[:2]
    assert _euler(faces) == 2  # one closed surface of genus 0
    centre = np.array(tidied.shape) / 2
    assert np.all(np.abs(corner + centre - 16) <= 1)  # the ball's box, not the speck's
    radius = np.linalg.norm(vertices - 1 - (15.5 - corner), axis=1)
    # The ball's surface stays put: the smoothing moves it by under half a voxel.
    assert np.median(radius) == pytest.approx(10.0, abs=0.5)
