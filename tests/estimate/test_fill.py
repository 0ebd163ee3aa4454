"""Hole filling: unseen grid points get a diffused median and their nearest seen point's
view-dependent part."""

from __future__ import annotations

import numpy as np

from estimate._fill import fill_unseen


def _plane(size=30):
    x, y = np.meshgrid(np.arange(size), np.arange(size))
    return np.stack([x.ravel(), y.ravel(), np.zeros(size * size)], 1) * 1e-3  # 1 mm apart


def test_a_hole_in_a_linear_ramp_is_filled_with_the_ramp():
    points = _plane()
    truth = np.stack([points[:, 0] * 10, 0.2 + points[:, 1] * 5, np.full(len(points), 0.5)], 1)
    hole = np.linalg.norm(points[:, :2] - 0.015, axis=1) < 0.006
    medians = np.where(hole[:, None], 0.0, truth).astype(np.float32)
    result = fill_unseen(points, ~hole, medians, np.zeros(len(points), bool), {})
    assert result.filled == hole.sum() > 100
    # The mean of symmetric neighbours of a linear function is the function: the hole's
    # interior matches the ramp; only the rim's lopsided neighbourhoods differ a little.
    err = np.abs(result.medians[hole] - truth[hole])
    assert err.max() < 0.01 and np.median(err) < 0.002
    np.testing.assert_array_equal(result.medians[~hole], medians[~hole])


def test_view_dependent_rows_come_from_the_nearest_seen_point():
    points = _plane(10)
    seen = points[:, 0] < 0.0045  # the left half was photographed
    active = seen & (points[:, 1] < 0.0045)  # of which the lower half is not diffuse
    rows = {"coefficients": np.arange(active.sum() * 3, dtype=np.uint8).reshape(-1, 3)}
    result = fill_unseen(points, seen, np.ones((100, 3)), active, rows)
    # Unseen points on the lower right copy the row of the seen point left of them;
    # those on the upper right copy a median-only point and stay median only.
    assert np.array_equal(result.active, active | (~seen & (points[:, 1] < 0.0045)))
    row_of = np.cumsum(active) - 1
    for p in np.flatnonzero(result.active & ~seen):
        source = np.flatnonzero(seen)[np.argmin(np.linalg.norm(points[seen] - points[p], axis=1))]
        got = result.per_point["coefficients"][np.cumsum(result.active)[p] - 1]
        np.testing.assert_array_equal(got, rows["coefficients"][row_of[source]])


def test_an_island_with_no_seen_neighbour_takes_the_nearest_seen_median():
    points = np.vstack([_plane(6), _plane(3) + [0.1, 0.0, 0.0]])  # island 10 cm away
    seen = np.r_[np.ones(36, bool), np.zeros(9, bool)]
    medians = np.r_[np.full((36, 3), 0.3), np.zeros((9, 3))]
    result = fill_unseen(points, seen, medians, np.zeros(45, bool), {}, neighbours=4)
    np.testing.assert_allclose(result.medians[36:], 0.3, atol=1e-6)
    assert np.all(np.isfinite(result.medians))


def test_nothing_unseen_or_nothing_seen_changes_nothing():
    points = _plane(4)
    medians = np.random.default_rng(0).random((16, 3)).astype(np.float32)
    for seen in (np.ones(16, bool), np.zeros(16, bool)):
        result = fill_unseen(points, seen, medians, seen.copy(), {})
        assert result.filled == 0
        np.testing.assert_array_equal(result.medians, medians)


def test_unseen_points_whose_neighbours_are_all_unseen_and_closed_take_the_nearest_seen_median():
    # On a reconstructed mesh a tight cluster of unseen points can be each other's only
    # neighbours while a point next to it counts them among its own and touches the seen
    # part: connected, but nothing flows from the seen medians into the cluster, so the
    # harmonic system is singular there (found by bench_pipeline on the simulated
    # gantry's base mesh: "medians: expected finite linear colours, found NaN").
    x = np.r_[0.0, 1.0, 2.0, 3.0, 4.49, 6.0, 6.01, 6.02, 6.03, 6.04] * 1e-3  # metres
    points = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    seen = np.r_[np.ones(4, bool), np.zeros(6, bool)]
    medians = np.zeros((10, 3))
    medians[:4] = np.array([0.1, 0.2, 0.3, 0.4])[:, None]
    result = fill_unseen(points, seen, medians, np.zeros(10, bool), {}, neighbours=4)
    assert np.all(np.isfinite(result.medians))
    # The cluster takes its nearest seen point's median (x = 3 mm); the bridge at 4.49 mm
    # is the mean of its four neighbours: the seen point at 3 mm and three of the cluster.
    np.testing.assert_allclose(result.medians[5:], 0.4, atol=1e-6)
    np.testing.assert_allclose(result.medians[4], 0.4, atol=1e-6)
    assert result.filled == 6
