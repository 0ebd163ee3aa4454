"""The simulated range scanner against the true mesh and the true scanner poses."""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import pytest

import rigs
from rigs import encode_ply, read_ply, rotation_angle_deg, transform_points
from rigs.sim import SimRangeScanner, build_world
from tests.conftest import SMALL, rig_text


def _distance_to_mesh(vertices, faces, points):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.fixture(scope="module")
def rig():
    return rigs.parse_rig(rig_text(**SMALL), source="small-sim.toml")


@pytest.mark.parametrize("sigma", [0.0, 0.0002, 0.001])
def test_scan_points_lie_on_the_true_mesh_within_the_noise(rig, sigma):
    scanner_cfg = dataclasses.replace(rig.scanner, depth_noise_m=sigma)
    world, truth = build_world(rig)
    scanner = SimRangeScanner(world, scanner_cfg, seed=1)
    vertices, faces, _ = world.object_mesh
    all_d = []
    for i in range(len(truth.world_from_scan)):
        scan = scanner.scan(truth.world_from_scan[i], truth.world_from_scan_prior[i], scan_index=i)
        assert len(scan.points_scan) > 200
        points = transform_points(truth.world_from_scan[i], scan.points_scan)
        all_d.append(_distance_to_mesh(vertices, faces, points))
    d = np.concatenate(all_d)
    # Range noise is along the ray, so the distance to the surface is at most |noise|.
    assert np.sqrt(np.mean(d**2)) <= max(sigma, 1e-6) * 1.05
    assert np.max(d) <= 5.5 * sigma + 2e-6
    if sigma > 0:
        assert np.sqrt(np.mean(d**2)) > 0.3 * sigma


def test_dropouts_at_grazing_angles(rig):
    world, truth = build_world(rig)
    cfg = dataclasses.replace(
        rig.scanner, depth_noise_m=0.0, dropout_start_deg=50.0, dropout_end_deg=70.0
    )
    scan = SimRangeScanner(world, cfg, seed=2).scan(
        truth.world_from_scan[0], truth.world_from_scan_prior[0], scan_index=0
    )
    points = transform_points(truth.world_from_scan[0], scan.points_scan)
    closest = world.closest_surface(points)
    normals = world.normals(closest.geometry_ids, closest.primitive_ids, points)
    rays = points - truth.world_from_scan[0][:3, 3]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    incidence = np.degrees(np.arccos(np.abs(np.sum(rays * normals, axis=1))))
    assert incidence.max() <= 70.0 + 0.5
    # Compare with no dropouts: only grazing cells were dropped.
    full = dataclasses.replace(cfg, dropout_start_deg=90.0, dropout_end_deg=90.0)
    scan_all = SimRangeScanner(world, full, seed=2).scan(
        truth.world_from_scan[0], truth.world_from_scan_prior[0], scan_index=0
    )
    assert len(scan_all.points_scan) > len(scan.points_scan)


def test_scan_priors_carry_the_seeded_errors(rig):
    _, truth = build_world(rig)
    errors = rig.sim.errors
    for true, prior in zip(truth.world_from_scan, truth.world_from_scan_prior, strict=True):
        assert rotation_angle_deg(true, prior) == pytest.approx(errors.scan_prior_deg, abs=1e-9)
        centre_error = np.linalg.norm(true[:3, 3] - prior[:3, 3])
        assert centre_error == pytest.approx(errors.scan_prior_m, abs=1e-12)


def test_scan_round_trips_through_ply_with_its_range_grid(rig, tmp_path):
    world, truth = build_world(rig)
    scan = SimRangeScanner(world, rig.scanner, seed=3).scan(
        truth.world_from_scan[1], truth.world_from_scan_prior[1], scan_index=1
    )
    path = tmp_path / "scan.ply"
    path.write_bytes(
        encode_ply(scan.points_scan, grid_index=scan.grid_index, grid_shape=scan.grid_shape)
    )
    back = read_ply(path)
    assert back.grid_shape == scan.grid_shape
    assert np.array_equal(back.grid_index, scan.grid_index)
    assert np.allclose(back.vertices, scan.points_scan, atol=1e-7)  # float32 on disk
