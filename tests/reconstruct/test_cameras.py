"""Photo-to-mesh pose refinement on synthetic correspondences with known truth.

The tracks are exact projections of points on a mesh (plus pixel noise), seen from a
gantry whose true kinematics differ from the nominal ones and an object at an unknown
placement: this tests the pose models and the solver apart from feature detection.

Rig mode from the coarse placement reaches 0.008 degrees here with the on-mesh points
held on tangent planes (the earlier one-reference-ray lifting stalled at 0.21 degrees).
"""

from __future__ import annotations

import numpy as np
import pytest

from capture._plan import fibonacci_zone
from reconstruct._cameras import (
    MeshSurface,
    PoseModel,
    RefineOptions,
    _inv,
    _transform,
    coarse_placement,
    refine_poses,
    triangulate,
)
from reconstruct._features import SIFT_OFFSET_PX, Tracks, extract_features
from rigs import CameraIntrinsics, load_rig, rotation_angle_deg
from rigs._kinematics import RigKinematics
from rigs.sim._shapes import make_shape
from tests.conftest import RIGS

NOISE_PX = 0.3


def _world(seed=0, num_photos=40, points_per_photo=60):
    rig = load_rig(RIGS / "sim.toml")
    intrinsics = CameraIntrinsics(640, 480, 1400.0, 1400.0, 319.5, 239.5, (-0.06, 0.04, 0, 0, 0))
    nominal = RigKinematics.from_config("gantry", rig.kinematics)
    rng = np.random.default_rng(seed)
    true = RigKinematics(
        "gantry",
        nominal.arm_length_m,
        nominal.center_height_m,
        nominal.azimuth_offset_rad,
        nominal.elevation_offset_rad + np.radians(0.2),
        _transform(rng.normal(0, np.radians(0.1), 3), rng.normal(0, 0.001, 3)),
    )
    vertices, faces = make_shape("blob", size_m=0.1, num_triangles=20000)
    world_from_rig = _transform(np.array([0, 0, np.radians(137.0)]), np.array([0.02, -0.01, 0]))
    vertices = vertices + np.array([0, 0, 0.05 - vertices[:, 2].min()])  # on the platform
    vertices = vertices @ world_from_rig[:3, :3].T + world_from_rig[:3, 3]
    surface = MeshSurface(vertices, faces)
    azimuth, elevation = fibonacci_zone(num_photos, np.radians(5), np.radians(70))
    axes = np.degrees(np.stack([azimuth, elevation], 1))
    world_from_cams = world_from_rig @ np.stack([true.rig_from_cam(a, e) for a, e in axes])
    # Points on the mesh, observed by every camera that sees them unoccluded.
    samples = np.asarray(surface.sample(num_photos * points_per_photo, seed=seed).points)
    photo, pixel, track = [], [], []
    for i, wfc in enumerate(world_from_cams):
        cfw = _inv(wfc)
        cam = samples @ cfw[:3, :3].T + cfw[:3, 3]
        uv = intrinsics.project(cam)
        inside = (cam[:, 2] > 0) & np.all((uv >= 0) & (uv < [640, 480]), axis=1)
        d = samples - wfc[:3, 3]
        dist = np.linalg.norm(d, axis=1)
        t = surface.cast(np.broadcast_to(wfc[:3, 3], d.shape).copy(), d / dist[:, None])
        seen = inside & (np.abs(t - dist) < 1e-5)
        for k in np.flatnonzero(seen):
            photo.append(i)
            pixel.append(uv[k] + rng.normal(0, NOISE_PX, 2))
            track.append(k)
    photo, pixel, track = np.array(photo), np.array(pixel), np.array(track)
    order = np.argsort(track, kind="stable")
    _, track = np.unique(track[order], return_inverse=True)
    tracks = Tracks(photo[order], pixel[order], track, int(track.max() + 1))
    return intrinsics, nominal, axes, surface, tracks, world_from_cams


@pytest.fixture(scope="module")
def world():
    return _world()


def _errors(estimate, truth):
    rotation = [rotation_angle_deg(a, b) for a, b in zip(estimate, truth, strict=True)]
    centre = np.linalg.norm(estimate[:, :3, 3] - truth[:, :3, 3], axis=1)
    return float(np.median(rotation)), float(np.median(centre))


def test_coarse_placement_finds_the_yaw(world):
    intrinsics, nominal, axes, surface, tracks, truth = world
    priors = np.stack([nominal.rig_from_cam(a, e) for a, e in axes])
    points, angle = triangulate(tracks, _inv(priors), intrinsics)
    ok = np.isfinite(points).all(axis=1) & (angle > 2)
    world_from_rig, fitness = coarse_placement(points[ok], surface)
    rotation, centre = _errors(world_from_rig @ priors, truth)
    assert fitness > 0.5
    assert rotation < 1.0 and centre < 0.01  # the nominal kinematics are 0.2 deg off


def test_rig_refinement_from_the_coarse_placement_reaches_the_truth(world):
    intrinsics, nominal, axes, surface, tracks, truth = world
    priors = np.stack([nominal.rig_from_cam(a, e) for a, e in axes])
    points, angle = triangulate(tracks, _inv(priors), intrinsics)
    ok = np.isfinite(points).all(axis=1) & (angle > 2)
    world_from_rig, _ = coarse_placement(points[ok], surface)
    model = PoseModel("rig", nominal, axes)
    result = refine_poses(
        tracks,
        intrinsics,
        model,
        model.initial(world_from_rig, None),
        num_photos=len(axes),
        surface=surface,
        options=RefineOptions(rounds=2),
    )
    rotation, centre = _errors(result.world_from_cams, truth)
    assert _errors(world_from_rig @ priors, truth)[0] > 0.15  # the start is well off
    assert rotation < 0.03 and centre < 0.0003
    # At the noise: the median of |2-D Gaussian, sigma 0.3 px| is 0.353 px.
    assert result.history[-1]["median_px"] < 1.05 * 0.353 * NOISE_PX / 0.3
    assert all(s == "ok" for s in result.status)


def test_sift_positions_are_corrected_to_pixel_centres():
    # A Gaussian blob at a known sub-pixel position: OpenCV's SIFT alone reports it
    # SIFT_OFFSET_PX right and below; extract_features removes that.
    height, width, x0, y0 = 240, 320, 150.3, 110.7
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    image = (40 + 180 * np.exp(-((u - x0) ** 2 + (v - y0) ** 2) / (2 * 4.0**2))).astype(np.uint8)
    found = extract_features(image).pixels
    nearest = found[np.argmin(np.linalg.norm(found - [x0, y0], axis=1))]
    assert SIFT_OFFSET_PX == 0.25
    np.testing.assert_allclose(nearest, [x0, y0], atol=0.05)


def test_cameras_stage_names_what_is_missing(tmp_path, small_rig_path):
    from capture import CaptureOptions, Session, run_capture
    from reconstruct import ReconstructError
    from reconstruct._stages import run_cameras

    empty = Session.open(tmp_path / "empty", create=True)
    with pytest.raises(ReconstructError, match=r"shots.jsonl: no photos"):
        run_cameras(empty)
    rig = load_rig(small_rig_path)
    run_capture(tmp_path / "s", rig, CaptureOptions(scans=False))
    session = Session.open(tmp_path / "s")
    with pytest.raises(ReconstructError, match=r"merged.ply: no mesh .*--no-mesh"):
        run_cameras(session)
    with pytest.raises(ReconstructError, match="--no-mesh is photos-only"):
        run_cameras(session, mode="rig", no_mesh=True)
