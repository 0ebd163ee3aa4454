"""Occluding contours against the photos' dark background (``reconstruct._contours``),
checked against exact outlines: an analytic disc, a sphere's tangent cone, and rig-mode
refinement of a torus whose few tracks leave its tilt loose."""

from __future__ import annotations

import numpy as np
import pytest

from reconstruct import vertex_normals
from reconstruct._contours import (
    ContourOptions,
    Contours,
    _linear,
    _sample,
    contour_points,
    half_coverage_mask,
    outline_distances,
)
from reconstruct._poses import PoseModel
from reconstruct._refine import RefineOptions, refine_poses
from reconstruct._solve import WEAK_TURN_DEG
from reconstruct._tracks import MeshSurface, _inv
from rigs import CameraIntrinsics, unique_edges
from rigs.sim._shapes import make_shape
from tests.bench.bench_cameras_turntable import turn_about_axis
from tests.reconstruct.test_cameras import TRUE_PLACEMENT, _errors, _look_at, _transform, _world


def _srgb(linear: np.ndarray) -> np.ndarray:
    """Linear intensity [0, 1] to 8-bit sRGB grey levels."""
    c = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    return np.round(255 * np.clip(c, 0, 1)).astype(np.uint8)


def _disc_photo(centre, radius_px, shape=(240, 320), samples=8):
    """A lit disc on a black background, each pixel the mean of samples x samples rays
    (linear), with a shading gradient across the disc; sRGB grey levels."""
    h, w = shape
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    v, u = np.mgrid[0:h, 0:w].astype(float)
    coverage = np.zeros(shape)
    for dv in offsets:
        for du in offsets:
            coverage += np.hypot(u + du - centre[0], v + dv - centre[1]) <= radius_px
    coverage /= samples**2
    shading = 0.15 + 0.5 * (u - centre[0] + radius_px) / (2 * radius_px)
    return _srgb(coverage * np.clip(shading, 0.05, 1.0))


def test_srgb_decoding_inverts_the_encoding():
    levels = np.arange(256)
    np.testing.assert_array_equal(_srgb(_linear(levels)), levels)


def test_half_coverage_puts_the_outline_on_the_true_edge():
    """Counting every lit pixel as foreground puts the outline outside the edge; the
    half-coverage mask does not (measured -0.45 and under 0.03 pixels)."""
    centre, radius = np.array([160.3, 118.8]), 61.37
    photo = _disc_photo(centre, radius)
    angle = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    edge = centre + radius * np.stack([np.cos(angle), np.sin(angle)], 1)
    index = np.zeros(len(edge), np.int64)
    half = _sample(outline_distances(photo[None]), index, edge)
    # Distances at the true edge: 0 on average where the outline is unbiased.
    assert abs(np.mean(half)) < 0.05
    assert np.std(half) < 0.3
    # The naive mask (any lit pixel): the outline half a pixel out, where the distance
    # at the true edge is negative.
    lit = (photo > 0).astype(np.uint8)
    import cv2

    outside = cv2.distanceTransform(1 - lit, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    inside = cv2.distanceTransform(lit, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    naive = np.where(lit > 0, 0.5 - inside, outside - 0.5).astype(np.float32)
    assert np.mean(_sample(naive[None], index, edge)) < -0.3
    # The mask keeps the deep interior and the background as they are.
    mask = half_coverage_mask(photo)
    assert mask[int(centre[1]), int(centre[0])] and not mask[0, 0]


def _render(surface: MeshSurface, intrinsics: CameraIntrinsics, world_from_cams):
    """Grey photos (n, h, w): 160 where a pixel centre's ray hits the mesh, 0 elsewhere."""
    h, w = intrinsics.height, intrinsics.width
    v, u = np.mgrid[0:h, 0:w].astype(float)
    xy = np.stack(
        [(u.ravel() - intrinsics.cx) / intrinsics.fx, (v.ravel() - intrinsics.cy) / intrinsics.fy],
        1,
    )
    rays = np.concatenate([intrinsics.undistort(xy), np.ones((h * w, 1))], 1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    photos = np.zeros((len(world_from_cams), h, w), np.uint8)
    for i, wfc in enumerate(world_from_cams):
        d = rays @ wfc[:3, :3].T
        t = surface.cast(np.broadcast_to(wfc[:3, 3], d.shape).copy(), d)
        photos[i] = np.where(np.isfinite(t), 160, 0).reshape(h, w)
    return photos


def test_contour_points_lie_on_the_spheres_tangent_cone():
    """On a sphere seen from a point, the contour generator is the circle where the view
    rays touch it: every point kept lies on it (within the facets' chord error) and
    projects onto the rendered outline."""
    intrinsics = CameraIntrinsics(320, 240, 500.0, 500.0, 159.5, 119.5, (0, 0, 0, 0, 0))
    vertices, faces = make_shape("sphere", size_m=0.1, num_triangles=20000)
    vertices = vertices - vertices.mean(axis=0)  # make_shape stands it on z = 0
    surface = MeshSurface(vertices, faces)
    radius = np.linalg.norm(vertices, axis=1).mean()
    world_from_cam = _look_at(np.zeros(3), np.array([0.35, -0.2, 0.15]))[None]
    photos = _render(surface, intrinsics, world_from_cam)
    distances = outline_distances(photos)
    photo, points = contour_points(
        vertices,
        vertex_normals(vertices, faces),
        unique_edges(faces)[0],
        world_from_cam,
        intrinsics,
        distances,
    )
    assert len(points) == ContourOptions().per_photo
    centre = world_from_cam[0, :3, 3]
    # Tangent: the ray to the point is perpendicular to the radius there.
    cos = np.einsum("ij,ij->i", points - centre, points) / (
        np.linalg.norm(points - centre, axis=1) * np.linalg.norm(points, axis=1)
    )
    assert np.max(np.abs(cos)) < 0.02
    assert np.max(np.abs(np.linalg.norm(points, axis=1) - radius)) < 0.001 * radius * 10
    cam = points @ _inv(world_from_cam)[0, :3, :3].T + _inv(world_from_cam)[0, :3, 3]
    off = _sample(distances, photo, intrinsics.project(cam))
    assert np.median(np.abs(off)) < 0.3 and np.max(np.abs(off)) < 1.0


@pytest.fixture(scope="module")
def torus_world():
    """The synthetic gantry with a torus and only 2 tracks per photo (73 tracks: its tilt
    loosely pinned), and the photos' outlines rendered at the true poses."""
    world = _world(shape="torus", points_per_photo=2)
    intrinsics, _, _, surface, _, truth = world
    return world, _render(surface, intrinsics, truth)


def test_contours_pin_a_tilt_the_tracks_leave_loose(torus_world):
    world, photos = torus_world
    intrinsics, nominal, axes, surface, tracks, truth = world
    model = PoseModel("rig", nominal, axes)
    # Start 0.5 degrees tilted and 3 mm high (the turntable's torus ended 0.95 degrees
    # and 7 mm off without contours).
    tilted = _transform(np.radians([0.5, 0.0, 0.0]), np.array([0.0, 0.0, 0.003])) @ TRUE_PLACEMENT
    contours = Contours.build(photos, surface.vertices, surface.faces)

    def refine(with_contours):
        return refine_poses(
            tracks,
            intrinsics,
            model,
            model.initial(tilted, None),
            num_photos=len(axes),
            surface=surface,
            options=RefineOptions(rounds=3),
            contours=contours if with_contours else None,
        )

    without, with_ = refine(False), refine(True)
    # Only the turn about the torus's axis (the world's z through its centre) is free for
    # tracks and outlines alike: it is taken out before the errors are read.
    centre = (surface.vertices.min(axis=0) + surface.vertices.max(axis=0)) / 2
    z = np.array([0.0, 0.0, 1.0])
    rotation_without, _ = _errors(
        turn_about_axis(without.world_from_cams, truth, centre, z)[1], truth
    )
    rotation, centre_m = _errors(turn_about_axis(with_.world_from_cams, truth, centre, z)[1], truth)
    # Measured 0.0060 degrees and 0.078 mm with the outlines, 0.014 degrees without
    # (3 tracks per photo: 0.015 against 0.028).
    assert rotation < 0.01 and centre_m < 0.00015
    assert rotation < 0.6 * rotation_without
    assert with_.history[-1]["contour_points"] > 100 * len(axes)
    # The formal figures take the outlines in: the tilt's two axes are pinned better
    # (measured 0.0050 and 0.0052 against 0.018 and 0.022 degrees).
    tilt_with = np.sort(with_.uncertainty.turn_sigma_deg)[:2]
    tilt_without = np.sort(without.uncertainty.turn_sigma_deg)[:2]
    assert np.all(tilt_with < 0.5 * tilt_without)
    # ... but not the turn about the torus's axis, which moves no outline (measured 1.7
    # degrees; with the exact residuals the facets feigned 0.04).
    assert np.max(with_.uncertainty.turn_sigma_deg) > WEAK_TURN_DEG


@pytest.mark.heavy
def test_cameras_stage_fits_the_outlines_where_features_leave_a_turn_loose(tmp_path):
    """The stage on a small simulated turntable (the shipped torus, 60 photos,
    its true mesh): by default the outlines join the last refinement because
    the features alone leave turns weakly pinned, and the tilt comes out better than
    with ``--contours off``; the turn about the torus's axis stays reported as weak."""
    import json

    from capture import CaptureConfig, Session, run_capture
    from reconstruct._cli import main as reconstruct_main
    from rigs import load_rig, read_mesh, rotation_angle_deg
    from tests.conftest import write_rig

    # Full size: at 320 x 240 the marble leaves too few features to place the torus.
    rig = write_rig(tmp_path / "rigs", "sim-turntable.toml", shots_per_ring="20")
    run_capture(tmp_path / "s", load_rig(rig), CaptureConfig(scans=False))
    session = Session.open(tmp_path / "s")
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    true_poses = {s["index"]: np.asarray(s["world_from_cam"]) for s in truth["shots"]}
    vertices, _ = read_mesh(session.path("ground_truth/mesh.ply"))
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2

    def solve(*flags):
        """The CLI's cameras stage with ``flags``: (cameras.json, photos registered,
        median rotation error in degrees after the best turn about the torus's axis)."""
        argv = [str(session.root), "cameras", "--mesh", "ground_truth/mesh.ply", "--force"]
        assert reconstruct_main([*argv, *flags]) == 0
        solved = json.loads(session.path("reconstruct/cameras.json").read_text())
        ok = [s for s in solved["shots"] if s["status"] == "ok"]
        estimate = np.array([np.asarray(s["world_from_cam"]) for s in ok])
        reference = np.array([true_poses[s["index"]] for s in ok])
        _, turned = turn_about_axis(estimate, reference, centre, np.array([0.0, 0.0, 1.0]))
        errors = [rotation_angle_deg(a, b) for a, b in zip(turned, reference, strict=True)]
        return solved, len(ok), float(np.median(errors))

    off, registered_off, error_off = solve("--contours", "off")
    auto, registered, error = solve()
    print(f"contours off {error_off:.4f} deg, auto {error:.4f} deg")
    assert registered >= registered_off - 1 and registered >= 30
    assert "contour_points" in auto["rounds"][-1] and "contour_points" not in off["rounds"][-1]
    assert error < 0.6 * error_off, (error, error_off)
    # The outline cannot pin the turn about the torus's axis: still reported.
    assert max(auto["placement_turn_sigma"]["sigma_deg"]) > WEAK_TURN_DEG
    assert len(auto["weakly_pinned"]) >= 1
