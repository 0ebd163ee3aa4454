"""Photos-only bundle adjustment (``cameras --no-mesh``) on synthetic tracks with known
truth: a ring of cameras around a cloud of points, as on the Middlebury templeRing,
observed with pixel noise, a few gross mismatches, lens distortion, and priors 1 degree
and 10 mm off. After a similarity alignment to the truth (the priors fix the gauge only
to their own accuracy), the poses must be far closer than the priors."""

from __future__ import annotations

import numpy as np
import pytest

from capture import perturb_poses
from reconstruct._bundle import BundleOptions, bundle_adjust
from reconstruct._features import Tracks
from reconstruct._tracks import _inv
from rigs import CameraIntrinsics, rotation_angle_deg

NOISE_PX = 0.3


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """world_from_cam of a camera at ``centre`` looking at ``target`` (+z forward, +y
    down in the image, world +z up)."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, y, z], axis=1)
    out[:3, 3] = centre
    return out


def _ring(seed=0, num_photos=30, num_points=2000, outliers=0.02):
    rng = np.random.default_rng(seed)
    intrinsics = CameraIntrinsics(640, 480, 1500.0, 1500.0, 319.5, 239.5, (-0.05, 0.03, 0, 0, 0))
    azimuth = np.linspace(0, 2 * np.pi, num_photos, endpoint=False)
    truth = np.stack(
        [_look_at(np.array([0.5 * np.cos(a), 0.5 * np.sin(a), 0.18]), np.zeros(3)) for a in azimuth]
    )
    # Points on a bumpy sphere of 8 cm; each seen from the cameras within 50 degrees of
    # its outward normal (the far side is hidden), as features are.
    direction = rng.normal(size=(num_points, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    points = direction * (0.08 + 0.01 * rng.uniform(-1, 1, (num_points, 1)))
    photo, pixel, track = [], [], []
    for i, wfc in enumerate(truth):
        view = wfc[:3, 3] - points
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        facing = np.einsum("ij,ij->i", view, direction) > np.cos(np.radians(50))
        cfw = _inv(wfc)
        cam = points @ cfw[:3, :3].T + cfw[:3, 3]
        uv = intrinsics.project(cam)
        inside = np.all((uv >= 0) & (uv < [640, 480]), axis=1)
        for k in np.flatnonzero(facing & inside):
            photo.append(i)
            pixel.append(uv[k] + rng.normal(0, NOISE_PX, 2))
            track.append(k)
    photo, pixel, track = np.array(photo), np.array(pixel), np.array(track)
    # Gross mismatches: a few observations anywhere in their photo.
    bad = rng.random(len(photo)) < outliers
    pixel[bad] = rng.uniform([0, 0], [640, 480], (int(bad.sum()), 2))
    order = np.argsort(track, kind="stable")
    _, track = np.unique(track[order], return_inverse=True)
    tracks = Tracks(photo[order], pixel[order], track, int(track.max() + 1))
    priors = np.array(
        perturb_poses(list(truth), rotation_deg=1.0, translation_m=0.01, seed=seed + 1)
    )
    return intrinsics, tracks, truth, priors


def _aligned_rotation_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Degrees per photo after the similarity (Umeyama on the centres) that best maps the
    estimate onto the truth."""
    a, b = estimate[:, :3, 3], truth[:, :3, 3]
    h = (a - a.mean(0)).T @ (b - b.mean(0))
    u, _, vt = np.linalg.svd(h)
    rotation = vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
    out = []
    for e, t in zip(estimate, truth, strict=True):
        aligned = np.eye(4)
        aligned[:3, :3] = rotation @ e[:3, :3]
        out.append(rotation_angle_deg(aligned, t))
    return np.array(out)


@pytest.fixture(scope="module")
def ring():
    return _ring()


def test_photos_only_bundle_adjustment_recovers_the_poses(ring):
    intrinsics, tracks, truth, priors = ring
    result = bundle_adjust(tracks, intrinsics, priors, priors)
    errors = _aligned_rotation_errors(result.world_from_cams, truth)
    prior_errors = _aligned_rotation_errors(priors, truth)
    assert np.median(prior_errors) > 0.5  # the start is well off
    # Measured: 0.068 median, 0.131 max; the resection-intersection alternation this
    # replaced stayed by its priors (0.94 median, 1.33 max). With a narrow field of view
    # a photo's rotation trades off against its position; the priors settle the rest.
    assert np.median(errors) < 0.1 and errors.max() < 0.2
    assert all(s == "ok" for s in result.status)
    # The gross mismatches are dropped; the inliers are at the noise.
    assert result.history[-1]["median_px"] < 1.1 * 0.353 * NOISE_PX / 0.3
    assert np.all(result.rms_px < 2 * NOISE_PX)
    assert np.all(result.rotation_sigma_deg < 0.2)


def test_a_photo_the_tracks_do_not_pin_is_reported(ring):
    intrinsics, tracks, truth, priors = ring
    # Photo 7 keeps only its observations within 80 px of the image centre (about 45): too
    # few for a photo, or too close together to tell its rotation from its position.
    of7 = tracks.photo == 7
    central = np.linalg.norm(tracks.pixel - [319.5, 239.5], axis=1) < 80
    keep = ~of7 | central
    assert 20 < np.sum(of7 & central) < 100
    thin = Tracks(tracks.photo[keep], tracks.pixel[keep], tracks.track[keep], tracks.num_tracks)
    result = bundle_adjust(thin, intrinsics, priors, priors, options=BundleOptions())
    assert result.status[7].startswith("failed: rotation not pinned")  # measured sigma 0.47
    assert [k for k, s in enumerate(result.status) if s != "ok"] == [7]
    # Fewer than min_inliers observations fail too.
    fewer = ~of7 | (np.cumsum(of7) <= 12)
    thin = Tracks(tracks.photo[fewer], tracks.pixel[fewer], tracks.track[fewer], tracks.num_tracks)
    result = bundle_adjust(thin, intrinsics, priors, priors)
    assert result.status[7].startswith("failed: 12 inlier observations")


def test_a_photo_whose_observations_disagree_is_reported(ring):
    intrinsics, tracks, truth, priors = ring
    rng = np.random.default_rng(5)
    of7 = tracks.photo == 7
    pixel = tracks.pixel.copy()
    pixel[of7] += rng.normal(0, 0.8, (int(of7.sum()), 2))  # far noisier than the rest
    noisy = Tracks(tracks.photo, pixel, tracks.track, tracks.num_tracks)
    result = bundle_adjust(noisy, intrinsics, priors, priors)
    assert result.status[7].startswith("failed: reprojection RMS")
    assert "times the photos' median" in result.status[7]
    assert [k for k, s in enumerate(result.status) if s != "ok"] == [7]


@pytest.mark.slow
def test_cameras_no_mesh_on_part_of_the_real_templering(tmp_path, shared_data):
    """The stage end to end on 16 neighbouring templeRing views (about 20 s)."""
    import dataclasses
    import json

    import cv2

    from capture import (
        Session,
        import_photos_middlebury,
        parse_middlebury_par,
        write_middlebury_par,
    )
    from capture._import_middlebury import detect_image_turns
    from reconstruct import CamerasConfig, run_cameras

    temple = shared_data / "middlebury-templeRing"
    if not (temple / "templeR_par.txt").is_file():
        pytest.skip(f"{temple} not present")
    views = parse_middlebury_par((temple / "templeR_par.txt").read_text(), source="par")
    centres = np.array([np.asarray(v.world_from_cam)[:3, 3] for v in views])
    offset = centres - centres.mean(axis=0)
    azimuth = np.arctan2(offset[:, 1], offset[:, 0])
    views = [views[k] for k in np.argsort(azimuth)[:16]]  # a third of the ring
    published = np.array([v.world_from_cam for v in views])
    images = [cv2.imread(str(temple / v.name), cv2.IMREAD_GRAYSCALE) for v in views]
    turns = detect_image_turns(views, images).turns  # the files are turned
    priors = perturb_poses(list(published), rotation_deg=1.0, translation_m=0.01, seed=3)
    par = tmp_path / "par.txt"
    par.write_text(
        write_middlebury_par(
            [dataclasses.replace(v, world_from_cam=p) for v, p in zip(views, priors, strict=True)]
        )
    )
    import_photos_middlebury(
        tmp_path / "s",
        par,
        images_dir=temple,
        image_turns={v.name: int(k) for v, k in zip(views, turns, strict=True)},
    )
    session = Session.open(tmp_path / "s")
    result = run_cameras(session, CamerasConfig(photos_only=True))
    document = json.loads(session.path("reconstruct/cameras.json").read_text())
    assert document["mode"] == "photos-only"
    shots = document["shots"]
    ok = [k for k, s in enumerate(shots) if s["status"] == "ok"]
    assert len(ok) >= 15 and result.summary["registered"] == len(ok)
    solved = np.array([shots[k]["world_from_cam"] for k in ok])

    # On a third of the ring the similarity to the published poses is loosely fixed (by
    # 16 centres on an arc): measure the rotations between neighbouring views instead
    # (measured 0.037 degrees median, 0.089 max; the priors' 1.39 median).
    def relative(poses):
        return [np.linalg.inv(a) @ b for a, b in zip(poses[:-1], poses[1:], strict=True)]

    errors = np.array(
        [
            rotation_angle_deg(a, b)
            for a, b in zip(relative(solved), relative(published[ok]), strict=True)
        ]
    )
    prior_errors = np.array(
        [
            rotation_angle_deg(a, b)
            for a, b in zip(relative(np.array(priors)), relative(published), strict=True)
        ]
    )
    assert np.median(prior_errors) > 1.0
    assert np.median(errors) < 0.1 and errors.max() < 0.3
    assert all(shots[k]["reprojection_rms_px"] < 1.0 for k in ok)


def test_mode_priors_writes_the_published_poses_unrefined(tmp_path, shared_data, capsys):
    """``cameras --mode priors`` on the real dinoSparseRing: the imported calibration as
    it stands, every photo ok; a shot without a prior pose is refused, named."""
    import json

    from capture._cli import main as capture_main
    from capture._import_middlebury import parse_middlebury_par
    from reconstruct._cli import main as reconstruct_main

    par = shared_data / "middlebury-dinoSparseRing" / "dinoSR_par.txt"
    if not par.is_file():
        pytest.skip(f"{par} not present")
    session = tmp_path / "dino"
    assert capture_main([str(session), "import-photos", "--middlebury", str(par)]) == 0
    assert reconstruct_main([str(session), "cameras", "--mode", "priors"]) == 0
    document = json.loads((session / "reconstruct/cameras.json").read_text())
    assert document["mode"] == "priors" and len(document["shots"]) == 16
    views = parse_middlebury_par(par.read_text(), source="par")  # imported in this order
    for shot, view in zip(document["shots"], views, strict=True):
        assert shot["status"] == "ok"
        pose, truth = np.asarray(shot["world_from_cam"]), np.asarray(view.world_from_cam)
        # The centre is the published one (a turned file turns the camera frame only).
        np.testing.assert_allclose(pose[:3, 3], truth[:3, 3], atol=1e-9)
    shots = session / "capture/shots.jsonl"
    records = [json.loads(line) for line in shots.read_text().splitlines()]
    del records[2]["rig_from_cam_prior"]
    shots.write_text("".join(json.dumps(r) + "\n" for r in records))
    capsys.readouterr()
    assert reconstruct_main([str(session), "cameras", "--mode", "priors", "--force"]) == 1
    err = capsys.readouterr().err
    assert "no prior pose" in err and records[2]["image"] in err, err
