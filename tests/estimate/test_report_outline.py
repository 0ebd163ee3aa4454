"""The estimate report's coverage and union PSNR: an object pixel the render misses
counts, against the photo's object (backdrop less the platform) and the true outline."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from estimate._heldout import _OutlineScore, _photo_object
from estimate._views import View


def _view(mask, occluder=None):
    h, w = mask.shape
    return View(np.zeros((h, w, 3), np.float32), mask, np.full((h, w), -1), occluder)


def test_a_part_the_render_misses_costs_coverage_and_psnr():
    h, w = 60, 80
    reference = np.zeros((h, w), bool)
    reference[10:50, 10:70] = True
    drawn = reference.copy()
    drawn[30:50] = False  # the lower half of the object is not drawn
    photo8 = np.zeros((h, w, 3), np.uint8)
    photo8[reference] = 200
    rendered8 = np.zeros_like(photo8)
    rendered8[drawn] = 200  # perfect where drawn
    score = _OutlineScore()
    figures = score.add("photo", _view(drawn), rendered8, photo8, reference)
    assert 45 < figures["coverage_pct"] < 55
    # The missed half counts as 200 levels of error: about 10 log10(255^2 / (200^2 / 2)).
    assert 4.0 < figures["psnr_union_db"] < 6.0
    whole = _OutlineScore().add("photo", _view(reference), photo8, photo8, reference)
    assert whole["coverage_pct"] == 100.0 and whole["psnr_union_db"] > 100
    pooled = score.pooled()
    assert pooled["coverage_pct"] == figures["coverage_pct"]


def test_the_photos_object_leaves_out_the_platform_and_needs_a_backdrop():
    photo8 = np.zeros((40, 40, 3), np.uint8)
    photo8[5:20, 5:20] = 150  # the object
    photo8[20:40] = 90  # the platform, lit
    platform = np.zeros((40, 40), bool)
    platform[20:40] = True
    mask = _photo_object(photo8, _view(np.zeros((40, 40), bool), platform))
    assert mask.sum() == 15 * 15 and mask[5:20, 5:20].all()
    lit = np.full((40, 40, 3), 30, np.uint8)  # a lit backdrop: no outline to score
    assert _photo_object(lit, _view(np.zeros((40, 40), bool))) is None


def test_the_report_scores_the_union_on_a_simulated_session(small_pfa_estimate):
    session, run = small_pfa_estimate
    report = json.loads(session.path(f"estimate/{run}/report.json").read_text())
    # True geometry: the render draws nearly all of the object, by either reference.
    assert report["coverage_true_outline_pct"] > 97, report
    assert report["coverage_pct"] > 95, report
    # The union adds the outline's missed pixels to the rendered ones' error.
    assert report["psnr_union_db"] <= report["psnr_heldout_db"] + 0.5, report
    for view in report["views"]:
        assert {"coverage_pct", "psnr_union_db", "coverage_true_outline_pct"} <= set(view)


def test_platform_under_the_objects_base_counts_as_object():
    """Where the mesh lacks its lower part, the render shows the platform under the
    object's base: no camera above the platform sees it there, so it is a missed part of
    the object, not platform."""
    from estimate._heldout import _Footprint

    angles = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    disc = np.vstack([[0, 0, 0], np.stack([np.cos(angles), np.sin(angles), 0 * angles], 1)])
    faces = np.array([[0, 1 + k, 1 + (k + 1) % 32] for k in range(32)])
    # A box standing on the platform, 0.1 m wide, 0.2 m tall, centred at (0.3, 0), its
    # bottom missing (as a reconstruction that did not see it).
    box = o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.2)
    box.translate((0.25, -0.05, 0.0))
    v, f = np.asarray(box.vertices), np.asarray(box.triangles)
    f = f[~np.all(np.isclose(v[f][:, :, 2], 0.0), axis=1)]
    assert len(f) == 10
    footprint = _Footprint(v, f, (disc * 1.0, faces))
    under = footprint.under(np.array([[0.3, 0.0, 0.0], [0.34, 0.04, 0.0], [0.5, 0.0, 0.0],
                                      [0.0, 0.0, 0.0]]))  # fmt: skip
    assert under.tolist() == [True, True, False, False]
    h, w = 4, 4
    photo8 = np.full((h, w, 3), 120, np.uint8)
    photo8[0] = 0  # backdrop row
    occluder = np.zeros((h, w), bool)
    occluder[2:] = True  # the render shows the platform in the two lower rows
    points = np.array([[0.3, 0.0, 0.0]] * 4 + [[0.6, 0.0, 0.0]] * 4)  # row 2 under the box
    view = View(np.zeros((h, w, 3), np.float32), np.zeros((h, w), bool),
                np.full((h, w), -1), occluder, points)  # fmt: skip
    mask = _photo_object(photo8, view, footprint)
    assert mask[1].all() and mask[2].all() and not mask[3].any() and not mask[0].any()


def test_platform_seen_through_an_opening_or_under_an_overhang_stays_platform():
    """A torus on the platform: under its tube is object; its hole and the ground under
    its outer overhang are in the cameras' sight and stay platform."""
    from estimate._heldout import _Footprint

    torus = o3d.geometry.TriangleMesh.create_torus(
        torus_radius=0.1, tube_radius=0.04, radial_resolution=60, tubular_resolution=30
    )
    torus.translate((0.0, 0.0, 0.04))  # resting on z = 0
    angles = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    disc = 0.3 * np.vstack([[0, 0, 0], np.stack([np.cos(angles), np.sin(angles), 0 * angles], 1)])
    faces = np.array([[0, 1 + k, 1 + (k + 1) % 32] for k in range(32)])
    footprint = _Footprint(np.asarray(torus.vertices), np.asarray(torus.triangles), (disc, faces))
    points = np.array([[0.0, 0.0, 0.0],    # the hole's centre
                       [0.1, 0.0, 0.0],    # under the tube's lowest line
                       [0.0, -0.105, 0.0],  # under the tube, off its lowest line
                       [0.135, 0.0, 0.0],  # under the outer overhang
                       [0.2, 0.0, 0.0]])  # fmt: skip
    assert footprint.under(points).tolist() == [False, True, True, False, False]


@pytest.mark.parametrize("sigma", [1.0, 2.0, 4.0])
def test_the_noise_estimate_finds_the_photos_noise_under_smooth_shading(sigma):
    from estimate._heldout import noise_sigma8

    rng = np.random.default_rng(int(sigma))
    y, x = np.mgrid[0:200, 0:300]
    shading = 60 + 80 * np.sin(x / 40.0) + y / 4.0  # ramps and curvature, as on a surface
    clean = np.repeat(shading[:, :, None], 3, axis=2)
    photo = np.clip(np.rint(clean + rng.normal(0, sigma, clean.shape)), 0, 255).astype(np.uint8)
    mask = np.zeros((200, 300), bool)
    mask[20:180, 30:270] = True
    # Quantisation adds 1/12 level^2; within 10 % of the noise put in.
    assert noise_sigma8(photo, mask) == pytest.approx(np.hypot(sigma, 12**-0.5), rel=0.1)
    assert noise_sigma8(photo, np.zeros_like(mask)) is None
