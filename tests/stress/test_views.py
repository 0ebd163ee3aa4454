"""Grid points and data lumispheres seen by cameras at grazing angles, in metres and in
millimetres, and image comparisons of identical, black and saturated images.

The scene: a 60 mm square plate (K0 two triangles, r = 3, the plate itself as the
surface), one 160 x 120 camera 0.3 m from its centre at a view angle theta from its
normal, a photo of constant colour. At grazing views a pixel spans a long stretch of
surface (its colour mixes everything there), and the depth image changes by about
z tan(theta) / f between pixels: beyond ``max_slope_deg`` (80) that is taken as a
depth discontinuity and no sample is kept, and from behind nothing is.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimate import grid_points, psnr_db, to_srgb8
from estimate._gather import default_depth_tolerance, depth_images, gather
from reconstruct._mesh import subdivide_snapped
from rigs import CameraIntrinsics

INTRINSICS = CameraIntrinsics(160, 120, 200.0, 200.0, 79.5, 59.5, (0.0, 0.0, 0.0, 0.0, 0.0))
COLOUR = np.array([0.25, 0.5, 0.75], np.float32)
HALF = 0.03


def _plate(unit: float):
    base = unit * np.array([[-HALF, -HALF, 0], [HALF, -HALF, 0], [HALF, HALF, 0], [-HALF, HALF, 0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return subdivide_snapped(base, faces, base, faces, 3)


def _camera(theta_deg: float, unit: float, distance: float = 0.3) -> np.ndarray:
    """world_from_cam looking at the plate's centre from ``theta`` off its normal (+z)."""
    t = np.radians(theta_deg)
    eye = unit * distance * np.array([np.sin(t), 0.0, np.cos(t)])
    z = -eye / np.linalg.norm(eye)
    x = np.array([0.0, 1.0, 0.0])
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, y, z], 1)
    out[:3, 3] = eye
    return out


def _gather(theta_deg: float, unit: float = 1.0):
    mesh = _plate(unit)
    camera = (INTRINSICS, _camera(theta_deg, unit))
    # Texels sized for the frontal view, so that every view has the same points.
    grid = grid_points(mesh, cameras=[(INTRINSICS, _camera(0.0, unit))], max_spacing_px=2.0)
    depths = depth_images([camera], [(mesh.vertices[-1], mesh.faces[-1])])
    photo = np.broadcast_to(COLOUR, (INTRINSICS.height, INTRINSICS.width, 3))
    lumis, stats = gather(
        grid,
        [camera],
        lambda j: photo,
        depths,
        depth_tolerance_m=default_depth_tolerance(grid, [camera]),
    )
    return grid, lumis, stats


@pytest.mark.parametrize(
    "theta", [0.0, 30.0, 60.0, 70.0, 75.0, 80.0, 82.0, 84.0, 87.0, 89.9, 90.0, 95.0, 150.0, 180.0]
)
def test_grazing_views_keep_sensible_samples_or_none(theta):
    grid, lumis, stats = _gather(theta)
    assert np.all(np.isfinite(grid.positions)) and 1 <= grid.face_resolution.max() <= 64
    assert np.all(np.isfinite(lumis.directions)) and np.all(np.isfinite(lumis.colors))
    kept = int(stats.kept[0])
    total = stats.backfacing + stats.frustum + stats.edge + stats.occluded + stats.off_surface
    assert int(total[0]) + kept == grid.num_points
    if theta <= 60:  # all but the plate's outline (blocks touching its silhouette)
        assert kept > 0.5 * grid.num_points, stats
    elif theta <= 70:  # the far half of the plate is seen at more than 80 degrees
        assert kept > 0.3 * grid.num_points, stats
    if theta >= 80:
        # Grazing: depth slopes of 80 degrees and more are taken as discontinuities
        # (without that rule 200 and 150 samples are kept at 80 and 82 degrees); past 84
        # every block touches the plate's outline; at 90 nothing agrees in depth.
        assert kept == 0, stats
    if theta > 90:
        assert int(stats.backfacing[0]) == grid.num_points, stats
    if kept:
        np.testing.assert_allclose(np.linalg.norm(lumis.directions, axis=1), 1.0, atol=1e-5)
        cos = lumis.directions @ np.array([0.0, 0.0, 1.0])
        assert cos.min() > np.cos(np.radians(83.0))
        np.testing.assert_allclose(
            lumis.colors, np.broadcast_to(COLOUR, lumis.colors.shape), atol=1e-6
        )


@pytest.mark.parametrize("theta", [0.0, 60.0, 78.0])
def test_millimetres_keep_the_same_samples_as_metres(theta):
    """The whole scene x 1000: the same grid, the same tests passed and failed by the
    same points, the same directions (the depth tolerance is half a pixel footprint,
    the near plane far closer than any surface)."""
    grid_m, lumis_m, stats_m = _gather(theta)
    grid_mm, lumis_mm, stats_mm = _gather(theta, unit=1000.0)
    assert np.array_equal(grid_m.face_resolution, grid_mm.face_resolution)
    np.testing.assert_allclose(grid_mm.positions, 1000 * grid_m.positions, atol=1e-9 * 1000)
    for name in ("backfacing", "frustum", "edge", "occluded", "off_surface", "kept"):
        assert np.array_equal(getattr(stats_m, name), getattr(stats_mm, name)), name
    assert np.array_equal(lumis_m.offsets, lumis_mm.offsets)
    np.testing.assert_allclose(lumis_mm.directions, lumis_m.directions, atol=1e-6)


def test_identical_images_have_a_finite_psnr_that_a_report_can_hold():
    """Identical (black, saturated, or any) images: 168.1 dB, not an infinity that
    JSON cannot write; no pixels: NaN, which the estimate's report writes as null."""
    from estimate._stages import _report_bytes

    mask = np.ones((4, 5), bool)
    for value in (0, 255, 77):
        image = np.full((4, 5, 3), value, np.uint8)
        psnr, rms = psnr_db(image, image, mask)
        assert np.isfinite(psnr) and psnr > 160 and rms == 0
        json.dumps({"psnr_db": round(psnr, 3)}, allow_nan=False)
    psnr, _ = psnr_db(image, image, np.zeros((4, 5), bool))
    assert np.isnan(psnr)
    assert json.loads(_report_bytes({"views": [{"psnr_db": psnr}]})) == {
        "views": [{"psnr_db": None}]
    }


def test_colours_at_0_and_beyond_saturation_encode_to_0_and_255():
    linear = np.array([[-0.5, 0.0, 1e-9], [1.0, 1.5, np.float32(1 - 1e-7)]])
    assert to_srgb8(linear).tolist() == [[0, 0, 0], [255, 255, 255]]
