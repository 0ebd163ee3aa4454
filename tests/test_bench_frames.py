"""The frame bench_cameras judges cameras in against the merged mesh: the fit that lays
one mesh on another must recover a known small misplacement, since the benchmark's
"mesh's frame" column is only as true as that fit."""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from rigs import rotation_angle_deg
from tests.bench.bench_cameras import fit_mesh_frame


def _ellipsoid(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A triaxial ellipsoid (semi-axes 60, 45, 30 mm: no turn leaves it in place)."""
    rng = np.random.default_rng(seed)
    unit = rng.normal(size=(n, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    return unit * [0.060, 0.045, 0.030], ConvexHull(unit).simplices


def test_mesh_frame_fit_recovers_a_known_turn_and_shift_of_a_noisy_copy():
    target, faces = _ellipsoid(20000, seed=1)
    # Another sampling of the same surface, with 0.02 mm of noise (the merged mesh's
    # error on the simulated gantry), turned 0.05 degrees and shifted 0.1 mm.
    source, _ = _ellipsoid(30000, seed=2)
    source = source + np.random.default_rng(3).normal(scale=2e-5, size=source.shape)
    misplaced = np.eye(4)
    misplaced[:3, :3] = Rotation.from_rotvec(
        np.radians(0.05) * np.array([0.6, -0.8, 0.0])
    ).as_matrix()
    misplaced[:3, 3] = [1e-4, 0.0, -5e-5]
    moved = source @ misplaced[:3, :3].T + misplaced[:3, 3]
    fitted = fit_mesh_frame(moved, target, faces, np.eye(4))
    recovered = fitted @ misplaced  # should be the identity
    assert rotation_angle_deg(recovered, np.eye(4)) < 0.003  # degrees, against 0.05 applied
    assert np.linalg.norm(recovered[:3, 3]) < 1e-5  # 0.01 mm, against 0.11 applied


def test_turn_about_axis_undoes_a_known_turn_about_the_torus_axis():
    """bench_cameras_turntable judges the torus's cameras after the turn about its axis
    that no mesh can fix: that turn must come back exactly, about the right line."""
    from tests.bench.bench_cameras_turntable import turn_about_axis

    rng = np.random.default_rng(4)
    truth = np.tile(np.eye(4), (30, 1, 1))
    truth[:, :3, :3] = Rotation.random(30, random_state=5).as_matrix()
    truth[:, :3, 3] = rng.normal(scale=0.4, size=(30, 3))
    centre = np.array([0.01, -0.02, 0.03])
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec([0, 0, np.radians(-52.3)]).as_matrix()
    turn[:3, 3] = centre - turn[:3, :3] @ centre  # about the vertical through centre
    estimate = turn @ truth
    angle, turned = turn_about_axis(estimate, truth, centre, np.array([0, 0, 2.0]))
    assert abs(np.degrees(angle) - 52.3) < 1e-9
    np.testing.assert_allclose(turned, truth, atol=1e-12)
    # A tilt it cannot undo stays: 0.2 degrees about x on top of the turn.
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_rotvec([np.radians(0.2), 0, 0]).as_matrix()
    _, turned = turn_about_axis(tilt @ estimate, truth, centre, np.array([0, 0, 1.0]))
    left = [rotation_angle_deg(a, b) for a, b in zip(turned, truth, strict=True)]
    assert 0.19 < np.median(left) < 0.21
