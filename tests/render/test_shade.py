"""Pass 2 in numba against the numpy arithmetic of the estimate's report, every method."""

from __future__ import annotations

import numpy as np
import pytest

from estimate import (
    LumisphereBasis,
    SurfaceLightField,
    blend_grid_points,
    finest_face_parameters,
    grid_weights,
)
from render import subdivision_faces
from render._scene import _GridLayout, _Levels
from render._shade import Mixture, encode_srgb8, shade, srgb8_lut


def _case(method: str, rng):
    basis = LumisphereBasis.build(2)
    base_faces = np.array([[0, 1, 2], [0, 2, 3]])
    # Two levels of parents for the two-triangle square, as the subdivision numbers them.
    from reconstruct._mesh import subdivide_snapped

    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    mesh = subdivide_snapped(square, base_faces, square, base_faces, levels=2)
    faces = subdivision_faces(base_faces, mesh.parents)
    base_of, corner = finest_face_parameters(_Levels(faces))
    resolution = np.array([3, 5])
    offsets = np.concatenate([[0], np.cumsum((resolution + 1) * (resolution + 2) // 2)])
    n = int(offsets[-1])
    diffuse = rng.random(n) < 0.3
    a = int((~diffuse).sum())
    nv, q = basis.num_vertices, 3
    arrays = {
        "fair": {"values": rng.normal(0, 0.2, (a, nv, 3)).astype(np.float16)},
        "fq": {"codewords": rng.normal(0, 0.2, (7, nv, 3)).astype(np.float16),
               "indices": rng.integers(0, 7, a).astype(np.uint16)},
        "pfa": {"prototypes": rng.normal(0, 0.2, (q, nv, 3)).astype(np.float16),
                "coefficients": rng.integers(0, 256, (a, q)).astype(np.uint8)},
        "hybrid": {"prototypes": rng.normal(0, 0.2, (4, q, nv, 3)).astype(np.float16),
                   "assignments": rng.integers(0, 4, a).astype(np.uint16),
                   "coefficients": rng.integers(0, 256, (a, q)).astype(np.uint8)},
    }[method]  # fmt: skip
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    field = SurfaceLightField(
        method, 2, normals.astype(np.float32),
        rng.integers(0, 256, (n, 3)).astype(np.uint8), diffuse, arrays,
    )  # fmt: skip
    k = 4000
    face = rng.integers(0, len(faces[-1]), k)
    local = rng.dirichlet([1, 1, 1], k).astype(np.float32)
    view = rng.normal(size=(k, 3))
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    return basis, field, face, local, view, base_of, corner, resolution, offsets


@pytest.mark.parametrize("method", ["fair", "fq", "pfa", "hybrid"])
def test_numba_pass2_matches_the_reports_numpy_arithmetic(method):
    rng = np.random.default_rng(1)
    basis, field, face, local, view, base_of, corner, res, offs = _case(method, rng)
    got = shade(Mixture(field, basis), face, local, view, base_of, corner, res, offs)
    bary = np.einsum("kc,kcj->kj", local.astype(np.float64), corner[face])
    ids, weights = grid_weights(_GridLayout(res, offs), base_of[face], bary)
    expected = blend_grid_points(field, basis, ids, weights, view)
    assert got.dtype == np.float32 and np.all(got >= 0)
    np.testing.assert_allclose(got, expected, atol=2e-5)


def test_srgb_lut_rounds_as_the_exact_encoding():
    from estimate import to_srgb8

    linear = np.random.default_rng(2).random((20000, 3)).astype(np.float32) ** 3
    ours = encode_srgb8(linear, srgb8_lut())
    exact = to_srgb8(linear)
    assert np.max(np.abs(ours.astype(int) - exact.astype(int))) <= 1
    assert np.mean(ours != exact) < 0.01
