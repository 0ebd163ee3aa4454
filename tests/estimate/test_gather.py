"""Data lumispheres from a simulated capture, checked against the world's exact radiance."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import open3d as o3d
import pytest

import rigs
from capture import CaptureConfig, run_capture
from estimate import grid_points
from estimate._gather import (
    PhotoError,
    backfacing_cameras,
    check_photos,
    default_depth_tolerance,
    depth_edges,
    depth_images,
    gather,
    load_photo,
)
from reconstruct import ReconstructError, build_base_mesh, read_cameras
from rigs import linear_to_srgb, read_ply
from rigs.sim import build_world
from tests.conftest import SMALL, write_rig

NUM_SHOTS = 12


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A 160x120, 12-photo capture; grid points on a subdivision of the true mesh."""
    folder = tmp_path_factory.mktemp("gather")
    rig = rigs.load_rig(write_rig(folder / "rigs", "sim.toml", **SMALL, num_shots=str(NUM_SHOTS)))
    session = folder / "session"
    run_capture(session, rig, CaptureConfig(scans=False))
    world, _ = build_world(rig)
    cameras, images, _, _ = read_cameras(session, "ground_truth/cameras.json")
    obj = read_ply(session / "ground_truth/mesh.ply")
    platform = read_ply(session / "ground_truth/platform.ply")
    mesh = build_base_mesh(obj.vertices, obj.faces, base_faces=1000, levels=2)
    grid = grid_points(mesh, resolution=3)
    depths = depth_images(
        cameras, [(mesh.vertices[-1], mesh.faces[-1]), (platform.vertices, platform.faces)]
    )
    tolerance = default_depth_tolerance(grid, cameras)
    paths = [session / image for image in images]
    lumispheres, stats = gather(grid, cameras, paths, depths, depth_tolerance_m=tolerance)
    return {
        "session": session,
        "rig": rig,
        "world": world,
        "cameras": cameras,
        "paths": paths,
        "mesh": mesh,
        "platform": platform,
        "grid": grid,
        "depths": depths,
        "tolerance": tolerance,
        "lumispheres": lumispheres,
        "stats": stats,
    }


def _sample_points(scene):
    lum = scene["lumispheres"]
    point = np.repeat(np.arange(len(lum.offsets) - 1), np.diff(lum.offsets))
    return point, scene["grid"].positions[point]


def test_colours_agree_with_the_exact_radiance(scene):
    lum, world = scene["lumispheres"], scene["world"]
    _, points = _sample_points(scene)
    assert len(points) > 10_000
    # The grid lies on the finest mesh (chords of the true surface, 0.1 mm inside it);
    # the world's radiance is evaluated on the true surface next to it.
    surface = world.closest_surface(points)
    assert np.max(surface.distances) < 5e-4
    truth = world.radiance(surface.points, lum.directions.astype(np.float64))
    expected = linear_to_srgb(truth * scene["rig"].camera.exposure) * 255
    found = linear_to_srgb(lum.colors.astype(np.float64)) * 255
    error = found - expected
    # Photos: 4 jittered samples per pixel, Gaussian noise of 1 level, 8-bit rounding;
    # the bilinear sample at the point's projection spreads that over a pixel and a
    # half (1.6 mm here) of a glossy, spatially varying material. Noise alone gives a
    # median |error| of 0.67 levels; an error of one pixel in the projection gives
    # several levels (the highlights move).
    assert np.all(np.abs(np.median(error, axis=0)) < 0.5)  # no bias, in 0-255 sRGB levels
    assert np.median(np.abs(error)) < 1.6
    assert np.percentile(np.abs(error), 90) < 6.0
    assert np.percentile(np.abs(error), 99) < 25.0


def test_no_sample_comes_from_a_camera_that_cannot_see_the_point(scene):
    lum, world, cameras = scene["lumispheres"], scene["world"], scene["cameras"]
    _, points = _sample_points(scene)
    surface = world.closest_surface(points)
    normals = world.normals(surface.geometry_ids, surface.primitive_ids, surface.points)
    start = surface.points + 1e-5 * normals
    centres = np.array([cameras[j][1][:3, 3] for j in lum.photo_ids])
    rays = np.concatenate([start, centres - start], axis=1).astype(np.float32)
    # The true object and platform, exactly as the photos were rendered.
    occluded = world._scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0)
    assert int(occluded.numpy().sum()) == 0
    # ... and the test had work to do: points hidden by other parts were rejected.
    stats = scene["stats"]
    assert stats.occluded.sum() > 500 and stats.edge.sum() > 1000


def test_directions_are_unit_and_point_at_the_camera(scene):
    lum, cameras = scene["lumispheres"], scene["cameras"]
    _, points = _sample_points(scene)
    assert lum.directions.dtype == np.float32 and lum.colors.dtype == np.float32
    assert lum.photo_ids.dtype == np.int32 and lum.offsets.dtype == np.int64
    np.testing.assert_allclose(np.linalg.norm(lum.directions, axis=1), 1.0, atol=1e-6)
    centres = np.array([cameras[j][1][:3, 3] for j in lum.photo_ids])
    towards = centres - points
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    assert np.max(np.linalg.norm(towards - lum.directions, axis=1)) < 1e-6
    # Front-facing by the grid's normals.
    point, _ = _sample_points(scene)
    normals = scene["grid"].normals[point]
    assert np.einsum("ij,ij->i", normals, lum.directions).min() > 0


def test_samples_are_sorted_and_statistics_add_up(scene):
    lum, stats, grid = scene["lumispheres"], scene["stats"], scene["grid"]
    assert lum.offsets[0] == 0 and lum.offsets[-1] == len(lum.colors)
    assert np.all(np.diff(lum.offsets) >= 0)
    assert len(lum.offsets) == grid.num_points + 1
    point, _ = _sample_points(scene)
    order = point.astype(np.int64) * NUM_SHOTS + lum.photo_ids
    assert np.all(np.diff(order) > 0)  # by point, then photo; no duplicates
    total = (
        stats.backfacing
        + stats.frustum
        + stats.edge
        + stats.occluded
        + stats.off_surface
        + stats.kept
    )
    np.testing.assert_array_equal(total, grid.num_points)
    np.testing.assert_array_equal(stats.kept, np.bincount(lum.photo_ids, minlength=NUM_SHOTS))
    summary = stats.summary()
    assert summary["kept"] == len(lum.colors) and summary["num_cameras"] == NUM_SHOTS
    assert stats.off_surface.sum() < 0.01 * stats.kept.sum()


def test_chunks_of_base_faces_give_the_same_samples(scene):
    grid, lum = scene["grid"], scene["lumispheres"]
    m0 = len(grid.face_resolution)
    photos = [load_photo(p) for p in scene["paths"]]
    parts = []
    for faces in ((0, m0 // 3), (m0 // 3, m0)):
        start, stop = grid.point_range(*faces)
        part, stats = gather(
            grid,
            scene["cameras"],
            lambda j: photos[j],
            scene["depths"],
            depth_tolerance_m=scene["tolerance"],
            point_range=(start, stop),
        )
        assert stats.num_points == stop - start and len(part.offsets) == stop - start + 1
        parts.append(part)
    np.testing.assert_array_equal(
        np.concatenate([parts[0].offsets[:-1], parts[1].offsets + parts[0].offsets[-1]]),
        lum.offsets,
    )
    for name in ("directions", "colors", "photo_ids"):
        np.testing.assert_array_equal(
            np.concatenate([getattr(p, name) for p in parts]), getattr(lum, name)
        )


def test_backfacing_cameras_never_cull_a_camera_that_sees_a_point():
    # Random patches (a cap of a sphere, normals within a cone) and cameras all round:
    # a culled camera must see every point from behind (brute force), and the bound must
    # cull (a camera straight behind a narrow patch, and some of the random ones).
    rng = np.random.default_rng(3)
    culled_total = 0
    for trial in range(200):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        spread = rng.uniform(0.02, 1.2)  # radians, the patch's angular size on a unit sphere
        directions = axis + spread * rng.normal(size=(50, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        positions = directions * rng.uniform(0.05, 0.2)
        normals = directions
        centres = rng.normal(size=(64, 3)) * rng.uniform(0.1, 2.0)
        culled = backfacing_cameras(positions, normals, centres)
        facing = np.einsum("pj,cpj->cp", normals, centres[:, None, :] - positions[None]) > 0
        assert not np.any(culled & facing.any(axis=1)), f"trial {trial}: culled a camera that sees"
        culled_total += int(culled.sum())
        if spread < 0.3:  # a narrow patch is culled for a camera straight behind it
            assert backfacing_cameras(positions, normals, -3.0 * axis[None])[0]
    assert culled_total > 0.03 * 200 * 64
    # Normals all round (a closed surface): no cone, nothing culled.
    directions = rng.normal(size=(100, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    assert not backfacing_cameras(directions, directions, rng.normal(size=(20, 3)) * 5).any()


def test_the_bilinear_kernel_equals_the_numpy_reference_to_the_bit():
    from estimate._gather import _bilinear, _bilinear_numpy

    rng = np.random.default_rng(5)
    photo = rng.random((48, 64, 3), dtype=np.float32)
    depth = rng.random((48, 64), dtype=np.float32)
    # Random points, integer points and the last valid cell's corner.
    u = np.concatenate([rng.uniform(0, 62.999, 500), np.arange(63.0), [62.999999]])
    v = np.concatenate([rng.uniform(0, 46.999, 500), np.arange(63.0) % 47, [46.999999]])
    for image in (photo, depth, photo[:, ::-1]):  # a non-contiguous view too
        got, want = _bilinear(image, u, v), _bilinear_numpy(image, u, v)
        assert got.dtype == want.dtype == np.float32 and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    assert _bilinear(photo, u[:0], v[:0]).shape == (0, 3)


def test_camera_cull_leaves_the_samples_unchanged(scene):
    grid = scene["grid"]
    photos = [load_photo(p) for p in scene["paths"]]
    m0 = len(grid.face_resolution)
    for first in range(0, m0, m0 // 8):
        start, stop = grid.point_range(first, min(m0, first + m0 // 8))
        got = {}
        for cull in (False, True):
            got[cull] = gather(
                grid, scene["cameras"], lambda j: photos[j], scene["depths"],
                depth_tolerance_m=scene["tolerance"], point_range=(start, stop),
                cull_cameras=cull,
            )  # fmt: skip
        for name in ("offsets", "directions", "colors", "photo_ids"):
            np.testing.assert_array_equal(getattr(got[True][0], name), getattr(got[False][0], name))
        for name in ("backfacing", "frustum", "edge", "occluded", "off_surface", "kept"):
            np.testing.assert_array_equal(getattr(got[True][1], name), getattr(got[False][1], name))


def test_depth_images_are_z_depths_of_the_scene(scene):
    world, cameras = scene["world"], scene["cameras"]
    intrinsics, world_from_cam = cameras[3]
    depth = scene["depths"][3]
    assert depth.shape == (intrinsics.height, intrinsics.width) and depth.dtype == np.float32
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    rays = intrinsics.pixel_rays(np.column_stack([u.ravel(), v.ravel()]).astype(float))
    hits = world.cast_rays(
        np.broadcast_to(world_from_cam[:3, 3], rays.shape), rays @ world_from_cam[:3, :3].T
    )
    truth = (hits.distances * rays[:, 2]).reshape(depth.shape)
    both = np.isfinite(truth) & np.isfinite(depth)
    # Same background; depths within the finest mesh's distance from the true surface.
    assert np.mean(np.isfinite(truth) == np.isfinite(depth)) > 0.99
    assert np.median(np.abs(depth[both] - truth[both])) < 2e-4
    # Downsampled: the centre of each 2 x 2 block, (ceil(h/2), ceil(w/2)).
    half = depth_images([cameras[3]], [(world.object_mesh[0], world.object_mesh[1])], downsample=2)[
        0
    ]
    assert half.shape == (60, 80)
    full = depth_images([cameras[3]], [(world.object_mesh[0], world.object_mesh[1])])[0]
    block = full.reshape(60, 2, 80, 2)
    inside = np.all(np.isfinite(block), axis=(1, 3)) & np.isfinite(half)
    lo, hi = block.min(axis=(1, 3)), block.max(axis=(1, 3))
    assert np.all((half[inside] >= lo[inside] - 1e-6) & (half[inside] <= hi[inside] + 1e-6))


def test_downsampled_depth_images_keep_a_subset_of_visible_samples(scene):
    coarse = depth_images(
        scene["cameras"],
        [
            (scene["mesh"].vertices[-1], scene["mesh"].faces[-1]),
            (scene["platform"].vertices, scene["platform"].faces),
        ],
        downsample=2,
    )
    photos = [load_photo(p) for p in scene["paths"]]
    lum, stats = gather(
        scene["grid"],
        scene["cameras"],
        lambda j: photos[j],
        coarse,
        depth_tolerance_m=2 * scene["tolerance"],
    )
    # Fewer samples (a block of 2-pixel depth cells reaches further), nearly all of
    # which the full-resolution test keeps too.
    full = scene["lumispheres"]

    def key(lum):
        point = np.repeat(np.arange(len(lum.offsets) - 1), np.diff(lum.offsets))
        return point * 100 + lum.photo_ids

    assert 0.5 * len(full.colors) < len(lum.colors) < len(full.colors)
    assert np.mean(np.isin(key(lum), key(full))) > 0.97


def test_depth_edges_separate_slopes_from_steps():
    f = 350.0
    v, u = np.mgrid[0:40, 0:40].astype(np.float64)
    # A plane seen at 75 degrees: depth grows by z tan(75) / f per pixel, continuous.
    slope = 0.5 * np.exp(np.tan(np.radians(75)) / f * u)
    assert not depth_edges(slope.astype(np.float32), f, max_slope_deg=80).any()
    assert depth_edges(slope.astype(np.float32), f, max_slope_deg=70).all()
    step = np.full((40, 40), 0.5, np.float32)
    step[:, 20:] = 0.52
    step[30:, :] = np.inf
    edges = depth_edges(step, f, max_slope_deg=80)
    assert edges[:30, 19:21].all() and not edges[:29, :19].any() and not edges[:29, 21:].any()
    assert edges[29:31, :].all() and not edges[31:, :].any()


def test_missing_or_wrong_sized_photo_is_a_clear_error(scene, tmp_path):
    paths = list(scene["paths"])
    kwargs = {"depth_tolerance_m": scene["tolerance"]}
    missing = tmp_path / "0003.png"
    paths[3] = missing
    check_photos(scene["paths"], scene["cameras"])
    with pytest.raises(PhotoError, match="0003.png: photo missing"):
        check_photos(paths, scene["cameras"])
    with pytest.raises(PhotoError, match="0003.png: photo missing"):
        gather(scene["grid"], scene["cameras"], paths, scene["depths"], **kwargs)
    image = cv2.imread(str(scene["paths"][3]))
    cv2.imwrite(str(missing), cv2.resize(image, (80, 60)))
    with pytest.raises(PhotoError, match=r"0003.png: expected 160x120 .* found 80x60"):
        check_photos(paths, scene["cameras"])
    with pytest.raises(PhotoError, match=r"0003.png: expected 160x120 .* found 80x60"):
        gather(scene["grid"], scene["cameras"], paths, scene["depths"], **kwargs)
    with pytest.raises(PhotoError, match=r"photo \d+: expected 160x120x3, found 60x80x3"):
        gather(
            scene["grid"],
            scene["cameras"],
            lambda j: np.zeros((60, 80, 3), np.float32),
            scene["depths"],
            point_range=scene["grid"].point_range(0, 50),
            **kwargs,
        )
    sixteen = tmp_path / "sixteen.png"
    cv2.imwrite(str(sixteen), image.astype(np.uint16) * 257)
    np.testing.assert_allclose(load_photo(sixteen), load_photo(scene["paths"][3]), atol=1e-6)
    shutil.rmtree(tmp_path, ignore_errors=True)


def test_read_cameras_rejects_a_bad_file(tmp_path):
    (tmp_path / "cameras.json").write_text('{"schema": 2}')
    with pytest.raises(ReconstructError, match="cameras.json: schema: expected 1, found 2"):
        read_cameras(tmp_path, "cameras.json")
    (tmp_path / "cameras.json").write_text("{not json")
    with pytest.raises(ReconstructError, match="cameras.json: cannot read"):
        read_cameras(tmp_path, "cameras.json")
