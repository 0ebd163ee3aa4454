"""Photo-to-mesh pose refinement on synthetic correspondences with known truth.

The tracks are exact projections of points on a mesh (plus pixel noise), seen from a
gantry whose true kinematics differ from the nominal ones and an object at an unknown
placement: this tests the pose models and the solver apart from feature detection.

Rig mode from the coarse placement reaches 0.008 degrees here with the on-mesh points
held on tangent planes (the earlier one-reference-ray lifting stalled at 0.21 degrees).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture import fibonacci_zone
from reconstruct._features import SIFT_OFFSET_PX, Tracks, extract_features
from reconstruct._poses import OutlineCheck, PoseModel, coarse_placement
from reconstruct._refine import RefineOptions, refine_poses
from reconstruct._solve import WEAK_TURN_DEG, weak_turns
from reconstruct._tracks import MeshSurface, _inv, _transform, triangulate
from rigs import CameraIntrinsics, RigKinematics, encode_ply, load_rig, rotation_angle_deg
from rigs.sim._shapes import make_shape
from tests.conftest import MEDIUM, RIGS

NOISE_PX = 0.3
# The synthetic world's object placement (world_from_rig): 137 degrees of yaw, 2 cm off.
TRUE_PLACEMENT = _transform(np.array([0, 0, np.radians(137.0)]), np.array([0.02, -0.01, 0]))


def _world(seed=0, num_photos=40, points_per_photo=60, shape="blob"):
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
    vertices, faces = make_shape(shape, size_m=0.1, num_triangles=20000)
    world_from_rig = TRUE_PLACEMENT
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


@pytest.fixture(scope="module")
def placement(world):
    """The coarse placement of the world's triangulated tracks: (points used, (m, 3);
    world_from_rig, (4, 4); fitness). Computed once for the module (about 20 s)."""
    intrinsics, nominal, axes, surface, tracks, truth = world
    priors = np.stack([nominal.rig_from_cam(a, e) for a, e in axes])
    points, angle = triangulate(tracks, _inv(priors), intrinsics)
    ok = np.isfinite(points).all(axis=1) & (angle > 2)
    world_from_rig, fitness = coarse_placement(points[ok], surface)
    return points[ok], world_from_rig, fitness


def test_coarse_placement_finds_the_yaw(world, placement):
    intrinsics, nominal, axes, surface, tracks, truth = world
    priors = np.stack([nominal.rig_from_cam(a, e) for a, e in axes])
    points, world_from_rig, fitness = placement
    rotation, centre = _errors(world_from_rig @ priors, truth)
    assert fitness > 0.5
    assert rotation < 1.0 and centre < 0.01  # the nominal kinematics are 0.2 deg off
    # Reproducible to the bit: open3d's ICP, used here before, was not (a different
    # transform on every call), and the refinement carried that to 0.003 degrees.
    again, _ = coarse_placement(points, surface)
    np.testing.assert_array_equal(again, world_from_rig)


def test_the_outlines_tell_a_mug_from_its_mirror_image():
    """A mug's body fits its triangulated points equally at any yaw; only the handle,
    which few features land on, breaks the tie (the simulated cup at 480 x 360 was placed
    179.5 degrees off). The handle's outline against the background does it."""
    import cv2

    intrinsics = CameraIntrinsics(320, 240, 700.0, 700.0, 159.5, 119.5, (0, 0, 0, 0, 0))
    kinematics = RigKinematics.from_config("gantry", load_rig(RIGS / "sim.toml").kinematics)
    local, faces = make_shape("cup", size_m=0.1, num_triangles=20000)
    local = local + np.array([0.0, 0.0, 0.005])  # on the platform
    world = local @ TRUE_PLACEMENT[:3, :3].T + TRUE_PLACEMENT[:3, 3]
    surface = MeshSurface(world, faces)
    azimuth, elevation = fibonacci_zone(24, np.radians(5), np.radians(60))
    rig_from_cams = np.stack([kinematics.rig_from_cam(a, e) for a, e in
                              np.degrees(np.stack([azimuth, elevation], 1))])  # fmt: skip
    dense = np.asarray(surface.sample(300_000, seed=1).points)
    grey = np.zeros((len(rig_from_cams), 240, 320), np.uint8)
    for image, cam_from_world in zip(grey, _inv(TRUE_PLACEMENT @ rig_from_cams), strict=True):
        uv = np.rint(intrinsics.project(dense @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]))
        uv = uv.astype(int)
        inside = np.all((uv >= 0) & (uv < [320, 240]), axis=1)
        image[uv[inside, 1], uv[inside, 0]] = 200
        image[:] = cv2.dilate(image, np.ones((3, 3), np.uint8))
    check = OutlineCheck.from_photos(grey, rig_from_cams, intrinsics)
    # The points features give: on the body (the handle is at local x < -0.037 m).
    rng = np.random.default_rng(0)
    samples = np.asarray(surface.sample(3000, seed=2).points)
    in_local = (samples - TRUE_PLACEMENT[:3, 3]) @ TRUE_PLACEMENT[:3, :3]
    body = samples[in_local[:, 0] > -0.036] + rng.normal(0, 0.0002, (1, 3))
    points_rig = (body - TRUE_PLACEMENT[:3, 3]) @ TRUE_PLACEMENT[:3, :3]
    # The mirror image: half a turn about the body's axis (local x = 0.003 m).
    half = _transform(np.array([0, 0, np.pi]), np.zeros(3))
    half[:3, 3] = np.array([0.003, 0, 0]) - half[:3, :3] @ np.array([0.003, 0, 0])
    mirror = TRUE_PLACEMENT @ half
    probe = np.asarray(surface.sample(5000, seed=3).points)
    assert check.misfit(TRUE_PLACEMENT, probe) < 0.001
    assert check.misfit(mirror, probe) > 0.003
    found, fitness = coarse_placement(points_rig, surface, outlines=check)
    assert fitness > 0.9
    assert rotation_angle_deg(found, TRUE_PLACEMENT) < 1.0
    assert np.linalg.norm(found[:3, 3] - TRUE_PLACEMENT[:3, 3]) < 0.002


def _refine_rig(world, world_from_rig):
    """Rig mode from ``world_from_rig`` and the nominal kinematics, two rounds."""
    intrinsics, nominal, axes, surface, tracks, _ = world
    model = PoseModel("rig", nominal, axes)
    return refine_poses(
        tracks,
        intrinsics,
        model,
        model.initial(world_from_rig, None),
        num_photos=len(axes),
        surface=surface,
        options=RefineOptions(rounds=2),
    )


def test_rig_refinement_from_the_coarse_placement_reaches_the_truth(world, placement):
    intrinsics, nominal, axes, surface, tracks, truth = world
    priors = np.stack([nominal.rig_from_cam(a, e) for a, e in axes])
    _, world_from_rig, _ = placement
    result = _refine_rig(world, world_from_rig)
    rotation, centre = _errors(result.world_from_cams, truth)
    assert _errors(world_from_rig @ priors, truth)[0] > 0.15  # the start is well off
    assert rotation < 0.03 and centre < 0.0003
    # At the noise: the median of |2-D Gaussian, sigma 0.3 px| is 0.353 px.
    assert result.history[-1]["median_px"] < 1.05 * 0.353 * NOISE_PX / 0.3
    assert all(s == "ok" for s in result.status)
    # The formal standard deviations say how far off the poses are: measured 0.0114
    # degrees and 0.096 mm against errors of 0.0103 and 0.093 (other noise draws:
    # docs/reconstruct.md); the noise (0.3 px) read back from the residuals as 0.301.
    u = result.uncertainty
    assert 0.5 < rotation / np.median(u.rotation_sigma_deg) < 2.0
    assert 0.5 < 1000 * centre / np.median(u.centre_sigma_mm) < 2.0
    assert abs(u.noise_px - NOISE_PX) < 0.05
    assert np.all(u.turn_sigma_deg < WEAK_TURN_DEG) and weak_turns(u) == []


def test_a_turn_the_mesh_cannot_fix_is_reported():
    """On a sphere the camera set can turn about any axis through its centre and every
    track stays on the mesh: the formal figures say so (only the facets pin the turn),
    and the stage's messages name the three axes."""
    world = _world(shape="sphere")
    truth = world[-1]
    result = _refine_rig(world, TRUE_PLACEMENT)  # started at the truth
    u = result.uncertainty
    rotation, _ = _errors(result.world_from_cams, truth)
    # Measured 0.57-0.64 degrees on every axis (the blob's: 0.005-0.011), and the
    # refinement ended 0.22 degrees off, within them.
    assert np.all(u.turn_sigma_deg > 0.2)
    assert rotation < 3 * np.median(u.rotation_sigma_deg)
    messages = weak_turns(u)
    assert len(messages) == 3 and all("pinned to" in m for m in messages)
    # Rows of turn_axes_world are orthonormal.
    np.testing.assert_allclose(u.turn_axes_world @ u.turn_axes_world.T, np.eye(3), atol=1e-9)


@pytest.mark.heavy
def test_cameras_stage_writes_the_poses_formal_standard_deviations(tmp_path, sim_capture):
    """The stage on a small simulated gantry (40 photos at 320 x 240, the true mesh):
    each shot's rotation and centre standard deviations, the common turn's, and a
    message for each axis pinned worse than WEAK_TURN_DEG; the figures are the size of
    the photos' real errors (measured 0.154 degrees and 1.39 mm against 0.20 and 1.75)."""
    import json

    from reconstruct._cli import main as reconstruct_main

    session = sim_capture(tmp_path / "s", shots=40, size=MEDIUM)
    argv = [str(session.root), "cameras", "--mesh", "ground_truth/mesh.ply"]
    assert reconstruct_main(argv) == 0
    solved = json.loads(session.path("reconstruct/cameras.json").read_text())
    shots = json.loads(session.path("ground_truth/cameras.json").read_text())["shots"]
    truth = {s["index"]: np.asarray(s["world_from_cam"]) for s in shots}
    ok = [s for s in solved["shots"] if s["status"] == "ok"]
    assert len(ok) >= 30
    poses = [(np.asarray(s["world_from_cam"]), truth[s["index"]]) for s in ok]
    rotation = np.median([rotation_angle_deg(ours, theirs) for ours, theirs in poses])
    centre = 1000 * np.median(
        [np.linalg.norm(ours[:3, 3] - theirs[:3, 3]) for ours, theirs in poses]
    )
    rotation_sigma = np.median([s["rotation_sigma_deg"] for s in ok])
    centre_sigma = np.median([s["centre_sigma_mm"] for s in ok])
    assert 0.25 < rotation / rotation_sigma < 3.0, (rotation, rotation_sigma)
    assert 0.25 < centre / centre_sigma < 3.0, (centre, centre_sigma)
    turn = solved["placement_turn_sigma"]
    assert turn["sigma_deg"] == sorted(turn["sigma_deg"]) and 0.1 < turn["noise_px"] < 1.0
    axes = np.asarray(turn["axes_world"])
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-3)
    assert len(solved["weakly_pinned"]) == sum(x > WEAK_TURN_DEG for x in turn["sigma_deg"])
    # A failed shot has no pose, so no standard deviation either.
    failed = [s for s in solved["shots"] if s["status"] != "ok"]
    assert all(s["rotation_sigma_deg"] is None and s["world_from_cam"] is None for s in failed)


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
    from capture import CaptureConfig, Session, run_capture
    from reconstruct import CamerasConfig, ReconstructError, run_cameras

    empty = Session.open(tmp_path / "empty", create=True)
    with pytest.raises(ReconstructError, match=r"shots.jsonl: no photos"):
        run_cameras(empty)
    rig = load_rig(small_rig_path)
    run_capture(tmp_path / "s", rig, CaptureConfig(scans=False))
    session = Session.open(tmp_path / "s")
    with pytest.raises(ReconstructError, match=r"merged.ply: no mesh .*--photos-only"):
        run_cameras(session, CamerasConfig(mode="rig"))  # rig mode needs the mesh
    with pytest.raises(ReconstructError, match="photos_only: expected free mode"):
        CamerasConfig(mode="rig", photos_only=True)
    with pytest.raises(ReconstructError, match="background_level: .* 0 to 254, found 300"):
        CamerasConfig(background_level=300)
    # A mesh of nothing but zero-area faces is refused, naming the file, before the
    # photos' features (minutes on a real session) are computed.
    flat = session.path("flat.ply")
    flat.write_bytes(
        encode_ply(np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0.0]]), faces=np.array([[0, 1, 2]]))
    )
    reported = []
    with pytest.raises(ReconstructError, match=r"flat.ply: MeshSurface: .*no face of non-zero"):
        run_cameras(session, CamerasConfig(mesh=str(flat)), progress=lambda *a: reported.append(a))
    assert not any("features" in str(a) for a in reported), reported


def test_mesh_surface_leaves_out_zero_area_faces():
    """A face with two corners at one position (what splitting a non-manifold vertex and
    then closing a hole leaves) has no normal: open3d gives NaN, which would stop the
    refinement with non-finite residuals. The surface drops it and answers from the
    real faces."""
    square = np.array([[0, 0, 0], [0.01, 0, 0], [0.01, 0.01, 0], [0, 0.01, 0]], float)
    sliver = np.array([[0, 0, 0.005], [0.01, 0, 0.005], [0.01, 0, 0.005]])
    vertices = np.concatenate([square, sliver])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    surface = MeshSurface(vertices, faces)
    assert surface.num_degenerate_faces == 1
    on_sliver = np.array([[0.005, 0.0, 0.005], [0.002, 0.0, 0.005]])
    closest, normals, distance = surface.closest(on_sliver)
    assert np.all(np.isfinite(normals))
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-6)
    np.testing.assert_allclose(distance, 0.005, atol=1e-7)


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


@pytest.fixture(scope="module")
def two_views(tmp_path_factory):
    """Photos of the simulated blob from two views 10 degrees apart, at the simulated
    rig's size and noise (640 x 480, 4 samples per pixel, noise 1 level), grey
    float32; and pixels of view 0 on the object (away from its outline) with the
    surface points they see and those points' true pixels in view 1."""
    from rigs.sim import SimCamera, build_world
    from rigs.sim._camera import encode_photo
    from tests.conftest import write_rig

    rig = load_rig(write_rig(tmp_path_factory.mktemp("rig"), "sim.toml"))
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
    camera = SimCamera(world, intrinsics, samples_per_pixel=4, noise_sigma=1.0)
    grey = np.stack(
        [
            encode_photo(
                camera.render_linear(p), exposure=1.0, noise_sigma=1.0, rng=np.random.default_rng(k)
            )
            .mean(axis=2)
            .astype(np.float32)
            for k, p in enumerate(poses)
        ]
    )
    rng = np.random.default_rng(1)
    pixels0 = np.column_stack([rng.uniform(240, 400, 400), rng.uniform(180, 300, 400)])
    rays = intrinsics.pixel_rays(pixels0) @ poses[0][:3, :3].T
    origins = np.broadcast_to(poses[0][:3, 3], rays.shape)
    t_hit, normals = surface.cast(origins.copy(), rays, normals=True)
    ok = np.isfinite(t_hit) & (np.abs(np.einsum("ij,ij->i", rays, normals)) > 0.7)
    pixels0, points = pixels0[ok], origins[ok] + t_hit[ok, None] * rays[ok]
    truth1 = intrinsics.project(points @ _inv(poses[1])[:3, :3].T + _inv(poses[1])[:3, 3])
    return intrinsics, surface, poses, grey, pixels0, points, truth1


def _remeasured_view1(two_views, offset, **options):
    """Re-measure view 1's observations started ``offset`` off their truth: view 1's
    re-measured pixels (k, 2) where view 0 kept its pixel (it was the reference), NaN
    elsewhere; and the stats."""
    from reconstruct._remeasure import remeasure_on_mesh

    intrinsics, surface, poses, grey, pixels0, points, truth1 = two_views
    k = len(points)
    tracks = Tracks(
        np.tile([0, 1], k),
        np.stack([pixels0, truth1 + offset], 1).reshape(-1, 2),
        np.repeat(np.arange(k), 2),
        k,
    )
    # These tests measure the alignment with view 0 as the reference: the most frontal
    # view is, for most tracks; the darkest need not be.
    options.setdefault("reference", "frontal")
    out, stats = remeasure_on_mesh(
        tracks, grey, _inv(poses), intrinsics, surface, points, np.ones(k, bool), **options
    )
    result = np.full((k, 2), np.nan)
    pairs = np.bincount(out.track, minlength=k) == 2  # a dropped view leaves one
    both = out.pixel[pairs[out.track]].reshape(-1, 2, 2)
    assert np.all(np.any(np.all(both == tracks.pixel.reshape(k, 2, 2)[pairs], axis=2), axis=1))
    view0_kept = np.all(both[:, 0] == pixels0[pairs], axis=1)
    result[np.flatnonzero(pairs)[view0_kept]] = both[view0_kept, 1]
    return result, stats


# The re-measurement's settings before coarse to fine and the larger patch.
_SHARP_11 = {"half_size": 5, "blur_px": (0.0,)}


def test_remeasured_observations_land_on_the_true_projections(two_views):
    """Observations in view 1 moved 0.7 px off the true projection of the surface point
    that view 0's pixel sees come back to it (the alignment is against the truth)."""
    truth1 = two_views[-1]

    def errors(**options):
        after, stats = _remeasured_view1(two_views, [0.5, -0.5], **options)
        assert stats["remeasured"] > 0.7 * len(truth1)
        e = np.linalg.norm(after - truth1, axis=1)
        e = e[np.isfinite(e)]
        assert len(e) > 50
        return np.median(e), np.percentile(e, 75)

    # Measured (80 tracks where view 1 is re-measured): median 0.38 px, 75th percentile
    # 0.78 with the defaults (17 x 17 patch, coarse to fine); 0.51 and 0.94 with an
    # 11 x 11 patch on the sharp photos alone. Noise-free at 320 x 240 the 11 x 11
    # patch did better at the 75th percentile (0.22 against 0.34 px; the median 0.09
    # either way): the larger patch spans twice the surface there.
    median, p75 = errors()
    assert median < 0.45 and p75 < 0.85
    old_median, old_p75 = errors(**_SHARP_11)
    assert old_median > median and old_p75 > p75


def test_remeasurement_does_not_depend_on_where_it_starts(two_views):
    """The same observations started 0.4 px either side of the truth (both axes) must end
    in the same place. Fitted on the sharp photos alone with an 11 x 11 patch the
    alignment settles near wherever it starts: here 0.16 px apart on average, and on the
    simulated gantry it kept two thirds of SIFT's bias (0.6 mm of camera distance)."""

    def spread(**options):
        a, _ = _remeasured_view1(two_views, [0.4, 0.4], **options)
        b, _ = _remeasured_view1(two_views, [-0.4, -0.4], **options)
        d = (a - b)[np.isfinite(a - b).all(axis=1)]
        assert len(d) > 50
        return float(np.mean(np.linalg.norm(d, axis=1)))

    # Measured: 0.156 px (11 x 11, sharp only), 0.042 (11 x 11, coarse to fine), 0.032
    # (17 x 17, sharp only), 0.009 (the defaults: 17 x 17, coarse to fine).
    assert spread() < 0.03
    assert spread(**_SHARP_11) > 0.1


def test_the_darkest_view_of_a_track_is_its_reference(two_views):
    """Reflected light only adds to a surface point's radiance, so the darkest view of
    a patch has the least highlight in it. With view 0 under a broad highlight (30 grey
    levels brighter) every track takes view 1 as its reference: view 1 keeps its
    pixels and view 0's are re-measured onto the true projections. With the most
    frontal view as the reference the brightening changes nothing: some tracks keep
    view 0."""
    from reconstruct._remeasure import remeasure_on_mesh

    intrinsics, surface, poses, photos, pixels0, points, truth1 = two_views
    highlit = photos.copy()
    highlit[0] += 30.0
    k = len(points)
    start = np.stack([pixels0 + [0.3, -0.3], truth1], 1)  # view 0 started off its truth
    tracks = Tracks(np.tile([0, 1], k), start.reshape(-1, 2), np.repeat(np.arange(k), 2), k)

    def remeasured(**options):
        out, _ = remeasure_on_mesh(
            tracks, highlit, _inv(poses), intrinsics, surface, points, np.ones(k, bool), **options
        )
        both = np.bincount(out.track, minlength=k) == 2
        pixels = out.pixel[both[out.track]].reshape(-1, 2, 2)
        return pixels, start[both]

    pixels, before = remeasured()
    assert len(pixels) > 50
    np.testing.assert_array_equal(pixels[:, 1], before[:, 1])  # view 1 kept
    assert np.all(np.any(pixels[:, 0] != before[:, 0], axis=1))  # view 0 re-measured
    error = np.linalg.norm(pixels[:, 0] - (before[:, 0] - [0.3, -0.3]), axis=1)
    assert np.median(error) < 0.3  # measured 0.18 px over 182 tracks
    pixels, before = remeasured(reference="frontal")
    assert np.any(np.all(pixels[:, 0] == before[:, 0], axis=1))
    with pytest.raises(ValueError, match="reference: expected 'darkest' or 'frontal'"):
        remeasured(reference="brightest")


def test_platform_tracks_finds_the_platform_plane():
    """Free points on the platform (rig z = 0, 0.3 mm of noise, 0.5 mm below nominal),
    above it (the object) and none: the plane, its tracks, and None when too few."""
    from reconstruct._remeasure import platform_tracks

    rng = np.random.default_rng(0)
    world_from_rig = _transform(np.array([0.01, -0.02, 2.0]), np.array([0.02, -0.01, 0.003]))
    on = np.column_stack([rng.uniform(-0.12, 0.12, (300, 2)), -0.0005 + rng.normal(0, 0.0003, 300)])
    above = np.column_stack([rng.uniform(-0.05, 0.05, (200, 2)), rng.uniform(0.004, 0.1, 200)])
    rig = np.concatenate([on, above, np.full((10, 3), np.nan)])
    points = rig @ world_from_rig[:3, :3].T + world_from_rig[:3, 3]
    free = np.ones(len(points), bool)
    free[:20] = False  # held on the mesh: not the platform's
    plane, on_plane = platform_tracks(points, free, world_from_rig)
    assert not np.any(on_plane[:20]) and on_plane[20:300].mean() > 0.99
    assert on_plane[300:].sum() < 5  # a few of the object's lowest points at most
    # The plane's points, back in the rig frame: 0.5 mm below z = 0, level.
    corners = (plane.vertices - world_from_rig[:3, 3]) @ world_from_rig[:3, :3]
    np.testing.assert_allclose(corners[:, 2], -0.0005, atol=5e-5)
    assert plane.size_m > 0.3
    assert platform_tracks(points[270:], free[270:], world_from_rig) is None  # 30 on it


def test_a_session_of_photos_only_is_bundle_adjusted_without_being_asked(tmp_path, sim_capture):
    """No scans and no mesh: the stage says photos only and does it, instead of stopping
    with "no mesh" until --photos-only is given."""
    from reconstruct import run_cameras

    session = sim_capture(tmp_path / "s", shots=40, size=MEDIUM)
    result = run_cameras(session)
    assert result.summary["mode"] == "photos-only"
    assert result.summary["photos_only"] == "the session has no scans or mesh"
    document = json.loads(session.path("reconstruct/cameras.json").read_text())
    assert document["mode"] == "photos-only" and len(document["shots"]) == 40
    # Measured: 18 of the 40 small photos placed (the rest named with their reason; the
    # accuracy of photos-only poses is bench_photos_only's). The floor catches a bundle
    # adjustment that places none.
    assert result.summary["registered"] >= 10


def test_remeasure_with_nothing_to_align_reports_no_median_change(two_views):
    """Photos with no texture: no patch aligns, every observation but the references'
    is dropped, and the stats stay JSON (the stage's summary refuses a NaN: on the
    textureless dinoSparseRing with a hull for a mesh the cameras stage failed)."""
    import json

    from reconstruct._remeasure import remeasure_on_mesh

    intrinsics, surface, poses, grey, pixels0, points, truth1 = two_views
    k = len(points)
    tracks = Tracks(np.tile([0, 1], k), np.stack([pixels0, truth1], 1).reshape(-1, 2),
                    np.repeat(np.arange(k), 2), k)  # fmt: skip
    flat = np.full_like(grey, 0.5)
    _, stats = remeasure_on_mesh(tracks, flat, _inv(poses), intrinsics, surface, points,
                                 np.ones(k, bool))  # fmt: skip
    assert stats["remeasured"] == 0 and stats["dropped"] == k
    assert stats["median_change_px"] is None
    json.dumps(stats, allow_nan=False)
