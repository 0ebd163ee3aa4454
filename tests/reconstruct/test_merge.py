"""Unit tests of the volumetric merge's marching-cubes masking."""

from __future__ import annotations

import numpy as np
from skimage.measure import marching_cubes

from reconstruct._merge import cube_mask


def _sphere_field(n=24, radius=7.0):
    x = np.arange(n, dtype=np.float32) - n / 2
    gx, gy, gz = np.meshgrid(x, x, x, indexing="ij")
    return np.sqrt(gx**2 + gy**2 + gz**2) - radius


def _boundary_edges(faces: np.ndarray) -> int:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int(np.sum(counts == 1))


def test_skimage_tests_the_mask_at_the_far_corner_of_a_cube():
    # The assumption cube_mask is built on: if skimage changes it, this fails first.
    volume = np.ones((4, 4, 4), np.float32)
    volume[1, 1, 1] = -1.0
    mask = np.zeros_like(volume, bool)
    mask[2, 2, 2] = True  # far corner of the cube spanning 1..2
    verts, faces, _, _ = marching_cubes(volume, 0.0, mask=mask)
    assert len(faces) == 1
    assert np.all(verts >= 1.0) and np.all(verts <= 1.5)


def test_no_surface_at_the_edge_of_the_observed_band():
    # A thin observed shell around a sphere, unobserved (filled positive) elsewhere: the
    # inside edge of the shell is negative next to positive fill, and must not become a
    # second, fake surface.
    field = _sphere_field()
    observed = np.abs(field) <= 2.5
    filled = np.where(observed, field, 2.5).astype(np.float32)
    verts, faces, _, _ = marching_cubes(filled, 0.0, mask=cube_mask(observed))
    radius = np.linalg.norm(verts - 12.0, axis=1)
    assert np.max(np.abs(radius - 7.0)) < 0.1  # only the true sphere
    assert _boundary_edges(faces) == 0  # closed: no cube of the true surface was lost


def test_a_hole_in_the_observations_stays_a_hole():
    field = _sphere_field()
    observed = np.abs(field) <= 2.5
    observed[:, :, 17:] = False  # the top cap was never seen
    filled = np.where(observed, field, 2.5).astype(np.float32)
    verts, faces, _, _ = marching_cubes(filled, 0.0, mask=cube_mask(observed))
    assert verts[:, 2].max() <= 16.0
    assert _boundary_edges(faces) > 0
