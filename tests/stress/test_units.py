"""The geometry stages in millimetres against metres: the same merge, the same base mesh
(every length x 1000, nothing else changed). Registration: ``test_register.py``; grid
points and samples: ``test_views.py``."""

from __future__ import annotations

import numpy as np
import pytest

from reconstruct import build_base_mesh, merge_scans
from tests.stress._synthetic import scans


@pytest.fixture(scope="module")
def merged():
    """unit -> MergeResult of the three bumpy scans at their true poses."""
    out = {}
    for unit in (1.0, 1000.0):
        grids, truth = scans("bumps", unit=unit)
        out[unit] = merge_scans(grids, truth)
    return out


def test_the_merge_is_the_same_in_millimetres(merged):
    """The voxel is the median sample spacing, the band and the weights are counted in
    voxels and cells: the same surface, to float rounding."""
    m, mm = merged[1.0], merged[1000.0]
    assert mm.voxel_m == pytest.approx(1000 * m.voxel_m, rel=1e-9)
    assert len(mm.faces) == len(m.faces) and np.array_equal(mm.faces, m.faces)
    # The ray casts run in float32: some 3e-5 of a voxel apart.
    np.testing.assert_allclose(mm.vertices, 1000 * m.vertices, atol=1e-4 * mm.voxel_m)


def test_the_base_mesh_is_the_same_in_millimetres(merged):
    """Quadric decimation is not scale-free by itself (its thresholds underflow for
    sub-millimetre edges in metres): it runs at a fixed size, whatever the unit."""
    m = merged[1.0]
    small = build_base_mesh(m.vertices, m.faces, base_faces=60, levels=2)
    large = build_base_mesh(1000 * m.vertices, m.faces, base_faces=60, levels=2)
    assert [len(f) for f in small.faces] == [len(f) for f in large.faces]
    assert np.array_equal(small.faces[0], large.faces[0])
    scale = np.ptp(m.vertices, axis=0).max()
    for a, b in zip(small.vertices, large.vertices, strict=True):
        np.testing.assert_allclose(b, 1000 * a, atol=1e-6 * 1000 * scale)
