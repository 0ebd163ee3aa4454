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


def _grid(n: int):
    """A flat n x n grid of unit squares, two triangles each, facing +z."""
    ij = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1)
    vertices = np.concatenate([ij.reshape(-1, 2), np.zeros(((n + 1) ** 2, 1))], 1).astype(float)
    k = np.arange(n + 1).reshape(1, -1) + (n + 1) * np.arange(n + 1).reshape(-1, 1)
    a, b, c, d = k[:-1, :-1].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel(), k[:-1, 1:].ravel()
    return vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _folded(v, v_flat, faces, normals, middle):
    from reconstruct._mesh import _face_normals

    n_snap, n_flat = _face_normals(v, faces), _face_normals(v_flat, faces)
    reference = np.einsum("ij,ijk->ik", ~middle[faces], normals[faces])
    return (np.einsum("ij,ij->i", n_snap, n_flat) <= 0) & (
        np.einsum("ij,ij->i", n_snap, reference) <= 0
    )


def test_the_fold_repair_looks_only_around_what_it_moved_and_ends_unfolded():
    """One level of a flat grid whose new vertices were thrown about sideways (half of
    its faces fold): the local repair leaves no fold and gives the same positions as
    sweeping the whole level every pass, each vertex moved at most twice."""
    from reconstruct._mesh import _face_normals, _unflip
    from rigs import unique_edges

    v0, f0 = _grid(12)
    edges, inverse = unique_edges(f0)
    inverse = inverse.reshape(3, -1).T
    n = len(v0)
    new = n + np.arange(len(edges))
    e01, e12, e20 = (new[inverse[:, k]] for k in range(3))
    a, b, c = f0.T
    children = ([a, e01, e20], [e01, b, e12], [e20, e12, c], [e01, e12, e20])
    faces = np.concatenate([np.stack(t, 1) for t in children])
    mid = (v0[edges[:, 0]] + v0[edges[:, 1]]) / 2
    v_flat = np.vstack([v0, mid])
    rng = np.random.default_rng(3)
    snapped = v_flat.copy()
    snapped[n:, :2] += rng.normal(0, 0.45, (len(mid), 2))
    fallback = v_flat.copy()
    fallback[n:, :2] += rng.normal(0, 0.2, (len(mid), 2))
    up = np.tile([0.0, 0.0, 1.0], (len(v_flat), 1))
    assert _folded(snapped, v_flat, faces, up, np.zeros(len(up), bool)).mean() > 0.2

    local = snapped.copy()
    middle = _unflip(local, v_flat, faces, n, up.copy(), (fallback, up.copy()))
    assert not np.any(_folded(local, v_flat, faces, up, middle))
    # Every vertex is where it was snapped, at its fallback or at its midpoint.
    at = [np.all(local[n:] == p[n:], axis=1) for p in (snapped, fallback, v_flat)]
    assert np.all(at[0] | at[1] | at[2])
    assert np.all(at[2][middle[n:]]) and 0 < middle.sum() < len(mid)

    # The reference: every face of the level looked at on every pass.
    sweep, stage = snapped.copy(), np.zeros(len(snapped), np.int8)
    while True:
        bad = _folded(sweep, v_flat, faces, up, stage == 2) | (
            np.linalg.norm(_face_normals(sweep, faces), axis=1) <= 1e-14
        )
        culprits = np.unique(faces[bad])
        culprits = culprits[(culprits >= n) & (stage[culprits] < 2)]
        if len(culprits) == 0:
            break
        one, two = culprits[stage[culprits] == 0], culprits[stage[culprits] == 1]
        sweep[one], sweep[two] = fallback[one], v_flat[two]
        stage[culprits] += 1
    np.testing.assert_array_equal(local, sweep)


def test_a_corner_of_k0_poked_through_its_neighbours_is_moved_back(sphere):
    """A vertex of a decimated sphere carried across its neighbour folds the faces around
    it; unfold moves it back onto the sphere, and leaves a good K0 alone."""
    from reconstruct._mesh import _scene, decimate
    from reconstruct._unfold import FOLDED_COS, facing, unfold

    scene = _scene(*sphere)
    vertices, faces = decimate(*sphere, 200)
    same_v, same_f, report = unfold(vertices, faces, scene)
    assert report["folded_before"] == report["folded_after"] == 0
    np.testing.assert_array_equal(same_f, faces)
    # Vertex 0 carried across one of its neighbours, on the sphere: the faces on its far
    # side now lie over their neighbours.
    poked = vertices.copy()
    neighbour = next(int(x) for t in faces if 0 in t for x in t if x != 0)
    beyond = vertices[neighbour] + 0.6 * (vertices[neighbour] - vertices[0])
    poked[0] = RADIUS_M * beyond / np.linalg.norm(beyond)
    assert np.sum(facing(scene, poked, faces) < FOLDED_COS) >= 2
    mended_v, mended_f, report = unfold(poked, faces, scene)
    assert report["folded_before"] >= 2 and report["folded_after"] == 0
    assert report["moves"] >= 1
    assert abs(np.linalg.norm(mended_v[0]) - RADIUS_M) < 1e-4


def test_a_boundary_that_does_not_close_is_no_disc():
    from reconstruct._unfold import _boundary_loop

    # Faces with a repeated vertex among them (decimating the visual hull of the real
    # templeRing left such a region): their boundary edges do not chain into a loop,
    # which raised a KeyError before.
    assert _boundary_loop([[4, 5, 4], [3, 4, 5], [3, 2, 4], [4, 5, 5]]) is None
    assert _boundary_loop([[0, 1, 2], [1, 2, 3]]) is None  # opposite orientations
    # The same pair consistently oriented is a disc: its loop 0 -> 1 -> 3 -> 2.
    loop = _boundary_loop([[0, 1, 2], [2, 1, 3]])
    start = loop.index(0)
    assert loop[start:] + loop[:start] == [0, 1, 3, 2]
