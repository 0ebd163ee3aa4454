"""Measuring a simulated session's geometry against its truth (tests and benchmarks)."""

from __future__ import annotations

import numpy as np


def seen_by_scans(session, vertices: np.ndarray, *, within_m: float) -> np.ndarray:
    """Which of ``vertices`` (n, 3), registered world frame, lie within ``within_m`` of a
    registered scan sample, (n,) bool: the part of a merged surface the scans saw, as
    against what the merge filled."""
    from scipy.spatial import cKDTree

    from reconstruct import REGISTRATION, load_scans
    from reconstruct._stages import _read_registration
    from rigs import transform_points

    poses = _read_registration(session.path(REGISTRATION))
    samples = [
        transform_points(poses[scan.name][0], scan.points_scan)
        for scan in load_scans(session)
        if poses.get(scan.name, (None,))[0] is not None
    ]
    distance, _ = cKDTree(np.vstack(samples)).query(vertices, distance_upper_bound=within_m)
    return distance <= within_m


def distance_to_truth(session, vertices: np.ndarray, true_from_registered: np.ndarray):
    """Unsigned distance (metres) from ``vertices`` (n, 3), registered world frame, to the
    true mesh, mapped through ``true_from_registered`` (4, 4), (n,) float64."""
    import open3d as o3d

    from rigs import read_mesh

    true_v, true_f = read_mesh(session.path("ground_truth/mesh.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(true_v.astype(np.float32)), o3d.core.Tensor(true_f.astype(np.uint32))
    )
    moved = vertices @ true_from_registered[:3, :3].T + true_from_registered[:3, 3]
    return scene.compute_distance(o3d.core.Tensor(moved.astype(np.float32))).numpy().astype(float)
