"""Grid points on a subdivision-connectivity sphere: texels, positions, resolution."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from estimate._grid import (
    finest_face_parameters,
    grid_points,
    grid_resolution,
    grid_weights,
    locate_finest,
    project_in_view,
    texel_of,
)
from reconstruct._mesh import subdivide_snapped
from rigs import CameraIntrinsics

RADIUS_M = 0.05
LEVELS = 4
INTRINSICS = CameraIntrinsics(160, 120, 200.0, 200.0, 79.5, 59.5, (-0.05, 0.02, 0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def mesh():
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=RADIUS_M, resolution=60)
    octahedron = RADIUS_M * np.array(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64
    )
    faces = np.array(
        [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    )
    return subdivide_snapped(
        octahedron,
        faces,
        np.asarray(sphere.vertices, np.float64),
        np.asarray(sphere.triangles, np.int64),
        LEVELS,
    )


def look_at(eye, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """world_from_cam of a camera at ``eye`` looking at ``target`` (z forward, y down)."""
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, y, z], 1)
    out[:3, 3] = eye
    return out


def test_finest_face_parameters_agree_with_the_mesh(mesh):
    base_face, corner_bary = finest_face_parameters(mesh)
    m0, faces = len(mesh.faces[0]), mesh.faces[-1]
    assert corner_bary.shape == (len(faces), 3, 3)
    np.testing.assert_array_equal(base_face, np.arange(len(faces)) % m0)
    np.testing.assert_allclose(corner_bary.sum(axis=2), 1.0)
    checked = 0
    for k in range(3):
        vertex = faces[:, k]
        agree = mesh.base_face[vertex] == base_face
        np.testing.assert_allclose(mesh.base_bary[vertex][agree], corner_bary[agree, k], atol=1e-15)
        checked += agree.sum()
    assert checked > 0.7 * 3 * len(faces)
    # Each corner's parameter maps (through the base face) to where the vertex sits on
    # the flat base face: a consistency check independent of base_bary.
    base = mesh.vertices[0][mesh.faces[0][base_face]]
    flat = np.einsum("fkc,fcj->fkj", corner_bary, base)
    direction = flat / np.linalg.norm(flat, axis=2, keepdims=True)
    actual = mesh.vertices[-1][faces]
    cos = np.einsum("fkj,fkj->fk", direction, actual / np.linalg.norm(actual, axis=2)[..., None])
    assert cos.min() > 0.99  # snapped radially-ish onto the sphere: same direction


def test_counts_offsets_and_texel_of_round_trip(mesh):
    m0 = len(mesh.faces[0])
    resolution = np.arange(1, m0 + 1)
    grid = grid_points(mesh, resolution=resolution)
    per_face = (resolution + 1) * (resolution + 2) // 2
    assert grid.num_points == int(np.sum(per_face))
    np.testing.assert_array_equal(np.diff(grid.face_offsets), per_face)
    for f in range(m0):
        start, stop = grid.point_range(f, f + 1)
        assert np.all(grid.base_face[start:stop] == f)
    np.testing.assert_allclose(grid.bary.sum(axis=1), 1.0)
    assert grid.bary.min() >= 0  # lattice vertices, the face's corners included
    own = texel_of(grid, grid.base_face, grid.bary)
    np.testing.assert_array_equal(own, np.arange(grid.num_points))
    ids, w = grid_weights(grid, grid.base_face, grid.bary)
    assert np.allclose(w.max(axis=1), 1.0)  # a grid point interpolates to itself


def test_interpolation_weights_reproduce_the_parameter_point(mesh):
    n = 5
    grid = grid_points(mesh, resolution=n)
    rng = np.random.default_rng(0)
    k = 20000
    face = rng.integers(0, len(mesh.faces[0]), k)
    bary = rng.dirichlet([1, 1, 1], k)
    ids, w = grid_weights(grid, face, bary)
    assert np.all(grid.base_face[ids] == face[:, None])
    assert w.min() >= 0 and np.allclose(w.sum(axis=1), 1.0)
    # Linear precision: the weights of the corners give back the point exactly, and the
    # corners are one lattice step apart (a sub-triangle of the face's N-subdivision).
    np.testing.assert_allclose(np.einsum("kt,ktj->kj", w, grid.bary[ids]), bary, atol=1e-12)
    steps = np.abs(np.diff(grid.bary[ids][:, [0, 1, 2, 0]], axis=1)[:, :, 1:]) * n
    assert np.allclose(steps.max(axis=(1, 2)), 1.0)
    # Corners and edges of the face (rounding outside by 1e-12) stay in the face.
    edge = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.5, 0], [-1e-12, 0.5, 0.5 + 1e-12]])
    ids, w = grid_weights(grid, np.zeros(len(edge), np.int64), edge)
    assert np.all(grid.base_face[ids] == 0)
    np.testing.assert_allclose(
        np.einsum("kt,ktj->kj", w, grid.bary[ids]), np.clip(edge, 0, None), atol=1e-9
    )


def test_grid_points_lie_on_the_finest_mesh(mesh):
    grid = grid_points(mesh, resolution=7)
    finest, local = locate_finest(mesh, grid.base_face, grid.bary)
    np.testing.assert_array_equal(finest, grid.finest_face)
    assert local.min() >= -1e-12 and local.max() <= 1 + 1e-12
    _, corner_bary = finest_face_parameters(mesh)
    np.testing.assert_allclose(np.einsum("ik,ikj->ij", local, corner_bary[finest]), grid.bary)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices[-1].astype(np.float32)),
        o3d.core.Tensor(mesh.faces[-1].astype(np.uint32)),
    )
    # Against the finest face itself in float64 (open3d is float32): plane distance.
    tri = mesh.vertices[-1][mesh.faces[-1][grid.finest_face]]
    facet = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    facet /= np.linalg.norm(facet, axis=1, keepdims=True)
    offset = np.einsum("ij,ij->i", grid.positions - tri[:, 0], facet)
    assert np.max(np.abs(offset)) < 1e-12
    distance = scene.compute_distance(o3d.core.Tensor(grid.positions.astype(np.float32)))
    assert np.max(distance.numpy()) < 1e-7  # float32 resolution of open3d at 5 cm
    np.testing.assert_allclose(np.linalg.norm(grid.normals, axis=1), 1.0)
    radial = grid.positions / np.linalg.norm(grid.positions, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", grid.normals, radial).min() > 0.99
    assert np.einsum("ij,ij->i", facet, radial).min() > 0.95


def _lattice_neighbour_spacing_px(grid, camera) -> float:
    """Largest projected distance between lattice-neighbouring texel centres."""
    intrinsics, world_from_cam = camera
    n = grid.face_resolution[grid.base_face].astype(float)[:, None]
    steps = [np.array([-1.0, 1.0, 0.0]), np.array([-1.0, 0.0, 1.0]), np.array([0.0, -1.0, 1.0])]
    centre = world_from_cam[:3, 3]
    cam = (grid.positions - centre) @ world_from_cam[:3, :3]
    pixels, in_view = project_in_view(intrinsics, cam)
    front = np.einsum("ij,ij->i", grid.normals, centre - grid.positions) > 0
    seen = in_view & front
    worst = 0.0
    for step in steps:
        shifted = grid.bary + step / n
        inside = shifted.min(axis=1) > 0
        a = np.flatnonzero(inside)
        b = texel_of(grid, grid.base_face[a], shifted[a])
        np.testing.assert_allclose(grid.bary[b], shifted[a], atol=1e-12)  # same orientation
        both = seen[a] & seen[b]
        if np.any(both):
            d = np.linalg.norm(pixels[a[both]] - pixels[b[both]], axis=1)
            worst = max(worst, float(d.max()))
    return worst


def test_resolution_grows_as_the_camera_comes_closer(mesh):
    results = []
    for distance in (1.2, 0.6, 0.3):
        camera = (INTRINSICS, look_at([distance, 0.2 * distance, 0.3 * distance]))
        res = grid_resolution(mesh, [camera], max_spacing_px=1.0, max_resolution=256)
        grid = grid_points(mesh, resolution=res.resolution)
        spacing = _lattice_neighbour_spacing_px(grid, camera)
        results.append((res, spacing))
        assert res.num_capped == 0
        assert 0 < res.num_unseen < len(mesh.faces[0])  # the far side is not seen
        assert spacing <= 1.01  # the bound is first order in the finest face size
        # ... and not wastefully fine: a finer-by-one grid is not needed somewhere.
        assert spacing > 0.5
        assert np.all(res.resolution[res.max_edge_px == 0] == 1)
    totals = [r.resolution.sum() for r, _ in results]
    assert totals[0] < totals[1] < totals[2]
    # Pitch in pixels scales like 1/distance: resolution roughly doubles per halving.
    seen = results[0][0].max_edge_px > 0
    ratio = results[2][0].required[seen] / results[0][0].required[seen]
    assert 3.0 < np.median(ratio) < 5.0


def test_resolution_cap_and_override(mesh):
    camera = (INTRINSICS, look_at([0.12, 0.02, 0.03]))
    res = grid_resolution(mesh, [camera], max_spacing_px=0.25, max_resolution=8)
    assert res.num_capped > 0 and res.resolution.max() == 8
    grid = grid_points(mesh, cameras=[camera], max_spacing_px=0.25, max_resolution=8)
    np.testing.assert_array_equal(grid.face_resolution, res.resolution)
    with pytest.raises(ValueError, match="resolution"):
        grid_points(mesh)
    with pytest.raises(ValueError, match=">= 1"):
        grid_points(mesh, resolution=0)
