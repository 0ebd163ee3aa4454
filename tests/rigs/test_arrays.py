"""The shared array helpers."""

from __future__ import annotations

import numpy as np
import pytest

from rigs import unique_edges, unique_pairs


def test_unique_pairs_is_numpys_unique_rows_with_the_inverse():
    rng = np.random.default_rng(5)
    faces = rng.integers(0, 400, (3000, 3))
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    want, want_inverse = np.unique(edges, axis=0, return_inverse=True)
    got, inverse = unique_pairs(edges)
    assert got.dtype == np.int64 and inverse.dtype == np.int64
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(inverse, want_inverse.reshape(-1))
    np.testing.assert_array_equal(got[inverse], edges)
    got_edges, edge_inverse = unique_edges(faces)  # the same sides, in the same order
    np.testing.assert_array_equal(got_edges, want)
    np.testing.assert_array_equal(edge_inverse, want_inverse.reshape(-1))


def test_unique_pairs_empty_and_bad_input():
    got, inverse = unique_pairs(np.zeros((0, 2), np.int32))
    assert got.shape == (0, 2) and inverse.shape == (0,)
    with pytest.raises(ValueError, match=r"expected an \(m, 2\) array, found shape \(4, 3\)"):
        unique_pairs(np.zeros((4, 3), np.int64))
    with pytest.raises(ValueError, match="non-negative"):
        unique_pairs(np.array([[0, -1]]))
