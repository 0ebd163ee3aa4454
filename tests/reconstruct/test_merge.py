"""Unit tests of the volumetric merge's marching-cubes masking."""

from __future__ import annotations

import numpy as np
import pytest
from skimage.measure import marching_cubes

from reconstruct._merge import _band_voxels, cube_mask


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


def _sphere_grid(noise_m: float, seed: int = 0, *, step_m: float = 0.0):
    """A perspective range grid of a sphere (radius 50 mm, centre 0.4 m ahead), 0.2 mm
    noise along the lines of sight; with ``step_m``, the left half of the image sees a
    plane that far behind the sphere's centre instead (a depth step at the middle
    column)."""
    from reconstruct import RangeGrid

    rows, cols, f = 120, 160, 600.0
    v, u = np.mgrid[0:rows, 0:cols]
    d = np.stack([(u - cols / 2 + 0.5) / f, (v - rows / 2 + 0.5) / f, np.ones_like(u, float)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    centre, radius = np.array([0, 0, 0.4]), 0.05
    b = d @ centre
    disc = b**2 - (centre @ centre - radius**2)
    t = np.where(disc > 0, b - np.sqrt(np.maximum(disc, 0)), np.nan)
    if step_m:
        t[:, : cols // 2] = (0.4 + step_m) / d[:, : cols // 2, 2]
    hit = np.isfinite(t)
    t = t + np.random.default_rng(seed).normal(0, noise_m, t.shape)
    index = np.full(rows * cols, -1, np.int64)
    index[hit.ravel()] = np.arange(hit.sum())
    points = (d * t[..., None])[hit]
    grid = RangeGrid("s.ply", points, index, (rows, cols), None, "perspective", np.zeros(3))
    return grid, centre, radius


def test_smoothing_the_ranges_averages_noise_without_shrinking_the_surface():
    from reconstruct import smooth_ranges

    noisy, centre, radius = _sphere_grid(0.0002)
    clean, _, _ = _sphere_grid(0.0)

    def off_sphere(grid):
        return np.linalg.norm(grid.points_scan - centre, axis=1) - radius

    smoothed, moved_m = smooth_ranges(noisy, 3)
    before, after = off_sphere(noisy), off_sphere(smoothed)
    # 0.2 mm noise, 49 cells and 6 coefficients: the centre value's noise falls about 3x.
    assert np.sqrt(np.mean(after**2)) < 0.4 * np.sqrt(np.mean(before**2))
    assert 0.00015 < moved_m < 0.00025
    # No shrinkage: the quadric follows the curvature (a window mean would move the
    # surface of a 50 mm sphere by some microns inwards).
    assert abs(np.mean(after)) < 5e-6
    # Noise-free, the fit moves no sample by more than a few microns, the limb included
    # (where the fit is eased out: about 1 micron at 60 degrees incidence, 3.7 where
    # the easing ends; without it, 68).
    exact, _ = smooth_ranges(clean, 3)
    assert np.max(np.abs(off_sphere(exact))) < 5e-6
    assert smooth_ranges(noisy, 0)[0] is noisy


def test_smoothing_the_ranges_keeps_a_depth_step():
    from reconstruct import smooth_ranges

    grid, centre, radius = _sphere_grid(0.0, step_m=0.03)
    smoothed, _ = smooth_ranges(grid, 3)
    # Both sides of the step keep their own surface: the plane's samples stay on the
    # plane, the sphere's on the sphere, right up to the step.
    z = smoothed.points_scan[:, 2]
    on_plane = np.abs(grid.points_scan[:, 2] - 0.43) < 1e-9
    np.testing.assert_allclose(z[on_plane], 0.43, atol=1e-9)
    off = np.linalg.norm(smoothed.points_scan[~on_plane] - centre, axis=1) - radius
    assert np.max(np.abs(off)) < 5e-6


def test_cli_refuses_a_negative_smoothing_window(capsys):
    from reconstruct._cli import main

    assert main(["no-such-session", "merge", "--smooth-cells", "-1"]) == 2
    assert "--smooth-cells: expected an integer >= 0, found -1" in capsys.readouterr().err


def test_band_voxels_are_the_samples_and_their_face_neighbours_once_in_order():
    rng = np.random.default_rng(4)
    shape = (30, 20, 25)
    # Clustered samples (repeats, neighbours touching) and some at the grid's faces.
    ijk = np.concatenate([rng.integers(0, 6, (500, 3)) + [10, 5, 8], [[0, 0, 0], [29, 19, 24]]])
    cross = np.array(
        [[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    )
    want = np.unique((ijk[:, None, :] + cross[None]).reshape(-1, 3), axis=0)
    want = want[np.all((want >= 0) & (want < np.array(shape)), axis=1)]
    got = _band_voxels(ijk, shape)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, want)
    assert _band_voxels(np.zeros((0, 3), np.int64), shape).shape == (0, 3)


def test_a_scan_placed_far_off_is_named_instead_of_filling_the_memory():
    """Three scans of a plane, one of them 17 m away (a registration gone wrong): the grid
    would take a trillion voxels; the error names the far scan."""
    from reconstruct import RangeGrid, ReconstructError, merge_scans

    ij = np.stack(np.meshgrid(np.arange(40), np.arange(30), indexing="ij"), -1).reshape(-1, 2)
    points = np.concatenate([ij * 0.001, np.full((len(ij), 1), 0.4)], 1)
    scans = [
        RangeGrid(f"capture/scans/00{k}.ply", points, np.arange(len(points)), (30, 40), None)
        for k in range(3)
    ]
    far = np.eye(4)
    far[:3, 3] = [10.0, 10.0, 10.0]
    with pytest.raises(ReconstructError, match=r"capture/scans/002.ply lies 17.3 m from"):
        merge_scans(scans, [np.eye(4), np.eye(4), far])


def _merge_with_prior(free_m: float):
    """The sphere grid (radius 50 mm, its front seen) merged over a prior sphere 3 mm
    larger (a visual hull's cap over it, beyond the 2 mm band), 0.5 mm voxels. The grid
    is moved off the voxel lattice's symmetry (a ray cast exactly along a lattice line
    through the sensor can miss the range surface's edges)."""
    import open3d as o3d

    from reconstruct import merge_scans
    from reconstruct._merge import SurfacePrior

    grid, centre, radius = _sphere_grid(0.0)
    world_from_scan = np.eye(4)
    world_from_scan[:3, 3] = [0.00037, -0.00021, 0.00013]
    centre = centre + world_from_scan[:3, 3]
    hull = o3d.geometry.TriangleMesh.create_sphere(radius=radius + 0.003, resolution=80)
    hull.translate(centre)
    prior = SurfacePrior(
        np.asarray(hull.vertices), np.asarray(hull.triangles), 0.1,
        lambda p: np.linalg.norm(p - centre, axis=1) < radius + 0.003,
        free_m=free_m, min_free=1,
    )  # fmt: skip
    merged = merge_scans(
        [grid], [world_from_scan], voxel_m=0.0005, truncation_voxels=4, prior=prior
    )
    v = merged.vertices - world_from_scan[:3, 3]  # the grid's frame
    r = np.linalg.norm(v - (centre - world_from_scan[:3, 3]), axis=1) * 1000
    # Facing the sensor (within 60 degrees) and inside the grid's frame (160 x 120
    # pixels, f = 600): seen well. Behind the sphere's centre: not seen.
    normal = (v - (centre - world_from_scan[:3, 3])) / (r[:, None] / 1000)
    facing = -np.einsum("ij,ij->i", normal, v / np.linalg.norm(v, axis=1, keepdims=True))
    u, w = 600 * v[:, 0] / v[:, 2] + 79.5, 600 * v[:, 1] / v[:, 2] + 59.5
    seen = (facing > 0.5) & (np.abs(u - 79.5) < 70) & (np.abs(w - 59.5) < 50)
    return merged, r, seen, v[:, 2] > 0.4 + 0.02


def test_a_surface_prior_stands_where_no_grid_saw_and_is_carved_where_they_see_behind_it():
    merged, r, front, back = _merge_with_prior(free_m=0.02)
    assert front.sum() > 1000 and back.sum() > 1000
    # Where the grid saw, its surface (the prior's cap in front of it is empty space on
    # its lines of sight); where it did not, the prior's, not a diffusion membrane.
    assert np.all(np.abs(r[front] - 50.0) < 0.5), (r[front].min(), r[front].max())
    assert np.all(np.abs(r[back] - 53.0) < 0.5), (r[back].min(), r[back].max())
    assert _boundary_edges(merged.faces) == 0
    # The part of the surface no grid saw is reported: about the back half.
    assert 0.3 < merged.filled_fraction < 0.8, merged.filled_fraction
    # Without the lines of sight, the cap stays: a second surface over the seen one.
    _, r_cap, front_cap, _ = _merge_with_prior(free_m=0.0)
    assert np.mean(np.abs(r_cap[front_cap] - 53.0) < 0.5) > 0.3
