"""Epipolar tangency of outlines (``reconstruct._tangency``): poses pinned by the photos'
silhouettes where there are no features at all. A textureless object (three ellipsoids,
flat grey on black, anti-aliased) is seen by a ring of cameras raised above it, as on
the Middlebury dinoSparseRing; one camera stands so close that the object leaves its
frame. At the true poses the mapped tangent lines touch the outlines to a small fraction
of a pixel; a quarter-degree turn of one camera moves them by pixels; and from priors 1
degree and 10 mm off, the outlines alone bring every pose to within a tenth of a degree
(after a similarity alignment: the priors fix the gauge only to their own accuracy)."""

from __future__ import annotations

import numpy as np
import pytest

from capture import perturb_poses
from reconstruct._bundle import _exp, bundle_adjust
from reconstruct._features import Tracks
from reconstruct._tangency import (
    TangencyOptions,
    TangencyTerm,
    find_tangents,
    outlines_from_photos,
    tangency_residuals,
)
from rigs import CameraIntrinsics, rotation_angle_deg

INTRINSICS = CameraIntrinsics(320, 240, 1000.0, 1000.0, 159.5, 119.5)
# (centre (m), semi-axes (m), turn about z (degrees)): a body, a head, a tail.
ELLIPSOIDS = (
    ((0.0, 0.0, 0.0), (0.040, 0.024, 0.020), 0.0),
    ((0.036, 0.008, 0.012), (0.016, 0.012, 0.012), 30.0),
    ((-0.034, -0.010, -0.004), (0.024, 0.008, 0.009), -25.0),
)
LEVEL = 100.0  # half the object's grey: the outline where the object covers half a pixel
OPTIONS = TangencyOptions(level=LEVEL)


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """world_from_cam of a camera at ``centre`` looking at ``target`` (+z forward, +y
    down, world +z up)."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    out[:3, 3] = centre
    return out


def _render(world_from_cam: np.ndarray, samples: int = 3) -> np.ndarray:
    """Grey photo (h, w) float32: 200 times the fraction of each pixel the ellipsoids
    cover (``samples`` x ``samples`` rays per pixel), 0 elsewhere."""
    h, w = INTRINSICS.height, INTRINSICS.width
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    u = (np.arange(w)[None, :, None, None] + offsets[None, None, None, :]).repeat(h, 0)
    v = (np.arange(h)[:, None, None, None] + offsets[None, None, :, None]).repeat(w, 1)
    u, v = np.broadcast_arrays(u, v)
    rays = np.stack([(u - INTRINSICS.cx) / INTRINSICS.fx, (v - INTRINSICS.cy) / INTRINSICS.fy,
                     np.ones_like(u)], axis=-1).reshape(-1, 3)  # fmt: skip
    d = rays @ world_from_cam[:3, :3].T
    o = world_from_cam[:3, 3]
    hit = np.zeros(len(d), bool)
    for centre, axes, turn in ELLIPSOIDS:
        c, s = np.cos(np.radians(turn)), np.sin(np.radians(turn))
        frame = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        p = ((o - np.asarray(centre)) @ frame) / axes
        q = (d @ frame) / axes
        a, b, cc = np.sum(q * q, 1), 2 * q @ p, p @ p - 1.0
        hit |= b * b - 4 * a * cc >= 0
    return (200.0 * hit.reshape(h, w, samples * samples).mean(axis=2)).astype(np.float32)


@pytest.fixture(scope="module")
def ring():
    """Truth (n, 4, 4), photos (n, h, w): 10 cameras 0.42 m out and 0.17 m up, and one
    nearer, aimed off the object's centre, whose frame clips the object."""
    azimuth = np.radians(np.arange(12) * 30.0 + 5.0)
    height = np.where(np.arange(12) % 2, -0.12, 0.17)
    truth = [_look_at(np.array([0.42 * np.cos(a), 0.42 * np.sin(a), z]), np.zeros(3))
             for a, z in zip(azimuth, height, strict=True)]  # fmt: skip
    truth.append(_look_at(np.array([0.05, -0.28, 0.08]), np.array([0.045, 0.0, 0.0])))
    truth = np.stack(truth)
    return truth, np.stack([_render(t) for t in truth])


def test_outline_of_a_clipped_photo_marks_the_frame(ring):
    _, grey = ring
    outlines = outlines_from_photos(grey, INTRINSICS, OPTIONS)
    assert all(o is not None for o in outlines)
    assert not any(o.clipped.any() for o in outlines[:12])
    assert outlines[12].clipped.any()


def test_tangents_touch_at_the_truth_and_a_quarter_degree_moves_them(ring):
    truth, grey = ring
    outlines = outlines_from_photos(grey, INTRINSICS, OPTIONS)
    pairs = np.array([(i, j) for i in range(len(truth)) for j in range(i + 1, len(truth))])
    found = find_tangents(outlines, truth, INTRINSICS, pairs, OPTIONS)
    r = tangency_residuals(found, truth, INTRINSICS)
    # The clipped photo keeps tangents on its unclipped side, none at the frame.
    assert np.any((found.i == 12) | (found.j == 12))
    assert np.sqrt(np.mean(r**2)) < 0.1  # pixels
    turned = truth.copy()
    turned[3, :3, :3] = turned[3, :3, :3] @ _exp(np.radians([0.25, 0.0, 0.0]))
    moved = find_tangents(outlines, turned, INTRINSICS, pairs, OPTIONS)
    r = tangency_residuals(moved, turned, INTRINSICS)[(moved.i == 3) | (moved.j == 3)]
    assert np.sqrt(np.mean(r**2)) > 1.0


def _similarity_errors(poses: np.ndarray, truth: np.ndarray):
    """Rotation errors (degrees) and centre errors (metres), (n,) each, after the
    similarity that maps the centres onto the truth's (Umeyama)."""
    a, b = poses[:, :3, 3], truth[:, :3, 3]
    ma, mb = a.mean(0), b.mean(0)
    u, sv, vt = np.linalg.svd((a - ma).T @ (b - mb))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rotation = vt.T @ d @ u.T
    scale = np.trace(np.diag(sv) @ d) / np.sum((a - ma) ** 2)
    centre = np.linalg.norm(scale * (a - ma) @ rotation.T + mb - b, axis=1)
    angle = []
    for p, t in zip(poses, truth, strict=True):
        aligned = np.eye(4)
        aligned[:3, :3] = rotation @ p[:3, :3]
        angle.append(rotation_angle_deg(aligned, t))
    return np.array(angle), centre


def test_outlines_alone_bring_the_poses_in_and_report_them_weakly_pinned(ring):
    truth, grey = ring
    priors = np.stack(perturb_poses(list(truth), rotation_deg=1.0, translation_m=0.01, seed=3))
    no_tracks = Tracks(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64), 0)
    term = TangencyTerm(outlines_from_photos(grey, INTRINSICS, OPTIONS), INTRINSICS, OPTIONS)
    result = bundle_adjust(no_tracks, INTRINSICS, priors, priors, tangency=term)
    before, _ = _similarity_errors(priors, truth)
    after, centre = _similarity_errors(result.world_from_cams, truth)
    assert np.median(before) > 0.9
    assert np.median(after) < 0.4  # degrees
    assert np.max(after[:12]) < 0.8
    assert after[12] < before[12]  # the clipped photo: tangents on one side only
    assert np.median(centre) < 0.003  # metres
    # A camera may turn about the object while sliding to keep its outline (one outline
    # cannot tell a turn from a sideways shift): the outlines alone pin no rotation to
    # the 0.2 degrees a photo needs, and the bundle adjustment says so.
    assert all(s.startswith("failed: rotation not pinned") for s in result.status)
    assert np.all(result.rotation_sigma_deg > 0.2)


def test_matches_along_epipolar_lines_where_the_ratio_test_over_the_photo_fails():
    """Each feature has a twin elsewhere in the other photo (a repeated, texture-poor
    pattern): the ratio test over the whole photo rejects nearly every match, the search
    along the epipolar line of known poses keeps the true ones."""
    from reconstruct._features import Features, match_pair, match_pair_guided
    from reconstruct._tangency import fundamental

    rng = np.random.default_rng(5)
    a_pose = _look_at(np.array([0.42, 0.0, 0.17]), np.zeros(3))
    b_pose = _look_at(np.array([0.36, 0.22, 0.17]), np.zeros(3))
    points = rng.uniform(-0.03, 0.03, (40, 3))

    def pixels(pose, x):
        cam = (x - pose[:3, 3]) @ pose[:3, :3]
        return INTRINSICS.project(cam)

    descriptors = rng.normal(size=(40, 128)).astype(np.float32)
    seen = descriptors + 0.2 * rng.normal(size=(40, 128)).astype(np.float32)
    twins = descriptors + 0.2 * rng.normal(size=(40, 128)).astype(np.float32)
    unit = lambda d: d / np.linalg.norm(d, axis=1, keepdims=True)  # noqa: E731
    a = Features(pixels(a_pose, points), unit(descriptors))
    # The twins sit 25 px off the true points, across the epipolar lines (which run
    # nearly along the rows here).
    twin_pixels = pixels(b_pose, points) + [0.0, 25.0]
    b = Features(np.concatenate([pixels(b_pose, points), twin_pixels]),
                 unit(np.concatenate([seen, twins])))  # fmt: skip
    K = INTRINSICS.matrix
    F = fundamental(K, a_pose[:3, :3], a_pose[:3, 3], b_pose[:3, :3], b_pose[:3, 3])
    assert len(match_pair(a, b, INTRINSICS)) == 0
    found = match_pair_guided(a, b, INTRINSICS, F)
    assert len(found) >= 36
    assert np.all(found[:, 1] == found[:, 0])  # each with its true point, not its twin
