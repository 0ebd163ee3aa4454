"""Base mesh with subdivision connectivity on an exact surface (a sphere)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from reconstruct import ReconstructError, build_base_mesh, read_subdivision_npz
from reconstruct._mesh import base_mesh_quality, encode_subdivision_npz

RADIUS_M = 0.05


@pytest.fixture(scope="module")
def sphere():
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=RADIUS_M, resolution=120)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64)


@pytest.fixture(scope="module")
def subdivided(sphere):
    return build_base_mesh(*sphere, base_faces=200, levels=3)


def test_levels_are_4_to_1_with_parents_on_edges(subdivided):
    mesh = subdivided
    for level in range(1, 4):
        assert len(mesh.faces[level]) == 4 * len(mesh.faces[level - 1])
        previous = len(mesh.vertices[level - 1])
        # Old vertices keep their positions; each new one has two parents joined by an
        # edge of the previous level.
        np.testing.assert_array_equal(mesh.vertices[level][:previous], mesh.vertices[level - 1])
        parents = mesh.parents[level - 1]
        assert len(parents) == len(mesh.vertices[level]) - previous
        f = mesh.faces[level - 1]
        edges = {
            tuple(sorted(e)) for e in np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        }
        assert all(tuple(sorted(p)) in edges for p in parents.tolist())


def test_new_vertices_are_snapped_onto_the_sphere(subdivided):
    finest = subdivided.vertices[-1]
    born = finest[len(subdivided.vertices[0]) :]  # K0's own vertices are where decimation put them
    radius = np.linalg.norm(born, axis=1)
    # The input sphere is a 120-segment polygon mesh: its faces lie within
    # r (1 - cos(pi / 120)) = 17 micrometres of the true sphere.
    assert np.max(np.abs(radius - RADIUS_M)) < 4e-5
    assert subdivided.snapped_by_ray > 0.95 * (len(finest) - len(subdivided.vertices[0]))


def test_quality_on_the_sphere(subdivided, sphere):
    quality = base_mesh_quality(subdivided, *sphere)
    assert quality["normals_within_pct"] == 100.0
    assert quality["flipped_pct"] == 0.0
    assert quality["mean_two_sided_mm"] < 0.05


def test_barycentrics_point_into_the_base_face(subdivided):
    mesh = subdivided
    assert np.all(mesh.base_bary >= -1e-12)
    np.testing.assert_allclose(mesh.base_bary.sum(axis=1), 1.0, atol=1e-12)
    corners = mesh.vertices[0][mesh.faces[0][mesh.base_face]]
    flat = np.einsum("nk,nkd->nd", mesh.base_bary, corners)
    # Radial projection of the barycentric point is the snapped vertex (a sphere centred
    # on the origin, snapped along normals that are nearly radial).
    direction = flat / np.linalg.norm(flat, axis=1, keepdims=True)
    angle = np.degrees(
        np.arccos(np.clip(np.einsum("ij,ij->i", direction, mesh.vertices[-1]) / RADIUS_M, -1, 1))
    )
    assert np.median(angle) < 1.5 and np.max(angle) < 3.0  # base edges span 22 degrees


def test_npz_round_trip(subdivided, tmp_path):
    path = tmp_path / "subdiv.npz"
    path.write_bytes(encode_subdivision_npz(subdivided))
    back = read_subdivision_npz(path)
    for a, b in zip(back.faces, subdivided.faces, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(back.vertices, subdivided.vertices, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(back.base_face, subdivided.base_face)


def test_npz_errors_name_the_file(tmp_path, subdivided):
    path = tmp_path / "subdiv.npz"
    path.write_bytes(b"not an npz")
    with pytest.raises(ReconstructError, match="subdiv.npz"):
        read_subdivision_npz(path)
    arrays = dict(np.load(_write(tmp_path / "ok.npz", subdivided)))
    del arrays["parents_2"]
    np.savez(tmp_path / "broken.npz", **arrays)
    with pytest.raises(ReconstructError, match=r"broken.npz: missing array 'parents_2'"):
        read_subdivision_npz(tmp_path / "broken.npz")


def _write(path, mesh):
    path.write_bytes(encode_subdivision_npz(mesh))
    return path


def test_bad_settings_are_named(sphere):
    with pytest.raises(ReconstructError, match="base_faces"):
        build_base_mesh(*sphere, base_faces=2)
    with pytest.raises(ReconstructError, match="levels"):
        build_base_mesh(*sphere, levels=12)
