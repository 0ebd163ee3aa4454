"""Manual mode (the paper's): hand-picked 2D-3D pairs per photo, solved by PnP."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from capture import Session
from reconstruct import ReconstructError
from reconstruct._cli import main as reconstruct_main
from reconstruct._manual import read_correspondences, solve_manual
from render._views import look_at
from rigs import CameraIntrinsics, read_ply, rotation_angle_deg
from tests.conftest import MEDIUM

CAMERA = CameraIntrinsics(640, 480, 1400.0, 1400.0, 319.5, 239.5, (-0.06, 0.04, 0.0004, -0.0003, 0))
PICK_NOISE_PX = 0.5  # a careful human's click


def _picks(rng, pose, count=8):
    """``count`` object points seen by ``pose`` and their noisy pixels."""
    points = rng.normal(size=(count, 3))
    points = 0.05 * points / np.linalg.norm(points, axis=1, keepdims=True)
    cam = (points - pose[:3, 3]) @ pose[:3, :3]
    pixels = CAMERA.project(cam) + rng.normal(0, PICK_NOISE_PX, (count, 2))
    return np.hstack([pixels, points])


def simulated_picks(session: Session, rng, *, count: int, noise_px: float) -> list[dict]:
    """A simulated session's correspondence file entries: per photo, ``count`` true-mesh
    vertices visible in it (in the image, first hit of their ray) and their pixels plus
    Gaussian click noise."""
    mesh = read_ply(session.path("ground_truth/mesh.ply"))
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    intrinsics = CameraIntrinsics.from_json(truth["intrinsics"])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))  # fmt: skip
    shots = []
    for shot in truth["shots"]:
        pose = np.asarray(shot["world_from_cam"])
        cam = (mesh.vertices - pose[:3, 3]) @ pose[:3, :3]
        pixels = intrinsics.project(cam)
        limit = [intrinsics.width - 6, intrinsics.height - 6]
        inside = (cam[:, 2] > 0) & np.all((pixels > 5) & (pixels < limit), axis=1)
        to_point = mesh.vertices - pose[:3, 3]
        distance = np.linalg.norm(to_point, axis=1)
        rays = np.hstack(
            [np.broadcast_to(pose[:3, 3], to_point.shape), to_point / distance[:, None]]
        )
        hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        visible = np.flatnonzero(inside & (np.abs(hit - distance) < 1e-4))
        chosen = rng.choice(visible, count, replace=False)
        noisy = pixels[chosen] + rng.normal(0, noise_px, (count, 2))
        shots.append({"index": shot["index"],
                      "pairs": np.hstack([noisy, mesh.vertices[chosen]]).tolist()})  # fmt: skip
    return shots


def test_eight_picks_give_the_pose_within_a_fifth_of_a_degree():
    rng = np.random.default_rng(0)
    errors, centre_mm = [], []
    for _ in range(30):
        direction = rng.normal(size=3)
        pose = look_at(0.4 * direction / np.linalg.norm(direction), np.zeros(3), [0, 0, 1])
        solved = solve_manual(_picks(rng, pose), CAMERA)
        assert solved.status == "ok" and solved.rms_px < 1.0
        errors.append(rotation_angle_deg(solved.world_from_cam, pose))
        centre_mm.append(1000 * np.linalg.norm(solved.world_from_cam[:3, 3] - pose[:3, 3]))
    assert np.median(errors) < 0.2 and np.median(centre_mm) < 5.0


def test_too_few_or_inconsistent_picks_are_reported_not_used():
    rng = np.random.default_rng(1)
    pose = look_at(np.array([0.4, 0.0, 0.1]), np.zeros(3), [0, 0, 1])
    picks = _picks(rng, pose)
    assert solve_manual(picks[:5], CAMERA).status == "too-few-picks (5)"
    assert solve_manual(np.zeros((0, 5)), CAMERA).status == "no-picks"
    wrong = picks.copy()
    wrong[3, :2] += 60.0  # one click on the wrong feature
    bad = solve_manual(wrong, CAMERA)
    assert bad.status == "inconsistent-picks" and bad.world_from_cam is None


def test_the_file_is_checked_and_errors_name_the_entry(tmp_path):
    path = tmp_path / "picks.json"
    path.write_text(json.dumps({"schema": 1, "shots": [{"index": 3, "pairs": [[1, 2, 3]]}]}))
    with pytest.raises(ReconstructError, match=r"picks.json: shots\[0\].pairs: expected"):
        read_correspondences(path)
    path.write_text(json.dumps({"schema": 2}))
    with pytest.raises(ReconstructError, match="schema: expected 1, found 2"):
        read_correspondences(path)


def test_manual_mode_on_the_simulated_rig(tmp_path, sim_capture):
    """40 photos at 320 x 240, 8 picks each from the true mesh (visible vertices, 0.5 px
    click noise), three independent draws of the picks: in rig mode the photos' median
    error within 0.2 degrees of their true poses, 90 % within 0.25, all within 0.4."""
    session = sim_capture(tmp_path / "s", shots=40, size=MEDIUM)
    truth = json.loads(session.path("ground_truth/cameras.json").read_text())
    argv = [str(session.root), "cameras", "--correspondences", str(tmp_path / "picks.json")]
    # Rig mode (the default here): the kinematics from all picks at once. One draw of
    # the picks is not enough to bound the worst photo: measured over ten draws (seeds
    # 2-11), median 0.05-0.17 degrees, 90th percentile 0.07-0.24, worst photo 0.08-0.32
    # (the 0.128 worst noted before was one lucky draw); the full default gantry (120
    # photos at 640 x 480) 0.029 median, 0.044 max.
    errors = []
    for seed in (2, 3, 4):
        shots = simulated_picks(session, np.random.default_rng(seed), count=8,
                                noise_px=PICK_NOISE_PX)  # fmt: skip
        shots[4]["pairs"] = shots[4]["pairs"][:3]  # one photo with too few picks
        (tmp_path / "picks.json").write_text(json.dumps({"schema": 1, "shots": shots}))
        assert reconstruct_main([*argv, "--force"]) == 0
        solved = json.loads(session.path("reconstruct/cameras.json").read_text())
        assert solved["mode"] == "manual-rig" and solved["world_from_rig"] is not None
        # The 3-pick photo too: its pose is the rig's.
        assert all(s["status"] == "ok" for s in solved["shots"])
        errors += [
            rotation_angle_deg(np.asarray(ours["world_from_cam"]),
                               np.asarray(theirs["world_from_cam"]))
            for ours, theirs in zip(solved["shots"], truth["shots"], strict=True)
        ]  # fmt: skip
    assert np.median(errors) < 0.2 and np.percentile(errors, 90) < 0.25, errors
    assert max(errors) < 0.4, errors
    # Free mode: each photo alone; 8 picks over a narrow view leave the orientation
    # coupled to the position (the default gantry: 0.35 degrees median, 1.35 max), the
    # 3-pick photo is reported and gets no pose.
    assert reconstruct_main([*argv, "--mode", "free"]) == 0
    free = json.loads(session.path("reconstruct/cameras.json").read_text())
    assert free["mode"] == "manual-free"
    statuses = {s["index"]: s["status"] for s in free["shots"]}
    assert statuses[shots[4]["index"]] == "too-few-picks (3)"
    assert sum(v == "ok" for v in statuses.values()) == 39
