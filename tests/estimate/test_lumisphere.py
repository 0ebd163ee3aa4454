"""The lumisphere basis: the octahedral map, its inverse, subdivision, location, Laplacian."""

from __future__ import annotations

import numpy as np
import pytest

from estimate import (
    EstimateError,
    LumisphereBasis,
    direction_from_octahedron,
    octahedron_from_direction,
)


@pytest.fixture(scope="module")
def basis3():
    return LumisphereBasis.build(3)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _test_directions(rng, n=2000):
    """Random directions plus the hard cases: axes, octant edges and corners, near-axes."""
    signs = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)])
    special = [np.eye(3), -np.eye(3), signs / np.sqrt(3.0)]
    for i, j in [(0, 1), (1, 2), (0, 2)]:
        for si in (1, -1):
            for sj in (1, -1):
                e = np.zeros(3)
                e[i], e[j] = si, sj
                special.append(_unit(e)[None])
    special.append(_unit([[1.0, 1e-9, 0.0], [1e-12, -1.0, 1e-12], [0.3, 0.0, -0.95]]))
    return np.concatenate([_unit(rng.normal(size=(n, 3)))] + special)


def test_map_and_inverse_round_trip():
    rng = np.random.default_rng(0)
    w = _test_directions(rng)
    p = octahedron_from_direction(w)
    np.testing.assert_allclose(np.abs(p).sum(axis=1), 1.0, atol=1e-15)
    assert np.all((np.sign(p) == np.sign(w)) | (np.abs(w) < 1e-300))
    back = direction_from_octahedron(p)
    assert np.max(np.abs(back - w)) < 1e-10
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-15)


def test_inverse_then_map_on_octahedron_points():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(1000, 3))
    p /= np.abs(p).sum(axis=1, keepdims=True)
    assert np.max(np.abs(octahedron_from_direction(direction_from_octahedron(p)) - p)) < 1e-12


def test_map_rejects_bad_input():
    with pytest.raises(EstimateError, match="directions"):
        octahedron_from_direction(np.zeros((2, 3)))
    with pytest.raises(EstimateError, match=r"\(m, 3\)"):
        octahedron_from_direction(np.ones((3, 2)))
    with pytest.raises(EstimateError, match="points"):
        direction_from_octahedron(np.zeros((1, 3)))
    assert issubclass(EstimateError, ValueError)


@pytest.mark.parametrize("s", [0, 1, 2, 3, 4])
def test_counts_and_topology(s):
    basis = LumisphereBasis.build(s)
    v, f = basis.num_vertices, len(basis.faces)
    assert v == 4 * 4**s + 2 and f == 8 * 4**s
    assert basis.faces.dtype == np.int32 and basis.faces.shape == (f, 3)
    edges = np.unique(
        np.sort(
            np.concatenate(
                [basis.faces[:, [0, 1]], basis.faces[:, [1, 2]], basis.faces[:, [2, 0]]]
            ),
            1,
        ),
        axis=0,
    )
    assert v - len(edges) + f == 2  # a closed sphere
    assert len(np.unique(np.sort(basis.faces, axis=1), axis=0)) == f
    np.testing.assert_allclose(np.abs(basis.vertices_oct).sum(axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(basis.directions, axis=1), 1.0, atol=1e-15)
    # Counter-clockwise seen from outside, and planar subdivision: equal-area faces.
    x = basis.vertices_oct[basis.faces]
    normal = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    assert np.all(np.sum(normal * x.mean(axis=1), axis=1) > 0)
    area = np.linalg.norm(normal, axis=1)
    np.testing.assert_allclose(area, area[0])
    assert len(basis.vertex_pairs) == v + len(edges)


def test_nested_vertex_order():
    coarse, fine = LumisphereBasis.build(2), LumisphereBasis.build(3)
    np.testing.assert_array_equal(fine.vertices_oct[: coarse.num_vertices], coarse.vertices_oct)


def test_locate_reproduces_h(basis3):
    rng = np.random.default_rng(2)
    w = _test_directions(rng, 5000)
    p = octahedron_from_direction(w)
    for dtype, tol in [(np.float64, 1e-13), (np.float32, 2e-7)]:
        ids, weights = basis3.locate(w, dtype=dtype)
        assert ids.dtype == np.int32 and weights.dtype == dtype
        assert np.all(weights >= 0)
        np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=tol)
        rebuilt = np.einsum("mt,mtk->mk", weights.astype(np.float64), basis3.vertices_oct[ids])
        assert np.max(np.abs(rebuilt - p)) < tol
        # The three vertices are one face of the subdivided octahedron.
        faces = {tuple(sorted(f)) for f in basis3.faces.tolist()}
        assert all(tuple(sorted(t)) in faces for t in ids[:500].tolist())


def test_locate_at_a_vertex_gives_weight_one(basis3):
    ids, weights = basis3.locate(basis3.directions, dtype=np.float64)
    top = np.argmax(weights, axis=1)
    rows = np.arange(basis3.num_vertices)
    np.testing.assert_array_equal(ids[rows, top], rows)
    np.testing.assert_allclose(weights[rows, top], 1.0, atol=1e-12)


def test_linear_function_on_the_octahedron_is_reproduced(basis3):
    rng = np.random.default_rng(3)
    a, c = rng.normal(size=(3, 2)), rng.normal(size=2)
    values = basis3.vertices_oct @ a + c  # (V, 2): linear in the octahedron position
    w = _test_directions(rng, 3000)
    ids, weights = basis3.locate(w, dtype=np.float64)
    got = basis3.evaluate(values, ids, weights)
    expected = octahedron_from_direction(w) @ a + c
    assert np.max(np.abs(got - expected)) < 1e-12


def test_evaluate_one_lumisphere_per_point(basis3):
    rng = np.random.default_rng(4)
    values = rng.normal(size=(5, basis3.num_vertices, 3)).astype(np.float32)
    w = _unit(rng.normal(size=(40, 3)))
    point = rng.integers(0, 5, 40)
    ids, weights = basis3.locate(w)
    got = basis3.evaluate(values, ids, weights, point_index=point)
    for j in range(40):
        one = basis3.evaluate(values[point[j]], ids[j : j + 1], weights[j : j + 1])
        np.testing.assert_allclose(got[j], one[0], rtol=1e-6)
    with pytest.raises(EstimateError, match="point_index"):
        basis3.evaluate(values, ids, weights)
    with pytest.raises(EstimateError, match="values"):
        basis3.evaluate(values[:, :10], ids, weights, point_index=point)


def test_umbrella_laplacian(basis3):
    lap = basis3.laplacian
    v = basis3.num_vertices
    assert lap.shape == (v, v) and lap.format == "csr" and lap.dtype == np.float64
    np.testing.assert_allclose(np.asarray(lap.sum(axis=1)).ravel(), 0.0, atol=1e-14)
    np.testing.assert_allclose(lap @ np.full(v, 2.5), 0.0, atol=1e-13)
    np.testing.assert_allclose(lap.diagonal(), -1.0)
    # Off-diagonal entries are 1/degree, on the mesh's edges only; degrees 4 or 6.
    dense = lap.toarray()
    off = dense - np.diag(np.diag(dense))
    degree = np.count_nonzero(off, axis=1)
    assert set(degree.tolist()) == {4, 6}
    np.testing.assert_allclose(off.sum(axis=1), 1.0)
    # The thin-plate Gram's pseudo-inverse is one on the complement of the constants.
    t, g = basis3.thin_gram.toarray(), basis3.thin_gram_pinv
    np.testing.assert_allclose(t @ g @ t, t, atol=1e-10 * np.abs(t).max())
    np.testing.assert_allclose(g @ np.ones(v), 0.0, atol=1e-8 * np.abs(g).max())


def test_pair_ids(basis3):
    pairs = basis3.vertex_pairs
    got = basis3.pair_ids(pairs[:, 1], pairs[:, 0])
    np.testing.assert_array_equal(got, np.arange(len(pairs)))
    with pytest.raises(EstimateError, match="triangle"):
        basis3.pair_ids(np.array([0]), np.array([1]))  # the -x and -y axes: far apart at s = 3


def test_build_rejects_bad_subdivision():
    with pytest.raises(EstimateError, match="subdivision"):
        LumisphereBasis.build(-1)
    with pytest.raises(EstimateError, match="subdivision"):
        LumisphereBasis.build(2.0)
