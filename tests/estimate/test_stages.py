"""Which photos the estimate holds out and which it leaves out around them (Fig. 4)."""

from __future__ import annotations

import numpy as np
import pytest

from estimate import DEFAULT_DIFFUSE_RMS, DEFAULT_LAMBDA, EstimateError, heldout_photos
from estimate._stages import run_name


def _ring(num=36, radius=0.5):
    """Cameras every 10 degrees of azimuth around an object at the origin."""
    cameras = []
    for k in range(num):
        a = np.radians(10.0 * k)
        pose = np.eye(4)
        pose[:3, 3] = radius * np.array([np.cos(a), np.sin(a), 0.0])
        cameras.append((None, pose))
    return cameras


def test_every_kth_photo_is_held_out_and_none_excluded_by_default():
    held, excluded = heldout_photos(_ring(), list(range(36)), np.zeros((2, 3)), 8, None, 0.0, "x")
    assert list(np.flatnonzero(held)) == [0, 8, 16, 24, 32] and not excluded.any()


def test_the_cone_leaves_out_exactly_the_photos_within_it():
    cameras, shots = _ring(), list(range(100, 136))
    object_points = np.array([[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]])  # centred at 0
    held, excluded = heldout_photos(cameras, shots, object_points, 0, [118], 25.0, "x")
    assert list(np.flatnonzero(held)) == [18]
    # 10 and 20 degrees away on both sides; 30 degrees is outside the cone.
    assert list(np.flatnonzero(excluded)) == [16, 17, 19, 20]
    with pytest.raises(EstimateError, match=r"heldout_shots: shots \[7\] are not usable"):
        heldout_photos(cameras, shots, object_points, 0, [7], 0.0, "cameras.json")


def test_run_names_differ_whenever_the_true_base_mesh_does():
    # Runs must never overwrite each other: the true mesh's base faces and levels are
    # settings of a ground-truth run and name its folder when not the default.
    base = {
        "method": "pfa", "dim": 2, "codewords": 256, "lambda": DEFAULT_LAMBDA["pfa"],
        "subdivision": 3, "spacing_px": 1.0, "training_size": 10000,
        "diffuse_rms": DEFAULT_DIFFUSE_RMS, "geometry": "ground-truth",
    }  # fmt: skip
    names = {
        run_name("pfa", {**base, "base_faces": faces, "levels": levels})
        for faces in (200, 1000)
        for levels in (2, 3, 4)
    }
    assert len(names) == 6
    assert run_name("pfa", {**base, "base_faces": 1000, "levels": 4}) == run_name("pfa", base)
    assert run_name("pfa", base).endswith("-gt")
    assert run_name("pfa", {**base, "base_faces": 200, "levels": 3}).endswith("-b200-r3-gt")


def test_the_cli_and_the_stage_share_one_default_estimate():
    # The default measured on the front (bench_front, bench_demo): four PFA subspaces of
    # q = 1 at s = 4, lambda 0.3; the CLI's flags leave the method's own defaults to the
    # stage, so both name the same run.
    from estimate import DEFAULT_CODEWORDS, EstimateConfig
    from estimate._cli import parser
    from rigs.config import from_args

    config = from_args(EstimateConfig, parser().parse_args(["session"]))
    assert config == EstimateConfig()
    assert config.method == "hybrid" and config.dim == 1 and config.subdivision == 4
    assert config.codebook_size == 4 and config.thin_plate_weight == 0.3
    settings = {"codewords": DEFAULT_CODEWORDS["hybrid"], "dim": 1, "subdivision": 4,
                "lambda": DEFAULT_LAMBDA["hybrid"], "spacing_px": 1.0, "training_size": 10000,
                "diffuse_rms": DEFAULT_DIFFUSE_RMS, "geometry": "reconstruct"}  # fmt: skip
    assert run_name("hybrid", settings) == "hybrid-k4-q1-l0.3-s4"
    # A run scored against another backdrop level keeps its own report.
    assert run_name("hybrid", {**settings, "backdrop_level": 60}) == "hybrid-k4-q1-l0.3-s4-bg60"


def test_the_cli_warns_when_the_surface_was_made_from_held_out_photos():
    from estimate._cli import warnings

    summary = {"coverage_pct": 99.5, "grid_points": 100, "unseen_points": 0}
    assert warnings({**summary, "heldout_seen_by_geometry": []}) == []
    (line,) = warnings({**summary, "heldout_seen_by_geometry": [6, 12]})
    assert "made from 2 of the held-out photos (shots 6, 12)" in line
    assert "--heldout-every" in line
