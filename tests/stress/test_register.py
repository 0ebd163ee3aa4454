"""Registration on scans whose geometry cannot fix every pose direction, in metres and
millimetres, from float32 and float64 points (synthetic grids: ``_synthetic.py``).

Without the conditioning test, ICP slides planar, spherical and cylindrical scans 8 to
20 degrees and 7 to 17 mm from 1-degree priors and calls them "ok" (measured before the
guard went in); with it they are reported ill-posed, the direction is named, and the
pose stays by its prior.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture import Session, append_jsonl, atomic_write_bytes, sha256_bytes
from reconstruct import REGISTRATION, register_scans, run_merge, run_register
from rigs import encode_ply
from tests.stress._synthetic import CYLINDER_R, SPHERE_R, pose_error, scans

# How far the priors are off the truth (1 degree, about 1.7 mm): an ill-posed scan must
# stay about as close as that, not slide away.
PRIOR_DEG, PRIOR_M = 1.0, 0.002


@pytest.fixture(scope="module")
def registered():
    """kind -> (results, truth) in metres, the scans the registration saw."""
    out = {}
    for kind in ("plane", "sphere", "cylinder", "bumps"):
        grids, truth = scans(kind)
        out[kind] = (register_scans(grids), truth, grids)
    return out


def _axes(status: str, word: str) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """The directions a status names: (axis, point the rotation axis passes through)."""
    out = []
    for part in status.split("(", 1)[1].split("; world frame")[0].split("; "):
        if not part.startswith(word):
            continue
        numbers = [
            float(x)
            for x in part.replace("(", " ").replace(")", " ").replace(",", " ").split()[2:]
            if x not in ("through",)
        ]
        out.append((np.array(numbers[:3]), np.array(numbers[3:6]) if len(numbers) >= 6 else None))
    return out


def _distance_to_line(point, axis, through) -> float:
    d = np.asarray(point) - through
    return float(np.linalg.norm(d - (d @ axis) * axis / (axis @ axis)))


@pytest.mark.parametrize("kind", ["plane", "sphere", "cylinder"])
def test_symmetric_scans_are_reported_ill_posed_and_stay_by_their_priors(registered, kind):
    results, truth, _ = registered[kind]
    assert results[0].status == "ok"  # the anchor
    for result, true in zip(results[1:], truth[1:], strict=True):
        assert result.status.startswith("ill-posed: the overlaps leave"), result.status
        assert result.world_from_scan is not None and np.all(np.isfinite(result.world_from_scan))
        degrees, metres = pose_error(result.world_from_scan, true)
        assert degrees < 1.5 * PRIOR_DEG and metres < 2.5 * PRIOR_M, (kind, degrees, metres)


def test_the_unfixed_directions_are_the_surfaces_symmetries(registered):
    # Plane z = 0: two translations in it and a rotation about its normal.
    for result in registered["plane"][0][1:]:
        assert "3 of the pose's 6 directions" in result.status
        for axis, _ in _axes(result.status, "translation"):
            assert abs(axis[2]) < 0.05
        ((normal, _),) = _axes(result.status, "rotation")
        assert abs(abs(normal[2]) - 1) < 0.01
    # Sphere: three rotations, every axis through its centre.
    for result in registered["sphere"][0][1:]:
        rotations = _axes(result.status, "rotation")
        assert len(rotations) == 3 and not _axes(result.status, "translation"), result.status
        for axis, through in rotations:
            assert _distance_to_line([0, 0, -SPHERE_R], axis, through) < 0.003
    # Cylinder about the line y through (0, *, -R): a slide along it and a turn about it.
    for result in registered["cylinder"][0][1:]:
        ((slide, _),) = _axes(result.status, "translation")
        ((turn, through),) = _axes(result.status, "rotation")
        assert abs(abs(slide[1]) - 1) < 0.02 and abs(abs(turn[1]) - 1) < 0.02
        assert abs(through[0]) < 0.002 and abs(through[2] + CYLINDER_R) < 0.002


def test_a_surface_without_symmetry_is_well_posed_and_accurate(registered):
    results, truth, _ = registered["bumps"]
    for result, true in zip(results, truth, strict=True):
        assert result.status == "ok", result.status
        degrees, metres = pose_error(result.world_from_scan, true)
        assert degrees < 0.2 and metres < 0.0001, (degrees, metres)


def test_scans_that_fit_convincingly_join_in_the_same_round(registered):
    # Both non-anchor scans fit the anchor from their priors: they join together, in one
    # round of ICP runs instead of two, and land where the one-a-round registration put
    # them (the bounds of the test above).
    grids, truth = scans("bumps")
    rounds: list = []
    results = register_scans(grids, debug=rounds)
    assert len(rounds) == 1 and len(rounds[0]) == len(grids) - 1, rounds
    assert [r.how for r in results] == ["anchor", "prior", "prior"]
    for result, true in zip(results, truth, strict=True):
        degrees, metres = pose_error(result.world_from_scan, true)
        assert degrees < 0.2 and metres < 0.0001, (degrees, metres)


def test_confidence_weights_discount_biased_grazing_samples_and_keep_a_clean_fit(registered):
    """``fine_weight_power`` weights the final fit's residuals by the pair's confidences
    (cosine between normal and line of sight), as a scanner whose range error grows at
    grazing incidence would want. One scan's samples at a cosine below 0.93 (41 % of
    them, on the bumps' flanks) are moved 0.3 mm along the line of sight: unweighted,
    the fit follows them (measured 0.45 mm off); with a steep power (20) it is pulled
    much less (0.11 mm). On the clean scans, power 2 stays as accurate as unweighted.
    (The rotations here are at their noise, 0.1-0.15 degrees either way.)"""
    import dataclasses

    from reconstruct import RegistrationOptions, grid_normals, sample_weights

    plain, truth, grids = registered["bumps"]
    weighted = register_scans(grids, options=RegistrationOptions(fine_weight_power=2.0))
    for b, true in zip(weighted, truth, strict=True):
        assert b.status == "ok", b.status
        degrees, metres = pose_error(b.world_from_scan, true)
        assert degrees < 0.2 and metres < 0.0001, (degrees, metres)

    scan = grids[1]
    cos = sample_weights(scan, np.nan_to_num(grid_normals(scan)), edge_cells=0.0)
    grazing = cos < 0.93
    assert 0.2 < grazing.mean() < 0.6, grazing.mean()  # the test has something to discount
    points = scan.points_scan.copy()
    points[grazing] += 0.0003 * scan.sensor_scan
    biased = [grids[0], dataclasses.replace(scan, points_scan=points), *grids[2:]]
    metres = {}
    for power in (0.0, 20.0):
        result = register_scans(biased, options=RegistrationOptions(fine_weight_power=power))
        metres[power] = pose_error(result[1].world_from_scan, truth[1])[1]
    assert metres[0.0] > 0.0003 and metres[20.0] < metres[0.0] / 3, metres

    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="fine_weight_power: expected a finite number"):
            register_scans(grids, options=RegistrationOptions(fine_weight_power=bad))


@pytest.mark.parametrize("kind", ["plane", "bumps"])
def test_millimetres_give_the_same_poses_and_statuses_as_metres(registered, kind):
    """Every length scaled by 1000: the same fit, the same statuses, translations x 1000
    (every distance the registration uses is a multiple of the sample spacing, and the
    conditioning test measures rotations as arcs at the samples' RMS radius)."""
    metres, _, _ = registered[kind]
    grids, _ = scans(kind, unit=1000.0)
    millimetres = register_scans(grids)
    to_m = np.diag([1e-3, 1e-3, 1e-3, 1.0])
    for a, b in zip(metres, millimetres, strict=True):
        assert a.status.split(":")[0] == b.status.split(":")[0]
        assert abs(a.fitness - b.fitness) < 0.01
        degrees, shift = pose_error(
            to_m @ b.world_from_scan @ np.linalg.inv(to_m), a.world_from_scan
        )
        assert degrees < 0.01 and shift < 1e-5, (kind, b.name, degrees, shift)


def test_float32_points_register_like_float64():
    """Scans holding float32 points (as captured scans are stored), 2 m from the
    scanner: the same poses to a thousandth of a degree, the same statuses. Normals come
    from second moments over grid windows, which cancel in float32 (4 m^2 against
    window variances of 6e-6 m^2): they are computed in float64 whatever the points'
    type."""
    grids, _ = scans("bumps", distance=2.0)
    wide = register_scans(grids)
    grids, _ = scans("bumps", distance=2.0, dtype=np.float32)
    assert grids[0].points_scan.dtype == np.float32
    narrow = register_scans(grids)
    for a, b in zip(wide, narrow, strict=True):
        assert a.status == b.status
        degrees, shift = pose_error(b.world_from_scan, a.world_from_scan)
        # Measured: 5e-5 degrees; with the moments in float32, 6e-3 (0.08 at 5 m).
        assert degrees < 0.001 and shift < 2e-6, (degrees, shift)


def test_the_stage_records_ill_posed_scans_and_the_merge_keeps_them(tmp_path):
    """registration.json says "ill-posed: ..." per scan (never "ok"), the summary lists
    them, and the merge uses them (sliding along a plane does not move the plane)."""
    grids, _ = scans("plane")
    session = Session.open(tmp_path / "session", create=True)
    for k, grid in enumerate(grids):
        data = encode_ply(grid.points_scan, grid_index=grid.grid_index, grid_shape=grid.grid_shape)
        atomic_write_bytes(session.path(grid.name), data)
        append_jsonl(
            session.path("capture/scans.jsonl"),
            {
                "index": k,
                "file": grid.name,
                "sha256": sha256_bytes(data),
                "world_from_scan_prior": grid.world_from_scan_prior.tolist(),
                "grid": list(grid.grid_shape),
                "sensor": {"model": "orthographic", "direction_scan": grid.sensor_scan.tolist()},
            },
        )
    summary = run_register(session).summary
    document = json.loads(session.path(REGISTRATION).read_text())
    statuses = [entry["status"] for entry in document["scans"]]
    assert statuses[0] == "ok" and all(s.startswith("ill-posed") for s in statuses[1:])
    assert summary["registered"] == 3 and summary["ill_posed"] == [g.name for g in grids[1:]]
    merge = run_merge(session).summary
    assert merge["scans_merged"] == 3 and merge["scans_ill_posed"] == summary["ill_posed"]
