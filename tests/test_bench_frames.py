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
