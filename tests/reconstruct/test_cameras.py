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


def _look_at(centre, eye):
    """world_from_cam of a camera at ``eye`` looking at ``centre`` (+z forward, y down)."""
    z = centre - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], 1)
    pose[:3, 3] = eye
    return pose


def test_remeasured_observations_land_on_the_true_projections(tmp_path):
    """Photos of the simulated blob from two views 10 degrees apart: observations in
    the second view, moved 0.7 px off the true projection of the surface point the
    first view's pixel sees, come back to it (the alignment is against the truth)."""
    from reconstruct._cameras import remeasure_on_mesh
    from rigs.sim import SimCamera, build_world
    from rigs.sim._camera import encode_photo
    from tests.conftest import write_rig

    rig = load_rig(
        write_rig(tmp_path, "sim.toml", width="320", height="240", cx="159.5", cy="119.5")
    )
    world, _ = build_world(rig)
    intrinsics = rig.intrinsics()
    vertices, faces, _ = world.object_mesh
    centre = world.object_center
    surface = MeshSurface(vertices, faces)
    poses = []
    for azimuth in (0.0, np.radians(10.0)):
        eye = centre + 0.55 * np.array([np.cos(azimuth), np.sin(azimuth), 0.3])
        poses.append(_look_at(centre, eye))
    poses = np.stack(poses)
    camera = SimCamera(world, intrinsics, samples_per_pixel=4, noise_sigma=0.0)
    grey = np.stack(
        [
            encode_photo(camera.render_linear(p), exposure=1.0, noise_sigma=0.0, rng=None)
            .mean(axis=2)
            .astype(np.float32)
            for p in poses
        ]
    )
    # Pixels of view 0 on the object, away from its outline; their surface points.
    rng = np.random.default_rng(1)
    pixels0 = np.column_stack([rng.uniform(120, 200, 300), rng.uniform(90, 150, 300)])
    rays = intrinsics.pixel_rays(pixels0) @ poses[0][:3, :3].T
    origins = np.broadcast_to(poses[0][:3, 3], rays.shape)
    t_hit, normals = surface.cast(origins.copy(), rays, normals=True)
    ok = np.isfinite(t_hit) & (np.abs(np.einsum("ij,ij->i", rays, normals)) > 0.7)
    pixels0, points = pixels0[ok], origins[ok] + t_hit[ok, None] * rays[ok]
    cam1 = points @ _inv(poses[1])[:3, :3].T + _inv(poses[1])[:3, 3]
    truth1 = intrinsics.project(cam1)
    k = len(points)
    tracks = Tracks(
        np.tile([0, 1], k),
        np.stack([pixels0, truth1 + [0.5, -0.5]], 1).reshape(-1, 2),
        np.repeat(np.arange(k), 2),
        k,
    )
    remeasured, stats = remeasure_on_mesh(
        tracks, grey, _inv(poses), intrinsics, surface, points, np.ones(k, bool)
    )
    assert stats["remeasured"] > 0.8 * k
    # Per track, one view (the more frontal) keeps its pixel; the other must now show
    # the surface point that pixel sees, at its true projection.
    before = tracks.pixel.reshape(k, 2, 2)
    both = np.bincount(remeasured.track, minlength=k) == 2  # a dropped view leaves one
    assert both.sum() == stats["remeasured"]
    kept_tracks = np.flatnonzero(both)
    after = remeasured.pixel[both[remeasured.track]].reshape(-1, 2, 2)
    errors = []
    for row, t in enumerate(kept_tracks):
        same = np.all(after[row] == before[t], axis=1)
        assert same.sum() >= 1  # the reference is untouched
        ref = int(np.flatnonzero(same)[0])
        other = 1 - ref
        ray = intrinsics.pixel_rays(after[row, ref][None]) @ poses[ref][:3, :3].T
        hit = surface.cast(poses[ref][None, :3, 3].copy(), ray)
        point = poses[ref][:3, 3] + hit[0] * ray[0]
        cam = _inv(poses[other])[:3, :3] @ point + _inv(poses[other])[:3, 3]
        errors.append(np.linalg.norm(intrinsics.project(cam[None])[0] - after[row, other]))
    errors = np.array(errors)
    # Before: 0.71 px off (the 0.5, -0.5 shift) where view 1 is re-measured, 0.71 px
    # from the target where view 0 is. Measured after: median 0.088 px, 75th
    # percentile 0.22, but a tail (90th percentile 0.79 px, mostly where view 1 is
    # re-measured) of alignments that settle on a wrong shift; the bundle adjustment's
    # robust loss and outlier rounds are what keep those out. Patch half-sizes 3 to 8
    # and 30 iterations give the same median; a 1 px blur first makes it worse (0.13).
    assert np.median(errors) < 0.12 and np.percentile(errors, 75) < 0.3
