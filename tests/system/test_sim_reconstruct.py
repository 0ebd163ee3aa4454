"""Registration and merge of the simulated gantry's range scans, against the simulator's truth.

The rig is the shipped ``rigs/sim.toml`` with small photos and four shots (photos are not
used here): the blob, ten 320 x 240 range scans 60 degrees apart with 0.2 mm range noise,
every scan's pose prior off by 3 degrees about the scanner and 3 mm. The range grids keep
their size: at 160 x 120 (1.2 mm sample spacing) two of the blob's scans were placed on
wrong, slid poses that pass the fitness and free-space tests.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture import Session
from capture._cli import main
from reconstruct import MERGED, REGISTRATION, run_merge, run_register
from rigs import read_ply, rotation_angle_deg
from tests.conftest import SMALL, write_rig

MAX_ROTATION_DEG = 0.1
MAX_SHIFT_M = 0.0002

PHOTOS = {k: SMALL[k] for k in ("width", "height", "cx", "cy")}


@pytest.fixture(scope="module")
def registered(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sim-reconstruct")
    rig = write_rig(folder / "rigs", "sim.toml", **PHOTOS, num_shots="4")
    path = folder / "session"
    assert main([str(path), "--rig", str(rig)]) == 0
    session = Session.open(path)
    run_register(session)
    merge = run_merge(session).summary
    registration = json.loads(session.path(REGISTRATION).read_text())
    truth = json.loads(session.path("ground_truth/scans.json").read_text())
    truth = {e["file"]: np.array(e["world_from_scan"]) for e in truth["scans"]}
    return session, registration, truth, merge


def _anchor_correction(registration, truth) -> np.ndarray:
    """truth world_from_anchor @ inv(registered world_from_anchor): registered world -> truth.

    The anchor keeps its prior pose, and the simulator perturbs every prior, the anchor's
    as well (3 degrees about the scanner, 3 mm: some 15 mm at the object). Nothing in the
    session fixes the world frame better than that prior, so registration is checked in
    the anchor's frame: every scan's anchor_from_scan against the truth's.
    """
    anchor = registration["anchor"]
    estimate = {e["file"]: e for e in registration["scans"]}
    return truth[anchor] @ np.linalg.inv(np.array(estimate[anchor]["world_from_scan"]))


def test_every_scan_registers_within_a_tenth_of_a_degree_and_0_2_mm(registered):
    """Each scan's pose relative to the anchor against the truth's.

    The shift is measured at the centroid of the scan's samples, not at the scanner's
    origin 0.4 m away, where a rotation error of 0.1 degrees alone moves 0.7 mm while
    moving the samples by at most 0.1 mm: what the model needs is where the samples land.
    """
    session, registration, truth, _ = registered
    correction = _anchor_correction(registration, truth)
    errors = {}
    for entry in registration["scans"]:
        assert entry["status"] == "ok", entry
        estimate = correction @ np.array(entry["world_from_scan"])
        true = truth[entry["file"]]
        centroid = read_ply(session.path(entry["file"])).vertices.mean(axis=0)
        shift = (estimate - true)[:3, :3] @ centroid + (estimate - true)[:3, 3]
        errors[entry["file"]] = (
            round(rotation_angle_deg(estimate, true), 4),
            round(float(np.linalg.norm(shift)), 6),
        )
    assert max(e[0] for e in errors.values()) <= MAX_ROTATION_DEG, errors
    assert max(e[1] for e in errors.values()) <= MAX_SHIFT_M, errors


def test_registration_gives_the_same_poses_to_the_bit_when_run_again(registered):
    """open3d sums over threads in whatever order they finish; on several threads the
    poses differed in their 12th to 15th digit from run to run, which the cameras stage
    turned into 0.02 degrees (reconstruct._register._one_open3d_thread)."""
    from reconstruct import load_scans, register_scans

    session, registration, _, _ = registered
    again = register_scans(load_scans(session), anchor=0)
    for entry, result in zip(registration["scans"], again, strict=True):
        assert entry["file"] == result.name
        np.testing.assert_array_equal(np.asarray(result.world_from_scan), entry["world_from_scan"])


def test_merged_mesh_lies_within_half_a_voxel_of_the_true_surface(registered):
    """Median distance from the merged mesh's vertices to the true mesh (world frame of the
    truth, through the anchor correction), over what the scans saw: the object's
    underside, never scanned, is filled (volumetric diffusion) and checked apart."""
    from tests.truth import distance_to_truth, seen_by_scans

    session, registration, truth, merge = registered
    # Every scan merged: one scan alone would lie on the truth just as well.
    assert merge["scans_merged"] == len(truth), merge
    voxel_m = merge["voxel_mm"] / 1000.0
    correction = _anchor_correction(registration, truth)
    merged = read_ply(session.path(MERGED))
    seen = seen_by_scans(session, merged.vertices, within_m=voxel_m)
    d = distance_to_truth(session, merged.vertices, correction)
    assert np.median(d[seen]) <= voxel_m / 2, (float(np.median(d[seen])), voxel_m)
    # The bound is loose; what the range smoothing buys is held here: 0.019 mm
    # with the default 7 x 7 cells, 0.040 from the raw ranges (the scanner's 0.2 mm
    # noise), which the cameras stage feels as 0.05 against 0.10 degrees.
    assert np.median(d[seen]) <= 0.000025, float(np.median(d[seen]))
    # The fill: the blob's underside below the lowest scanner's view, about a quarter of
    # the area, closed (no boundary edge) and within the grid's margin of the truth.
    assert 5 < merge["filled_area_pct"] < 35, merge
    assert 0.6 < np.mean(seen) < 0.95
    from rigs import unique_edges

    edges, inverse = unique_edges(merged.faces)
    assert np.all(np.bincount(inverse, minlength=len(edges)) == 2)
    assert np.percentile(d[~seen], 50) < 0.01
    # No face of zero area (two corners at one position): such a face has no normal,
    # and the clean-up's hole closing made some before they were removed after it.
    corners = merged.vertices[merged.faces]
    area = 0.5 * np.linalg.norm(
        np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1
    )
    assert np.count_nonzero(area == 0) == 0


@pytest.fixture(scope="module")
def seed13_scans(tmp_path_factory):
    """The shipped gantry with seed 13 (other prior errors, placement and noise): its scans
    and their true poses in the anchor's prior frame (the frame registration works in)."""
    from reconstruct import load_scans

    folder = tmp_path_factory.mktemp("sim-seed13")
    rig = write_rig(folder / "rigs", "sim.toml", **PHOTOS, num_shots="4", seed="13")
    path = folder / "session"
    assert main([str(path), "--rig", str(rig)]) == 0
    session = Session.open(path)
    scans = load_scans(session)
    truth = json.loads(session.path("ground_truth/scans.json").read_text())["scans"]
    truth = [np.array(e["world_from_scan"]) for e in truth]
    correction = scans[0].world_from_scan_prior @ np.linalg.inv(truth[0])
    return scans, [correction @ t for t in truth]


@pytest.mark.heavy
def test_a_scan_slid_or_turned_on_a_round_blob_is_re_placed(seed13_scans):
    """Seed 13's blob: without the re-check after the joint fit, one scan joined turned
    179.5 degrees (RANSAC's answer after an earlier scan, since pulled back by the joint
    fit, had slid 33 degrees along the surface; 83 % fitness, 6 % seen through) and
    bent the other eight 0.17-0.52 degrees off. With it: at most 0.12 degrees."""
    from reconstruct import register_scans

    scans, truth = seed13_scans
    results = register_scans(scans, anchor=0)
    errors = [
        round(rotation_angle_deg(r.world_from_scan, t), 3)
        for r, t in zip(results, truth, strict=True)
    ]
    assert all(r.status == "ok" for r in results), [r.status for r in results]
    assert max(errors) <= 0.2, errors


def test_the_re_check_replaces_only_a_contradicted_pose(seed13_scans):
    """At the true poses nothing is re-placed; a scan turned half a turn about the
    vertical through the object (its points on the far side, in space the others saw
    through) is fitted again from its prior and lands within 0.5 degrees of the truth."""
    from reconstruct._register import (
        RegistrationOptions,
        _recheck_placements,
        prepare_scan,
        registration_scales,
    )

    scans, truth = seed13_scans
    options = RegistrationOptions()
    prepared = [prepare_scan(s, options) for s in scans]
    spacing, margin, schedule = registration_scales(prepared, options)
    priors = [p.prior for p in prepared]
    placed = list(range(len(scans)))

    poses = {i: truth[i].copy() for i in placed}
    args = (prepared, placed, poses, priors, 0, spacing, schedule, margin, options)
    assert _recheck_placements(*args) == []
    assert all(np.array_equal(poses[i], truth[i]) for i in placed)

    # The object's centre: the mean of every scan's samples in the world.
    centres = [
        p.points.mean(axis=0) @ t[:3, :3].T + t[:3, 3] for p, t in zip(prepared, truth, strict=True)
    ]
    world_centre = np.mean(centres, axis=0)
    turn = np.eye(4)
    turn[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    turn[:3, 3] = world_centre - turn[:3, :3] @ world_centre
    poses[2] = turn @ truth[2]
    assert _recheck_placements(*args) == [2]
    assert rotation_angle_deg(poses[2], truth[2]) <= 0.5


def test_a_pose_the_joint_fit_carried_away_is_reported_failed(registered, monkeypatch):
    """If the joint fit leaves a scan where it overlaps nothing (the simulated leaf's top
    view ended 5.8 m away with fitness 0), the scan is failed, not placed."""
    import reconstruct._register as register
    from reconstruct import load_scans

    session = registered[0]
    joint = register._refine_jointly

    def carried_away(prepared, placed, poses, *args):
        refined, ill_posed = joint(prepared, placed, poses, *args)
        refined[3] = refined[3].copy()
        refined[3][:3, 3] += [2.0, 5.0, 1.0]
        return refined, ill_posed

    monkeypatch.setattr(register, "_refine_jointly", carried_away)
    scans = load_scans(session)
    results = register.register_scans(scans, anchor=0)
    assert results[3].world_from_scan is None
    s3 = results[3].status
    assert s3.startswith("failed: the joint fit carried it 5"), results[3]
    assert "mm from its prior (limit" in results[3].status and "of the scan's extent" in s3
    assert all(r.world_from_scan is not None for k, r in enumerate(results) if k != 3)
    # Without the limit on the distance from the prior, its overlap tells.
    unlimited = register.RegistrationOptions(max_prior_turn_deg=None, max_prior_shift=None)
    results = register.register_scans(scans, anchor=0, options=unlimited)
    assert results[3].world_from_scan is None
    assert results[3].status.startswith("failed: after the joint fit only 0% of it")
